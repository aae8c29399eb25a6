"""Pose-count thresholds shared by the solvers and the analysis (one definition each).

Light on purpose (no imports): the analysis modules and the problem layer read them at import time.
"""

__all__ = ["DENSE_POSES", "RANK_POSES"]

#: above this many poses, conditioning, standard errors and identifiability come from Gram matrices
#: (accumulated chunk by chunk), never from a 3M-row Jacobian; the outlier test uses √(rows/dof) instead of
#: per-pose leverages
DENSE_POSES = 20_000
#: at most this many poses (a fixed random subset) decide rank questions (structural rank, the fit's rank)
RANK_POSES = 2000

"""Condition numbers and column scalings of calibration Jacobians.

The thesis (eq. 3.2) defines cond(A) = λmax/λmin but quotes numbers that
look like σmax/σmin for some matrices: every function here reports both
conventions, ``sigma`` = σmax/σmin of A and ``eig`` = λmax/λmin of AᵀA
(= sigma²).
"""

from __future__ import annotations

import numpy as np

from .model import RobotModel

__all__ = ["condition_numbers", "thesis_scaling", "column_norm_scaling", "rank_info"]


def condition_numbers(A: np.ndarray) -> dict[str, float]:
    """σmax/σmin of A and λmax/λmin of AᵀA (inf when singular).

    Returns
    -------
    dict with keys ``sigma`` and ``eig``.
    """
    A = np.asarray(A, dtype=float)
    if A.size == 0:
        return {"sigma": float("nan"), "eig": float("nan")}
    s = np.linalg.svd(A, compute_uv=False)
    smin = s[-1] if A.shape[0] >= A.shape[1] else 0.0
    sig = float(s[0] / smin) if smin > 0 else float("inf")
    return {"sigma": sig, "eig": sig ** 2}


def thesis_scaling(model: RobotModel, eta: np.ndarray) -> np.ndarray:
    """Sec. 3.2.1.2 scaling: translational columns × S, S = Σ|t| (mm); rotational columns × 1.

    Multiplying a translational column by S is the same as expressing those
    parameters in units of S mm.
    """
    eta = np.asarray(eta, dtype=float)
    D = np.ones(model.n_params)
    ti = model.trans_index
    S = float(np.sum(np.abs(eta[ti]))) if len(ti) else 1.0
    D[ti] = S if S > 0 else 1.0
    return D


def column_norm_scaling(J: np.ndarray) -> np.ndarray:
    """Scale factors making every column of J D unit-norm (zero columns → 1)."""
    n = np.linalg.norm(np.asarray(J, float), axis=0)
    return np.where(n > 0, 1.0 / np.where(n > 0, n, 1.0), 1.0)


def rank_info(A: np.ndarray, rtol: float | None = None) -> dict:
    """Numerical rank of A by SVD with tolerance ``rtol·σmax`` (default max(m, n)·eps·1e3 ... see code).

    Returns dict with ``rank``, ``tol``, ``singular_values`` and ``null_space``
    (columns spanning the numerically-null right singular subspace).
    """
    A = np.asarray(A, dtype=float)
    U, s, Vt = np.linalg.svd(A, full_matrices=True)
    if rtol is None:
        rtol = 1e-9
    tol = rtol * (s[0] if s.size else 0.0)
    rank = int(np.sum(s > tol))
    return {"rank": rank, "tol": tol, "singular_values": s, "null_space": Vt[rank:].T}

"""Pose-weighted rows on the Gram kernels: aliases of :mod:`casadical.evaluators.weighted` (and of
:func:`casadical.uncertainty.weighted_uncertainty`, the standard errors of such fits).

The weights are an argument of the kernels' passes
(``GramEvaluator(prep, weights=pose_weights(prep))``): no copy of the kernels.
"""

from __future__ import annotations

from ..evaluators.weighted import pose_weights, weighted_conditioning, weighted_gram
from ..uncertainty import weighted_uncertainty  # noqa: F401 - alias

__all__ = ["pose_weights", "weighted_conditioning", "weighted_gram", "weighted_setup", "weighted_uncertainty"]


def weighted_setup(prep, chunk: int, workers: int | None, golub_pereyra: bool = False):
    """``(evaluator, evaluate, counts, fused)`` for pose-weighted rows, or None if :func:`pose_weights` is None.

    Kept for old callers; the solvers use :class:`casadical.evaluators.gram.GramEvaluator` directly.
    """
    from ..evaluators.gram import GramEvaluator

    w = pose_weights(prep)
    if w is None:
        return None
    ev = GramEvaluator(prep, chunk, workers, golub_pereyra, weights=w)
    return ev, ev.evaluate, {"weighted": True}, False

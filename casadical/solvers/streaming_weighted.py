"""Pose-weighted rows on the Gram kernels: aliases of :mod:`casadical.evaluators.weighted`, and the
standard errors of such fits (which need the fit's rows, :mod:`.rows`).

The weights are an argument of the kernels' passes
(``GramEvaluator(prep, weights=pose_weights(prep))``): no copy of the kernels.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..evaluators.weighted import pose_weights, weighted_conditioning, weighted_gram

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


def weighted_uncertainty(prep, res):
    """Standard errors of a fit on pose-weighted rows from :func:`weighted_gram` (free parameters), or None.

    The rows :func:`.rows.uncertainty_rows` would stack: the fit's σ and its
    final robust weights. None (the dense rows then) with orientation
    parameters of the separate step, or rows not of one weight per pose.
    """
    from ..uncertainty import uncertainty_from_gram
    from .rows import Rows, with_rows

    if prep.extra.get("orientation_params") or not (prep.free_model.n_rot and prep.free_model.n_trans):
        return None
    rw = res.extra.get("robust", {}).get("weights")
    rows = prep.rows if prep.rows is not None else Rows()
    p = with_rows(prep, replace(rows, robust=None if rw is None else np.sqrt(np.asarray(rw, float))))
    g = weighted_gram(p, res.eta[prep.free])
    if g is None:
        return None
    return uncertainty_from_gram(g["G"], g["sse"], 3 * prep.M, list(prep.free_model.names))

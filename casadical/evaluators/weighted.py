"""Pose-weighted position rows on the Gram kernels: the weights are an argument of the passes.

A pose whose three position rows share one standard deviation σᵢ (the CSV
column ``sigma_pos_mm``, ``--sigma-pos``, or per-axis columns that are
equal) and, in robust IRLS rounds, the factor √ωᵢ, contributes
wᵢ = ωᵢ/σᵢ² times its unweighted products to every Gram sum
(Σ wᵢRᵢᵀRᵢ, Σ wᵢRᵢᵀyᵢ, Σ wᵢDᵢᵀeᵢ, ...). The kernels of :mod:`.gram` take
one weight per pose (1 for data, 0 for padding), so the weighted two-step
and variable-projection iterations are the unweighted ones with W = w
(``GramEvaluator(prep, weights=w)``): memory stays independent of the
number of poses. Per-axis σ that differ within a pose, and orientation rows
(joint mode), still need the dense evaluator.

Above ``DENSE_POSES`` poses the standard errors and condition numbers of
such fits come from the weighted normal matrices too (:func:`weighted_gram`),
never from a 3M-row Jacobian.
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING

import numpy as np

from .gram import gram_conditioning, normal_matrices

if TYPE_CHECKING:  # duck-typed: the evaluators sit below the solvers
    from ..problem import Prepared

__all__ = ["pose_weights", "weighted_conditioning", "weighted_gram"]


def pose_weights(prep: Prepared) -> np.ndarray | None:
    """Per-pose weights w (M,) of the cost ½Σ wᵢ‖eᵢ‖², or None if the rows are not of that form.

    None for unweighted problems too (the plain kernels serve them), for
    orientation rows, for σ that differ between the axes of a pose, and for
    row arrays not of the problem's length (a warm-start subsample, which then
    iterates unweighted: only its start point is used).
    """
    if getattr(prep, "setups", None):  # a setup's rows (targets, sockets, priors) are not of that form
        return None
    rows = getattr(prep, "rows", None)
    # not rows.joint and (σ or robust weights given): solvers.rows.rows_active, duck-typed
    if rows is None or rows.joint or (rows.sp is None and rows.robust is None):
        return None
    M = prep.M
    w = np.ones(M)
    if rows.sp is not None:
        sp = np.asarray(rows.sp, float)
        if sp.shape != (M, 3) or not (np.array_equal(sp[:, 0], sp[:, 1]) and np.array_equal(sp[:, 0], sp[:, 2])):
            return None
        w = 1.0 / sp[:, 0] ** 2
    if rows.robust is not None:
        rb = np.asarray(rows.robust, float)
        if rb.shape != (M,):
            return None
        w = w * rb**2  # robust holds √ω
    return w


def weighted_gram(prep: Prepared, eta_free: np.ndarray, chunk: int = 4096, workers: int | None = None) -> dict | None:
    """The weighted normal matrices at ``eta_free`` (the keys of :func:`.gram.gram_at`), or None.

    G = JᵀWJ, ``sse`` = Σwᵢ‖eᵢ‖², ``JtJp`` of the weighted pseudo-Jacobian at
    the weighted t(r), ``RR`` = R_BᵀWR_B; one pass A and one or two passes B.
    Kept in ``prep.extra`` under their own key (η and the weights), apart
    from the unweighted matrices of :func:`.gram.gram_at`.
    """
    w = pose_weights(prep)
    if w is None:
        return None
    eta_free = np.asarray(eta_free, float)
    key = (eta_free.tobytes(), hashlib.sha256(w.tobytes()).hexdigest())
    hit = prep.extra.get("gram_at_weighted")
    if hit is not None and hit[0] == key:  # standard errors and conditioning share it
        return hit[1]
    out = normal_matrices(prep, eta_free, chunk, workers, weights=w)
    prep.extra["gram_at_weighted"] = (key, out)
    return out


def weighted_conditioning(prep: Prepared, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict | None:
    """Condition numbers (``conditioning_rows``' keys) from the weighted normal matrices, or None."""
    g = weighted_gram(prep, eta_free)
    return None if g is None else gram_conditioning(prep, eta_free, scaling, g=g)

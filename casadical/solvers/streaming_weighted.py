"""Gram backend for weighted position rows: per-pose weights on the kernels' weight input.

A pose whose three position rows share one standard deviation σᵢ (the CSV
column ``sigma_pos_mm``, ``--sigma-pos``, or per-axis columns that are
equal) and, in robust IRLS rounds, the factor √ωᵢ, contributes
wᵢ = ωᵢ/σᵢ² times its unweighted products to every Gram sum
(Σ wᵢRᵢᵀRᵢ, Σ wᵢRᵢᵀyᵢ, Σ wᵢDᵢᵀeᵢ, ...). The kernels of
:mod:`.streaming` already take one weight per pose (1 for data, 0 for
padding), so the weighted two-step and variable-projection iterations are
the unweighted ones with W = w: memory stays independent of the number of
poses. Per-axis σ that differ within a pose, and orientation rows (joint
mode), still need the dense backend (:func:`casadical.solvers.rows.gram_fallback_note`).

Only the solve runs here; standard errors and conditioning of weighted rows
come from the weighted rows themselves (:mod:`.rows`), as for the dense backend.
"""

from __future__ import annotations

import copy
import os
from functools import partial

import numpy as np

__all__ = ["pose_weights", "weighted_setup"]


def pose_weights(prep) -> np.ndarray | None:
    """Per-pose weights w (M,) of the cost ½Σ wᵢ‖eᵢ‖², or None if the rows are not of that form.

    None for unweighted problems too (the plain kernels serve them), for
    orientation rows, for σ that differ between the axes of a pose, and for
    row arrays not of the problem's length (a warm-start subsample, which then
    iterates unweighted: only its start point is used).
    """
    from .rows import rows_active

    rows = getattr(prep, "rows", None)
    if rows is None or rows.joint or not rows_active(prep):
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
        w = w * rb ** 2  # robust holds √ω
    return w


def _weighted_chunks(k, w: np.ndarray, Q, P, start, stop):
    """:meth:`GramKernels._chunks` with the pose weights ``w`` instead of ones (padding poses weigh 0)."""
    from .streaming import SMALL, joint_features

    a = start
    while a < stop:
        C_ = next((C for C in k.sizes if stop - a >= C), SMALL)
        b = min(a + C_, stop)
        X = joint_features(None, Q[a:b])
        if b - a == C_:
            yield C_, X, P[a:b], np.ascontiguousarray(w[None, a:b])
        else:
            Xc = np.zeros((SMALL, 3 * k.n))
            Pc = np.zeros((SMALL, 3))
            W = np.zeros((1, SMALL))
            Xc[:b - a], Pc[:b - a], W[0, :b - a] = X, P[a:b], w[a:b]
            yield SMALL, Xc, Pc, W
        a = b


def weighted_setup(prep, chunk: int, workers: int | None, golub_pereyra: bool = False):
    """The ``(passes, evaluate, counts, fused)`` of :func:`.streaming._setup` for weighted rows, or None.

    None when :func:`pose_weights` is None (the caller then sets up the plain
    kernels). ``evaluate(r)`` returns (JᵀWJ, JᵀWρ, ½Σwᵢ‖eᵢ‖², t(r), None) for
    the weighted pseudo-Jacobian, t(r) the weighted least-squares translations.
    """
    w = pose_weights(prep)
    if w is None:
        return None
    from .streaming import _gp_extra, _Passes, _projected_normal, _t_from_a, kernels_for

    k = kernels_for(prep.kin, chunk, golub_pereyra)
    kw = copy.copy(k)  # the same compiled calls; only the chunk iterator (and so the weights) differs
    kw._chunks = partial(_weighted_chunks, k, w)
    Q = np.ascontiguousarray(prep.Q, dtype=float)
    P = np.ascontiguousarray(prep.P, dtype=float)
    passes = _Passes(kw, Q, P, (os.cpu_count() or 1) if workers is None else workers)
    counts = {"passes": 0, "weighted": True}

    def evaluate(r):
        counts["passes"] += 2
        RR, Ry, _ = passes.a(r)
        t, cf = _t_from_a(RR, Ry)
        B = passes.b(r, t)
        JtJ, Jtr, c = _projected_normal(cf, B)
        if golub_pereyra:
            JtJ = JtJ + _gp_extra(cf, B[5])
        return JtJ, Jtr, c, t, None
    return passes, evaluate, counts, False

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

Above :data:`~.common.DENSE_POSES` poses the standard errors and condition
numbers of such fits come from the weighted normal matrices too
(:func:`weighted_gram`), never from a 3M-row Jacobian.
"""

from __future__ import annotations

import copy
import hashlib
import os
from dataclasses import replace
from functools import partial

import numpy as np

__all__ = ["pose_weights", "weighted_setup", "weighted_gram", "weighted_uncertainty", "weighted_conditioning"]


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


def _weighted_kernels(prep, chunk: int, golub_pereyra: bool, w: np.ndarray):
    from .streaming import kernels_for

    k = kernels_for(prep.kin, chunk, golub_pereyra)
    kw = copy.copy(k)  # the same compiled calls; only the chunk iterator (and so the weights) differs
    kw._chunks = partial(_weighted_chunks, k, w)
    return kw


def weighted_setup(prep, chunk: int, workers: int | None, golub_pereyra: bool = False):
    """The ``(passes, evaluate, counts, fused)`` of :func:`.streaming._setup` for weighted rows, or None.

    None when :func:`pose_weights` is None (the caller then sets up the plain
    kernels). ``evaluate(r)`` returns (JᵀWJ, JᵀWρ, ½Σwᵢ‖eᵢ‖², t(r), None) for
    the weighted pseudo-Jacobian, t(r) the weighted least-squares translations.
    """
    w = pose_weights(prep)
    if w is None:
        return None
    from .streaming import _gp_extra, _Passes, _projected_normal, _t_from_a

    kw = _weighted_kernels(prep, chunk, golub_pereyra, w)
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


def weighted_gram(prep, eta_free: np.ndarray, chunk: int = 4096, workers: int | None = None) -> dict | None:
    """The weighted normal matrices at ``eta_free`` (the keys of :func:`.streaming.gram_at`), or None.

    G = JᵀWJ, ``sse`` = Σwᵢ‖eᵢ‖², ``JtJp`` of the weighted pseudo-Jacobian at
    the weighted t(r), ``RR`` = R_BᵀWR_B; one pass A and one or two passes B.
    Kept in ``prep.extra`` under their own key (η and the weights), apart
    from the unweighted matrices of :func:`.streaming.gram_at`.
    """
    from .streaming import _Passes

    w = pose_weights(prep)
    if w is None:
        return None
    fm = prep.free_model
    eta_free = np.asarray(eta_free, float)
    key = (eta_free.tobytes(), hashlib.sha256(w.tobytes()).hexdigest())
    hit = prep.extra.get("gram_at_weighted")
    if hit is not None and hit[0] == key:  # standard errors and conditioning share it
        return hit[1]
    r, t = fm.split(eta_free)
    Q = np.ascontiguousarray(prep.Q, dtype=float)
    P = np.ascontiguousarray(prep.P, dtype=float)
    passes = _Passes(_weighted_kernels(prep, chunk, False, w), Q, P,
                     (os.cpu_count() or 1) if workers is None else workers)
    try:
        RR, Ry, _ = passes.a(r)
        DD, RD, _, _, ee, _ = passes.b(r, t)
        t_r = np.linalg.solve(RR, Ry)
        moved = np.max(np.abs(t_r - t), initial=0.0) > 1e-12 * (1 + np.abs(t).max())
        DDr, RDr = passes.b(r, t_r)[:2] if moved else (DD, RD)
    finally:
        passes.close()
    ri, ti = fm.rot_index, fm.trans_index
    G = np.empty((fm.n_params, fm.n_params))
    G[np.ix_(ri, ri)], G[np.ix_(ti, ri)], G[np.ix_(ri, ti)], G[np.ix_(ti, ti)] = DD, RD, RD.T, RR
    JtJp = DDr - RDr.T @ np.linalg.solve(RR, RDr)
    out = {"G": G, "sse": float(ee), "JtJp": 0.5 * (JtJp + JtJp.T), "RR": RR}
    prep.extra["gram_at_weighted"] = (key, out)
    return out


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


def weighted_conditioning(prep, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict | None:
    """:func:`.rows.conditioning_rows` from the weighted normal matrices, or None (dense rows then)."""
    from .streaming import gram_conditioning

    g = weighted_gram(prep, eta_free)
    return None if g is None else gram_conditioning(prep, eta_free, scaling, g=g)

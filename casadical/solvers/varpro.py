"""Variable projection (Golub & Pereyra 1973) with Levenberg–Marquardt.

The linear parameters t are eliminated, t(r) = R_B⁺ (P_B − c_B), leaving the
projected residual ρ(r) = P⊥(r)·(P_B − c_B(r)), P⊥ = I − R_B R_B⁺. Its exact
Jacobian (Golub–Pereyra) is

    ∂ρ/∂r_j = −P⊥ D_j − (R_B⁺)ᵀ (∂R_B/∂r_j)ᵀ ρ,     D_j = ∂(R_B t + c_B)/∂r_j,

and Kaufman's approximation drops the second term: −P⊥ D = −J_p, the
thesis's pseudo-Jacobian. Steps are Levenberg–Marquardt with Marquardt's
diagonal scaling (running max of diag(JᵀJ)) and Nielsen's damping update,
so the method converges from far worse starts than plain Gauss–Newton.

One loop (:func:`lm_loop`) runs on either evaluator (:mod:`casadical.evaluators`):
the dense one solves each damped step from the stacked Jacobian by least
squares, the Gram one from the normal equations (memory independent of M).
"""

from __future__ import annotations

import dataclasses
import math
import time

import casadi as ca
import numpy as np

from ..evaluators import Evaluator, make_evaluator
from ..result import Status
from ..signals import checkpoint
from .common import (
    Options,
    Prepared,
    StatisticalStop,
    finish,
    is_diverged,
    layout,
    may_stop,
    nielsen_update,
    project_out,
    residual_floor,
    separable_pieces,
    split_join,
    stop_test,
)
from .rows import gram_fallback_note, separable, stacked_drc

__all__ = ["evaluator", "golub_pereyra_jacobian", "kaufman_jacobian", "lm_loop", "solve_varpro", "warm_start_r"]

_GP_CACHE: dict = {}  # Kinematics → rtw Function (keyed by the object: ids of freed objects are reused)


def _rtw_function(kin) -> ca.Function:
    """``rtw(r, q, w) → ∂(R(r,q)ᵀ w)/∂r`` (N_T × N_R), for the Golub–Pereyra term."""
    f = _GP_CACHE.get(kin)
    if f is None:
        fm = kin.model
        r = ca.SX.sym("r", fm.n_rot)
        q = ca.SX.sym("q", fm.n_joints)
        w = ca.SX.sym("w", 3)
        R, _ = kin.rc(r, q)
        f = ca.Function("rtw", [r, q, w], [ca.jacobian(ca.mtimes(R.T, w), r)], ["r", "q", "w"], ["G"])
        _GP_CACHE[kin] = f
    return f


def kaufman_jacobian(kin, r, Q, y, sp=None, prep=None):
    """Kaufman's projected Jacobian of ρ(r) = −J_p, with the separable pieces.

    With ``prep`` the weighted/orientation rows of ``prep.rows`` are used (:mod:`.rows`).
    """
    if sp is None:
        sp = separable(prep, r) if prep is not None else separable_pieces(kin, kin.model, r, Q, y)
    Dm = stacked_drc(prep, r, sp) if prep is not None else kin.drc_batch(r, sp["t"], Q)
    return -project_out(Dm, sp["Q"]), sp


def golub_pereyra_jacobian(kin, r, Q, y, sp=None, prep=None):
    """Full Golub–Pereyra Jacobian of ρ(r) and the separable pieces.

    The second term involves only the position rows (the orientation rows have
    no t-coefficients): Σᵢ ∂(R_iᵀ wᵢ)/∂r with wᵢ = W_p ρ_pos,i.
    """
    import scipy.linalg as sla  # imported when used: ~0.2 s per CLI start otherwise

    JK, sp = kaufman_jacobian(kin, r, Q, y, sp, prep)
    M = Q.shape[0]
    if M == 0:  # setup rows only (sockets, planes): the second term is the main position rows' (Kaufman's here)
        return JK, sp
    f = _rtw_function(kin)
    key = ("rtw_map", M)
    fmap = kin._maps.get(key)
    if fmap is None:
        fmap = f.map(M)
        kin._maps[key] = fmap
    G = fmap(np.asarray(r, float), Q.T, sp.get("wrho_pos", sp["rho"])[: 3 * M].reshape(M, 3).T).full()  # N_T × (N_R·M)
    NT, NR = kin.model.n_trans, kin.model.n_rot
    G = G.reshape(NT, M, NR).sum(axis=1)  # Σ_i (∂R_iᵀ/∂r) ρ_i
    second = sp["Q"] @ sla.solve_triangular(sp["R"], G, trans="T")  # (R_B⁺)ᵀ G
    return JK - second, sp


def _check_choices(jacobian: str, backend: str) -> None:
    if jacobian not in ("golub-pereyra", "kaufman"):
        raise ValueError(f"jacobian must be 'golub-pereyra' or 'kaufman', got {jacobian!r}")
    if backend not in ("auto", "dense", "gram"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'gram', got {backend!r}")


def evaluator(
    prep: Prepared, gram: bool, chunk: int = 4096, workers: int | None = None, golub_pereyra: bool = False
) -> Evaluator:
    """The evaluator of a two-step or variable-projection solve: the Gram kernels (the problem's pose
    weights as their argument), or the dense stacked rows of :mod:`.rows` with the Kaufman or
    Golub–Pereyra Jacobian."""
    if gram:
        return make_evaluator(prep, "gram", chunk, workers, golub_pereyra)
    jf = golub_pereyra_jacobian if golub_pereyra else kaufman_jacobian
    kin, Q, y = prep.kin, prep.Q, prep.y
    return make_evaluator(
        prep, "dense", pieces=lambda r: separable(prep, r), jacobian=lambda r, sp: jf(kin, r, Q, y, sp, prep)[0]
    )


def warm_start_r(prep: Prepared, n: int, solve_sub, history: list, extra: dict) -> np.ndarray:
    """Solve on a fixed random subsample of ``n`` poses (seed 0); the r to continue from.

    For huge M (more than 5× ``n``): the result is still the full-data optimum, reached with fewer
    full passes. The subsample's rows iterate unweighted (only its end point is used).
    """
    idx = np.sort(np.random.default_rng(0).choice(prep.M, n, replace=False))
    P = prep.P[idx]
    res_sub = solve_sub(dataclasses.replace(prep, Q=prep.Q[idx], P=P, y=P.ravel()))
    extra["warm_start"] = {"poses": n, "iterations": res_sub.iterations, "status": res_sub.status}
    history.extend({**h, "phase": "subsample"} for h in res_sub.history)
    r, _ = prep.free_model.split(res_sub.eta[prep.free])
    return r


def solve_varpro(
    prep: Prepared,
    opts: Options,
    jacobian: str = "golub-pereyra",
    damping: str = "lm",
    lam0: float = 1e-3,
    backend: str = "auto",
    chunk: int = 4096,
    workers: int | None = None,
    warm_start: int | None = 20000,
    statistical: bool = False,
):
    """Variable projection on a prepared problem.

    Parameters
    ----------
    jacobian : {'golub-pereyra', 'kaufman'}
    damping : {'lm', 'none'}
        ``none`` gives undamped Gauss–Newton (with ``kaufman`` this is exactly
        the two-step method).
    lam0 : float
        Initial damping relative to max(diag(JᵀJ)).
    backend : {'auto', 'dense', 'gram'}
        ``gram``: chunked Gram matrices in compiled kernels (LM damping only);
        ``auto`` (the default) is ``gram`` with LM damping, ``dense`` without.
        Orientation rows and per-axis σ need the dense path (``auto`` chooses
        it; an explicit ``gram`` request gets a note); one σ per pose and
        robust weights run on the Gram kernels.
    chunk, workers
        Poses per kernel call and worker processes (Gram backend).
    warm_start : int or None
        Gram backend: if M exceeds 5× this, first iterate on a fixed random
        subsample of this many poses (:func:`warm_start_r`).
    statistical : bool
        :class:`.common.StatisticalStop` also without a nearly unidentifiable direction (two-step's fallback).
    """
    _check_choices(jacobian, backend)
    note = gram_fallback_note(prep) if backend == "gram" else None
    gram = damping == "lm" and backend in ("gram", "auto") and gram_fallback_note(prep) is None
    return _varpro(prep, opts, jacobian, damping, lam0, gram, chunk, workers, warm_start, statistical, note)


def _varpro(
    prep: Prepared,
    opts: Options,
    jacobian: str,
    damping: str,
    lam0: float,
    gram: bool,
    chunk: int,
    workers: int | None,
    warm_start: int | None,
    statistical: bool,
    note: str | None = None,
):
    t0 = time.perf_counter()
    r = prep.eta0[layout(prep)["rot"]]
    history: list[dict] = []
    extra: dict = {}
    if gram and warm_start and prep.M > 5 * warm_start:
        r = warm_start_r(
            prep,
            warm_start,
            lambda sub: _varpro(sub, opts, jacobian, damping, lam0, True, chunk, 1, None, statistical),
            history,
            extra,
        )
        lam0 = 1e-6  # near the optimum: start almost undamped
    ev = evaluator(prep, gram, chunk, workers, golub_pereyra=(jacobian == "golub-pereyra"))
    if gram:
        extra["fused"] = ev.fused
    p, it, status, message = lm_loop(prep, opts, ev, r, history, lam0, damping == "lm", statistical)
    r, t = (p.r, p.t) if p is not None else (r, np.full(len(layout(prep)["trans"]), np.nan))
    eta = split_join(prep, r, t)
    ev.finish(r, eta)
    ok = np.all(np.isfinite(eta)) and p is not None and np.isfinite(p.cost)
    options = {"backend": "gram", "jacobian": jacobian} if gram else {"jacobian": jacobian, "damping": damping}
    res = finish(
        prep,
        "varpro",
        eta,
        status,
        message,
        it,
        history,
        time.perf_counter() - t0,
        nfev=ev.nfev,
        njev=ev.njev,
        options=options,
        extra=extra,
        conditioning=True,
        cost=p.cost if ok else None,
    )
    if note:
        res.warnings.append(note)
        res.message += " | " + note
    return res


def lm_loop(
    prep: Prepared,
    opts: Options,
    ev: Evaluator,
    r: np.ndarray,
    history: list[dict],
    lam0: float,
    lm: bool = True,
    statistical: bool = False,
):
    """The variable-projection iteration from r on an evaluator: (last point or None, iterations, status, message).

    Levenberg–Marquardt steps with Marquardt's scaling (the running max of
    diag(JᵀJ)) and Nielsen's damping update (``lm``), or undamped
    Gauss–Newton steps; the shared stopping tests and the statistical stop.
    Appends to ``history``; closes the evaluator.
    """
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    floor = residual_floor(prep)  # per problem, not per iteration
    rows_all = not ev.normal_step  # the dense backend records rejected steps and λ at iteration 0 too
    it, p = 0, None
    try:
        p = ev.start(r, jacobian=True)
        cost0 = p.cost
        history.append({"iteration": 0, "cost": p.cost, "step_norm": 0.0, **({"lambda": 0.0} if rows_all else {})})
        dscale = np.zeros(r.size)
        positive = False
        lam, nu = (lam0 if lm else 0.0), 2.0
        stat = StatisticalStop(ev.n_rows - layout(prep)["n_params"], always=statistical, otol=opts.otol)
        opt = p.optimality()
        for it in range(1, opts.max_iter + 1):
            checkpoint()  # a Ctrl-C swallowed inside a CasADi call (casadical.signals)
            if opt <= opts.gtol:
                status, message = (
                    Status.CONVERGED_GRAD,
                    f"first-order optimality {ev.opt_label}{opt:.2e} ≤ {opts.gtol:g}",
                )
                it -= 1
                break
            dscale = np.maximum(dscale, p.col_sq())
            # Marquardt's scaling: the running max of diag(JᵀJ) (1 where still 0; once all are positive, they stay)
            positive = positive or bool(dscale.min(initial=1.0) > 0)
            dvec = dscale if positive else np.where(dscale > 0, dscale, 1.0)
            while True:
                dr = p.damped(lam if lm else None, dvec)
                r_new = p.r + dr
                try:
                    q = ev.point(r_new)
                except ev.errors:  # G_RR not positive definite at the trial point: a rejected step
                    q = None
                cost_new = q.cost if q is not None else float("nan")
                gain = (p.cost - cost_new) / max(p.cost - p.predicted(dr), 1e-300) if math.isfinite(cost_new) else -1.0
                accepted = not lm or gain > 0
                if not lm:
                    break
                lam, nu = nielsen_update(lam, nu, gain, accepted)
                if accepted or lam > 1e16:
                    break
            step = math.sqrt(float(dr @ dr))  # = np.linalg.norm, without its per-call overhead
            if rows_all:
                history.append(
                    {
                        "iteration": it,
                        "cost": cost_new if accepted else p.cost,
                        "step_norm": step,
                        "lambda": float(lam),
                        "accepted": accepted,
                    }
                )
            if not accepted:  # converged only if nothing is left to fit (rounding level), else a stall
                stopped = stop_test(prep, opts, it, 0.0, 0.0, p.cost, opt, floor=floor)
                assert stopped is not None  # a zero step with no decrease always stops (converged or stalled)
                status, message = stopped
                message = "no decrease possible along the damped step: " + message
                break
            bad = is_diverged(cost_new, cost0, r_new, opts)
            if bad:
                status, message = bad, f"diverged at iteration {it} (cost {cost_new:.3g} from {cost0:.3g})"
                break
            assert q is not None  # a failed trial point has a NaN cost: is_diverged stopped above
            dc, p = p.cost - q.cost, q
            if not rows_all:
                history.append({"iteration": it, "cost": p.cost, "step_norm": step, "lambda": lam})
            opt = p.optimality()
            stop = (
                stop_test(prep, opts, it, step, dc, p.cost, opt, floor=floor)
                if may_stop(opts, step, dc, p.cost, opt)
                else None
            ) or (stat(dc, p.cost, p.normal, opt, getattr(p, "proven_near", None)) if lm else None)
            if stop:
                status, message = stop
                break
    except ev.errors as exc:
        status, message = Status.FAILED, f"Gram matrix not positive definite: {exc}"
    finally:
        ev.close()
    return p, it, status, message

"""Variable projection (Golub & Pereyra 1973) with Levenberg–Marquardt.

The linear parameters t are eliminated, t(r) = R_B⁺ (P_B − c_B), leaving the
projected residual ρ(r) = P⊥(r)·(P_B − c_B(r)), P⊥ = I − R_B R_B⁺. Its exact
Jacobian (Golub–Pereyra) is

    ∂ρ/∂r_j = −P⊥ D_j − (R_B⁺)ᵀ (∂R_B/∂r_j)ᵀ ρ,     D_j = ∂(R_B t + c_B)/∂r_j,

and Kaufman's approximation drops the second term: −P⊥ D = −J_p, the
thesis's pseudo-Jacobian. Steps are Levenberg–Marquardt with Marquardt's
diagonal scaling (running max of diag(JᵀJ)) and Nielsen's damping update,
so the method converges from far worse starts than plain Gauss–Newton.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from ..result import Status
from .common import (Options, Prepared, StatisticalStop, finish, is_diverged, nielsen_update, optimality,
                     project_out, separable_pieces, stop_test)
from .rows import gram_fallback_note, separable, stacked_drc

__all__ = ["solve_varpro", "golub_pereyra_jacobian", "kaufman_jacobian"]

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
    f = _rtw_function(kin)
    key = ("rtw_map", M)
    fmap = kin._maps.get(key)
    if fmap is None:
        fmap = f.map(M)
        kin._maps[key] = fmap
    G = fmap(np.asarray(r, float), Q.T, sp.get("wrho_pos", sp["rho"])[:3 * M].reshape(M, 3).T).full()  # N_T × (N_R·M)
    NT, NR = kin.model.n_trans, kin.model.n_rot
    G = G.reshape(NT, M, NR).sum(axis=1)                     # Σ_i (∂R_iᵀ/∂r) ρ_i
    second = sp["Q"] @ sla.solve_triangular(sp["R"], G, trans="T")  # (R_B⁺)ᵀ G
    return JK - second, sp


def _check_choices(jacobian: str, backend: str) -> None:
    if jacobian not in ("golub-pereyra", "kaufman"):
        raise ValueError(f"jacobian must be 'golub-pereyra' or 'kaufman', got {jacobian!r}")
    if backend not in ("auto", "dense", "gram"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'gram', got {backend!r}")


def solve_varpro(prep: Prepared, opts: Options, jacobian: str = "golub-pereyra", damping: str = "lm",
                 lam0: float = 1e-3, backend: str = "auto", chunk: int = 4096, workers: int | None = None,
                 warm_start: int | None = 20000, statistical: bool = False):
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
    statistical : bool
        :class:`.common.StatisticalStop` also without a nearly unidentifiable direction (two-step's fallback).
    """
    _check_choices(jacobian, backend)
    want_gram = damping == "lm" and backend in ("gram", "auto")
    # orientation rows and per-axis σ need the dense path (auto chooses it; an explicit gram request gets a note);
    # one σ per pose and robust weights run on the Gram kernels (streaming_weighted)
    note = gram_fallback_note(prep) if backend == "gram" else None
    if want_gram and gram_fallback_note(prep) is None:
        from .streaming import varpro_gram
        return varpro_gram(prep, opts, jacobian=jacobian, chunk=chunk, workers=workers, lam0=lam0,
                           warm_start=warm_start, statistical=statistical)
    fm, kin, Q, y = prep.free_model, prep.kin, prep.Q, prep.y
    t0 = time.perf_counter()
    r, _ = fm.split(prep.eta0)
    jf = golub_pereyra_jacobian if jacobian == "golub-pereyra" else kaufman_jacobian
    jfun = lambda kin, r, Q, y, sp=None: jf(kin, r, Q, y, sp, prep)  # noqa: E731 - the prepared rows
    J, sp = jfun(kin, r, Q, y)
    cost = cost0 = 0.5 * float(sp["rho"] @ sp["rho"])
    history = [{"iteration": 0, "cost": cost, "step_norm": 0.0, "lambda": 0.0}]
    nfev, njev = 1, 1
    dscale = np.zeros(fm.n_rot)
    lam = None
    nu = 2.0
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    it = 0
    opt = optimality(J, sp["rho"])  # LM steps are damped: the optimality needs its own factorisation
    stat = StatisticalStop(sp["rho"].size - fm.n_params, always=statistical, otol=opts.otol)
    for it in range(1, opts.max_iter + 1):
        if opt <= opts.gtol:
            status, message = Status.CONVERGED_GRAD, f"first-order optimality ‖P_J ρ‖/‖ρ‖ = {opt:.2e} ≤ {opts.gtol:g}"
            it -= 1
            break
        dscale = np.maximum(dscale, np.sum(J * J, axis=0))
        dsq = np.sqrt(np.where(dscale > 0, dscale, 1.0))
        if lam is None:
            lam = lam0 if damping == "lm" else 0.0
        accepted = False
        while True:
            if damping == "lm":
                A = np.vstack([J, np.sqrt(lam) * np.diag(dsq)])
                b = np.concatenate([-sp["rho"], np.zeros(fm.n_rot)])
                dr = np.linalg.lstsq(A, b, rcond=None)[0]
            else:
                dr = np.linalg.lstsq(J, -sp["rho"], rcond=1e-12)[0]
            r_new = r + dr
            sp_new = separable(prep, r_new) if np.all(np.isfinite(r_new)) else None
            nfev += 1
            cost_new = 0.5 * float(sp_new["rho"] @ sp_new["rho"]) if sp_new is not None else float("nan")
            bad = is_diverged(cost_new, cost0, r_new, opts)
            pred = 0.5 * float(np.sum((J @ dr + sp["rho"]) ** 2))
            rho_gain = (cost - cost_new) / max(cost - pred, 1e-300) if np.isfinite(cost_new) else -1.0
            if damping != "lm" or (not bad and rho_gain > 0):
                accepted = True
                if damping == "lm":
                    lam, nu = nielsen_update(lam, nu, rho_gain, True)
                break
            lam, nu = nielsen_update(lam, nu, rho_gain, False)
            if lam > 1e16:
                break
        step = float(np.linalg.norm(dr))
        history.append({"iteration": it, "cost": cost_new if accepted else cost, "step_norm": step,
                        "lambda": float(lam), "accepted": accepted})
        if not accepted:  # converged only if nothing is left to fit (rounding level), else a stall
            status, message = stop_test(prep, opts, it, 0.0, 0.0, cost, opt)
            message = "no decrease possible along the damped step: " + message
            break
        bad = is_diverged(cost_new, cost0, r_new, opts)
        if bad:
            status, message = bad, f"diverged at iteration {it} (cost {cost_new:.3g} from {cost0:.3g})"
            break
        dc = cost - cost_new
        r, sp, cost = r_new, sp_new, cost_new
        J, _ = jfun(kin, r, Q, y, sp)
        njev += 1
        opt = optimality(J, sp["rho"])
        stop = stop_test(prep, opts, it, step, dc, cost, opt) or (stat(dc, cost, lambda: J.T @ J, opt)
                                                                  if damping == "lm" else None)
        if stop:
            status, message = stop
            break
    eta = fm.join(r, sp["t"])
    res = finish(prep, "varpro", eta, status, message, it, history, time.perf_counter() - t0,
                 nfev=nfev, njev=njev, options={"jacobian": jacobian, "damping": damping},
                 cost=0.5 * float(sp["rho"] @ sp["rho"]))
    if note:
        res.warnings.append(note)
        res.message += " | " + note
    return res

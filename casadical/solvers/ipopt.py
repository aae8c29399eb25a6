"""IPOPT (via CasADi ``nlpsol``) on the full, unseparated problem.

minimise ½ Σᵢ ‖pᵢ,meas − p(η, qᵢ)‖² over all free parameters at once. The
Hessian is CasADi's exact one by default; ``hessian='gauss-newton'``
supplies JᵀJ through Ipopt's ``hess_lag`` option.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from ..result import Status
from .common import Options, Prepared, finish, verify_optimality
from .rows import rows_active

__all__ = ["solve_ipopt", "build_ipopt"]

_SOLVERS: dict = {}


def build_ipopt(
    prep: Prepared, opts: Options, hessian: str = "exact", print_level: int = 0, expand: bool | None = None
):
    """Build (and cache) the IPOPT solver for a prepared problem.

    ``expand`` (default: True up to 5000 poses) expands the MX graph to SX,
    which makes each Hessian evaluation several times faster at the price
    of a longer build; for more poses the expansion itself gets too big.
    """
    if expand is None:
        expand = prep.M <= 5000
    # the joint values are built into the solver as well as the positions: both in the key (two data sets that
    # share positions but not joint values must not share a solver)
    key = (
        prep.kin,
        prep.M,
        hashable(prep.y),
        hashable(prep.Q),
        hessian,
        opts.max_iter,
        opts.xtol,
        print_level,
        expand,
        _rows_key(prep),
        prep.rows is not None and prep.rows.robust is not None,
    )
    hit = _SOLVERS.get(key)
    if hit is not None:
        return hit
    fm, kin = prep.free_model, prep.kin
    N, M = fm.n_params, prep.M
    eta = ca.MX.sym("eta", N)
    pos = kin.mapped("position", M)(ca.DM(prep.Q.T), eta)  # 3 × M
    e = ca.reshape(ca.DM(prep.P.T) - pos, 3 * M, 1)
    e, p = _weighted_rows(prep, eta, e)
    f = 0.5 * ca.sumsqr(e)
    nlp = {"x": eta, "f": f, "p": p}
    o: dict[str, Any] = {
        "print_time": False,
        "expand": bool(expand),
        "ipopt": {
            "print_level": print_level,
            "max_iter": opts.max_iter,
            "tol": 1e-12,
            "acceptable_tol": 1e-10,
            "sb": "yes",
        },
    }
    if prep.rows is not None and prep.rows.robust is not None:
        # an IRLS round starts at the previous round's minimum, where a large weighted cost can put tol below
        # the rounding level: stop once the cost no longer moves (the shared test judges the point)
        o["ipopt"].update(acceptable_tol=1e-6, acceptable_iter=3, acceptable_obj_change_tol=1e-14)
    if hessian == "gauss-newton":
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", 0, 1)
        Je = ca.jacobian(e, eta)
        H = lam_f * ca.mtimes(Je.T, Je)
        o["hess_lag"] = ca.Function(
            "nlp_hess_l", [eta, p, lam_f, lam_g], [ca.triu(H)], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]
        )
    elif hessian != "exact":
        raise ValueError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
    solver = ca.nlpsol("calib_ipopt", "ipopt", nlp, o)
    if len(_SOLVERS) > 32:
        _SOLVERS.clear()
    _SOLVERS[key] = solver
    return solver


def _rows_key(prep: Prepared):
    """What of the rows is built into the solver: their layout and the measured rotations (weights are its p)."""
    if not rows_active(prep):
        return None
    rows = prep.rows
    assert rows is not None  # rows_active
    if rows.joint:
        assert rows.Rm is not None  # joint rows carry the measured rotations
        return ("joint", hashable(rows.Rm))
    return ("weighted",)


def _weighted_rows(prep: Prepared, eta, e):
    """The stacked rows of :mod:`.rows` as an MX expression, W_p e_pos then W_r log(R_predᵀR_m), and p.

    The weights are the NLP's parameter p (:func:`row_weights`), so the IRLS
    rounds of a robust fit, which change only weights, reuse one solver.
    """
    if not rows_active(prep):
        return e, ca.MX.sym("p", 0, 1)
    rows, M = prep.rows, prep.M
    assert rows is not None  # rows_active
    wp = ca.MX.sym("w_pos", 3 * M)
    e = wp * e
    if not rows.joint:
        return e, wp
    wr = ca.MX.sym("w_rot", 3 * M)
    f = prep.kin.rot_log_function("eta", jacobian=False).map(M)
    Rm_h = np.asarray(rows.Rm, float).transpose(1, 0, 2).reshape(3, 3 * M)
    phi = ca.reshape(f(ca.DM(prep.Q.T), eta, ca.DM(Rm_h)), 3 * M, 1)
    return ca.vertcat(e, wr * phi), ca.vertcat(wp, wr)


def row_weights(prep: Prepared) -> np.ndarray:
    """The value of the solver's parameter p: position row weights (ones if none), then rotation ones."""
    if not rows_active(prep):
        return np.zeros(0)
    rows = prep.rows
    assert rows is not None  # rows_active
    w = rows.pos_w()
    parts = [np.ones(3 * prep.M) if w is None else np.asarray(w, float)]
    if rows.joint:
        parts.append(np.asarray(rows.rot_w(), float))
    return np.concatenate(parts)


def hashable(a: np.ndarray) -> int:
    return hash(np.ascontiguousarray(a).tobytes())


def solve_ipopt(
    prep: Prepared, opts: Options, hessian: str = "exact", print_level: int = 0, expand: bool | None = None
):
    """Run IPOPT on a prepared problem (see :func:`build_ipopt` for ``expand``)."""
    if prep.setups:  # build_ipopt writes the tool point's rows symbolically from prep.P and prep.Tm
        raise ValueError(
            "ipopt takes tool positions and poses only, not measurement setups "
            f"({'; '.join(s.describe() for s in prep.setups)}): use two-step, varpro, standard or scipy-lm"
        )
    t_build = time.perf_counter()
    solver = build_ipopt(prep, opts, hessian, print_level, expand)
    t_build = time.perf_counter() - t_build
    t0 = time.perf_counter()
    try:
        sol = solver(x0=prep.eta0, p=row_weights(prep))
        eta = sol["x"].full().ravel()
    except RuntimeError as exc:  # Ipopt raises on evaluation errors (e.g. NaN)
        eta = prep.eta0.copy()
        stats: dict[str, Any] = {"return_status": f"error: {exc}", "iter_count": 0, "success": False}
    else:
        stats = solver.stats()
    dt = time.perf_counter() - t0
    rs = str(stats.get("return_status", "unknown"))
    ok = bool(stats.get("success", False)) or rs in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    if ok and np.all(np.isfinite(eta)):
        status, message = Status.CONVERGED, f"Ipopt: {rs}"
    elif not np.all(np.isfinite(eta)):
        status, message, eta = Status.NONFINITE, f"Ipopt: {rs} (non-finite result)", prep.eta0.copy()
    elif rs == "Maximum_Iterations_Exceeded":
        status, message = Status.MAX_ITER, f"Ipopt: {rs}"
    else:
        status, message = Status.FAILED, f"Ipopt: {rs}"
    irls = prep.rows is not None and prep.rows.robust is not None
    if status == Status.MAX_ITER or (irls and rs == "Solved_To_Acceptable_Level"):
        # Ipopt's tol (1e-12 on its scaled dual infeasibility) can lie below the rounding level of a large
        # weighted cost (IRLS rounds): it then idles at the minimum until max_iter, or (IRLS) stops at its
        # acceptable level. The shared first-order test decides, at its strict gtol
        st, _, opt = verify_optimality(prep, eta, Status.CONVERGED, message, opts)
        if st == Status.CONVERGED and opt <= opts.gtol:
            status, message = (
                Status.CONVERGED_GRAD,
                (
                    f"{message}, and first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} ≤ {opts.gtol:g}: a minimum "
                    "(Ipopt's own tol lies below the rounding level here)"
                ),
            )
        elif status != Status.MAX_ITER:
            status, message = Status.STALLED, f"{message}, but first-order optimality {opt:.2e} > {opts.gtol:g}"
    status, message, _ = verify_optimality(prep, eta, status, message, opts)
    it = int(stats.get("iter_count", 0))
    hist = []
    it_stats = stats.get("iterations") or {}
    for k, (obj, du) in enumerate(zip(it_stats.get("obj", []), it_stats.get("inf_du", []))):
        hist.append({"iteration": k, "cost": float(obj), "step_norm": float("nan"), "inf_du": float(du)})
    nfev = int(stats.get("n_call_nlp_f", 0))
    njev = int(stats.get("n_call_nlp_grad_f", 0))
    res = finish(
        prep,
        "ipopt",
        eta,
        status,
        message,
        it,
        hist,
        dt,
        nfev=nfev,
        njev=njev,
        options={"hessian": hessian, "expand": expand if expand is not None else prep.M <= 5000},
        extra={"return_status": rs},
    )
    res.timings["build_s"] = t_build
    return res

"""What every solver shares: the prepared problem, tolerances, rank checks,
divergence tests and result assembly (the analysis of a result — rank,
conditioning, uncertainty — lives in :mod:`casadical.analysis`; aliases here)."""

from __future__ import annotations

import math

import numpy as np

from ..analysis import (
    FitAnalysis,
    conditioning_at,  # noqa: F401 - alias
)
from ..conditioning import calibration_matrices, condition_numbers  # noqa: F401 - aliases
from ..evaluators.linalg import all_finite, min_norm_lstsq, optimality, optimality_gram, project_out  # noqa: F401
from ..model import RobotModel
from ..observations.rows import separable_pieces  # noqa: F401 - alias

# the problem layer moved to casadical.problem: these names stay importable from here
from ..problem import (  # noqa: F401
    CHI2_ITERS,
    CHI2_REMAINING,
    CHI2_TOL,
    DENSE_POSES,
    NEAR_RTOL,
    RANK_POSES,
    RANK_RTOL,
    Options,
    Prepared,
    StatisticalStop,
    _kinematics,
    _orientation_split,
    _plausible,
    check_measurements,
    check_options,
    length_scale,
    min_relative_sv,
    model_unidentifiable,
    orientation_only,
    prepare,
    random_configurations,
    underdetermined_message,
)
from ..result import CalibrationResult, Status
from ..uncertainty import result_uncertainty  # noqa: F401 - moved to the analysis layer; alias
from .rows import rows_active

__all__ = [
    "Options",
    "Prepared",
    "prepare",
    "random_configurations",
    "model_unidentifiable",
    "length_scale",
    "rank_at",
    "underdetermined_result",
    "check_options",
    "residual_floor",
    "step_scales",
    "optimality",
    "optimality_gram",
    "stop_test",
    "may_stop",
    "verify_optimality",
    "min_norm_lstsq",
    "finish",
    "result_uncertainty",
    "is_diverged",
    "nielsen_update",
    "RANK_RTOL",
    "separable_pieces",
    "project_out",
    "NEAR_RTOL",
    "CHI2_TOL",
    "CHI2_ITERS",
    "min_relative_sv",
    "StatisticalStop",
]


def nielsen_update(lam: float, nu: float, gain: float, accepted: bool) -> tuple[float, float]:
    """Levenberg–Marquardt damping update of Nielsen (1999): (λ, ν) after a trial step.

    Accepted (gain ratio > 0): λ ← λ·max(1/3, 1 − (2·min(gain, 1) − 1)³), ν ← 2;
    rejected: λ ← λ·ν, ν ← 2ν.
    """
    if accepted:
        return lam * max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3), 2.0
    return lam * nu, 2.0 * nu


#: a residual norm below this many ulps of the data's length scale (per √row) is rounding noise
RESIDUAL_FLOOR_ULPS = 1e4
#: ... and so is one below this fraction of it: measurement files carry ~10 significant digits
#: (casadical writes %.10g), so exact data read back from a file is exact only to ~1e-10 of its scale
RESIDUAL_FLOOR_REL = 1e-9


def residual_floor(prep: Prepared, eps: float | None = None, ulps: float = RESIDUAL_FLOOR_ULPS) -> float:
    """‖e‖ (mm) at which a residual is rounding noise of precision ``eps``: exact data, nothing left to fit."""
    hit = prep.caches.get("residual_floor")  # once per problem: ~6 µs of a 0.4 ms small solve otherwise
    key = (eps, ulps, prep.length_scale)  # (copies made by dataclasses.replace share the caches)
    if hit is not None and hit[0] is prep.P and hit[1] is prep.rows and hit[2] == key:
        return hit[3]
    value = _residual_floor(prep, eps, ulps)
    prep.caches["residual_floor"] = (prep.P, prep.rows, key, value)
    return value


def _residual_floor(prep: Prepared, eps: float | None, ulps: float) -> float:
    L = prep.extra.get("length_scale") or length_scale(prep.P)
    eps = np.finfo(float).eps if eps is None else eps
    scale, n = L, prep.y.size
    rows = prep.rows
    if rows is not None and rows_active(prep):  # weighted rows: residuals in units of σ
        w = rows.pos_w()
        scale = L * (float(np.max(w)) if w is not None and w.size else 1.0)
        if rows.joint and rows.sr is not None:
            wr = rows.rot_w()
            assert wr is not None  # rows.sr is set
            scale = max(scale, float(np.max(wr)))
            n *= 2
    return max(ulps * eps, RESIDUAL_FLOOR_REL) * scale * np.sqrt(max(n, 1))


def step_scales(model: RobotModel, prep: Prepared, which: str = "all") -> np.ndarray:
    """Scale of each parameter for the step test: 1 rad for rotations, L mm for translations."""
    L = prep.extra.get("length_scale") or length_scale(prep.P)
    if which == "rot":
        return np.ones(model.n_rot)
    is_rot = np.zeros(model.n_params, bool)
    is_rot[model.rot_index] = True
    return np.where(is_rot, 1.0, L)


def may_stop(opts: Options, step_scaled: float, dc: float, cost: float, opt: float | None) -> bool:
    """False where :func:`stop_test` (with ``opts``' tolerances) returns None for certain: the optimality above
    ``gtol``, the step above ``xtol`` and no small cost decrease — most iterations, decided in a few float
    comparisons (the loops skip the call then)."""
    return (
        (opt is not None and opt <= opts.gtol) or step_scaled <= opts.xtol or 0 <= dc <= opts.ftol * max(cost, 1e-300)
    )


def stop_test(
    prep: Prepared,
    opts: Options,
    it: int,
    step_scaled: float,
    dc: float,
    cost: float,
    opt: float | None,
    gtol: float | None = None,
    ftol: float | None = None,
    xtol: float | None = None,
    otol: float | None = None,
    floor: float | None = None,
    opt_new=None,
) -> tuple[str, str] | None:
    """The shared stopping decision after an accepted step; None to go on.

    ``step_scaled`` = ‖Δx ⊘ s‖ (:func:`step_scales`), ``dc`` the cost decrease
    of the step, ``cost`` the new cost, ``opt`` the first-order optimality
    measured at the start of the step (:func:`optimality`). Converged: the
    optimality test (``gtol``) holds; or a step/cost test holds with the
    residual at rounding level; or neither the step nor the cost move any
    more while the optimality is within ``otol`` (working precision); or
    the last relative cost decrease and the predicted remaining one (opt²)
    are both below ``ftol``. A tiny step without optimality within
    ``otol`` is a stall (not success).
    ``opt_new``, a callable giving the optimality at the new point, is
    called only when a step/cost test holds and ``opt`` (which lags one
    step behind) does not settle it.
    """
    gtol = opts.gtol if gtol is None else gtol
    ftol = opts.ftol if ftol is None else ftol
    xtol = opts.xtol if xtol is None else xtol
    otol = max(opts.otol if otol is None else otol, gtol)
    at_floor = math.sqrt(max(2.0 * cost, 0.0)) <= (residual_floor(prep) if floor is None else floor)
    small_step = step_scaled <= xtol
    small_cost = abs(dc) <= ftol * max(cost, 1e-300) if small_step else 0 <= dc <= ftol * max(cost, 1e-300)
    if opt is not None and opt <= gtol:
        return Status.CONVERGED_GRAD, (
            f"first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} ≤ {gtol:g} after {it} iterations"
        )
    if (small_step or small_cost) and at_floor:
        what = Status.CONVERGED_STEP if small_step else Status.CONVERGED_COST
        return what, (
            f"{'scaled step' if small_step else 'relative cost change'} below tolerance with the "
            f"residual at rounding level ({np.sqrt(2 * cost):.2e}) after {it} iterations"
        )
    if not small_step:
        if small_cost:  # the last decrease and the predicted remaining one (opt²) are both below ftol
            opt = opt_new() if opt_new is not None else opt
            if opt is not None and opt * opt <= ftol:
                return Status.CONVERGED_COST, (
                    f"relative cost change {abs(dc) / max(cost, 1e-300):.1e} and "
                    f"predicted further decrease {opt * opt:.1e} below {ftol:g} "
                    f"after {it} iterations"
                )
        return None
    if opt_new is not None:  # the optimality at the new point (``opt`` lags one step behind)
        opt = opt_new()
        if opt <= gtol:
            return Status.CONVERGED_GRAD, (
                f"first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} ≤ {gtol:g} after {it} iterations"
            )
    if opt is not None and opt <= otol:
        if small_cost:  # neither the parameters nor the cost move any more: working precision reached
            return Status.CONVERGED_STEP, (
                f"no further progress (scaled step {step_scaled:.2e}, relative cost "
                f"change {abs(dc) / max(cost, 1e-300):.1e}) at optimality {opt:.2e}, "
                f"after {it} iterations"
            )
        return None
    return Status.STALLED, (
        f"step ‖Δx‖ = {step_scaled:.2e} (scaled) below tolerance after {it} iterations "
        f"but first-order optimality {opt if opt is not None else float('nan'):.2e} "
        f"> {otol:g}: not a minimum (a better start, --method varpro, or fewer "
        "parameters may help)"
    )


def verify_optimality(
    prep: Prepared, eta_free: np.ndarray, status: str, message: str, opts: Options
) -> tuple[str, str, float]:
    """For external solvers (scipy, Ipopt): a claimed convergence must pass the optimality test."""
    if not status.startswith("converged") or not np.all(np.isfinite(eta_free)):
        return status, message, float("nan")
    if rows_active(prep):
        from .rows import residual_jacobian

        e, J = residual_jacobian(prep, eta_free)
    else:
        e, J = prep.jacobian(eta_free)
    opt = optimality(J, e)
    if opt <= max(opts.otol, opts.gtol) or np.linalg.norm(e) <= residual_floor(prep):
        return status, message, opt
    return (
        Status.STALLED,
        (f"{message}; but first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} > {opts.otol:g}: stopped short of a minimum"),
        opt,
    )


def is_diverged(cost: float, cost0: float, x: np.ndarray, opts: Options) -> str | None:
    """A reason string if the iteration has diverged, else None."""
    if not math.isfinite(cost) or not all_finite(x):  # math and a sum of a list: cheap on small solves
        return Status.NONFINITE
    if cost > opts.blowup * max(cost0, 1.0):
        return Status.DIVERGED
    return None


def layout(prep: Prepared) -> dict:
    """Per-problem constants of every solve, computed once per ``prep``: the free model's ``rot``
    and ``trans`` index arrays and ``n_params``, the model's ``names`` and ``units``
    (the model's properties rebuild their lists on each access, ~5 µs a time)."""
    hit = prep.extra.get("layout")
    if hit is not None and hit[0] is prep.free_model and hit[1] is prep.model:
        return hit[2]
    fm = prep.free_model
    lay = {
        "rot": fm.rot_index,
        "trans": fm.trans_index,
        "n_params": fm.n_params,
        "names": list(prep.model.names),
        "units": [e.unit for e in prep.model.parameters],
    }
    prep.extra["layout"] = (fm, prep.model, lay)
    return lay


def split_join(prep: Prepared, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """η of the free model from (r, t): :meth:`RobotModel.join` with the cached :func:`layout`."""
    lay = layout(prep)
    eta = np.empty(lay["n_params"])
    eta[lay["rot"]] = r
    eta[lay["trans"]] = t
    return eta


def finish(
    prep: Prepared,
    method: str,
    eta_free: np.ndarray,
    status: str,
    message: str,
    iterations: int,
    history: list[dict],
    t_solve: float,
    nfev: int = 0,
    njev: int = 0,
    options: dict | None = None,
    extra: dict | None = None,
    scaling: np.ndarray | None = None,
    conditioning: bool = True,
    cost: float | None = None,
) -> CalibrationResult:
    """Assemble a :class:`CalibrationResult` and attach its :class:`~casadical.analysis.FitAnalysis`.

    The result holds values; rank, condition numbers (at ``eta_free``, with
    ``scaling``; none if ``conditioning`` is False) and standard errors are
    computed by the analysis on first access.
    """
    lay = layout(prep)
    eta_full = prep.full_eta(eta_free)
    if cost is None:
        cost = prep.cost(eta_free) if np.all(np.isfinite(eta_free)) else float("nan")
    if status.startswith("converged") and not rows_active(prep):
        # a stationary point whose RMS error exceeds the workspace itself is a false minimum (e.g. from a
        # 1e15 mm start value): never a success
        rms, L = np.sqrt(2.0 * cost / max(prep.M, 1)), prep.extra.get("length_scale") or length_scale(prep.P)
        if not rms <= L:
            status, message = (
                Status.FAILED,
                (
                    f"{message}; but the RMS error {rms:.3g} mm exceeds the data's "
                    f"length scale {L:.3g} mm: a false minimum far from the data "
                    "(check the start values and units)"
                ),
            )
    success = status.startswith("converged")
    msgs = list(prep.messages)
    full_msg = message if not msgs else message + " | " + " | ".join(msgs)
    n_free = int(prep.free.sum())
    rows = prep.n_rows if prep.setups else 3 * prep.M  # a setup's rows (priors, sockets) count too
    res = CalibrationResult(
        n_free=n_free,
        dof=rows - n_free,
        redundancy=rows / n_free if n_free else float("nan"),
        method=method,
        success=success,
        status=status,
        message=full_msg,
        eta=eta_full,
        eta0=prep.eta0_full.copy(),
        names=list(lay["names"]),
        cost=cost,
        iterations=iterations,
        nfev=nfev,
        njev=njev,
        history=history,
        time_s=t_solve,
        timings={"setup_s": prep.setup_s, "solve_s": t_solve},
        fixed=list(prep.fixed),
        warnings=msgs,
        options=dict(options or {}),
        extra=dict(extra or {}),
        units=list(lay["units"]),
        fixed_user=list(prep.extra.get("fixed_user", [])),
        # with setups: their own poses (sockets, planes) and rows count too
        n_poses=prep.M + (sum(o.M for o in prep.observations if o.Q is not None) if prep.setups else 0),
        n_residuals=int(prep.n_rows) if prep.setups else int(prep.y.size) * (2 if _joint_rows(prep) else 1),
    )
    res.extra.setdefault("weighted_cost", bool(rows_active(prep)))  # cost in σ units, not mm²
    if prep.setups:  # what the rows are (the report's "residual rows"): kind → (rows, rows per sighting)
        kinds: dict[str, list[int]] = {}
        for o in prep.observations:
            k = kinds.setdefault(o.kind, [0, len(o.row_labels)])
            k[0] += int(o.n_rows)
        res.extra["rows_by_kind"] = {k: tuple(v) for k, v in kinds.items()}
    # rank, conditioning and uncertainty: computed on first access by the analysis layer (conditioning at
    # this eta; rank and uncertainty at the result's final eta, after an orientation step)
    res.analysis = FitAnalysis(prep, res, eta_free, scaling, conditioning)
    return res


def _joint_rows(prep: Prepared) -> bool:
    return prep.rows is not None and prep.rows.mode == "joint" and prep.rows.Rm is not None


def rank_at(prep: Prepared, eta_free: np.ndarray) -> int:
    """The rank (:func:`casadical.analysis.fit_rank`) of the rows ``prep`` fits, at ``eta_free``.

    The weighted stacked rows (σ, orientation rows) of the free parameters on
    the rank subset of poses: the definition of ``casadical identifiability``.
    """
    from types import SimpleNamespace
    from typing import cast

    from ..analysis import fit_rank

    # fit_rank reads eta and extra only: the namespace stands in for a result
    stand_in = SimpleNamespace(eta=prep.full_eta(np.asarray(eta_free, float)), extra={})
    return fit_rank(prep, cast(CalibrationResult, stand_in))


def underdetermined_result(prep: Prepared, method: str) -> CalibrationResult | None:
    """The result every solver returns, unsolved, when the poses cannot determine the parameters."""
    under = prep.extra.get("underdetermined")
    if not under:
        return None
    detail, msg = under
    return finish(
        prep, method, prep.eta0.copy(), f"{Status.UNDERDETERMINED}: {detail}", msg, 0, [], 0.0, conditioning=False
    )

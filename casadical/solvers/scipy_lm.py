"""``scipy.optimize.least_squares(method='lm')`` on the full problem — the
baseline a user would write by hand — with the CasADi Jacobian."""

from __future__ import annotations

import time

import numpy as np

from ..result import Status
from .common import Options, Prepared, finish, min_norm_lstsq, optimality, residual_floor, verify_optimality
from .robust import loss_rho
from .rows import residual_jacobian, rows_active

__all__ = ["solve_scipy_lm"]


def _fun_jac(prep: Prepared):
    """scipy's residual ``f = predicted − measured`` and its Jacobian (shared by one evaluation)."""
    kin, Q, y = prep.kin, prep.Q, prep.y
    cache: dict = {}
    weighted = rows_active(prep)

    def fun(x):
        if weighted:
            e, Je = residual_jacobian(prep, x)
            cache["x"], cache["J"] = x.copy(), -Je
            return -e
        p, J = kin.jacobian_batch(x, Q)
        cache["x"], cache["J"] = x.copy(), J
        return p - y

    def jac(x):
        if "x" in cache and np.array_equal(cache["x"], x):
            return cache["J"]
        return -residual_jacobian(prep, x)[1] if weighted else kin.jacobian_batch(x, Q)[1]

    return fun, jac


def _status(sol) -> tuple[str, str]:
    """casadical's status and message for ``least_squares``'s ``status``."""
    if sol.status > 0:
        codes = {1: Status.CONVERGED_GRAD, 2: Status.CONVERGED_COST, 3: Status.CONVERGED_STEP, 4: Status.CONVERGED}
        return codes.get(sol.status, Status.CONVERGED), f"scipy-lm: {sol.message}"
    if sol.status == 0:
        return Status.MAX_ITER, f"scipy-lm: {sol.message}"
    return Status.FAILED, f"scipy-lm: {sol.message}"


def solve_scipy_lm(prep: Prepared, opts: Options, x_scale="jac", loss: str = "linear", f_scale: float = 1.0):
    """Run MINPACK's Levenberg–Marquardt (via scipy) on a prepared problem.

    Parameters
    ----------
    x_scale : 'jac' or float or array
        Passed to ``least_squares`` (``'jac'`` = Moré's scaling, MINPACK's default).

    loss, f_scale : str, float
        A robust loss (scipy's own, per residual component; ``f_scale`` in
        the units of the weighted rows). MINPACK's lm takes only the linear
        loss, so a robust loss runs ``least_squares(method='trf')``.

    ``opts.max_iter`` bounds the residual evaluations (``max_nfev``), so
    scipy-lm never takes more iterations than the other solvers.
    """
    fun, jac = _fun_jac(prep)

    t0 = time.perf_counter()
    history = []
    robust = {} if loss == "linear" else {"loss": loss, "f_scale": float(f_scale)}
    try:
        from scipy.optimize import least_squares  # imported when used: ~0.7 s per CLI start otherwise

        # trf's step test (‖Δx‖ < xtol·(xtol + ‖x‖)) fires when its trust region collapses under a robust
        # loss: at xtol 1e-9 it stopped after 4 iterations, 300x off the optimum, so it gets a tenth of xtol
        xtol = opts.xtol * 0.1 if robust else opts.xtol
        kw = dict(
            jac=jac,
            method="trf" if robust else "lm",
            xtol=max(xtol, 1e-15),
            ftol=max(opts.ftol, 1e-15),
            gtol=max(opts.gtol, 1e-15),
            x_scale=x_scale,
            **robust,
        )
        budget = max(opts.max_iter, 1)
        sol = least_squares(fun, prep.eta0, max_nfev=budget, **kw)
        nfev, njev_tot, restarts = int(sol.nfev), int(sol.njev or 0), 0
        # a collapsed trust region is not a minimum: restart trf (a fresh radius) from where it stopped while
        # the robust optimality test fails and the evaluation budget lasts
        while robust and sol.status > 0 and restarts < ROBUST_RESTARTS and nfev < budget:
            opt = robust_optimality(sol.fun, jac(sol.x), loss, float(f_scale))
            if opt <= max(opts.otol, opts.gtol):
                break
            restarts += 1
            sol = least_squares(fun, sol.x, max_nfev=budget - nfev, **kw)
            nfev, njev_tot = nfev + int(sol.nfev), njev_tot + int(sol.njev or 0)
        polished = 0
        if robust and sol.status > 0 and np.all(np.isfinite(sol.x)):
            polished, n_eval = _polish(sol, fun, jac, loss, float(f_scale), opts.gtol, max(opts.otol, opts.gtol))
            nfev, njev_tot = nfev + n_eval, njev_tot + polished
    except (ValueError, np.linalg.LinAlgError) as exc:
        dt = time.perf_counter() - t0
        return finish(
            prep, "scipy-lm", prep.eta0.copy(), Status.FAILED, f"scipy least_squares failed: {exc}", 0, history, dt
        )
    dt = time.perf_counter() - t0
    eta = sol.x
    status, message = _status(sol)
    if not np.all(np.isfinite(eta)):
        status, message, eta = Status.NONFINITE, "non-finite result", prep.eta0.copy()
    opt = float("nan")
    if loss == "linear":
        status, message, opt = verify_optimality(prep, eta, status, message, opts)
    elif status.startswith("converged"):  # a robust loss has its own first-order test (scipy's cost)
        status, message, opt = _verify_robust(prep, sol, jac(sol.x), loss, float(f_scale), status, message, opts)
    if restarts:
        message += f" (trf restarted {restarts}× after its trust region collapsed short of a minimum)"
    if robust and polished:
        message += (
            f" (then {polished} Gauss–Newton step(s) of the √ρ'-weighted problem: trf's own step has a "
            "rounding floor near √eps under this loss)"
        )
    history.append({"iteration": nfev, "cost": float(sol.cost), "step_norm": float("nan"), "optimality": opt})
    return finish(
        prep,
        "scipy-lm",
        eta,
        status,
        message,
        njev_tot,
        history,
        dt,
        nfev=nfev,
        njev=njev_tot,
        options={"x_scale": x_scale, "loss": loss},
        cost=float(sol.cost) if eta is sol.x else None,
        extra={"trf_restarts": restarts, "polish_steps": polished} if robust else None,
    )


#: restarts of trf from its stopping point while the robust first-order test fails
ROBUST_RESTARTS = 20


def robust_optimality(f: np.ndarray, J: np.ndarray, loss: str, f_scale: float) -> float:
    """First-order optimality of scipy's robust cost ½ Σ f_s² ρ((fᵢ/f_s)²), relative like :func:`optimality`.

    Its gradient Jᵀ(ρ'·f) vanishes exactly where the least-squares problem
    with rows scaled by w = √ρ' is stationary, so the measure is
    ‖P_{wJ} (w f)‖ / ‖w f‖ (0 at a stationary point, ≤ 1).
    """
    _, d = loss_rho((np.asarray(f, float) / f_scale) ** 2, loss)
    w = np.sqrt(d)
    return optimality(w[:, None] * J, w * f)


#: at most this many Gauss–Newton steps finish a robust trf run whose first-order test still fails
POLISH_STEPS = 10
#: relative rounding of scipy's robust cost (measured ±2e-13 on the PUMA between points a rounding step apart)
COST_ROUNDING = 1e-12


def _robust_cost(f: np.ndarray, loss: str, f_scale: float) -> float:
    """scipy's robust cost ½ Σ f_s² ρ((fᵢ/f_s)²)."""
    return 0.5 * f_scale**2 * float(np.sum(loss_rho((f / f_scale) ** 2, loss)[0]))


def _polish(sol, fun, jac, loss: str, f_scale: float, gtol: float, otol: float) -> tuple[int, int]:
    """Gauss–Newton steps of the √ρ'-weighted problem from trf's end point until the first-order test holds.

    Only from a point within ``otol`` (trf near a minimum, at its own floor);
    a collapsed trust region far from one is left to the restarts and the test.

    Why trf stops short: scipy scales each row for a robust loss by ρ' + 2zρ''
    (Triggs), which is exactly 0 for Huber (and negative for Cauchy) beyond the
    kink; scipy clips it to eps, so those rows' residuals enter trf's step
    multiplied by ρ'/√eps (×1e5 here) and the step carries a rounding error
    of about eps·‖scaled residual‖ — a floor near √eps·‖outliers‖/‖w·e‖
    (1e-8…5e-8 on the PUMA with 5 % gross errors), straddling gtol = 1e-8,
    so *where* trf stops (and whether it passes) depended on the CPU. The
    weighted step below has the measure's own floor (~1e-12). A step is
    kept only if it lowers the measure and does not raise scipy's cost
    beyond the cost's rounding (:data:`COST_ROUNDING`). ``sol`` is updated in place;
    returns (steps taken, residual evaluations).
    """
    x, f = sol.x, sol.fun
    cost = _robust_cost(f, loss, f_scale)
    # near the minimum the decrease a step can bring (≈ opt²·cost: 1e-16 of it at gtol) is below the cost's own
    # rounding (measured ~2e-13 relative on the PUMA: residuals are differences of ~1 m positions), so a step
    # is kept when it lowers the first-order measure without raising the cost beyond that rounding
    slack = max(f.size * np.finfo(float).eps, COST_ROUNDING) * cost
    steps = evals = 0
    J = jac(x)
    opt = robust_optimality(f, J, loss, f_scale)
    if opt > otol:
        return 0, 0
    for _ in range(POLISH_STEPS):
        if opt <= gtol:
            break
        w = np.sqrt(loss_rho((f / f_scale) ** 2, loss)[1])
        dx, _ = min_norm_lstsq(w[:, None] * J, -w * f)
        for t in (1.0, 0.5, 0.25, 0.125):  # a short backtrack: the weights change along the step
            x_new = x + t * dx
            f_new = fun(x_new)
            evals += 1
            if not np.all(np.isfinite(f_new)):
                continue
            c_new, J_new = _robust_cost(f_new, loss, f_scale), jac(x_new)
            opt_new = robust_optimality(f_new, J_new, loss, f_scale)
            if c_new <= cost + slack and opt_new < opt:
                break
        else:
            break  # no step helps: leave the verdict to the first-order test
        x, f, cost, J, opt, steps = x_new, f_new, c_new, J_new, opt_new, steps + 1
    if steps:
        sol.x, sol.fun, sol.cost = x, f, cost
    return steps, evals


def _verify_robust(prep, sol, J, loss, f_scale, status, message, opts):
    """A robust trf run is a success only when the first-order test of its cost passes (``gtol``)."""
    opt = robust_optimality(sol.fun, J, loss, f_scale)
    if opt <= opts.gtol or np.linalg.norm(sol.fun) <= residual_floor(prep):
        return status, message, opt
    return (
        Status.STALLED,
        (
            f"{message}; but first-order optimality of the {loss} cost "
            f"‖P_wJ w·e‖/‖w·e‖ = {opt:.2e} > {opts.gtol:g}: stopped short of a minimum"
        ),
        opt,
    )

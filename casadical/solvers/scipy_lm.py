"""``scipy.optimize.least_squares(method='lm')`` on the full problem — the
baseline a user would write by hand — with the CasADi Jacobian."""

from __future__ import annotations

import time

import numpy as np

from ..result import Status
from .common import Options, Prepared, finish, verify_optimality
from .rows import residual_jacobian, rows_active

__all__ = ["solve_scipy_lm"]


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
    kin, Q, y = prep.kin, prep.Q, prep.y
    cache = {}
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

    t0 = time.perf_counter()
    history = []
    try:
        robust = {} if loss == "linear" else {"loss": loss, "f_scale": float(f_scale)}
        from scipy.optimize import least_squares  # imported when used: ~0.7 s per CLI start otherwise

        # trf's step test (‖Δx‖ < xtol·(xtol + ‖x‖)) fires when its trust region collapses under a robust
        # loss: at xtol 1e-9 it stopped after 4 iterations, 300x off the optimum, so it gets a tenth of xtol
        xtol = opts.xtol * 0.1 if robust else opts.xtol
        sol = least_squares(fun, prep.eta0, jac=jac, method="trf" if robust else "lm", xtol=max(xtol, 1e-15),
                            ftol=max(opts.ftol, 1e-15), gtol=max(opts.gtol, 1e-15),
                            max_nfev=max(opts.max_iter, 1), x_scale=x_scale, **robust)
    except (ValueError, np.linalg.LinAlgError) as exc:
        dt = time.perf_counter() - t0
        return finish(prep, "scipy-lm", prep.eta0.copy(), Status.FAILED, f"scipy least_squares failed: {exc}",
                      0, history, dt)
    dt = time.perf_counter() - t0
    eta = sol.x
    if not np.all(np.isfinite(eta)):
        status, message, eta = Status.NONFINITE, "non-finite result", prep.eta0.copy()
    elif sol.status > 0:
        status = {1: Status.CONVERGED_GRAD, 2: Status.CONVERGED_COST, 3: Status.CONVERGED_STEP,
                  4: Status.CONVERGED}.get(sol.status, Status.CONVERGED)
        message = f"scipy-lm: {sol.message}"
    elif sol.status == 0:
        status, message = Status.MAX_ITER, f"scipy-lm: {sol.message}"
    else:
        status, message = Status.FAILED, f"scipy-lm: {sol.message}"
    opt = float("nan")
    if loss == "linear":  # a robust loss has its own optimality; the least-squares one applies to linear only
        status, message, opt = verify_optimality(prep, eta, status, message, opts)
    history.append({"iteration": int(sol.nfev), "cost": float(sol.cost), "step_norm": float("nan"),
                    "optimality": opt})
    njev = int(sol.njev) if sol.njev is not None else 0
    return finish(prep, "scipy-lm", eta, status, message, njev, history, dt, nfev=int(sol.nfev), njev=njev,
                  options={"x_scale": x_scale, "loss": loss}, cost=float(sol.cost) if eta is sol.x else None)

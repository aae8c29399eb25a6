"""Robust estimation: losses by iteratively reweighted least squares, outlier flags.

The robust cost is ½ f² Σᵢ ρ(zᵢ), zᵢ = ‖eᵢ‖²/f², per pose i (its position
rows and, in joint mode, its orientation rows; e weighted by 1/σ when σ is
known), with scipy's losses

    linear   ρ(z) = z                      huber    ρ(z) = z (z ≤ 1), 2√z − 1
    soft_l1  ρ(z) = 2(√(1 + z) − 1)         cauchy   ρ(z) = ln(1 + z).

Its stationary points are those of the weighted least-squares problem with
weights wᵢ = ρ'(zᵢ) held fixed, so IRLS alternates a solve of the separable
(or any) solver with rows scaled by √wᵢ and a weight update, from the linear
fit, until the weights settle. Per pose, because a gross error (a
mis-seated target, a wrong pose) spoils a pose, not a coordinate.
``f_scale`` is in σ units when σ is given, in mm otherwise; without it,
f = 2.5 σ̂ with σ̂ = σ (given) or 1.4826·MAD of the residual components,
re-estimated each round.

Outlier flags (studentized residuals, a robust scale) are analysis, not solving: they live in
:mod:`casadical.analysis` (:func:`~casadical.analysis.flag_outliers`) and are re-exported here.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..analysis import (  # noqa: F401
    MAD_FLOOR,
    OUTLIER_THRESHOLD,
    TRUNCATED_MEAN,
    flag_outliers,
    pose_leverage,
    robust_scale,
    studentize,
)
from ..result import Status
from .rows import Rows, mad_sigma, weighted_residual, with_rows

__all__ = [
    "LOSSES",
    "normalize_loss",
    "loss_rho",
    "irls",
    "flag_outliers",
    "OUTLIER_THRESHOLD",
    "DEFAULT_F_SCALE",
    "pose_leverage",
    "studentize",
    "robust_scale",
    "TRUNCATED_MEAN",
]

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
#: default f_scale in σ units
DEFAULT_F_SCALE = 2.5


def normalize_loss(loss: str | None) -> str:
    """``soft-l1`` → ``soft_l1``; checks the name."""
    name = "linear" if loss is None else str(loss).lower().replace("-", "_")
    if name not in LOSSES:
        raise ValueError(f"loss must be one of linear, huber, soft_l1 (soft-l1), cauchy; got {loss!r}")
    return name


def loss_rho(z: np.ndarray, loss: str) -> tuple[np.ndarray, np.ndarray]:
    """ρ(z) and ρ'(z) of scipy's losses."""
    z = np.asarray(z, float)
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "huber":
        big = z > 1
        sq = np.sqrt(np.where(big, z, 1.0))
        return np.where(big, 2 * sq - 1, z), np.where(big, 1 / sq, 1.0)
    if loss == "soft_l1":
        s = np.sqrt(1 + z)
        return 2 * (s - 1), 1 / s
    if loss == "cauchy":
        return np.log1p(z), 1 / (1 + z)
    raise ValueError(f"unknown loss {loss!r}")


def _per_pose_sq(prep, eta_free: np.ndarray, base: Rows) -> tuple[np.ndarray, np.ndarray]:
    """Σ of squared weighted residuals per pose, and the position components (for MAD)."""
    p0 = with_rows(prep, replace(base, robust=None))
    e = weighted_residual(p0, eta_free)
    M = prep.M
    z = np.sum(e[: 3 * M].reshape(M, 3) ** 2, axis=1)
    if e.size > 3 * M:
        z = z + np.sum(e[3 * M :].reshape(M, 3) ** 2, axis=1)
    return z, e[: 3 * M]


def irls(prep, solve_one, loss: str, f_scale: float | None, max_outer: int = 100, tol: float = 1e-10):
    """Minimise the robust cost by IRLS around ``solve_one(prep) → CalibrationResult``."""
    if getattr(prep, "setups", None):  # the IRLS weights are per main pose
        raise ValueError(
            "robust losses (--loss) are not available with measurement setups (several targets, sockets, "
            "planes, priors) yet: use --loss linear, or --reject-outliers"
        )
    base = prep.rows if prep.rows is not None else Rows()
    res = solve_one(prep)
    first = res
    totals = {"iterations": res.iterations, "nfev": res.nfev, "njev": res.njev, "time_s": res.time_s}
    history = [{**h, "round": 0} for h in res.history]
    hist = []
    w = np.ones(prep.M)
    converged = False
    f = float("nan")
    for k in range(1, max_outer + 1):
        eta = res.eta[prep.free]
        z, ep = _per_pose_sq(prep, eta, base)
        if f_scale is not None:
            # σ units when σ is known; mm otherwise (weighted rows are in σ̂ units if σ was estimated)
            f = (
                float(f_scale)
                if (base.sigma_given or base.sp is None)
                else float(f_scale) * float(np.mean(1 / base.sp))
            )
        else:
            f = DEFAULT_F_SCALE * (1.0 if base.sigma_given or base.sp is not None else max(mad_sigma(ep), 1e-300))
        _, w_new = loss_rho(z / f**2, loss)
        dw = float(np.max(np.abs(w_new - w)))
        w = w_new
        hist.append({"round": k, "max_weight_change": dw, "n_downweighted": int(np.sum(w < 0.5))})
        if k > 1 and dw <= 1e-8:
            converged = True
            break
        eta_prev = res.eta.copy()
        pk = with_rows(prep, replace(base, robust=np.sqrt(w)), eta0_full=res.eta)
        res = solve_one(pk)
        for key in totals:
            totals[key] += getattr(res, key)
        history += [{**h, "round": k} for h in res.history]
        if not res.success:
            break
        if k > 1 and np.linalg.norm(res.eta - eta_prev) <= tol * (1 + np.linalg.norm(res.eta)):
            converged = True
            break
    # the report compares with the user's start and counts every round's work, not the last round's
    res.eta0 = first.eta0.copy()
    res.history = history
    for key, v in totals.items():
        setattr(res, key, v)
    z, _ = _per_pose_sq(prep, res.eta[prep.free], base)
    rho, w = loss_rho(z / f**2, loss)
    res.cost = 0.5 * f**2 * float(np.sum(rho))
    res.extra["robust"] = {
        "loss": loss,
        "f_scale": f,
        "rounds": len(hist),
        "converged": converged,
        "weights": w,
        "history": hist,
    }
    res.options["loss"] = loss
    msg = f"{loss} loss by IRLS: {len(hist)} rounds, f_scale {f:.4g}, {int(np.sum(w < 0.5))} poses down-weighted below 0.5"
    if not converged and res.success:
        res.success = False
        res.status = Status.MAX_ITER
        msg += f"; the weights did not settle in {max_outer} rounds"
    res.warnings.append(msg)
    res.message += " | " + msg
    return res

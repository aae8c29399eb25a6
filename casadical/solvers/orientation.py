"""Tool orientation after a position solve (Ives 1995, sec. 4.3).

The tool's rotational parameters do not affect positions; with orientation
data they are identified in a separate small standard (Gauss–Newton) step on
the rotational rows of eq. 2.6, every other parameter held at its solved value.
The rows are weighted as in the joint fit: 1/σ_rot per pose and axis when σ
is known (flags or CSV columns), times √w of the robust (IRLS) weights.
"""

from __future__ import annotations

import numpy as np

from ..result import CalibrationResult
from ..signals import checkpoint
from .common import Options, Prepared, _kinematics, min_norm_lstsq

__all__ = ["orientation_step"]


def orientation_step(prep: Prepared, res: CalibrationResult, opts: Options, max_iter: int = 50) -> CalibrationResult:
    """Identify ``prep.extra['orientation_params']`` from the measured rotations."""
    names = prep.extra.get("orientation_params", [])
    if not names or prep.Tm is None:
        return res
    model = prep.model.with_parameters(res.eta)
    sub = model.with_known([n for n in model.names if n not in names])
    kin = _kinematics(sub)
    x = sub.eta_nominal
    w = _rot_weights(prep)
    hist = []
    converged = False
    for it in range(1, max_iter + 1):
        checkpoint()  # a Ctrl-C swallowed inside a CasADi call (casadical.signals)
        e, Je = kin.pose_errors(x, prep.Q, prep.Tm)
        rows = np.arange(e.size).reshape(-1, 6)[:, 3:].ravel()  # rotational rows δφ
        er, Jr = (e[rows], Je[rows]) if w is None else (w * e[rows], w[:, None] * Je[rows])
        dx, _ = min_norm_lstsq(Jr, -er)
        x = x + dx
        hist.append({"iteration": it, "rot_cost": 0.5 * float(er @ er), "step_norm": float(np.linalg.norm(dx))})
        if np.linalg.norm(dx) <= 1e-12 * (1 + np.linalg.norm(x)):
            converged = True
            break
    e, _ = kin.pose_errors(x, prep.Q, prep.Tm)
    eta = res.eta.copy()
    for n, v in zip(sub.names, x):
        eta[prep.model.names.index(n)] = v
    res.eta = eta
    res.extra["orientation_step"] = {
        "params": list(names),
        "iterations": len(hist),
        "converged": converged,
        "weighted": w is not None,
        "history": hist,
        "rot_rms_rad": float(np.sqrt(np.mean(e.reshape(-1, 6)[:, 3:] ** 2))),
    }
    msg = (
        f"tool rotations {names} identified from orientation data in a separate "
        f"{'weighted ' if w is not None else ''}standard step ({len(hist)} iterations{'' if converged else ', not converged'})"
    )
    res.warnings.append(msg)
    res.message += " | " + msg
    if not converged:
        res.success = False
    return res


def _rot_weights(prep: Prepared) -> np.ndarray | None:
    """Weights (3M,) of the rotational rows: 1/σ_rot (if known) times the robust √w; None for unit weights."""
    rows = prep.rows
    if rows is None or (rows.sr is None and rows.robust is None):
        return None
    w = np.ones((prep.M, 3)) if rows.sr is None else 1.0 / np.broadcast_to(rows.sr, (prep.M, 3))
    if rows.robust is not None:
        w = w * rows.robust[:, None]
    return np.ascontiguousarray(w).ravel()

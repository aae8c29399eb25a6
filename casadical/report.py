"""Tables and text reports of calibration results (formatting lives apart from solving)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .data import Measurements
from .kinematics import Kinematics
from .model import RobotModel
from .result import CalibrationResult

__all__ = ["residual_table", "summary_table", "parameters_table", "format_result", "format_summary",
           "position_errors"]


def position_errors(kin: Kinematics, model: RobotModel, eta: np.ndarray, meas: Measurements) -> np.ndarray:
    """Measured − predicted positions (M, 3), mm."""
    return meas.p - kin.positions(eta, meas.q_internal(model))


def _rot_errors_deg(kin: Kinematics, model: RobotModel, eta: np.ndarray, meas: Measurements) -> np.ndarray:
    T = kin.fk_batch(eta, meas.q_internal(model))
    Rrel = np.einsum("mji,mjk->mik", T[:, :3, :3], meas.R)
    c = np.clip((np.trace(Rrel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(c))


def residual_table(results: list[CalibrationResult], model: RobotModel, kin: Kinematics,
                   sets: dict[str, Measurements]) -> pd.DataFrame:
    """Per-pose errors: method, set, pose, dx_mm, dy_mm, dz_mm, error_mm (and rot_error_deg)."""
    frames = []
    for res in results:
        for name, meas in sets.items():
            if meas is None:
                continue
            d = position_errors(kin, model, res.eta, meas)
            df = pd.DataFrame({"method": res.method, "set": name, "pose": meas.pose,
                               "dx_mm": d[:, 0], "dy_mm": d[:, 1], "dz_mm": d[:, 2],
                               "error_mm": np.linalg.norm(d, axis=1)})
            if meas.R is not None and model.has_orientation:
                df["rot_error_deg"] = _rot_errors_deg(kin, model, res.eta, meas)
            frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _stats(e: np.ndarray) -> tuple[float, float, float]:
    if e.size == 0:
        return (float("nan"),) * 3
    return float(e.mean()), float(np.sqrt(np.mean(e ** 2))), float(e.max())


def summary_table(results: list[CalibrationResult], residuals: pd.DataFrame) -> pd.DataFrame:
    """One row per result with the columns of ``summary.csv``."""
    rows = []
    for res in results:
        r = residuals[residuals["method"] == res.method] if len(residuals) else residuals
        cal = r[r["set"] == "calibration"]["error_mm"].to_numpy() if len(r) else np.array([])
        val = r[r["set"] == "validation"]["error_mm"].to_numpy() if len(r) else np.array([])
        cm, cr, cx = _stats(cal)
        vm, vr, vx = _stats(val)
        c = res.conditioning
        rows.append({
            "method": res.method, "scaling": res.options.get("scaling", "none"), "success": res.success,
            "status": res.status, "iterations": res.iterations, "cost_mm2": res.cost,
            "cal_mean_mm": cm, "cal_rms_mm": cr, "cal_max_mm": cx,
            "val_mean_mm": vm, "val_rms_mm": vr, "val_max_mm": vx,
            "cond_J": c.get("cond_J", np.nan), "cond_J_scaled": c.get("cond_J_scaled", np.nan),
            "cond_Jp": c.get("cond_Jp", np.nan), "cond_RB": c.get("cond_RB", np.nan),
            "cond_J_eig": c.get("cond_J_eig", np.nan), "cond_J_scaled_eig": c.get("cond_J_scaled_eig", np.nan),
            "cond_Jp_eig": c.get("cond_Jp_eig", np.nan), "cond_RB_eig": c.get("cond_RB_eig", np.nan),
            "nfev": res.nfev, "njev": res.njev, "time_s": res.time_s,
        })
    return pd.DataFrame(rows)


def parameters_table(model: RobotModel, results: list[CalibrationResult],
                     std_errors: dict[str, np.ndarray] | None = None) -> pd.DataFrame:
    """``parameters.csv``: name, kind, axis, unit, nominal, estimate, change[, std_error], in file units.

    With several results the estimate/change/std_error columns get a
    ``_<method>`` suffix.
    """
    params = model.parameters
    df = pd.DataFrame({
        "name": [e.name for e in params],
        "kind": ["rotation" if e.kind == "R" else "translation" for e in params],
        "axis": [e.axis.lower() for e in params],
        "unit": [e.unit for e in params],
        "nominal": [e.value for e in params],
    })
    multi = len(results) > 1
    for res in results:
        sfx = f"_{res.method}" if multi else ""
        est = model.eta_to_file_units(res.eta)
        df[f"estimate{sfx}"] = est
        df[f"change{sfx}"] = est - df["nominal"].to_numpy()
        if std_errors and res.method in std_errors:
            df[f"std_error{sfx}"] = std_errors[res.method]
        df[f"status{sfx}"] = ["fixed" if n in res.fixed else "identified" for n in model.names]
    return df


def format_result(res: CalibrationResult) -> str:
    """A few lines describing one result."""
    lines = [f"{res.method}: {'converged' if res.success else 'NOT CONVERGED'} — {res.status}",
             f"  iterations {res.iterations}, cost ½‖e‖² = {res.cost:.6g} mm², time {res.time_s * 1e3:.1f} ms"]
    c = res.conditioning
    if c:
        lines.append("  cond (σmax/σmin): J {:.4g}, J scaled {:.4g}, J_p {:.4g}, R_B {:.4g}".format(
            c.get("cond_J", np.nan), c.get("cond_J_scaled", np.nan), c.get("cond_Jp", np.nan), c.get("cond_RB", np.nan)))
    for w in res.warnings:
        lines.append(f"  note: {w}")
    if not res.success:
        lines.append(f"  message: {res.message}")
    return "\n".join(lines)


def format_summary(summary: pd.DataFrame) -> str:
    cols = ["method", "success", "iterations", "cost_mm2", "cal_rms_mm", "val_mean_mm", "val_max_mm", "time_s"]
    cols = [c for c in cols if c in summary]
    return summary[cols].to_string(index=False, float_format=lambda v: f"{v:.6g}")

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


def _rot_errors(kin: Kinematics, model: RobotModel, eta: np.ndarray, meas: Measurements) -> np.ndarray:
    """Rotation residuals log(R_predᵀR_meas) (M, 3), rad."""
    from .rotations import so3_log
    T = kin.fk_batch(eta, meas.q_internal(model))
    return so3_log(T[:, :3, :3], meas.R)


def _sigma_rows(meas: Measurements, sigma_pos: float | None, sigma_rot: float | None):
    sp = np.full((meas.M, 3), sigma_pos) if sigma_pos is not None else meas.sigma_pos
    sr = np.full((meas.M, 3), sigma_rot) if sigma_rot is not None else meas.sigma_rot
    return sp, (None if sr is None else np.radians(sr))


def residual_table(results: list[CalibrationResult], model: RobotModel, kin: Kinematics,
                   sets: dict[str, Measurements], sigma_pos: float | None = None,
                   sigma_rot: float | None = None) -> pd.DataFrame:
    """Per-pose errors: method, set, pose, dx_mm, dy_mm, dz_mm, error_mm, outlier (and rot_error_deg).

    ``rot_error_deg`` is the geodesic angle of R_predᵀR_meas (atan2, accurate
    near zero), present when the set has rotations and they were used (or the
    model marks them as measured). ``outlier``: ‖e‖/σ̂ > √χ²₃(0.999) per pose
    (:func:`casadical.solvers.robust.flag_outliers`), σ̂ = σ (flags ``sigma_pos`` mm /
    ``sigma_rot`` deg or the set's sigma columns) else 1.4826·MAD; for the
    calibration set the flags of the fit itself.
    """
    from .solvers.robust import flag_outliers

    frames = []
    for res in results:
        use_rot = res.extra.get("orientation", "none") != "none" or model.has_orientation
        for name, meas in sets.items():
            if meas is None:
                continue
            d = position_errors(kin, model, res.eta, meas)
            df = pd.DataFrame({"method": res.method, "set": name, "pose": meas.pose,
                               "dx_mm": d[:, 0], "dy_mm": d[:, 1], "dz_mm": d[:, 2],
                               "error_mm": np.linalg.norm(d, axis=1)})
            er = _rot_errors(kin, model, res.eta, meas) if (meas.R is not None and use_rot) else None
            if er is not None:
                df["rot_error_deg"] = np.degrees(np.linalg.norm(er, axis=1))  # = geodesic angle (atan2)
            flags = res.extra.get("outliers") if name == "calibration" else None
            if flags is None or len(flags) != meas.M:
                sp, sr = _sigma_rows(meas, sigma_pos, sigma_rot)
                flags, _ = flag_outliers(d, er, sp, sr if er is not None else None)
            df["outlier"] = np.asarray(flags, bool)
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
        rot = {}
        for sname, key in (("calibration", "cal"), ("validation", "val")):
            col = r[r["set"] == sname]["rot_error_deg"].dropna().to_numpy() if "rot_error_deg" in r else np.array([])
            mean, _, mx = _stats(col)
            rot[f"{key}_rot_mean_deg"], rot[f"{key}_rot_max_deg"] = mean, mx
        n_out = int(r[r["set"] == "calibration"]["outlier"].sum()) if "outlier" in r else 0
        c = res.conditioning
        rows.append({
            "method": res.method, "scaling": res.options.get("scaling", "none"), "success": res.success,
            "status": res.status, "iterations": res.iterations, "cost_mm2": res.cost,
            "cal_mean_mm": cm, "cal_rms_mm": cr, "cal_max_mm": cx,
            "val_mean_mm": vm, "val_rms_mm": vr, "val_max_mm": vx, **rot,
            "orientation": res.extra.get("orientation", "none"), "loss": res.options.get("loss", "linear"),
            "chi2_per_dof": res.extra.get("chi2_per_dof", np.nan), "n_outliers": n_out,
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

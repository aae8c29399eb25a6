"""Sec. 2.2 "more poses than parameters average out measurement error": validation error against pose count.

* PUMA 560 (Lei's CMM data): random subsets of the 24 calibration poses,
  calibrated with the two-step method from the nominal model, validated on
  the 23 measured validation poses (``val_mean_mm``: mean |measured −
  predicted|, which keeps the CMM's error and the unmodelled errors).
* Synthetic GMF SR-110 (the thesis's sec. 5.1 robot, uniform ±0.2 mm noise):
  new data sets of each size, validated against the exact model on 1000
  fresh poses (``val_mean_mm``: mean distance between the calibrated and the
  true model's positions — the model error itself).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from ..kinematics import Kinematics
from ..problems import gmf_theoretical, puma560
from ..synthetic import random_joint_angles
from .claims import Claim, verdict
from .common import quiet_calibrate
from .config import ReproduceConfig, Reproduction
from .render import g, md_table

__all__ = ["pose_count_study", "pose_count_summary", "pose_count_claims", "render_pose_count"]

SYN_NOISE_MM, SYN_FRESH = 0.2, 1000


def _puma_rows(cfg: ReproduceConfig, progress: Callable[[str], None]) -> list[dict]:
    pu = puma560()
    kin = Kinematics(pu.model)
    val = pu.validation
    assert val is not None and val.p is not None and pu.data.pose is not None  # the PUMA problem's measured sets
    Qv = val.q_internal(pu.model)
    rows = []
    for n in cfg.pose_counts_puma:
        reps = 1 if n >= pu.data.M else cfg.pose_subsets
        progress(f"  pose count: puma560, {n} poses × {reps}")
        for k in range(reps):
            idx = np.sort(np.random.default_rng(1000 * n + k).choice(pu.data.M, n, replace=False))
            res = quiet_calibrate(pu.model, pu.data.subset(idx), "two-step")
            e = np.linalg.norm(val.p - kin.positions(res.eta, Qv), axis=1)
            rows.append(
                {
                    "robot": "puma560",
                    "poses": int(n),
                    "replicate": k,
                    "converged": bool(res.success),
                    "iterations": int(res.iterations),
                    "val_mean_mm": float(e.mean()),
                    "val_max_mm": float(e.max()),
                    "validation": "23 measured validation poses",
                    "subset": " ".join(str(int(p)) for p in pu.data.pose[idx]),
                }
            )
    return rows


def _synthetic_rows(cfg: ReproduceConfig, progress: Callable[[str], None]) -> list[dict]:
    rows = []
    for n in cfg.pose_counts_synthetic:
        progress(f"  pose count: gmf_sr110 synthetic, {n} poses × {cfg.pose_subsets}")
        for k in range(cfg.pose_subsets):
            p = gmf_theoretical(n, seed=5000 + 100 * k + n, noise_mm=SYN_NOISE_MM)
            kin = Kinematics(p.model)
            assert p.true_model is not None and p.eta_true is not None  # a simulated problem: the truth is known
            Q = p.model.joints_to_internal(random_joint_angles(p.true_model, SYN_FRESH, np.random.default_rng(k)))
            res = quiet_calibrate(p.model, p.data, "two-step")
            e = np.linalg.norm(kin.positions(res.eta, Q) - kin.positions(p.eta_true, Q), axis=1)
            rows.append(
                {
                    "robot": "gmf_sr110 (synthetic)",
                    "poses": int(n),
                    "replicate": k,
                    "converged": bool(res.success),
                    "iterations": int(res.iterations),
                    "val_mean_mm": float(e.mean()),
                    "val_max_mm": float(e.max()),
                    "validation": f"exact model, {SYN_FRESH} fresh poses",
                    "subset": "",
                }
            )
    return rows


def pose_count_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> pd.DataFrame:
    """One row per calibration (``pose_count_study.csv``: robot, poses, replicate, val_mean_mm, …)."""
    return pd.DataFrame(_puma_rows(cfg, progress) + _synthetic_rows(cfg, progress))


def pose_count_summary(df: pd.DataFrame) -> pd.DataFrame:
    """Mean and median of the validation error per robot and pose count (``pose_count_summary.csv``)."""
    s = (
        df.groupby(["robot", "poses"], sort=False)
        .agg(
            calibrations=("val_mean_mm", "size"),
            converged=("converged", "sum"),
            val_mean_mm=("val_mean_mm", "mean"),
            val_median_mm=("val_mean_mm", "median"),
            val_max_mm=("val_max_mm", "mean"),
        )
        .reset_index()
    )
    return s


def _slope(grp: pd.DataFrame) -> float:
    """Log-log slope of the mean validation error against the pose count (least squares)."""
    return float(np.polyfit(np.log(grp.poses), np.log(grp.val_mean_mm), 1)[0]) if len(grp) > 1 else float("nan")


def pose_count_claims(rep: Reproduction) -> list[Claim]:
    """Sec. 2.2: more poses average out measurement error."""
    s = rep.tables["pose_count_summary"]
    parts, falls = [], []
    for robot, grp in s.groupby("robot", sort=False):
        grp = grp.sort_values("poses")
        v = grp.val_mean_mm.to_numpy()
        falls.append(bool(v[-1] <= v.min() and _slope(grp) < 0))
        parts.append(
            f"{robot}: {g(v[0], 3)} mm at {int(grp.poses.iloc[0])} poses → {g(v[-1], 3)} mm at "
            f"{int(grp.poses.iloc[-1])} (log-log slope {g(_slope(grp), 2)})"
        )
    return [
        Claim(
            "more-poses",
            "2.2",
            "measuring more poses than parameters averages out measurement error",
            "more poses, less error",
            "; ".join(parts),
            verdict(all(falls), partly=any(falls)),
            "the mean validation error falls with the pose count on both robots (on the PUMA it levels off "
            "where the errors the model cannot represent dominate)"
            if all(falls)
            else "the validation error does not fall with the pose count on every robot",
        )
    ]


def render_pose_count(rep: Reproduction) -> list[str]:
    """The pose-count section of REPORT.md (lines)."""
    s = rep.tables["pose_count_summary"]
    syn = s[s.robot != "puma560"]
    return [
        "## More poses average out error, sec. 2.2 (`pose_count_study.csv`, `pose_count_summary.csv`)",
        "",
        "Two-step calibrations on random subsets of the PUMA's 24 calibration poses (validated on its 23 "
        f"measured validation poses) and on synthetic GMF data with uniform ±{SYN_NOISE_MM:g} mm noise (validated "
        f"against the exact model on {SYN_FRESH} fresh poses). The minimum is 9 poses for 27 parameters.",
        "",
        md_table(
            s,
            ["robot", "poses", "calibrations", "converged", "val_mean_mm", "val_median_mm", "val_max_mm"],
            ["robot", "poses", "calibrations", "converged", "mean val. error (mm)", "median (mm)", "mean of max. (mm)"],
        ),
        "",
        "On the PUMA the error levels off near the part the geometric model cannot represent; on the synthetic "
        "robot, whose model is exact, it keeps falling — from 30 poses on with a log-log slope of "
        f"{g(_slope(syn[syn.poses >= 30]), 2)}, near the −0.5 of averaging (1/√M).",
        "",
    ]

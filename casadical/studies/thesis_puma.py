"""Sec. 5.2: the PUMA 560 with Lei's CMM data — validation, Figure 2, stopping points."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..kinematics import Kinematics
from ..problems import puma560
from ..result import CalibrationResult
from .claims import Claim, verdict
from .common import CMM_ACCURACY_MM, METHOD_SPECS, THESIS, quiet_calibrate
from .config import ReproduceConfig, Reproduction
from .render import g, md_table, t

__all__ = ["puma_study", "plot_figure2", "stopping_facts", "puma_claims", "render_puma"]


def _summary_rows(
    pu, kin: Kinematics, results: dict[str, CalibrationResult], val: pd.DataFrame, preds: dict[str, np.ndarray]
) -> pd.DataFrame:
    Qc = pu.data.q_internal(pu.model)
    e_ref = val[val.method == "two-step"]["error_mm"].to_numpy()
    variants = {s.label: s.variant for s in METHOD_SPECS}
    rows = []
    for label in ["nominal"] + [s.label for s in METHOD_SPECS]:
        e = val[val.method == label]["error_mm"].to_numpy()
        res = results.get(label)
        cal = np.linalg.norm(pu.data.p - kin.positions(res.eta if res else pu.model.eta_nominal, Qc), axis=1)
        rows.append(
            {
                "method": label,
                "variant": variants.get(label, "-"),
                "solver": res.method if res else "-",
                "converged": bool(res.success) if res else False,
                "status": res.status if res else "uncalibrated",
                "iterations": int(res.iterations) if res else 0,
                "cost_mm2": float(res.cost) if res else 0.5 * float(np.sum(cal**2)),
                "cal_mean_mm": float(cal.mean()),
                "cal_max_mm": float(cal.max()),
                "val_mean_mm": float(e.mean()),
                "val_rms_mm": float(np.sqrt(np.mean(e**2))),
                "val_max_mm": float(e.max()),
                "val_mean_minus_two_step_mm": float(e.mean() - e_ref.mean()),
                "max_pose_pred_diff_two_step_mm": float(
                    np.max(np.linalg.norm(preds[label] - preds["two-step"], axis=1))
                ),
            }
        )
    return pd.DataFrame(rows)


def puma_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Sec. 5.2: calibrate on ``calibration.csv`` with every method, validate on ``validation.csv``.

    Returns
    -------
    dict
        ``validation`` (per-pose errors, one row per pose × method including
        ``nominal``), ``summary`` (one row per method), ``stopping`` (validation
        error after k iterations of standard and two-step), ``results``,
        ``problem``.
    """
    pu = puma560()
    kin = Kinematics(pu.model)
    val = pu.validation
    assert val is not None and val.p is not None and val.pose is not None  # the PUMA problem's measured set
    Pv, pose_v = val.p, val.pose
    Qv = val.q_internal(pu.model)
    results: dict[str, CalibrationResult] = {}
    for spec in METHOD_SPECS:
        progress(f"  PUMA: {spec.label}")
        results[spec.label] = quiet_calibrate(pu.model, pu.data, spec.method, **spec.options)

    def val_err(eta):
        d = Pv - kin.positions(eta, Qv)
        return d, np.linalg.norm(d, axis=1)

    rows, preds = [], {}
    for label, eta in [("nominal", pu.model.eta_nominal)] + [(s.label, results[s.label].eta) for s in METHOD_SPECS]:
        d, e = val_err(eta)
        preds[label] = Pv - d
        for k in range(val.M):
            rows.append(
                {
                    "pose": int(pose_v[k]),
                    "method": label,
                    "dx_mm": d[k, 0],
                    "dy_mm": d[k, 1],
                    "dz_mm": d[k, 2],
                    "error_mm": e[k],
                }
            )
    val = pd.DataFrame(rows)
    summary = _summary_rows(pu, kin, results, val, preds)
    stop = []
    for k in range(1, cfg.stopping_iters + 1):
        for label in ("standard", "two-step"):
            spec = next(s for s in METHOD_SPECS if s.label == label)
            r = quiet_calibrate(pu.model, pu.data, spec.method, max_iter=k, **spec.options)
            _, e = val_err(r.eta)
            stop.append(
                {
                    "method": label,
                    "iterations": k,
                    "cost_mm2": float(r.cost),
                    "val_mean_mm": float(e.mean()),
                    "val_max_mm": float(e.max()),
                }
            )
    return {"validation": val, "summary": summary, "stopping": pd.DataFrame(stop), "results": results, "problem": pu}


def plot_figure2(validation: pd.DataFrame, path: str | Path) -> Path:
    """The thesis's Figure 2: per-pose validation error, standard vs new method.

    Grouped bars per validation pose, each method's mean as a horizontal
    line, the CMM's 0.1 mm accuracy as a reference line and the nominal
    (uncalibrated) model's errors in an inset.

    Parameters
    ----------
    validation : DataFrame
        ``puma_validation_errors.csv`` (needs methods ``standard``,
        ``two-step`` and ``nominal``).
    path : path-like
        PNG to write.

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    std = validation[validation.method == "standard"].sort_values("pose")
    new = validation[validation.method == "two-step"].sort_values("pose")
    nom = validation[validation.method == "nominal"].sort_values("pose")
    poses = std["pose"].to_numpy()
    x = np.arange(len(poses))
    w = 0.4
    c_std, c_new = "#3B6FB6", "#E08A2E"
    fig, ax = plt.subplots(figsize=(11.5, 5.4), dpi=130)
    e_s, e_n = std["error_mm"].to_numpy(), new["error_mm"].to_numpy()
    ax.bar(x - w / 2, e_s, w, color=c_std, label="standard method (sec. 2.3)")
    ax.bar(x + w / 2, e_n, w, color=c_new, label="new method (two-step, sec. 4)")
    ax.axhline(e_s.mean(), color=c_std, ls="--", lw=1.6, label=f"mean, standard: {e_s.mean():.3f} mm")
    ax.axhline(e_n.mean(), color=c_new, ls=(0, (2, 3)), lw=1.6, label=f"mean, new: {e_n.mean():.3f} mm")
    ax.axhline(CMM_ACCURACY_MM, color="0.25", ls=":", lw=1.6, label=f"CMM accuracy {CMM_ACCURACY_MM:g} mm")
    ymax = max(e_s.max(), e_n.max())
    ax.set_ylim(0, ymax * 1.85)
    ax.set_xlim(-0.7, len(x) - 0.3)
    ax.set_xticks(x, [str(p) for p in poses])
    ax.set_xlabel("validation pose (appendix C, second half of the data)")
    ax.set_ylabel("position error |p_measured − p_predicted| (mm)")
    diff = float(np.max(np.abs(e_s - e_n)))
    ax.set_title(
        "Figure 2 (reconstructed): PUMA 560 validation errors, standard vs new method\n"
        "calibrated on the first half of the data (24 poses); "
        f"largest per-pose difference between the methods {diff:.1e} mm",
        fontsize=11,
    )
    h, lab = ax.get_legend_handles_labels()
    order = [lab.index(x) for x in lab if not x.startswith(("mean", "CMM"))] + [
        lab.index(x) for x in lab if x.startswith(("mean", "CMM"))
    ]
    ax.legend([h[i] for i in order], [lab[i] for i in order], loc="upper left", fontsize=9, frameon=True)
    ax.grid(axis="y", color="0.9", lw=0.8)
    ax.set_axisbelow(True)
    ins = ax.inset_axes((0.60, 0.60, 0.385, 0.34))
    e_nom = nom["error_mm"].to_numpy()
    ins.bar(x, e_nom, 0.7, color="0.6")
    ins.axhline(e_nom.mean(), color="0.2", ls="--", lw=1.0)
    ins.set_title(f"nominal (uncalibrated) model: mean {e_nom.mean():.1f} mm", fontsize=8.5)
    ins.set_ylabel("error (mm)", fontsize=8)
    ins.set_xticks(x[::2], [str(p) for p in poses[::2]], fontsize=7)
    ins.tick_params(axis="y", labelsize=7)
    ins.set_ylim(0, e_nom.max() * 1.15)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def stopping_facts(rep: Reproduction) -> None:
    """Where early stopping makes the two methods differ, and in whose favour (into ``rep.facts``)."""
    F = rep.facts
    stop, summ = rep.tables["puma_stopping"], rep.tables["puma_summary"].set_index("method")
    piv = stop.pivot(index="iterations", columns="method", values="val_mean_mm")
    diff = piv["standard"] - piv["two-step"]
    d = diff.abs()
    F["stop_k_at_max"] = int(d.idxmax())
    F["stop_diff_at_max"] = float(diff.loc[d.idxmax()])
    k_near = int((d - THESIS["puma_std_better_mm"]).abs().idxmin())
    F["stop_k_near"] = k_near
    F["stop_diff_near"] = float(diff.loc[k_near])
    ks = list(d.index)
    F["stop_k_below_001"] = next((k for k in ks if bool((d.loc[k:] < 1e-3).all())), int(max(ks)))
    # every pair of stopping points (k_standard, k_two_step), k >= 2, and the converged runs
    s_std = list(piv["standard"].loc[2:]) + [float(summ.loc["standard", "val_mean_mm"])]
    s_new = list(piv["two-step"].loc[2:]) + [float(summ.loc["two-step", "val_mean_mm"])]
    F["stop_std_better_max"] = float(max(b - a for a in s_std for b in s_new))
    F["stop_new_better_max"] = float(max(a - b for a in s_std for b in s_new))
    F["stop_favours"] = "the new method" if F["stop_diff_near"] > 0 else "the standard method"


def puma_claims(rep: Reproduction) -> list[Claim]:
    """Claims of sec. 5.2 and 6 about the PUMA's validation errors."""
    F = rep.facts
    summ = rep.tables["puma_summary"].set_index("method")
    methods = [s.label for s in METHOD_SPECS]
    d = float(summ.loc["standard", "val_mean_mm"] - summ.loc["two-step", "val_mean_mm"])
    mx = float(summ.loc[methods, "max_pose_pred_diff_two_step_mm"].max())
    vm, vx = float(summ.loc["two-step", "val_mean_mm"]), float(summ.loc["two-step", "val_max_mm"])
    ms = [float(summ.loc[m, "val_mean_mm"]) for m in methods]
    favour = F["stop_favours"]
    return [
        Claim(
            "puma-standard-better",
            "5.2",
            "the standard method's average validation error is less than 0.02 mm better than the new method's",
            f"< {t(THESIS['puma_std_better_mm'])} mm better",
            f"standard − two-step = {g(d, 2)} mm at convergence; stopped after {F['stop_k_near']} iterations "
            f"{g(F['stop_diff_near'], 2)} mm (positive: standard worse); over all pairs of stopping points ≥ 2 "
            f"the standard method is better by at most {g(F['stop_std_better_max'], 2)} mm, the new one by up to "
            f"{g(F['stop_new_better_max'], 2)} mm",
            "partly",
            f"the size (< 0.02 mm) holds, the sign does not: equal at convergence, and early stopping favours {favour}",
        ),
        Claim(
            "puma-per-pose-diff",
            "5.2",
            "per-pose differences between the methods are well below the CMM accuracy",
            f"< {t(CMM_ACCURACY_MM)} mm",
            f"max per-pose prediction difference {g(mx, 2)} mm",
            verdict(mx < CMM_ACCURACY_MM),
            "same minimiser",
        ),
        Claim(
            "puma-below-cmm",
            "5.2 (literal reading)",
            '"the difference between each calculated and measured pose was well below the CMM accuracy"',
            f"< {t(CMM_ACCURACY_MM)} mm",
            f"validation error {g(vm)} mm mean, {g(vx)} mm max (calibration mean "
            f"{g(summ.loc['two-step', 'cal_mean_mm'])} mm)",
            verdict(vx < CMM_ACCURACY_MM),
            "even the calibration poses keep more than the CMM accuracy: non-geometric errors remain (Figure 2, "
            "which would show the intended reading, is lost)",
        ),
        Claim(
            "no-accuracy-difference",
            "6",
            "no significant difference in accuracy between the methods",
            "none significant",
            f"validation means {g(min(ms))}–{g(max(ms))} mm over {len(methods)} methods",
            verdict(max(ms) - min(ms) < 1e-3),
            "same minimiser",
        ),
    ]


def _stopping_table(stop: pd.DataFrame) -> str:
    piv = stop.pivot(index="iterations", columns="method", values="val_mean_mm").reset_index()
    piv["difference_mm"] = piv["standard"] - piv["two-step"]
    cpiv = stop.pivot(index="iterations", columns="method", values="cost_mm2").reset_index()
    piv["cost_standard"], piv["cost_two_step"] = cpiv["standard"], cpiv["two-step"]
    return md_table(
        piv,
        ["iterations", "cost_standard", "standard", "cost_two_step", "two-step", "difference_mm"],
        [
            "k",
            "standard: cost (mm²)",
            "standard: val. mean (mm)",
            "two-step: cost (mm²)",
            "two-step: val. mean (mm)",
            "standard − two-step (mm)",
        ],
        fmt={"iterations": lambda v: str(int(v))},
    )


def render_puma(rep: Reproduction) -> list[str]:
    """Section 5.2 of REPORT.md (lines)."""
    F = rep.facts
    summ = rep.tables["puma_summary"]
    s_idx = summ.set_index("method")
    return [
        "## 5.2 PUMA 560 with real measurements (`puma_validation_errors.csv`, `puma_summary.csv`)",
        "",
        "Calibrated on `problems/puma560/calibration.csv` (24 poses, appendix C, first half) from the nominal B.3 "
        "model, validated on `validation.csv` (23 poses, second half); error = length of the translation part of "
        "eq. 2.6 (measured − predicted position).",
        "",
        md_table(
            summ,
            [
                "method",
                "converged",
                "iterations",
                "cost_mm2",
                "cal_mean_mm",
                "val_mean_mm",
                "val_max_mm",
                "val_mean_minus_two_step_mm",
                "max_pose_pred_diff_two_step_mm",
            ],
            [
                "method",
                "converged",
                "iterations",
                "cost (mm²)",
                "calibration mean (mm)",
                "validation mean (mm)",
                "validation max (mm)",
                "mean − two-step mean (mm)",
                "max per-pose prediction diff. to two-step (mm)",
            ],
        ),
        "",
        "![Figure 2 (reconstructed): PUMA 560 validation error per pose, standard vs new method]"
        "(figure2_puma_validation.png)",
        "",
        "*Figure 2 (reconstructed; the original is lost from the text).* Bars: per-pose validation error of the "
        f"standard and the new (two-step) method; dashed lines: their means ({g(s_idx.loc['standard', 'val_mean_mm'])} "
        f"and {g(s_idx.loc['two-step', 'val_mean_mm'])} mm — they coincide); dotted line: the CMM's claimed accuracy "
        f"{t(CMM_ACCURACY_MM)} mm; inset: the nominal model ({g(s_idx.loc['nominal', 'val_mean_mm'])} mm mean).",
        "",
        "### Stopping points (`puma_stopping.csv`)",
        "",
        "Mean validation error after k iterations (each run restarted from the nominal model with `max_iter = k`):",
        "",
        _stopping_table(rep.tables["puma_stopping"]),
        "",
        f"Differences of the thesis's size ({t(THESIS['puma_std_better_mm'])} mm) appear only when the methods are "
        f"stopped early: after {F['stop_k_near']} iterations standard − two-step is {g(F['stop_diff_near'], 2)} mm "
        f"(after {F['stop_k_at_max']}: {g(F['stop_diff_at_max'], 2)} mm); from k = {F['stop_k_below_001']} on it "
        "stays below 0.001 mm. Over every pair of stopping points (k_standard, k_two-step) ≥ 2, including "
        f"convergence, the standard method is better by at most {g(F['stop_std_better_max'], 2)} mm and the new "
        f"method by at most {g(F['stop_new_better_max'], 2)} mm. So early stopping does produce differences of the "
        f"thesis's order, but in favour of {F['stop_favours']}: it does **not** explain the thesis's sign (its "
        "stopping rule, Jacobian and arithmetic are not given). The two-step method's cost falls faster in the first "
        "iterations (each step re-solves all translations exactly). Once both converge, measurement error affects "
        'them identically — the thesis\'s explanation ("driven by different mechanisms") concerns the path, not '
        "the minimiser, which is a property of the cost function.",
        "",
    ]

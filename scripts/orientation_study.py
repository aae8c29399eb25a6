"""What orientation data adds: position only vs the separate sec. 4.3 step vs the joint weighted fit.

Part 1, synthetic 6-joint arm with known truth: the PUMA 560 structure with
orientation measurements and an identified tool-frame orientation
(problems/puma560/model_orientation.txt), true parameters = nominal + N(0, 0.1°)
on rotations and N(0, 0.5 mm) on translations (seed 1000 + s), M = 40 random
poses measured with Gaussian noise σ = 0.02 mm and 0.005° per axis (seed s),
200 noise-free validation poses. For each seed and variant: the largest
parameter error against the truth, split into joint rotations (deg), tool
rotations (deg) and translations (mm), and the validation errors.

Part 2, the PUMA's appendix C data (24 + 23 poses, positions and rotations):
the same variants; the rotations are evaluated with the tool-frame offset of
model_orientation.txt (constant for position-only, identified otherwise).

Variants (all by the two-step method; every method reaches the same optimum):
``position-only`` (--orientation none), ``separate`` (positions, then the tool
rotations from the rotations, sec. 4.3), ``joint-unit`` (joint rows with unit
weights, 1 rad ≙ 1 mm, as the old standard method stacked them),
``joint-estimated`` (joint, σ ratio estimated from the residuals),
``joint-weighted`` (joint, the true σ).

Writes results/orientation_study.csv (one row per robot, seed and variant;
``seed`` = -1 for the PUMA) and results/orientation_study.md (medians).
Run: python scripts/orientation_study.py [--seeds 20] [--out results]
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import casadical as cc  # noqa: E402
from casadical.rotations import geodesic_angle  # noqa: E402
from casadical.solvers import calibrate  # noqa: E402
from casadical.synthetic import simulate_measurements  # noqa: E402

SIGMA_MM, SIGMA_DEG = 0.02, 0.005
VARIANTS = {
    "position-only": dict(orientation="none"),
    "separate": dict(orientation="separate"),
    "joint-unit": dict(orientation="joint", sigma_pos=1.0, sigma_rot=math.degrees(1.0)),
    "joint-estimated": dict(orientation="joint"),
    "joint-weighted": dict(orientation="joint", sigma_pos=SIGMA_MM, sigma_rot=SIGMA_DEG),
}


def _errors(model, kin, eta, meas):
    T = kin.fk_batch(eta, meas.q_internal(model))
    pos = np.linalg.norm(meas.p - T[:, :3, 3], axis=1)
    rot = np.degrees(geodesic_angle(T[:, :3, :3], meas.R))
    return pos, rot


def _row(model, kin, res, truth, cal, val):
    tool = np.isin(model.names, model.tool_rotation_names)
    rot = np.zeros(model.n_params, bool)
    rot[model.rot_index] = True
    vp, vr = _errors(model, kin, res.eta, val)
    cp, cr = _errors(model, kin, res.eta, cal)
    row = {
        "success": res.success,
        "iterations": res.iterations,
        "cal_mean_mm": cp.mean(),
        "cal_rot_mean_deg": cr.mean(),
        "val_mean_mm": vp.mean(),
        "val_max_mm": vp.max(),
        "val_rot_mean_deg": vr.mean(),
        "val_rot_max_deg": vr.max(),
        "chi2_per_dof": res.extra.get("chi2_per_dof", np.nan),
    }
    if truth is not None:
        d = np.abs(res.eta - truth)
        row.update(
            max_err_joint_rot_deg=np.degrees(d[rot & ~tool].max()),
            max_err_tool_rot_deg=np.degrees(d[tool].max()),
            max_err_trans_mm=d[~rot].max(),
        )
    return row


def synthetic(seeds: int) -> list[dict]:
    model = cc.load_model(ROOT / "problems" / "puma560" / "model_orientation.txt")
    kin = cc.Kinematics(model)
    rows = []
    for s in range(seeds):
        rng = np.random.default_rng(1000 + s)
        truth = model.eta_nominal.copy()
        truth[model.rot_index] += rng.normal(0, math.radians(0.1), model.n_rot)
        truth[model.trans_index] += rng.normal(0, 0.5, model.n_trans)
        cal = simulate_measurements(
            model, 40, seed=s, eta=truth, noise_mm=SIGMA_MM, noise_rot_deg=SIGMA_DEG, noise="gaussian"
        )
        val = simulate_measurements(model, 200, seed=10_000 + s, eta=truth)
        for name, kw in VARIANTS.items():
            res = calibrate(model, cal, "two-step", **kw)
            rows.append(
                {
                    "robot": "synthetic 6-joint (PUMA structure)",
                    "seed": s,
                    "variant": name,
                    **_row(model, kin, res, truth, cal, val),
                }
            )
    return rows


def puma() -> list[dict]:
    d = ROOT / "problems" / "puma560"
    model = cc.load_model(d / "model_orientation.txt")
    kin = cc.Kinematics(model)
    cal = cc.load_measurements(d / "calibration.csv", model)
    val = cc.load_measurements(d / "validation.csv", model)
    rows = []
    base = None
    for name, kw in VARIANTS.items():
        if name == "joint-weighted":  # no known σ for appendix C's rotations: joint-estimated stands for it
            continue
        res = calibrate(model, cal, "two-step", **kw)
        r = _row(model, kin, res, None, cal, val)
        if base is None:
            base = res.eta
        joint = np.setdiff1d(np.arange(model.n_params), [model.names.index(n) for n in model.tool_rotation_names])
        change = np.abs(res.eta - base)[joint]
        r["max_change_vs_position_only_rot_deg"] = np.degrees(change[np.isin(joint, model.rot_index)].max())
        r["max_change_vs_position_only_trans_mm"] = change[np.isin(joint, model.trans_index)].max()
        note = [w for w in res.warnings if w.startswith("σ not given")]
        r["note"] = note[0] if note else ""
        rows.append({"robot": "puma560 (appendix C)", "seed": -1, "variant": name, **r})
    return rows


def markdown(df: pd.DataFrame) -> str:
    syn = df[df["seed"] >= 0]
    cols = ["max_err_joint_rot_deg", "max_err_tool_rot_deg", "max_err_trans_mm", "val_mean_mm", "val_rot_mean_deg"]
    med = syn.groupby("variant", sort=False)[cols].median()
    n = syn["seed"].nunique()
    lines = [
        "# Orientation data in the identification (written by scripts/orientation_study.py)",
        "",
        f"## Synthetic 6-joint arm, {n} seeds, σ = {SIGMA_MM} mm and {SIGMA_DEG}° per axis, M = 40",
        "",
        "Medians over the seeds of the largest parameter error against the truth and of the "
        "validation errors (200 noise-free poses):",
        "",
        "| variant | joint rotations (°) | tool rotations (°) | translations (mm) | val mean (mm) | val rot mean (°) |",
        "|---|---|---|---|---|---|",
    ]
    for v, r in med.iterrows():
        lines.append(
            f"| {v} | {r.iloc[0]:.4g} | {r.iloc[1]:.4g} | {r.iloc[2]:.4g} | {r.iloc[3]:.4g} | {r.iloc[4]:.4g} |"
        )
    piv = syn.pivot(index="seed", columns="variant", values="max_err_trans_mm")
    wins = float((piv["joint-weighted"] < piv["position-only"]).mean())
    ratio_rot = med.loc["position-only", cols[0]] / med.loc["joint-weighted", cols[0]]
    ratio_t = med.loc["position-only", cols[2]] / med.loc["joint-weighted", cols[2]]
    ratio_u = med.loc["joint-unit", cols[0]] / med.loc["joint-weighted", cols[0]]
    ratio_e = med.loc["joint-estimated", cols[0]] / med.loc["joint-weighted", cols[0]]
    lines += [
        "",
        f"- Joint weighted vs position only: median joint-rotation error {ratio_rot:.3g}× and "
        f"translation error {ratio_t:.3g}× smaller; translation error smaller in {100 * wins:.0f} % of "
        "the seeds. Position-only parameter errors are dominated by directions the positions barely "
        "see (the PUMA structure's wrist), which cost little validation position error "
        f"({med.loc['position-only', cols[3]]:.4g} vs {med.loc['joint-weighted', cols[3]]:.4g} mm).",
        "- The separate sec. 4.3 step leaves the joint parameters where position only puts them "
        "(identical columns) and fits the tool rotations to compensate their errors.",
        f"- Unit weights (1 rad ≙ 1 mm): joint-rotation error {ratio_u:.3g}× that of the properly "
        f"weighted fit; estimated σ ratio: {ratio_e:.3g}×.",
        "",
    ]
    pu = df[df["seed"] < 0].set_index("variant")
    if len(pu):
        lines += [
            "## PUMA 560, appendix C data (24 calibration, 23 validation poses)",
            "",
            "| variant | cal mean (mm) | val mean (mm) | val max (mm) | cal rot mean (°) | val rot mean (°) | val rot max (°) |",
            "|---|---|---|---|---|---|---|",
        ]
        for v, r in pu.iterrows():
            lines.append(
                f"| {v} | {r['cal_mean_mm']:.4g} | {r['val_mean_mm']:.4g} | {r['val_max_mm']:.4g} | "
                f"{r['cal_rot_mean_deg']:.4g} | {r['val_rot_mean_deg']:.4g} | {r['val_rot_max_deg']:.4g} |"
            )
        est = pu.loc["joint-estimated", "note"] if "joint-estimated" in pu.index else ""
        po, je = pu.loc["position-only"], pu.loc["joint-estimated"]
        lines += [
            "",
            f"- Position only (tool-frame offset of model_orientation.txt held constant) predicts the "
            f"validation rotations {po['val_rot_mean_deg']:.3g}° off on average; the joint fit "
            f"{je['val_rot_mean_deg']:.3g}°, with validation position error {po['val_mean_mm']:.4g} → "
            f"{je['val_mean_mm']:.4g} mm (mean) and {po['val_max_mm']:.4g} → {je['val_max_mm']:.4g} mm (max).",
            f"- The joint fit moves the joint parameters by up to {je['max_change_vs_position_only_rot_deg']:.3g}° "
            f"and {je['max_change_vs_position_only_trans_mm']:.3g} mm from the position-only solution.",
            f"- {est}",
            "",
        ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "results"))
    a = ap.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rank notes and non-orthonormal appendix C rotations are expected here
        df = pd.DataFrame(synthetic(a.seeds) + puma())
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    df.to_csv(out / "orientation_study.csv", index=False, float_format="%.6g")
    (out / "orientation_study.md").write_text(markdown(df))
    print(markdown(df))
    return 0


if __name__ == "__main__":
    if "--check" in sys.argv[1:]:  # regenerate into a temporary folder and compare with results/ (check.py)
        from casadical.studies.check import check_script

        sys.exit(check_script(__file__, sys.argv[1:]))
    raise SystemExit(main())

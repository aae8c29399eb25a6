"""Compensation against truth: the truth robot driven to the compensated joints, before/after, and σ_pred.

Cases (seeded; noise N(0, 0.01 mm) per coordinate):

* ``puma-synthetic``: a PUMA 560 (appendix B.3 model) with every parameter perturbed (1 mm, 0.1°) is the
  truth; 60 measured poses; calibrated from the nominal model; 50 Cartesian targets the truth reaches,
  seeded 0.05 rad away.
* ``ur5-pinocchio``: example-robot-data's UR5 with every joint origin perturbed (±2 mm, ±0.3°,
  ``scripts/urdf_example.py``), FK by Pinocchio (a truth casadical did not make), 80 poses.
* ``puma-appendix-c``: the thesis's measured PUMA data: no truth, so only the predicted errors
  (``sigma_pred_mm``) and the before errors of the 23 validation poses as targets.

For the truth cases, 20 noise seeds give the σ check: median over targets of RMS-over-seeds(truth error) /
mean-over-seeds(sigma_pred_mm), which should lie in [1/1.3, 1.3].

    python3 scripts/compensation_study.py            # writes results/compensation_study.csv and .md
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from casadical.compensation import compensate
from casadical.data import Measurements
from casadical.kinematics import Kinematics
from casadical.model import load_model
from casadical.outputs import OutputSet
from casadical.solvers import calibrate

REPO = Path(__file__).resolve().parents[1]
NOISE = 0.01


def _fit(nom, truth_fk, rng, M):
    Q = rng.uniform(-math.pi, math.pi, (M, nom.n_joints))
    p = truth_fk(Q) + rng.normal(0.0, NOISE, (M, 3))
    res = calibrate(nom, Measurements(np.degrees(Q), p, None))
    if not res.success:
        raise RuntimeError(res.message)
    return nom.with_parameters(res.eta), (list(res.names), np.asarray(res.uncertainty.covariance)), Q


def truth_case(name, nom, truth_fk, M, seeds, n_targets=50):
    """Rows per seed: truth errors before/after and sigma_pred per target."""
    rng = np.random.default_rng(7)
    Qt = rng.uniform(-2.5, 2.5, (n_targets, nom.n_joints))
    targets = truth_fk(Qt)
    start = Qt + rng.normal(0.0, 0.05, Qt.shape)
    rows = []
    for s in range(seeds):
        cal, cov, Qcal = _fit(nom, truth_fk, np.random.default_rng(1000 + s), M)
        res = compensate(cal, nom, targets=targets, q=start, covariance=cov, poses=Qcal)
        ok = res.ok
        after = np.full(n_targets, np.nan)
        after[ok] = np.linalg.norm(truth_fk(res.q_cmd[ok]) - targets[ok], axis=1)
        fin = np.isfinite(res.q_nominal).all(1)
        before = np.full(n_targets, np.nan)
        before[fin] = np.linalg.norm(truth_fk(res.q_nominal[fin]) - targets[fin], axis=1)
        rows.append(
            pd.DataFrame(
                {
                    "case": name,
                    "seed": s,
                    "target": np.arange(n_targets),
                    "status": res.values["status"],
                    "truth_before_mm": before,
                    "truth_after_mm": after,
                    "sigma_pred_mm": res.values["sigma_pred_mm"].to_numpy(),
                    "solve_residual_mm": res.values["error_after_mm"].to_numpy(),
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def puma_synthetic(seeds):
    nom = load_model(REPO / "problems/puma560/model.txt")
    rng = np.random.default_rng(3)
    eta = nom.eta_nominal.copy()
    eta[nom.trans_index] += rng.normal(0, 1.0, nom.n_trans)
    eta[nom.rot_index] += rng.normal(0, math.radians(0.1), nom.n_rot)
    kin = Kinematics(nom)
    return truth_case("puma-synthetic", nom, lambda Q: kin.positions(eta, Q), 60, seeds)


def ur5_pinocchio(seeds, tmp: Path):
    import pinocchio as pin

    sys.path.insert(0, str(REPO / "scripts"))
    import urdf_example as ue

    from casadical.modelbuild import origin_matrix
    from casadical.urdf import find_chain, import_urdf, read_urdf

    src = ue.ur5_urdf()
    true_urdf = tmp / "ur5_true.urdf"
    ue.perturb(src, true_urdf, np.random.default_rng(0))
    joints = [j.name for j in find_chain(read_urdf(true_urdf), "base_link", "tool0") if j.type != "fixed"]
    pm = pin.buildModelFromUrdf(str(true_urdf))
    data = pm.createData()
    fid = pm.getFrameId("tool0")
    base = origin_matrix(ue.BASE_XYZ, np.radians(ue.BASE_RPY_DEG))
    tool = np.asarray(ue.TOOL) / 1000.0

    def fk(Q):
        out = np.empty((len(Q), 3))
        for i, qi in enumerate(Q):
            q = pin.neutral(pm)
            for name, v in zip(joints, qi):
                jm = pm.joints[pm.getJointId(name)]
                if jm.nq == 2:
                    q[jm.idx_q], q[jm.idx_q + 1] = math.cos(v), math.sin(v)
                else:
                    q[jm.idx_q] = v
            pin.framesForwardKinematics(pm, data, q)
            X = data.oMf[fid]
            p = (X.rotation @ tool + X.translation) * 1000.0
            out[i] = base[:3, :3] @ p + base[:3, 3]
        return out

    nom = import_urdf(src, "base_link", "tool0", ue.TOOL, "full", "position").model
    return truth_case("ur5-pinocchio", nom, fk, 80, seeds)


def appendix_c():
    """The thesis data: calibrate on calibration.csv, compensate the validation poses (predicted only)."""
    from casadical.problems import get_problem

    pr = get_problem("puma560")
    nom = pr.model
    res = calibrate(nom, pr.data)
    cal = nom.with_parameters(res.eta)
    val = pr.validation
    cov = (list(res.names), np.asarray(res.uncertainty.covariance))
    out = compensate(
        cal,
        nom,
        targets=val.p,
        q=nom.joints_to_internal(val.q),
        covariance=cov,
        poses=nom.joints_to_internal(pr.data.q),
    )
    v = out.values
    return pd.DataFrame(
        {
            "case": "puma-appendix-c",
            "seed": 0,
            "target": np.arange(len(v)),
            "status": v["status"],
            "truth_before_mm": np.nan,
            "truth_after_mm": np.nan,
            "sigma_pred_mm": v["sigma_pred_mm"],
            "solve_residual_mm": v["error_after_mm"],
            "model_before_mm": v["error_before_mm"],
        }
    )


def summary(df: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for case, g in df.groupby("case", sort=False):
        ok = g["status"] == "ok"
        per_t = g[ok].groupby("target")
        rms = per_t["truth_after_mm"].apply(lambda e: float(np.sqrt(np.mean(e**2))))
        sig = per_t["sigma_pred_mm"].mean()
        ratio = float(np.median(rms / sig)) if g["truth_after_mm"].notna().any() else np.nan
        rows.append(
            {
                "case": case,
                "seeds": g["seed"].nunique(),
                "targets": g["target"].nunique(),
                "ok_fraction": float(ok.mean()),
                "truth_before_mean_mm": g["truth_before_mm"].mean(),
                "truth_before_max_mm": g["truth_before_mm"].max(),
                "truth_after_mean_mm": g.loc[ok, "truth_after_mm"].mean(),
                "truth_after_max_mm": g.loc[ok, "truth_after_mm"].max(),
                "model_before_mean_mm": g["model_before_mm"].mean() if "model_before_mm" in g else np.nan,
                "sigma_pred_median_mm": g.loc[ok, "sigma_pred_mm"].median(),
                "sigma_pred_max_mm": g.loc[ok, "sigma_pred_mm"].max(),
                "ratio_rms_truth_over_sigma_pred": ratio,
                "solve_residual_max_mm": g.loc[ok, "solve_residual_mm"].max(),
            }
        )
    return pd.DataFrame(rows)


def markdown(s: pd.DataFrame, seconds: float) -> str:
    lines = [
        "# Compensation study (scripts/compensation_study.py)",
        "",
        "Truth robot driven to the compensated joints; errors are ‖p_truth(q) − target‖ in mm. `before`: the "
        "controller's nominal IK of T_reg⁻¹·target; `after`: the compensated joints. The σ ratio is the "
        "median over targets of RMS-over-seeds(truth error after) / sigma_pred_mm (honest: in [1/1.3, 1.3]). "
        "Appendix C has no truth: only the predicted errors, and the calibrated model's own before error.",
        "",
        "| case | seeds | targets | ok | truth before mean / max (mm) | truth after mean / max (mm) | "
        "sigma_pred median / max (mm) | σ ratio | solve residual max (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    f = lambda v: "–" if not np.isfinite(v) else f"{v:.4g}"
    for _, r in s.iterrows():
        before = (
            f"{f(r.truth_before_mean_mm)} / {f(r.truth_before_max_mm)}"
            if np.isfinite(r.truth_before_mean_mm)
            else f"(model: {f(r.model_before_mean_mm)} mean)"
        )
        lines.append(
            f"| {r.case} | {r.seeds} | {r.targets} | {r.ok_fraction:.3f} | {before} | "
            f"{f(r.truth_after_mean_mm)} / {f(r.truth_after_max_mm)} | {f(r.sigma_pred_median_mm)} / "
            f"{f(r.sigma_pred_max_mm)} | {f(r.ratio_rms_truth_over_sigma_pred)} | "
            f"{f(r.solve_residual_max_mm)} |"
        )
    lines += ["", f"Run time {seconds:.0f} s."]
    return "\n".join(lines) + "\n"


def main() -> None:
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    frames = [puma_synthetic(args.seeds)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            frames.append(ur5_pinocchio(args.seeds, Path(tmp)))
    except ImportError as exc:
        print(f"ur5-pinocchio skipped: {exc}", file=sys.stderr)
    frames.append(appendix_c())
    df = pd.concat(frames, ignore_index=True)
    s = summary(df)
    text = markdown(s, time.perf_counter() - t0)
    with OutputSet(args.out, "compensation_study", adopt=True) as out:  # both files or neither, inside OUT
        out.write_csv("compensation_study.csv", s, index=False, float_format="%.6g")
        out.write_text("compensation_study.md", text)
    print(text)


if __name__ == "__main__":
    main()

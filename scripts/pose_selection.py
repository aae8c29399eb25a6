"""D-optimal pose selection versus random poses on a synthetic GMF SR-110.

The "actual" robot is the GMF nominal model (problems/gmf_sr110/nominal.txt,
as in sec. 5.1) and the start model the perturbed appendix B.2 model. For
each seed a candidate set of ``N_CAND`` random poses (joints uniform in
±90°) is "measured" on the actual robot with gaussian noise σ = ``NOISE_MM``
on x, y, z. From it we take K poses

* ``designed``: :func:`casadical.design.design_poses` at the start model's
  parameters (what is known before calibrating), relaxation + rounding +
  exchange polish;
* ``random``: K candidates drawn uniformly without replacement;

calibrate the start model on them with the two-step method and measure the
position error of the result on ``N_VAL`` noise-free validation poses of the
actual robot. K = 9 is the least with 3K ≥ N = 27, so the smallest K used is
10 (the brief's K = 8 would leave the 27 parameters underdetermined).

Writes results/pose_selection.csv (one row per seed, K and selection; plus
a ``start_model`` row per seed with the uncalibrated error) and
results/pose_selection_summary.csv (medians over seeds). Columns: ``_mm``
millimetres, ``_deg`` degrees, ``_s`` seconds, ``_1`` dimensionless;
``logdet_true_1`` is log det of the column-normalised information matrix of
the chosen poses evaluated at the true parameters, ``cond_J_colnorm_1``
the σ ratio of the column-normalised J of the chosen poses (true
parameters), ``d_efficiency_1`` the design's D-efficiency bound from the
relaxation. About 1 minute.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from casadical.conditioning import column_norm_scaling, condition_numbers  # noqa: E402
from casadical.design import design_poses, design_scaling, information_logdet, pose_jacobians  # noqa: E402
from casadical.kinematics import Kinematics  # noqa: E402
from casadical.problems import gmf_theoretical  # noqa: E402
from casadical.solvers import calibrate  # noqa: E402
from casadical.synthetic import simulate_measurements  # noqa: E402

RESULTS = ROOT / "results"
KS = (10, 12, 20, 30)
SEEDS = (0, 1, 2, 3, 4)
N_CAND = 200
N_VAL = 200
NOISE_MM = 0.05


def main(argv: list[str] | None = None) -> None:
    import argparse

    global RESULTS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS), help="output folder (default: results/)")
    RESULTS = Path(ap.parse_args(argv).out)
    t0 = time.perf_counter()
    RESULTS.mkdir(parents=True, exist_ok=True)
    pb = gmf_theoretical()
    start, true, eta_true = pb.model, pb.true_model, pb.eta_true
    kin = Kinematics(start)
    rows = []
    for seed in SEEDS:
        cand = simulate_measurements(true, N_CAND, seed=100 + seed, noise_mm=NOISE_MM, noise="gaussian", kin=kin)
        val = simulate_measurements(true, N_VAL, seed=5000 + seed, kin=kin)
        Qc = cand.q_internal(start)
        Qv = val.q_internal(start)
        Js_true = pose_jacobians(kin, eta_true, Qc)
        e0 = np.linalg.norm(kin.positions(start.eta_nominal, Qv) - val.p, axis=1)
        rows.append(
            {
                "seed": seed,
                "K_poses": 0,
                "selection": "start_model",
                "success": True,
                "iterations": 0,
                "val_rms_mm": float(np.sqrt(np.mean(e0**2))),
                "val_max_mm": float(e0.max()),
                "param_err_rot_max_deg": float(np.degrees(np.abs(start.eta_nominal - eta_true)[start.rot_index]).max()),
                "param_err_trans_max_mm": float(np.abs(start.eta_nominal - eta_true)[start.trans_index].max()),
                "logdet_true_1": np.nan,
                "cond_J_colnorm_1": np.nan,
                "d_efficiency_1": np.nan,
                "design_time_s": 0.0,
            }
        )
        for K in KS:
            td = time.perf_counter()
            des = design_poses(kin, start, Qc, K, polish=True, seed=seed)
            t_design = time.perf_counter() - td
            rng = np.random.default_rng(1000 * seed + K)
            picks = {"designed": des.indices, "random": np.sort(rng.choice(N_CAND, K, replace=False))}
            D = design_scaling(Js_true, K)
            for sel, idx in picks.items():
                res = calibrate(start, cand.subset(idx), method="two-step")
                err = np.linalg.norm(kin.positions(res.eta, Qv) - val.p, axis=1)
                d_eta = np.abs(res.eta - eta_true)
                Jsel = Js_true[idx].reshape(-1, start.n_params)
                rows.append(
                    {
                        "seed": seed,
                        "K_poses": K,
                        "selection": sel,
                        "success": bool(res.success),
                        "iterations": res.iterations,
                        "val_rms_mm": float(np.sqrt(np.mean(err**2))),
                        "val_max_mm": float(err.max()),
                        "param_err_rot_max_deg": float(np.degrees(d_eta[start.rot_index]).max()),
                        "param_err_trans_max_mm": float(d_eta[start.trans_index].max()),
                        "logdet_true_1": information_logdet(Js_true, idx, D),
                        "cond_J_colnorm_1": condition_numbers(Jsel * column_norm_scaling(Jsel))["sigma"],
                        "d_efficiency_1": des.efficiency if sel == "designed" else np.nan,
                        "design_time_s": t_design if sel == "designed" else 0.0,
                    }
                )
            last = rows[-2:]
            print(
                f"seed {seed} K {K:2d}: val rms designed {last[0]['val_rms_mm']:.4f} mm, "
                f"random {last[1]['val_rms_mm']:.4f} mm (design {t_design:.1f} s)",
                flush=True,
            )
    df = pd.DataFrame(rows)
    # the design time is machine-dependent: a file of its own, so pose_selection.csv regenerates exactly
    df[["seed", "K_poses", "selection", "design_time_s"]].to_csv(
        RESULTS / "pose_selection_timings.csv", index=False, float_format="%.6g"
    )
    df = df.drop(columns=["design_time_s"])
    df.to_csv(RESULTS / "pose_selection.csv", index=False, float_format="%.6g")
    sub = df[df.K_poses > 0]
    summ = (
        sub.groupby(["K_poses", "selection"])
        .agg(
            val_rms_mm_median=("val_rms_mm", "median"),
            val_rms_mm_max=("val_rms_mm", "max"),
            val_max_mm_median=("val_max_mm", "median"),
            cond_J_colnorm_1_median=("cond_J_colnorm_1", "median"),
            logdet_true_1_median=("logdet_true_1", "median"),
            success_fraction_1=("success", "mean"),
        )
        .reset_index()
    )
    wide = sub.pivot_table(index=["K_poses", "seed"], columns="selection", values="val_rms_mm")
    gain = (wide["random"] / wide["designed"]).groupby("K_poses").median()
    summ["median_rms_ratio_random_over_designed_1"] = summ["K_poses"].map(gain)
    summ.to_csv(RESULTS / "pose_selection_summary.csv", index=False, float_format="%.6g")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(summ.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"start model: median validation rms {df[df.K_poses == 0].val_rms_mm.median():.4g} mm")
    print(f"wrote {RESULTS / 'pose_selection.csv'} and pose_selection_summary.csv ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    if "--check" in sys.argv[1:]:  # regenerate into a temporary folder and compare with results/ (check.py)
        from casadical.studies.check import check_script

        sys.exit(check_script(__file__, sys.argv[1:]))
    main()

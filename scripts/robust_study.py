"""Robust losses against gross measurement errors.

Synthetic 6-joint arm (the PUMA 560 model of problems/puma560/model.txt, true
parameters = nominal + N(0, 0.1°) / N(0, 0.5 mm), seed 2000 + s), M = 100
random poses with Gaussian noise σ = 0.02 mm (seed s); in 5 % and in 15 % of
the poses (seed 3000 + s) a gross error of 5–20 mm in a random direction (a
mis-seated target). Each loss (IRLS in the two-step method; scipy-lm with
scipy's own per-coordinate loss for comparison; σ = 0.02 mm given) is
compared with the clean fit (same poses, no gross errors) on the mean
validation error (200 noise-free poses) and on the poses it flags
(‖e‖/σ > √χ²₃(0.999) ≈ 4.03). ``+reject`` refits without the flagged poses.

Writes results/robust_study.csv (one row per seed, fraction and variant) and
results/robust_study.md (medians). Run: python scripts/robust_study.py [--seeds 10]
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
from casadical.solvers import calibrate  # noqa: E402
from casadical.synthetic import simulate_measurements  # noqa: E402

SIGMA = 0.02
VARIANTS = [
    ("two-step", "linear", False),
    ("two-step", "huber", False),
    ("two-step", "soft_l1", False),
    ("two-step", "cauchy", False),
    ("two-step", "huber", True),
    ("two-step", "cauchy", True),
    ("scipy-lm", "huber", False),
    ("scipy-lm", "cauchy", False),
]


def inject(meas, frac: float, seed: int):
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(meas.M, int(round(frac * meas.M)), replace=False))
    d = rng.normal(size=(idx.size, 3))
    d *= (rng.uniform(5.0, 20.0, idx.size) / np.linalg.norm(d, axis=1))[:, None]
    bad = cc.Measurements(meas.q, meas.p.copy(), None, None, f"gross {frac:.0%}")
    bad.p[idx] += d
    return bad, idx


def run(seeds: int) -> list[dict]:
    model = cc.load_model(ROOT / "problems" / "puma560" / "model.txt")
    kin = cc.Kinematics(model)
    rows = []
    for s in range(seeds):
        rng = np.random.default_rng(2000 + s)
        truth = model.eta_nominal.copy()
        truth[model.rot_index] += rng.normal(0, math.radians(0.1), model.n_rot)
        truth[model.trans_index] += rng.normal(0, 0.5, model.n_trans)
        clean = simulate_measurements(model, 100, seed=s, eta=truth, noise_mm=SIGMA, noise="gaussian")
        clean.R = None
        val = simulate_measurements(model, 200, seed=20_000 + s, eta=truth)

        def val_err(res):
            return float(np.mean(np.linalg.norm(val.p - kin.positions(res.eta, val.q_internal(model)), axis=1)))

        ref = val_err(calibrate(model, clean, "two-step", sigma_pos=SIGMA))
        for frac in (0.05, 0.15):
            bad, idx = inject(clean, frac, 3000 + s)
            for method, loss, reject in VARIANTS:
                res = calibrate(model, bad, method, sigma_pos=SIGMA, loss=loss, reject_outliers=reject)
                flagged = np.flatnonzero(res.extra.get("outliers", np.zeros(bad.M, bool)))
                tp = np.intersect1d(flagged, idx).size
                rows.append(
                    {
                        "seed": s,
                        "fraction": frac,
                        "method": method,
                        "loss": loss,
                        "variant": f"{method}:{loss}" + ("+reject" if reject else ""),
                        "success": res.success,
                        "clean_val_mean_mm": ref,
                        "val_mean_mm": val_err(res),
                        "ratio_to_clean": val_err(res) / ref,
                        "n_injected": idx.size,
                        "n_flagged": flagged.size,
                        "true_pos": tp,
                        "false_pos": flagged.size - tp,
                        "false_neg": idx.size - tp,
                    }
                )
    return rows


def markdown(df: pd.DataFrame) -> str:
    n = df["seed"].nunique()
    lines = [
        "# Robust losses against gross errors (written by scripts/robust_study.py)",
        "",
        f"{n} seeds, M = 100 poses, σ = {SIGMA} mm, gross errors of 5–20 mm in 5 % / 15 % of the poses. "
        "Median ratio of the validation mean error to the clean fit's, worst ratio over the seeds, "
        "and the flagged poses summed over the seeds:",
        "",
        "| fraction | variant | converged | median ratio | worst ratio | flagged injected | missed | false flags |",
        "|---|---|---|---|---|---|---|---|",
    ]
    g = df.groupby(["fraction", "variant"], sort=False)
    for (frac, var), d in g:
        lines.append(
            f"| {frac:.0%} | {var} | {int(d['success'].sum())} of {len(d)} | {d['ratio_to_clean'].median():.4g} | {d['ratio_to_clean'].max():.4g} | "
            f"{int(d['true_pos'].sum())} of {int(d['n_injected'].sum())} | {int(d['false_neg'].sum())} | "
            f"{int(d['false_pos'].sum())} |"
        )
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "results"))
    a = ap.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        df = pd.DataFrame(run(a.seeds))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    df.to_csv(out / "robust_study.csv", index=False, float_format="%.6g")
    (out / "robust_study.md").write_text(markdown(df))
    print(markdown(df))
    return 0


if __name__ == "__main__":
    if "--check" in sys.argv[1:]:  # regenerate into a temporary folder and compare with results/ (check.py)
        from casadical.studies.check import check_script

        sys.exit(check_script(__file__, sys.argv[1:]))
    raise SystemExit(main())

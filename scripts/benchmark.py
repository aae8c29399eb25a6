"""Calibration speed: PUMA (24 poses) in-process, and 10³–10⁶ synthetic poses.

Writes ``results/benchmark.csv`` (method, poses, median_s, min_s, peak_mib,
ratio_vs_ipopt, ratio_vs_scipy_lm, repeats, ...) and
``results/benchmark_scaling.png``.

* M = 24: Lei's PUMA data, every method timed in this process, interleaved,
  after one warm-up solve (Functions built and compiled); medians of the
  repeats. Ratios are taken against IPOPT and scipy-lm from the same run.
* M ≥ 10³: a PUMA-geometry robot with known parameters (nominal + fixed
  perturbation, seed 1), joints uniform in ±150°, Gaussian noise 0.05 mm
  (seed 0). Each (method, M) runs in a fresh subprocess that memory-maps the
  data, warms up on a subset, then times the full solve; ``peak_mib`` is that
  process's peak RSS and ``data_mib`` the size of its input arrays.
  IPOPT and scipy-lm are run while their previous size stayed under a minute.

Usage: ``python scripts/benchmark.py [--quick] [--out results]``. The last line
printed is ``puma_two_step_ms=<median> ratio_vs_ipopt=<x> ratio_vs_scipy_lm=<y>``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import casadical as cc  # noqa: E402
from casadical.solvers import Options, prepare, solve_prepared  # noqa: E402

#: method label → (solver, options)
METHODS = {
    "two-step": ("two-step", {"backend": "gram"}),
    "two-step-dense": ("two-step", {"backend": "dense"}),
    "varpro": ("varpro", {"backend": "gram"}),
    "varpro-dense": ("varpro", {"backend": "dense"}),
    "standard": ("standard", {}),
    "ipopt": ("ipopt", {}),
    "scipy-lm": ("scipy-lm", {}),
}


def puma_in_process(repeats: int) -> pd.DataFrame:
    """Time every method on the PUMA data in this process (interleaved repeats)."""
    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    times = {k: [] for k in METHODS}
    res = {}
    for k, (m, o) in METHODS.items():  # warm-up: build/compile everything
        res[k] = solve_prepared(prep, m, **o)
    for _ in range(repeats):
        for k, (m, o) in METHODS.items():
            t = time.perf_counter()
            res[k] = solve_prepared(prep, m, **o)
            times[k].append(time.perf_counter() - t)
    ref = res["two-step-dense"]
    rows = []
    for k in METHODS:
        r = res[k]
        rows.append({"method": k, "poses": 24, "median_s": float(np.median(times[k])),
                     "min_s": float(np.min(times[k])), "peak_mib": np.nan, "repeats": repeats,
                     "iterations": r.iterations, "success": r.success, "cost_mm2": r.cost,
                     "max_abs_diff_vs_dense": float(np.max(np.abs(r.eta - ref.eta))),
                     "rel_cost_diff_vs_dense": float(r.cost / ref.cost - 1), "data_mib": np.nan,
                     "where": "in-process"})
    return pd.DataFrame(rows)


def make_data(M: int, path: Path) -> None:
    """Synthetic PUMA-geometry measurements, generated in chunks, saved as .npy."""
    pu = cc.puma560()
    m = pu.model
    rng = np.random.default_rng(1)
    eta = m.eta_nominal + rng.normal(0, 1, m.n_params) * np.where(np.isin(np.arange(m.n_params), m.rot_index), 0.005, 1.0)
    kin = cc.Kinematics(m)
    rng_q = np.random.default_rng(0)
    Q = np.empty((M, m.n_joints))
    P = np.empty((M, 3))
    for a in range(0, M, 50_000):
        b = min(a + 50_000, M)
        q = rng_q.uniform(-150, 150, (b - a, m.n_joints))
        Q[a:b] = q
        P[a:b] = kin.positions(eta, m.joints_to_internal(q)) + rng_q.normal(0, 0.05, (b - a, 3))
    np.save(path / f"Q_{M}.npy", Q)
    np.save(path / f"P_{M}.npy", P)
    np.save(path / "eta_true.npy", eta)


def child(M: int, method: str, repeats: int, datadir: str) -> None:
    """Subprocess body: time one method on M poses; print a JSON line."""
    pu = cc.puma560()
    Q = np.load(Path(datadir) / f"Q_{M}.npy", mmap_mode="r")
    P = np.load(Path(datadir) / f"P_{M}.npy", mmap_mode="r")
    meas = cc.Measurements(np.asarray(Q), np.asarray(P), None, None, f"synthetic M={M}")
    data_mib = (meas.q.nbytes + meas.p.nbytes) / 2 ** 20
    m, o = METHODS[method]
    prep = prepare(pu.model, meas, Options())
    warm = meas.subset(np.arange(min(M, 5000)))
    solve_prepared(prepare(pu.model, warm, Options()), m, **o)  # build + compile outside the timing
    times, r = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        r = solve_prepared(prep, m, **o)
        times.append(time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    eta_true = np.load(Path(datadir) / "eta_true.npy")
    np.save(Path(datadir) / f"eta_{method}_{M}.npy", r.eta)
    print(json.dumps({"method": method, "poses": M, "median_s": float(np.median(times)), "min_s": float(np.min(times)),
                      "peak_mib": float(max(peak, kids)), "repeats": repeats, "iterations": r.iterations,
                      "success": bool(r.success), "cost_mm2": float(r.cost), "data_mib": data_mib,
                      "max_param_err_vs_truth": float(np.max(np.abs(r.eta - eta_true))), "where": "subprocess"}))


def run_child(M, method, repeats, datadir, timeout=600):
    cmd = [sys.executable, __file__, "--child", str(M), method, str(repeats), datadir]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"{method} M={M} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="PUMA and 10³ poses (no IPOPT there), < 1 minute")
    ap.add_argument("--out", default=str(ROOT / "results"))
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--replot", action="store_true", help="only redraw the figure from OUT/benchmark.csv")
    a = ap.parse_args(argv)
    if a.replot:
        df = pd.read_csv(Path(a.out) / "benchmark.csv")
        plot(df, Path(a.out) / "benchmark_scaling.png")
        write_summary(df, Path(a.out) / "benchmark.md")
        return
    if a.child:
        child(int(a.child[0]), a.child[1], int(a.child[2]), a.child[3])
        return
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    print("PUMA, 24 poses, in-process ...", file=sys.stderr, flush=True)
    df = puma_in_process(repeats=7 if a.quick else 31)
    sizes = [1000] if a.quick else [1000, 10_000, 100_000, 1_000_000]
    rows = []
    slow = set()
    with tempfile.TemporaryDirectory() as tmp:
        for M in sizes:
            print(f"generating {M} poses ...", file=sys.stderr, flush=True)
            make_data(M, Path(tmp))
            for method in ["two-step", "varpro", "two-step-dense", "ipopt", "scipy-lm"]:
                if method in slow or (a.quick and method == "ipopt"):
                    continue
                if method == "two-step-dense" and M > 100_000:
                    continue  # the dense comparison needs 3M × N matrices
                reps = 3 if M <= 10_000 else (2 if M <= 100_000 else 1)
                if method in ("ipopt", "scipy-lm") and M >= 10_000:
                    reps = 1
                print(f"  {method} M={M} ...", file=sys.stderr, flush=True)
                try:
                    rec = run_child(M, method, reps, tmp)
                except (RuntimeError, subprocess.TimeoutExpired) as exc:
                    print(f"    skipped: {exc}", file=sys.stderr)
                    slow.add(method)
                    continue
                rows.append(rec)
                if rec["median_s"] > 6 and method in ("ipopt", "scipy-lm"):
                    slow.add(method)  # the next size (10×) would exceed a minute
            dense = Path(tmp) / f"eta_two-step-dense_{M}.npy"
            if dense.exists():
                ed = np.load(dense)
                for rec in rows:
                    if rec["poses"] == M and (Path(tmp) / f"eta_{rec['method']}_{M}.npy").exists():
                        rec["max_abs_diff_vs_dense"] = float(np.max(np.abs(np.load(Path(tmp) / f"eta_{rec['method']}_{M}.npy") - ed)))
    df = pd.concat([df, pd.DataFrame(rows)], ignore_index=True)
    for M, g in df.groupby("poses"):
        for ref, col in (("ipopt", "ratio_vs_ipopt"), ("scipy-lm", "ratio_vs_scipy_lm")):
            base = g.loc[g["method"] == ref, "median_s"]
            df.loc[g.index, col] = (float(base.iloc[0]) / g["median_s"]) if len(base) else np.nan
    cols = ["method", "poses", "median_s", "min_s", "peak_mib", "ratio_vs_ipopt", "ratio_vs_scipy_lm", "repeats",
            "iterations", "success", "cost_mm2", "data_mib", "max_abs_diff_vs_dense", "rel_cost_diff_vs_dense",
            "max_param_err_vs_truth", "where"]
    df = df.reindex(columns=cols)
    df.to_csv(out / "benchmark.csv", index=False, float_format="%.6g")
    plot(df, out / "benchmark_scaling.png")
    write_summary(df, out / "benchmark.md")
    print(df[["method", "poses", "median_s", "peak_mib", "ratio_vs_ipopt", "ratio_vs_scipy_lm"]].to_string(index=False),
          file=sys.stderr)
    print(f"total {time.perf_counter() - t_all:.1f} s; wrote {out / 'benchmark.csv'}", file=sys.stderr)
    p = df[(df["poses"] == 24)].set_index("method")
    print(f"puma_two_step_ms={1e3 * p.loc['two-step', 'median_s']:.3f} "
          f"ratio_vs_ipopt={p.loc['two-step', 'ratio_vs_ipopt']:.1f} "
          f"ratio_vs_scipy_lm={p.loc['two-step', 'ratio_vs_scipy_lm']:.1f}")


def write_summary(df: pd.DataFrame, path: Path) -> None:
    """A short markdown summary, every number taken from ``df``."""
    def get(method, M, col):
        r = df[(df["method"] == method) & (df["poses"] == M)]
        return float(r[col].iloc[0]) if len(r) else float("nan")

    L = ["# Calibration speed (written by scripts/benchmark.py)", "",
         "Medians over the repeats in `benchmark.csv`; ratios against IPOPT and scipy-lm measured in the same run. "
         "`two-step`/`varpro` are the Gram-kernel backends (compiled), `*-dense` the QR reference implementations.", "",
         "| target | measured | met |", "|---|---|---|"]
    t24 = get("two-step", 24, "median_s") * 1e3
    v24 = get("varpro", 24, "median_s") * 1e3
    L.append(f"| PUMA (24 poses) two-step ≤ 5 ms | {t24:.2f} ms | {'yes' if t24 <= 5 else 'no'} |")
    L.append(f"| PUMA (24 poses) varpro ≤ 5 ms | {v24:.2f} ms | {'yes' if v24 <= 5 else 'no'} |")
    ri = get("two-step", 24, "ratio_vs_ipopt")
    L.append(f"| ≥ 5× faster than IPOPT (PUMA) | two-step {ri:.1f}×, varpro {get('varpro', 24, 'ratio_vs_ipopt'):.1f}× | "
             f"{'yes' if ri >= 5 else 'no'} |")
    L.append(f"| far faster than scipy-lm | PUMA {get('two-step', 24, 'ratio_vs_scipy_lm'):.1f}×, 10³ poses "
             f"{get('two-step', 1000, 'ratio_vs_scipy_lm'):.1f}×, 10⁵ poses {get('two-step', 100000, 'ratio_vs_scipy_lm'):.1f}× | — |")
    t6 = get("two-step", 1_000_000, "median_s")
    m6 = get("two-step", 1_000_000, "peak_mib")
    L.append(f"| 10⁶ poses ≤ 10 s | {t6:.2f} s | {'yes' if t6 <= 10 else 'no'} |")
    L.append(f"| 10⁶ poses peak memory ≤ 1 GiB | {m6:.0f} MiB (input arrays {get('two-step', 1_000_000, 'data_mib'):.0f} MiB) | "
             f"{'yes' if m6 <= 1024 else 'no'} |")
    L += ["", "Peak memory of the two-step solve by number of poses (whole process, MiB): " +
          ", ".join(f"{int(M)}: {get('two-step', M, 'peak_mib'):.0f}" for M in sorted(df['poses'].unique()) if M > 24) + ".",
          "", "Accuracy of the Gram-matrix solve against the dense QR solve (max |Δη|, rad/mm): " +
          ", ".join(f"{int(M)} poses {get('two-step', M, 'max_abs_diff_vs_dense'):.1e}"
                    for M in sorted(df['poses'].unique()) if np.isfinite(get('two-step', M, 'max_abs_diff_vs_dense'))) + ".", ""]
    path.write_text("\n".join(L))


def plot(df: pd.DataFrame, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"two-step": "two-step (Gram kernels, compiled)", "varpro": "varpro GP + LM (Gram kernels, compiled)",
              "two-step-dense": "two-step (dense QR, reference)", "varpro-dense": "varpro (dense)",
              "standard": "standard (dense QR)", "ipopt": "IPOPT (full problem)", "scipy-lm": "scipy least_squares lm"}
    fig, ax = plt.subplots(figsize=(8, 5))
    for method, g in df.groupby("method"):
        g = g.sort_values("poses")
        ax.loglog(g["poses"], g["median_s"], "o-", label=labels.get(method, method))
    ax.axhline(10, color="grey", ls=":", lw=1)
    ax.text(30, 11, "10 s target (10⁶ poses)", color="grey", fontsize=8)
    ax.axhline(5e-3, color="grey", ls="--", lw=1)
    ax.text(30, 5.5e-3, "5 ms target (PUMA, 24 poses)", color="grey", fontsize=8)
    ax.set_xlabel("number of poses M")
    ax.set_ylabel("median wall time per calibration [s]")
    ax.set_title("Calibration time vs number of poses\n(PUMA-geometry robot, 27 parameters; medians, same machine)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()

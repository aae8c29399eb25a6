"""Speed of two source trees of casadical, interleaved in fresh processes: is a redesign no slower?

A process's median varies more than a change worth measuring on a shared machine
(``scripts/benchmark_puma_processes.py``), so the two trees are run as pairs of fresh
subprocesses, alternating which goes first (ABBA…), and compared per pair:

- **PUMA rows**: ``benchmark.puma_in_process`` (every method, interleaved repeats after a warm-up,
  the same measurement as ``scripts/benchmark.py``) in each tree's process; the ratio after/before
  of the medians is taken per pair, and its median over the pairs is reported.
- **10⁶-pose row** (``--large``): ``casadical calibrate`` end to end on one 10⁶-pose CSV (made once,
  PUMA, seed 0; warm kernel caches), wall time and peak RSS per subprocess.

Each tree is imported with ``PYTHONPATH=TREE`` (``--before``, ``--after``: folders holding a
``casadical/`` package; e.g. a ``git worktree add --detach /tmp/before REV``). Both use the
``benchmark.py`` of this checkout to measure. Writes ``benchmark_before_after.csv`` (one row per
process and method) and ``benchmark_before_after.md`` into ``--out``. Run:
``python scripts/benchmark_before_after.py --before /tmp/before --after . [--pairs 9] [--large]``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from casadical.studies.render import md_table

HERE = Path(__file__).resolve().parent


def _env(tree: Path) -> dict:
    return dict(os.environ, PYTHONPATH=str(tree), MPLBACKEND="Agg")


def puma_process(tree: Path, repeats: int) -> pd.DataFrame:
    """One fresh process of ``tree``: every method's PUMA median (benchmark.puma_in_process)."""
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import benchmark; "
        "d = benchmark.puma_in_process(int(sys.argv[2])); "
        "print(d[['method', 'median_s', 'iterations', 'success']].to_csv(index=False))"
    )
    p = subprocess.run(
        [sys.executable, "-c", code, str(HERE), str(repeats)],
        capture_output=True,
        text=True,
        env=_env(tree),
        cwd=str(tree),
        timeout=900,
    )
    if p.returncode:
        raise RuntimeError(f"PUMA run in {tree} failed:\n{p.stderr[-2000:]}")
    return pd.read_csv(io.StringIO(p.stdout))


def large_process(tree: Path, model: Path, csv: Path, out: Path) -> dict:
    """``casadical calibrate`` of ``csv`` with ``tree``'s package: wall time and peak RSS (benchmark.run_cli)."""
    sys.path.insert(0, str(HERE))
    import benchmark

    cmd = [
        sys.executable,
        "-c",
        benchmark._MEASURE,
        sys.executable,
        "-m",
        "casadical",
        "calibrate",
        str(model),
        str(csv),
        "--out",
        str(out),
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, env=_env(tree), cwd=str(tree), timeout=900)
    r = json.loads(p.stdout.strip().splitlines()[-1])
    if r["rc"]:
        raise RuntimeError(f"calibrate in {tree} failed: {r.get('stderr', '')[-2000:]}")
    return r


def _order(k: int) -> tuple[str, str]:
    return ("before", "after") if k % 2 == 0 else ("after", "before")  # ABBA: drift cancels


def run_puma(trees: dict[str, Path], pairs: int, repeats: int) -> pd.DataFrame:
    parts = []
    for k in range(pairs):
        for which in _order(k):
            d = puma_process(trees[which], repeats)
            d["tree"], d["pair"] = which, k
            parts.append(d)
        print(f"pair {k + 1}/{pairs} done (load {os.getloadavg()[0]:.2f})", file=sys.stderr, flush=True)
    return pd.concat(parts, ignore_index=True)


def run_large(trees: dict[str, Path], pairs: int, tmp: Path) -> pd.DataFrame:
    sys.path.insert(0, str(HERE))
    import benchmark

    M = 10**6
    benchmark.make_data(M, tmp)
    csv = benchmark.make_csv(M, tmp)
    model = HERE.parent / "problems" / "puma560" / "model.txt"
    for which in ("before", "after"):  # warm each tree's kernel cache once
        large_process(trees[which], model, csv, tmp / f"warm_{which}")
    rows = []
    for k in range(pairs):
        for which in _order(k):
            r = large_process(trees[which], model, csv, tmp / f"out_{which}_{k}")
            rows.append(
                {
                    "method": "cli:calibrate 10^6",
                    "tree": which,
                    "pair": k,
                    "median_s": r["wall_s"],
                    "peak_mib": r["peak_mib"],
                    "success": True,
                }
            )
        print(f"10^6 pair {k + 1}/{pairs} done", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """Per method: the median over processes per tree, and the median of the per-pair ratios after/before."""
    out = []
    for method, g in df.groupby("method", sort=False):
        w = g.pivot_table(index="pair", columns="tree", values="median_s")
        ratio = (w["after"] / w["before"]).to_numpy()
        row = {
            "method": method,
            "pairs": len(w),
            "before_ms": 1e3 * float(np.median(w["before"])),
            "after_ms": 1e3 * float(np.median(w["after"])),
            "ratio_after_before": float(np.median(ratio)),
            "ratio_min": float(ratio.min()),
            "ratio_max": float(ratio.max()),
        }
        if "peak_mib" in g and g["peak_mib"].notna().any():
            m = g.pivot_table(index="pair", columns="tree", values="peak_mib")
            row["before_mib"], row["after_mib"] = float(np.median(m["before"])), float(np.median(m["after"]))
        out.append(row)
    return pd.DataFrame(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, type=Path, help="folder with the baseline casadical/ package")
    ap.add_argument("--after", default=HERE.parent, type=Path, help="folder with the new casadical/ (default: here)")
    ap.add_argument("--pairs", type=int, default=9)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--large", action="store_true", help="also the 10⁶-pose calibrate row (3 pairs)")
    ap.add_argument("--large-pairs", type=int, default=3)
    ap.add_argument("--out", type=Path, default=HERE.parent / "results")
    a = ap.parse_args(argv)
    trees = {"before": a.before.resolve(), "after": a.after.resolve()}
    for name, t in trees.items():
        if not (t / "casadical" / "__init__.py").is_file():
            ap.error(f"--{name} {t}: no casadical/__init__.py there")
    load0 = os.getloadavg()
    df = run_puma(trees, a.pairs, a.repeats)
    if a.large:
        with tempfile.TemporaryDirectory() as tmp:
            df = pd.concat([df, run_large(trees, a.large_pairs, Path(tmp))], ignore_index=True)
    s = summary(df)
    a.out.mkdir(parents=True, exist_ok=True)
    df.to_csv(a.out / "benchmark_before_after.csv", index=False)
    load1 = os.getloadavg()
    text = [
        "# Before/after speed, interleaved fresh processes",
        "",
        f"Written by `scripts/benchmark_before_after.py` (before: `{trees['before']}`, after: "
        f"`{trees['after']}`; {a.pairs} PUMA pairs of {a.repeats} repeats, ABBA order). Machine load "
        f"(1-min average) {load0[0]:.2f} at the start, {load1[0]:.2f} at the end. Times are medians over "
        "processes; the ratio is the median over pairs of after/before (< 1: faster).",
        "",
        md_table(s, list(s.columns)),
        "",
    ]
    (a.out / "benchmark_before_after.md").write_text("\n".join(text))
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())

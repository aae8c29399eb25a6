"""PUMA (24 poses) solve times across fresh processes: how much one process's median can vary.

``scripts/benchmark.py`` times the PUMA in one process (interleaved repeats,
medians). On the shared 2-core machine of this project the same code gives
0.7–1.5 ms per two-step solve depending on the process it runs in (the
process, not the repeat: within one process the repeats agree), so one
process's median is one sample. This script runs
``benchmark.puma_in_process`` (every method, interleaved, after a warm-up)
in ``--processes`` fresh subprocesses, one after the other, and reports per
method the median over the processes of their medians, the range, and the
ratios against IPOPT taken inside each process.

Writes ``benchmark_puma_processes.csv`` (one row per process and method) and
``benchmark_puma_processes.md`` into ``results/`` (``--out``). Run:
``python scripts/benchmark_puma_processes.py [--processes 9] [--repeats 21]``.
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def _child(repeats: int) -> None:
    sys.path.insert(0, str(HERE))
    import benchmark  # noqa: E402  (the same measurement as the main benchmark)

    df = benchmark.puma_in_process(repeats)
    print(df[["method", "median_s", "min_s", "iterations", "success"]].to_csv(index=False))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, default=9)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--out", default=str(ROOT / "results"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        _child(a.repeats)
        return 0
    parts = []
    for k in range(a.processes):
        p = subprocess.run(
            [sys.executable, __file__, "--child", "--repeats", str(a.repeats)],
            capture_output=True,
            text=True,
            timeout=900,
            check=True,
        )
        d = pd.read_csv(io.StringIO(p.stdout))
        d["process"] = k
        d["ratio_vs_ipopt"] = float(d.loc[d.method == "ipopt", "median_s"].iloc[0]) / d["median_s"]
        parts.append(d)
        print(
            f"process {k}: " + ", ".join(f"{m} {v * 1e3:.3f} ms" for m, v in zip(d.method, d.median_s)),
            file=sys.stderr,
            flush=True,
        )
    df = pd.concat(parts, ignore_index=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    df.to_csv(out / "benchmark_puma_processes.csv", index=False, float_format="%.6g")
    g = df.groupby("method", sort=False)
    lines = [
        "# PUMA solve times across processes (written by scripts/benchmark_puma_processes.py)",
        "",
        f"{a.processes} fresh processes, one after the other; in each, every method timed {a.repeats} times "
        "interleaved after a warm-up (`benchmark.puma_in_process`). Per method: the median over the "
        "processes of each process's median, the range of those medians, and the ratio to IPOPT taken "
        "inside each process (median, range).",
        "",
        "| method | median of medians (ms) | range (ms) | × faster than IPOPT (median, range) |",
        "|---|---|---|---|",
    ]
    for m, d in g:
        ms = d["median_s"] * 1e3
        rt = d["ratio_vs_ipopt"]
        lines.append(
            f"| {m} | {ms.median():.3f} | {ms.min():.3f}–{ms.max():.3f} | "
            f"{rt.median():.1f} ({rt.min():.1f}–{rt.max():.1f}) |"
        )
    lines.append("")
    (out / "benchmark_puma_processes.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

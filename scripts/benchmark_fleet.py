"""Fleet calibration throughput: robots per second, locally (1 and 2 jobs) and on a 2-worker Dask LocalCluster.

Writes ``results/fleet_benchmark.csv``. The fleet is
:func:`casadical.fleet.write_synthetic_fleet` (seed 0): PUMA-560-sized robots
(27 parameters) with 30 calibration and 30 validation poses each, started
from the nominal model. Every configuration first calibrates a small warm-up
fleet (kernels built and cached on each worker), then the full fleet into a
fresh folder with ``calibrate-many``'s code path (:func:`casadical.fleet.run_fleet`),
outputs written as the command writes them. ``robots_per_s`` is robots / wall time;
``driver_cpu_ms`` and ``workers_cpu_ms`` are the CPU time per robot of this process and of the local
workers (their sum over the cores bounds robots/s whatever else loads the machine).

The scheduler's overhead per task is measured with tasks that do nothing:
(wall time of K empty tasks on the executor) / K, for the Dask cluster and,
for comparison, for joblib/loky with 2 jobs.

Usage: ``python scripts/benchmark_fleet.py [--robots 1000] [--out results]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from casadical.executor import run_unordered  # noqa: E402
from casadical.fleet import run_fleet, write_synthetic_fleet  # noqa: E402
from casadical.outputs import atomic_write_csv  # noqa: E402


def _noop(x):
    return x


def task_overhead_ms(k: int, jobs: int = -1, scheduler=None) -> float:
    """Wall time per empty task on an executor (ms)."""
    list(run_unordered(_noop, range(8), jobs=jobs, scheduler=scheduler))  # workers up
    t = time.perf_counter()
    n = sum(1 for _ in run_unordered(_noop, range(k), jobs=jobs, scheduler=scheduler))
    assert n == k
    return 1e3 * (time.perf_counter() - t) / k


def _workers_cpu_s() -> float | None:
    """CPU time so far of joblib/loky's live worker processes (psutil), None if it cannot be read."""
    try:
        import psutil

        kids = [p for p in psutil.Process().children() if "loky" in " ".join(p.cmdline())]
        return sum(sum(p.cpu_times()[:2]) for p in kids) if kids else None
    except Exception:  # noqa: BLE001 - psutil missing, a worker gone: no CPU column
        return None


def time_fleet(manifest: Path, warm: Path, work: Path, label: str, **where) -> dict:
    """One timed fleet after a warm-up; with local workers also the CPU time per robot of the driver and of
    the workers (psutil): cores / their sum bounds robots/s on the machine, whatever else loads it."""
    from casadical.compile import join_background

    run_fleet(warm, work / f"warm-{label}", progress=False, jobs=1, figures=where.get("figures", True))
    join_background()  # (this process first) a cold fused kernel compiles in the background; workers load it
    run_fleet(warm, work / f"warm-{label}-w", progress=False, **where)
    local = where.get("scheduler") is None and where.get("jobs", -1) != 1
    k0 = _workers_cpu_s() if local else None
    c0 = time.process_time()
    t = time.perf_counter()
    df = run_fleet(manifest, work / f"out-{label}", progress=False, **where)
    wall = time.perf_counter() - t
    driver = time.process_time() - c0
    k1 = _workers_cpu_s() if k0 is not None else None
    n = len(df)
    return {
        "robots": n,
        "ok": int(df.success.sum()),
        "wall_s": wall,
        "robots_per_s": n / wall,
        "median_robot_s": float(df.time_s.median()),
        "driver_cpu_ms": 1e3 * driver / n,
        "workers_cpu_ms": 1e3 * (k1 - k0) / n if k0 is not None and k1 is not None else float("nan"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=1000, help="fleet size (default 1000)")
    ap.add_argument("--noop-tasks", type=int, default=2000, help="empty tasks for the overhead (default 2000)")
    ap.add_argument("--out", default=str(ROOT / "results"))
    a = ap.parse_args(argv)
    from distributed import LocalCluster

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t = time.perf_counter()
        manifest = write_synthetic_fleet(work / "fleet", a.robots, n_poses=30, seed=0)
        warm = write_synthetic_fleet(work / "warm", 8, n_poses=30, seed=100_000)
        print(f"wrote {a.robots} robots in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        for jobs in (1, 2):
            label = f"local-{jobs}"
            r = time_fleet(manifest, warm, work, label, jobs=jobs)
            rows.append({"executor": "joblib/loky" if jobs > 1 else "in-process", "workers": jobs, **r})
            print(rows[-1], file=sys.stderr)
        rows.append(
            {
                "executor": "joblib/loky (empty tasks)",
                "workers": 2,
                "task_overhead_ms": task_overhead_ms(a.noop_tasks, jobs=2),
            }
        )
        with LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=40
        ) as cluster:
            addr = cluster.scheduler_address
            r = time_fleet(manifest, warm, work, "dask", scheduler=addr)
            rows.append({"executor": "dask LocalCluster", "workers": 2, **r})
            print(rows[-1], file=sys.stderr)
            rows.append(
                {
                    "executor": "dask LocalCluster (empty tasks)",
                    "workers": 2,
                    "task_overhead_ms": task_overhead_ms(a.noop_tasks, scheduler=addr),
                }
            )
    df = pd.DataFrame(
        rows,
        columns=[
            "executor",
            "workers",
            "robots",
            "ok",
            "wall_s",
            "robots_per_s",
            "median_robot_s",
            "driver_cpu_ms",
            "workers_cpu_ms",
            "task_overhead_ms",
        ],
    )
    df["poses_per_robot"] = 30
    df["cpu_count"] = os.cpu_count()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(out / "fleet_benchmark.csv", df, index=False, float_format="%.4g")
    print(df.to_string(index=False))
    print(f"wrote {out / 'fleet_benchmark.csv'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

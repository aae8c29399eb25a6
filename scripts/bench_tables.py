"""Fleet and large-calibrate timings of two source trees, alternated (the tables work of the speed issue).

``python scripts/bench_tables.py fleet BASE NEW [--robots 1000] [--repeats 3]`` runs
:func:`benchmark_fleet.time_fleet` (2 jobs, no figures; the fleet of ``write_synthetic_fleet``, seed 0)
in a subprocess per tree, alternately, and prints each run and the medians;
``python scripts/bench_tables.py cli BASE NEW [--poses 1000000]`` times ``casadical calibrate`` on
``benchmark.make_csv``'s CSV the same way (wall time and peak RSS, :func:`benchmark.run_cli`'s wrapper).
BASE and NEW are source trees (a ``git worktree`` of the baseline commit, and this one).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

_FLEET = """
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[1] + "/scripts")
from benchmark_fleet import time_fleet
from casadical.fleet import write_synthetic_fleet
tmp = Path(tempfile.mkdtemp())
m = write_synthetic_fleet(tmp / "fleet", int(sys.argv[2]), n_poses=30, seed=0)
w = write_synthetic_fleet(tmp / "warm", 8, n_poses=30, seed=100_000)
print(json.dumps(time_fleet(m, w, tmp, "b", jobs=2, figures=False)))
"""


def _run(tree: str, code: str, *args: str, cache: str) -> dict:
    env = dict(os.environ, PYTHONPATH=tree, CASADICAL_CACHE=cache, MPLBACKEND="Agg")
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=tree)
    if p.returncode:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def _cli(tree: str, poses: int, tmp: Path, cache: str) -> dict:
    sys.path.insert(0, str(Path(tree) / "scripts"))
    import benchmark as b

    if not (tmp / f"cal_{poses}.csv").exists():
        b.make_data(poses, tmp)
        b.make_data(100, tmp)
        b.make_csv(poses, tmp)
        b.make_csv(100, tmp)
    model = str(Path(tree) / "problems" / "puma560" / "model.txt")
    # benchmark.run_cli's wrapper, with the CPU seconds of the command's process tree (less load-bound than wall)
    code = b._MEASURE.replace(
        '"rc": p.returncode',
        '"cpu_s": (lambda u: u.ru_utime + u.ru_stime)(resource.getrusage(resource.RUSAGE_CHILDREN)), "rc": p.returncode',
    )
    env = dict(os.environ, PYTHONPATH=tree, CASADICAL_CACHE=cache)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    for f in (100, poses):
        args = ["calibrate", model, str(tmp / f"cal_{f}.csv"), "--out", str(tmp / f"out_{Path(tree).name}_{f}")]
        cmd = [sys.executable, "-c", code, sys.executable, "-m", "casadical", *args]
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)  # cwd: `-m` imports from it
        r = json.loads(p.stdout.strip().splitlines()[-1])
        if r["rc"]:
            raise RuntimeError(r["stderr"])
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("fleet", "cli"))
    ap.add_argument("trees", nargs="+")
    ap.add_argument("--robots", type=int, default=1000)
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    out: dict[str, list] = {t: [] for t in a.trees}
    tmp = Path(tempfile.mkdtemp(prefix="bench-tables-"))
    for _ in range(a.repeats):
        for t in a.trees:
            cache = str(tmp / f"cache-{Path(t).name}")
            r = _run(t, _FLEET, t, str(a.robots), cache=cache) if a.what == "fleet" else _cli(t, a.poses, tmp, cache)
            out[t].append(r)
            print(t, json.dumps(r), flush=True)
    key = "robots_per_s" if a.what == "fleet" else "wall_s"
    for t, rs in out.items():
        extra = (
            ""
            if a.what == "fleet"
            else f", peak {statistics.median(r['peak_mib'] for r in rs):.0f} MiB, "
            f"CPU {statistics.median(r['cpu_s'] for r in rs):.2f} s"
        )
        print(f"{t}: median {key} {statistics.median(r[key] for r in rs):.3f}{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

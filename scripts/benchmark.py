"""Calibration speed: PUMA (24 poses) in-process, 10³–10⁶ synthetic poses, and the CLI end to end.

Writes ``benchmark.csv`` (method, poses, median_s, min_s, peak_mib,
ratio_vs_ipopt, ratio_vs_scipy_lm, repeats, ...), ``benchmark.md`` and
``benchmark_scaling.png`` into ``results/`` — or, with ``--quick``, into
``results/quick/`` (git-ignored), never over the committed full results.

* M = 24: Lei's PUMA data, every method timed in this process, interleaved,
  after one warm-up solve (Functions built and compiled); medians of the
  repeats. Ratios are taken against IPOPT and scipy-lm from the same run.
* M ≥ 10³: a PUMA-geometry robot with known parameters (nominal + fixed
  perturbation, seed 1), joints uniform in ±150°, Gaussian noise 0.05 mm
  (seed 0). Each (method, M) runs in a fresh subprocess that memory-maps the
  data, warms up on a subset, then times the full solve; ``peak_mib`` is that
  process's peak RSS and ``data_mib`` the size of its input arrays.
  IPOPT and scipy-lm are run while their previous size stayed under a minute.
* ``cli:calibrate``, ``cli:identifiability``, ``cli:design`` rows (10⁴, 10⁵,
  10⁶ poses; ``--quick``: 10⁴): each command once in its own subprocess on a
  CSV of the same synthetic data, with a warm kernel cache (one calibration
  on 100 poses first). ``median_s`` is the wall time (one run) and
  ``peak_mib`` the peak RSS over the subprocess tree, as GNU ``time`` ``%M``
  reports it (the largest ``ru_maxrss`` among the processes, via a minimal
  wrapper process and ``RUSAGE_CHILDREN``).
* ``call:buffer`` / ``call:ctypes`` / ``call:bound`` rows: per-call time of the PUMA's fused
  Gram iteration through ``casadi.Function.buffer()`` (``NativeFunction.raw``: every input
  checked and set per call), through a minimal ctypes caller of the same library (the earlier
  implementation), and through the buffer with the per-pose inputs bound once (what the solvers
  use, ``streaming._FusedCall``), interleaved in this process.

* ``compensate:*`` / ``cli:compensate`` rows (issue 25): one prepared PUMA pose target in-process
  (``compensate:one-target``: the generated C through ctypes, ``NativeCompensator``;
  ``compensate:one-target-python``: the Python solver on one row), the generated ``NAME_compensate``
  alone in a C timing loop (``compensate:c-one-target``), and ``compensate`` end to end on 10⁵ and 10⁶
  joint targets (``--quick``: 10⁴). ``--only compensate`` runs just these and replaces them in OUT/benchmark.csv.

* ``shell:*`` / ``fleet:calibrate-many`` rows (issue 28): PUMA ``calibrate`` (24 poses, with validation) in a
  subprocess: ``shell:calibrate-cold`` in a fresh ``CASADICAL_CACHE`` per run (the first run on a new robot;
  median of 3), ``shell:calibrate`` (report.md and figures) and ``shell:calibrate-no-figures`` warm, and
  ``shell:version`` / ``shell:help``, medians of 5 runs; ``calibrate-many``'s code path on 1000 PUMA-size robots
  with 2 jobs and outputs (``scripts/benchmark_fleet.py``'s ``time_fleet``). ``load_1min`` is the machine's
  1-minute load average when the runs started. ``--only shell`` runs just these rows.

Usage: ``python scripts/benchmark.py [--quick] [--out DIR] [--only compensate|shell]``. The last line
printed is ``puma_two_step_ms=<median> puma_varpro_ms=<median> ratio_vs_ipopt=<x>
varpro_ratio_vs_ipopt=<x> ratio_vs_scipy_lm=<y> cli_calibrate_1e6_s=<wall>`` (key=value; the ratios
are IPOPT's PUMA median over two-step's, resp. varpro's, from the same run).
"""

from __future__ import annotations

import argparse
import json
import os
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
from casadical.compile import join_background  # noqa: E402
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
    if join_background() > 0.01:  # a cold fused kernel compiled in the background: warm up on it again
        for k, (m, o) in METHODS.items():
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
        rows.append(
            {
                "method": k,
                "poses": 24,
                "median_s": float(np.median(times[k])),
                "min_s": float(np.min(times[k])),
                "peak_mib": np.nan,
                "repeats": repeats,
                "iterations": r.iterations,
                "success": r.success,
                "cost_mm2": r.cost,
                "max_abs_diff_vs_dense": float(np.max(np.abs(r.eta - ref.eta))),
                "rel_cost_diff_vs_dense": float(r.cost / ref.cost - 1),
                "data_mib": np.nan,
                "where": "in-process",
            }
        )
    return pd.DataFrame(rows)


def make_data(M: int, path: Path) -> None:
    """Synthetic PUMA-geometry measurements, generated in chunks, saved as .npy."""
    pu = cc.puma560()
    m = pu.model
    rng = np.random.default_rng(1)
    eta = m.eta_nominal + rng.normal(0, 1, m.n_params) * np.where(
        np.isin(np.arange(m.n_params), m.rot_index), 0.005, 1.0
    )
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
    data_mib = (meas.q.nbytes + meas.p.nbytes) / 2**20
    m, o = METHODS[method]
    prep = prepare(pu.model, meas, Options())
    warm = meas.subset(np.arange(min(M, 5000)))
    solve_prepared(prepare(pu.model, warm, Options()), m, **o)  # build + compile outside the timing
    join_background()
    times, r = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        r = solve_prepared(prep, m, **o)
        times.append(time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    eta_true = np.load(Path(datadir) / "eta_true.npy")
    np.save(Path(datadir) / f"eta_{method}_{M}.npy", r.eta)
    print(
        json.dumps(
            {
                "method": method,
                "poses": M,
                "median_s": float(np.median(times)),
                "min_s": float(np.min(times)),
                "peak_mib": float(max(peak, kids)),
                "repeats": repeats,
                "iterations": r.iterations,
                "success": bool(r.success),
                "cost_mm2": float(r.cost),
                "data_mib": data_mib,
                "max_param_err_vs_truth": float(np.max(np.abs(r.eta - eta_true))),
                "where": "subprocess",
            }
        )
    )


def make_csv(M: int, path: Path) -> Path:
    """The synthetic data of :func:`make_data` as a measurement CSV (deg, mm)."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    Q, P = np.load(path / f"Q_{M}.npy"), np.load(path / f"P_{M}.npy")
    cols = {"pose": np.arange(1, M + 1)}
    cols.update({f"q{j + 1}": Q[:, j] for j in range(Q.shape[1])})
    cols.update({c: P[:, j] for j, c in enumerate("xyz")})
    f = path / f"cal_{M}.csv"
    pcsv.write_csv(pa.table(cols), f)
    return f


#: the wrapper process of :func:`run_cli`: imports nothing heavy, since a forked child's RSS starts at
#: its parent's (GNU time is a small C program for the same reason)
_MEASURE = """
import json, resource, subprocess, sys, time
t = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
wall = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print(json.dumps({"wall_s": wall, "peak_mib": peak, "rc": p.returncode, "stderr": p.stderr[-1500:]}))
"""


def byte_compile() -> None:
    """Write casadical's .pyc files, as installing the wheel does, before any command is timed.

    An editable checkout under ``PYTHONDONTWRITEBYTECODE=1`` (set on the machines this ran on) has none,
    and every command then compiled casadical's ~110 modules from source: 0.07 s of the warm PUMA
    ``calibrate --no-figures`` (0.40 against 0.33 s).
    """
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "casadical")], check=True)


def run_cli(args: list[str], timeout: float, env_extra: dict | None = None) -> dict:
    """One CLI command: wall time and peak RSS over its process tree (max ru_maxrss, as GNU time %M)."""
    cmd = [sys.executable, "-c", _MEASURE, sys.executable, "-m", "casadical", *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), **(env_extra or {}))
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if p.returncode != 0 or not p.stdout.strip():
        raise RuntimeError(f"measuring {' '.join(args)} failed: {p.stderr[-1000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def cli_rows(sizes: list[int], tmp: Path, timeout: float) -> list[dict]:
    """calibrate / identifiability / design end to end, one subprocess each (see the module docstring)."""
    model = str(ROOT / "problems" / "puma560" / "model.txt")
    rows = []
    make_data(100, tmp)
    warm = str(make_csv(100, tmp))
    for backend in ("auto", "gram"):  # warm kernel cache: 100 poses take the dense path, 10⁵ the Gram kernels
        run_cli(["calibrate", model, warm, "--out", str(tmp / "warm"), "--backend", backend], timeout)
    for M in sizes:
        make_data(M, tmp)
        f = str(make_csv(M, tmp))
        data_mib = Path(f).stat().st_size / 2**20
        cmds = {
            "cli:calibrate": ["calibrate", model, f, "--out", str(tmp / f"out_{M}")],
            "cli:identifiability": ["identifiability", model, f],
            "cli:design": ["design", model, f, "-k", "30", "--out", str(tmp / f"chosen_{M}.csv")],
        }
        for label, args in cmds.items():
            print(f"  {label} M={M} ...", file=sys.stderr, flush=True)
            try:
                r = run_cli(args, timeout)
                ok = r["rc"] == 0
                if not ok:
                    print(f"    exit {r['rc']}: {r['stderr'][-300:]}", file=sys.stderr)
            except (subprocess.TimeoutExpired, RuntimeError) as exc:
                r, ok = {"wall_s": np.nan, "peak_mib": np.nan}, False
                print(f"    failed or timed out ({timeout:.0f} s): {exc}", file=sys.stderr)
            rows.append(
                {
                    "method": label,
                    "poses": M,
                    "median_s": r["wall_s"],
                    "min_s": r["wall_s"],
                    "peak_mib": r["peak_mib"],
                    "repeats": 1,
                    "success": ok,
                    "data_mib": data_mib,
                    "where": "cli subprocess (CSV input, warm kernel cache)",
                }
            )
    return rows


def _shell_row(label: str, args: list[str], repeats: int, tmp: Path, fresh_cache: bool = False) -> dict:
    """``repeats`` subprocesses of one command: median and min wall, median peak RSS, median 1-min load."""
    walls, peaks, loads = [], [], []
    for i in range(repeats):
        env = {"CASADICAL_CACHE": str(tmp / f"cold-cache-{label}-{i}")} if fresh_cache else None
        loads.append(os.getloadavg()[0])  # the load the run meets (before it adds its own)
        r = run_cli(args, 120, env)
        if r["rc"] != 0:
            raise RuntimeError(f"{label}: exit {r['rc']}: {r['stderr'][-300:]}")
        walls.append(r["wall_s"])
        peaks.append(r["peak_mib"])
    return {
        "method": label,
        "poses": 24,
        "median_s": float(np.median(walls)),
        "min_s": float(np.min(walls)),
        "peak_mib": float(np.median(peaks)),
        "repeats": repeats,
        "success": True,
        "load_1min": float(np.median(loads)),
        "where": "cli subprocess, .pyc written, "
        + ("fresh CASADICAL_CACHE per run (cold)" if fresh_cache else "warm cache"),
    }


def shell_rows(tmp: Path, repeats: int = 5, cold_repeats: int = 3) -> list[dict]:
    """What a user runs from the shell on the PUMA (24 poses), one subprocess per run (issue 28).

    ``shell:calibrate-cold``: the first run on a robot not seen before (an empty kernel cache per run);
    ``shell:calibrate`` with report.md and figures, ``shell:calibrate-no-figures``, ``shell:version`` and
    ``shell:help``: warm kernel cache, medians of ``repeats`` runs.
    """
    pu = ROOT / "problems" / "puma560"
    cal = ["calibrate", str(pu / "model.txt"), str(pu / "calibration.csv"), "--validate", str(pu / "validation.csv")]
    rows = [_shell_row("shell:calibrate-cold", cal + ["--out", str(tmp / "shell-cold")], cold_repeats, tmp, True)]
    run_cli(cal + ["--out", str(tmp / "shell-warm")], 120)  # warm the kernel cache (and the OS's file cache)
    for label, extra in (("shell:calibrate", []), ("shell:calibrate-no-figures", ["--no-figures"])):
        rows.append(_shell_row(label, cal + ["--out", str(tmp / "shell-warm")] + extra, repeats, tmp))
    rows.append(_shell_row("shell:version", ["--version"], repeats, tmp))
    rows.append(_shell_row("shell:help", ["--help"], repeats, tmp))
    for r in rows[-2:]:
        r["poses"] = 0
    return rows


def fleet_row(tmp: Path, robots: int, jobs: int = 2, figures: bool = False) -> dict:
    """``calibrate-many``'s code path on ``robots`` PUMA-size robots, ``jobs`` workers, outputs written
    (:func:`benchmark_fleet.time_fleet`: a warm-up fleet first); ``median_s`` is the wall time.

    Without figures by default: the issue's fleet line counts the output tables (figures cost seconds
    per robot on a loaded machine and would measure matplotlib, not the fleet path)."""
    sys.path.insert(0, str(ROOT / "scripts"))
    from benchmark_fleet import time_fleet

    from casadical.fleet import write_synthetic_fleet

    manifest = write_synthetic_fleet(tmp / "fleet", robots, n_poses=30, seed=0)
    warm = write_synthetic_fleet(tmp / "fleet-warm", 8, n_poses=30, seed=100_000)
    load = os.getloadavg()[0]
    r = time_fleet(manifest, warm, tmp, f"bench-{jobs}", jobs=jobs, figures=figures)
    return {
        "method": "fleet:calibrate-many",
        "poses": 30,
        "median_s": r["wall_s"],
        "min_s": r["wall_s"],
        "repeats": 1,
        "success": r["ok"] == r["robots"],
        "robots": r["robots"],
        "robots_per_s": r["robots_per_s"],
        "load_1min": load,
        "where": f"in-process run_fleet, {jobs} jobs, {robots} robots of 30 poses, outputs written"
        + ("" if figures else " (no figures)")
        + (
            f"; CPU a robot: driver {r['driver_cpu_ms']:.1f} ms, workers {r['workers_cpu_ms']:.1f} ms "
            f"({jobs} cores / their sum: {jobs * 1e3 / (r['driver_cpu_ms'] + r['workers_cpu_ms']):.0f} robots/s)"
            if np.isfinite(r.get("workers_cpu_ms", np.nan))
            else ""
        ),
    }


def memory_rows(sizes: list[int], tmp: Path, timeout: float) -> list[dict]:
    """Peak RSS of loading alone (``mem:load``) and of ``fk --out`` (``mem:fk``), one subprocess each.

    ``data_mib`` is the size of the loaded arrays (q, p, pose labels: 80 bytes a PUMA pose), so
    ``peak_mib`` minus the 10⁴-pose row shows what grows with the number of poses beyond the data.
    Reuses the CSVs of :func:`cli_rows` (made again if absent).
    """
    model = str(ROOT / "problems" / "puma560" / "model.txt")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    load = "import sys, casadical as cc; cc.load_measurements(sys.argv[2], cc.load_model(sys.argv[1]))"
    rows = []
    for M in sizes:
        f = tmp / f"cal_{M}.csv"
        if not f.exists():
            make_data(M, tmp)
            make_csv(M, tmp)
        cmds = {
            "mem:load": [sys.executable, "-c", load, model, str(f)],
            "mem:fk": [sys.executable, "-m", "casadical", "fk", model, str(f), "--out", str(tmp / f"fk_{M}.csv")],
        }
        for label, cmd in cmds.items():
            print(f"  {label} M={M} ...", file=sys.stderr, flush=True)
            try:
                p = subprocess.run(
                    [sys.executable, "-c", _MEASURE, *cmd],
                    capture_output=True,
                    text=True,
                    timeout=timeout,
                    env=env,
                    cwd=str(tmp),
                )
                r = json.loads(p.stdout.strip().splitlines()[-1])
                ok = r["rc"] == 0
            except (subprocess.TimeoutExpired, ValueError, IndexError) as exc:
                r, ok = {"wall_s": np.nan, "peak_mib": np.nan}, False
                print(f"    failed or timed out: {exc}", file=sys.stderr)
            rows.append(
                {
                    "method": label,
                    "poses": M,
                    "median_s": r["wall_s"],
                    "min_s": r["wall_s"],
                    "peak_mib": r["peak_mib"],
                    "repeats": 1,
                    "success": ok,
                    "data_mib": 80 * M / 2**20,
                    "where": "subprocess (CSV input); data_mib = loaded arrays",
                }
            )
    return rows


class _CtypesCall:
    """The earlier hand-written caller of a compiled CasADi function (for the call:ctypes row)."""

    def __init__(self, so: str, name: str, n_in: int, n_out: int, out_sizes: list[int]):
        import ctypes

        self.lib = ctypes.CDLL(so)
        self.fn = getattr(self.lib, name)
        sz = [ctypes.c_longlong() for _ in range(4)]
        getattr(self.lib, name + "_work")(*[ctypes.byref(x) for x in sz])
        self.iw = np.zeros(max(sz[2].value, 1), dtype=np.int64)
        self.w = np.zeros(max(sz[3].value, 1))
        self.arg = (ctypes.c_void_p * max(sz[0].value, 1))()
        self.res = (ctypes.c_void_p * max(sz[1].value, 1))()
        self.out = [np.zeros(k) for k in out_sizes]
        for i, o in enumerate(self.out):
            self.res[i] = o.ctypes.data
        self.fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]

    def __call__(self, *inputs):
        for i, a in enumerate(inputs):
            self.arg[i] = a.ctypes.data
        self.fn(self.arg, self.res, self.iw.ctypes.data, self.w.ctypes.data, 0)
        return [o.copy() for o in self.out]


def call_overhead(repeats: int) -> pd.DataFrame:
    """Per-call time of the fused PUMA kernel: Function.buffer() vs the ctypes caller (interleaved)."""
    from casadical.solvers.streaming import _FusedCall, joint_features, kernels_for

    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    kernels_for(prep.kin).fused(prep.M)
    join_background()
    nf = kernels_for(prep.kin).fused(prep.M)
    if not hasattr(nf.f, "_casadical_so"):
        return pd.DataFrame()  # no compiler (the VM): nothing to compare
    f = nf.f
    r = prep.free_model.split(prep.eta0)[0].copy()
    X = np.ascontiguousarray(joint_features(None, prep.Q))
    P, W = np.ascontiguousarray(prep.P), np.ones((1, prep.M))
    ct = _CtypesCall(
        f._casadical_so, f.name(), f.n_in(), f.n_out(), [f.sparsity_out(i).nnz() for i in range(f.n_out())]
    )
    bound = _FusedCall(nf, X, P, W)
    calls = {
        "call:buffer": lambda: nf.raw(r, X, P, W),
        "call:ctypes": lambda: ct(r, X, P, W),
        "call:bound": lambda: bound(r),
    }
    np.testing.assert_allclose(calls["call:buffer"]()[0], calls["call:ctypes"]()[0], rtol=1e-12)
    np.testing.assert_allclose(calls["call:bound"]()[0], calls["call:ctypes"]()[0], rtol=1e-12)
    times = {k: [] for k in calls}
    n = 300  # short interleaved blocks: a loaded machine's drift hits both callers alike
    for _ in range(repeats):
        for k, fn in calls.items():
            t = time.perf_counter()
            for _ in range(n):
                fn()
            times[k].append((time.perf_counter() - t) / n)
    return pd.DataFrame(
        [
            {
                "method": k,
                "poses": 24,
                "median_s": float(np.median(v)),
                "min_s": float(np.min(v)),
                "repeats": repeats,
                "where": "in-process, per call",
            }
            for k, v in times.items()
        ]
    )


def _compensate_models(tmp: Path):
    """A perturbed PUMA (1 mm, 0.1°, seed 0) as the calibrated robot, the appendix B.3 pose model as nominal."""
    import math

    nom = cc.load_model(ROOT / "problems" / "puma560" / "model_orientation.txt")
    rng = np.random.default_rng(0)
    eta = nom.eta_nominal.copy()
    eta[nom.trans_index] += rng.normal(0, 1.0, nom.n_trans)
    eta[nom.rot_index] += rng.normal(0, math.radians(0.1), nom.n_rot)
    cal = nom.with_parameters(eta)
    cc.write_model(cal, tmp / "comp_cal.txt")
    return cal, nom


def compensate_rows(tmp: Path, sizes: list[int], timeout: float) -> list[dict]:
    """Issue 25's rows: one prepared PUMA target in-process (generated C through ctypes, and the Python
    solver), the generated C alone (a C timing loop), and ``compensate`` end to end on joint targets."""
    from casadical.codegen import build_c
    from casadical.compensation import Compensator
    from casadical.compensation_c import NativeCompensator, export_compensate_c_for

    cal, nom = _compensate_models(tmp)
    comp = Compensator(cal, nom)
    Q = np.random.default_rng(1).uniform(-1.5, 1.5, (2000, 6))
    T = np.einsum("ij,mjk->mik", comp.T_reg, comp.fk("nom", Q))
    nc = NativeCompensator(comp)
    solver = comp.solver("cal", True)
    solver.solve(Q[:1], T[:1])
    rows = []
    for label, fn, K, reps in (
        ("compensate:one-target", lambda i: nc.solve(Q[i], T[i]), 2000, 15),
        ("compensate:one-target-python", lambda i: solver.solve(Q[i : i + 1], T[i : i + 1]), 200, 5),
    ):
        per = []
        for _ in range(reps):
            t = time.perf_counter()
            for i in range(K):
                fn(i)
            per.append((time.perf_counter() - t) / K)
        rows.append(
            {
                "method": label,
                "poses": 1,
                "median_s": float(np.median(per)),
                "min_s": float(np.min(per)),
                "repeats": reps,
                "success": True,
                "where": "in-process, PUMA pose target, per target ("
                + ("generated C via ctypes" if label.endswith("target") else "Python solver")
                + ")",
            }
        )
    d = tmp / "comp_c"
    r = export_compensate_c_for(comp, d, "pz")
    (d / "bench.c").write_text(_C_BENCH)
    exe = build_c([d / "bench.c", r["c"]], d / "bench", extra=["-D_POSIX_C_SOURCE=199309L"])
    per = [
        float(subprocess.run([str(exe)], capture_output=True, text=True, timeout=timeout).stdout.split()[0])
        for _ in range(7)
    ]
    rows.append(
        {
            "method": "compensate:c-one-target",
            "poses": 1,
            "median_s": float(np.median(per)) * 1e-6,
            "min_s": float(np.min(per)) * 1e-6,
            "repeats": 7,
            "success": True,
            "where": "generated C (-O2) timing loop over 20000 PUMA joint targets in ±1 rad, per target",
        }
    )
    model, nomf = str(tmp / "comp_cal.txt"), str(ROOT / "problems" / "puma560" / "model_orientation.txt")
    rng = np.random.default_rng(2)
    warm = tmp / "comp_targets_100.csv"
    _joint_csv(warm, rng.uniform(-80, 80, (100, 6)))
    run_cli(["compensate", model, str(warm), "--nominal", nomf, "--out", str(tmp / "comp_warm")], timeout)
    for M in sizes:
        f = tmp / f"comp_targets_{M}.csv"
        _joint_csv(f, rng.uniform(-80, 80, (M, 6)))
        print(f"  cli:compensate M={M} ...", file=sys.stderr, flush=True)
        try:
            res = run_cli(
                ["compensate", model, str(f), "--nominal", nomf, "--out", str(tmp / f"comp_out_{M}")], timeout
            )
            ok = res["rc"] == 0
        except (subprocess.TimeoutExpired, RuntimeError) as exc:
            res, ok = {"wall_s": np.nan, "peak_mib": np.nan}, False
            print(f"    failed or timed out: {exc}", file=sys.stderr)
        rows.append(
            {
                "method": "cli:compensate",
                "poses": M,
                "median_s": res["wall_s"],
                "min_s": res["wall_s"],
                "peak_mib": res["peak_mib"],
                "repeats": 1,
                "success": ok,
                "data_mib": f.stat().st_size / 2**20,
                "where": "cli subprocess, PUMA joint targets (pose matched), warm kernel cache",
            }
        )
    return rows


def _joint_csv(path: Path, q_deg: np.ndarray) -> None:
    with open(path, "w") as fh:
        fh.write("pose," + ",".join(f"q{j + 1}" for j in range(q_deg.shape[1])) + "\n")
        np.savetxt(
            fh, np.column_stack([np.arange(len(q_deg)), q_deg]), fmt=["%d"] + ["%.6f"] * q_deg.shape[1], delimiter=","
        )


_C_BENCH = r"""#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "pz_compensate.h"
int main(void) {
  int M = 20000, i, j, st, ok = 0; double q[6], qo[6], acc = 0.0; struct timespec a, b;
  srand(1);
  clock_gettime(CLOCK_MONOTONIC, &a);
  for (i = 0; i < M; ++i) {
    for (j = 0; j < 6; ++j) q[j] = (rand() / (double)RAND_MAX - 0.5) * 2.0;
    pz_compensate(q, qo, &st); ok += st == 0; acc += qo[0];
  }
  clock_gettime(CLOCK_MONOTONIC, &b);
  printf("%.4f %d %g\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / M / 1e3, ok, acc);
  return 0;
}
"""


def run_child(M, method, repeats, datadir, timeout=600):
    cmd = [sys.executable, __file__, "--child", str(M), method, str(repeats), datadir]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"{method} M={M} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="PUMA and 10³ poses (no IPOPT there), < 1 minute")
    ap.add_argument("--out", default=None, help="output folder (default results/, with --quick results/quick/)")
    ap.add_argument("--no-cli", action="store_true", help="skip the end-to-end CLI rows")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--replot", action="store_true", help="only redraw the figure from OUT/benchmark.csv")
    ap.add_argument(
        "--only",
        choices=["compensate", "shell"],
        default=None,
        help="run only these rows and replace them in OUT/benchmark.csv (and benchmark.md)",
    )
    a = ap.parse_args(argv)
    if a.out is None:
        a.out = str(ROOT / "results" / "quick") if a.quick else str(ROOT / "results")
    if a.replot:
        df = pd.read_csv(Path(a.out) / "benchmark.csv")
        plot(df, Path(a.out) / "benchmark_scaling.png")
        write_summary(df, Path(a.out) / "benchmark.md")
        return
    if a.child:
        child(int(a.child[0]), a.child[1], int(a.child[2]), a.child[3])
        return
    if a.only == "compensate":
        _only_compensate(Path(a.out), a.quick)
        return
    if a.only == "shell":
        _only_shell(Path(a.out), a.quick)
        return
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    byte_compile()
    print("PUMA, 24 poses, in-process ...", file=sys.stderr, flush=True)
    df = puma_in_process(repeats=7 if a.quick else 31)
    df = pd.concat([df, call_overhead(15 if a.quick else 61)], ignore_index=True)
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
                        rec["max_abs_diff_vs_dense"] = float(
                            np.max(np.abs(np.load(Path(tmp) / f"eta_{rec['method']}_{M}.npy") - ed))
                        )
        if not a.no_cli:
            print("CLI end to end ...", file=sys.stderr, flush=True)
            rows += cli_rows(
                [10_000] if a.quick else [10_000, 100_000, 1_000_000], Path(tmp), timeout=300 if a.quick else 900
            )
            rows += memory_rows(
                [10_000] if a.quick else [10_000, 100_000, 1_000_000], Path(tmp), timeout=300 if a.quick else 900
            )
            rows += compensate_rows(
                Path(tmp), [10_000] if a.quick else [100_000, 1_000_000], timeout=300 if a.quick else 900
            )
            print("shell runs and the fleet ...", file=sys.stderr, flush=True)
            rows += shell_rows(Path(tmp), repeats=3 if a.quick else 5, cold_repeats=1 if a.quick else 3)
            rows.append(fleet_row(Path(tmp), 100 if a.quick else 1000))
    df = pd.concat([df, pd.DataFrame(rows)], ignore_index=True)
    for M, g in df[df["method"].isin(list(METHODS))].groupby("poses"):
        for ref, col in (("ipopt", "ratio_vs_ipopt"), ("scipy-lm", "ratio_vs_scipy_lm")):
            base = g.loc[g["method"] == ref, "median_s"]
            df.loc[g.index, col] = (float(base.iloc[0]) / g["median_s"]) if len(base) else np.nan
    cols = [
        "method",
        "poses",
        "median_s",
        "min_s",
        "peak_mib",
        "ratio_vs_ipopt",
        "ratio_vs_scipy_lm",
        "repeats",
        "iterations",
        "success",
        "cost_mm2",
        "data_mib",
        "max_abs_diff_vs_dense",
        "rel_cost_diff_vs_dense",
        "max_param_err_vs_truth",
        "load_1min",
        "robots",
        "robots_per_s",
        "where",
    ]
    df = df.reindex(columns=cols)
    df.to_csv(out / "benchmark.csv", index=False, float_format="%.6g")
    plot(df, out / "benchmark_scaling.png")
    write_summary(df, out / "benchmark.md")
    print(
        df[["method", "poses", "median_s", "peak_mib", "ratio_vs_ipopt", "ratio_vs_scipy_lm"]].to_string(index=False),
        file=sys.stderr,
    )
    print(f"total {time.perf_counter() - t_all:.1f} s; wrote {out / 'benchmark.csv'}", file=sys.stderr)
    p = df[(df["poses"] == 24)].set_index("method")
    c6 = df[(df["method"] == "cli:calibrate") & (df["poses"] == 1_000_000)]["median_s"]
    print(
        f"puma_two_step_ms={1e3 * p.loc['two-step', 'median_s']:.3f} "
        f"puma_varpro_ms={1e3 * p.loc['varpro', 'median_s']:.3f} "
        f"ratio_vs_ipopt={p.loc['two-step', 'ratio_vs_ipopt']:.1f} "
        f"varpro_ratio_vs_ipopt={p.loc['varpro', 'ratio_vs_ipopt']:.1f} "
        f"ratio_vs_scipy_lm={p.loc['two-step', 'ratio_vs_scipy_lm']:.1f} "
        f"cli_calibrate_1e6_s={float(c6.iloc[0]) if len(c6) else float('nan'):.2f}"
    )


def _only_compensate(out: Path, quick: bool) -> None:
    """``--only compensate``: the compensate rows, replacing earlier ones in OUT/benchmark.csv."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        rows = pd.DataFrame(
            compensate_rows(Path(tmp), [10_000] if quick else [100_000, 1_000_000], timeout=300 if quick else 900)
        )
    f = out / "benchmark.csv"
    old = pd.read_csv(f) if f.exists() else pd.DataFrame(columns=rows.columns)
    keep = ~(old["method"].astype(str).str.startswith("compensate:") | (old["method"] == "cli:compensate"))
    df = pd.concat([old[keep], rows], ignore_index=True)
    df.to_csv(f, index=False, float_format="%.6g")
    write_summary(df, out / "benchmark.md")
    print(rows[["method", "poses", "median_s", "min_s", "peak_mib"]].to_string(index=False), file=sys.stderr)


def _only_shell(out: Path, quick: bool) -> None:
    """``--only shell``: the shell and fleet rows, replacing earlier ones in OUT/benchmark.csv."""
    out.mkdir(parents=True, exist_ok=True)
    byte_compile()
    with tempfile.TemporaryDirectory() as tmp:
        rows = shell_rows(Path(tmp), repeats=3 if quick else 5, cold_repeats=1 if quick else 3)
        rows.append(fleet_row(Path(tmp), 100 if quick else 1000))
    rows = pd.DataFrame(rows)
    f = out / "benchmark.csv"
    old = pd.read_csv(f) if f.exists() else pd.DataFrame(columns=rows.columns)
    keep = ~old["method"].astype(str).str.startswith(("shell:", "fleet:"))
    df = pd.concat([old[keep], rows], ignore_index=True)
    df.to_csv(f, index=False, float_format="%.6g")
    write_summary(df, out / "benchmark.md")
    print(
        rows[["method", "poses", "median_s", "min_s", "peak_mib", "load_1min", "robots_per_s"]].to_string(index=False),
        file=sys.stderr,
    )


def _shell_summary(get, yes) -> list[str]:
    """The shell and fleet lines of issue 28's table (rows absent: 'nan', not met)."""
    L = []
    for label, what, lim in (
        ("shell:calibrate-cold", "first `calibrate` of a new robot (empty kernel cache), PUMA", 2.0),
        ("shell:calibrate", "warm `calibrate` PUMA with report.md and figures", 0.8),
        ("shell:calibrate-no-figures", "warm `calibrate --no-figures` PUMA", 0.35),
    ):
        w, ld = get(label, 24, "median_s"), get(label, 24, "load_1min")
        L.append(f"| {what} ≤ {lim:g} s | {w:.2f} s (load {ld:.1f}) | {yes(w <= lim)} |")
    v, h = get("shell:version", 0, "median_s"), get("shell:help", 0, "median_s")
    L.append(f"| `casadical --version`, `--help` ≤ 0.15 s | {v:.2f} s, {h:.2f} s | {yes(max(v, h) <= 0.15)} |")
    rps = get("fleet:calibrate-many", 30, "robots_per_s")
    L.append(
        f"| `calibrate-many`, PUMA-size robots, 2 jobs, with outputs ≥ 150 robots/s | {rps:.1f} robots/s "
        f"({get('fleet:calibrate-many', 30, 'robots'):.0f} robots) | {yes(rps >= 150)} |"
    )
    return L


def _compensate_summary(get, yes) -> list[str]:
    """The four targets of issue 25 (rows absent: 'nan', not met)."""
    one, c1 = get("compensate:one-target", 1, "median_s") * 1e6, get("compensate:c-one-target", 1, "median_s") * 1e6
    py = get("compensate:one-target-python", 1, "median_s") * 1e6
    L = [
        f"| compensate: one prepared PUMA target in-process ≤ 30 µs | {one:.1f} µs (generated C via ctypes; the "
        f"Python solver {py:.0f} µs) | {yes(one <= 30)} |"
    ]
    for M, lim in ((100_000, 3.0), (1_000_000, 20.0)):
        w, m = get("cli:compensate", M, "median_s"), get("cli:compensate", M, "peak_mib")
        ok = w <= lim and (M < 1_000_000 or m <= 1024)
        L.append(
            f"| `compensate` end to end, {M:.0e} joint targets ≤ {lim:g} s"
            + (" and ≤ 1 GiB" if M == 1_000_000 else "")
            + f" | {w:.2f} s, {m:.0f} MiB | {yes(ok)} |"
        )
    L.append(f"| generated C `NAME_compensate`, one target ≤ 5 µs | {c1:.2f} µs | {yes(c1 <= 5)} |")
    return L


def write_summary(df: pd.DataFrame, path: Path) -> None:
    """A short markdown summary, every number taken from ``df``."""

    def get(method, M, col):
        r = df[(df["method"] == method) & (df["poses"] == M)]
        return float(r[col].iloc[0]) if len(r) else float("nan")

    def yes(ok):
        return "yes" if ok else "no"

    L = [
        "# Calibration speed (written by scripts/benchmark.py)",
        "",
        "Medians over the repeats in `benchmark.csv`; ratios against IPOPT and scipy-lm measured in the same run. "
        "`two-step`/`varpro` are the Gram-kernel backends (compiled; the default at every size), `*-dense` the QR "
        "reference implementations. `cli:*` rows: one run of the command in a subprocess on a CSV, warm kernel "
        "cache, wall time and peak RSS over the process tree.",
        "",
        "| target | measured | met |",
        "|---|---|---|",
    ]
    t24, v24 = get("two-step", 24, "median_s") * 1e3, get("varpro", 24, "median_s") * 1e3
    ri, rv = get("two-step", 24, "ratio_vs_ipopt"), get("varpro", 24, "ratio_vs_ipopt")
    L.append(f"| PUMA (24 poses) two-step ≤ 0.5 ms | {t24:.3f} ms | {yes(t24 <= 0.5)} |")
    L.append(f"| PUMA (24 poses) varpro ≤ 0.7 ms | {v24:.3f} ms | {yes(v24 <= 0.7)} |")
    L.append(
        f"| ≥ 30× faster than IPOPT (PUMA, same run) | two-step {ri:.0f}×, varpro {rv:.0f}× | "
        f"{yes(ri >= 30 and rv >= 30)} |"
    )
    for M, lim in ((100_000, 2.0), (1_000_000, 4.0)):
        w, m = get("cli:calibrate", M, "median_s"), get("cli:calibrate", M, "peak_mib")
        mem = f", {m:.0f} MiB" if np.isfinite(m) else ""
        ok = w <= lim and (M < 1_000_000 or m <= 512)
        L.append(
            f"| `calibrate` end to end, {M:.0e} poses ≤ {lim:g} s"
            + (" and ≤ 512 MiB" if M == 1_000_000 else "")
            + f" | {w:.2f} s{mem} | {yes(ok)} |"
        )
    w, m = get("cli:identifiability", 1_000_000, "median_s"), get("cli:identifiability", 1_000_000, "peak_mib")
    L.append(f"| `identifiability` 10⁶ poses ≤ 10 s, ≤ 1 GiB | {w:.2f} s, {m:.0f} MiB | {yes(w <= 10 and m <= 1024)} |")
    w, m = get("cli:design", 1_000_000, "median_s"), get("cli:design", 1_000_000, "peak_mib")
    L.append(
        f"| `design -k 30` of 10⁶ candidates ≤ 60 s, ≤ 2 GiB | {w:.2f} s, {m:.0f} MiB | {yes(w <= 60 and m <= 2048)} |"
    )
    v6 = get("varpro", 1_000_000, "median_s")
    L.append(f"| varpro solve 10⁶ poses ≤ 6 s | {v6:.2f} s | {yes(v6 <= 6)} |")
    t6, m6 = get("two-step", 1_000_000, "median_s"), get("two-step", 1_000_000, "peak_mib")
    L.append(
        f"| two-step solve 10⁶ poses (solve only) | {t6:.2f} s, {m6:.0f} MiB (input arrays "
        f"{get('two-step', 1_000_000, 'data_mib'):.0f} MiB) | — |"
    )
    cb, ct = get("call:buffer", 24, "median_s") * 1e6, get("call:ctypes", 24, "median_s") * 1e6
    cbm, ctm = get("call:buffer", 24, "min_s") * 1e6, get("call:ctypes", 24, "min_s") * 1e6
    L.append(
        f"| fused PUMA iteration per call: `Function.buffer()` vs ctypes (median; min) | {cb:.1f} vs "
        f"{ct:.1f} µs; {cbm:.1f} vs {ctm:.1f} µs | — |"
    )
    L.append(
        f"| fused PUMA iteration per call, inputs bound once (what the solvers use; median, min) | "
        f"{get('call:bound', 24, 'median_s') * 1e6:.1f} µs, {get('call:bound', 24, 'min_s') * 1e6:.1f} µs | — |"
    )
    if (df["method"].astype(str).str.contains("compensate")).any():
        L += _compensate_summary(get, yes)
    if (df["method"].astype(str).str.startswith(("shell:", "fleet:"))).any():
        L += _shell_summary(get, yes)
    L.append("")
    L.append(
        "End to end by size (wall s / peak MiB): "
        + "; ".join(
            f"{lab} "
            + ", ".join(
                f"{int(M)}: {get(lab, M, 'median_s'):.2f}/{get(lab, M, 'peak_mib'):.0f}"
                for M in sorted(df.loc[df["method"] == lab, "poses"].unique())
            )
            for lab in ("cli:calibrate", "cli:identifiability", "cli:design")
            if (df["method"] == lab).any()
        )
        + "."
    )
    L += [
        "",
        "Peak memory of the two-step solve by number of poses (whole process, MiB): "
        + ", ".join(
            f"{int(M)}: {get('two-step', M, 'peak_mib'):.0f}"
            for M in sorted(df.loc[df["method"] == "two-step", "poses"].unique())
            if M > 24
        )
        + ".",
        "",
        "Accuracy of the Gram-matrix solve against the dense QR solve (max |Δη|, rad/mm): "
        + ", ".join(
            f"{int(M)} poses {get('two-step', M, 'max_abs_diff_vs_dense'):.1e}"
            for M in sorted(df["poses"].unique())
            if np.isfinite(get("two-step", M, "max_abs_diff_vs_dense"))
        )
        + ".",
        "",
    ]
    path.write_text("\n".join(L))


def plot(df: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {
        "two-step": "two-step (Gram kernels, compiled)",
        "varpro": "varpro GP + LM (Gram kernels, compiled)",
        "two-step-dense": "two-step (dense QR, reference)",
        "varpro-dense": "varpro (dense)",
        "standard": "standard (dense QR)",
        "ipopt": "IPOPT (full problem)",
        "scipy-lm": "scipy least_squares lm",
    }
    fig, ax = plt.subplots(figsize=(8, 5))
    for method, g in df[df["method"].isin(list(METHODS))].groupby("method"):
        g = g.sort_values("poses")
        ax.loglog(g["poses"], g["median_s"], "o-", label=labels.get(method, method))
    ax.axhline(4, color="grey", ls=":", lw=1)
    ax.text(30, 4.4, "4 s: the whole `calibrate` command on 10⁶ poses (target)", color="grey", fontsize=8)
    ax.axhline(5e-4, color="grey", ls="--", lw=1)
    ax.text(30, 5.5e-4, "0.5 ms: two-step on the PUMA, 24 poses (target)", color="grey", fontsize=8)
    ax.set_xlabel("number of poses M")
    ax.set_ylabel("median wall time per calibration [s]")
    ax.set_title(
        "Calibration time vs number of poses\n(PUMA-geometry robot, 27 parameters; medians, same machine)", fontsize=10
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()

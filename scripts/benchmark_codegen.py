"""Time one forward solution: generated C vs the CasADi virtual machine vs numpy.

Writes ``results/codegen_benchmark.csv`` with, per robot and implementation,
the median (and minimum) time per forward-kinematics evaluation over repeats
in ns, and the ratio of the median to the generated-C median:

* ``c_loop``: ``NAME_fk`` from ``casadical export-c`` (strict flags, ``-O2``)
  called in a C loop, timed with ``clock_gettime`` in a small harness;
* ``c_external_call``: the same compiled code loaded with ``casadi.external``
  and called from Python with numpy inputs, one pose per call
  (``c_external_call_dm``: inputs already ``casadi.DM``, which skips the
  numpy → DM conversion that dominates a single call);
* ``casadi_vm_call``: ``Kinematics.fk(q, eta)`` called from Python with numpy
  inputs, one pose per call (``casadi_vm_call_dm``: DM inputs);
* ``casadi_vm_map``: ``fk.map(N)`` over N poses in one call, time per pose;
* ``numpy_vectorised``: a plain numpy implementation of the same chain,
  vectorised over N poses, time per pose;
* ``numpy_per_pose``: the same numpy chain for one pose per call.

All are measured in the same run with fixed seeds, the repeats interleaved
across implementations; every implementation is first checked against
``Kinematics.fk`` (1e-9 mm). Runs in well under 2 min::

    python scripts/benchmark_codegen.py [--out results/codegen_benchmark.csv]
"""

from __future__ import annotations

import argparse
import math
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from casadical.codegen import build_c, export_c
from casadical.kinematics import Kinematics
from casadical.model import RobotModel, load_model

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ("puma560", "arm7")
SEED = 20240601
N_BATCH = 1000  # poses per batched call (map, numpy vectorised)
REPEATS = 7

_HARNESS = r"""/* timing harness: NAME_fk called in a loop, timed with clock_gettime */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "@P@.h"

#define N_Q @N@
#define N_POSES 1024

static double now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

int main(int argc, char **argv) {
  static double Q[N_POSES * N_Q];
  double T[16], sink = 0.0, t0, t1;
  const casadi_real *arg[@P@_fk_SZ_ARG];
  casadi_real *res[@P@_fk_SZ_RES];
  casadi_int iw[@P@_fk_SZ_IW + 1];
  casadi_real w[@P@_fk_SZ_W + 1];
  unsigned long long state = 88172645463325252ULL; /* fixed seed (xorshift64) */
  long n_evals, i;
  int repeats, rep;
  if (argc != 3) {
    fprintf(stderr, "usage: %s N_EVALS REPEATS\n", argv[0]);
    return 2;
  }
  n_evals = atol(argv[1]);
  repeats = atoi(argv[2]);
  for (i = 0; i < N_POSES * N_Q; i++) {
    state ^= state << 13;
    state ^= state >> 7;
    state ^= state << 17;
    Q[i] = ((double)(state >> 11) / 9007199254740992.0 - 0.5) * 6.283185307179586;
  }
  res[0] = T;
  for (i = 0; i < n_evals / 10; i++) { /* warm up */
    arg[0] = Q + (i % N_POSES) * N_Q;
    @P@_fk(arg, res, iw, w, 0);
    sink += T[12];
  }
  for (rep = 0; rep < repeats; rep++) {
    t0 = now_ns();
    for (i = 0; i < n_evals; i++) {
      arg[0] = Q + (i % N_POSES) * N_Q;
      @P@_fk(arg, res, iw, w, 0);
      sink += T[12] + T[0];
    }
    t1 = now_ns();
    printf("%.4f\n", (t1 - t0) / (double)n_evals);
  }
  fprintf(stderr, "checksum %.6g\n", sink);
  return 0;
}
"""


# ---------------------------------------------------------------------------
# a plain numpy implementation of the chain


def _elementary(kind: str, axis: int, v: np.ndarray) -> np.ndarray:
    """Elementary 4×4 transforms for values ``v`` (shape (M,)) → (M, 4, 4)."""
    M = v.shape[0]
    A = np.zeros((M, 4, 4))
    A[:, 0, 0] = A[:, 1, 1] = A[:, 2, 2] = A[:, 3, 3] = 1.0
    if kind == "T":
        A[:, axis, 3] = v
        return A
    c, s = np.cos(v), np.sin(v)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    A[:, i, i] = c
    A[:, j, j] = c
    A[:, i, j] = -s
    A[:, j, i] = s
    return A


class NumpyChain:
    """Forward kinematics of a model in numpy: constant segments pre-multiplied, joints per call.

    ``T = C0 · J1(q1) · C1 · J2(q2) ··· Jn(qn) · Cn`` with the constant 4×4
    products ``Ck`` (known and identified elements, eta fixed) computed once,
    like the constants folded into the generated ``NAME_fk``.
    """

    def __init__(self, model: RobotModel, eta: np.ndarray):
        self.joints: list[tuple[str, int]] = []
        self.segments: list[np.ndarray] = []
        C = np.eye(4)
        ip = 0
        for e in model.elements:
            if e.is_active:
                self.segments.append(C)
                self.joints.append((e.kind, e.axis_index))
                C = np.eye(4)
                continue
            if e.is_identified:
                v = eta[ip]
                ip += 1
            else:
                v = e.internal_value
            C = C @ _elementary(e.kind, e.axis_index, np.array([v]))[0]
        self.segments.append(C)

    def batch(self, Q: np.ndarray) -> np.ndarray:
        """Poses (M, 4, 4) for joint values Q (M, n), vectorised over poses."""
        T = np.broadcast_to(self.segments[0], (Q.shape[0], 4, 4))
        for k, (kind, axis) in enumerate(self.joints):
            T = T @ _elementary(kind, axis, Q[:, k]) @ self.segments[k + 1]
        return T

    def single(self, q: np.ndarray) -> np.ndarray:
        """One pose (4, 4), plain 4×4 products."""
        T = self.segments[0]
        for k, (kind, axis) in enumerate(self.joints):
            A = np.eye(4)
            if kind == "T":
                A[axis, 3] = q[k]
            else:
                c, s = math.cos(q[k]), math.sin(q[k])
                i, j = [(1, 2), (2, 0), (0, 1)][axis]
                A[i, i] = A[j, j] = c
                A[i, j] = -s
                A[j, i] = s
            T = T @ A @ self.segments[k + 1]
        return T


# ---------------------------------------------------------------------------
# timing


def _time_per_eval(fn: Callable[[], object], evals_per_call: int, calls: int, repeats: int) -> list[float]:
    """ns per evaluation for each repeat of ``calls`` calls of ``fn``."""
    for _ in range(max(1, calls // 10)):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        out.append((time.perf_counter_ns() - t0) / (calls * evals_per_call))
    return out


def _gcc_version() -> str:
    try:
        return subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    except (OSError, IndexError):
        return "unknown"


def bench_robot(name: str, work: Path, repeats: int, n_batch: int) -> list[dict]:
    model = load_model(ROOT / "problems" / name / "model.txt")
    kin = Kinematics(model)
    rng = np.random.default_rng(SEED)
    eta = model.eta_nominal + np.where(
        [e.kind == "R" for e in model.parameters],
        rng.normal(0, math.radians(0.5), model.n_params),
        rng.normal(0, 0.5, model.n_params),
    )
    Q = rng.uniform(-math.pi, math.pi, (n_batch, model.n_joints))

    # generated C: library, external and the timing harness
    d = work / name
    paths = export_c(model, eta, d, name, params_source="benchmark (perturbed nominal, seed %d)" % SEED)
    so = build_c([paths["c"]], d / f"lib{name}.so", shared=True)
    (d / "bench_fk.c").write_text(_HARNESS.replace("@P@", name).replace("@N@", str(model.n_joints)))
    exe = build_c([d / "bench_fk.c", paths["c"]], d / "bench_fk")
    ext = ca.external(f"{name}_fk", str(so))
    chain = NumpyChain(model, eta)

    # correctness first
    T_ref = kin.fk_batch(eta, Q)
    assert np.abs(chain.batch(Q) - T_ref).max() < 1e-9
    assert np.abs(chain.single(Q[0]) - T_ref[0]).max() < 1e-9
    assert np.abs(ext(Q[0]).full() - T_ref[0]).max() < 1e-9
    fk_map = kin.fk.map(n_batch)
    Qt = Q.T.copy()
    assert np.abs(fk_map(Qt, eta).full().reshape(4, n_batch, 4).transpose(1, 0, 2) - T_ref).max() < 1e-9

    n_c = 1_000_000

    def c_loop() -> list[float]:
        run = subprocess.run([str(exe), str(n_c), "1"], capture_output=True, text=True, check=True)
        return [float(v) for v in run.stdout.split()]

    qs = [Q[i].copy() for i in range(64)]
    qs_dm = [ca.DM(v) for v in qs]
    eta_dm = ca.DM(eta)
    it = iter(range(10**12))

    def pick() -> np.ndarray:
        return qs[next(it) % 64]

    def pick_dm() -> ca.DM:
        return qs_dm[next(it) % 64]

    def timed(fn: Callable[[], object], per_call: int, calls: int) -> Callable[[], list[float]]:
        return lambda: _time_per_eval(fn, per_call, calls, 1)

    # (implementation, poses per call, calls per repeat, one repeat → [ns per eval])
    cases = [
        ("c_loop", 1, n_c, c_loop),
        ("c_external_call", 1, 2000, timed(lambda: ext(pick()), 1, 2000)),
        ("c_external_call_dm", 1, 2000, timed(lambda: ext(pick_dm()), 1, 2000)),
        ("casadi_vm_call", 1, 2000, timed(lambda: kin.fk(pick(), eta), 1, 2000)),
        ("casadi_vm_call_dm", 1, 2000, timed(lambda: kin.fk(pick_dm(), eta_dm), 1, 2000)),
        ("casadi_vm_map", n_batch, 30, timed(lambda: fk_map(Qt, eta), n_batch, 30)),
        ("numpy_vectorised", n_batch, 30, timed(lambda: chain.batch(Q), n_batch, 30)),
        ("numpy_per_pose", 1, 1000, timed(lambda: chain.single(pick()), 1, 1000)),
    ]
    # repeats interleaved across implementations, so that load changes hit all of them alike
    times: dict[str, list[float]] = {c[0]: [] for c in cases}
    for _ in range(repeats):
        for impl, _, _, run_once in cases:
            times[impl] += run_once()
    rows = [(impl, per_call, calls, times[impl]) for impl, per_call, calls, _ in cases]

    c_med = float(np.median(rows[0][3]))
    out = []
    for impl, per_call, calls, ts in rows:
        med = float(np.median(ts))
        out.append(
            {
                "robot": name,
                "n_joints": model.n_joints,
                "n_params": model.n_params,
                "implementation": impl,
                "poses_per_call": per_call,
                "evals_per_repeat": calls * per_call,
                "repeats": len(ts),
                "ns_per_eval": round(med, 2),
                "ns_per_eval_min": round(min(ts), 2),
                "ratio_vs_c": round(med / c_med, 2),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "results" / "codegen_benchmark.csv"))
    ap.add_argument("--repeats", type=int, default=REPEATS)
    ap.add_argument("--batch", type=int, default=N_BATCH, help="poses per batched call")
    ap.add_argument("--robots", nargs="+", default=list(ROBOTS))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="casadical_bench_") as tmp:
        for name in args.robots:
            rows += bench_robot(name, Path(tmp), args.repeats, args.batch)
    df = pd.DataFrame(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(out, index=False)
    with pd.option_context("display.width", 160):
        print(df.to_string(index=False))
    print(
        f"\ncasadi {ca.__version__}, numpy {np.__version__}, {_gcc_version()}, python {platform.python_version()}, "
        f"{platform.machine()}; {time.perf_counter() - t0:.1f} s"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

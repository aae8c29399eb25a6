"""Small in-process solves: two-step and varpro on the PUMA (24 poses), medians of N solves, and where the time goes.

Times ``solve_prepared(prep, 'two-step' | 'varpro', backend='gram')`` (the ``puma_in_process`` rows of
``scripts/benchmark.py``), interleaved, after warm-up solves (kernels built and compiled), and per part:

* ``solve_one``: the solver alone (``solvers._solve_one``: iterations, result assembly);
* ``fit_statistics``: the fit statistics after the solve (:func:`casadical.fit_quality.fit_statistics`);
* ``wrapper``: the rest of ``solve_prepared`` (option checks, thread limit, compile timer, warnings);
* ``kernel_calls``: the fused kernel calls of the solve (count × the median of one call, inputs bound once);
* ``python_loop``: ``solve_one`` less ``kernel_calls``.

The parts are timed by wrapping ``_solve_one`` and ``fit_statistics`` with ``perf_counter`` inside the
timed solves (the wrapping costs ~0.3 µs each). Seeded (the data is fixed; nothing random is drawn).

Usage: ``python3 scripts/bench_small_solve.py [--repeats N] [--root CHECKOUT]``: ``--root`` times another
checkout's casadical (default: this script's), e.g. a worktree of main, so one script measures both; run
them alternately (timings on a shared machine are noisy: compare medians of several runs), each with its
own ``CASADICAL_CACHE``. The last line is ``two_step_ms=<median> varpro_ms=<median>``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

METHODS = ("two-step", "varpro")


def _timed(acc: dict, name: str, f):
    def g(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            acc[name] = time.perf_counter() - t

    return g


def kernel_call_us(prep, golub_pereyra: bool, n: int = 2000) -> float:
    """Median µs of one fused kernel call with the inputs bound once (what the solvers call)."""
    from casadical.evaluators.gram import GramEvaluator

    ev = GramEvaluator(prep, golub_pereyra=golub_pereyra)
    r = prep.eta0[prep.free_model.rot_index]
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        ev._call(r)
        ts.append(time.perf_counter() - t)
    ev.close()
    return float(np.median(ts)) * 1e6


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1000)
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout whose casadical is timed")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(args.root.resolve()))
    import casadical as cc
    import casadical.solvers as solvers
    from casadical.compile import join_background
    from casadical.solvers import Options, prepare, solve_prepared

    print(f"casadical from {Path(cc.__file__).parent}")
    np.random.seed(0)
    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    for m in METHODS:  # warm-up: build/compile everything
        solve_prepared(prep, m, backend="gram")
    if join_background() > 0.01:
        for m in METHODS:
            solve_prepared(prep, m, backend="gram")
    acc: dict = {}
    orig = solvers._solve_one, solvers.fit_statistics
    solvers._solve_one = _timed(acc, "solve_one", orig[0])
    solvers.fit_statistics = _timed(acc, "fit_statistics", orig[1])
    parts: dict = {m: {"total": [], "solve_one": [], "fit_statistics": []} for m in METHODS}
    res = {}
    try:
        for _ in range(args.repeats):
            for m in METHODS:
                t = time.perf_counter()
                res[m] = solve_prepared(prep, m, backend="gram")
                parts[m]["total"].append(time.perf_counter() - t)
                parts[m]["solve_one"].append(acc["solve_one"])
                parts[m]["fit_statistics"].append(acc["fit_statistics"])
    finally:
        solvers._solve_one, solvers.fit_statistics = orig
    calls = {"two-step": kernel_call_us(prep, False), "varpro": kernel_call_us(prep, True)}
    print(f"PUMA, {prep.M} poses, {args.repeats} interleaved solves each; medians in µs")
    out = {}
    for m in METHODS:
        med = {k: float(np.median(v)) * 1e6 for k, v in parts[m].items()}
        wrapper = float(np.median(np.subtract(parts[m]["total"], parts[m]["solve_one"]))) * 1e6 - med["fit_statistics"]
        kern = res[m].nfev * calls[m]
        print(
            f"{m:9s} total {med['total']:7.1f}  solve_one {med['solve_one']:6.1f}  fit_statistics "
            f"{med['fit_statistics']:6.1f}  wrapper {wrapper:5.1f}  kernel_calls {kern:6.1f} "
            f"({res[m].nfev} × {calls[m]:.1f})  python_loop {med['solve_one'] - kern:6.1f}  "
            f"[{res[m].iterations} iterations, cost {res[m].cost:.12g}, {res[m].status}]"
        )
        out[m] = med["total"] / 1e3
    print(f"two_step_ms={out['two-step']:.4f} varpro_ms={out['varpro']:.4f}")


if __name__ == "__main__":
    main()

"""Monte Carlo comparison of the calibration solvers: convergence basin and speed.

For each *data set* (robot, measurement noise, number of poses, replicate)
theoretical measurements are simulated from the robot's true parameters; a
*reference optimum* is found by solving from the true parameters; then every
method is started from the true parameters plus a random perturbation of a
given size (the *initial error level*) and its result is compared with the
reference.

Design (see :func:`full_design`; the report states the one actually run)
------------------------------------------------------------------------
* robots — ``gmf`` (GMF SR-110, true = ``problems/gmf_sr110/nominal.txt``),
  ``puma`` (PUMA-560 geometry, true = ``problems/puma560/model.txt`` plus a
  fixed random perturbation, rotations N(0, 0.5°), translations N(0, 2 mm),
  seed 560) and ``arm7`` (``problems/arm7/model.txt`` plus the same kind of
  perturbation, seed 7);
* initial error — arm ``joint``: rotational and translational start errors
  grow together along one axis (0.1°/1 mm … 45°/1000 mm); arms ``rot`` and
  ``trans`` vary one of them with the other at its smallest value (only at
  the centre condition). Each identified parameter of the start model is
  true ± size, with the sign uniformly random (fixed seed per run);
* conditions (noise, poses) — a star around the centre (0.02 mm, 30 poses):
  noise 0 / 0.02 / 0.2 mm (uniform in ±noise per coordinate) at 30 poses and
  30 / 100 poses at 0.02 mm; joint angles uniform in ±90°;
* replicates — new joint angles, noise and start signs each.

Reaching the global optimum
---------------------------
``reached_global`` ⇔ ``cost ≤ (1 + 1e-6)·ref_cost + 1e-12·M`` (mm², M poses),
where ``ref_cost`` is the lowest cost of the true parameters themselves and of
``varpro-gp`` and ``scipy-lm`` started from them. The absolute floor (RMS
residual ≈ 1e-6 mm) matters only for noise-free data, whose optimum is ~0.

Seeds
-----
Every run's seed is a hash of its factor levels and replicate index
(:func:`stable_seed`), so a run can be repeated alone
(``casadical compare --only-seed SEED``) with identical results.
"""

from __future__ import annotations

import ctypes
import dataclasses
import glob
import hashlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd

from ..data import Measurements
from ..model import RobotModel, load_model
from ..problems import problems_dir
from ..executor import run_unordered
from ..progress import Progress, format_duration
from ..solvers import Options, Prepared, prepare, solve_prepared
from ..synthetic import simulate_measurements

__all__ = [
    "METHOD_SPECS", "DEFAULT_METHODS", "REFERENCE_METHODS", "ROBOTS", "COLUMNS", "COLUMN_DOC",
    "REL_TOL", "ABS_TOL_PER_POSE", "Level", "Design", "DatasetTask",
    "full_design", "quick_design", "stable_seed", "true_model", "make_dataset", "start_parameters",
    "reached_global", "reference_optimum", "run_method", "run_dataset", "build_tasks", "run_study",
    "plot_convergence_basin", "plot_arms", "plot_solver_times", "summary_markdown", "write_outputs", "load_results",
    "limit_blas_threads",
]

#: study label → (solver of :func:`casadical.solvers.calibrate`, its options)
METHOD_SPECS: dict[str, tuple[str, dict[str, Any]]] = {
    "standard-none": ("standard", {"scaling": "none"}),
    "standard-thesis": ("standard", {"scaling": "thesis"}),
    "standard-colnorm": ("standard", {"scaling": "column-norm"}),
    "two-step": ("two-step", {}),
    "varpro-gp": ("varpro", {"jacobian": "golub-pereyra"}),
    "varpro-kaufman": ("varpro", {"jacobian": "kaufman"}),
    "ipopt": ("ipopt", {"print_level": 0}),
    "scipy-lm": ("scipy-lm", {}),
}
DEFAULT_METHODS: tuple[str, ...] = tuple(METHOD_SPECS)

#: methods started from the true parameters to find the reference optimum
REFERENCE_METHODS: tuple[str, ...] = ("varpro-gp", "scipy-lm")

#: relative tolerance of the global-optimum test
REL_TOL = 1e-6
#: absolute floor of the global-optimum test per pose, mm²
ABS_TOL_PER_POSE = 1e-12

#: robot → (model file under problems/, seed of the fixed true perturbation or None, description)
ROBOTS: dict[str, tuple[str, int | None, str]] = {
    "gmf": ("gmf_sr110/nominal.txt", None, "GMF SR-110, true = nominal.txt (thesis sec. 5.1)"),
    "puma": ("puma560/model.txt", 560, "PUMA 560 geometry, true = nominal + fixed perturbation"),
    "arm7": ("arm7/model.txt", 7, "7-joint arm, true = nominal + fixed perturbation"),
}
#: size (standard deviation) of the fixed perturbation that makes a true robot from a nominal model
TRUE_PERTURBATION = {"rot_deg": 0.5, "trans_mm": 2.0}

#: the CSV's columns and what they hold (units in the names)
COLUMN_DOC: dict[str, str] = {
    "arm": "design arm: 'joint' (rotational and translational start errors grow together), "
           "'rot' (rotational error varies, translational 1 mm), 'trans' (translational varies, rotational 0.1°)",
    "robot": "gmf | puma | arm7",
    "level": "index of the initial error level along the arm (0 = smallest)",
    "init_rot_err_deg": "start error of every rotational parameter, degrees (± with random sign)",
    "init_trans_err_mm": "start error of every translational parameter, mm (± with random sign)",
    "noise_mm": "measurement noise, uniform in ±noise_mm per coordinate, mm",
    "n_poses": "number of poses M",
    "replicate": "replicate index",
    "seed": "seed of the run (start perturbation); repeat with --only-seed",
    "data_seed": "seed of the simulated data set (joint angles, then noise)",
    "method": "solver label",
    "reached_global": "cost within the global-optimum rule of the reference (see report)",
    "success": "the solver's own success flag (a convergence test was met)",
    "status": "the solver's status string ('error' if the run raised)",
    "error": "exception text if the run raised, else empty",
    "iterations": "iterations reported by the solver",
    "nfev": "residual (function) evaluations",
    "njev": "Jacobian evaluations",
    "time_ms": "solve wall time measured by the solver (CasADi Functions already built), ms",
    "wall_ms": "wall time around the solve call (includes building the IPOPT solver on its first "
               "use per data set), ms",
    "cost_mm2": "final cost ½‖e‖² of the position residuals, mm²",
    "ref_cost_mm2": "reference (global) optimum cost of the data set, mm²",
    "ref_method": "which start-from-true solve gave the reference",
    "cost_excess_mm2": "cost_mm2 − ref_cost_mm2, mm²",
    "rms_mm": "RMS position residual per coordinate at the result, mm",
    "max_rot_err_deg": "largest |error| of a rotational parameter vs the true values (wrapped to ±180°), deg",
    "max_trans_err_mm": "largest |error| of a translational parameter vs the true values, mm",
    "ref_max_rot_err_deg": "the same for the reference optimum (the noise-induced error), deg",
    "ref_max_trans_err_mm": "the same for the reference optimum, mm",
    "message": "solver message (first 200 characters)",
}
COLUMNS: tuple[str, ...] = tuple(COLUMN_DOC)


# ---------------------------------------------------------------------------
# design

@dataclass(frozen=True)
class Level:
    """An initial error level: every rotational parameter off by ±rot_deg, every translational by ±trans_mm."""

    arm: str
    index: int
    rot_deg: float
    trans_mm: float

    @property
    def label(self) -> str:
        """``'5°/30 mm'``."""
        return f"{self.rot_deg:g}°/{self.trans_mm:g} mm"


@dataclass
class Design:
    """A study design (see the module docstring).

    Attributes
    ----------
    name : str
    robots : tuple of str
        Keys of :data:`ROBOTS`.
    levels : tuple of Level
        The ``joint`` arm, run at every condition.
    arm_levels : tuple of Level
        The ``rot`` / ``trans`` arms, run at ``centre`` only.
    conditions : tuple of (noise_mm, n_poses)
    centre : (noise_mm, n_poses)
    replicates : int
    methods : tuple of str
        Keys of :data:`METHOD_SPECS`.
    max_iter : int
    noise_kind : {'uniform', 'gaussian'}
    """

    name: str
    robots: tuple[str, ...]
    levels: tuple[Level, ...]
    arm_levels: tuple[Level, ...] = ()
    conditions: tuple[tuple[float, int], ...] = ((0.02, 30),)
    centre: tuple[float, int] = (0.02, 30)
    replicates: int = 1
    methods: tuple[str, ...] = DEFAULT_METHODS
    max_iter: int = 100
    noise_kind: str = "uniform"

    def describe(self) -> str:
        """A human-readable description (for the report)."""
        lv = ", ".join(l.label for l in self.levels)
        arms = ", ".join(f"{l.arm}:{l.label}" for l in self.arm_levels) or "none"
        cond = ", ".join(f"{n:g} mm/{m} poses" for n, m in self.conditions)
        return (f"design '{self.name}': robots {', '.join(self.robots)}; joint-arm levels {lv}; "
                f"single-factor arms (at {self.centre[0]:g} mm/{self.centre[1]} poses) {arms}; "
                f"conditions (noise, poses) {cond}; {self.replicates} replicate(s); "
                f"methods {', '.join(self.methods)}; max_iter {self.max_iter}; {self.noise_kind} noise")


def _levels(arm: str, pairs: Iterable[tuple[float, float]]) -> tuple[Level, ...]:
    return tuple(Level(arm, i, float(r), float(t)) for i, (r, t) in enumerate(pairs))


#: the joint arm of the full design: (rotational deg, translational mm)
JOINT_LEVELS = ((0.1, 1.0), (1.0, 10.0), (5.0, 30.0), (15.0, 100.0), (30.0, 300.0), (45.0, 1000.0))
ROT_ARM = ((0.1, 1.0), (1.0, 1.0), (5.0, 1.0), (15.0, 1.0), (45.0, 1.0))
TRANS_ARM = ((0.1, 1.0), (0.1, 10.0), (0.1, 100.0), (0.1, 1000.0))


def full_design(replicates: int = 5, methods: Sequence[str] = DEFAULT_METHODS,
                robots: Sequence[str] = tuple(ROBOTS), max_iter: int = 100) -> Design:
    """The full study: 3 robots × 6 joint levels × 4 conditions (+ 8 single-factor starts at the centre)."""
    return Design("full", tuple(robots), _levels("joint", JOINT_LEVELS),
                  _levels("rot", ROT_ARM[1:]) + _levels("trans", TRANS_ARM[1:]),
                  conditions=((0.0, 30), (0.02, 30), (0.2, 30), (0.02, 100)), centre=(0.02, 30),
                  replicates=replicates, methods=tuple(methods), max_iter=max_iter)


def quick_design(methods: Sequence[str] = DEFAULT_METHODS, robots: Sequence[str] = tuple(ROBOTS),
                 max_iter: int = 100) -> Design:
    """A tiny design for CI: 2 joint levels, one condition, one replicate."""
    return Design("quick", tuple(robots), _levels("joint", ((1.0, 10.0), (15.0, 100.0))),
                  conditions=((0.02, 30),), centre=(0.02, 30), replicates=1, methods=tuple(methods),
                  max_iter=max_iter)


def stable_seed(*parts: Any) -> int:
    """A 31-bit seed from the text of ``parts`` (same on every machine and Python run)."""
    key = "|".join(f"{p:g}" if isinstance(p, float) else str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "little") & 0x7FFFFFFF


@dataclass
class DatasetTask:
    """One data set and the starts (level, seed) to run every method from."""

    robot: str
    noise_mm: float
    n_poses: int
    replicate: int
    data_seed: int
    starts: list[tuple[Level, int]]
    methods: tuple[str, ...]
    max_iter: int = 100
    noise_kind: str = "uniform"

    @property
    def n_runs(self) -> int:
        """Number of solver runs of the task (starts × methods)."""
        return len(self.starts) * len(self.methods)


def build_tasks(design: Design, only_seed: int | None = None) -> list[DatasetTask]:
    """The design's data sets, heaviest first (for load balance).

    With ``only_seed`` only the start(s) with that seed are kept.
    """
    unknown = [m for m in design.methods if m not in METHOD_SPECS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {', '.join(METHOD_SPECS)}")
    bad = [r for r in design.robots if r not in ROBOTS]
    if bad:
        raise ValueError(f"unknown robot(s) {bad}; choose from {', '.join(ROBOTS)}")
    tasks = []
    for robot in design.robots:
        for noise, M in design.conditions:
            for rep in range(design.replicates):
                levels = list(design.levels)
                if (noise, M) == tuple(design.centre):
                    levels += list(design.arm_levels)
                starts = [(lv, stable_seed("start", robot, lv.arm, lv.rot_deg, lv.trans_mm, float(noise), M, rep))
                          for lv in levels]
                if only_seed is not None:
                    starts = [s for s in starts if s[1] == only_seed]
                if not starts:
                    continue
                tasks.append(DatasetTask(robot, float(noise), int(M), rep,
                                         stable_seed("data", robot, float(noise), M, rep), starts,
                                         tuple(design.methods), design.max_iter, design.noise_kind))
    weight = {"gmf": 1.0, "puma": 1.0, "arm7": 1.3}
    tasks.sort(key=lambda t: -(t.n_poses * len(t.starts) * weight.get(t.robot, 1.0)))
    return tasks


# ---------------------------------------------------------------------------
# robots, data, starts

@lru_cache(maxsize=None)
def true_model(robot: str) -> RobotModel:
    """The true ("actual") robot of the study (see :data:`ROBOTS`)."""
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; choose from {', '.join(ROBOTS)}")
    path, seed, _ = ROBOTS[robot]
    model = load_model(problems_dir() / path)
    if seed is None:
        return model
    rng = np.random.default_rng(seed)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += np.radians(TRUE_PERTURBATION["rot_deg"]) * rng.standard_normal(model.n_rot)
    eta[model.trans_index] += TRUE_PERTURBATION["trans_mm"] * rng.standard_normal(model.n_trans)
    return model.with_parameters(eta, source=f"{model.source} (true: nominal + perturbation, seed {seed})")


def make_dataset(robot: str, n_poses: int, noise_mm: float, data_seed: int,
                 noise_kind: str = "uniform") -> Measurements:
    """Simulated measurements of the true robot (joints uniform in ±90°)."""
    return simulate_measurements(true_model(robot), n_poses, seed=data_seed, noise_mm=noise_mm, noise=noise_kind)


def start_parameters(model: RobotModel, eta_true: np.ndarray, rot_deg: float, trans_mm: float,
                     seed: int) -> np.ndarray:
    """eta_true with every rotational parameter ± rot_deg and every translational ± trans_mm.

    Signs are independent and uniformly random from ``seed``; internal units (rad, mm).
    """
    rng = np.random.default_rng(seed)
    sign = rng.choice([-1.0, 1.0], size=model.n_params)
    eta = np.asarray(eta_true, float).copy()
    ri, ti = model.rot_index, model.trans_index
    eta[ri] += np.radians(rot_deg) * sign[ri]
    eta[ti] += trans_mm * sign[ti]
    return eta


def _with_start(prep: Prepared, eta_full: np.ndarray, eta_true: np.ndarray) -> Prepared:
    """``prep`` with another start (parameters fixed by prepare stay at their true values)."""
    eta0 = np.asarray(eta_full, float).copy()
    eta0[~prep.free] = eta_true[~prep.free]
    return dataclasses.replace(prep, eta0_full=eta0)


def reached_global(cost: float, ref_cost: float, n_poses: int) -> bool:
    """The global-optimum rule: ``cost ≤ (1 + REL_TOL)·ref_cost + ABS_TOL_PER_POSE·M``."""
    if cost is None or not np.isfinite(cost) or not np.isfinite(ref_cost):
        return False
    return bool(cost <= (1.0 + REL_TOL) * ref_cost + ABS_TOL_PER_POSE * n_poses)


def _param_errors(model: RobotModel, eta: np.ndarray, eta_true: np.ndarray) -> tuple[float, float]:
    """(largest rotational error in deg wrapped to ±180°, largest translational error in mm)."""
    eta = np.asarray(eta, float)
    if eta.shape != eta_true.shape or not np.all(np.isfinite(eta)):
        return float("nan"), float("nan")
    d = eta - eta_true
    dr = (d[model.rot_index] + np.pi) % (2 * np.pi) - np.pi
    rot = float(np.degrees(np.max(np.abs(dr)))) if dr.size else 0.0
    tr = float(np.max(np.abs(d[model.trans_index]))) if model.n_trans else 0.0
    return rot, tr


def _solve(prep: Prepared, label: str, opts: Options):
    base, kw = METHOD_SPECS[label]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return solve_prepared(prep, base, opts, **kw)


def reference_optimum(prep: Prepared, eta_true: np.ndarray, max_iter: int = 200) -> dict[str, Any]:
    """The best cost found from the true parameters: the true parameters themselves and
    :data:`REFERENCE_METHODS` started from them.

    Returns
    -------
    dict
        ``cost`` (mm²), ``eta`` (internal units), ``method`` and ``costs`` (per candidate).
    """
    p0 = _with_start(prep, eta_true, eta_true)
    cands = {"true": (p0.cost(p0.eta0), np.asarray(eta_true, float).copy())}
    opts = Options(max_iter=max_iter)
    for label in REFERENCE_METHODS:
        try:
            res = _solve(p0, label, opts)
        except Exception:  # noqa: BLE001 - a failed reference solve just drops out
            continue
        if np.isfinite(res.cost):
            cands[label] = (float(res.cost), np.asarray(res.eta, float))
    best = min(cands, key=lambda k: cands[k][0])
    return {"cost": float(cands[best][0]), "eta": cands[best][1], "method": best,
            "costs": {k: float(v[0]) for k, v in cands.items()}}


def run_method(prep: Prepared, label: str, eta_true: np.ndarray, ref: dict[str, Any], opts: Options) -> dict[str, Any]:
    """One solver run; never raises (an exception is recorded as a failed run).

    Returns the result columns of :data:`COLUMNS` (without the design columns).
    """
    model = prep.model
    M = prep.M
    t0 = time.perf_counter()
    try:
        res = _solve(prep, label, opts)
        wall = time.perf_counter() - t0
        cost = float(res.cost)
        rot, tr = _param_errors(model, res.eta, eta_true)
        out = {"reached_global": reached_global(cost, ref["cost"], M), "success": bool(res.success),
               "status": str(res.status), "error": "", "iterations": int(res.iterations),
               "nfev": int(res.nfev), "njev": int(res.njev), "time_ms": 1e3 * float(res.time_s),
               "wall_ms": 1e3 * wall, "cost_mm2": cost,
               "max_rot_err_deg": rot, "max_trans_err_mm": tr, "message": str(res.message)[:200]}
    except Exception as exc:  # noqa: BLE001 - a crashing run must not stop the study
        wall = time.perf_counter() - t0
        out = {"reached_global": False, "success": False, "status": "error",
               "error": f"{type(exc).__name__}: {exc}"[:300], "iterations": 0, "nfev": 0, "njev": 0,
               "time_ms": 1e3 * wall, "wall_ms": 1e3 * wall, "cost_mm2": float("nan"),
               "max_rot_err_deg": float("nan"), "max_trans_err_mm": float("nan"), "message": ""}
    out["ref_cost_mm2"] = ref["cost"]
    out["ref_method"] = ref["method"]
    out["cost_excess_mm2"] = out["cost_mm2"] - ref["cost"]
    out["rms_mm"] = math.sqrt(2.0 * out["cost_mm2"] / (3 * M)) if np.isfinite(out["cost_mm2"]) and out["cost_mm2"] >= 0 \
        else float("nan")
    out["ref_max_rot_err_deg"], out["ref_max_trans_err_mm"] = ref["max_rot_err_deg"], ref["max_trans_err_mm"]
    return out


def run_dataset(task: DatasetTask) -> list[dict[str, Any]]:
    """Every method from every start of one data set; one row (dict of :data:`COLUMNS`) per run.

    Never raises: a failure to build the data set or the reference is recorded in every row.
    """
    limit_blas_threads(1)
    rows = []
    base = {"robot": task.robot, "noise_mm": task.noise_mm, "n_poses": task.n_poses,
            "replicate": task.replicate, "data_seed": task.data_seed}
    try:
        true = true_model(task.robot)
        eta_true = true.eta_nominal
        meas = make_dataset(task.robot, task.n_poses, task.noise_mm, task.data_seed, task.noise_kind)
        opts = Options(max_iter=task.max_iter)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prep = prepare(true, meas, opts)
        ref = reference_optimum(prep, eta_true)
        ref["max_rot_err_deg"], ref["max_trans_err_mm"] = _param_errors(true, ref["eta"], eta_true)
    except Exception as exc:  # noqa: BLE001
        err = f"data set failed: {type(exc).__name__}: {exc}"[:300]
        for lv, seed in task.starts:
            for label in task.methods:
                row = dict.fromkeys(COLUMNS, float("nan"))
                row.update(base, arm=lv.arm, level=lv.index, init_rot_err_deg=lv.rot_deg,
                           init_trans_err_mm=lv.trans_mm, seed=seed, method=label, reached_global=False,
                           success=False, status="error", error=err, ref_method="", message="",
                           iterations=0, nfev=0, njev=0)
                rows.append(row)
        return rows
    for lv, seed in task.starts:
        eta0 = start_parameters(true, eta_true, lv.rot_deg, lv.trans_mm, seed)
        p = _with_start(prep, eta0, eta_true)
        for label in task.methods:
            row = dict(base, arm=lv.arm, level=lv.index, init_rot_err_deg=lv.rot_deg,
                       init_trans_err_mm=lv.trans_mm, seed=seed, method=label)
            row.update(run_method(p, label, eta_true, ref, opts))
            rows.append({k: row.get(k) for k in COLUMNS})
    return rows


# ---------------------------------------------------------------------------
# running

_BLAS_LIMITED: int | None = None


def limit_blas_threads(n: int = 1) -> bool:
    """Best effort: limit OpenBLAS/OpenMP threads of this process to ``n``.

    The solvers do many small dense factorisations; with several runs in
    parallel (or other load on the machine) multi-threaded BLAS oversubscribes
    the cores and makes them 10–50× slower. Uses ``threadpoolctl`` if present,
    else calls ``*openblas_set_num_threads*`` of the loaded OpenBLAS libraries.
    Returns True if a limit was applied.
    """
    global _BLAS_LIMITED
    if _BLAS_LIMITED == n:
        return True
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))
    try:
        from threadpoolctl import threadpool_limits  # type: ignore[import-not-found]
        threadpool_limits(n)
        _BLAS_LIMITED = n
        return True
    except ImportError:
        pass
    libs: set[str] = set()
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                path = line.split()[-1] if "/" in line else ""
                if "openblas" in os.path.basename(path).lower():
                    libs.add(path)
    except OSError:
        for mod in ("numpy", "scipy"):
            m = sys.modules.get(mod)
            if m is not None:
                libs.update(glob.glob(os.path.join(os.path.dirname(m.__file__), "..", f"{mod}.libs", "*openblas*")))
    done = False
    for lib_path in libs:
        try:
            lib = ctypes.CDLL(lib_path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                done = True
                break
    if done:
        _BLAS_LIMITED = n
    return done


def run_study(design: Design, jobs: int = -1, progress: bool = True, only_seed: int | None = None,
              stream=None, scheduler=None) -> pd.DataFrame:
    """Run a design; one row per (data set, start, method).

    Parameters
    ----------
    design : Design
    jobs : int
        Worker processes (joblib; ``-1`` = all cores, ``1`` = in this process).
    progress : bool
        Show a progress bar on ``stream`` (default stderr).
    only_seed : int, optional
        Run only the start(s) with this seed (see the ``seed`` column).
    scheduler : str or distributed.Client, optional
        Run on this Dask cluster instead of local processes (:mod:`casadical.executor`).

    Returns
    -------
    pandas.DataFrame
        Columns :data:`COLUMNS`, in design order; ``df.attrs['runtime_s']`` holds the wall time.
    """
    tasks = build_tasks(design, only_seed)
    if only_seed is not None and not tasks:
        raise ValueError(f"seed {only_seed} is not a run of the {design.name} design "
                         "(take it from the 'seed' column of the CSV, and use the same --quick/--replicates)")
    total = sum(t.n_runs for t in tasks)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    bar = Progress(total, f"compare ({design.name})", stream=stream, enabled=progress)
    try:
        for done in run_unordered(run_dataset, tasks, jobs=jobs, scheduler=scheduler):
            if done.error:  # the executor lost the task (run_dataset itself never raises)
                raise RuntimeError(f"data set {done.index} of the {design.name} design was lost: {done.error}")
            rows.extend(done.value)
            bar.update(len(done.value))
    finally:
        bar.close()
    df = pd.DataFrame(rows, columns=list(COLUMNS))
    order = {m: i for i, m in enumerate(design.methods)}
    arm_order = {"joint": 0, "rot": 1, "trans": 2}
    rob_order = {r: i for i, r in enumerate(design.robots)}
    df = df.assign(_r=df.robot.map(rob_order), _a=df.arm.map(arm_order), _m=df.method.map(order))
    df = df.sort_values(["_r", "noise_mm", "n_poses", "replicate", "_a", "level", "_m"], kind="stable")
    df = df.drop(columns=["_r", "_a", "_m"]).reset_index(drop=True)
    for c in ("reached_global", "success"):
        df[c] = df[c].astype(bool)
    df.attrs["runtime_s"] = time.perf_counter() - t0
    df.attrs["jobs"] = jobs
    return df


# ---------------------------------------------------------------------------
# plots

_STYLE = {
    "standard-none": ("tab:red", "o", "-"),
    "standard-thesis": ("tab:orange", "s", "-"),
    "standard-colnorm": ("tab:brown", "D", "-"),
    "two-step": ("tab:blue", "^", "--"),
    "varpro-gp": ("tab:green", "v", "--"),
    "varpro-kaufman": ("tab:olive", "P", "--"),
    "ipopt": ("tab:purple", "X", ":"),
    "scipy-lm": ("tab:gray", "*", ":"),
}


def _style(method: str, k: int):
    if method in _STYLE:
        return _STYLE[method]
    cyc = ["tab:cyan", "tab:pink", "k"]
    return cyc[k % len(cyc)], "o", "-."


def _rate_table(df: pd.DataFrame, x: str) -> pd.DataFrame:
    g = df.groupby(["robot", "method", x])["reached_global"]
    return pd.DataFrame({"rate": g.mean() * 100.0, "n": g.size()}).reset_index()


def _basin_axes(ax, sub: pd.DataFrame, methods: Sequence[str], x: str, tick_labels: dict[float, str]) -> None:
    tab = _rate_table(sub, x)
    xs = sorted(tick_labels)
    nm = len(methods)
    for k, m in enumerate(methods):
        t = tab[tab.method == m].sort_values(x)
        if t.empty:
            continue
        color, marker, ls = _style(m, k)
        dodge = 10 ** ((k - (nm - 1) / 2) * 0.018)   # small horizontal offset so coincident lines stay visible
        ax.plot(t[x] * dodge, t["rate"], ls, color=color, marker=marker, ms=6, lw=1.6, label=m, alpha=0.9)
    ax.set_xscale("log")
    ax.set_xticks(xs)
    ax.set_xticklabels([tick_labels[v] for v in xs], fontsize=8)
    ax.minorticks_off()
    ax.set_ylim(-4, 104)
    ax.set_yticks(range(0, 101, 20))
    ax.grid(True, alpha=0.3)


def plot_convergence_basin(df: pd.DataFrame, path: str | os.PathLike, methods: Sequence[str] | None = None) -> None:
    """Success rate (reached the global optimum) against the joint-arm initial error, one panel per robot."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = df[df.arm == "joint"]
    methods = list(methods or pd.unique(df.method))
    robots = list(pd.unique(d.robot))
    # x position: the translational error (its levels are evenly spread on a log axis); both in the labels
    lv = d.drop_duplicates("init_trans_err_mm").sort_values("init_trans_err_mm")
    ticks = {t: f"{t:g} mm\n{r:g}°" for r, t in zip(lv.init_rot_err_deg, lv.init_trans_err_mm)}
    fig, axes = plt.subplots(1, max(len(robots), 1), figsize=(5.2 * max(len(robots), 1), 4.8), sharey=True,
                             squeeze=False)
    for ax, rob in zip(axes[0], robots):
        sub = d[d.robot == rob]
        _basin_axes(ax, sub, methods, "init_trans_err_mm", ticks)
        n = int(sub.groupby(["method", "init_trans_err_mm"]).size().min()) if len(sub) else 0
        ax.set_title(f"{rob}: {ROBOTS.get(rob, ('', None, rob))[2]}\n({n} runs per point)", fontsize=9)
        ax.set_xlabel("initial error level: ± translational [mm] / ± rotational [°]\n"
                      "on every identified parameter (log scale)", fontsize=9)
    axes[0][0].set_ylabel("reached global optimum [% of runs]")
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(lab), 8), fontsize=9, frameon=False)
    conds = ", ".join(f"{n:g} mm/{m}" for n, m in sorted(set(zip(d.noise_mm, d.n_poses))))
    fig.suptitle(f"Convergence basin: start = true ± error (random signs); pooled over noise/poses ({conds})",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 0.98))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_arms(df: pd.DataFrame, path: str | os.PathLike, methods: Sequence[str] | None = None) -> bool:
    """Single-factor arms: success rate vs rotational error alone and vs translational error alone.

    Returns False (and writes nothing) if the data has no single-factor arms.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centre = df[df.arm.isin(["rot", "trans"])]
    if centre.empty:
        return False
    noise, M = centre.noise_mm.iloc[0], centre.n_poses.iloc[0]
    base = df[(df.arm == "joint") & (df.level == 0) & (df.noise_mm == noise) & (df.n_poses == M)]
    methods = list(methods or pd.unique(df.method))
    robots = list(pd.unique(df.robot))
    fig, axes = plt.subplots(2, len(robots), figsize=(5.2 * len(robots), 8.2), sharey=True, squeeze=False)
    for row, (arm, x, name) in enumerate((("rot", "init_rot_err_deg", "rotational"),
                                          ("trans", "init_trans_err_mm", "translational"))):
        d = pd.concat([base, centre[centre.arm == arm]])
        vals = sorted(pd.unique(d[x]))
        unit = "°" if arm == "rot" else " mm"
        other = "translational 1 mm" if arm == "rot" else "rotational 0.1°"
        ticks = {v: f"{v:g}{unit}" for v in vals}
        for ax, rob in zip(axes[row], robots):
            _basin_axes(ax, d[d.robot == rob], methods, x, ticks)
            n = int(d[d.robot == rob].groupby(["method", x]).size().min()) if len(d[d.robot == rob]) else 0
            ax.set_title(f"{rob}: {name} start error only ({other}); {n} runs per point", fontsize=9)
            ax.set_xlabel(f"initial error of every {name} parameter")
        axes[row][0].set_ylabel("reached global optimum [% of runs]")
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(lab), 8), fontsize=9, frameon=False)
    fig.suptitle(f"Single-factor arms at {noise:g} mm noise, {M} poses", fontsize=11)
    fig.tight_layout(rect=(0, 0.04, 1, 0.98))
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True


def plot_solver_times(df: pd.DataFrame, path: str | os.PathLike, methods: Sequence[str] | None = None) -> None:
    """Distribution of solve times per method (box plots, log scale, ms), one box per robot."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    methods = list(methods or pd.unique(df.method))
    robots = list(pd.unique(df.robot))
    d = df[(df.status != "error") & np.isfinite(df.time_ms) & (df.time_ms > 0)]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    nr = max(len(robots), 1)
    width = 0.8 / nr
    fig, ax = plt.subplots(figsize=(max(8.0, 1.25 * len(methods) + 2), 5.2))
    for j, rob in enumerate(robots):
        data, pos = [], []
        for i, m in enumerate(methods):
            v = d[(d.robot == rob) & (d.method == m)].time_ms.to_numpy()
            if v.size:
                data.append(v)
                pos.append(i + (j - (nr - 1) / 2) * width)
        if not data:
            continue
        bp = ax.boxplot(data, positions=pos, widths=width * 0.85, patch_artist=True, whis=(5, 95),
                        showfliers=True, flierprops={"marker": ".", "ms": 2, "alpha": 0.4},
                        medianprops={"color": "k", "lw": 1.5})
        for b in bp["boxes"]:
            b.set_facecolor(colors[j % len(colors)])
            b.set_alpha(0.75)
    med = d.groupby("method").time_ms.median()
    ax.set_xticks(range(len(methods)))
    ax.set_xticklabels([f"{m}\n(median {med.get(m, float('nan')):.3g} ms)" for m in methods], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("solve time per run [ms] (log scale)")
    ax.set_xlabel("method (boxes: 25–75 %, whiskers: 5–95 %, dots: outliers)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend([Patch(facecolor=colors[j % len(colors)], alpha=0.75) for j in range(len(robots))], robots,
              title="robot", fontsize=9, loc="upper left")
    ax.set_title(f"Solve time per run, all {len(d)} runs (CasADi Functions prebuilt; "
                 "IPOPT solver built once per data set, not included)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ---------------------------------------------------------------------------
# report

def _md_table(df: pd.DataFrame, index_name: str | None = None, fmt=None) -> str:
    fmt = fmt or (lambda v: f"{v:.0f}" if isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v) else
                  ("–" if isinstance(v, (float, np.floating)) else str(v)))
    cols = [index_name or (df.index.name or "")] + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        lines.append("| " + " | ".join([str(idx)] + [fmt(v) for v in row.to_numpy()]) + " |")
    return "\n".join(lines)


def _largest_reliable(rates: pd.Series, threshold: float = 90.0) -> float:
    """Largest x of the leading run of rates ≥ threshold (NaN if the first is below)."""
    best = float("nan")
    for x, r in rates.sort_index().items():
        if r >= threshold:
            best = x
        else:
            break
    return best


def summary_markdown(df: pd.DataFrame, design: Design | None = None, runtime_s: float | None = None,
                     jobs: int | None = None) -> str:
    """The study's headline findings, computed from the results table."""
    methods = list(design.methods) if design else list(pd.unique(df.method))
    methods = [m for m in methods if m in set(df.method)]
    out = ["# Solver comparison: convergence basin and speed", "",
           "Generated by `scripts/compare_solvers.py` (`casadical compare`) from `solver_comparison.csv`; "
           "every number below is computed from that file.", ""]
    out += ["## Design", ""]
    if design is not None:
        out.append(design.describe() + ".")
        out.append("")
    out += [f"* {len(df)} runs ({df.groupby(['robot', 'noise_mm', 'n_poses', 'replicate']).ngroups} data sets, "
            f"{len(methods)} methods)" + (f", wall time {format_duration(runtime_s)}" if runtime_s else "")
            + (f" with jobs={jobs} on {os.cpu_count()} cores" if jobs is not None else "") + ".",
            "* True robots: " + "; ".join(f"`{r}` — {ROBOTS[r][2]}" for r in pd.unique(df.robot) if r in ROBOTS)
            + f" (perturbation: rotations N(0, {TRUE_PERTURBATION['rot_deg']}°), translations "
              f"N(0, {TRUE_PERTURBATION['trans_mm']} mm), fixed seeds).",
            "* Start model: every identified parameter = true ± the level (sign uniformly random, seed per run). "
            "Data: joint angles uniform in ±90°, noise uniform in ±noise per coordinate.",
            f"* **Reached the global optimum** ⇔ cost ≤ (1 + {REL_TOL:g})·ref + {ABS_TOL_PER_POSE:g}·M mm², "
            f"ref = lowest cost of the true parameters and of {', '.join(REFERENCE_METHODS)} started from them "
            "(the absolute floor, RMS ≈ 1e-6 mm, matters only for noise-free data).",
            "* Times: the solver's own wall time with the CasADi Functions prebuilt (`time_ms`); "
            "IPOPT's solver build (once per data set) is in `wall_ms` only.", ""]

    j = df[df.arm == "joint"]
    lv = j.drop_duplicates("level").sort_values("level")
    lab = {int(r.level): f"{r.init_rot_err_deg:g}°/{r.init_trans_err_mm:g} mm" for r in lv.itertuples()}
    if len(j):
        t = j.groupby(["method", "level"]).reached_global.mean().unstack() * 100
        t = t.reindex(methods).rename(columns=lab)
        n = int(j.groupby(["method", "level"]).size().min())
        out += ["## Reached the global optimum [% of runs] vs initial error (joint arm, all robots and conditions)",
                "", f"{n} runs per cell.", "", _md_table(t, "method \\ initial error"), ""]
        for rob in pd.unique(j.robot):
            tr = j[j.robot == rob].groupby(["method", "level"]).reached_global.mean().unstack() * 100
            tr = tr.reindex(methods).rename(columns=lab)
            nr = int(j[j.robot == rob].groupby(["method", "level"]).size().min())
            out += [f"### {rob} ({nr} runs per cell)", "", _md_table(tr, "method \\ initial error"), ""]
        # solver's own success flag, and false convergence
        s = j.groupby(["method", "level"]).success.mean().unstack() * 100
        s = s.reindex(methods).rename(columns=lab)
        out += ["## The solvers' own success flag [% of runs] (joint arm)", "", _md_table(s, "method \\ initial error"),
                ""]
    arms = df[df.arm.isin(["rot", "trans"])]
    if len(arms):
        c_noise, c_M = arms.noise_mm.iloc[0], arms.n_poses.iloc[0]
        base = df[(df.arm == "joint") & (df.level == 0) & (df.noise_mm == c_noise) & (df.n_poses == c_M)]
        for arm, x, unit, other in (("rot", "init_rot_err_deg", "°", "translational error 1 mm"),
                                    ("trans", "init_trans_err_mm", " mm", "rotational error 0.1°")):
            d = pd.concat([base, arms[arms.arm == arm]])
            t = d.groupby(["method", x]).reached_global.mean().unstack() * 100
            t = t.reindex(methods)
            t.columns = [f"{v:g}{unit}" for v in t.columns]
            out += [f"## Single-factor arm '{arm}' ({other}; {c_noise:g} mm, {c_M} poses) [% reached global]", "",
                    _md_table(t, "method"), ""]

    ok = df[df.status != "error"]
    med = ok.groupby(["method", "robot"]).time_ms.median().unstack().reindex(methods)
    med["all"] = ok.groupby("method").time_ms.median().reindex(methods)
    g = ok[ok.reached_global].groupby("method")
    med["all, reached global"] = g.time_ms.median().reindex(methods)
    f2 = lambda v: f"{v:.3g}" if isinstance(v, (float, np.floating)) and np.isfinite(v) else "–"
    out += ["## Median solve time [ms]", "", _md_table(med, "method", f2), ""]
    it = ok.groupby("method").agg(iterations=("iterations", "median"), nfev=("nfev", "median"),
                                  njev=("njev", "median"),
                                  p95_time_ms=("time_ms", lambda v: float(np.percentile(v, 95))),
                                  max_time_ms=("time_ms", "max")).reindex(methods)
    out += ["## Median iterations and evaluations (all runs)", "", _md_table(it, "method", f2), ""]
    if len(j):
        c_noise = design.centre[0] if design else j.noise_mm.mode().iloc[0]
        jm = j[(j.noise_mm == c_noise) & (j.status != "error")]
        mt = jm.assign(M=jm.n_poses).groupby(["method", "M"]).time_ms.median().unstack().reindex(methods)
        mt.columns = [f"M={c}" for c in mt.columns]
        out += [f"## Median solve time [ms] by number of poses (joint arm, noise {c_noise:g} mm)", "",
                _md_table(mt, "method", f2), ""]
        nz = j.groupby(["method", "noise_mm"]).reached_global.mean().unstack().reindex(methods) * 100
        nz.columns = [f"noise {c:g} mm" for c in nz.columns]
        out += ["## Reached global [%] by noise (joint arm, all levels, all poses)", "", _md_table(nz, "method"), ""]

    # what stands out (all computed)
    notes = []
    hi = pd.Series(dtype=float)
    if len(j):
        tr = j.groupby(["method", "level"]).reached_global.mean().unstack() * 100
        widest = {m: _largest_reliable(tr.loc[m]) for m in methods if m in tr.index}
        top = max(lv.level) if len(lv) else 0
        at_top = (j[j.level == top].groupby("method").reached_global.mean() * 100).reindex(methods)
        best = [m for m, v in at_top.items() if v == at_top.max()]
        rest = ", ".join(f"{m} {v:.0f} %" for m, v in at_top.items() if m not in best)
        notes.append(f"At the largest initial error ({lab.get(top, '')}) the global optimum is reached most often by "
                     f"**{', '.join(best)}** ({at_top.max():.0f} % of runs)" + (f"; {rest}" if rest else "") + ".")
        wid = ", ".join(f"{m}: {('up to ' + lab[int(w)]) if np.isfinite(w) else 'none'}" for m, w in widest.items())
        notes.append("Largest initial error up to which a method reaches the global optimum in ≥ 90 % of the runs "
                     f"at every smaller level (joint arm, pooled over robots): {wid}.")
        upper = sorted(lv.level)[-2:]
        hi = j[j.level.isin(upper)].groupby("method").reached_global.mean().reindex(methods) * 100
        fam = {"separable (two-step, varpro-*)": ["two-step", "varpro-gp", "varpro-kaufman"],
               "full Gauss–Newton (standard-*)": ["standard-none", "standard-thesis", "standard-colnorm"],
               "full damped / NLP (scipy-lm, ipopt)": ["scipy-lm", "ipopt"]}
        fam_txt = "; ".join(f"{k}: " + ", ".join(f"{m} {hi[m]:.0f} %" for m in v if m in hi.index and np.isfinite(hi[m]))
                            for k, v in fam.items() if any(m in hi.index and np.isfinite(hi[m]) for m in v))
        notes.append(f"At the two largest levels ({', '.join(lab[int(u)] for u in upper)}) pooled: {fam_txt}.")
        if {"standard-none", "standard-thesis", "standard-colnorm"} <= set(hi.dropna().index):
            sn, st, sc = hi["standard-none"], hi["standard-thesis"], hi["standard-colnorm"]
            verdict = ("column scaling does not enlarge the standard method's basin — the scaled variants reach "
                       "the optimum less or equally often" if max(st, sc) <= sn else
                       "column scaling enlarges the standard method's basin")
            n_div = j[j.method.isin(["standard-thesis", "standard-colnorm"])].status.eq("diverged").sum()
            n_div0 = j[j.method.eq("standard-none")].status.eq("diverged").sum()
            notes.append(f"Scaling: {verdict} (none {sn:.0f} %, thesis {st:.0f} %, column-norm {sc:.0f} % at the two "
                         f"largest levels; runs declared diverged: {n_div} scaled vs {n_div0} unscaled).")
        false_conv = (j.success & ~j.reached_global).groupby(j.method).sum().reindex(methods)
        fc = ", ".join(f"{m} {int(v)}" for m, v in false_conv.items() if v > 0)
        fcr = j[j.success & ~j.reached_global]
        detail = ""
        if len(fcr):
            same = fcr.groupby("seed").cost_mm2.nunique()
            detail = (f"; they end at costs {fcr.cost_mm2.min():.3g}–{fcr.cost_mm2.max():.3g} mm² with the largest "
                      f"rotational error {fcr.max_rot_err_deg.min():.0f}–{fcr.max_rot_err_deg.max():.0f}° "
                      f"(robots: {', '.join(sorted(set(fcr.robot)))}; levels: "
                      f"{', '.join(sorted({lab[int(v)] for v in fcr.level}))})")
            multi = [int(k) for k, g in j[j.seed.isin(fcr.seed)].groupby("seed")
                     if (np.isclose(g.cost_mm2, fcr[fcr.seed == k].cost_mm2.iloc[0], rtol=1e-6)).sum() > 1]
            if multi:
                detail += (f"; in {len(multi)} of these {same.size} starts several methods stop at the same cost, "
                           "i.e. a genuine local minimum")
        notes.append("Runs whose solver reported success but did not reach the global optimum "
                     f"(a local minimum or stagnation, i.e. a misleading success flag): {fc or 'none'}{detail}.")
        lucky = (~j.success & j.reached_global).groupby(j.method).sum().reindex(methods)
        lk = ", ".join(f"{m} {int(v)}" for m, v in lucky.items() if v > 0)
        notes.append(f"Runs at the global optimum without the solver's success flag (e.g. iteration limit hit after "
                     f"arriving): {lk or 'none'}.")
    if len(arms):
        tarm = arms[arms.arm == "trans"]
        if len(tarm):
            tt = tarm.groupby("method").reached_global.mean().reindex(methods) * 100
            immune = [m for m, v in tt.items() if v == 100]
            notes.append("Translational start error alone (up to "
                         f"{tarm.init_trans_err_mm.max():g} mm): 100 % reached by {', '.join(immune) or 'no method'}"
                         + ("; " + ", ".join(f"{m} {v:.0f} %" for m, v in tt.items() if m not in immune)
                            if len(immune) < len(tt.dropna()) else "")
                         + " (two-step and varpro never use the start translations: t is solved from r).")
        rarm = arms[arms.arm == "rot"]
        if len(rarm):
            rt = rarm[rarm.init_rot_err_deg == rarm.init_rot_err_deg.max()].groupby("method").reached_global.mean()
            rt = rt.reindex(methods) * 100
            notes.append(f"Rotational start error alone at {rarm.init_rot_err_deg.max():g}°: "
                         + ", ".join(f"{m} {v:.0f} %" for m, v in rt.items()) + ".")
    if len(j) and j.noise_mm.nunique() > 1:
        nzr = j.groupby("noise_mm").reached_global.mean() * 100
        notes.append("Reached global by measurement noise (all methods and levels of the joint arm): "
                     + ", ".join(f"{k:g} mm {v:.0f} %" for k, v in nzr.items()) + ".")
    mall = ok.groupby("method").time_ms.median().reindex(methods)
    if mall.notna().any():
        fast, slow = mall.idxmin(), mall.idxmax()
        notes.append(f"Fastest median solve: **{fast}** ({mall[fast]:.3g} ms); slowest: **{slow}** "
                     f"({mall[slow]:.3g} ms, {mall[slow] / mall[fast]:.0f}× slower). Medians: "
                     + ", ".join(f"{m} {v:.3g} ms" for m, v in mall.items()) + ".")
        if {"varpro-gp", "varpro-kaufman"} <= set(mall.dropna().index):
            notes.append(f"The Golub–Pereyra Jacobian costs {mall['varpro-gp'] / mall['varpro-kaufman']:.1f}× the time "
                         "of Kaufman's (median) for no larger basin in this study" if
                         hi.get("varpro-gp", 0) <= hi.get("varpro-kaufman", 0) else
                         f"The Golub–Pereyra Jacobian costs {mall['varpro-gp'] / mall['varpro-kaufman']:.1f}× the time "
                         "of Kaufman's (median) and enlarges the basin")
            notes[-1] += "."
        if len(j) and jm.n_poses.nunique() > 1:
            mm = jm.groupby(["method", "n_poses"]).time_ms.median().unstack()
            lo_, hi_ = mm.columns.min(), mm.columns.max()
            notes.append(f"Time from {lo_} to {hi_} poses (median ratio, joint arm at {c_noise:g} mm): "
                         + ", ".join(f"{m} ×{mm.loc[m, hi_] / mm.loc[m, lo_]:.1f}" for m in methods if m in mm.index)
                         + ".")
    errs = df[df.status == "error"]
    notes.append(f"Runs that raised an exception (recorded, study continued): {len(errs)}"
                 + (f" — first: {errs.error.iloc[0]}" if len(errs) else "") + ".")
    beat = df[np.isfinite(df.cost_mm2) & (df.cost_mm2 < (1 - REL_TOL) * df.ref_cost_mm2 - ABS_TOL_PER_POSE * df.n_poses)]
    notes.append(f"Runs that found a lower cost than the reference optimum (reference not global): {len(beat)}"
                 + (f" ({', '.join(sorted(set(beat.robot)))})" if len(beat) else "") + ".")
    if design is not None:
        over = ok[ok.iterations > design.max_iter].groupby("method").size()
        if len(over):
            notes.append(f"Iterations above max_iter = {design.max_iter}: "
                         + ", ".join(f"{m} {c} runs (max {ok[ok.method == m].iterations.max()})" for m, c in over.items())
                         + " — scipy-lm's limit is on evaluations (max_nfev = 100·max_iter), not iterations.")
    mi = ok[ok.status.str.contains("iteration limit", na=False)]
    if len(mi):
        notes.append("Runs stopped by the iteration limit: "
                     + ", ".join(f"{m} {c}" for m, c in mi.groupby("method").size().reindex(methods).dropna().astype(int).items())
                     + ".")
    ref_err = df.drop_duplicates(["robot", "noise_mm", "n_poses", "replicate"])
    re_ = ref_err.groupby("noise_mm").agg(rot=("ref_max_rot_err_deg", "median"), tr=("ref_max_trans_err_mm", "median"))
    notes.append("Parameter error of the reference optimum itself (median over data sets, vs true): "
                 + "; ".join(f"noise {nz:g} mm: {r.rot:.2g}° / {r.tr:.2g} mm" for nz, r in re_.iterrows()) + ".")
    out += ["## What stands out", ""] + [f"* {s}" for s in notes] + [""]
    out += ["## Columns of solver_comparison.csv", ""] + [f"* `{k}` — {v}" for k, v in COLUMN_DOC.items()] + [""]
    return "\n".join(out)


def write_outputs(df: pd.DataFrame, out_dir: str | os.PathLike, design: Design | None = None,
                  plots: bool = True) -> list[Path]:
    """Write ``solver_comparison.csv``, the plots and ``solver_comparison.md`` to ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    csv = out / "solver_comparison.csv"
    if not df.attrs.get("replot"):
        df.to_csv(csv, index=False, float_format="%.10g")
        written.append(csv)
    if plots:
        plot_convergence_basin(df, out / "convergence_basin.png", design.methods if design else None)
        written.append(out / "convergence_basin.png")
        if plot_arms(df, out / "convergence_basin_arms.png", design.methods if design else None):
            written.append(out / "convergence_basin_arms.png")
        plot_solver_times(df, out / "solver_times.png", design.methods if design else None)
        written.append(out / "solver_times.png")
    info = out / "solver_comparison_run.json"
    if not df.attrs.get("replot"):  # a fresh run (not a re-plot of an old CSV): record how it was made
        info.write_text(json.dumps({
            "design": design.describe() if design else None, "runtime_s": df.attrs.get("runtime_s"),
            "jobs": df.attrs.get("jobs"), "cpu_count": os.cpu_count(), "runs": len(df),
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "python": sys.version.split()[0],
            "casadi": _casadi_version()}, indent=2) + "\n")
        written.append(info)
    md = out / "solver_comparison.md"
    md.write_text(summary_markdown(df, design, df.attrs.get("runtime_s"), df.attrs.get("jobs")))
    written.append(md)
    return written


def _casadi_version() -> str:
    import casadi

    return str(casadi.__version__)


def load_results(out_dir: str | os.PathLike) -> pd.DataFrame:
    """Read ``solver_comparison.csv`` (and the run record, if any) back, e.g. to redo plots and report."""
    out = Path(out_dir)
    df = pd.read_csv(out / "solver_comparison.csv", keep_default_na=False,
                     na_values=["", "nan", "NaN"], dtype={"error": str, "message": str, "status": str})
    for c in ("error", "message", "ref_method"):
        df[c] = df[c].fillna("").astype(str)
    info = out / "solver_comparison_run.json"
    if info.exists():
        meta = json.loads(info.read_text())
        df.attrs["runtime_s"], df.attrs["jobs"] = meta.get("runtime_s"), meta.get("jobs")
    df.attrs["replot"] = True
    return df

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

Outcomes and distinct minima
----------------------------
``outcome`` is ``global optimum`` (the rule above), ``other converged point``
(the solver's own success flag, but not the global optimum: a local minimum
or a stall — *not* a success), ``not converged`` or ``error``. Within each
data set the converged end points are grouped by cost (relative 1e-6 +
1e-12·M mm²) into distinct minima: ``minimum`` 0 is the global optimum,
1, 2, … the others in increasing cost, −1 a run that did not converge.

Methods
-------
Rows carry the study ``label`` (``--methods``), the calibrate ``method`` and
its ``variant`` in the method vocabulary ``METHOD:key=value[,key=value]``
(e.g. ``standard:scaling=none``).

Timings
-------
Solve times are machine-dependent: they go to ``solver_comparison_timings.csv``
and ``solver_comparison_timings.md`` (and the run record
``solver_comparison_timings.json``); ``solver_comparison.csv`` and ``.md``
regenerate exactly.

Seeds
-----
Every run's seed is a hash of its factor levels and replicate index
(:func:`stable_seed`), so a run can be repeated alone
(``casadical compare --only-seed SEED``) with identical results.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import pandas as pd

from ..data import Measurements
from ..executor import run_unordered
from ..model import RobotModel, load_model
from ..problems import problems_dir
from ..progress import Progress
from ..solvers import Options, Prepared, prepare, solve_prepared
from ..synthetic import simulate_measurements
from .compare_design import (  # noqa: F401
    _NOT_VARIANT,
    ABS_TOL_PER_POSE,
    COLUMN_DOC,
    COLUMNS,
    DEFAULT_METHODS,
    JOINT_LEVELS,
    METHOD_SPECS,
    REFERENCE_METHODS,
    REL_TOL,
    ROBOTS,
    ROT_ARM,
    RUN_KEYS,
    TIMING_COLUMNS,
    TIMING_DOC,
    TRANS_ARM,
    TRUE_PERTURBATION,
    Design,
    Level,
    _levels,
    full_design,
    quick_design,
)

__all__ = [
    "METHOD_SPECS",
    "DEFAULT_METHODS",
    "REFERENCE_METHODS",
    "ROBOTS",
    "COLUMNS",
    "COLUMN_DOC",
    "REL_TOL",
    "ABS_TOL_PER_POSE",
    "Level",
    "Design",
    "DatasetTask",
    "full_design",
    "quick_design",
    "stable_seed",
    "true_model",
    "make_dataset",
    "start_parameters",
    "reached_global",
    "reference_optimum",
    "run_method",
    "run_dataset",
    "build_tasks",
    "run_study",
    "plot_convergence_basin",
    "plot_arms",
    "plot_solver_times",
    "summary_markdown",
    "timings_markdown",
    "write_outputs",
    "load_results",
    "limit_blas_threads",
    "method_variant",
    "parse_variant",
    "label_of",
    "TIMING_COLUMNS",
    "assign_minima",
]


def method_variant(label: str) -> tuple[str, str]:
    """(calibrate method, canonical variant text) of a study label in the method vocabulary of
    :mod:`casadical.solvers.spec`: ``'standard-none'`` → ``('standard', 'scaling=none')``; ``''`` for defaults."""
    try:
        spec = _spec(label)
    except ValueError:  # an option the vocabulary rejects: the run records the solver's error; keep the text
        method, opts = METHOD_SPECS[label]
        return method, ",".join(f"{k}={v}" for k, v in opts.items() if k not in _NOT_VARIANT)
    return spec.method, spec.variant


def _spec(label: str):
    from ..solvers.spec import parse_method_spec

    method, opts = METHOD_SPECS[label]
    kv = ",".join(f"{k}={v}" for k, v in opts.items() if k not in _NOT_VARIANT)
    return parse_method_spec(f"{method}:{kv}" if kv else method)


def parse_variant(text: str) -> tuple[str, dict]:
    """``'METHOD:key=value[,key=value]'`` → ``(METHOD, options)`` (:func:`casadical.solvers.spec.parse_method_spec`).

    Raises
    ------
    ValueError
        On an unknown method, key or value, naming the text and what is accepted.
    """
    from ..solvers.spec import parse_method_spec

    spec = parse_method_spec(text)
    return spec.method, dict(spec.options)


def label_of(name: str) -> str:
    """The study label for a label or a method text (``standard:scaling=none`` → ``standard-none``)."""
    if name in METHOD_SPECS:
        return name
    from ..solvers.spec import parse_method_spec

    want = parse_method_spec(name)
    for label in METHOD_SPECS:
        spec = _spec(label)
        if spec.method == want.method and spec.options == want.options:
            return label
    raise ValueError(
        f"unknown method {name!r} for the comparison; choose a label ({', '.join(METHOD_SPECS)}) or "
        f"its method text ({', '.join(_spec(k).label for k in METHOD_SPECS)})"
    )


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
                starts = [
                    (lv, stable_seed("start", robot, lv.arm, lv.rot_deg, lv.trans_mm, float(noise), M, rep))
                    for lv in levels
                ]
                if only_seed is not None:
                    starts = [s for s in starts if s[1] == only_seed]
                if not starts:
                    continue
                tasks.append(
                    DatasetTask(
                        robot,
                        float(noise),
                        int(M),
                        rep,
                        stable_seed("data", robot, float(noise), M, rep),
                        starts,
                        tuple(design.methods),
                        design.max_iter,
                        design.noise_kind,
                    )
                )
    weight = {"gmf": 1.0, "puma": 1.0, "arm7": 1.3}
    tasks.sort(key=lambda t: -(t.n_poses * len(t.starts) * weight.get(t.robot, 1.0)))
    return tasks


# ---------------------------------------------------------------------------
# robots, data, starts


@cache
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


def make_dataset(
    robot: str, n_poses: int, noise_mm: float, data_seed: int, noise_kind: str = "uniform"
) -> Measurements:
    """Simulated measurements of the true robot (joints uniform in ±90°)."""
    return simulate_measurements(true_model(robot), n_poses, seed=data_seed, noise_mm=noise_mm, noise=noise_kind)


def start_parameters(model: RobotModel, eta_true: np.ndarray, rot_deg: float, trans_mm: float, seed: int) -> np.ndarray:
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
    return {
        "cost": float(cands[best][0]),
        "eta": cands[best][1],
        "method": best,
        "costs": {k: float(v[0]) for k, v in cands.items()},
    }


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
        out: dict[str, Any] = {
            "reached_global": reached_global(cost, ref["cost"], M),
            "success": bool(res.success),
            "status": str(res.status),
            "error": "",
            "iterations": int(res.iterations),
            "nfev": int(res.nfev),
            "njev": int(res.njev),
            "time_ms": 1e3 * float(res.time_s),
            "wall_ms": 1e3 * wall,
            "cost_mm2": cost,
            "max_rot_err_deg": rot,
            "max_trans_err_mm": tr,
            "message": str(res.message)[:200],
        }
    except Exception as exc:  # noqa: BLE001 - a crashing run must not stop the study
        wall = time.perf_counter() - t0
        out = {
            "reached_global": False,
            "success": False,
            "status": "error",
            "error": f"{type(exc).__name__}: {exc}"[:300],
            "iterations": 0,
            "nfev": 0,
            "njev": 0,
            "time_ms": 1e3 * wall,
            "wall_ms": 1e3 * wall,
            "cost_mm2": float("nan"),
            "max_rot_err_deg": float("nan"),
            "max_trans_err_mm": float("nan"),
            "message": "",
        }
    out["ref_cost_mm2"] = ref["cost"]
    out["ref_method"] = ref["method"]
    out["cost_excess_mm2"] = out["cost_mm2"] - ref["cost"]
    out["rms_mm"] = (
        math.sqrt(2.0 * out["cost_mm2"] / (3 * M))
        if np.isfinite(out["cost_mm2"]) and out["cost_mm2"] >= 0
        else float("nan")
    )
    out["ref_max_rot_err_deg"], out["ref_max_trans_err_mm"] = ref["max_rot_err_deg"], ref["max_trans_err_mm"]
    return out


def run_dataset(task: DatasetTask) -> list[dict[str, Any]]:
    """Every method from every start of one data set; one row (dict of :data:`COLUMNS`) per run.

    Never raises: a failure to build the data set or the reference is recorded in every row.
    """
    limit_blas_threads(1)
    rows: list[dict[str, Any]] = []
    base: dict[str, Any] = {
        "robot": task.robot,
        "noise_mm": task.noise_mm,
        "n_poses": task.n_poses,
        "replicate": task.replicate,
        "data_seed": task.data_seed,
    }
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
                row: dict[str, Any] = dict.fromkeys(COLUMNS + TIMING_COLUMNS, float("nan"))
                method, variant = method_variant(label) if label in METHOD_SPECS else (label, label)
                row.update(
                    base,
                    arm=lv.arm,
                    level=lv.index,
                    init_rot_err_deg=lv.rot_deg,
                    init_trans_err_mm=lv.trans_mm,
                    seed=seed,
                    label=label,
                    method=method,
                    variant=variant,
                    reached_global=False,
                    success=False,
                    status="error",
                    error=err,
                    ref_method="",
                    message="",
                    iterations=0,
                    nfev=0,
                    njev=0,
                )
                rows.append(row)
        return rows
    for lv, seed in task.starts:
        eta0 = start_parameters(true, eta_true, lv.rot_deg, lv.trans_mm, seed)
        p = _with_start(prep, eta0, eta_true)
        for label in task.methods:
            method, variant = method_variant(label)
            row = dict(
                base,
                arm=lv.arm,
                level=lv.index,
                init_rot_err_deg=lv.rot_deg,
                init_trans_err_mm=lv.trans_mm,
                seed=seed,
                label=label,
                method=method,
                variant=variant,
            )
            row.update(run_method(p, label, eta_true, ref, opts))
            rows.append({k: row.get(k) for k in COLUMNS + TIMING_COLUMNS})
    return rows


# ---------------------------------------------------------------------------
# running


def limit_blas_threads(n: int = 1) -> bool:
    """Limit OpenBLAS/OpenMP threads of this process to ``n`` (:func:`casadical.threads.limit_threads`).

    The solvers do many small dense factorisations; with several runs in
    parallel (or other load on the machine) multi-threaded BLAS oversubscribes
    the cores and makes them 10–50× slower. Returns True if a limit was applied.
    """
    from ..threads import limit_threads

    return limit_threads(n)


#: least time between two checkpoints of a running study (each rewrites the table of finished runs)
CHECKPOINT_EVERY_S = 2.0


def run_study(
    design: Design,
    jobs: int = -1,
    progress: bool = True,
    only_seed: int | None = None,
    stream=None,
    scheduler=None,
    checkpoint: Callable[[pd.DataFrame], None] | None = None,
) -> pd.DataFrame:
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
    checkpoint : callable, optional
        Called with the rows finished so far (a DataFrame in completion order) as data sets finish,
        at most every :data:`CHECKPOINT_EVERY_S` seconds, so an interrupted study keeps them.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`COLUMNS`, in design order; ``df.attrs['runtime_s']`` holds the wall time.
    """
    tasks = build_tasks(design, only_seed)
    if only_seed is not None and not tasks:
        raise ValueError(
            f"seed {only_seed} is not a run of the {design.name} design "
            "(take it from the 'seed' column of the CSV, and use the same --quick/--replicates)"
        )
    total = sum(t.n_runs for t in tasks)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    last_checkpoint = t0
    bar = Progress(total, f"compare ({design.name})", stream=stream, enabled=progress)
    try:
        for done in run_unordered(run_dataset, tasks, jobs=jobs, scheduler=scheduler):
            if done.error:  # the executor lost the task (run_dataset itself never raises)
                raise RuntimeError(f"data set {done.index} of the {design.name} design was lost: {done.error}")
            rows.extend(done.value)
            bar.update(len(done.value))
            if checkpoint is not None and time.perf_counter() - last_checkpoint >= CHECKPOINT_EVERY_S:
                checkpoint(pd.DataFrame(rows, columns=list(COLUMNS + TIMING_COLUMNS)))
                last_checkpoint = time.perf_counter()
    finally:
        bar.close()
    df = pd.DataFrame(rows, columns=list(COLUMNS + TIMING_COLUMNS))
    order = {m: i for i, m in enumerate(design.methods)}
    arm_order = {"joint": 0, "rot": 1, "trans": 2}
    rob_order = {r: i for i, r in enumerate(design.robots)}
    df = df.assign(_r=df.robot.map(rob_order), _a=df.arm.map(arm_order), _m=df.label.map(order))
    df = df.sort_values(["_r", "noise_mm", "n_poses", "replicate", "_a", "level", "_m"], kind="stable")
    df = df.drop(columns=["_r", "_a", "_m"]).reset_index(drop=True)
    for c in ("reached_global", "success"):
        df[c] = df[c].astype(bool)
    df = assign_minima(df)
    df.attrs["runtime_s"] = time.perf_counter() - t0
    df.attrs["jobs"] = jobs
    return df


def assign_minima(df: pd.DataFrame) -> pd.DataFrame:
    """Add ``outcome`` and ``minimum`` (distinct converged end points per data set, 0 = global; see module doc)."""
    df = df.copy()
    df["outcome"] = np.where(
        df.status == "error",
        "error",
        np.where(df.reached_global, "global optimum", np.where(df.success, "other converged point", "not converged")),
    )
    minimum = np.full(len(df), -1, dtype=int)
    keys = ["robot", "noise_mm", "n_poses", "replicate"]
    for _, grp in df.groupby(keys, sort=False):
        ref = float(grp.ref_cost_mm2.iloc[0])
        tol = ABS_TOL_PER_POSE * float(grp.n_poses.iloc[0])
        conv = grp[(grp.reached_global | grp.success) & np.isfinite(grp.cost_mm2)]
        levels = [ref]
        for c in sorted(conv.cost_mm2[~conv.reached_global]):
            if c > levels[-1] * (1 + REL_TOL) + tol:
                levels.append(c)
        lv = np.array(levels)
        for i, (c, glob) in zip(conv.index, zip(conv.cost_mm2, conv.reached_global)):
            minimum[df.index.get_loc(i)] = 0 if glob else int(np.argmin(np.abs(lv - c)))
    df["minimum"] = minimum
    return df


# render (plots, Markdown) and output files live in compare_report; re-exported here for the old import paths
from .compare_report import (  # noqa: E402
    load_results,
    plot_arms,
    plot_convergence_basin,
    plot_solver_times,
    summary_markdown,
    timings_markdown,
    write_outputs,
)

"""The solver comparison's design and table layout: methods, robots, levels, columns, the global-optimum rule.

Shared by the compute side (:mod:`casadical.studies.compare`) and the render
side (:mod:`casadical.studies.compare_report`), which import it and not each
other's internals (no import circle); see :mod:`casadical.studies.compare`
for what the design means.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from ..methods import METHODS as _REGISTRY
from ..methods import method_names

__all__ = [
    "METHOD_SPECS",
    "DEFAULT_METHODS",
    "REFERENCE_METHODS",
    "REL_TOL",
    "ABS_TOL_PER_POSE",
    "ROBOTS",
    "TRUE_PERTURBATION",
    "COLUMN_DOC",
    "COLUMNS",
    "TIMING_DOC",
    "TIMING_COLUMNS",
    "RUN_KEYS",
    "Level",
    "Design",
    "JOINT_LEVELS",
    "ROT_ARM",
    "TRANS_ARM",
    "full_design",
    "quick_design",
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
for _label, (_method, _opts) in METHOD_SPECS.items():  # a study label names a registered method and its options
    if _method not in _REGISTRY or not set(_opts) <= set(_REGISTRY[_method].options):
        raise ImportError(f"compare label {_label!r}: {_method} {sorted(_opts)} is not in casadical.methods")
#: options that do not change the method (left out of the variant string): the registry's ``variant=False``
_NOT_VARIANT = tuple(dict.fromkeys(k for e in _REGISTRY.values() for k, o in e.options.items() if not o.variant))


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
    "label": "study label of the method (the --methods name)",
    "method": f"calibrate method ({', '.join(method_names())})",
    "variant": "the method's options in the method vocabulary (key=value,...; empty for the defaults); "
    "method:variant names the method in the reports",
    "outcome": "global optimum | other converged point (success flag, not the global optimum) | not converged | error",
    "minimum": "distinct converged end point within the data set: 0 = global optimum, 1, 2, ... others by "
    "increasing cost, -1 = not converged",
    "reached_global": "cost within the global-optimum rule of the reference (see report)",
    "success": "the solver's own success flag (a convergence test was met)",
    "status": "the solver's status string ('error' if the run raised)",
    "error": "exception text if the run raised, else empty",
    "iterations": "iterations reported by the solver",
    "nfev": "residual (function) evaluations",
    "njev": "Jacobian evaluations",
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
#: the machine-dependent columns, written to solver_comparison_timings.csv with the run keys
TIMING_DOC: dict[str, str] = {
    "time_ms": "solve wall time measured by the solver (CasADi Functions already built), ms",
    "wall_ms": "wall time around the solve call (includes building the IPOPT solver on its first use per data set), ms",
}
TIMING_COLUMNS: tuple[str, ...] = tuple(TIMING_DOC)
#: columns that identify a run (joined with the timings)
RUN_KEYS: tuple[str, ...] = ("robot", "arm", "level", "noise_mm", "n_poses", "replicate", "seed", "label")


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
        return (
            f"design '{self.name}': robots {', '.join(self.robots)}; joint-arm levels {lv}; "
            f"single-factor arms (at {self.centre[0]:g} mm/{self.centre[1]} poses) {arms}; "
            f"conditions (noise, poses) {cond}; {self.replicates} replicate(s); "
            f"methods {', '.join(self.methods)}; max_iter {self.max_iter}; {self.noise_kind} noise"
        )


def _levels(arm: str, pairs: Iterable[tuple[float, float]]) -> tuple[Level, ...]:
    return tuple(Level(arm, i, float(r), float(t)) for i, (r, t) in enumerate(pairs))


#: the joint arm of the full design: (rotational deg, translational mm)
JOINT_LEVELS = ((0.1, 1.0), (1.0, 10.0), (5.0, 30.0), (15.0, 100.0), (30.0, 300.0), (45.0, 1000.0))
ROT_ARM = ((0.1, 1.0), (1.0, 1.0), (5.0, 1.0), (15.0, 1.0), (45.0, 1.0))
TRANS_ARM = ((0.1, 1.0), (0.1, 10.0), (0.1, 100.0), (0.1, 1000.0))


def full_design(
    replicates: int = 5,
    methods: Sequence[str] = DEFAULT_METHODS,
    robots: Sequence[str] = tuple(ROBOTS),
    max_iter: int = 100,
) -> Design:
    """The full study: 3 robots × 6 joint levels × 4 conditions (+ 8 single-factor starts at the centre)."""
    return Design(
        "full",
        tuple(robots),
        _levels("joint", JOINT_LEVELS),
        _levels("rot", ROT_ARM[1:]) + _levels("trans", TRANS_ARM[1:]),
        conditions=((0.0, 30), (0.02, 30), (0.2, 30), (0.02, 100)),
        centre=(0.02, 30),
        replicates=replicates,
        methods=tuple(methods),
        max_iter=max_iter,
    )


def quick_design(
    methods: Sequence[str] = DEFAULT_METHODS, robots: Sequence[str] = tuple(ROBOTS), max_iter: int = 100
) -> Design:
    """A tiny design for CI: 2 joint levels, one condition, one replicate."""
    return Design(
        "quick",
        tuple(robots),
        _levels("joint", ((1.0, 10.0), (15.0, 100.0))),
        conditions=((0.02, 30),),
        centre=(0.02, 30),
        replicates=1,
        methods=tuple(methods),
        max_iter=max_iter,
    )

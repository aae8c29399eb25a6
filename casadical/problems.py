"""The test problems in the repository's ``problems/`` folder, with known answers.

Like CasADi's ``hs071()`` problems: each :class:`Problem` carries a start
model, data (or a way to make it) and, where one exists, the true parameters.

The files are package data: ``casadical/problem_data`` is a symbolic link to
the top-level ``problems/`` folder, so the one copy in ``problems/`` serves a
source checkout, an editable install and a wheel (the build copies the files
through the link), all read through :mod:`importlib.resources`.
"""

from __future__ import annotations

import importlib.resources
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import Measurements, load_measurements
from .model import RobotModel, load_model
from .synthetic import simulate_measurements

__all__ = [
    "Problem",
    "problems_dir",
    "builtin_problems",
    "resolve_model",
    "puma560",
    "gmf_theoretical",
    "gmf_nominal_rule",
    "PROBLEM_NAMES",
    "get_problem",
]


def problems_dir() -> Path:
    """The folder of the built-in problems (``$CASADICAL_PROBLEMS`` overrides).

    Returns
    -------
    pathlib.Path
        ``casadical/problem_data`` of the installed package (in a checkout: a
        link to ``problems/``), holding ``puma560/``, ``gmf_sr110/``, ``arm7/``.

    Raises
    ------
    FileNotFoundError
        If the package was installed without its data (e.g. from a zip, or a
        build that dropped ``problem_data``).
    """
    env = os.environ.get("CASADICAL_PROBLEMS")
    if env:
        return Path(env)
    root = importlib.resources.files("casadical") / "problem_data"
    if not isinstance(root, Path) or not (root / "puma560" / "model.txt").is_file():
        raise FileNotFoundError(
            f"casadical's built-in problems are missing ({root}): reinstall casadical from a wheel or "
            "source tree that includes casadical/problem_data, or set CASADICAL_PROBLEMS to a copy of "
            "the repository's problems/ folder"
        )
    return root


def builtin_problems() -> dict[str, Path]:
    """Name → model file of each built-in problem folder (``puma560``, ``gmf_sr110``, ``arm7``)."""
    root = problems_dir()
    return {d.name: d / "model.txt" for d in sorted(root.iterdir()) if (d / "model.txt").is_file()}


def resolve_model(name_or_path: str | os.PathLike) -> Path:
    """A model file path, or a built-in problem's name (``puma560``) → its ``model.txt``.

    An existing path wins over a built-in name.

    Raises
    ------
    FileNotFoundError
        For a bare name that is neither a file nor a built-in problem (the message lists them).
    """
    p = Path(name_or_path)
    if p.exists():
        return p
    known = builtin_problems()
    if str(name_or_path) in known:
        return known[str(name_or_path)]
    if len(p.parts) == 1 and not p.suffix:
        raise FileNotFoundError(
            f"{name_or_path}: no such model file, and not a built-in problem (built-in: {', '.join(known)})"
        )
    return p


@dataclass
class Problem:
    """A calibration problem.

    Attributes
    ----------
    name : str
    model : RobotModel
        The start model (its values are the initial guess).
    data : Measurements
        Calibration data.
    validation : Measurements or None
    eta_true : ndarray or None
        True parameters (internal units) where known.
    true_model : RobotModel or None
    """

    name: str
    model: RobotModel
    data: Measurements
    validation: Measurements | None = None
    eta_true: np.ndarray | None = None
    true_model: RobotModel | None = None


def puma560() -> Problem:
    """Lei's PUMA 560 CMM data (appendix C): 24 calibration and 23 validation poses."""
    d = problems_dir() / "puma560"
    m = load_model(d / "model.txt")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the thesis rotations are slightly non-orthonormal
        cal = load_measurements(d / "calibration.csv", m)
        val = load_measurements(d / "validation.csv", m)
    return Problem("puma560", m, cal, val)


def gmf_nominal_rule(value: float, kind: str) -> float:
    """Nominal value assumed for the GMF SR-110 (see problems/gmf_sr110/README.md).

    Rotational parameters → 0°; translations within ±5 mm → 0; larger
    translations → the nearest multiple of 10 mm.
    """
    if kind == "R" or abs(value) <= 5.0:
        return 0.0
    return 10.0 * round(value / 10.0)


def gmf_theoretical(
    M: int = 30,
    seed: int = 0,
    noise_mm: float = 0.0,
    noise: str = "uniform",
    joint_range_deg: tuple[float, float] = (-90.0, 90.0),
) -> Problem:
    """Sec. 5.1: theoretical GMF SR-110 data from the nominal ("actual") model,
    starting from the perturbed appendix B.2 model."""
    d = problems_dir() / "gmf_sr110"
    start = load_model(d / "model.txt")
    true = load_model(d / "nominal.txt")
    data = simulate_measurements(true, M, seed=seed, noise_mm=noise_mm, noise=noise, joint_range_deg=joint_range_deg)
    val = simulate_measurements(true, M, seed=seed + 10_000, joint_range_deg=joint_range_deg)
    return Problem(f"gmf_sr110(M={M},seed={seed},noise={noise_mm})", start, data, val, true.eta_nominal, true)


PROBLEM_NAMES = ("puma560", "gmf_theoretical")


def get_problem(name: str, **kw) -> Problem:
    if name == "puma560":
        return puma560()
    if name in ("gmf", "gmf_theoretical", "gmf_sr110"):
        return gmf_theoretical(**kw)
    raise KeyError(f"unknown problem {name!r}; known: {PROBLEM_NAMES}")

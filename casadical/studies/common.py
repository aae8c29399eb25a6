"""Shared pieces of the thesis reproduction: the thesis's own figures, the compared methods, quiet solver calls."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..conditioning import column_norm_scaling
from ..data import Measurements
from ..model import RobotModel
from ..result import CalibrationResult
from ..solvers import Options, calibrate, prepare
from ..solvers.common import Prepared

__all__ = [
    "THESIS",
    "CMM_ACCURACY_MM",
    "CMM_REPEATABILITY_MM",
    "SINGULAR_RTOL",
    "MethodSpec",
    "METHOD_SPECS",
    "quiet_calibrate",
    "quiet_prepare",
    "param_errors",
    "rms",
    "optimal_scaling_fn",
    "is_singular",
]

#: condition numbers and other figures quoted in Ives (1995), sec. 5 (the only numeric constants of the report)
THESIS: dict[str, Any] = {
    "gmf_cond": {"J": 64869.6, "J_thesis": 235.09, "J_p": 55.12, "R_B": 14.69},
    "puma_cond": {"J": 2.788e9, "J_p": 1606.0, "R_B": 8.0},
    "gmf_method_diff": 1e-9,  # sec. 5.1.2 "1E-9 or less"
    "puma_std_better_mm": 0.02,  # sec. 5.2 "less than 0.02 mm better"
    "noise_mm": 0.2,  # sec. 5.1.2 "2 tenths of a millimeter or less"
}
#: CMM accuracy and repeatability claimed for Lei's Mitutoya CX-D2 (sec. 5.2), mm
CMM_ACCURACY_MM = 0.1
CMM_REPEATABILITY_MM = 0.01
#: relative singular value (of the column-normalised matrix) below which a matrix is called singular
SINGULAR_RTOL = 1e-12


@dataclass(frozen=True)
class MethodSpec:
    """A solver and its options, under a label used in every table.

    Attributes
    ----------
    label : str
        Name in the CSVs (``method`` column).
    method : str
        Solver of :func:`casadical.solvers.calibrate`.
    options : dict
        Method options.
    description : str
    """

    label: str
    method: str
    options: dict = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        # the method and its option names come from the registry: a renamed option fails here, not mid-study
        from ..methods import get

        unknown = set(self.options) - set(get(self.method).options)
        if unknown:
            raise ValueError(f"study method {self.label!r}: {self.method} has no option(s) {sorted(unknown)}")

    @property
    def variant(self) -> str:
        """Canonical variant text of the method vocabulary (:mod:`casadical.solvers.spec`; '' for defaults)."""
        from ..solvers.spec import parse_method_spec

        opts = ",".join(f"{k}={v}" for k, v in self.options.items())
        return parse_method_spec(f"{self.method}:{opts}" if opts else self.method).variant


#: the methods compared in sec. 5.1 and 5.2 (study labels of registry methods, :mod:`casadical.methods`)
METHOD_SPECS: tuple[MethodSpec, ...] = (
    MethodSpec("standard", "standard", {"scaling": "none"}, "standard method (sec. 2.3), unscaled, Gauss–Newton"),
    MethodSpec(
        "standard-thesis-scaled",
        "standard",
        {"scaling": "thesis"},
        "standard method, translational columns × Σ|t| (sec. 3.2.1.2)",
    ),
    MethodSpec("two-step", "two-step", {}, "the thesis's new method (sec. 4)"),
    MethodSpec(
        "varpro-golub-pereyra",
        "varpro",
        {"jacobian": "golub-pereyra"},
        "variable projection, exact Golub–Pereyra Jacobian, Levenberg–Marquardt",
    ),
    MethodSpec(
        "varpro-kaufman",
        "varpro",
        {"jacobian": "kaufman"},
        "variable projection, Kaufman Jacobian (= J_p), Levenberg–Marquardt",
    ),
    MethodSpec("ipopt", "ipopt", {}, "IPOPT (CasADi nlpsol), full problem, exact Hessian"),
    MethodSpec("scipy-lm", "scipy-lm", {}, "scipy least_squares(method='lm'), full problem"),
)


def quiet_calibrate(model: RobotModel, meas: Measurements, method: str, **kw) -> CalibrationResult:
    """:func:`casadical.solvers.calibrate` with warnings silenced (the studies record them in their tables)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return calibrate(model, meas, method, **kw)


def quiet_prepare(model: RobotModel, meas: Measurements) -> Prepared:
    """:func:`casadical.solvers.prepare` with default options and warnings silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return prepare(model, meas, Options())


def param_errors(model: RobotModel, eta: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(max |Δr| in deg, max |Δt| in mm) between two eta vectors (internal units, mm)."""
    d = np.asarray(eta, float) - np.asarray(ref, float)
    if not np.all(np.isfinite(d)):
        return float("inf"), float("inf")
    rot = float(np.degrees(np.max(np.abs(d[model.rot_index])))) if model.n_rot else 0.0
    tr = float(np.max(np.abs(d[model.trans_index]))) if model.n_trans else 0.0
    return rot, tr


def rms(cost_mm2: float, n_rows: int) -> float:
    """RMS residual per coordinate from a cost ½‖e‖² over ``n_rows`` rows."""
    return math.sqrt(2.0 * cost_mm2 / n_rows) if np.isfinite(cost_mm2) and cost_mm2 >= 0 else float("nan")


def optimal_scaling_fn():
    """``conditioning.optimal_scaling`` if available, else None."""
    try:
        from ..conditioning import optimal_scaling
    except (ImportError, AttributeError):  # pragma: no cover - optional
        return None
    return optimal_scaling


def is_singular(A: np.ndarray) -> bool:
    """True if the column-normalised ``A`` has a relative singular value below :data:`SINGULAR_RTOL`."""
    if A.size == 0:
        return False
    s = np.linalg.svd(A * column_norm_scaling(A), compute_uv=False)
    return bool(s[-1] <= SINGULAR_RTOL * s[0])

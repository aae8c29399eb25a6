"""Calibration solvers behind one entry point, :func:`calibrate`.

=============  ===============================================================
``two-step``   the thesis's new method (sec. 4), the default
``standard``   Gauss–Newton on all parameters (sec. 2.3), with optional scaling
``varpro``     variable projection, Golub–Pereyra or Kaufman Jacobian, LM steps
``ipopt``      CasADi ``nlpsol('ipopt')`` on the full problem
``scipy-lm``   ``scipy.optimize.least_squares(method='lm')`` on the full problem
=============  ===============================================================
"""

from __future__ import annotations

import dataclasses
import time


from ..data import Measurements
from ..model import RobotModel
from ..result import CalibrationResult
from ..threads import SMALL_PROBLEM_POSES, single_thread
from .common import Options, Prepared, prepare
from .ipopt import solve_ipopt
from .orientation import orientation_step
from .scipy_lm import solve_scipy_lm
from .standard import solve_standard
from .two_step import solve_two_step
from .varpro import solve_varpro

__all__ = ["calibrate", "METHODS", "Options", "prepare", "Prepared", "solve_prepared"]

METHODS = ("two-step", "standard", "varpro", "ipopt", "scipy-lm")

_SOLVE = {
    "two-step": solve_two_step,
    "standard": solve_standard,
    "varpro": solve_varpro,
    "ipopt": solve_ipopt,
    "scipy-lm": solve_scipy_lm,
}

_OPTION_FIELDS = {f.name for f in dataclasses.fields(Options)}


def solve_prepared(prep: Prepared, method: str = "two-step", opts: Options | None = None,
                   **method_options) -> CalibrationResult:
    """Solve an already prepared problem (reuse ``prep`` to time solves alone)."""
    if method not in _SOLVE:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    opts = opts or Options()
    with single_thread(prep.M <= SMALL_PROBLEM_POSES):  # small matrices: BLAS threads cost more than they gain
        res = _SOLVE[method](prep, opts, **method_options)
        orient = prep.extra.get("orientation_params", [])
        if orient and prep.Tm is not None and not (method == "standard" and method_options.get("use_orientation", True)):
            t0 = time.perf_counter()
            res = orientation_step(prep, res, opts)
            res.time_s += time.perf_counter() - t0
    return res


def calibrate(model: RobotModel, meas: Measurements, method: str = "two-step", *,
              fixed: list[str] | None = None, use_orientation: bool | None = None,
              **options) -> CalibrationResult:
    """Calibrate ``model`` (its values are the start) on measurements ``meas``.

    Parameters
    ----------
    model : RobotModel
    meas : Measurements
    method : str
        One of :data:`METHODS`.
    fixed : list of str, optional
        Parameters to hold at their model values.
    use_orientation : bool, optional
        Use r11..r33 if the model's first line and the data allow (default).
    **options
        :class:`Options` fields (``max_iter``, ``xtol``, ``ftol``, ``gtol``,
        ``blowup``, ``fix_unidentifiable``) and method options:
        standard: ``scaling``, ``linear_solver``, ``precision``;
        two-step: ``backend`` ('dense' | 'gram'), ``chunk``;
        varpro: ``jacobian`` ('golub-pereyra' | 'kaufman'), ``damping``, ``lam0``;
        ipopt: ``hessian`` ('exact' | 'gauss-newton'), ``print_level``;
        scipy-lm: ``x_scale``.

    Returns
    -------
    CalibrationResult
        Never raises for a solver failure: ``success`` is False and
        ``status``/``message`` say why.
    """
    if method not in _SOLVE:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    common = {k: v for k, v in options.items() if k in _OPTION_FIELDS}
    specific = {k: v for k, v in options.items() if k not in _OPTION_FIELDS}
    opts = Options(**common)
    prep = prepare(model, meas, opts, use_orientation=use_orientation, fixed=fixed)
    return solve_prepared(prep, method, opts, **specific)

"""Calibration solvers behind one entry point, :func:`calibrate`.

The methods are the entries of the registry :mod:`casadical.methods` (name, solve function, options);
today's:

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
from collections.abc import Callable, MutableMapping, Sequence
from typing import Any

import numpy as np

from .. import methods as _registry
from ..compile import compile_timer
from ..data import Measurements
from ..model import RobotModel
from ..observations.priors import prior_extras
from ..observations.setup import Setup
from ..result import CalibrationResult
from ..threads import blas_small, single_thread
from .common import Options, Prepared, prepare, underdetermined_result
from .ipopt import solve_ipopt  # noqa: F401 - the solve functions stay importable here
from .orientation import orientation_step
from .robust import irls, normalize_loss
from .rows import estimate_joint_sigmas, fit_statistics
from .scipy_lm import solve_scipy_lm  # noqa: F401
from .spec import METHOD_OPTIONS, MethodSpec, check_fit_options, check_method_options, parse_method_spec
from .standard import solve_standard  # noqa: F401
from .two_step import solve_two_step  # noqa: F401
from .varpro import solve_varpro  # noqa: F401

__all__ = [
    "calibrate",
    "METHODS",
    "Options",
    "prepare",
    "Prepared",
    "solve_prepared",
    "refit_without_outliers",
    "MethodSpec",
    "parse_method_spec",
    "METHOD_OPTIONS",
]

#: the registered method names (a live view of :data:`casadical.methods.METHODS`)
METHODS = _registry.NamesView()


class _SolveView(MutableMapping):
    """method → solve function, read from the registry (imported on first use).

    Items set here (``monkeypatch.setitem(solvers._SOLVE, ...)`` in tests) override the registry's function.
    """

    def __init__(self) -> None:
        self._override: dict[str, Callable] = {}

    def __getitem__(self, name: str) -> Callable:
        if name in self._override:
            return self._override[name]
        return _registry.METHODS[name].load()

    def __setitem__(self, name: str, fn: Callable) -> None:
        self._override[name] = fn

    def __delitem__(self, name: str) -> None:
        del self._override[name]

    def __contains__(self, name: object) -> bool:  # without loading the method's module
        return name in self._override or name in _registry.METHODS

    def __iter__(self):
        return iter(dict.fromkeys([*_registry.METHODS, *self._override]))

    def __len__(self) -> int:
        return len(set(_registry.METHODS) | set(self._override))


_SOLVE = _SolveView()

_OPTION_FIELDS = {f.name for f in dataclasses.fields(Options)}


def _solve_one(prep: Prepared, method: str, opts: Options, **method_options) -> CalibrationResult:
    res = _SOLVE[method](prep, opts, **method_options)
    orient = prep.extra.get("orientation_params", [])
    if orient and prep.Tm is not None:  # --orientation separate: the sec. 4.3 step
        t0 = time.perf_counter()
        res = orientation_step(prep, res, opts)
        res.time_s += time.perf_counter() - t0
    return res


def solve_prepared(
    prep: Prepared,
    method: str = "two-step",
    opts: Options | None = None,
    loss: str = "linear",
    f_scale: float | None = None,
    **method_options,
) -> CalibrationResult:
    """Solve an already prepared problem (reuse ``prep`` to time solves alone).

    ``loss`` (linear | huber | soft_l1 | cauchy) and ``f_scale`` select a
    robust fit (:mod:`.robust`): IRLS around the method, except scipy-lm,
    which uses scipy's own loss. Joint orientation rows without σ get the
    mm/rad ratio estimated first (:func:`.rows.estimate_joint_sigmas`).
    """
    if method not in _SOLVE:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    check_method_options(method, method_options)  # clear errors, not CasADi's, for chunk=0 and the like
    check_fit_options(loss, f_scale)
    opts = opts or Options()
    if not isinstance(opts, Options):
        raise TypeError(f"opts must be casadical.Options, got {type(opts).__name__}")
    loss = normalize_loss(loss)
    res = underdetermined_result(prep, method)
    if res is not None:  # the poses cannot determine the parameters: nothing is solved
        return res
    # kernel builds (a new robot's first run) are compile time, not solve time: timed apart (casadical.compile)
    # BLAS threads cost more than they gain here (casadical.threads); a small problem (its stacked rows ×
    # free parameters², every setup's rows with them) calls no threaded BLAS
    small = blas_small(prep.n_rows, int(prep.free.sum()))
    with single_thread(not small), compile_timer() as ct:
        if prep.rows is not None and prep.rows.needs_estimate:
            estimate_joint_sigmas(prep, lambda p: _solve_one(p, "two-step", opts), robust=loss != "linear")
        if loss == "linear":
            res = _solve_one(prep, method, opts, **method_options)
        elif method == "scipy-lm":
            from .robust import DEFAULT_F_SCALE

            res = _solve_one(
                prep, method, opts, loss=loss, f_scale=DEFAULT_F_SCALE if f_scale is None else f_scale, **method_options
            )
        else:
            res = irls(prep, lambda p: _solve_one(p, method, opts, **method_options), loss, f_scale)
        res.extra.update(fit_statistics(prep, res))
        res.extra.update(prior_extras(prep))  # the priors' σ, for the report's prior-dominated marks
        if res.success:  # fits that cannot be right, gross errors, σ too small (rows.fit_statistics)
            res.warnings.extend(w for w in res.extra.get("fit_warnings", []) if w not in res.warnings)
    res.time_s = max(0.0, res.time_s - ct.waited)
    res.timings.update(solve_s=res.time_s, compile_s=ct.seconds)  # a background build: complete after joining
    res.compile_timer = ct
    return res


def calibrate(
    model: RobotModel,
    meas: Measurements,
    method: str = "two-step",
    *,
    fixed: list[str] | None = None,
    use_orientation: bool | None = None,
    orientation: str | None = None,
    sigma_pos: float | None = None,
    sigma_rot: float | None = None,
    loss: str = "linear",
    f_scale: float | None = None,
    reject_outliers: bool = False,
    setups: Sequence[Setup] = (),
    **options,
) -> CalibrationResult:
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
        False: ignore r11..r33 (same as ``orientation='none'``).
    orientation : {'joint', 'separate', 'none'}, optional
        Default joint when the model's first line marks orientation as
        measured and the data has r11..r33, else none (:mod:`.rows`).
    sigma_pos, sigma_rot : float, optional
        Measurement standard deviations, mm and deg (else the data's sigma
        columns); the cost is then Σ(e/σ)²/2.
    loss, f_scale : str, float
        Robust loss (:mod:`.robust`).
    reject_outliers : bool
        Refit once without the poses flagged as outliers, with the same loss.
    setups : sequence of casadical.observations.setup.Setup
        Measurement setups beyond the main positions/poses (several targets,
        sockets, planes, priors): :func:`casadical.problem.prepare_setups`.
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
    check_method_options(method, specific)  # before the (slow) prepare: a bad option fails at once
    check_fit_options(loss, f_scale, sigma_pos, sigma_rot)
    normalize_loss(loss)
    opts = Options(**common)
    pkw: dict[str, Any] = dict(
        use_orientation=use_orientation, fixed=fixed, orientation=orientation, sigma_pos=sigma_pos, sigma_rot=sigma_rot
    )
    if getattr(meas, "n_targets", 1) > 1 or len(getattr(model, "tool_groups", ())) > 1:  # target 1 + Targets setup
        from ..observations.targets import split_targets

        meas, more = split_targets(model, meas, sigma_pos)
        setups = [*setups, *more]
    if setups:
        pkw["setups"] = list(setups)
    with single_thread():
        prep = prepare(model, meas, opts, **pkw)
        res = solve_prepared(prep, method, opts, loss=loss, f_scale=f_scale, **specific)
        if reject_outliers:
            res = refit_without_outliers(
                model,
                meas,
                res,
                lambda m: prepare(model, m, opts, **pkw),
                lambda p: solve_prepared(p, method, opts, loss=loss, f_scale=f_scale, **specific),
            )
    return res


def refit_without_outliers(model: RobotModel, meas: Measurements, res: CalibrationResult, prepare_fn, solve_fn):
    """Refit on ``meas`` without the poses flagged in ``res.extra['outliers']`` (same loss)."""
    flags = np.asarray(res.extra.get("outliers", np.zeros(meas.M, bool)), bool)
    if not flags.any() or flags.all():
        res.extra["rejected_poses"] = []
        return res
    new = solve_fn(prepare_fn(meas.subset(np.flatnonzero(~flags))))
    pose = meas.pose
    assert pose is not None  # Measurements fills pose labels
    new.extra["rejected_poses"] = [int(p) for p in pose[flags]]
    new.extra["outliers"] = flags  # flags over the full calibration set, from the first fit
    msg = f"refitted without {int(flags.sum())} outlier pose(s) {new.extra['rejected_poses']}"
    new.warnings.append(msg)
    new.message += " | " + msg
    return new

"""The result type shared by every solver (like scipy's ``OptimizeResult``).

A result holds values. What is computed later from the prepared data (rank,
condition numbers, standard errors) comes from the :class:`~casadical.analysis.FitAnalysis`
attached as :attr:`CalibrationResult.analysis`; this module imports nothing
from casadical at import time (:meth:`CalibrationResult.report` imports the
formatting module when called).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["CalibrationResult", "Status", "SIGN_CONVENTION"]

#: how residuals are signed, for every table and figure caption that shows them
SIGN_CONVENTION = "residuals dx, dy, dz = measured − predicted (mm)"

_UNSET: Any = object()  # no value assigned: the analysis computes it


class Status:
    """Status codes of :class:`CalibrationResult`."""

    CONVERGED_STEP = "converged: step tolerance"
    CONVERGED_COST = "converged: cost tolerance"
    CONVERGED_GRAD = "converged: gradient tolerance"
    CONVERGED = "converged"
    MAX_ITER = "not converged: iteration limit"
    DIVERGED = "diverged"
    NONFINITE = "diverged: non-finite values"
    FAILED = "failed"
    UNDERDETERMINED = "underdetermined"
    STALLED = "not converged: stalled"


@dataclass
class CalibrationResult:
    """Outcome of one calibration.

    Attributes
    ----------
    method : str
        Solver name (``standard``, ``two-step``, ``varpro``, ``ipopt``, ``scipy-lm``).
    success : bool
        True if a convergence test was met.
    status : str
        One of :class:`Status` (or a solver-specific string).
    message : str
        Human-readable explanation.
    eta : ndarray
        Final parameters, internal units (rad, mm), in the model's order.
    eta0 : ndarray
        Start parameters.
    names : list of str
    cost : float
        ½‖e‖² of the position residuals in mm² (the common objective of
        every method, so that costs compare across methods).
    iterations : int
    nfev, njev : int
        Residual and Jacobian evaluations.
    history : list of dict
        Per iteration: ``iteration``, ``cost``, ``step_norm`` (and solver extras).
    time_s : float
        Wall time of the solve (Functions already built).
    timings : dict
        Further timings: ``setup_s``, ``solve_s``, ``compile_s`` (kernel builds during the fit, not in
        ``time_s``).
    conditioning : dict
        Condition numbers at the solution, each in both conventions:
        ``cond_J``, ``cond_J_scaled``, ``cond_Jp``, ``cond_RB`` as σmax/σmin
        and ``cond_J_eig`` … as λmax/λmin of the normal matrix. Computed on
        first access by :attr:`analysis` (it costs more than a small calibration itself).
    fixed : list of str
        Parameters held at nominal (unidentifiable or tool orientation).
    n_free : int
        Parameters the solver identified.
    dof : int
        Degrees of freedom: position equations (3 per pose) minus ``n_free``.
    redundancy : float
        Equations per free parameter (3M / n_free).
    rank : int
        Numerical rank of the weighted stacked rows the fit used at the
        solution (orientation rows and the tool rotations included), with the
        definition and tolerance of ``casadical identifiability``
        (:func:`casadical.analysis.fit_rank`); computed on first access by :attr:`analysis`.
    warnings : list of str
    options : dict
    extra : dict
    analysis : FitAnalysis or None
        Computes :attr:`rank`, :attr:`conditioning` and :attr:`uncertainty` on
        first access (:class:`casadical.analysis.FitAnalysis`, attached by the
        solver front end); None: 0, ``{}`` and None. Assigning one of the three
        attributes overrides the analysis.
    units : list of str
        File unit of each parameter (``deg`` or ``mm``), in :attr:`names` order.
    fixed_user : list of str
        The part of :attr:`fixed` the caller asked for (the rest: unidentifiable).
    variant : str
        Method options as ``key=value,...`` (see :func:`casadical.solvers.parse_method_spec`).
    n_poses, n_residuals : int
        Poses and residual rows (3 per position) the fit used.
    uncertainty : UncertaintyResult or None
        First-order covariance of the parameters (internal units, all names,
        NaN for fixed ones); computed on first access by :attr:`analysis`, like
        :attr:`conditioning`. :attr:`std_errors`, :attr:`covariance` and
        :attr:`correlations` present it in file units.

    Notes
    -----
    :attr:`eta` and :meth:`parameter` are in internal units (rad, mm);
    :attr:`params` and :attr:`std_errors` are in file units (deg, mm) like
    every file casadical writes.
    """

    method: str
    success: bool
    status: str
    message: str
    eta: np.ndarray
    eta0: np.ndarray
    names: list[str]
    cost: float
    iterations: int = 0
    nfev: int = 0
    njev: int = 0
    history: list[dict] = field(default_factory=list)
    time_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    #: the fit's kernel compilation (casadical.compile.CompileTimer) until the pipeline reads it; then None
    compile_timer: Any = field(default=None, repr=False, compare=False)
    fixed: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    n_free: int = 0
    dof: int = 0
    redundancy: float = float("nan")
    options: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    units: list[str] = field(default_factory=list)
    fixed_user: list[str] = field(default_factory=list)
    variant: str = ""
    n_poses: int = 0
    n_residuals: int = 0
    analysis: Any = field(default=None, repr=False, compare=False)

    _cond: dict | None = field(default=None, repr=False, init=False)
    _unc: Any = field(default=_UNSET, repr=False, init=False)
    _rank: int | None = field(default=None, repr=False, init=False)

    @property
    def rank(self) -> int:
        if self._rank is None:
            return int(self.analysis.rank) if self.analysis is not None else 0
        return self._rank

    @rank.setter
    def rank(self, value: int) -> None:
        self._rank = int(value)

    @property
    def conditioning(self) -> dict[str, float]:
        if self._cond is None:
            return self.analysis.conditioning if self.analysis is not None else {}
        return self._cond

    @conditioning.setter
    def conditioning(self, value: dict[str, float]) -> None:
        self._cond = dict(value)

    @property
    def label(self) -> str:
        """``method`` or ``method:variant``, as in every output."""
        return f"{self.method}:{self.variant}" if self.variant else self.method

    @property
    def x(self) -> np.ndarray:
        """Alias of :attr:`eta` (scipy convention)."""
        return self.eta

    def parameter(self, name: str) -> float:
        """One parameter's value in internal units: **radians** for rotations, mm for translations.

        Files show degrees; use :attr:`params` for file units.
        """
        return float(self.eta[self.names.index(name)])

    def _scale(self) -> np.ndarray:
        """Factor internal → file units per parameter (180/π for rotations, 1 for translations)."""
        return np.array(
            [180.0 / np.pi if u == "deg" else 1.0 for u in self.units]
            if len(self.units) == len(self.names)
            else np.ones(len(self.names))
        )

    @property
    def params(self) -> dict[str, float]:
        """Parameter name → estimate in file units (deg for rotations, mm for translations)."""
        return dict(zip(self.names, map(float, self.eta * self._scale())))

    @property
    def uncertainty(self):
        """:class:`~casadical.uncertainty.UncertaintyResult` at the solution (None if not computable)."""
        if self._unc is _UNSET:
            return self.analysis.uncertainty if self.analysis is not None else None
        return self._unc

    @uncertainty.setter
    def uncertainty(self, value) -> None:
        self._unc = value

    @property
    def std_errors(self) -> dict[str, float]:
        """Parameter name → standard error in file units (deg, mm); NaN for fixed parameters."""
        u = self.uncertainty
        se = np.full(len(self.names), np.nan) if u is None else np.asarray(u.std_error, float) * self._scale()
        return dict(zip(self.names, map(float, se)))

    @property
    def covariance(self):
        """Covariance of the parameters in file units (deg², deg·mm, mm²) as a DataFrame over :attr:`names`."""
        import pandas as pd

        u = self.uncertainty
        d = self._scale()
        C = np.full((len(d), len(d)), np.nan) if u is None else np.asarray(u.covariance, float) * np.outer(d, d)
        return pd.DataFrame(C, index=self.names, columns=self.names)

    @property
    def correlations(self):
        """Correlation coefficients (dimensionless) as a DataFrame over :attr:`names`; NaN for fixed ones."""
        import pandas as pd

        u = self.uncertainty
        n = len(self.names)
        R = np.full((n, n), np.nan) if u is None else np.asarray(u.correlation, float)
        return pd.DataFrame(R, index=self.names, columns=self.names)

    def report(self, **kw) -> str:
        """lmfit-style fit report (text); see :func:`casadical.report.fit_report`."""
        from .report import fit_report

        return fit_report(self, **kw)

    def __str__(self) -> str:
        return self.report()

    def _repr_markdown_(self) -> str:
        from .report import fit_report_markdown

        return fit_report_markdown(self)

    def __repr__(self) -> str:
        return (
            f"CalibrationResult(method={self.method!r}, success={self.success}, status={self.status!r}, "
            f"iterations={self.iterations}, cost={self.cost:.6g}, time_s={self.time_s:.3g})"
        )

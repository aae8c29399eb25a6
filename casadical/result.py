"""The result type shared by every solver (like scipy's ``OptimizeResult``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

__all__ = ["CalibrationResult", "Status"]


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
        Further timings (e.g. ``setup_s``).
    conditioning : dict
        Condition numbers at the solution, each in both conventions:
        ``cond_J``, ``cond_J_scaled``, ``cond_Jp``, ``cond_RB`` as σmax/σmin
        and ``cond_J_eig`` … as λmax/λmin of the normal matrix. Computed on
        first access (it costs more than a small calibration itself).
    fixed : list of str
        Parameters held at nominal (unidentifiable or tool orientation).
    warnings : list of str
    options : dict
    extra : dict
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
    conditioning_fn: Callable[[], dict] | None = field(default=None, repr=False)
    fixed: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    _cond: dict | None = field(default=None, repr=False, init=False)

    @property
    def conditioning(self) -> dict[str, float]:
        if self._cond is None:
            self._cond = dict(self.conditioning_fn()) if self.conditioning_fn is not None else {}
            self.conditioning_fn = None
        return self._cond

    @conditioning.setter
    def conditioning(self, value: dict[str, float]) -> None:
        self._cond = dict(value)
        self.conditioning_fn = None

    @property
    def x(self) -> np.ndarray:
        """Alias of :attr:`eta` (scipy convention)."""
        return self.eta

    def parameter(self, name: str) -> float:
        return float(self.eta[self.names.index(name)])

    def __repr__(self) -> str:
        return (f"CalibrationResult(method={self.method!r}, success={self.success}, status={self.status!r}, "
                f"iterations={self.iterations}, cost={self.cost:.6g}, time_s={self.time_s:.3g})")

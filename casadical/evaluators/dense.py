"""The dense evaluator: the stacked rows as matrices (R_B by QR, the projected Jacobian, SVD steps).

Memory O(M); serves every row type (orientation rows, per-axis σ) since it
only sees the stacked residual ρ(r) and its Jacobian, which the caller
supplies (:func:`casadical.solvers.rows.separable` and the Kaufman or
Golub–Pereyra Jacobian of :mod:`casadical.solvers.varpro`). Steps are solved
from the Jacobian itself (SVD, least squares), never from normal equations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from .linalg import min_norm_lstsq, optimality

__all__ = ["DenseEvaluator", "DensePoint"]


class DensePoint:
    """ρ(r), t(r) and, computed on first use, J = ∂ρ/∂r (see :class:`casadical.evaluators.Point`)."""

    __slots__ = ("_J", "_counted", "_ev", "_gn", "cost", "r", "rho", "sp", "t")

    def __init__(self, ev: DenseEvaluator, r: np.ndarray, sp: dict):
        self.r, self.sp, self._ev = r, sp, ev
        self.rho, self.t = sp["rho"], sp["t"]
        self.cost = 0.5 * float(self.rho @ self.rho)
        self._J: np.ndarray | None = None
        self._counted = False
        self._gn: tuple[np.ndarray, float, dict] | None = None

    def jac(self, count: bool = True) -> np.ndarray:
        """J at r; ``count``: a Jacobian evaluation of the solve (not a look at the optimality)."""
        if self._J is None:
            self._J = self._ev.jacobian(self.r, self.sp)
        if count and not self._counted:
            self._ev.njev += 1
            self._counted = True
        return self._J

    def gauss_newton(self, count: bool = True) -> tuple[np.ndarray, float, dict]:
        """Two-step's minimum-norm step J_p Δr = ρ (J_p = −J) and the optimality at r."""
        if self._gn is None:
            Jp = -self.jac(count)  # exact negation: the pseudo-Jacobian itself
            dr, rank = min_norm_lstsq(Jp, self.rho)
            opt = optimality(Jp, self.rho, Jp @ dr)  # at r, before the step
            self._gn = (dr, opt, {"rank_Jp": rank, "optimality": opt})
        elif count:
            self.jac(True)
        return self._gn

    def optimality(self) -> float:
        return optimality(self.jac(), self.rho)  # LM steps are damped: the optimality needs its own factorisation

    def damped(self, lam: float | None, dvec: np.ndarray) -> np.ndarray:
        J, rho = self.jac(), self.rho
        if lam is None:
            return np.linalg.lstsq(J, -rho, rcond=1e-12)[0]
        A = np.vstack([J, np.sqrt(lam) * np.diag(np.sqrt(dvec))])
        b = np.concatenate([-rho, np.zeros(J.shape[1])])
        return np.linalg.lstsq(A, b, rcond=None)[0]

    def predicted(self, dr: np.ndarray) -> float:
        return 0.5 * float(np.sum((self.jac() @ dr + self.rho) ** 2))

    def col_sq(self) -> np.ndarray:
        J = self.jac()
        return np.sum(J * J, axis=0)

    def normal(self) -> np.ndarray:
        J = self.jac()
        return J.T @ J


class DenseEvaluator:
    """The projected problem from the stacked rows.

    Parameters
    ----------
    pieces : callable
        ``pieces(r)`` → dict with at least ``rho`` (the stacked projected residual) and ``t`` (t(r)).
    jacobian : callable
        ``jacobian(r, pieces)`` → J = ∂ρ/∂r (Kaufman's −J_p, or Golub–Pereyra's).
    """

    kind = "dense"
    normal_step = False
    errors: tuple = ()
    row_tag: ClassVar[dict] = {}
    opt_label = "‖P_J ρ‖/‖ρ‖ = "
    fused = False

    def __init__(self, pieces: Callable[[Any], dict], jacobian: Callable[[Any, dict], np.ndarray]):
        self.pieces, self.jacobian = pieces, jacobian
        self.nfev = self.njev = 0
        self.n_rows = 0

    def evaluate(self, r):
        """r → (JᵀJ, −Jᵀρ, ½‖ρ‖², t(r), None)."""
        p = self.point(r)
        J = p.jac()
        return J.T @ J, -(J.T @ p.rho), p.cost, p.t, None

    def start(self, r, jacobian: bool = False) -> DensePoint:
        """The first point, counted as one residual and one Jacobian evaluation (J now if ``jacobian``)."""
        p = DensePoint(self, r, self.pieces(r))
        self.nfev, self.njev, self.n_rows = 1, 1, int(p.rho.size)
        if jacobian:
            p.jac(False)
            p._counted = True
        return p

    def point(self, r) -> DensePoint | None:
        self.nfev += 1
        if not np.isfinite(r).all():
            return None
        return DensePoint(self, r, self.pieces(r))

    def finish(self, r, eta_free) -> None:
        pass

    def close(self) -> None:
        pass

"""Evaluators: the projected problem (two-step, variable projection) at a point r, behind one interface.

Two implementations serve the solver loops of :mod:`casadical.solvers.two_step`
and :mod:`casadical.solvers.varpro`:

* :class:`.dense.DenseEvaluator` stacks the rows (R_B by QR, J_p or the
  Golub–Pereyra Jacobian as matrices): every row type the problem has, orientation
  rows and per-axis σ included; memory O(M).
* :class:`.gram.GramEvaluator` accumulates the small Gram matrices pose-chunk by
  pose-chunk in compiled kernels (memory independent of M); one weight per pose
  (σ, robust factors) is an argument of the kernels (:mod:`.weighted`).

Both give ``evaluate(r) → (JᵀJ, −Jᵀρ, ½‖ρ‖², t(r), Δr or None)`` and points
(:class:`Point`) whose steps each backend solves its own way (QR/SVD of the
stacked Jacobian, or the normal equations). This package imports nothing from
:mod:`casadical.solvers` (the solvers sit above it; the dense evaluator gets the
stacked rows as two callables).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import numpy as np

    from ..problem import Prepared

__all__ = ["Evaluator", "Point", "gram_supported", "make_evaluator"]


class Point(Protocol):
    """The linearised projected problem at one r: ρ(r), t(r) and what a step needs."""

    r: np.ndarray
    t: np.ndarray
    cost: float

    def gauss_newton(self, count: bool = True) -> tuple[np.ndarray, float, dict]:
        """(Δr of the Gauss–Newton step of two-step, the first-order optimality at r, history fields)."""

    def optimality(self) -> float:
        """‖P_J ρ‖/‖ρ‖ of variable projection's Jacobian."""

    def damped(self, lam: float | None, dvec: np.ndarray) -> np.ndarray:
        """The Levenberg–Marquardt step with damping λ·diag(dvec) (λ None: undamped)."""

    def predicted(self, dr: np.ndarray) -> float:
        """The Gauss–Newton model's cost at r + Δr."""

    def col_sq(self) -> np.ndarray:
        """diag(JᵀJ) (Marquardt's scaling)."""

    def normal(self) -> np.ndarray:
        """JᵀJ."""


class Evaluator(Protocol):
    """What the solver loops need from a backend."""

    # read-only members (properties): the backends set them as class or instance attributes, or compute them
    @property
    def kind(self) -> str: ...  # "dense" or "gram" (recorded in the results' options)
    @property
    def normal_step(self) -> bool: ...  # the step and optimality come with every point (the Gram normal equations)
    @property
    def errors(self) -> tuple: ...  # exceptions that end a solve as failed (a G_RR not positive definite)
    @property
    def row_tag(self) -> dict: ...  # fields added to every two-step history row
    @property
    def opt_label(self) -> str: ...  # how the optimality test's message names the measure
    @property
    def n_rows(self) -> int: ...  # residual rows (degrees of freedom + parameters)
    @property
    def fused(self) -> bool: ...  # one compiled call per evaluation (the Gram backend up to 64 poses)
    @property
    def nfev(self) -> int: ...
    @property
    def njev(self) -> int: ...

    def evaluate(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray | None]:
        """r → (JᵀJ, −Jᵀρ, ½‖ρ‖², t(r), Δr or None)."""

    def start(self, r: np.ndarray, jacobian: bool = False) -> Point:
        """The first point (counted as one residual and one Jacobian evaluation)."""

    def point(self, r: np.ndarray) -> Point | None:
        """A trial point; None if r is not finite."""

    def finish(self, r: np.ndarray, eta_free: np.ndarray) -> None:
        """Keep what the analysis at the solution can reuse."""

    def close(self) -> None:
        """Release workers."""


def gram_supported(prep: Prepared) -> bool:
    """True if the Gram kernels can evaluate the problem's rows (position rows, one weight per pose)."""
    from .weighted import pose_weights

    if getattr(prep, "setups", None):  # the kernels know the tool point's rows only
        return False
    rows = getattr(prep, "rows", None)
    if rows is None or not (rows.sp is not None or rows.robust is not None or rows.joint):
        return True
    return pose_weights(prep) is not None


def make_evaluator(
    prep: Prepared,
    backend: str = "auto",
    chunk: int = 4096,
    workers: int | None = None,
    golub_pereyra: bool = False,
    pieces: Callable[[Any], dict] | None = None,
    jacobian: Callable[[Any, dict], Any] | None = None,
) -> Evaluator:
    """The evaluator of a prepared problem.

    Parameters
    ----------
    backend : {'auto', 'dense', 'gram'}
        ``auto``: ``gram`` if :func:`gram_supported`, else ``dense``.
    chunk, workers
        Poses per kernel call and worker processes of the Gram backend.
    golub_pereyra : bool
        The exact variable-projection Jacobian (else Kaufman's, = −J_p).
    pieces, jacobian
        The dense backend's stacked rows: ``pieces(r)`` → the separable pieces
        (``rho``, ``t``, ...: :func:`casadical.solvers.rows.separable`) and
        ``jacobian(r, pieces)`` → ∂ρ/∂r. Required for ``dense``.
    """
    if backend not in ("auto", "dense", "gram"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'gram', got {backend!r}")
    if backend == "gram" or (backend == "auto" and gram_supported(prep)):
        from .gram import GramEvaluator
        from .weighted import pose_weights

        return GramEvaluator(prep, chunk, workers, golub_pereyra, weights=pose_weights(prep))
    if pieces is None or jacobian is None:
        raise ValueError("the dense evaluator needs the stacked rows: pieces(r) and jacobian(r, pieces)")
    from .dense import DenseEvaluator

    return DenseEvaluator(pieces, jacobian)

"""The observation interface: one kind of measurement row and everything a solver needs of it.

An observation owns its data (measured values, σ, robust factors), its
residual and Jacobian with ONE sign convention, e = W (measured − predicted)
and J = ∂e/∂η, and its separable pieces: each row's prediction is
R(r)·t + c(r) with t the linear parameters (the model's translations), so
two-step and varpro can project t out. Rows that do not depend on t
(orientations, a prior on a rotation) give R = 0 and their weighted
residual and ∂/∂r directly.

Solvers never see "3 rows per pose": they use :func:`casadical.observations.stack`
functions over the list of observations, which gives stacked rows, their
``labels`` and ``pose`` index (−1 = a row of no pose).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

__all__ = ["Observation"]


class Observation:
    """Base class of an observation type (see the module docstring).

    Subclasses set :attr:`kind`, :attr:`row_labels` and :attr:`uses_translations`
    and implement :meth:`residual`, :meth:`jacobian` and :meth:`separable`
    (plus :meth:`drc` when ``uses_translations``).

    Attributes
    ----------
    kind : str
        Registry name (:data:`casadical.observations.OBSERVATIONS`).
    row_labels : tuple of str
        Labels of one pose's rows (e.g. ``("x", "y", "z")``).
    uses_translations : bool
        The rows have t-coefficients (R ≠ 0): they take part in the
        least-squares solve for t of the separable solvers.
    n_linear, n_nonlinear : int
        Parameters of the observation itself (an unknown fixed point is
        linear, a plane's normal nonlinear); 0 for positions and poses.
    """

    kind: ClassVar[str] = ""
    row_labels: ClassVar[tuple[str, ...]] = ()
    uses_translations: ClassVar[bool] = False
    n_linear: int = 0
    n_nonlinear: int = 0
    #: a setup's observation holds its own joint values (M, n) internal units and ignores the ``Q`` the
    #: stack passes (the main data's); None: the main data's rows
    Q: np.ndarray | None = None

    def __init__(self, M: int, robust: np.ndarray | None = None) -> None:
        self.M = int(M)
        self.robust = robust

    # -- row bookkeeping ---------------------------------------------------------
    @classmethod
    def rows_per_pose(cls) -> int:
        """Rows one pose contributes."""
        return len(cls.row_labels)

    @property
    def n_rows(self) -> int:
        """Number of residual rows."""
        return self.M * self.rows_per_pose()

    @property
    def labels(self) -> np.ndarray:
        """Label of each row (pose-major: the rows of pose 0, then of pose 1, ...)."""
        return np.tile(np.array(self.row_labels), self.M)

    @property
    def pose(self) -> np.ndarray:
        """Pose index of each row (−1 for a row that belongs to no pose)."""
        return np.repeat(np.arange(self.M), self.rows_per_pose())

    @property
    def weights(self) -> np.ndarray | None:
        """Row weights 1/σ (times √ of the robust weights), or None for unit weights."""
        return None if self.robust is None else np.repeat(self.robust, self.rows_per_pose())

    def parts(self) -> list[Observation]:
        """The simple observations this one consists of (itself; a full pose: position and orientation)."""
        return [self]

    # -- the model ---------------------------------------------------------------
    def residual(self, kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Weighted residual W (measured − predicted) (n_rows,)."""
        raise NotImplementedError

    def jacobian(self, kin, eta: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(e, ∂e/∂η): weighted residual and its Jacobian over the free model's parameters."""
        raise NotImplementedError

    def separable(self, kin, r: np.ndarray, Q: np.ndarray) -> dict[str, Any]:
        """Separable pieces at the rotations ``r``.

        With ``uses_translations``: ``R`` (n_rows × n_t) and ``c`` (n_rows,),
        unweighted, the measured ``y`` and the weights ``w`` (or None):
        residual W (y − R t − c). Otherwise ``rho`` (the weighted residual,
        independent of t) and ``D`` (∂(prediction)/∂r, weighted: −∂e/∂r).
        """
        raise NotImplementedError

    def drc(self, kin, r: np.ndarray, t: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Weighted ∂(R t + c)/∂r at (r, t) (rows with ``uses_translations`` only)."""
        raise NotImplementedError

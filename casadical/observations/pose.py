"""Full poses: the tool position rows and the orientation rows φ = log(R_predᵀ R_meas).

The orientation rows depend on the rotations r only (R = 0 in the separable
form), so a full-pose problem stays separable. A :class:`PoseObservation`
is the pair (positions, orientations); its rows are all position rows, then
all orientation rows.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import Observation
from .position import PositionObservation, axis_weights

__all__ = ["OrientationObservation", "PoseObservation"]


class OrientationObservation(Observation):
    """Measured tool rotations ``Rm`` (M, 3, 3) with σ per axis ``sigma`` (M, 3) rad (tool frame)."""

    kind = "orientation"
    row_labels = ("rx", "ry", "rz")
    uses_translations = False

    def __init__(self, Rm: np.ndarray, sigma: np.ndarray, robust: np.ndarray | None = None) -> None:
        super().__init__(len(Rm), robust)
        self.Rm = Rm
        self.sigma = sigma

    @property
    def weights(self) -> np.ndarray:
        w = axis_weights(self.sigma, self.robust)
        assert w is not None  # sigma is given: never None
        return w

    def residual(self, kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
        from ..rotations import so3_log

        R = kin.fk_batch(eta, Q)[:, :3, :3]
        return self.weights * so3_log(R, self.Rm).ravel()

    def jacobian(self, kin, eta: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi, Jphi = kin.rot_log_batch(eta, Q, self.Rm)
        w = self.weights
        return w * phi, w[:, None] * Jphi

    def separable(self, kin, r: np.ndarray, Q: np.ndarray) -> dict[str, Any]:
        phi, Jr = kin.rot_log_batch(r, Q, self.Rm, wrt="r")
        w = self.weights
        return {"rho": w * phi, "D": -(w[:, None] * Jr)}


class PoseObservation(Observation):
    """Measured tool poses: :class:`PositionObservation` rows then :class:`OrientationObservation` rows."""

    kind = "pose"
    row_labels = PositionObservation.row_labels + OrientationObservation.row_labels

    def __init__(
        self,
        P: np.ndarray,
        Rm: np.ndarray,
        sigma_pos: np.ndarray | None,
        sigma_rot: np.ndarray,
        robust: np.ndarray | None = None,
    ) -> None:
        super().__init__(len(P), robust)
        self.position = PositionObservation(P, sigma_pos, robust)
        self.orientation = OrientationObservation(Rm, sigma_rot, robust)

    def parts(self) -> list[Observation]:
        return [self.position, self.orientation]

    @property
    def labels(self) -> np.ndarray:
        return np.concatenate([p.labels for p in self.parts()])

    @property
    def pose(self) -> np.ndarray:
        return np.concatenate([p.pose for p in self.parts()])

    @property
    def weights(self) -> np.ndarray | None:
        wp = self.position.weights
        wp = np.ones(self.position.n_rows) if wp is None else wp
        return np.concatenate([wp, self.orientation.weights])

    def residual(self, kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return np.concatenate([p.residual(kin, eta, Q) for p in self.parts()])

    def jacobian(self, kin, eta: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (e1, J1), (e2, J2) = (p.jacobian(kin, eta, Q) for p in self.parts())
        return np.concatenate([e1, e2]), np.vstack([J1, J2])

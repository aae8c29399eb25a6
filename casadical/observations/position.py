"""Tool-point positions: three rows per pose, x, y, z in mm (the thesis's measurement)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import Observation

__all__ = ["PositionObservation", "axis_weights"]


def axis_weights(sigma: np.ndarray | None, robust: np.ndarray | None) -> np.ndarray | None:
    """Row weights 1/σ per axis (M, k) times the robust factors (M,), stacked pose-major; None: all 1."""
    if sigma is None and robust is None:
        return None
    if sigma is None:
        assert robust is not None  # one of the two is given (checked above)
        w = np.ones((robust.size, 3))
    else:
        w = 1.0 / sigma
    if robust is not None:
        w = w * robust[:, None]
    return w.ravel()


class PositionObservation(Observation):
    """Measured tool positions ``P`` (M, 3) mm with σ per axis ``sigma`` (M, 3) mm or None.

    Residual W (y − p(η)) with y = P stacked pose-major; the prediction is
    R_B(r) t + c_B(r) (eq. 4.3), linear in the translations t.
    """

    kind = "position"
    row_labels = ("x", "y", "z")
    uses_translations = True

    def __init__(self, P: np.ndarray, sigma: np.ndarray | None = None, robust: np.ndarray | None = None) -> None:
        super().__init__(len(P), robust)
        self.P = P
        self.y = P.reshape(-1)  # a view: one copy of the data
        self.sigma = sigma

    @property
    def weights(self) -> np.ndarray | None:
        return axis_weights(self.sigma, self.robust)

    def residual(self, kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
        e = self.y - kin.positions(eta, Q).ravel()
        w = self.weights
        return e if w is None else w * e

    def jacobian(self, kin, eta: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, J = kin.jacobian_batch(eta, Q)
        e, Je = self.y - p, -J
        w = self.weights
        return (e, Je) if w is None else (w * e, Je * w[:, None])

    def separable(self, kin, r: np.ndarray, Q: np.ndarray) -> dict[str, Any]:
        RB, cB = kin.rc_batch(r, Q)
        return {"R": RB, "c": cB, "y": self.y, "w": self.weights}

    def drc(self, kin, r: np.ndarray, t: np.ndarray, Q: np.ndarray) -> np.ndarray:
        D = kin.drc_batch(r, t, Q)
        w = self.weights
        return D if w is None else D * w[:, None]

"""Rotation errors: the SO(3) logarithm and the geodesic angle, accurate near zero.

The rotation residual of a pose is ``log(R_predᵀ R_meas)``, the rotation
vector (axis × angle, rad, in the predicted tool frame) that turns the
predicted tool frame into the measured one. With

    s = vee((A − Aᵀ)/2) = sin θ · axis,     c = (tr A − 1)/2 = cos θ,

the angle is θ = atan2(‖s‖, c) — accurate for every θ in [0, π), unlike
arccos(c), which loses half the significant digits near zero (a rotation of
1e-4° has c = 1 − 1.5e-12). The vector is θ/sin θ · s, with the series of
θ/sin θ for small ‖s‖ so that values and derivatives stay finite at θ = 0.
For slightly non-orthonormal measured matrices (printed to 6 decimals) the
same formulas give the rotation of their skew-symmetric part.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["so3_log", "so3_log_sx", "geodesic_angle"]

#: below this ‖s‖² the series 1 + n²/6 + 3n⁴/40 replaces θ/sin θ (error < 1e-20)
_SERIES_N2 = 1e-8


def _parts(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = 0.5 * np.stack([A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]], -1)
    c = 0.5 * (np.trace(A, axis1=-2, axis2=-1) - 1.0)
    return s, c


def geodesic_angle(R_pred: np.ndarray, R_meas: np.ndarray) -> np.ndarray:
    """Angle (rad) of ``R_predᵀ R_meas`` for stacks (..., 3, 3), by atan2."""
    A = np.einsum("...ji,...jk->...ik", np.asarray(R_pred, float), np.asarray(R_meas, float))
    s, c = _parts(A)
    return np.arctan2(np.linalg.norm(s, axis=-1), c)


def so3_log(R_pred: np.ndarray, R_meas: np.ndarray) -> np.ndarray:
    """Rotation vectors ``log(R_predᵀ R_meas)`` (..., 3) in rad."""
    A = np.einsum("...ji,...jk->...ik", np.asarray(R_pred, float), np.asarray(R_meas, float))
    s, c = _parts(A)
    n2 = np.sum(s * s, axis=-1)
    n = np.sqrt(n2)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(
            (n2 < _SERIES_N2) & (c > 0), 1.0 + n2 / 6.0 + 0.075 * n2 * n2, np.arctan2(n, c) / np.where(n > 0, n, 1.0)
        )
    return k[..., None] * s


def so3_log_sx(R_pred, R_meas):
    """``log(R_predᵀ R_meas)`` as a CasADi 3-vector (SX or MX), differentiable at θ = 0."""
    A = ca.mtimes(R_pred.T, R_meas)
    s = 0.5 * ca.vertcat(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])
    c = 0.5 * (A[0, 0] + A[1, 1] + A[2, 2] - 1.0)
    n2 = ca.sumsqr(s)
    n = ca.sqrt(n2)
    # if_else evaluates both branches; its derivative is guarded, so the 0/0 of the unused branch is harmless
    k = ca.if_else(ca.logic_and(n2 < _SERIES_N2, c > 0), 1.0 + n2 / 6.0 + 0.075 * n2 * n2, ca.atan2(n, c) / n)
    return k * s

"""The stacked rows of a prepared problem (duck-typed: ``prep.rows``, ``prep.P``, ``prep.kin`` …).

Helpers that every layer above needs — the solvers, the analysis, identifiability and design — on
the rows :mod:`.stack` builds from the observation objects: whether the problem has weighted or
orientation rows, the weighted residual and its Jacobian, a copy with other rows, and a Kinematics
look-alike that returns stacked position and orientation rows.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from . import stack as _stack
from .pose import PoseObservation
from .stack import Rows

if TYPE_CHECKING:  # pragma: no cover
    from ..data import Measurements
    from ..kinematics import Kinematics
    from ..model import RobotModel

__all__ = [
    "DEFAULT_ANALYSIS_SIGMA",
    "SIGMA_FLOOR",
    "rows_active",
    "residual_jacobian",
    "weighted_residual",
    "block_residuals",
    "with_rows",
    "StackedKinematics",
    "separable_pieces",
    "separable",
    "stacked_drc",
]

#: σ (mm, rad) used by identifiability/design to combine rows when none is given:
#: 1 mm ≙ 1 mrad, i.e. a 1 m lever arm
DEFAULT_ANALYSIS_SIGMA = (1.0, 1e-3)


def rows_active(prep) -> bool:
    """True if the problem has weights, robust weights or orientation rows."""
    if getattr(prep, "setups", None):
        return True
    rows = getattr(prep, "rows", None)
    return rows is not None and (rows.sp is not None or rows.robust is not None or rows.joint)


def residual_jacobian(prep, eta_free: np.ndarray, rows: Rows | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted stacked residual e (measured − prediction) and ∂e/∂η over the free parameters
    (:meth:`casadical.problem.Prepared.jacobian`; ``rows`` replaces ``prep.rows``)."""
    if rows is None:
        return prep.jacobian(eta_free)
    return _stack.stacked_jacobian(_stack.observations_for(prep.P, rows), prep.kin, eta_free, prep.Q)


def weighted_residual(prep, eta_free: np.ndarray) -> np.ndarray:
    """Weighted stacked residual without the Jacobian (:meth:`casadical.problem.Prepared.residual`)."""
    return prep.residual(eta_free)


def block_residuals(
    kin, model: RobotModel, eta: np.ndarray, meas: Measurements, with_rot: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """Unweighted per-pose residuals: positions (M, 3) mm and rotation vectors (M, 3) rad."""
    from ..rotations import so3_log

    Q = meas.q_internal(model)
    T = kin.fk_batch(eta, Q)
    ep = meas.p - T[:, :3, 3]
    er = so3_log(T[:, :3, :3], meas.R) if (with_rot and meas.R is not None) else None
    return ep, er


def with_rows(prep, rows: Rows, eta0_full: np.ndarray | None = None):
    """A shallow copy of ``prep`` with other rows (and optionally another start)."""
    kw: dict[str, Any] = {"rows": rows}
    if eta0_full is not None:
        kw["eta0_full"] = np.asarray(eta0_full, float).copy()
    return replace(prep, **kw)


class StackedKinematics:
    """A :class:`~casadical.kinematics.Kinematics` look-alike whose ``jacobian_batch``
    returns weighted position and orientation rows, interleaved per pose (6 rows).

    The orientation rows are the Jacobian of log(R(η)ᵀ R_m) at R_m = R(η), the
    tool-frame angular Jacobian; they need no measured rotations, so candidate
    sets work too. Everything else is delegated to the wrapped Kinematics.
    """

    def __init__(self, kin, sigma_pos_mm: float, sigma_rot_rad: float):
        self._kin = kin
        self.sigma = (float(sigma_pos_mm), float(sigma_rot_rad))
        self.rows_per_pose = PoseObservation.rows_per_pose()  # position and orientation rows, interleaved

    def __getattr__(self, name):
        return getattr(self._kin, name)

    def jacobian_batch(self, eta, Q) -> tuple[np.ndarray, np.ndarray]:
        p, J = self._kin.jacobian_batch(eta, Q)
        R = self._kin.fk_batch(eta, Q)[:, :3, :3]
        phi, Jr = self._kin.rot_log_batch(eta, Q, R)
        M, N = R.shape[0], J.shape[1]
        sp, sr = self.sigma
        Js = np.concatenate([J.reshape(M, -1, N) / sp, Jr.reshape(M, -1, N) / sr], axis=1)
        ps = np.concatenate([p.reshape(M, -1) / sp, phi.reshape(M, -1) / sr], axis=1)
        return ps.ravel(), Js.reshape(-1, N)

    def rc_batch(self, r, Q) -> tuple[np.ndarray, np.ndarray]:
        """Weighted R_B, c_B with the orientation rows (zero t-coefficients) below the position rows."""
        RB, cB = self._kin.rc_batch(r, Q)
        sp = self.sigma[0]
        return np.vstack([RB / sp, np.zeros_like(RB)]), np.concatenate([cB / sp, np.zeros_like(cB)])

    def drc_batch(self, r, t, Q) -> np.ndarray:
        """Weighted ∂(R_B t + c_B)/∂r with the orientation rows' ∂φ/∂r below (order of :meth:`rc_batch`)."""
        sp, sr = self.sigma
        D = self._kin.drc_batch(r, t, Q) / sp
        R = self._kin.fk_batch(self._kin.model.join(r, t), Q)[:, :3, :3]
        _, Jr = self._kin.rot_log_batch(r, Q, R, wrt="r")
        return np.vstack([D, -Jr / sr])


#: floors of estimated σ (exact data would otherwise give zero weights' inverses)
_SIGMA_FLOOR = (1e-9, 1e-12)


SIGMA_FLOOR = _SIGMA_FLOOR


# ---------------------------------------------------------------------------
# the separable pieces of the weighted stack


def separable_pieces(kin: Kinematics, model: RobotModel, r: np.ndarray, Q: np.ndarray, y: np.ndarray):
    """t(r) by least squares and the pieces of eq. 4.3–4.9.

    Returns dict with R_B, c_B, t, rho (= y − R_B t − c_B), QR factors of R_B.
    """
    import scipy.linalg as sla  # imported when used: ~0.2 s per CLI start otherwise

    RB, cB = kin.rc_batch(r, Q)
    rhs = y - cB
    Qf, Rf = np.linalg.qr(RB)
    t = sla.solve_triangular(Rf, Qf.T @ rhs)
    rho = rhs - RB @ t
    return {"RB": RB, "cB": cB, "t": t, "rho": rho, "Q": Qf, "R": Rf}


def separable(prep, r: np.ndarray) -> dict:
    """t(r) and the pieces of eq. 4.3–4.9 for the weighted stack of ``prep.observations``
    (:func:`casadical.observations.stack.stacked_separable`: keys ``RB``, ``cB``, ``t``, ``rho``,
    ``Q``, ``R``, ``wrho_pos`` and, with orientation rows, ``D_rot``)."""
    if not rows_active(prep):  # plain positions: the thesis's pieces, bit for bit
        sp = separable_pieces(prep.kin, prep.free_model, r, prep.Q, prep.y)
        sp["wrho_pos"] = sp["rho"]
        return sp
    return _stack.stacked_separable(prep.observations, prep.kin, r, prep.Q)


def stacked_drc(prep, r: np.ndarray, sp: dict) -> np.ndarray:
    """∂(A t + c)/∂r of the weighted stack at (r, sp['t']) (position rows then orientation rows)."""
    if not rows_active(prep):
        return prep.kin.drc_batch(r, sp["t"], prep.Q)
    return _stack.stacked_drc(prep.observations, prep.kin, r, sp, prep.Q)

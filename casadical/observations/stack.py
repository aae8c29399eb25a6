"""The measurement model of a prepared problem and the stacked rows of its observations.

:class:`Rows` is what ``prepare`` decides about the measurements (how
orientation data is used, σ, robust factors); :func:`observations_for`
turns it into observation objects, and the ``stacked_*`` functions give the
rows of all of them as one least-squares system: the rows of every
observation in list order (each observation's own order inside).

Separable form: the rows with t-coefficients are solved for t by one QR
of their weighted R; the rows without (orientations) join the projected
residual and J_p as they are (the orthonormal factor is padded with zero
rows for them). With one position observation this is exactly eq. 4.3–4.9.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Observation
from .pose import PoseObservation
from .position import PositionObservation, axis_weights

__all__ = [
    "ORIENTATION_MODES",
    "Rows",
    "decide_orientation",
    "build_rows",
    "observations_for",
    "flat",
    "stacked_residual",
    "stacked_jacobian",
    "stacked_separable",
    "stacked_drc",
    "stacked_labels",
    "stacked_pose",
    "stacked_weights",
]

ORIENTATION_MODES = ("joint", "separate", "none")


@dataclass
class Rows:
    """The measurement model of a prepared problem.

    Attributes
    ----------
    mode : {'joint', 'separate', 'none'}
        How orientation data is used.
    sp : ndarray (M, 3) or None
        σ of the position rows, mm (None: unit weights, residuals in mm).
    sr : ndarray (M, 3) or None
        σ of the orientation rows, rad (joint/separate with orientation data).
    Rm : ndarray (M, 3, 3) or None
        Measured rotations (joint/separate).
    sigma_given : bool
        σ came from the user (flags or CSV columns); else estimated or absent.
    sigma_note : str
        Where σ came from, for messages.
    robust : ndarray (M,) or None
        √ of the IRLS weights per pose.
    """

    mode: str = "none"
    sp: np.ndarray | None = None
    sr: np.ndarray | None = None
    Rm: np.ndarray | None = None
    sigma_given: bool = False
    sigma_note: str = ""
    robust: np.ndarray | None = None

    @property
    def joint(self) -> bool:
        return self.mode == "joint" and self.Rm is not None

    @property
    def needs_estimate(self) -> bool:
        """Joint rows without σ: the mm/rad ratio must be estimated before solving."""
        return self.joint and self.sr is None

    def pos_w(self) -> np.ndarray | None:
        """Effective position row weights or None for unit weights."""
        return axis_weights(self.sp, self.robust)

    def rot_w(self) -> np.ndarray | None:
        """Effective orientation row weights, joint mode."""
        return axis_weights(self.sr, self.robust)


def decide_orientation(model, meas, orientation: str | None) -> str:
    """The orientation mode: ``joint`` by default when the model's measurement line marks
    orientation as measured and the data has r11..r33, else ``none``."""
    if orientation is None:
        return "joint" if (model.has_orientation and meas.R is not None) else "none"
    o = str(orientation).lower()
    if o not in ORIENTATION_MODES:
        raise ValueError(f"orientation must be one of {ORIENTATION_MODES}, got {orientation!r}")
    if o != "none" and meas.R is None:
        raise ValueError(
            f"{meas.source}: --orientation {o} needs measured rotations (columns r11..r33); "
            "the file has none: use --orientation none"
        )
    return o


def _sigma(given_flag: float | None, per_row: np.ndarray | None, M: int, to_internal) -> tuple:
    if given_flag is not None:
        if not (np.isfinite(given_flag) and given_flag > 0):
            raise ValueError(f"a standard deviation must be finite and > 0, got {given_flag!r}")
        return to_internal(np.full((M, 3), float(given_flag))), "flag"
    if per_row is not None:
        return to_internal(np.asarray(per_row, float)), "columns"
    return None, None


def build_rows(meas, mode: str, sigma_pos_mm: float | None = None, sigma_rot_deg: float | None = None) -> Rows:
    """Rows for ``meas``: σ from the flags (they win) or the CSV columns, in internal units."""
    M = meas.M
    sp, src_p = _sigma(sigma_pos_mm, meas.sigma_pos, M, lambda a: a)
    sr, src_r = (None, None)
    Rm = None
    if mode != "none":
        sr, src_r = _sigma(sigma_rot_deg, meas.sigma_rot, M, np.radians)
        Rm = np.asarray(meas.R, float)
    if mode == "joint" and (sp is None) != (sr is None):
        raise ValueError(
            "joint position and orientation rows need both σ_pos and σ_rot (or neither, "
            "to estimate their ratio from the data): give --sigma-pos MM and --sigma-rot DEG "
            "or the columns sigma_pos_mm and sigma_rot_deg"
        )
    given = sp is not None and (mode == "none" or sr is not None)
    note = ""
    if src_p or src_r:
        note = f"σ from the {src_p or src_r} ({'per row' if (src_p or src_r) == 'columns' else 'all rows'})"
    return Rows(mode, sp, sr, Rm, given, note)


def observations_for(P: np.ndarray, rows: Rows | None) -> list[Observation]:
    """The observations a fit uses: full poses in joint mode (σ_rot known), else positions."""
    if rows is None:
        return [PositionObservation(P)]
    if rows.joint and rows.sr is not None:
        assert rows.Rm is not None  # rows.joint implies Rm
        return [PoseObservation(P, rows.Rm, rows.sp, rows.sr, rows.robust)]
    return [PositionObservation(P, rows.sp, rows.robust)]


def flat(observations: list[Observation]) -> list[Observation]:
    """The simple observations (composites such as a full pose split into their parts)."""
    return [p for o in observations for p in o.parts()]


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def stacked_residual(observations: list[Observation], kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Weighted residual of all rows (measured − predicted)."""
    return _cat([o.residual(kin, eta, Q) for o in flat(observations)])


def stacked_jacobian(
    observations: list[Observation], kin, eta: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(e, ∂e/∂η) of all rows."""
    eJ = [o.jacobian(kin, eta, Q) for o in flat(observations)]
    if len(eJ) == 1:
        return eJ[0]
    return np.concatenate([e for e, _ in eJ]), np.vstack([J for _, J in eJ])


def stacked_separable(observations: list[Observation], kin, r: np.ndarray, Q: np.ndarray) -> dict:
    """t(r) and the pieces of eq. 4.3–4.9 for the whole stack (rows with t first, in list order).

    Keys: ``RB``/``cB`` (unweighted, rows with t), ``t``, ``rho`` (whole
    stacked residual), ``Q`` (orthonormal factor of W R_B padded with zero
    rows for the rows without t), ``R``, ``wrho_pos`` (W ρ of the rows with
    t, for the Golub–Pereyra term) and, with rows without t, ``D_rot``
    (their block of ∂(A t + c)/∂r).
    """
    import scipy.linalg as sla  # imported when used: ~0.2 s per CLI start otherwise

    obs = flat(observations)
    lin = [o.separable(kin, r, Q) for o in obs if o.uses_translations]
    rest = [o.separable(kin, r, Q) for o in obs if not o.uses_translations]
    ws = [p["w"] for p in lin]
    if len(lin) == 1:
        RB, cB, y, w = lin[0]["R"], lin[0]["c"], lin[0]["y"], ws[0]
    else:
        n = [p["y"].size for p in lin]
        RB, cB, y = (
            np.vstack([p["R"] for p in lin]),
            np.concatenate([p["c"] for p in lin]),
            np.concatenate([p["y"] for p in lin]),
        )
        w = (
            None
            if all(x is None for x in ws)
            else np.concatenate([np.ones(k) if x is None else x for k, x in zip(n, ws)])
        )
    A = RB if w is None else RB * w[:, None]
    rhs = (y - cB) if w is None else w * (y - cB)
    Qf, Rf = np.linalg.qr(A)
    t = sla.solve_triangular(Rf, Qf.T @ rhs)
    rho = rhs - A @ t
    out = {"RB": RB, "cB": cB, "t": t, "rho": rho, "Q": Qf, "R": Rf, "wrho_pos": rho if w is None else w * rho}
    if rest:
        extra = _cat([p["rho"] for p in rest])
        out["rho"] = np.concatenate([rho, extra])
        out["Q"] = np.vstack([Qf, np.zeros((extra.size, Qf.shape[1]))])
        out["D_rot"] = rest[0]["D"] if len(rest) == 1 else np.vstack([p["D"] for p in rest])
    return out


def stacked_drc(observations: list[Observation], kin, r: np.ndarray, sp: dict, Q: np.ndarray) -> np.ndarray:
    """∂(A t + c)/∂r of the weighted stack at (r, sp['t']) in the row order of :func:`stacked_separable`."""
    D = [o.drc(kin, r, sp["t"], Q) for o in flat(observations) if o.uses_translations]
    if "D_rot" in sp:
        D.append(sp["D_rot"])
    return D[0] if len(D) == 1 else np.vstack(D)


def stacked_labels(observations: list[Observation]) -> np.ndarray:
    """Row labels of the stack (``x``, ``y``, ``z``, ``rx``, ...)."""
    return _cat([o.labels for o in flat(observations)])


def stacked_pose(observations: list[Observation]) -> np.ndarray:
    """Pose index of every row of the stack (−1: a row of no pose)."""
    return _cat([o.pose for o in flat(observations)])


def stacked_weights(observations: list[Observation]) -> np.ndarray | None:
    """Weights of every row of the stack, or None when all are 1."""
    obs = flat(observations)
    ws = [o.weights for o in obs]
    if all(w is None for w in ws):
        return None
    return _cat([np.ones(o.n_rows) if w is None else w for o, w in zip(obs, ws)])

"""Change of length unit for a model and its measurements.

The library works in millimetres, but nothing in the kinematics depends on
that choice: multiplying every length (translations of the model, prismatic
joint values, measured positions) by one factor gives an equivalent problem
whose solution is the old one with its translations multiplied by the same
factor. What *does* change is the relative size of the columns of the
standard method's Jacobian J (∂p/∂t is dimensionless, ∂p/∂r is a length),
hence cond(J) — the thesis's sec. 3.2.1.1 remark that converting the PUMA's
millimetres to inches "makes it converge" is a statement about that.
:func:`rescale_lengths` builds the rescaled problem so that this can be
tested (see :mod:`casadical.studies.reproduce`).

Rotations (degrees in files, radians inside) are never touched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import overload

import numpy as np

from .data import Measurements
from .model import RobotModel

__all__ = ["UNIT_FACTORS", "unit_factor", "rescale_lengths", "rescale_model", "rescale_measurements", "rescale_eta"]

#: multiply a length in mm by this factor to express it in the named unit
UNIT_FACTORS: dict[str, float] = {"mm": 1.0, "m": 1e-3, "inch": 1.0 / 25.4}


def unit_factor(unit: str) -> float:
    """Factor from millimetres to ``unit`` (``'mm'``, ``'m'`` or ``'inch'``).

    Raises
    ------
    KeyError
        For an unknown unit name (the message lists the known ones).
    """
    try:
        return UNIT_FACTORS[unit]
    except KeyError:
        raise KeyError(f"unknown length unit {unit!r}; known: {', '.join(UNIT_FACTORS)}") from None


def rescale_model(model: RobotModel, factor: float) -> RobotModel:
    """A copy of ``model`` with every translation value multiplied by ``factor``.

    Identified and known translations are rescaled; rotations and the
    (ignored) offsets of active joints are left alone.

    Parameters
    ----------
    model : RobotModel
    factor : float
        New length unit per old one (e.g. ``1/25.4`` for mm → inch). Must be
        finite and positive.

    Returns
    -------
    RobotModel
        Same structure and names; ``source`` notes the factor.

    Notes
    -----
    The library still calls the length unit "mm" (``Element.unit``, CSV
    column names); after rescaling those labels mean "the new unit".
    """
    factor = _check_factor(factor)
    new = [
        replace(e, value=float(e.value) * factor) if (e.kind == "T" and not e.is_active) else e for e in model.elements
    ]
    return RobotModel(model.flags, tuple(new), f"{model.source} (lengths ×{factor:.6g})")


def rescale_measurements(meas: Measurements, model: RobotModel, factor: float) -> Measurements:
    """A copy of ``meas`` with positions and prismatic joint values multiplied by ``factor``.

    Parameters
    ----------
    meas : Measurements
    model : RobotModel
        The model the data belongs to (tells which joints are prismatic).
    factor : float

    Returns
    -------
    Measurements
        Rotations ``R`` and revolute joint values unchanged.
    """
    factor = _check_factor(factor)
    meas.check_model(model)
    q = np.array(meas.q, dtype=float, copy=True)
    prism = np.array([e.kind == "T" for e in model.joints], dtype=bool)
    if prism.any():
        q[:, prism] *= factor
    p = None if meas.p is None else np.asarray(meas.p, float) * factor
    R = None if meas.R is None else np.array(meas.R, dtype=float, copy=True)
    pose = None if meas.pose is None else np.array(meas.pose, copy=True)
    return Measurements(q, p, R, pose, f"{meas.source} (lengths ×{factor:.6g})")


@overload
def rescale_lengths(model: RobotModel, meas: Measurements, factor: float) -> tuple[RobotModel, Measurements]: ...
@overload
def rescale_lengths(model: RobotModel, meas: None, factor: float) -> tuple[RobotModel, None]: ...
def rescale_lengths(
    model: RobotModel, meas: Measurements | None, factor: float
) -> tuple[RobotModel, Measurements | None]:
    """Express a model and its measurements in another length unit.

    Parameters
    ----------
    model : RobotModel
    meas : Measurements or None
    factor : float
        New unit per old unit: lengths are multiplied by it.

    Returns
    -------
    (RobotModel, Measurements or None)
        New objects; the inputs are not modified.

    Examples
    --------
    >>> from casadical.problems import puma560
    >>> p = puma560()
    >>> m_in, d_in = rescale_lengths(p.model, p.data, 1 / 25.4)   # mm → inch
    """
    m2 = rescale_model(model, factor)
    d2 = None if meas is None else rescale_measurements(meas, model, factor)
    return m2, d2


def rescale_eta(model: RobotModel, eta: Sequence[float], factor: float) -> np.ndarray:
    """Multiply the translational entries of an eta vector (internal units) by ``factor``.

    Parameters
    ----------
    model : RobotModel
        Gives the positions of the translations in eta.
    eta : array-like (N,)
    factor : float

    Returns
    -------
    ndarray (N,)
    """
    out = np.array(eta, dtype=float, copy=True).ravel()
    if out.size != model.n_params:
        raise ValueError(f"eta has {out.size} entries, the model has {model.n_params} parameters")
    out[model.trans_index] *= float(factor)
    return out


def _check_factor(factor: float) -> float:
    f = float(factor)
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"length factor must be finite and positive, got {factor!r}")
    return f

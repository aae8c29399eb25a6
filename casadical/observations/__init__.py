"""Observation types: each kind of measurement row as one object (see :mod:`.base`).

``OBSERVATIONS`` maps a kind to its class. Adding a type = one module with
an :class:`Observation` subclass plus one entry here (see
docs/explanation/architecture.md, "Adding an observation type").
"""

from __future__ import annotations

from .base import Observation
from .contacts import DistancePriorObservation, FixedPointObservation, FixedPointSetup, PlaneObservation, PlaneSetup
from .pose import OrientationObservation, PoseObservation
from .position import PositionObservation
from .priors import PriorSetup
from .setup import Setup
from .stack import (
    ORIENTATION_MODES,
    Rows,
    build_rows,
    decide_orientation,
    observations_for,
    stacked_drc,
    stacked_jacobian,
    stacked_labels,
    stacked_pose,
    stacked_residual,
    stacked_separable,
    stacked_weights,
)

__all__ = [
    "Observation",
    "PositionObservation",
    "PoseObservation",
    "OrientationObservation",
    "OBSERVATIONS",
    "SETUPS",
    "Rows",
    "ORIENTATION_MODES",
    "build_rows",
    "decide_orientation",
    "observations_for",
    "stacked_residual",
    "stacked_jacobian",
    "stacked_separable",
    "stacked_drc",
    "stacked_labels",
    "stacked_pose",
    "stacked_weights",
]

#: kind → observation class
OBSERVATIONS: dict[str, type[Observation]] = {
    PositionObservation.kind: PositionObservation,
    PoseObservation.kind: PoseObservation,
    OrientationObservation.kind: OrientationObservation,
    FixedPointObservation.kind: FixedPointObservation,
    DistancePriorObservation.kind: DistancePriorObservation,
    PlaneObservation.kind: PlaneObservation,
}

#: kind → measurement setup class (casadical.observations.setup.Setup)
SETUPS: dict[str, type[Setup]] = {
    PriorSetup.kind: PriorSetup,
    FixedPointSetup.kind: FixedPointSetup,
    PlaneSetup.kind: PlaneSetup,
}

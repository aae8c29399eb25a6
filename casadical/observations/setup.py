"""Measurement setups beyond one tool point per pose: several targets, sockets, planes, priors.

A :class:`Setup` is what :func:`casadical.problem.prepare` takes besides the
measurements: it may bring parameters of its own (a socket's unknown
location, a plane's normal and offset, a distance's direction) and gives the
observation objects of its rows. Its parameters are model elements of a
group ``setup.<kind>.<label>`` appended to the model
(:meth:`casadical.model.RobotModel.with_setup`): they are part of η, so every
solver identifies them like the robot's own (translations are linear,
projected out by two-step and varpro with the robot's; rotations/angles are
nonlinear), but they are off the kinematic chain
(:func:`casadical.kinematics.off_chain`: zero columns of the robot's rows).
Outputs that hold the robot (model files, URDF, DH) drop them
(:meth:`~casadical.model.RobotModel.chain_only`).

Adding a setup is one module with a :class:`Setup` subclass and its
:class:`~casadical.observations.base.Observation` types, plus one entry in
:data:`casadical.observations.SETUPS`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar

if TYPE_CHECKING:  # pragma: no cover
    from ..kinematics import Kinematics
    from ..model import Element, RobotModel
    from .base import Observation

__all__ = ["Setup", "KinematicsFor"]

#: ``kinematics(skip)`` → the (cached) Kinematics of the free model with the element groups ``skip``
#: off the chain (e.g. the other tool blocks of a model with several targets)
KinematicsFor = Callable[[frozenset[str]], "Kinematics"]


class Setup:
    """A part of the measurement model beyond the tool positions/poses of the measurements.

    Subclasses set :attr:`kind` and implement :meth:`observations`; a setup
    with parameters of its own also implements :meth:`elements`.
    """

    kind: ClassVar[str] = ""

    def elements(self, model: RobotModel) -> list[Element]:
        """The setup's own parameters as elements of groups ``setup.<kind>.<label>`` (file units: deg, mm),
        at their start values; appended to ``model`` by ``prepare``. Default: none."""
        return []

    def observations(self, free_model: RobotModel, kinematics: KinematicsFor) -> list[Observation]:
        """The observation objects of the setup's rows for the free model (the model with the setup's
        elements, fixed parameters known). Each holds its own joint values and ignores the ``Q``
        the stack passes (that is the main measurements')."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line for messages and the fit report."""
        return self.kind

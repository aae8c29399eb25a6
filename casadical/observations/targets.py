"""Several targets per pose: 2–3 SMRs of a laser tracker on the tool, a marker cluster, two tools.

Target k of the data (:attr:`casadical.measurements.Measurements.targets`) is the point of the
model's k-th tool block (``tool1``, ``tool2``, … of the model file v2): its rows are positions
predicted by the chain with that tool block only (the other tool blocks off the chain: the
foundation's ``kinematics(skip)``). The targets have no parameters of their own; each tool block's
translations are among the model's, so two-step and varpro project every tool point out with the
robot's translations, and the flange orientation becomes observable from points alone.

The fit's main observation is target 1 (``prepare`` builds ``prep.kin`` with the tool blocks after the
first off the chain); :class:`Targets` brings the rows of the others. :func:`split_targets` does the
split for ``calibrate`` (:mod:`casadical.pipeline`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..measurements import DataError, Measurements
from .position import PositionObservation
from .setup import Setup

__all__ = ["Targets", "TargetPositions", "TargetsKinematics", "split_targets", "target_tool_groups"]


class TargetPositions(PositionObservation):
    """Positions of one target at its own poses (joint values ``Q`` internal units), by its own kinematics.

    The ``kin`` and ``Q`` the stack passes (the main data's: target 1) are ignored.
    """

    kind = "target-position"

    def __init__(self, P: np.ndarray, Q: np.ndarray, kin, label: Any, sigma: np.ndarray | None = None) -> None:
        super().__init__(np.ascontiguousarray(P, dtype=float), sigma)
        self.Q, self.kin, self.target = Q, kin, label
        self._Q = Q  # the same array, typed: Observation.Q may be None for the main rows

    def residual(self, kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return super().residual(self.kin, eta, self._Q)

    def jacobian(self, kin, eta: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return super().jacobian(self.kin, eta, self._Q)

    def separable(self, kin, r: np.ndarray, Q: np.ndarray) -> dict[str, Any]:
        return super().separable(self.kin, r, self._Q)

    def drc(self, kin, r: np.ndarray, t: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return super().drc(self.kin, r, t, self._Q)


def _sigma(meas: Measurements, sigma_pos: float | None) -> np.ndarray | None:
    """σ (M, 3) mm of a target's rows as the main rows get it: the flag wins over the sigma columns."""
    if sigma_pos is not None:
        return np.full((meas.M, 3), float(sigma_pos))
    return None if meas.sigma_pos is None else np.asarray(meas.sigma_pos, float)


class Targets(Setup):
    """The rows of targets ``first..K`` of measurements with several targets per pose.

    Parameters
    ----------
    meas : Measurements
        With :attr:`~casadical.measurements.Measurements.targets` (M, K, 3).
    model : RobotModel
        The model (K tool blocks): converts the joint values to internal units.
    first : int
        The first target (0-based) of this setup; 1 when target 1 is the fit's main observation.
    sigma_pos : float, optional
        σ of x, y, z in mm (``--sigma-pos``; else the data's sigma columns, else unit weights).
    """

    kind = "targets"

    def __init__(self, meas: Measurements, model, first: int = 1, sigma_pos: float | None = None) -> None:
        self.labels = list(meas.target_labels or range(1, meas.n_targets + 1))
        self.first = int(first)
        self.parts: list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]] = []
        for k in range(self.first, meas.n_targets):
            mk = meas.target(k)
            assert mk.p is not None  # one target's points
            self.parts.append((k, mk.p, mk.q_internal(model), _sigma(mk, sigma_pos)))
        self.source = meas.source

    def observations(self, free_model, kinematics) -> list:
        tools = target_tool_groups(free_model)
        out = []
        for k, P, Q, sig in self.parts:
            skip = frozenset(g for g in tools if g != tools[k])
            out.append(TargetPositions(P, Q, kinematics(skip), self.labels[k], sig))
        return out

    def describe(self) -> str:
        shown = ", ".join(str(self.labels[k]) for k, *_ in self.parts)
        return f"targets {shown} of {self.source} (one tool block each)"


def target_tool_groups(model) -> list[str]:
    """The tool blocks that measure the targets, in target order (``['tool']`` for one)."""
    return model.tool_groups or [""]


def split_targets(
    model, meas: Measurements, sigma_pos: float | None = None, data_path: str | None = None
) -> tuple[Measurements, list[Setup]]:
    """(main measurements = target 1, [the :class:`Targets` setup of the others]) for data with several targets.

    One target and one tool block: ``(meas, [])``. The counts must agree: a
    :class:`~casadical.measurements.DataError` names the files and the fix otherwise.
    """
    n_tools = max(1, len(model.tool_groups))
    K = meas.n_targets
    if K == 1 and n_tools == 1:
        return meas, []
    src = data_path or meas.source
    if K != n_tools:
        tools = ", ".join(model.tool_groups)
        raise DataError(
            f"{src}: the data has {K} target{'s' if K > 1 else ''} per pose but the model {model.source} has "
            f"{n_tools} tool block{'s' if n_tools > 1 else ''} ({tools or 'tool'}): one tool block per target. "
            + (
                f"Give the model {K} tool blocks (import-urdf/import-dh with --tool X,Y,Z once per target, "
                f"or 'block tool1' .. 'block tool{K}' in the model file)"
                if K > n_tools
                else f"Give the data x1,y1,z1 .. x{n_tools},y{n_tools},z{n_tools} columns (or long rows "
                "'pose, target, x, y, z'), or keep one tool block per measured target"
            )
        )
    main = meas.target(0)
    return main, [Targets(meas, model, 1, sigma_pos)]


class TargetsKinematics:
    """A :class:`~casadical.kinematics.Kinematics` look-alike with the position rows of every tool block:
    3 rows per target, the targets of a pose together (``rows_per_pose`` = 3K).

    For ``identifiability`` and ``design`` of a model with one tool block per target: every target at
    every pose (a candidate set). Everything else is delegated to target 1's Kinematics.
    """

    def __init__(self, model) -> None:
        from ..kinematics import Kinematics

        tools = model.tool_groups
        self._kins = [Kinematics(model, frozenset(t for t in tools if t != g)) for g in tools]
        self.rows_per_pose = 3 * len(tools)

    def __getattr__(self, name):
        return getattr(self._kins[0], name)

    def _stack(self, blocks: list[np.ndarray], M: int) -> np.ndarray:
        """Per-target row blocks (3M, …) → the rows of each pose's targets together (3KM, …)."""
        tail = blocks[0].shape[1:]
        return np.concatenate([b.reshape(M, 3, *tail) for b in blocks], axis=1).reshape(-1, *tail)

    def jacobian_batch(self, eta, Q) -> tuple[np.ndarray, np.ndarray]:
        parts = [k.jacobian_batch(eta, Q) for k in self._kins]
        M = np.atleast_2d(Q).shape[0]
        return self._stack([np.ravel(p) for p, _ in parts], M), self._stack([J for _, J in parts], M)

    def rc_batch(self, r, Q) -> tuple[np.ndarray, np.ndarray]:
        parts = [k.rc_batch(r, Q) for k in self._kins]
        M = np.atleast_2d(Q).shape[0]
        return self._stack([R for R, _ in parts], M), self._stack([np.ravel(c) for _, c in parts], M)

    def drc_batch(self, r, t, Q) -> np.ndarray:
        return self._stack([k.drc_batch(r, t, Q) for k in self._kins], np.atleast_2d(Q).shape[0])

"""Measurements and their schema: the pieces the CSV reader (:mod:`casadical.data`) and the fast
reader (:mod:`casadical.tabular`) share, below both so that neither imports the other.

Schema: a header row; ``q1..qn`` joint values (degrees for revolute joints,
mm for prismatic ones) in the order of the model's active elements, or
columns named by the model's joint names (:func:`joint_names`: the URDF
names ``import-urdf`` records); ``x, y, z``
measured tool position in mm; optionally ``r11..r33``, the row-major rotation
of the measured tool frame; optionally measurement standard deviations per row,
``sigma_pos_mm`` (all three axes) or ``sigma_x_mm, sigma_y_mm, sigma_z_mm``, and
``sigma_rot_deg`` or ``sigma_rx_deg, sigma_ry_deg, sigma_rz_deg`` (per axis of the
rotation residual log(R_predᵀR_meas), tool frame). Other columns (e.g. ``pose``)
are ignored.

Several targets per pose (several SMRs, a marker cluster; docs/setups/targets.md): wide columns
``x1,y1,z1,x2,y2,z2,…`` (``x,y,z`` is target 1; a target missing in a pose is three empty cells),
or long rows ``pose, target, x, y, z`` with the joint values on every row of a pose.
:attr:`Measurements.targets` holds them as an (M, K, 3) array, NaN where a target is missing;
target k is measured by the model's k-th tool block (``tool1``, ``tool2``, …).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .model import RobotModel

__all__ = [
    "Measurements",
    "DataError",
    "joint_names",
    "joint_columns",
    "rotation_deviation",
    "MAX_ABS_VALUE",
    "ORTHO_WARN",
    "ORTHO_REJECT",
    "target_columns",
]

#: largest plausible |value| of a cell (degrees, mm): 1000 km; beyond is a typo or a unit mix-up
MAX_ABS_VALUE = 1e9
#: max |RᵀR − I| above which a measured rotation loads with a warning
ORTHO_WARN = 1e-4
#: max |RᵀR − I| above which a measured rotation is rejected
ORTHO_REJECT = 0.05

_ROT_COLS = [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]
#: columns that are never joint names (a URDF joint called ``x`` cannot be a joint column)
_RESERVED = {
    "pose",
    "target",
    "x",
    "y",
    "z",
    *_ROT_COLS,
    "sigma_pos_mm",
    "sigma_x_mm",
    "sigma_y_mm",
    "sigma_z_mm",
    "sigma_rot_deg",
    "sigma_rx_deg",
    "sigma_ry_deg",
    "sigma_rz_deg",
}
#: per-row standard deviations: (one column for all axes, per-axis columns)
_SIGMA_COLS = {
    "pos": ("sigma_pos_mm", ["sigma_x_mm", "sigma_y_mm", "sigma_z_mm"]),
    "rot": ("sigma_rot_deg", ["sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg"]),
}


class DataError(ValueError):
    """A measurement file is malformed; the message names file, row and column."""


@dataclass
class Measurements:
    """Joint values and measured tool poses.

    Attributes
    ----------
    q : ndarray (M, n)
        Joint values in file units (deg for revolute, mm for prismatic).
    p : ndarray (M, 3) or None
        Measured tool positions in mm (None for a candidate set without them).
    R : ndarray (M, 3, 3) or None
        Measured tool rotations, if the file has ``r11..r33``.
    pose : ndarray (M,)
        Pose labels (the ``pose`` column, else 1..M).
    source : str
    sigma_pos : ndarray (M, 3) or None
        Standard deviations of x, y, z in mm (columns ``sigma_*_mm``), if given.
    sigma_rot : ndarray (M, 3) or None
        Standard deviations of the rotation residual's axes in degrees
        (columns ``sigma_*_deg``), if given.
    targets : ndarray (M, K, 3) or None
        Several targets per pose (K ≥ 2), mm, NaN where a target was not measured in a pose;
        then ``p`` is None (each target is its own point: :meth:`target`). None: one target, ``p``.
    target_labels : list or None
        The targets' labels (``1, 2, …`` of the wide columns, the ``target`` cells of the long form).
    """

    q: np.ndarray
    p: np.ndarray | None
    R: np.ndarray | None = None
    pose: np.ndarray | None = None
    source: str = "<data>"
    sigma_pos: np.ndarray | None = None
    sigma_rot: np.ndarray | None = None
    targets: np.ndarray | None = None
    target_labels: list | None = None

    def __post_init__(self) -> None:
        self.q = _finite_array(self.q, "q", self.source)
        if self.q.ndim == 1:
            self.q = self.q[None, :]
        if self.q.ndim != 2:
            raise ValueError(f"{self.source}: q must be a (M, n) array of joint values, got shape {self.q.shape}")
        if self.p is not None:
            p = _finite_array(self.p, "p", self.source)
            M = self.q.shape[0]
            if p.shape != (M, 3):
                hint = " (pass p.T: positions are one row per pose)" if p.shape == (3, M) else ""
                raise ValueError(
                    f"{self.source}: p must have shape (M, 3) = ({M}, 3) to match q {self.q.shape}, got {p.shape}{hint}"
                )
            self.p = p
        if self.pose is None:
            self.pose = np.arange(1, len(self.q) + 1)
        if self.targets is not None:
            self._check_targets()

    def _check_targets(self) -> None:
        """``targets`` (M, K, 3) with NaN only for whole missing targets; one target becomes ``p``."""
        t = np.asarray(self.targets, dtype=float)
        if t.ndim != 3 or t.shape[0] != self.M or t.shape[2] != 3:
            raise ValueError(f"{self.source}: targets must have shape (M, K, 3) with M = {self.M}, got {t.shape}")
        if np.isinf(t).any():
            raise ValueError(f"{self.source}: targets hold inf: remove the pose or fix the value")
        miss = np.isnan(t)
        if (miss.any(axis=2) != miss.all(axis=2)).any():
            raise ValueError(f"{self.source}: a target has some coordinates NaN: give all of x, y, z or none")
        if miss.all(axis=(1, 2)).any():
            m = int(np.argmax(miss.all(axis=(1, 2))))
            assert self.pose is not None  # filled before
            raise ValueError(f"{self.source}: pose {self.pose[m]} has no measured target: remove it")
        labels = list(self.target_labels) if self.target_labels is not None else list(range(1, t.shape[1] + 1))
        if len(labels) != t.shape[1]:
            raise ValueError(f"{self.source}: {len(labels)} target labels for {t.shape[1]} targets")
        if t.shape[1] == 1 and not miss.any():  # one target: the one-point path
            self.p, self.targets, self.target_labels = t[:, 0].copy(), None, None
            return
        if self.p is not None:
            raise ValueError(f"{self.source}: give either p (one target) or targets (several), not both")
        self.targets, self.target_labels = t, labels

    @property
    def n_targets(self) -> int:
        """Targets per pose (1 without :attr:`targets`)."""
        return 1 if self.targets is None else self.targets.shape[1]

    def target(self, k: int) -> Measurements:
        """The poses where target ``k`` (0-based) was measured, with its points as ``p`` (one target)."""
        if self.targets is None:
            if k != 0:
                raise IndexError(f"{self.source}: one target per pose, no target {k + 1}")
            return self
        idx = np.flatnonzero(np.isfinite(self.targets[:, k, 0]))
        assert self.pose is not None  # filled by __post_init__
        return Measurements(
            self.q[idx],
            self.targets[idx, k],
            None,
            self.pose[idx],
            f"{self.source} (target {self.target_labels[k] if self.target_labels else k + 1})",
            None if self.sigma_pos is None else self.sigma_pos[idx],
        )

    @property
    def M(self) -> int:
        return self.q.shape[0]

    @property
    def n_joints(self) -> int:
        return self.q.shape[1]

    @property
    def has_orientation(self) -> bool:
        return self.R is not None

    @property
    def T(self) -> np.ndarray:
        """Measured poses (M, 4, 4); rotation is identity if absent."""
        T = np.tile(np.eye(4), (self.M, 1, 1))
        if self.R is not None:
            T[:, :3, :3] = self.R
        T[:, :3, 3] = self.p
        return T

    def q_internal(self, model: RobotModel) -> np.ndarray:
        """Joint values in internal units (rad / mm) for ``model``."""
        self.check_model(model)
        return model.joints_to_internal(self.q)

    def check_model(self, model: RobotModel) -> None:
        if self.n_joints != model.n_joints:
            raise DataError(
                f"{self.source}: the data has {self.n_joints} joint columns (q1..q{self.n_joints}) "
                f"but the model {model.source} has {model.n_joints} joints; "
                "use data measured on this robot"
            )

    def subset(self, idx) -> Measurements:
        idx = np.asarray(idx)
        assert self.pose is not None  # filled by __post_init__

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[idx]

        return Measurements(
            self.q[idx],
            pick(self.p),
            pick(self.R),
            self.pose[idx],
            self.source,
            pick(self.sigma_pos),
            pick(self.sigma_rot),
            pick(self.targets),
            self.target_labels,
        )


def _finite_array(a, name: str, source: str) -> np.ndarray:
    """``a`` as a float array; TypeError if it is not numeric, ValueError naming the first NaN/inf."""
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{source}: {name} must be a numeric array, got {type(a).__name__}") from None
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{source}: {name}{list(where)} is {arr[where]} (NaN/inf): remove the pose or fix the value")
    return arr


#: ``! q1: shoulder_pan_joint (revolute)``: one word, then at most the joint type, then the end of the line
_JOINT_COMMENT = re.compile(r"!\s*q(\d+)\s*:\s*([^\s(),!]+)\s*(?:\([a-z]+\))?\s*$")


def joint_names(model: RobotModel) -> list[str] | None:
    """The model's own joint names, in joint order, or None if it has none.

    A model's ``joint_names`` attribute if it carries one; else the names
    ``import-urdf`` writes on each joint's type line, ``r,a,k,z ! q1:
    shoulder_pan_joint (revolute)``, read from the model file. None unless
    every joint is named, once each (case-insensitively).
    """
    names = getattr(model, "joint_names", None)
    if names is None:
        try:
            lines = Path(model.source).read_text(encoding="utf-8-sig").splitlines()
        except (OSError, UnicodeDecodeError, ValueError):
            return None
        names = []
        for k, e in enumerate(model.joints, start=1):
            m = _JOINT_COMMENT.search(lines[e.line - 1]) if 0 < e.line <= len(lines) else None
            if m is None or int(m.group(1)) != k:
                return None
            names.append(m.group(2))
    names = [str(n) for n in names]
    if (
        len(names) != model.n_joints
        or len({n.lower() for n in names}) != len(names)
        or any(n.lower() in _RESERVED for n in names)
    ):
        return None
    return names


def joint_columns(seen, model: RobotModel | None) -> tuple[list[str] | None, str]:
    """The header's joint columns (lower case): ``q1..qn``, else the model's joint names; and what is wrong.

    ``seen`` holds the lower-case headers. Returns (columns, "") or (None, a
    sentence naming both accepted forms and what the header lacks).
    """
    q: list[str] = []
    while f"q{len(q) + 1}" in seen:
        q.append(f"q{len(q) + 1}")
    names = joint_names(model) if model is not None else None
    if q or names is None:
        if q:
            return q, ""
        n = "n" if model is None else str(model.n_joints)
        return None, (
            f"missing joint columns q1..q{n}"
            + (
                ""
                if model is None
                else " (a model that names its joints, 'r,a,k,z ! q1: NAME' on each joint line as "
                "import-urdf writes them, also takes those names)"
            )
        )
    low = [n.lower() for n in names]
    missing = [n for n, lo in zip(names, low) if lo not in seen]
    if not missing:
        return low, ""
    assert model is not None  # names come from the model
    return None, (
        f"missing joint columns: name them q1..q{model.n_joints} or by the model's joint names "
        f"({', '.join(names)}); missing {', '.join(missing)}"
    )


def rotation_deviation(R: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """max |RᵀR − I| per rotation of R (M, 3, 3), in chunks (temporaries independent of M)."""
    out = np.empty(len(R))
    for a in range(0, len(R), chunk):
        Rc = R[a : a + chunk]
        out[a : a + chunk] = np.abs(np.einsum("mji,mjk->mik", Rc, Rc) - np.eye(3)).max(axis=(1, 2))
    return out


def target_columns(seen, src: str = "<data>", hrow: int = 1) -> list[tuple[str, str, str]]:
    """The wide form's target columns ``(xk, yk, zk)`` in target order; ``[]`` for the one-point ``x, y, z``.

    ``x, y, z`` stands for target 1 (``x1, y1, z1``); targets are numbered
    without gaps. Raises :class:`DataError` naming the header row for an
    incomplete triple, both ``x`` and ``x1``, or a gap.
    """
    if not any(re.fullmatch(r"[xyz][0-9]+", h) for h in seen):
        return []
    if any(c in seen for c in "xyz") and any(f"{c}1" in seen for c in "xyz"):
        raise DataError(f"{src}: row {hrow}: both x,y,z and x1,y1,z1 columns: x,y,z means target 1, keep one")
    numbers = sorted({int(h[1:]) for h in seen if re.fullmatch(r"[xyz][0-9]+", h)})
    first = "" if "x" in seen or "y" in seen or "z" in seen else "1"
    out = []
    for k in range(1, max(numbers) + 1):
        tag = first if k == 1 else str(k)
        cols = (f"x{tag}", f"y{tag}", f"z{tag}")
        missing = [c for c in cols if c not in seen]
        if missing:
            raise DataError(
                f"{src}: row {hrow}: target {k}: missing column(s) {missing}; the wide form is "
                "x1,y1,z1,x2,y2,z2,... (x,y,z is target 1) without gaps"
            )
        out.append(cols)
    return out

"""Instrument-free setups: the tool tip in fixed sockets (with known distances between them) or on planes.

**Fixed point** (:class:`FixedPointSetup`, kind ``point``). The poses of one
label have the tool tip at one unknown location s. Each label whose location
is not tied to another by a distance owns three translations, group
``setup.point.<label>`` (``.tx .ty .tz``, mm, robot base frame). Residual per
pose: e = W (s − p(η, q)) (3 rows; "measured" 0, prediction p − s), so the
locations are linear parameters: two-step and varpro project them out with the
robot's translations (the prediction's R has −I on the label's columns).

**Known distance** ``A,B,MM[,SIGMA]``: s_B = s_A + D·u, with the unit direction u from two angles
(group ``setup.distance.A-B``, nonlinear); s_A stays linear. Without SIGMA, D = MM exactly (in c); with
SIGMA, D is a linear setup translation ``…tx`` (start MM) with the prior row (MM − D)/σ (pose −1).

**Plane contact** (:class:`PlaneSetup`, kind ``plane``): the tip lies on an unknown plane per label,
residual e = −W (n·p − d) (one row per pose), with the unit normal n from two angles (group
``setup.plane.<label>``, nonlinear) and d (``.tx``, mm) a linear setup translation.

The two angles of a direction are named by the axes they turn about (:func:`direction_frame`):
u = R_a(θ_a)·R_b(θ_b)·ê, a and b the axes of the first and second angle, ê the coordinate axis nearest
the start direction (the one not named), e.g. a table's normal n = R_y(ry)·R_x(rx)·ẑ.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model import Element, RobotModel
from .base import Observation
from .setup import KinematicsFor, Setup

__all__ = [
    "ContactGroup",
    "Distance",
    "FixedPointSetup",
    "PlaneSetup",
    "FixedPointObservation",
    "DistancePriorObservation",
    "PlaneObservation",
    "direction_frame",
    "unit_direction",
]


def _weighted(w: np.ndarray | None, e: np.ndarray, J: np.ndarray | None = None):
    """W e (and W J) for row weights ``w`` (None: unit weights)."""
    if w is None:
        return e if J is None else (e, J)
    return w * e if J is None else (w * e, J * w[:, None])


@dataclass
class ContactGroup:
    """The poses of one socket or plane label.

    Attributes
    ----------
    label : str
    q : ndarray (M, n)
        Joint values in file units (deg / mm).
    sigma : ndarray (M,) or None
        σ of the tip's offset from the socket (per axis) or from the plane (along the normal), mm.
    pose : ndarray (M,) or None
        Pose labels for messages and tables.
    """

    label: str
    q: np.ndarray
    sigma: np.ndarray | None = None
    pose: np.ndarray | None = None

    @property
    def M(self) -> int:
        return len(self.q)


@dataclass(frozen=True)
class Distance:
    """A known distance ``mm`` (± ``sigma`` mm, or exact when None) between the locations of labels a and b."""

    a: str
    b: str
    mm: float
    sigma: float | None = None

    @property
    def group(self) -> str:
        return f"setup.distance.{self.a}-{self.b}"


_AXES = "XYZ"


def direction_frame(u0: np.ndarray) -> tuple[np.ndarray, str, str, float, float]:
    """The angles of a unit vector near ``u0``: (R₀, axis of θ, axis of φ, θ₀, φ₀ in rad).

    The reference axis e_k is the coordinate axis nearest ``u0`` (largest |component|); R₀ = [e_k, e_k+1,
    e_k+2] (cyclic, right-handed) and u(θ, φ) = R_{e_k+2}(θ)·R_{e_k+1}(φ)·e_k: a rotation about the
    second-named axis by φ, then about the first-named by θ, of the one axis not named. |sin φ| ≤ 1/√2
    near ``u0``: far from the parametrisation's singularity (u along ±e_k+2).
    """
    u0 = np.asarray(u0, float) / np.linalg.norm(u0)
    k = int(np.argmax(np.abs(u0)))
    idx = [k, (k + 1) % 3, (k + 2) % 3]
    R0 = np.eye(3)[:, idx]
    v = R0.T @ u0
    theta, phi = float(np.arctan2(v[1], v[0])), float(-np.arcsin(np.clip(v[2], -1.0, 1.0)))
    return R0, _AXES[idx[2]], _AXES[idx[1]], theta, phi


def unit_direction(R0: np.ndarray, theta: float, phi: float) -> tuple[np.ndarray, np.ndarray]:
    """u = R₀ (cos φ cos θ, cos φ sin θ, −sin φ) and ∂u/∂(θ, φ) (3 × 2)."""
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    u = R0 @ np.array([cp * ct, cp * st, -sp])
    du = R0 @ np.array([[-cp * st, -sp * ct], [cp * ct, -sp * st], [0.0, -cp]])
    return u, du


def _angle_elements(u0: np.ndarray, group: str) -> tuple[np.ndarray, list[Element]]:
    """R₀ and the two angle elements (start values from ``u0``, deg) of a direction near ``u0``."""
    R0, a_theta, a_phi, theta, phi = direction_frame(u0)
    els = [
        Element("R", "C", "I", a_theta, float(np.degrees(theta)), group=group),
        Element("R", "C", "I", a_phi, float(np.degrees(phi)), group=group),
    ]
    return R0, els


def _slots(fm: RobotModel, group: str) -> list[tuple[int, int, float]]:
    """Per element of ``group`` in order: (index in η or −1 if known, index in r/t or −1, internal value)."""
    params = fm.parameters
    pos = {id(e): k for k, e in enumerate(params)}
    rpos = {int(k): j for j, k in enumerate(fm.rot_index)}
    tpos = {int(k): j for j, k in enumerate(fm.trans_index)}
    out = []
    for e in fm.elements:
        if e.group != group:
            continue
        k = pos.get(id(e), -1)
        j = -1 if k < 0 else (rpos[k] if e.kind == "R" else tpos[k])
        out.append((k, j, e.internal_value))
    return out


class _Value:
    """A scalar setup parameter of the free model: free (an entry of η, r or t) or known."""

    def __init__(self, slot: tuple[int, int, float]) -> None:
        self.k, self.j, self.v = slot

    @property
    def free(self) -> bool:
        return self.k >= 0

    def at_eta(self, eta: np.ndarray) -> float:
        return float(eta[self.k]) if self.free else self.v

    def at(self, x: np.ndarray) -> float:
        """The value from r or t (whichever holds it)."""
        return float(x[self.j]) if self.free else self.v


class _Edge:
    """One known distance on the way to a location: D·u(θ, φ)."""

    def __init__(self, fm: RobotModel, d: Distance, R0: np.ndarray) -> None:
        sl = _slots(fm, d.group)
        self.theta, self.phi = _Value(sl[0]), _Value(sl[1])
        self.D = _Value(sl[2]) if len(sl) > 2 else _Value((-1, -1, d.mm))
        self.R0 = R0


class Location:
    """s_L = t_root + Σ D_e u_e(θ_e, φ_e) over the distances from the root label to L (free model)."""

    def __init__(self, fm: RobotModel, root: str, edges: list[tuple[Distance, np.ndarray]]) -> None:
        self.root = [_Value(s) for s in _slots(fm, f"setup.point.{root}")]
        self.edges = [_Edge(fm, d, R0) for d, R0 in edges]
        self.n, self.nr, self.nt = fm.n_params, fm.n_rot, fm.n_trans

    def at_eta(self, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s (3,), ∂s/∂η (3 × n))."""
        s, J = np.array([v.at_eta(eta) for v in self.root]), np.zeros((3, self.n))
        for a, v in enumerate(self.root):
            if v.free:
                J[a, v.k] = 1.0
        for e in self.edges:
            u, du = unit_direction(e.R0, e.theta.at_eta(eta), e.phi.at_eta(eta))
            D = e.D.at_eta(eta)
            s = s + D * u
            for c, v in enumerate((e.theta, e.phi)):
                if v.free:
                    J[:, v.k] += D * du[:, c]
            if e.D.free:
                J[:, e.D.k] += u
        return s, J

    def separable(self, r: np.ndarray, t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """s = Rs t + cs: (Rs (3 × n_t), cs (3,), ∂s/∂r (3 × n_r) at t; zeros without t)."""
        Rs, cs, Ds = np.zeros((3, self.nt)), np.zeros(3), np.zeros((3, self.nr))
        for a, v in enumerate(self.root):
            if v.free:
                Rs[a, v.j] = 1.0
            else:
                cs[a] += v.v
        for e in self.edges:
            u, du = unit_direction(e.R0, e.theta.at(r), e.phi.at(r))
            if e.D.free:
                Rs[:, e.D.j] += u
            else:
                cs += e.D.v * u
            if t is not None:
                D = e.D.at(t) if e.D.free else e.D.v
                for c, v in enumerate((e.theta, e.phi)):
                    if v.free:
                        Ds[:, v.j] += D * du[:, c]
        return Rs, cs, Ds


class _OwnRows(Observation):
    """Rows at the setup's own joint values and Kinematics (the stack's ``kin``, ``Q`` are ignored)."""

    uses_translations = True

    def __init__(self, Q: np.ndarray, kin, sigma: np.ndarray | None) -> None:
        super().__init__(len(Q))
        self.Q, self.kin, self.sigma = Q, kin, sigma

    @property
    def weights(self) -> np.ndarray | None:
        return None if self.sigma is None else np.repeat(1.0 / self.sigma, self.rows_per_pose())


class FixedPointObservation(_OwnRows):
    """The tip at one unknown location per label: e = W (s − p(η, q)), rows x, y, z per pose."""

    kind = "fixed-point"
    row_labels = ("x", "y", "z")

    def __init__(self, Q, kin, sigma, location: Location) -> None:
        super().__init__(Q, kin, sigma)
        self.location = location

    def residual(self, kin, eta, Q):
        s, _ = self.location.at_eta(eta)
        return _weighted(self.weights, (s[None, :] - self.kin.positions(eta, self.Q)).ravel())

    def jacobian(self, kin, eta, Q):
        p, Jp = self.kin.jacobian_batch(eta, self.Q)
        s, Js = self.location.at_eta(eta)
        return _weighted(self.weights, np.tile(s, self.M) - p, np.tile(Js, (self.M, 1)) - Jp)

    def separable(self, kin, r, Q) -> dict[str, Any]:
        RB, cB = self.kin.rc_batch(r, self.Q)
        Rs, cs, _ = self.location.separable(r)
        return {"R": RB - np.tile(Rs, (self.M, 1)), "c": cB - np.tile(cs, self.M), "y": np.zeros(3 * self.M),
                "w": self.weights}  # fmt: skip

    def drc(self, kin, r, t, Q):
        D = self.kin.drc_batch(r, t, self.Q) - np.tile(self.location.separable(r, t)[2], (self.M, 1))
        w = self.weights
        return D if w is None else D * w[:, None]


class DistancePriorObservation(Observation):
    """A distance known to ±σ: one row (MM − D)/σ of no pose."""

    kind = "distance-prior"
    row_labels = ("distance",)
    uses_translations = True

    def __init__(self, fm: RobotModel, d: Distance) -> None:
        super().__init__(1)
        assert d.sigma is not None
        self.D = _Value(_slots(fm, d.group)[2])
        self.mm, self.sigma, self.n, self.nt, self.nr = d.mm, d.sigma, fm.n_params, fm.n_trans, fm.n_rot

    @property
    def pose(self) -> np.ndarray:
        return np.array([-1])

    @property
    def weights(self) -> np.ndarray:
        return np.array([1.0 / self.sigma])

    def residual(self, kin, eta, Q):
        return np.array([(self.mm - self.D.at_eta(eta)) / self.sigma])

    def jacobian(self, kin, eta, Q):
        J = np.zeros((1, self.n))
        if self.D.free:
            J[0, self.D.k] = -1.0 / self.sigma
        return self.residual(kin, eta, Q), J

    def separable(self, kin, r, Q) -> dict[str, Any]:
        R, c = np.zeros((1, self.nt)), np.zeros(1)
        if self.D.free:
            R[0, self.D.j] = 1.0
        else:
            c[0] = self.D.v
        return {"R": R, "c": c, "y": np.array([self.mm]), "w": self.weights}

    def drc(self, kin, r, t, Q):
        return np.zeros((1, self.nr))


class PlaneObservation(_OwnRows):
    """The tip on an unknown plane: e = −W (n·p − d), one row per pose; n = u(θ, φ)."""

    kind = "plane"
    row_labels = ("n",)

    def __init__(self, Q, kin, sigma, fm: RobotModel, label: str, R0: np.ndarray) -> None:
        super().__init__(Q, kin, sigma)
        sl = _slots(fm, f"setup.plane.{label}")
        self.theta, self.phi, self.d = (_Value(s) for s in sl)
        self.R0, self.n, self.nt, self.nr = R0, fm.n_params, fm.n_trans, fm.n_rot

    def residual(self, kin, eta, Q):
        n, _ = unit_direction(self.R0, self.theta.at_eta(eta), self.phi.at_eta(eta))
        return _weighted(self.weights, self.d.at_eta(eta) - self.kin.positions(eta, self.Q) @ n)

    def jacobian(self, kin, eta, Q):
        n, dn = unit_direction(self.R0, self.theta.at_eta(eta), self.phi.at_eta(eta))
        p, Jp = self.kin.jacobian_batch(eta, self.Q)
        P = p.reshape(self.M, 3)
        J = -np.einsum("a,mak->mk", n, Jp.reshape(self.M, 3, -1))
        for c, v in enumerate((self.theta, self.phi)):
            if v.free:
                J[:, v.k] -= P @ dn[:, c]
        if self.d.free:
            J[:, self.d.k] += 1.0
        return _weighted(self.weights, self.d.at_eta(eta) - P @ n, J)

    def separable(self, kin, r, Q) -> dict[str, Any]:
        n, _ = unit_direction(self.R0, self.theta.at(r), self.phi.at(r))
        RB, cB = self.kin.rc_batch(r, self.Q)
        R = np.einsum("a,mak->mk", n, RB.reshape(self.M, 3, -1))
        c = cB.reshape(self.M, 3) @ n
        if self.d.free:
            R[:, self.d.j] -= 1.0
        else:
            c = c - self.d.v
        return {"R": R, "c": c, "y": np.zeros(self.M), "w": self.weights}

    def drc(self, kin, r, t, Q):
        n, dn = unit_direction(self.R0, self.theta.at(r), self.phi.at(r))
        D = np.einsum("a,mak->mk", n, self.kin.drc_batch(r, t, self.Q).reshape(self.M, 3, -1))
        RB, cB = self.kin.rc_batch(r, self.Q)
        P = (RB @ t + cB).reshape(self.M, 3)
        for c, v in enumerate((self.theta, self.phi)):
            if v.free:
                D[:, v.j] += P @ dn[:, c]
        w = self.weights
        return D if w is None else D * w[:, None]


def _nominal_points(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """The nominal tool points (M, 3) of the model's chain at joint values ``q`` (file units)."""
    from ..kinematics import Kinematics

    robot = model.chain_only()
    skip = frozenset(robot.tool_groups[1:])
    return Kinematics(robot, skip).positions(robot.eta_nominal, robot.joints_to_internal(q))


def _own_kinematics(free_model: RobotModel, kinematics: KinematicsFor):
    return kinematics(frozenset(free_model.tool_groups[1:]))


@dataclass
class FixedPointSetup(Setup):
    """Sockets: the tool tip at one unknown location per label, optionally known distances between them."""

    groups: list[ContactGroup]
    distances: list[Distance] = field(default_factory=list)
    kind = "point"

    def __post_init__(self) -> None:
        labels = [g.label for g in self.groups]
        if len(set(labels)) != len(labels):
            raise ValueError(f"fixed point labels given twice: {labels}")
        self._parent: dict[str, Distance] = {}
        for d in self.distances:
            for x in (d.a, d.b):
                if x not in labels:
                    raise ValueError(f"--distance {d.a},{d.b}: no poses with point label {x!r} (labels: {labels})")
            if d.a == d.b or d.b in self._parent or self._root(d.a) == self._root(d.b):
                raise ValueError(
                    f"--distance {d.a},{d.b}: the distances must form a tree (each label's location tied to one "
                    "other at most, no cycles): give each further distance from a new label"
                )
            if not (np.isfinite(d.mm) and d.mm > 0) or (d.sigma is not None and not d.sigma > 0):
                raise ValueError(f"--distance {d.a},{d.b}: the distance and its σ must be > 0 mm")
            self._parent[d.b] = d
        self._R0: dict[str, np.ndarray] = {}
        #: the rows follow a rigid motion of all tool points (the locations move with them), and a scale
        #: unless a distance is known (casadical.identifiability.setup_gauge)
        self.invariant_under = ("translation", "rotation") + (() if self.distances else ("scale",))

    def _root(self, label: str) -> str:
        while label in self._parent:
            label = self._parent[label].a
        return label

    def _path(self, label: str) -> list[Distance]:
        out = []
        while label in self._parent:
            out.append(self._parent[label])
            label = self._parent[label].a
        return out[::-1]

    def elements(self, model: RobotModel) -> list[Element]:
        centre = {g.label: _nominal_points(model, g.q).mean(0) for g in self.groups}
        els = []
        for g in self.groups:
            if g.label not in self._parent:  # a root: its own three translations, start at the nominal mean
                grp = f"setup.point.{g.label}"
                els += [Element("T", "C", "I", a, float(v), group=grp) for a, v in zip("XYZ", centre[g.label])]
        for d in self.distances:
            u0 = centre[d.b] - centre[d.a]
            R0, angles = _angle_elements(u0 if np.linalg.norm(u0) > 1e-9 else np.array([1.0, 0.0, 0.0]), d.group)
            self._R0[d.group] = R0
            els += angles
            if d.sigma is not None:
                els.append(Element("T", "C", "I", "X", float(d.mm), group=d.group))
        return els

    def observations(self, free_model: RobotModel, kinematics: KinematicsFor) -> list[Observation]:
        kin = _own_kinematics(free_model, kinematics)
        obs: list[Observation] = []
        for g in self.groups:
            loc = Location(free_model, self._root(g.label), [(d, self._R0[d.group]) for d in self._path(g.label)])
            obs.append(FixedPointObservation(free_model.joints_to_internal(g.q), kin, g.sigma, loc))
        obs += [DistancePriorObservation(free_model, d) for d in self.distances if d.sigma is not None]
        return obs

    def residual_rows(self, model: RobotModel, eta: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(label, pose labels, s − p (M, 3) mm) per socket at the full model's η (setup parameters included)."""
        from ..kinematics import Kinematics

        kin = Kinematics(model, frozenset(model.tool_groups[1:]))
        out = []
        for g in self.groups:
            loc = Location(model, self._root(g.label), [(d, self._R0[d.group]) for d in self._path(g.label)])
            s, _ = loc.at_eta(eta)
            pose = g.pose if g.pose is not None else np.arange(1, g.M + 1)
            out.append((g.label, pose, s[None, :] - kin.positions(eta, model.joints_to_internal(g.q))))
        return out

    def describe(self) -> str:
        n = sum(g.M for g in self.groups)
        dist = "; ".join(
            f"{d.a}–{d.b} {d.mm:g} mm" + (f" ± {d.sigma:g}" if d.sigma is not None else "") for d in self.distances
        )
        return f"fixed points {', '.join(g.label for g in self.groups)} ({n} poses" + (
            f"; distances {dist})" if dist else "; no known distance)"
        )


@dataclass
class PlaneSetup(Setup):
    """Planes: the tool tip on one unknown plane per label."""

    groups: list[ContactGroup]
    kind = "plane"

    def __post_init__(self) -> None:
        self._R0: dict[str, np.ndarray] = {}
        self.invariant_under = ("translation", "rotation", "scale")  # the planes move with the points

    def elements(self, model: RobotModel) -> list[Element]:
        els = []
        for g in self.groups:
            P = _nominal_points(model, g.q)
            c = P.mean(0)
            n0 = np.linalg.svd(P - c)[2][-1] if len(P) >= 3 else np.array([0.0, 0.0, 1.0])
            n0 = n0 * np.sign(n0[int(np.argmax(np.abs(n0)))])  # the normal points along + its nearest axis
            grp = f"setup.plane.{g.label}"
            self._R0[g.label], angles = _angle_elements(n0, grp)
            els += [*angles, Element("T", "C", "I", "X", float(n0 @ c), group=grp)]
        return els

    def observations(self, free_model: RobotModel, kinematics: KinematicsFor) -> list[Observation]:
        kin = _own_kinematics(free_model, kinematics)
        return [
            PlaneObservation(free_model.joints_to_internal(g.q), kin, g.sigma, free_model, g.label, self._R0[g.label])
            for g in self.groups
        ]

    def residual_rows(self, model: RobotModel, eta: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(label, pose labels, −(n·p − d)·n (M, 3) mm) per plane at the full model's η."""
        from ..kinematics import Kinematics

        kin = Kinematics(model, frozenset(model.tool_groups[1:]))
        out = []
        for g in self.groups:
            th, ph, d = (_Value(x).at_eta(eta) for x in _slots(model, f"setup.plane.{g.label}"))
            n = self.normal(g.label, th, ph)
            P = kin.positions(eta, model.joints_to_internal(g.q))
            pose = g.pose if g.pose is not None else np.arange(1, g.M + 1)
            out.append((g.label, pose, -(P @ n - d)[:, None] * n[None, :]))
        return out

    def normal(self, label: str, theta: float, phi: float) -> np.ndarray:
        """The plane's unit normal (robot base frame) at the tilts θ, φ (rad)."""
        return unit_direction(self._R0[label], theta, phi)[0]

    def describe(self) -> str:
        return f"planes {', '.join(g.label for g in self.groups)} ({sum(g.M for g in self.groups)} poses)"

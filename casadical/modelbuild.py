"""Build appendix B.1 models from rigid transforms, and reduce them to an identifiable set.

Robot descriptions from outside (URDF, DH tables) are written as chains of the
thesis's elementary T matrices: translations along and rotations about x, y
and z, each constant known, constant identified or an active joint
(appendix A). :class:`ChainBuilder` collects them with a note per element
(where it came from) and a priority for the identifiability reduction;
:func:`reduce_identifiable` keeps, in priority order, the identified
parameters that add rank to the position (or pose) Jacobian at random
configurations and fixes the others, saying which.

Numeric 4×4 transforms of elements and of chain segments are in this module
too: the exporters need them to turn calibrated element values back into
URDF origins and DH rows.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from urllib.parse import unquote

import numpy as np

from .model import _VERSION_RE, Element, ModelError, RobotModel, format_v2, unescape_text

__all__ = [
    "ChainBuilder",
    "Reduction",
    "reduce_identifiable",
    "format_annotated",
    "element_matrix",
    "rot",
    "trans",
    "rpy_matrix",
    "origin_matrix",
    "matrix_to_rpy",
    "rpy_near",
    "segments",
    "segment_matrix",
    "alignment",
    "header_options",
    "header_value",
    "inverse",
    "source_notes",
    "calibrated_model_text",
]

_AX = "XYZ"


# ---------------------------------------------------------------------------
# numeric transforms (internal units: rad, mm)


def rot(axis: int, angle: float) -> np.ndarray:
    """4×4 elementary rotation about x, y or z (0, 1, 2) by ``angle`` rad."""
    c, s = math.cos(angle), math.sin(angle)
    k = angle / (math.pi / 2)
    if abs(k - round(k)) < 1e-12:  # exact for multiples of 90°, like kinematics._exact_trig
        c, s = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(round(k)) % 4]
    T = np.eye(4)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def trans(v: Sequence[float] | np.ndarray) -> np.ndarray:
    """4×4 translation by ``v`` (mm)."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(v, float)
    return T


def rpy_matrix(rpy: Sequence[float] | np.ndarray) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: Rz(yaw)·Ry(pitch)·Rx(roll) (4×4)."""
    r, p, y = (float(a) for a in rpy)
    return rot(2, y) @ rot(1, p) @ rot(0, r)


def origin_matrix(xyz_mm: Sequence[float] | np.ndarray, rpy: Sequence[float] | np.ndarray) -> np.ndarray:
    """A URDF ``<origin>``: translation, then rpy rotation."""
    return trans(xyz_mm) @ rpy_matrix(rpy)


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) with R = Rz(yaw)·Ry(pitch)·Rx(roll); yaw = 0 at gimbal lock."""
    R = np.asarray(R, float)[:3, :3]
    cp = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cp)
    if cp < 1e-12:  # pitch = ±90°: only roll ∓ yaw is defined; put it all in roll
        return np.array([math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0])
    return np.array([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])


def rpy_near(R: np.ndarray, ref: Sequence[float] | np.ndarray | None) -> np.ndarray:
    """(roll, pitch, yaw) of R nearest ``ref`` among the equivalent triples; :func:`matrix_to_rpy` without ``ref``.

    Besides :func:`matrix_to_rpy`'s triple, (r + π, π − p, y + π) gives the
    same R, and at gimbal lock any yaw does (with the roll following it: the
    point of that line nearest ``ref`` is a candidate);
    each angle may also move by 2π. The triple that reproduces R and is
    closest to ``ref`` is returned, so a calibrated origin reads like its
    template's (not ``-2.69 1.5588 -2.69`` for a nominal ``0 1.5708 0``).
    """
    a = matrix_to_rpy(R)
    if ref is None:
        return a
    ref = np.asarray(ref, float)
    r, p, y = a
    cands = [a, np.array([r + math.pi, math.pi - p, y + math.pi])]
    # gimbal lock: R depends on r − y (p = +90°) or r + y (p = −90°) only; the point of that line nearest ref
    t = (ref[0] + ref[2] - (r - y)) / 2.0
    cands.append(np.array([r - y + t, p, t]))
    t = (ref[2] - ref[0] + (r + y)) / 2.0
    cands.append(np.array([r + y - t, p, t]))
    R3 = np.asarray(R, float)[:3, :3]
    best, dist = a, math.inf
    for c in cands:
        c = ref + (c - ref + math.pi) % (2 * math.pi) - math.pi  # each angle within ±π of the template's
        if np.max(np.abs(rpy_matrix(c)[:3, :3] - R3)) > 1e-12:
            continue
        d = float(np.linalg.norm(c - ref))
        if d < dist:
            best, dist = c, d
    return best


def element_matrix(e: Element, value: float | None = None, q: float = 0.0) -> np.ndarray:
    """4×4 transform of one element; ``value`` (internal units) overrides its own; joints use ``q``."""
    v = q if e.is_active else (e.internal_value if value is None else value)
    if e.kind == "R":
        return rot(e.axis_index, v)
    t = np.zeros(3)
    t[e.axis_index] = v
    return trans(t)


def alignment(axis: Sequence[float] | np.ndarray) -> tuple[int, list[tuple[int, float]]]:
    """Joint axis index and alignment rotations A (list of (axis, rad)) with A·e_k = ``axis``.

    An axis along ±x, ±y or ±z keeps that axis (a 180° turn flips a negative
    one); any other unit axis becomes z with A = Rz(φ)·Ry(θ).
    """
    u = np.asarray(axis, float)
    u = u / np.linalg.norm(u)
    for k in range(3):
        if abs(abs(u[k]) - 1.0) < 1e-12:
            if u[k] > 0:
                return k, []
            return k, [(2 if k != 2 else 0, math.pi)]
    theta = math.acos(max(-1.0, min(1.0, u[2])))
    phi = math.atan2(u[1], u[0])
    return 2, [(2, phi), (1, theta)]


def segments(model: RobotModel, n_base: int = 0) -> tuple[list[Element], list[list[Element]], list[Element]]:
    """(base elements, constant elements before each joint, tool elements) of a model.

    The first ``n_base`` elements are the base transform; segment i holds the
    constant elements between joint i−1 and joint i (i = 1..n); the tool
    elements follow the last joint.
    """
    model.require_single_tool("export-urdf and export-dh (a URDF or DH table holds one tool frame)")
    els = list(model.elements)
    base, rest = els[:n_base], els[n_base:]
    if any(e.is_active for e in base):
        raise ModelError(
            f"{model.source}: the first {n_base} elements should be the base transform written by "
            "import-urdf/import-dh, but a joint is among them; use a model from those commands "
            "(or its calibrated DIR/model.txt)"
        )
    segs: list[list[Element]] = []
    cur: list[Element] = []
    for e in rest:
        if e.is_active:
            segs.append(cur)
            cur = []
        else:
            cur.append(e)
    return base, segs, cur


def segment_matrix(elements: Sequence[Element], values: dict[str, float] | None = None) -> np.ndarray:
    """Product of constant elements; identified ones take ``values[name]`` (internal units) if given."""
    T = np.eye(4)
    for e in elements:
        v = values.get(e.name) if (values and e.is_identified) else None
        T = T @ element_matrix(e, v)
    return T


# ---------------------------------------------------------------------------
# building


@dataclass
class _Term:
    kind: str
    mode: str
    status: str
    axis: str
    value: float  # file units
    note: str
    priority: float
    group: str = ""  # 'base' or 'toolK' for a v2 block; '' from the structure
    lower: float | None = None
    upper: float | None = None


@dataclass
class ChainBuilder:
    """Collects elementary transforms (file units: deg, mm) with notes and priorities.

    ``priority`` orders identified parameters for :func:`reduce_identifiable`:
    lower values are kept first (base, then tool, then the chain).
    """

    terms: list[_Term] = field(default_factory=list)
    #: block of the terms added next: 'base', 'tool1', … or '' (from the structure)
    group: str = ""

    def _add(self, *args) -> None:
        self.terms.append(_Term(*args, group=self.group))  # type: ignore[misc]  # args: the fields before group

    def rotation(
        self, axis: int, rad: float, identify: bool, note: str, priority: float = 0.0, skip_zero: bool = True
    ) -> None:
        if not identify and skip_zero and rad == 0.0:
            return
        self._add("R", "C", "I" if identify else "K", _AX[axis], math.degrees(rad), note, priority)

    def translation(
        self, axis: int, mm: float, identify: bool, note: str, priority: float = 0.0, skip_zero: bool = True
    ) -> None:
        if not identify and skip_zero and mm == 0.0:
            return
        self._add("T", "C", "I" if identify else "K", _AX[axis], float(mm), note, priority)

    def xyz(self, v_mm: Sequence[float] | np.ndarray, identify: bool, note: str, priority: float = 0.0) -> None:
        for k in range(3):
            self.translation(k, float(v_mm[k]), identify, f"{note} {'xyz'[k]}", priority)

    def rpy(self, rpy: Sequence[float] | np.ndarray, identify: bool, note: str, priority: float = 0.0) -> None:
        """Rz(yaw)·Ry(pitch)·Rx(roll) as three elements."""
        for k, name in ((2, "yaw"), (1, "pitch"), (0, "roll")):
            self.rotation(k, float(rpy[k]), identify, f"{note} {name}", priority)

    def rotations(self, rots: Sequence[tuple[int, float]], note: str) -> None:
        for k, a in rots:
            self.rotation(k, a, False, note)

    def origin(self, xyz_mm, rpy, note: str) -> None:
        """A known URDF origin."""
        self.xyz(xyz_mm, False, note)
        self.rpy(rpy, False, note)

    def joint(self, kind: str, axis: int, note: str, lower: float | None = None, upper: float | None = None) -> None:
        """An active element; ``lower``/``upper`` are its limits in file units (deg / mm) if known."""
        self.terms.append(_Term(kind, "A", "K", _AX[axis], 0.0, note, 0.0, "", lower, upper))

    def build(self, flags: Sequence[bool], source: str) -> tuple[RobotModel, list[str], dict[str, float]]:
        """The model, a note per element (chain order) and the priority of each parameter name."""
        els = tuple(
            Element(t.kind, t.mode, t.status, t.axis, t.value, group=t.group, lower=t.lower, upper=t.upper)
            for t in self.terms
        )
        model = RobotModel(tuple(flags), els, source)
        notes = [t.note for t in self.terms]
        prio = {e.name: t.priority for e, t in zip(model.elements, self.terms) if e.is_identified}
        return model, notes, prio


# ---------------------------------------------------------------------------
# identifiability reduction


@dataclass
class Reduction:
    """Result of :func:`reduce_identifiable`.

    Attributes
    ----------
    model : RobotModel
        The model with the dependent parameters turned known.
    kept, fixed : list of str
        Names (in the reduced model) of the parameters kept identified / fixed at their values.
    rank : int
        Rank of the full candidate Jacobian (= len(kept)).
    """

    model: RobotModel
    kept: list[str]
    fixed: list[str]
    rank: int


def _candidate_jacobian(model: RobotModel, pose: bool, n_poses: int, seed: int) -> np.ndarray:
    """Stacked Jacobian at random joint values; with several tool blocks, the rows of every tool point."""
    if len(model.tool_groups) > 1:
        blocks = []
        for g in model.tool_groups:
            sub, cols = model.single_tool(g)
            Js = _candidate_jacobian(sub, pose, n_poses, seed)
            J = np.zeros((Js.shape[0], model.n_params))
            J[:, cols] = Js
            blocks.append(J)
        return np.vstack(blocks)
    from .kinematics import Kinematics

    rng = np.random.default_rng(seed)
    Q = np.column_stack(
        [
            rng.uniform(-math.pi, math.pi, n_poses) if e.kind == "R" else rng.uniform(-500.0, 500.0, n_poses)
            for e in model.joints
        ]
    )
    kin = Kinematics(model)
    eta = model.eta_nominal
    if pose:
        Tm = kin.fk_batch(eta, Q)
        _, J = kin.pose_errors(eta, Q, Tm)
    else:
        _, J = kin.jacobian_batch(eta, Q)
    return J


def reduce_identifiable(
    model: RobotModel,
    priority: dict[str, float] | None = None,
    pose: bool = False,
    n_poses: int = 60,
    seed: int = 0,
    rtol: float = 1e-7,
) -> Reduction:
    """Keep a maximal identifiable subset of the parameters; fix the rest at their values.

    The Jacobian of the tool position (with ``pose``, of the six pose errors of
    eq. 2.6) at the model's values and ``n_poses`` random configurations is
    column-normalised; parameters are taken in ``priority`` order (ties: chain
    order) and kept when their column is independent of those already kept
    (the smallest singular value of the kept unit columns with it above
    ``rtol`` times the largest).

    Parameters
    ----------
    model : RobotModel
    priority : dict name → float, optional
        Lower is kept first.
    pose : bool
        Orientation measurements available.
    n_poses, seed : int
        Random configurations (revolute joints uniform in ±180°, prismatic ±500 mm).
    rtol : float
        Independence threshold: relative smallest singular value of the unit-norm columns.
    """
    names = model.names
    if not names:
        return Reduction(model, [], [], 0)
    J = _candidate_jacobian(model, pose, n_poses, seed)
    norms = np.linalg.norm(J, axis=0)
    order = sorted(range(len(names)), key=lambda i: ((priority or {}).get(names[i], 0.0), i))
    cols: list[int] = []
    kept, fixed = [], []
    for i in order:
        if norms[i] <= 1e-12 * max(norms.max(), 1.0):
            fixed.append(names[i])
            continue
        # the smallest singular value of the unit columns kept so far plus this one: Gram–Schmidt residuals
        # lost orthogonality after near-dependent columns (xArm7's π/2 rounded to 1.5708: it kept 31 of a rank 29)
        s = np.linalg.svd(J[:, cols + [i]] / norms[cols + [i]], compute_uv=False)
        if s[-1] > rtol * s[0]:
            cols.append(i)
            kept.append(names[i])
        else:
            fixed.append(names[i])
    fixed_set = set(fixed)
    reduced = model.with_known(fixed_set) if fixed else model
    # names change when a parameter becomes known (j1.tx → j1.ktx): report the reduced model's names
    new = {old.name: e.name for old, e in zip(model.elements, reduced.elements)}
    return Reduction(
        reduced, [new[n] for n in names if n not in fixed_set], [new[n] for n in names if n in fixed_set], len(kept)
    )


# ---------------------------------------------------------------------------
# writing


def _fmt(v: float) -> str:
    return f"{float(v):.17g}"


def format_annotated(model: RobotModel, notes: Sequence[str], header: Sequence[str] = ()) -> str:
    """The model as a version-2 file with one comment per element (values with 17 significant digits).

    Notes and header lines are escaped to one printable line each.
    """
    return format_v2(model, notes, header)


def source_notes(model: RobotModel, text: str) -> tuple[list[str], list[str]]:
    """(leading comment lines, per-element notes) of the file ``model`` was parsed from, unescaped.

    A note is the trailing comment of an element's type line without a
    leading ``name:`` (as written by :func:`format_annotated`); the version
    line is not a header line.
    """
    lines = text.splitlines()
    header = []
    for ln in lines:
        s = ln.strip()
        if s and not s.startswith("!"):
            break
        if s and not _VERSION_RE.match(s):
            header.append(unescape_text(s[1:].strip()))
    notes = []
    for e in model.elements:
        raw = lines[e.line - 1] if 0 < e.line <= len(lines) else ""
        c = raw.split("!", 1)[1].strip() if "!" in raw else ""
        c = re.sub(r"^[\w.]+:\s*", "", c) if re.match(r"^[\w.]+:", c) else ("" if re.fullmatch(r"[\w.]+", c) else c)
        notes.append(unescape_text(c))
    return header, notes


def calibrated_model_text(model: RobotModel, eta: Sequence[float] | np.ndarray, source_text: str, title: str) -> str:
    """The model file with the calibrated values as start values (17 significant digits).

    ``i`` flags, the header comment lines of the source (e.g. the ``urdf:``
    options of an imported model) and each element's note are kept; ``title``
    is added below the header.
    """
    header, notes = source_notes(model, source_text)
    return format_annotated(model.with_parameters(eta), notes, header + [title])


def header_value(value: str) -> str:
    """A value for a ``! key: a=1 b=2`` header line, read back identically by :func:`header_options`.

    ``%``, whitespace, ``\\`` and non-printable characters are percent-encoded
    (UTF-8), e.g. a link ``robot base`` is ``robot%20base``: the line stays one
    whitespace-separated line that the comment escaping leaves alone.
    """
    out = []
    for ch in str(value):
        if ch in "%\\" or ch.isspace() or not ch.isprintable():
            out.append("".join(f"%{b:02X}" for b in ch.encode("utf-8", "surrogatepass")))
        else:
            out.append(ch)
    return "".join(out)


def header_options(text: str, key: str) -> dict[str, str]:
    """``key=value`` pairs of the first comment line ``! <key>: a=1 b=2`` of a model file ({} if none)."""
    for line in text.splitlines():
        s = line.strip()
        if not s.startswith("!"):
            if s:
                break
            continue
        body = s[1:].strip()
        if body.startswith(key + ":"):
            pairs = body[len(key) + 1 :].split()
            return {k: unquote(v, errors="surrogatepass") for k, v in (p.split("=", 1) for p in pairs if "=" in p)}
    return {}

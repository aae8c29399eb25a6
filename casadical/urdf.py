"""URDF in and out: a base→tip chain as a B.1 model, and a calibrated URDF back.

Parsing uses the standard library's expat parser (the one under
ElementTree) directly, keeping each element's line and byte offset. Line
numbers go into error messages; byte offsets let :func:`export_urdf` patch the
``xyz``/``rpy`` attributes of ``<origin>`` elements *in the original text*
and insert the added links and joints before ``</robot>``, so a diff of
template against output shows nothing else. Re-serialising a tree
(ElementTree, or yourdfpy's lxml/urdfpy writer) rewrites ``/>`` spacing,
quoting, the prolog and comments outside the root; neither is needed to
read the few elements a kinematic chain uses.

Model layout written by :func:`import_urdf` (all in mm and degrees)::

    base:    t x,y,z  r z,y,x          identified, start 0 (measurement frame → base link)
    joint i: [dh: DH-like perturbation in joint i−1's frame]
             undo joint i−1's axis alignment (known)
             fixed joints before joint i: their origins (known)
             origin xyz (full: identified), origin rpy (known),
             [full: small rotations about x, y, z, identified, start 0]
             axis alignment (known), [joint-offsets: offset, identified], the joint
    tool:    undo alignment, fixed joints to the tip, tool point t x,y,z (identified)
             [pose: tool rotations z,y,x, identified]

A first comment line ``! urdf: base=.. tip=.. base-block=6`` lets
:func:`export_urdf` map the model back onto the template.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import xml.parsers.expat
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .model import MAX_ABS_VALUE, ModelError, RobotModel
from .modelbuild import (
    ChainBuilder,
    Reduction,
    alignment,
    format_annotated,
    header_value,
    inverse,
    matrix_to_rpy,
    origin_matrix,
    reduce_identifiable,
    rot,
    rpy_matrix,
    rpy_near,
    segment_matrix,
    segments,
)

__all__ = [
    "URDFError",
    "URDFRobot",
    "URDFJoint",
    "read_urdf",
    "find_chain",
    "import_urdf",
    "export_urdf",
    "base_attachable",
    "base_placement",
    "tool_frames",
    "ImportedModel",
    "IDENTIFY_MODES",
    "MEASURE_MODES",
    "BASE_LINK",
    "BASE_JOINT",
    "TOOL_LINK",
    "TOOL_JOINT",
]

IDENTIFY_MODES = ("full", "joint-offsets", "dh")
MEASURE_MODES = ("position", "pose")
BASE_LINK, BASE_JOINT = "measurement_frame", "calibrated_base_joint"
TOOL_LINK, TOOL_JOINT = "calibrated_tool", "calibrated_tool_joint"
_MOVING = {"revolute": "R", "continuous": "R", "prismatic": "T"}


class URDFError(ModelError):
    """A URDF (or a chain in it) cannot be used; the message names file, line and element."""


# ---------------------------------------------------------------------------
# reading


@dataclass
class _Node:
    tag: str
    attrib: dict
    line: int
    start: int  # byte offset of '<'
    children: list = field(default_factory=list)

    def find(self, tag: str) -> _Node | None:
        return next((c for c in self.children if c.tag == tag), None)


@dataclass
class URDFJoint:
    """One ``<joint>`` of the URDF (lengths in metres as in the file)."""

    name: str
    type: str
    parent: str
    child: str
    xyz: np.ndarray
    rpy: np.ndarray
    axis: np.ndarray
    mimic: bool
    line: int
    node: _Node = field(repr=False)
    #: ``<limit lower upper>`` as in the file (rad or m); None where absent
    lower: float | None = None
    upper: float | None = None

    @property
    def origin_mm(self) -> np.ndarray:
        """Origin as a 4×4 transform in mm."""
        return origin_matrix(self.xyz * 1000.0, self.rpy)


@dataclass
class URDFRobot:
    """A parsed URDF: joints by name, links, the tree, the source bytes."""

    path: str
    data: bytes
    root: _Node
    links: dict[str, int]  # name → line
    joints: dict[str, URDFJoint]
    parent_joint: dict[str, URDFJoint]  # child link → joint

    @property
    def root_links(self) -> list[str]:
        return [n for n in self.links if n not in self.parent_joint]


def _parse_tree(data: bytes, src: str) -> _Node:
    p = xml.parsers.expat.ParserCreate()
    stack: list[_Node] = []
    top: list[_Node] = []

    def start(tag, attrib):
        n = _Node(tag, attrib, p.CurrentLineNumber, p.CurrentByteIndex)
        (stack[-1].children if stack else top).append(n)
        stack.append(n)

    p.StartElementHandler = start
    p.EndElementHandler = lambda tag: stack.pop()
    try:
        p.Parse(data, True)
    except xml.parsers.expat.ExpatError as exc:
        raise URDFError(
            f"{src}:{exc.lineno}: not well-formed XML ({xml.parsers.expat.errors.messages[exc.code]}, "
            f"column {exc.offset + 1}); is it an unexpanded xacro file? run 'xacro' first"
        ) from None
    if not top or top[0].tag != "robot":
        raise URDFError(f"{src}: the root element is <{top[0].tag if top else '?'}>, not <robot>; give a URDF file")
    return top[0]


def _floats(node: _Node | None, attr: str, default: Sequence[float] | np.ndarray, src: str, what: str) -> np.ndarray:
    if node is None or attr not in node.attrib:
        return np.array(default, float)
    txt = node.attrib[attr]
    try:
        v = np.array([float(t) for t in txt.split()], float)
    except ValueError:
        v = np.array([])
    if v.size != 3 or not np.all(np.isfinite(v)):
        raise URDFError(f"{src}:{node.line}: {what}: {attr}={txt!r} must be three finite numbers")
    # the model parser's plausibility limits (1 km, 10⁴ degrees): beyond them every other command refuses
    # the imported model, so say it here, at the URDF's line
    if attr == "xyz" and what.endswith("origin") and np.max(np.abs(v)) * 1000.0 > MAX_ABS_VALUE["T"]:
        raise URDFError(
            f"{src}:{node.line}: {what}: xyz={txt!r} m is not a plausible origin (a coordinate "
            f"beyond {MAX_ABS_VALUE['T'] / 1000:g} m); URDF lengths are in metres"
        )
    if attr == "rpy" and np.max(np.abs(np.degrees(v))) > MAX_ABS_VALUE["R"]:
        raise URDFError(
            f"{src}:{node.line}: {what}: rpy={txt!r} rad is not a plausible rotation (beyond "
            f"{math.radians(MAX_ABS_VALUE['R']):.4g} rad); URDF angles are in radians"
        )
    if attr == "xyz" and what.endswith("axis") and not np.isfinite(np.linalg.norm(v)):
        raise URDFError(f"{src}:{node.line}: {what}: xyz={txt!r} is not a usable axis direction")
    return v


def _limit(n: _Node, attr: str, src: str, name: str) -> float | None:
    lim = n.find("limit")
    if lim is None or attr not in lim.attrib:
        return None
    try:
        v = float(lim.attrib[attr])
    except ValueError:
        raise URDFError(f"{src}:{lim.line}: joint {name!r} <limit {attr}={lim.attrib[attr]!r}>: not a number") from None
    if math.isnan(v):
        raise URDFError(f'{src}:{lim.line}: joint {name!r} <limit {attr}="nan">: not a number')
    return v


def _joint(n: _Node, src: str) -> URDFJoint:
    name = n.attrib.get("name")
    if not name:
        raise URDFError(f"{src}:{n.line}: a <joint> has no name attribute")
    jtype = n.attrib.get("type", "")
    par, chi = n.find("parent"), n.find("child")
    if par is None or chi is None or "link" not in par.attrib or "link" not in chi.attrib:
        raise URDFError(f"{src}:{n.line}: joint {name!r} needs <parent link=.../> and <child link=.../>")
    org = n.find("origin")
    axis = _floats(n.find("axis"), "xyz", (1.0, 0.0, 0.0), src, f"joint {name!r} axis")
    return URDFJoint(
        name,
        jtype,
        par.attrib["link"],
        chi.attrib["link"],
        _floats(org, "xyz", (0, 0, 0), src, f"joint {name!r} origin"),
        _floats(org, "rpy", (0, 0, 0), src, f"joint {name!r} origin"),
        axis,
        n.find("mimic") is not None,
        n.line,
        n,
        _limit(n, "lower", src, name),
        _limit(n, "upper", src, name),
    )


def read_urdf(path: str | os.PathLike) -> URDFRobot:
    """Parse a URDF and check its tree (unknown links, two parents, cycles).

    Raises
    ------
    URDFError
        Naming file, line and the joint or link.
    """
    src = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise URDFError(f"{src}: URDF file not found") from None
    root = _parse_tree(data, src)
    links = {c.attrib.get("name", ""): c.line for c in root.children if c.tag == "link"}
    joints: dict[str, URDFJoint] = {}
    parent_joint: dict[str, URDFJoint] = {}
    for c in root.children:
        if c.tag != "joint":
            continue
        j = _joint(c, src)
        if j.name in joints:
            raise URDFError(f"{src}:{j.line}: joint {j.name!r} is defined twice (also line {joints[j.name].line})")
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in links:
                raise URDFError(
                    f"{src}:{j.line}: joint {j.name!r}: {role} link {link!r} is not a <link> of "
                    f"the file{_close(link, links)}"
                )
        if j.child in parent_joint:
            raise URDFError(
                f"{src}:{j.line}: link {j.child!r} has two parent joints, {parent_joint[j.child].name!r} "
                f"(line {parent_joint[j.child].line}) and {j.name!r}; a URDF must be a tree"
            )
        joints[j.name] = j
        parent_joint[j.child] = j
    robot = URDFRobot(src, data, root, links, joints, parent_joint)
    _check_cycles(robot)
    return robot


def _close(name: str, names) -> str:
    m = difflib.get_close_matches(name, list(names), n=3)
    return f" (did you mean {', '.join(repr(x) for x in m)}?)" if m else ""


def _check_cycles(robot: URDFRobot) -> None:
    done: set[str] = set()
    for link in robot.links:
        seen: list[str] = []
        cur = link
        while cur in robot.parent_joint and cur not in done:
            if cur in seen:
                loop = seen[seen.index(cur) :]
                names = [robot.parent_joint[x].name for x in loop]
                raise URDFError(
                    f"{robot.path}:{robot.parent_joint[cur].line}: the joints {names} form a cycle "
                    f"(links {loop}); a URDF must be a tree"
                )
            seen.append(cur)
            cur = robot.parent_joint[cur].parent
        done.update(seen)


def _path(robot: URDFRobot, base: str, tip: str) -> list[URDFJoint]:
    """Joints from ``base`` down to ``tip``, unchecked."""
    for what, link in (("--base", base), ("--tip", tip)):
        if link not in robot.links:
            raise URDFError(f"{robot.path}: {what} {link!r} is not a link of the URDF{_close(link, robot.links)}")
    chain: list[URDFJoint] = []
    cur = tip
    while cur != base:
        j = robot.parent_joint.get(cur)
        if j is None:
            path = [x.name for x in reversed(chain)]
            raise URDFError(
                f"{robot.path}: tip {tip!r} is not below base {base!r}: going up from {tip!r} "
                f"(joints {path}) reaches the root link {cur!r}; choose a base among "
                f"{_ancestors(robot, tip)}"
            )
        chain.append(j)
        cur = j.parent
    chain.reverse()
    return chain


def find_chain(robot: URDFRobot, base: str, tip: str) -> list[URDFJoint]:
    """Joints from ``base`` down to ``tip`` (base first).

    Raises
    ------
    URDFError
        Unknown link, tip not below base, or a mimic/floating/planar joint in the chain.
    """
    chain = _path(robot, base, tip)
    for j in chain:
        if j.mimic:
            raise URDFError(
                f"{robot.path}:{j.line}: joint {j.name!r} is a mimic joint; mimic joints are not "
                "supported in a calibration chain (choose a tip above it)"
            )
        if j.type not in _MOVING and j.type != "fixed":
            raise URDFError(
                f"{robot.path}:{j.line}: joint {j.name!r} has type {j.type!r}; only revolute, "
                "continuous, prismatic and fixed joints can be in the chain (floating and planar "
                "joints are not measured joint values)"
            )
        if j.type in _MOVING and np.linalg.norm(j.axis) < 1e-12:
            raise URDFError(f"{robot.path}:{j.line}: joint {j.name!r} has a zero axis")
    if not any(j.type in _MOVING for j in chain):
        raise URDFError(f"{robot.path}: the chain {base!r} → {tip!r} has no moving joint")
    return chain


def _ancestors(robot: URDFRobot, link: str) -> list[str]:
    out, cur = [], link
    while cur in robot.parent_joint:
        cur = robot.parent_joint[cur].parent
        out.append(cur)
    return out


# ---------------------------------------------------------------------------
# import


@dataclass
class ImportedModel:
    """A model built from a robot description.

    Attributes
    ----------
    model : RobotModel
        After the identifiability reduction.
    notes : list of str
        Where each element came from (chain order).
    reduction : Reduction
        What the structural check kept and fixed.
    header : list of str
        Comment lines of the model file (the first holds the export options).
    """

    model: RobotModel
    notes: list[str]
    reduction: Reduction
    header: list[str]
    identify: str = ""

    @property
    def text(self) -> str:
        """The model file (B.1 format, one comment per element)."""
        return format_annotated(self.model, self.notes, self.header)

    def describe_fixed(self) -> list[str]:
        """'name (note)' of each parameter the reduction fixed."""
        note = {e.name: n for e, n in zip(self.model.elements, self.notes)}
        return [f"{n} ({note.get(n, '')})" for n in self.reduction.fixed]


def _moving(chain: Sequence[URDFJoint]) -> list[URDFJoint]:
    return [j for j in chain if j.type in _MOVING]


def _undo(b: ChainBuilder, rots: list[tuple[int, float]], note: str) -> None:
    b.rotations([(k, -a) for k, a in reversed(rots)], note)


def _dh_perturbation(b: ChainBuilder, G: np.ndarray, k_prev: int, k_cur: int, note: str, prio: float) -> None:
    """Four DH-like parameters (Hayati's β instead of d for parallel axes) in joint i−1's aligned frame.

    ``G`` is the transform from that frame to joint i's aligned frame; the
    perturbation frame D has z along axis i−1 and x along the common normal
    to axis i, origin at its foot on axis i−1; all identified values start
    at 0, so the nominal chain is unchanged.
    """
    e = np.eye(3)[k_prev]
    w, p = G[:3, k_cur], G[:3, 3]
    cr = np.cross(e, w)
    parallel = np.linalg.norm(cr) < 1e-6
    if not parallel:
        n = cr / np.linalg.norm(cr)
        # closest points s·e (axis i−1) and p + t·w (axis i)
        A = np.array([[1.0, -(e @ w)], [e @ w, -1.0]])
        s, _ = np.linalg.solve(A, [p @ e, p @ w])
        foot = s * e
    else:
        perp = p - (p @ e) * e
        n = perp / np.linalg.norm(perp) if np.linalg.norm(perp) > 1e-9 else np.eye(3)[(k_prev + 1) % 3]
        foot = np.zeros(3)
    a = float(n @ (p - foot))
    R = np.column_stack([n, np.cross(e, n), e])
    rpy = matrix_to_rpy(R)
    b.xyz(foot, False, f"{note} DH frame origin")
    b.rpy(rpy, False, f"{note} DH frame")
    b.rotation(2, 0.0, True, f"{note} DH theta", prio)
    if not parallel:
        b.translation(2, 0.0, True, f"{note} DH d", prio)
    b.translation(0, a, False, f"{note} DH a (nominal)")
    b.translation(0, 0.0, True, f"{note} DH a", prio)
    b.rotation(0, 0.0, True, f"{note} DH alpha", prio)
    if parallel:
        b.rotation(1, 0.0, True, f"{note} Hayati beta (axes parallel)", prio)
    b.translation(0, -a, False, f"{note} DH a (nominal, back)")
    b.rotations([(k, -x) for k, x in zip((0, 1, 2), rpy)], f"{note} DH frame (back)")
    b.xyz(-foot, False, f"{note} DH frame origin (back)")


def joint_limits_file_units(j: URDFJoint) -> tuple[float | None, float | None]:
    """The URDF ``<limit>`` of a moving joint in deg / mm; (None, None) for none (continuous joints).

    A side beyond the model file's plausibility limit is no limit (±inf);
    limits with lower ≥ upper (some URDFs write 0, 0 for "none") are dropped.
    """
    if j.type == "continuous" or (j.lower is None and j.upper is None):
        return None, None
    conv = math.degrees if _MOVING[j.type] == "R" else (lambda v: v * 1000.0)
    big = MAX_ABS_VALUE[_MOVING[j.type]]
    lo = -math.inf if j.lower is None or abs(conv(j.lower)) > big else conv(j.lower)
    hi = math.inf if j.upper is None or abs(conv(j.upper)) > big else conv(j.upper)
    return (lo, hi) if lo < hi else (None, None)


def _tool_block(b: ChainBuilder, prev_rots, pending, tool_mm, pose: bool, group: str, label: str) -> None:
    b.group = group
    _undo(b, prev_rots, "undo axis alignment of the last joint")
    for f in pending:
        b.origin(f.xyz * 1000.0, f.rpy, f"fixed joint {f.name} origin")
    b.xyz(tool_mm, True, f"{label} in the tip link's frame", 1.0)
    if pose:
        b.rpy((0, 0, 0), True, f"{label.replace('point', 'rotation')} in the tip link's frame", 1.0)
    b.group = ""


def _build_chain(
    chain: Sequence[URDFJoint], tools_mm: Sequence[Sequence[float] | np.ndarray], identify: str, pose: bool
) -> ChainBuilder:
    b = ChainBuilder()
    b.group = "base"
    b.xyz((0, 0, 0), True, "base transform (measurement frame → base link)", 0.0)
    b.rpy((0, 0, 0), True, "base transform (measurement frame → base link)", 0.0)
    b.group = ""
    prev_rots: list[tuple[int, float]] = []
    prev_k, pending, i = 2, [], 0
    for j in chain:
        if j.type == "fixed":
            pending.append(j)
            continue
        prio = 2.0 + i
        k, rots = alignment(j.axis)
        if identify == "dh" and i > 0:
            A_prev = _rots_matrix(prev_rots)
            G = inverse(A_prev)
            for f in pending:
                G = G @ f.origin_mm
            G = G @ j.origin_mm @ _rots_matrix(rots)
            _dh_perturbation(b, G, prev_k, k, j.name, prio)
        _undo(b, prev_rots, "undo axis alignment of the previous joint")
        for f in pending:
            b.origin(f.xyz * 1000.0, f.rpy, f"fixed joint {f.name} origin")
        if identify == "full":
            b.xyz(j.xyz * 1000.0, True, f"{j.name} origin", prio)
            b.rpy(j.rpy, False, f"{j.name} origin")
            for a in range(3):
                b.rotation(a, 0.0, True, f"{j.name} origin rotation correction about {'xyz'[a]}", prio)
        else:
            b.origin(j.xyz * 1000.0, j.rpy, f"{j.name} origin")
        b.rotations(rots, f"{j.name} axis alignment")
        kind = _MOVING[j.type]
        if identify == "joint-offsets":
            (b.rotation if kind == "R" else b.translation)(k, 0.0, True, f"{j.name} zero offset", prio)
        b.joint(kind, k, f"{j.name} ({j.type})", *joint_limits_file_units(j))
        prev_rots, prev_k, pending, i = rots, k, [], i + 1
    if len(tools_mm) == 1:
        _tool_block(b, prev_rots, pending, tools_mm[0], pose, "", "tool point")
    else:
        for t, tool in enumerate(tools_mm, start=1):
            _tool_block(b, prev_rots, pending, tool, pose, f"tool{t}", f"tool point {t}")
    return b


def _rots_matrix(rots: Sequence[tuple[int, float]]) -> np.ndarray:
    T = np.eye(4)
    for k, a in rots:
        T = T @ rot(k, a)
    return T


def check_tools(tools_mm, what: str = "--tool") -> list[np.ndarray]:
    """One tool point (3 floats, mm) or a list of them → list of arrays, checked finite and plausible."""
    arr = np.asarray(tools_mm, float)
    pts = [arr] if arr.ndim == 1 else list(arr)
    if not pts:
        pts = [np.zeros(3)]
    for p in pts:
        if p.shape != (3,) or not np.all(np.isfinite(p)) or np.max(np.abs(p)) > MAX_ABS_VALUE["T"]:
            raise URDFError(
                f"{what} {p.tolist()}: not a plausible tool point: give three finite numbers in mm, "
                f"each within ±{MAX_ABS_VALUE['T']:g} mm (model files hold millimetres)"
            )
    return pts


def import_urdf(
    path: str | os.PathLike,
    base: str,
    tip: str,
    tool_mm: Sequence = (0.0, 0.0, 0.0),
    identify: str = "full",
    measure: str = "position",
    seed: int = 0,
    keep_redundant: bool = False,
) -> ImportedModel:
    """The base→tip chain of a URDF as a B.1 model ready for ``calibrate``.

    Parameters
    ----------
    path : path-like
        An expanded URDF (not xacro).
    base, tip : str
        Link names; ``tip`` must be below ``base``.
    tool_mm : 3 floats, or a list of them
        Tool point in the tip link's frame (mm), identified (start value);
        several points give the tool blocks ``tool1``, ``tool2``, … (model file v2).
    identify : {'full', 'joint-offsets', 'dh'}
        What is identified besides the base transform and the tool (see the
        module docstring); then reduced by :func:`~casadical.modelbuild.reduce_identifiable`.
    measure : {'position', 'pose'}
        The model's measurement line.
    seed : int
        Random configurations of the identifiability check.
    keep_redundant : bool
        Keep every candidate parameter identified (the check still runs and is reported): the check runs
        at the URDF's values, and a URDF that rounds its angles (π as 3.1416) makes exactly redundant
        parameters look independent there and independent ones redundant. ``calibrate`` then fixes the
        redundant ones by its own rank test near the start, or priors (``--prior-rot/--prior-trans``)
        keep them all.
    """
    if identify not in IDENTIFY_MODES:
        raise ValueError(f"--identify {identify!r}: use one of {', '.join(IDENTIFY_MODES)}")
    if measure not in MEASURE_MODES:
        raise ValueError(f"--measure {measure!r}: use one of {', '.join(MEASURE_MODES)}")
    tools = check_tools(tool_mm)
    robot = read_urdf(path)
    chain = find_chain(robot, base, tip)
    pose = measure == "pose"
    b = _build_chain(chain, tools, identify, pose)
    flags = (pose,) * 3 + (True,) * 3
    model, notes, prio = b.build(flags, str(path))
    red = reduce_identifiable(model, prio, pose=pose, seed=seed)
    kept = f"{red.rank} of {model.n_params} parameters identified"
    if keep_redundant:
        kept = f"rank {red.rank} of {model.n_params}; all {model.n_params} kept identified (--keep-redundant)"
        red = replace(red, model=model, kept=list(model.names), fixed=[])
    header = [
        f"urdf: base={header_value(base)} tip={header_value(tip)} base-block=6 identify={identify} measure={measure}",
        f"imported by casadical import-urdf from {Path(path).name} ({base} -> {tip}); lengths mm, angles deg",
        f"structural identifiability: {kept}",
    ]
    return ImportedModel(red.model, notes, red, header, identify)


# ---------------------------------------------------------------------------
# export


def _chain_links(chain: Sequence[URDFJoint]):
    """Per moving joint: (joint, fixed joints before it); and the fixed joints after the last."""
    out, pending = [], []
    for j in chain:
        if j.type == "fixed":
            pending.append(j)
        else:
            out.append((j, pending))
            pending = []
    return out, pending


def _product(js: Sequence[URDFJoint]) -> np.ndarray:
    T = np.eye(4)
    for f in js:
        T = T @ f.origin_mm
    return T


def calibrated_origins(
    robot: URDFRobot, model: RobotModel, eta: Sequence[float] | np.ndarray, base: str, tip: str, n_base: int = 6
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """New origins (4×4, mm) of the chain's moving joints, the base transform and the tool transform.

    Joint i's origin becomes ``T_fixed⁻¹ · A_{i−1} · C_i · A_iᵀ``: C_i is the
    product of the model's constant elements between joints i−1 and i at
    ``eta``, A the axis alignments, T_fixed the fixed joints before joint i
    (which keep their origins).
    """
    chain = find_chain(robot, base, tip)
    moving, tail = _chain_links(chain)
    if len(moving) != model.n_joints:
        raise URDFError(
            f"{model.source}: the model has {model.n_joints} joints but the template's chain "
            f"{base!r} → {tip!r} has {len(moving)} moving joints; use the template the model "
            "was imported from"
        )
    for (j, _), mj in zip(moving, model.joints):
        k, _ = alignment(j.axis)
        if mj.kind != _MOVING[j.type] or mj.axis_index != k:
            raise URDFError(
                f"{model.source}: joint {j.name!r} of the template is {j.type} about axis "
                f"{j.axis.tolist()} but the model's joint {mj.name} is "
                f"{'revolute' if mj.kind == 'R' else 'prismatic'} about {mj.axis.lower()}; "
                "use the template the model was imported from"
            )
    values = dict(zip(model.names, np.asarray(eta, float)))
    base_els, segs, tool_els = segments(model, n_base)
    B = segment_matrix(base_els, values)
    A_prev = np.eye(4)
    origins = {}
    for (j, fixed), seg in zip(moving, segs):
        _, rots = alignment(j.axis)
        A = _rots_matrix(rots)
        origins[j.name] = inverse(_product(fixed)) @ A_prev @ segment_matrix(seg, values) @ inverse(A)
        A_prev = A
    tool = inverse(_product(tail)) @ A_prev @ segment_matrix(tool_els, values)
    return origins, B, tool


def _fmt(v: float) -> str:
    v = float(v)
    return "0" if abs(v) < 1e-15 else repr(v)  # below 1e-15 m / rad is rounding noise of the products


def _origin_attrs(T_mm: np.ndarray, old: URDFJoint | None = None) -> dict[str, str]:
    """xyz (m) and rpy strings of a transform; the old strings are kept where the values did not change."""
    xyz = T_mm[:3, 3] / 1000.0
    rpy = rpy_near(T_mm[:3, :3], old.rpy if old is not None else None)  # reads like the template's
    out = {"xyz": " ".join(_fmt(v) for v in xyz), "rpy": " ".join(_fmt(v) for v in rpy)}
    org = old.node.find("origin") if old is not None else None
    if org is not None:
        assert old is not None  # org comes from old
        if "xyz" in org.attrib and np.max(np.abs(old.xyz - xyz)) < 1e-15:
            out["xyz"] = org.attrib["xyz"]
        if "rpy" in org.attrib and np.max(np.abs(rpy_matrix(old.rpy)[:3, :3] - T_mm[:3, :3])) < 1e-15:
            out["rpy"] = org.attrib["rpy"]
    return out


def _tag_end(data: bytes, start: int) -> int:
    """Offset of the '>' closing the start tag at ``start`` (quotes respected)."""
    q = None
    for i in range(start, len(data)):
        ch = data[i : i + 1]
        if q:
            if ch == q:
                q = None
        elif ch in (b'"', b"'"):
            q = ch
        elif ch == b">":
            return i
    raise URDFError("unterminated tag")


def _patched_tag(tag: bytes, attrs: dict[str, str]) -> bytes:
    for k, v in attrs.items():
        pat = re.compile(rb"(\s" + k.encode() + rb"\s*=\s*)(\"[^\"]*\"|'[^']*')")
        if pat.search(tag):
            tag = pat.sub(lambda m: m.group(1) + b'"' + v.encode() + b'"', tag, count=1)
        else:
            end = len(tag) - (2 if tag.endswith(b"/>") else 1)
            tag = tag[:end].rstrip() + f' {k}="{v}"'.encode() + tag[end:]
    return tag


def _indent_of(data: bytes, offset: int) -> bytes:
    line_start = data.rfind(b"\n", 0, offset) + 1
    m = re.match(rb"[ \t]*", data[line_start:offset])
    assert m is not None  # matches the empty string at least
    return m.group(0)


def _joint_xml(name: str, parent: str, child: str, new_link: str, T_mm: np.ndarray, ind: bytes, step: bytes) -> bytes:
    a = _origin_attrs(T_mm)
    lines = [
        f'<link name="{new_link}"/>',
        f'<joint name="{name}" type="fixed">',
        f'{step.decode()}<parent link="{parent}"/>',
        f'{step.decode()}<child link="{child}"/>',
        f'{step.decode()}<origin xyz="{a["xyz"]}" rpy="{a["rpy"]}"/>',
        "</joint>",
    ]
    return b"".join(ind + ln.encode() + b"\n" for ln in lines)


def export_urdf(
    template: str | os.PathLike,
    model: RobotModel,
    eta: Sequence[float] | np.ndarray,
    base: str,
    tip: str,
    n_base: int = 6,
    include_base: bool = True,
    include_tool: bool = True,
) -> str:
    """The template URDF with calibrated joint origins, tool and base joints.

    Only the ``xyz``/``rpy`` attributes of the chain's moving joints'
    ``<origin>`` elements change (an ``<origin>`` is added to a joint that has
    none); joint axes stay as they are (the model's alignment rotations keep
    them fixed in the child frame, so the calibrated rotation is all in the
    origin). ``calibrated_tool_joint``/``calibrated_tool`` (the tool point,
    and with pose data its rotation, in the tip link; with several tool blocks, one per target,
    ``calibrated_tool_k_joint``/``calibrated_tool_k`` for each, k = 1, 2, …) and, unless
    ``include_base`` is False, ``calibrated_base_joint`` from a new root
    ``measurement_frame`` to the template's root link are inserted before
    ``</robot>``.
    """
    robot = read_urdf(template)
    frames = tool_frames(robot, model, eta, base, tip, n_base)
    (_, origins, B, tool) = frames[0]
    for link in (BASE_LINK, TOOL_LINK, *(f[0] for f in frames)):
        if link in robot.links:
            raise URDFError(
                f"{robot.path}:{robot.links[link]}: the template already has a link {link!r} "
                "(an exported URDF?); export from the original template"
            )
    data = robot.data
    patches: list[tuple[int, int, bytes]] = []
    for name, T in origins.items():
        j = robot.joints[name]
        org = j.node.find("origin")
        attrs = _origin_attrs(T, j)
        if org is not None:
            end = _tag_end(data, org.start) + 1
            patches.append((org.start, end, _patched_tag(data[org.start : end], attrs)))
        else:
            end = _tag_end(data, j.node.start) + 1
            ind = _indent_of(data, j.node.start)
            a = _origin_attrs(T)
            patches.append((end, end, f'\n{ind.decode()}  <origin xyz="{a["xyz"]}" rpy="{a["rpy"]}"/>'.encode()))
    close = data.rfind(b"</robot")
    first = next((c for c in robot.root.children), None)
    ind = _indent_of(data, first.start) if first is not None else b"  "
    step = ind if ind else b"  "
    added = b""
    if include_tool:  # one calibrated_tool frame, or calibrated_tool_k per tool block (target)
        for link, _, _, T in frames:
            added += _joint_xml(f"{link}_joint", tip, link, link, T, ind, step)
    if include_base and n_base:
        roots = robot.root_links
        root_link = roots[0]
        path = _path(robot, root_link, base)
        moving = [j.name for j in path if j.type != "fixed"]
        if moving:
            raise URDFError(
                f"{robot.path}: between the root link {root_link!r} and --base {base!r} there are "
                f"moving joints {moving}; the base transform cannot be attached to the root "
                "(export without it and keep the placement: see base_placement)"
            )
        T_root = B @ inverse(_product(path))
        added += _joint_xml(BASE_JOINT, BASE_LINK, root_link, BASE_LINK, T_root, ind, step)
    if added:
        line_start = data.rfind(b"\n", 0, close) + 1
        at = line_start if not data[line_start:close].strip() else close
        patches.append((at, at, added))
    out = bytearray()
    pos = 0
    for s, e, rep in sorted(patches, key=lambda x: x[0]):
        out += data[pos:s] + rep
        pos = e
    out += data[pos:]
    return out.decode("utf-8")


def tool_frames(
    robot: URDFRobot, model: RobotModel, eta: Sequence[float] | np.ndarray, base: str, tip: str, n_base: int = 6
) -> list[tuple[str, dict[str, np.ndarray], np.ndarray, np.ndarray]]:
    """Per tool block: (its link name, the joint origins, base and tool transforms of :func:`calibrated_origins`).

    One tool block: ``calibrated_tool``; several (one per target): ``calibrated_tool_1``, ``calibrated_tool_2``,
    … with the chain of each (the same: the tool blocks share every other element).
    """
    tools = model.tool_groups
    if len(tools) <= 1:
        return [(TOOL_LINK, *calibrated_origins(robot, model, eta, base, tip, n_base))]
    eta = np.asarray(eta, float)
    out = []
    for k, g in enumerate(tools, start=1):
        sub, idx = model.single_tool(g)
        out.append((f"{TOOL_LINK}_{k}", *calibrated_origins(robot, sub, eta[idx], base, tip, n_base)))
    return out


def base_attachable(template: str | os.PathLike, base: str) -> list[str]:
    """Moving joints between the template's root link and ``base`` ([]: calibrated_base_joint can be added)."""
    robot = read_urdf(template)
    return [j.name for j in _path(robot, robot.root_links[0], base) if j.type != "fixed"]


def base_placement(
    template: str | os.PathLike,
    model: RobotModel,
    eta: Sequence[float] | np.ndarray,
    base: str,
    tip: str,
    n_base: int = 6,
) -> np.ndarray:
    """The calibrated placement of the ``base`` link in the measurement frame (4×4, mm).

    Composed with forward kinematics from ``base`` of the exported URDF it
    reproduces the calibrated model: only that composition is identified,
    and the base transform also carries the first joint's origin error
    (its origin parameters are fixed by the reduction), so dropping it
    loses what was identified.
    """
    return tool_frames(read_urdf(template), model, eta, base, tip, n_base)[0][2]


def urdf_options(model_text: str) -> dict[str, str]:
    """The ``! urdf: ...`` options of a model file written by :func:`import_urdf` ({} if none)."""
    from .modelbuild import header_options

    return header_options(model_text, "urdf")

"""Denavit–Hartenberg tables in and out.

A table (CSV) has one row per joint, base to tool, with the columns
``a_mm, alpha_deg, d_mm, theta_offset_deg, type`` (``type``: ``revolute`` or
``prismatic``). Conventions:

- ``standard`` (Denavit–Hartenberg): row i is Rz(θᵢ + qᵢ)·Tz(dᵢ)·Tx(aᵢ)·Rx(αᵢ)
  (prismatic: Rz(θᵢ)·Tz(dᵢ + qᵢ)·Tx(aᵢ)·Rx(αᵢ));
- ``modified`` (Craig): row i holds αᵢ₋₁, aᵢ₋₁, dᵢ, θᵢ and is
  Rx(αᵢ₋₁)·Tx(aᵢ₋₁)·Rz(θᵢ + qᵢ)·Tz(dᵢ).

:func:`import_dh` writes the table as a B.1 model with a base transform
(measurement frame → DH frame 0) and a tool point identified, and the DH
parameters identified (``dh``; Hayati's β added where consecutive axes are
parallel) or only the joint offsets (``joint-offsets``), reduced to an
identifiable set. :func:`export_dh` goes back: it finds the joint axes of any
model (at q = 0) and constructs DH frames on them; the base transform and the
tool (in the last DH frame) go to a second small table, since a DH table alone
cannot hold them. A joint whose axis is nearly, but not exactly, parallel to
the previous one has its common normal far away (the known DH singularity,
which Hayati's β avoids); that is an error naming the joint.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from .model import MAX_ABS_VALUE, ModelError, RobotModel, cell_float
from .modelbuild import (
    ChainBuilder,
    header_options,
    inverse,
    matrix_to_rpy,
    reduce_identifiable,
    rot,
    segment_matrix,
    segments,
    trans,
)
from .urdf import ImportedModel

__all__ = [
    "DHError",
    "DHRow",
    "CONVENTIONS",
    "COLUMNS",
    "FRAME_COLUMNS",
    "read_dh_table",
    "dh_model",
    "import_dh",
    "export_dh",
    "dh_fk",
    "read_frames",
    "MAX_OFFSET_MM",
]

CONVENTIONS = ("standard", "modified")
COLUMNS = ["a_mm", "alpha_deg", "d_mm", "theta_offset_deg", "type"]
FRAME_COLUMNS = ["frame", "x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"]
#: a common normal farther than this from the previous frame means "nearly parallel axes": not writable as DH
MAX_OFFSET_MM = 1.0e4
_PARALLEL = 1e-9  # |z_i × z_{i+1}| below this: exactly parallel (d chosen 0)


class DHError(ModelError):
    """A DH table is malformed, or a model cannot be written as one; the message names row/joint."""


@dataclass(frozen=True)
class DHRow:
    """One joint: a, d in mm; alpha, theta in rad; type 'revolute' or 'prismatic'.

    ``lower``/``upper`` are the joint limits in file units (deg or mm) from the
    optional columns of the same names (None where absent or empty).
    """

    a: float
    alpha: float
    d: float
    theta: float
    type: str = "revolute"
    lower: float | None = None
    upper: float | None = None


# ---------------------------------------------------------------------------
# reading


def _cells(path: str | os.PathLike, columns: Sequence[str], what: str) -> tuple[list[dict[str, str]], list[int]]:
    src = str(path)
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise DHError(f"{src}: {what} not found") from None
    rows = list(csv.reader(text.splitlines()))
    lines = [i + 1 for i, r in enumerate(rows) if any(c.strip() for c in r)]
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise DHError(f"{src}: empty file; expected a header row {','.join(columns)}")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise DHError(
            f"{src}:{lines[0]}: missing column(s) {missing}; the header must hold {','.join(columns)} "
            "(lengths in mm, angles in degrees)"
        )
    out = []
    for r, ln in zip(rows[1:], lines[1:]):
        if len(r) < len(header):
            raise DHError(f"{src}:{ln}: has {len(r)} cells, the header has {len(header)}")
        out.append({h: c.strip() for h, c in zip(header, r)})
    return out, lines[1:]


def _num(cell: str, src: str, ln: int, col: str) -> float:
    v = cell_float(cell, f"{src}:{ln}, column {col}", DHError)
    # the model parser's plausibility limits: a model beyond them is refused by every other command
    big = MAX_ABS_VALUE["R" if col.endswith("_deg") else "T"]
    if abs(v) > big:
        raise DHError(
            f"{src}:{ln}, column {col}: {v:g} is not plausible (|value| > {big:g} "
            f"{'degrees' if col.endswith('_deg') else 'mm'}); the table holds mm and degrees"
        )
    return v


def _limits(c: dict[str, str], t: str, src: str, ln: int) -> tuple[float | None, float | None]:
    """Optional ``lower``/``upper`` cells (deg for revolute, mm for prismatic joints; empty: none)."""
    out: list[float | None] = []
    for col in ("lower", "upper"):
        cell = c.get(col, "").strip()
        if not cell:
            out.append(None)
            continue
        v = cell_float(cell, f"{src}:{ln}, column {col}", DHError, finite=False)
        if v != v:
            raise DHError(f"{src}:{ln}, column {col}: {cell!r} is not a number")
        big = MAX_ABS_VALUE["R" if t == "revolute" else "T"]
        if math.isfinite(v) and abs(v) > big:
            raise DHError(
                f"{src}:{ln}, column {col}: {v:g} is not a plausible joint limit (|value| > {big:g} "
                f"{'degrees' if t == 'revolute' else 'mm'}); leave the cell empty for no limit"
            )
        out.append(v)
    lo, hi = out
    if lo is not None and hi is not None and not lo < hi:
        raise DHError(f"{src}:{ln}, columns lower/upper: the lower limit {lo:g} must be below the upper {hi:g}")
    return lo, hi


def read_dh_table(path: str | os.PathLike) -> list[DHRow]:
    """Rows of a DH table CSV (columns :data:`COLUMNS`), angles converted to rad."""
    cells, lines = _cells(path, COLUMNS, "DH table")
    if not cells:
        raise DHError(f"{path}: the table has no joint rows")
    rows = []
    for c, ln in zip(cells, lines):
        t = c["type"].lower()
        if t not in ("revolute", "prismatic"):
            raise DHError(f"{path}:{ln}, column type: {c['type']!r}: use revolute or prismatic")
        v = {k: _num(c[k], str(path), ln, k) for k in COLUMNS[:4]}
        rows.append(
            DHRow(
                v["a_mm"],
                math.radians(v["alpha_deg"]),
                v["d_mm"],
                math.radians(v["theta_offset_deg"]),
                t,
                *_limits(c, t, str(path), ln),
            )
        )
    return rows


def read_frames(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{'base': (xyz mm, rpy rad), 'tool': ...}`` from a frames CSV written by :func:`export_dh`."""
    cells, lines = _cells(path, FRAME_COLUMNS, "frames table")
    out = {}
    for c, ln in zip(cells, lines):
        name = c["frame"].lower()
        if name not in ("base", "tool"):
            raise DHError(f"{path}:{ln}, column frame: {c['frame']!r}: use base or tool")
        v = [_num(c[k], str(path), ln, k) for k in FRAME_COLUMNS[1:]]
        out[name] = (np.array(v[:3]), np.radians(v[3:]))
    return out


# ---------------------------------------------------------------------------
# import


def _row_elements(
    b: ChainBuilder,
    row: DHRow,
    i: int,
    n: int,
    convention: str,
    identify: str,
    parallel_next: bool,
    parallel_prev: bool,
) -> None:
    dh = identify == "dh"
    prio = 2.0 + i
    rev = row.type == "revolute"
    note = f"row {i + 1}"
    theta_id, d_id = (rev, not rev) if identify == "joint-offsets" else (dh, dh)

    def theta_d():  # Rz(theta) Tz(d), the joint variable after its own offset
        b.rotation(2, row.theta, theta_id, f"{note} theta offset", prio, skip_zero=False)
        if rev:
            b.joint("R", 2, f"joint {i + 1} ({row.type})", row.lower, row.upper)
        b.translation(2, row.d, d_id, f"{note} d", prio, skip_zero=False)
        if not rev:
            b.joint("T", 2, f"joint {i + 1} ({row.type})", row.lower, row.upper)

    if convention == "standard":
        theta_d()
        b.translation(0, row.a, dh, f"{note} a", prio, skip_zero=False)
        b.rotation(0, row.alpha, dh, f"{note} alpha", prio, skip_zero=False)
        if dh and parallel_next:
            b.rotation(1, 0.0, True, f"{note} Hayati beta (axes {i + 1} and {i + 2} parallel)", prio)
    else:
        b.rotation(0, row.alpha, dh, f"{note} alpha", prio, skip_zero=False)
        b.translation(0, row.a, dh, f"{note} a", prio, skip_zero=False)
        if dh and parallel_prev:
            b.rotation(1, 0.0, True, f"{note} Hayati beta (axes {i} and {i + 1} parallel)", prio)
        theta_d()


def _is_parallel(alpha: float) -> bool:
    return abs(math.sin(alpha)) < 1e-12


def dh_model(
    rows: Sequence[DHRow],
    convention: str = "standard",
    tool_mm: Sequence | np.ndarray = (0, 0, 0),
    identify: str = "dh",
    measure: str = "position",
    base: tuple | None = None,
    tool_rpy: Sequence[float] | np.ndarray = (0, 0, 0),
    source: str = "<dh>",
    seed: int = 0,
) -> ImportedModel:
    """A B.1 model of a DH chain with base transform and tool point (see the module docstring).

    ``base`` is (xyz mm, rpy rad) start values of the base transform (default identity);
    ``tool_mm`` one point or a list of them (several: tool blocks ``tool1``, ``tool2``, …).
    """
    from .urdf import check_tools

    tools = check_tools(tool_mm)
    if convention not in CONVENTIONS:
        raise ValueError(f"--convention {convention!r}: use standard or modified")
    if identify not in ("dh", "joint-offsets"):
        raise ValueError(f"--identify {identify!r}: use dh or joint-offsets for a DH table")
    pose = measure == "pose"
    b = ChainBuilder()
    bxyz, brpy = base if base is not None else (np.zeros(3), np.zeros(3))
    b.group = "base"
    b.xyz(bxyz, True, "base transform (measurement frame -> DH frame 0)", 0.0)
    b.rpy(brpy, True, "base transform (measurement frame -> DH frame 0)", 0.0)
    b.group = ""
    n = len(rows)
    for i, r in enumerate(rows):
        par_next = i + 1 < n and _is_parallel(r.alpha) if convention == "standard" else False
        par_prev = i > 0 and _is_parallel(r.alpha) if convention == "modified" else False
        _row_elements(b, r, i, n, convention, identify, par_next, par_prev)
    last = max(k for k, term in enumerate(b.terms) if term.mode == "A")
    post, b.terms = b.terms[last + 1 :], b.terms[: last + 1]  # the last row after its joint: in each tool block
    for t, tool in enumerate(tools, start=1):
        b.group = f"tool{t}" if len(tools) > 1 else ""
        label = f" {t}" if len(tools) > 1 else ""
        b.terms.extend(replace(term, group=b.group) for term in post)
        b.xyz(tool, True, f"tool point{label} in the last DH frame", 1.0)
        if pose:
            b.rpy(tool_rpy, True, f"tool rotation{label} in the last DH frame", 1.0)
        else:  # positions cannot identify it, but the last frame keeps its orientation (known; zero: left out)
            b.rpy(tool_rpy, False, f"tool rotation{label} in the last DH frame (known: position data)", 1.0)
    b.group = ""
    model, notes, prio = b.build((pose,) * 3 + (True,) * 3, source)
    red = reduce_identifiable(model, prio, pose=pose, seed=seed)
    header = [
        f"dh: convention={convention} base-block=6 identify={identify} measure={measure}",
        f"imported by casadical import-dh from {Path(source).name}; lengths mm, angles deg",
        f"structural identifiability: {red.rank} of {model.n_params} parameters identified",
    ]
    return ImportedModel(red.model, notes, red, header, identify)


def import_dh(
    path: str | os.PathLike,
    convention: str = "standard",
    tool_mm: Sequence | None = None,
    identify: str = "dh",
    measure: str = "position",
    frames: str | os.PathLike | None = None,
    seed: int = 0,
) -> ImportedModel:
    """:func:`dh_model` of a table file; ``frames`` (from :func:`export_dh`) gives base and tool start values.

    A ``tool_mm`` given with ``frames`` replaces the frames file's tool point (the one tool point, or with
    a list the tool points; the frames' tool rotation stays the start of an identified tool rotation).
    """
    rows = read_dh_table(path)
    fr = read_frames(frames) if frames else {}
    tool = fr.get("tool", (np.zeros(3), np.zeros(3)))
    tool_xyz = tool[0] if tool_mm is None else tool_mm
    return dh_model(rows, convention, tool_xyz, identify, measure, fr.get("base"), tool[1], str(path), seed)


# ---------------------------------------------------------------------------
# forward kinematics of a table (numpy; used to check export_dh)


def dh_fk(rows: Sequence[DHRow], q: Sequence[float] | np.ndarray, convention: str = "standard") -> np.ndarray:
    """4×4 (mm) of the last DH frame for joint values ``q`` (rad / mm)."""
    T = np.eye(4)
    for r, qi in zip(rows, q):
        th = r.theta + (qi if r.type == "revolute" else 0.0)
        d = r.d + (qi if r.type == "prismatic" else 0.0)
        if convention == "standard":
            T = T @ rot(2, th) @ trans([0, 0, d]) @ trans([r.a, 0, 0]) @ rot(0, r.alpha)
        else:
            T = T @ rot(0, r.alpha) @ trans([r.a, 0, 0]) @ rot(2, th) @ trans([0, 0, d])
    return T


# ---------------------------------------------------------------------------
# export


def _axes(model: RobotModel, eta: Sequence[float] | np.ndarray, n_base: int):
    """Base transform, per joint (point, direction) at q = 0 after the base, and the tool end frame."""
    values = dict(zip(model.names, np.asarray(eta, float)))
    base_els, segs, tool_els = segments(model, n_base)
    W = np.eye(4)
    lines = []
    for seg, j in zip(segs, model.joints):
        W = W @ segment_matrix(seg, values)
        lines.append((W[:3, 3].copy(), W[:3, j.axis_index].copy()))
    return segment_matrix(base_els, values), lines, W @ segment_matrix(tool_els, values)


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


def _perp(v: np.ndarray, z: np.ndarray) -> np.ndarray:
    return v - (v @ z) * z


def _normal(o1, z1, o2, z2, joint: str, prev: str):
    """Common normal of two axes: (foot on axis 1, foot on axis 2, direction) or None if parallel."""
    c = np.cross(z1, z2)
    if np.linalg.norm(c) < _PARALLEL:
        return None
    A = np.array([[z1 @ z1, -(z1 @ z2)], [z1 @ z2, -(z2 @ z2)]])
    s, t = np.linalg.solve(A, [(o2 - o1) @ z1, (o2 - o1) @ z2])
    f1, f2 = o1 + s * z1, o2 + t * z2
    if max(abs(s), abs(t)) > MAX_OFFSET_MM:
        ang = math.degrees(math.asin(min(1.0, float(np.linalg.norm(c)))))
        raise DHError(
            f"joint {joint} cannot be written as DH: its axis is {ang:.3g}° from parallel to the axis "
            f"of joint {prev}, so their common normal is {max(abs(s), abs(t)):.3g} mm away (more than "
            f"{MAX_OFFSET_MM:g} mm); DH cannot hold nearly parallel axes (Hayati's β can): keep the "
            "B.1 model file or use export-urdf"
        )
    return f1, f2, c / np.linalg.norm(c)


def _angle(u: np.ndarray, v: np.ndarray, about: np.ndarray) -> float:
    return math.atan2(float(np.cross(u, v) @ about), float(u @ v))


def _frame(o, x, z) -> np.ndarray:
    F = np.eye(4)
    F[:3, 0], F[:3, 1], F[:3, 2], F[:3, 3] = x, np.cross(z, x), z, o
    return F


def _frames_standard(lines, tip: np.ndarray, names: list[str]) -> list[tuple]:
    """DH frames 0..n: frame j−1 has z along axis j, origin on it; frame n at the tool point."""
    p0, z0 = lines[0]
    o0 = p0 + ((-p0) @ z0) * z0
    x0 = _unit(_perp(np.array([1.0, 0, 0]), z0))
    frames = [(o0, x0 if x0 is not None else _unit(_perp(np.array([0, 1.0, 0]), z0)), z0)]
    for j in range(1, len(lines)):
        o, x, z = frames[-1]
        pj, zj = lines[j]
        nrm = _normal(o, z, pj, zj, names[j], names[j - 1])
        if nrm is not None:
            frames.append((nrm[1], nrm[2], zj))
        else:  # parallel: d = 0, x towards the next axis
            xn = _unit(_perp(pj - o, z))
            frames.append((pj + ((o - pj) @ zj) * zj, xn if xn is not None else x, zj))
    # frame n is frame n−1 turned by joint n (a = d = alpha = theta = 0 in the last row): the tool point
    # stays in the frames file, so import-dh --frames --tool replaces it (folding it into the last row
    # made a re-import's --tool a second tool)
    frames.append(frames[-1])
    return frames


def _frames_modified(lines, tip: np.ndarray, names: list[str]) -> list[tuple]:
    """Craig frames 1..n: frame j has z along axis j, x along the normal to axis j+1 (to the tool for j = n)."""
    p0, z0 = lines[0]
    hit = p0 + ((-p0) @ z0) * z0  # where the previous normal meets axis j
    frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for j, (pj, zj) in enumerate(lines):
        if j + 1 < len(lines):
            pn, zn = lines[j + 1]
            nrm = _normal(pj, zj, pn, zn, names[j + 1], names[j])
            if nrm is not None:
                o, nxt, x = nrm[0], nrm[1], nrm[2]
            else:
                o = hit  # parallel: d = 0
                x = _unit(_perp(pn - o, zj))
                x = x if x is not None else (frames[-1][1] if frames else _unit(_perp(np.array([1.0, 0, 0]), zj)))
                nxt = pn + ((o - pn) @ zn) * zn
        else:
            o = pj + ((tip - pj) @ zj) * zj
            x = _unit(tip - o)
            x = x if x is not None else (frames[-1][1] if frames else _unit(_perp(np.array([1.0, 0, 0]), zj)))
            nxt = None
        if x is None:
            x = _unit(_perp(np.array([0, 1.0, 0]), zj))
        if np.linalg.norm(o - hit) > MAX_OFFSET_MM:
            raise DHError(
                f"joint {names[j]} cannot be written as DH: its frame is {np.linalg.norm(o - hit):.3g} mm "
                "along its axis from the previous common normal (nearly parallel axes)"
            )
        frames.append((o, x, zj))
        hit = nxt
    return frames


def _rows(frames, kinds: list[str], convention: str) -> list[DHRow]:
    rows = []
    if convention == "standard":
        for j in range(1, len(frames)):
            (o0, x0, z0), (o1, x1, z1) = frames[j - 1], frames[j]
            rows.append(
                DHRow(
                    float((o1 - o0) @ x1), _angle(z0, z1, x1), float((o1 - o0) @ z0), _angle(x0, x1, z0), kinds[j - 1]
                )
            )
    else:
        rows.append(DHRow(0.0, 0.0, 0.0, 0.0, kinds[0]))
        for j in range(1, len(frames)):
            (o0, x0, z0), (o1, x1, z1) = frames[j - 1], frames[j]
            rows.append(
                DHRow(float((o1 - o0) @ x0), _angle(z0, z1, x0), float((o1 - o0) @ z1), _angle(x0, x1, z1), kinds[j])
            )
    return rows


def export_dh(
    model: RobotModel,
    eta: Sequence[float] | np.ndarray | None = None,
    convention: str = "standard",
    n_base: int = 0,
    check_poses: int = 50,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A DH table (columns :data:`COLUMNS`) and the base/tool frames (:data:`FRAME_COLUMNS`) of a model.

    Parameters
    ----------
    model : RobotModel
    eta : array, optional
        Parameters (internal units); default the model's values.
    convention : {'standard', 'modified'}
    n_base : int
        Leading elements that form the base transform (6 for imported models).
    check_poses : int
        Random configurations on which table + frames must reproduce the model's FK (1e-6 mm).

    Raises
    ------
    DHError
        Naming the joint whose axis is nearly parallel to the previous one.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"--convention {convention!r}: use standard or modified")
    eta = model.eta_nominal if eta is None else np.asarray(eta, float)
    B, lines, end = _axes(model, eta, n_base)
    names = [f"{i + 1} ({e.name})" for i, e in enumerate(model.joints)]
    kinds = ["revolute" if e.kind == "R" else "prismatic" for e in model.joints]
    frames = (_frames_standard if convention == "standard" else _frames_modified)(lines, end[:3, 3], names)
    rows = _rows(frames, kinds, convention)
    F0 = _frame(*frames[0])
    base = B @ F0
    tool = inverse(_frame(*frames[-1])) @ end
    _check(model, eta, rows, convention, base, tool, check_poses)
    table = pd.DataFrame(
        [
            {
                "a_mm": r.a,
                "alpha_deg": math.degrees(r.alpha),
                "d_mm": r.d,
                "theta_offset_deg": math.degrees(r.theta),
                "type": r.type,
            }
            for r in rows
        ]
    )
    lim = model.joint_limits_file_units
    if lim is not None:  # import-dh's optional columns; a side without a limit is left empty
        table["lower"] = [None if not np.isfinite(v) else v for v in lim[:, 0]]
        table["upper"] = [None if not np.isfinite(v) else v for v in lim[:, 1]]
    fr = []
    for name, T in (("base", base), ("tool", tool)):
        rpy = np.degrees(matrix_to_rpy(T))
        fr.append(
            {
                "frame": name,
                "x_mm": T[0, 3],
                "y_mm": T[1, 3],
                "z_mm": T[2, 3],
                "roll_deg": rpy[0],
                "pitch_deg": rpy[1],
                "yaw_deg": rpy[2],
            }
        )
    return table, pd.DataFrame(fr, columns=FRAME_COLUMNS)


def _check(model, eta, rows, convention, base, tool, M: int) -> None:
    from .kinematics import Kinematics

    rng = np.random.default_rng(0)
    Q = np.column_stack(
        [rng.uniform(-math.pi, math.pi, M) if e.kind == "R" else rng.uniform(-300, 300, M) for e in model.joints]
    )
    T = Kinematics(model).fk_batch(eta, Q)
    err = max(float(np.abs(base @ dh_fk(rows, q, convention) @ tool - T[m]).max()) for m, q in enumerate(Q))
    if err > 1e-6:  # pragma: no cover - a construction error, not a user error
        raise DHError(f"{model.source}: internal error: the DH table differs from the model by {err:.3g} mm")


def dh_options(model_text: str) -> dict[str, str]:
    """The ``! dh:`` (or ``! urdf:``) options of a model file (the base-block size)."""
    return header_options(model_text, "dh") or header_options(model_text, "urdf")

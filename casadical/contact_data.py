"""Measurement CSVs with socket (``point``) and plane (``plane``) rows, alone or mixed with measured points.

The conventions of :mod:`casadical.data` (a header row, joint columns ``q1..qn`` or the model's joint names
in deg/mm, errors naming file, row and column), plus two label columns:

- ``point``: a non-empty cell makes the row a **socket row**: the tool tip was in the socket of that
  label (all rows of one label: one unknown location);
- ``plane``: a non-empty cell makes the row a **plane row**: the tip touched the plane of that label.

A row with both cells empty is a **measured row** (``x, y, z`` in mm, optional ``r11..r33``): the
tracker poses of a mixed set. A socket or plane row has no measured position: its ``x, y, z`` cells (and
``r11..r33``) are empty. ``sigma_pos_mm`` is, on a socket row, the σ of the tip's offset from the socket's
centre per axis; on a plane row, the σ of its offset along the normal; on a measured row, the σ of x, y,
z as in :mod:`casadical.data` (per-axis ``sigma_x_mm…`` columns are for measured rows only). Without
``sigma_pos_mm`` the contact rows have unit weight (σ = 1 mm).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .data import (
    _ROT_COLS,
    DataError,
    Measurements,
    _cell_number,
    _check_rotations,
    _csv_rows,
    _header,
    _numbers,
    _pose_label,
    _sigma_columns,
    load_measurements,
)
from .model import RobotModel, echo
from .observations.contacts import ContactGroup

__all__ = [
    "ContactData",
    "ContactMeasurements",
    "has_contact_columns",
    "load_contacts",
    "load_calibration_data",
    "setup_residuals",
]

#: the label columns of contact rows
LABEL_COLUMNS = ("point", "plane")


@dataclass
class ContactData:
    """The contact rows of a file: socket groups and plane groups, in the order their labels first appear."""

    points: list[ContactGroup] = field(default_factory=list)
    planes: list[ContactGroup] = field(default_factory=list)
    source: str = "<data>"


@dataclass
class ContactMeasurements(Measurements):
    """The measured rows of a file (M may be 0) and its contact rows (:attr:`contacts`)."""

    contacts: ContactData = field(default_factory=ContactData)


def has_contact_columns(path: str | os.PathLike) -> bool:
    """True when the CSV's header has a ``point`` or ``plane`` column (read with :func:`load_contacts`)."""
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            for line in f:
                if line.strip():
                    return any(h.strip().lower() in LABEL_COLUMNS for h in line.split(","))
    except (OSError, ValueError):
        return False  # the careful reader reports it
    return False


def load_calibration_data(
    path: str | os.PathLike, model: RobotModel | None = None, check_rotations: bool | None = None
) -> Measurements:
    """:func:`load_contacts` for a file with contact columns, else :func:`casadical.data.load_measurements`."""
    if has_contact_columns(path):
        return load_contacts(path, model, check_rotations)
    return load_measurements(path, model, check_rotations=check_rotations)


def _label(row: list[str], seen: dict[str, int], col: str) -> str:
    j = seen.get(col)
    return row[j].strip() if j is not None and j < len(row) else ""


def _kinds(src: str, body: list[list[str]], lines: list[int], seen: dict[str, int], has_p: bool) -> list[str]:
    """Per data row: ``point``, ``plane`` or ``measured``, each row's cells checked for its kind."""
    value_cols = [c for c in ("x", "y", "z", *_ROT_COLS) if c in seen]
    kinds = []
    for row, i in zip(body, lines):
        if len(row) < len(seen):
            raise DataError(f"{src}: row {i}: has {len(row)} cells, the header has {len(seen)}")
        given = [c for c in LABEL_COLUMNS if _label(row, seen, c)]
        if len(given) == 2:
            raise DataError(
                f"{src}: row {i}, columns 'point' and 'plane': a row is in a socket or on a plane, not both"
            )
        if given:
            filled = [c for c in value_cols if row[seen[c]].strip()]
            if filled:
                raise DataError(
                    f"{src}: row {i}, column {filled[0]!r}: a {given[0]} row has no measured value; leave "
                    f"{', '.join(value_cols)} empty (or the {given[0]} cell, for a measured row)"
                )
            kinds.append(given[0])
        elif not has_p:
            raise DataError(
                f"{src}: row {i}, columns 'point'/'plane': empty, and the file has no x, y, z: give the "
                "socket or plane label of every row"
            )
        else:
            kinds.append("measured")
    return kinds


def _contact_sigma(src: str, row: list[str], i: int, seen: dict[str, int]) -> float:
    cell = row[seen["sigma_pos_mm"]].strip()
    v = _cell_number(src, i, "sigma_pos_mm", cell)
    if not (math.isfinite(v) and v > 0):
        raise DataError(
            f"{src}: row {i}, column 'sigma_pos_mm': a standard deviation must be finite and > 0, got {echo(cell)}"
        )
    return v


def load_contacts(
    path: str | os.PathLike, model: RobotModel | None = None, check_rotations: bool | None = None
) -> ContactMeasurements:
    """Read a CSV with ``point`` / ``plane`` label columns (see the module docstring).

    Returns the measured rows as :class:`ContactMeasurements` (``M`` = 0 without them) with the socket and
    plane groups in ``.contacts``. Raises :class:`~casadical.data.DataError` naming file, row and column.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise DataError(f"{src}: measurement file not found")
    rows, line_of = _csv_rows(path, src)
    seen, qcols, has_p, has_r = _header(src, rows[0], line_of[0], model, require_positions=False)
    body, lines = rows[1:], line_of[1:]
    if not body:
        raise DataError(f"{src}: the file has a header but no data rows")
    kinds = _kinds(src, body, lines, seen, has_p)
    q = _numbers(src, body, lines, seen, qcols, len(rows[0]))
    pose = np.array([_pose_label(r, seen, k) for k, r in enumerate(body)])
    if model is not None:
        model.warn_outside_limits(q, pose, src)
    data = ContactData(source=src)
    for kind in LABEL_COLUMNS:
        idx: dict[str, list[int]] = {}
        for k, (r, kd) in enumerate(zip(body, kinds)):
            if kd == kind:
                idx.setdefault(_label(r, seen, kind), []).append(k)
        for label, ks in idx.items():
            gs = None
            if "sigma_pos_mm" in seen:
                gs = np.array([_contact_sigma(src, body[k], lines[k], seen) for k in ks])
            g = ContactGroup(label, q[ks], gs, pose[ks])
            (data.points if kind == "point" else data.planes).append(g)
    meas_idx = [k for k, kd in enumerate(kinds) if kd == "measured"]
    mb, ml = [body[k] for k in meas_idx], [lines[k] for k in meas_idx]
    p, R = None, None
    sig: dict[str, np.ndarray | None] = {"pos": None, "rot": None}
    if mb:
        wanted = ["x", "y", "z"] + (_ROT_COLS if has_r else [])
        arr = _numbers(src, mb, ml, seen, wanted, len(rows[0]))
        p = arr[:, :3]
        if has_r:
            R = arr[:, 3:].reshape(-1, 3, 3)
            if (model is None or model.has_orientation) if check_rotations is None else check_rotations:
                _check_rotations(src, R, mb, [line_of[0], *ml], seen)
        sig = {k: _sigma_columns(src, seen, mb, [line_of[0], *ml], line_of[0], k) for k in ("pos", "rot")}
    n = len(qcols)
    return ContactMeasurements(
        q[meas_idx] if mb else np.zeros((0, n)),
        p,
        R,
        pose[meas_idx] if mb else np.zeros(0, dtype=int),
        src,
        sig["pos"],
        sig["rot"],
        contacts=data,
    )


def setup_residuals(results: list, model: RobotModel, setups, include_start: bool = False) -> list:
    """:class:`~casadical.analysis.PoseResiduals` of the setups' rows (set ``calibration``) per result.

    A socket row's dx, dy, dz are s − p (the located socket minus the predicted tip); a plane row's are
    −(n·p − d)·n, so its ``error_mm`` is the tip's distance from the plane. Pose labels ``LABEL:POSE``.
    """
    from .analysis import PoseResiduals

    runs = [("start", "", model.eta_nominal)] if include_start else []
    runs += [(r.method, r.variant, np.asarray(r.eta, float)) for r in results]
    out = []
    for method, variant, eta in runs:
        if not np.all(np.isfinite(eta)):
            continue
        for s in setups:
            for label, pose, d in getattr(s, "residual_rows", lambda m, e: [])(model, eta):
                tag = np.array([f"{label}:{p}" for p in pose])
                out.append(PoseResiduals(method, variant, "calibration", tag, d, None, np.zeros(len(d), bool)))
    return out

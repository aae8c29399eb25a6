"""Measurement CSV files.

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
"""

from __future__ import annotations

import csv
import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .model import RobotModel, cell_float, echo, read_text_file

__all__ = ["Measurements", "DataError", "load_measurements", "write_measurements", "joint_names",
           "joint_columns", "ORTHO_WARN", "ORTHO_REJECT"]

#: largest plausible |value| of a cell (degrees, mm): 1000 km; beyond is a typo or a unit mix-up
MAX_ABS_VALUE = 1e9
#: max |RᵀR − I| above which a measured rotation loads with a warning
ORTHO_WARN = 1e-4
#: max |RᵀR − I| above which a measured rotation is rejected
ORTHO_REJECT = 0.05

_ROT_COLS = [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]
#: columns that are never joint names (a URDF joint called ``x`` cannot be a joint column)
_RESERVED = {"pose", "x", "y", "z", *_ROT_COLS, "sigma_pos_mm", "sigma_x_mm", "sigma_y_mm", "sigma_z_mm",
             "sigma_rot_deg", "sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg"}
#: per-row standard deviations: (one column for all axes, per-axis columns)
_SIGMA_COLS = {"pos": ("sigma_pos_mm", ["sigma_x_mm", "sigma_y_mm", "sigma_z_mm"]),
               "rot": ("sigma_rot_deg", ["sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg"])}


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
    """

    q: np.ndarray
    p: np.ndarray | None
    R: np.ndarray | None = None
    pose: np.ndarray | None = None
    source: str = "<data>"
    sigma_pos: np.ndarray | None = None
    sigma_rot: np.ndarray | None = None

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
                raise ValueError(f"{self.source}: p must have shape (M, 3) = ({M}, 3) to match q {self.q.shape}, "
                                 f"got {p.shape}{hint}")
            self.p = p
        if self.pose is None:
            self.pose = np.arange(1, len(self.q) + 1)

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
            raise DataError(f"{self.source}: the data has {self.n_joints} joint columns (q1..q{self.n_joints}) "
                            f"but the model {model.source} has {model.n_joints} joints; "
                            "use data measured on this robot")

    def subset(self, idx) -> "Measurements":
        idx = np.asarray(idx)
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return Measurements(self.q[idx], pick(self.p), pick(self.R), self.pose[idx], self.source,
                            pick(self.sigma_pos), pick(self.sigma_rot))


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
    if len(names) != model.n_joints or len({n.lower() for n in names}) != len(names) or \
            any(n.lower() in _RESERVED for n in names):
        return None
    return names


def joint_columns(seen, model: RobotModel | None) -> tuple[list[str] | None, str]:
    """The header's joint columns (lower case): ``q1..qn``, else the model's joint names; and what is wrong.

    ``seen`` holds the lower-case headers. Returns (columns, "") or (None, a
    sentence naming both accepted forms and what the header lacks).
    """
    q = []
    while f"q{len(q) + 1}" in seen:
        q.append(f"q{len(q) + 1}")
    names = joint_names(model) if model is not None else None
    if q or names is None:
        if q:
            return q, ""
        n = "n" if model is None else str(model.n_joints)
        return None, (f"missing joint columns q1..q{n}" + ("" if model is None else
                      " (a model that names its joints, 'r,a,k,z ! q1: NAME' on each joint line as "
                      "import-urdf writes them, also takes those names)"))
    low = [n.lower() for n in names]
    missing = [n for n, lo in zip(names, low) if lo not in seen]
    if not missing:
        return low, ""
    n = model.n_joints
    return None, (f"missing joint columns: name them q1..q{n} or by the model's joint names "
                  f"({', '.join(names)}); missing {', '.join(missing)}")


def rotation_deviation(R: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """max |RᵀR − I| per rotation of R (M, 3, 3), in chunks (temporaries independent of M)."""
    out = np.empty(len(R))
    for a in range(0, len(R), chunk):
        Rc = R[a:a + chunk]
        out[a:a + chunk] = np.abs(np.einsum("mji,mjk->mik", Rc, Rc) - np.eye(3)).max(axis=(1, 2))
    return out


def _cell_number(src: str, line: int, col: str, cell: str) -> float:
    """One CSV cell as a float, or a :class:`DataError` naming file, row and column (echo cut short)."""
    return cell_float(cell, f"{src}: row {line}, column {col!r}", DataError, finite=False)


def load_measurements(path: str | os.PathLike, model: RobotModel | None = None,
                      require_positions: bool = True, check_rotations: bool | None = None) -> Measurements:
    """Load and validate a measurement CSV.

    Parameters
    ----------
    path : path-like
    model : RobotModel, optional
        If given, the joint count must match it.
    require_positions : bool
        If False, ``x, y, z`` may be absent (candidate pose sets).
    check_rotations : bool, optional
        Check r11..r33 for orthonormality (warn/reject). Default: without a
        model, or when the model's first line marks orientation as measured;
        rotations a fit does not use draw no warning.

    Raises
    ------
    DataError
        Naming file, row and column, for: empty file, duplicate headers,
        missing columns, a joint count that does not match the model,
        non-numeric cells, NaN/inf, rotations far from orthonormal.
    """
    path = Path(path)
    src = str(path)
    from .outputs import check_input_file
    from .tabular import read_fast  # large CSVs and Parquet: pyarrow (None → the careful reader below)

    try:  # a FIFO or device is refused before anything opens it
        check_input_file(path, "measurement file")
    except FileNotFoundError:
        raise DataError(f"{src}: measurement file not found") from None
    except ValueError as exc:
        raise DataError(str(exc)) from None
    fast = read_fast(path, model, require_positions)
    if fast is not None:
        if model is not None:  # model file v2 joint limits
            model.warn_outside_limits(fast.q, fast.pose, src)
        return fast
    # a regular UTF-8 file; a byte-order mark (spreadsheet exports) is dropped
    text = read_text_file(path, "measurement file", DataError)
    reader = csv.reader(text.splitlines())
    rows, line_of = [], []  # non-blank rows and their row numbers in the file
    try:
        for r in reader:
            if any(c.strip() for c in r):
                rows.append(r)
                line_of.append(reader.line_num)
    except csv.Error as exc:  # e.g. a cell longer than the csv module's field limit
        raise DataError(f"{src}: row {max(reader.line_num, 1)}: not a readable CSV row ({exc}); "
                        "expected comma-separated numbers") from None
    if not rows:
        raise DataError(f"{src}: the file is empty; expected a header row 'q1,...,qn,x,y,z' and one row per pose")
    header = [h.strip().lower() for h in rows[0]]
    hrow = line_of[0]
    seen: dict[str, int] = {}
    for j, h in enumerate(header):
        if h in seen:
            raise DataError(f"{src}: row {hrow}: duplicate column header {echo(h)} (columns {seen[h] + 1} and {j + 1}); "
                            "rename or remove one")
        seen[h] = j
    qcols, why = joint_columns(seen, model)
    stray = sorted(h for h in seen if h.startswith("q") and h[1:].isdigit() and h not in (qcols or []))
    if stray and (not qcols or qcols[0] == "q1"):
        raise DataError(f"{src}: row {hrow}: joint columns must be q1..qn without gaps; found {stray} "
                        f"but only {qcols or 'none'} in sequence")
    if not qcols:
        raise DataError(f"{src}: row {hrow}: {why} (header is {echo(','.join(rows[0]))})")
    if model is not None and len(qcols) != model.n_joints:
        raise DataError(f"{src}: row {hrow}: the file has {len(qcols)} joint columns (q1..q{len(qcols)}) "
                        f"but the model {model.source} has {model.n_joints} joints; "
                        "use data measured on this robot or the matching model")
    pcols = ["x", "y", "z"]
    missing = [c for c in pcols if c not in seen]
    has_p = not missing
    if missing and (require_positions or len(missing) < 3):
        raise DataError(f"{src}: row {hrow}: missing column(s) {missing}; positions x,y,z in mm are required")
    rot_present = [c for c in _ROT_COLS if c in seen]
    if rot_present and len(rot_present) != 9:
        raise DataError(f"{src}: row {hrow}: rotation columns incomplete: missing "
                        f"{[c for c in _ROT_COLS if c not in seen]} (give all of r11..r33 or none)")
    has_r = len(rot_present) == 9
    body = rows[1:]
    if not body:
        raise DataError(f"{src}: the file has a header but no data rows")
    wanted = qcols + (pcols if has_p else []) + (_ROT_COLS if has_r else [])
    arr = np.empty((len(body), len(wanted)))
    for k, row in enumerate(body):
        i = line_of[k + 1]
        if len(row) < len(header):
            raise DataError(f"{src}: row {i}: has {len(row)} cells, the header has {len(header)}")
        for j, col in enumerate(wanted):
            cell = row[seen[col]].strip()
            v = _cell_number(src, i, col, cell)
            if not math.isfinite(v):
                raise DataError(f"{src}: row {i}, column {col!r}: {echo(cell)} is not finite (NaN/inf); "
                                "remove the pose or fix the value")
            if abs(v) > MAX_ABS_VALUE:
                raise DataError(f"{src}: row {i}, column {col!r}: {echo(cell)} is not a plausible value "
                                f"(|value| > {MAX_ABS_VALUE:g}); the files hold degrees and millimetres")
            arr[k, j] = v
    n = len(qcols)
    q = arr[:, :n]
    p = arr[:, n:n + 3] if has_p else None
    R = None
    if has_r:
        R = arr[:, n + (3 if has_p else 0):].reshape(-1, 3, 3)
        # rotations are checked only if the model uses them (its first line); otherwise they are ignored data
        check = (model is None or model.has_orientation) if check_rotations is None else check_rotations
        dev = rotation_deviation(R) if check else np.zeros(len(R))
        worst = int(np.argmax(dev))
        where = f"row {line_of[worst + 1]} (pose {_pose_label(body[worst], seen, worst)})"
        if dev[worst] > ORTHO_REJECT:
            raise DataError(f"{src}: {where}, columns r11..r33: the rotation is far from orthonormal "
                            f"(max |RᵀR − I| = {dev[worst]:.3g} > {ORTHO_REJECT}); check the row order of the matrix")
        if dev[worst] > ORTHO_WARN:
            warnings.warn(f"{src}: {int((dev > ORTHO_WARN).sum())} measured rotation(s) slightly non-orthonormal "
                          f"(worst {where}: max |RᵀR − I| = {dev[worst]:.2g}); loaded as given",
                          stacklevel=2)
    pose = np.array([_pose_label(r, seen, k) for k, r in enumerate(body)]) if "pose" in seen \
        else np.arange(1, len(body) + 1)
    sig = {k: _sigma_columns(src, seen, body, line_of, hrow, k) for k in _SIGMA_COLS}
    if model is not None:  # model file v2 joint limits
        model.warn_outside_limits(q, pose, src)
    return Measurements(q, p, R, pose, src, sig["pos"], sig["rot"])


def _sigma_columns(src: str, seen: dict, body: list, line_of: list, hrow: int, kind: str) -> np.ndarray | None:
    """Per-row standard deviations (M, 3) from ``sigma_pos_mm``/``sigma_rot_deg`` or per-axis columns."""
    one, axes = _SIGMA_COLS[kind]
    present = [c for c in axes if c in seen]
    if one in seen and present:
        raise DataError(f"{src}: row {hrow}: give either {one!r} or the per-axis columns {axes}, not both")
    if present and len(present) != 3:
        raise DataError(f"{src}: row {hrow}: per-axis columns incomplete: missing "
                        f"{[c for c in axes if c not in seen]} (give all three or use {one!r})")
    cols = [one] * 3 if one in seen else (axes if present else None)
    if cols is None:
        return None
    out = np.empty((len(body), 3))
    for k, row in enumerate(body):
        for j, col in enumerate(cols):
            cell = row[seen[col]].strip()
            v = _cell_number(src, line_of[k + 1], col, cell)
            if not (math.isfinite(v) and v > 0):
                raise DataError(f"{src}: row {line_of[k + 1]}, column {col!r}: a standard deviation must be "
                                f"finite and > 0, got {echo(cell)}")
            out[k, j] = v
    return out


def _pose_label(row: list[str], seen: dict[str, int], k: int):
    """The ``pose`` cell of a data row: an int if it is one, else the text; k + 1 without a pose column."""
    if "pose" not in seen:
        return k + 1
    text = row[seen["pose"]].strip()
    try:
        v = float(text)
        return int(v) if v.is_integer() else text
    except ValueError:
        return text or k + 1


def write_measurements(meas: Measurements, path: str | os.PathLike) -> None:
    """Write measurements in the CSV schema (degrees, mm)."""
    import pandas as pd

    cols = {"pose": meas.pose}
    for j in range(meas.n_joints):
        cols[f"q{j + 1}"] = meas.q[:, j]
    if meas.p is not None:
        for j, c in enumerate("xyz"):
            cols[c] = meas.p[:, j]
    if meas.R is not None:
        for k, c in enumerate(_ROT_COLS):
            cols[c] = meas.R[:, k // 3, k % 3]
    for kind, arr in (("pos", meas.sigma_pos), ("rot", meas.sigma_rot)):
        if arr is not None:
            for j, c in enumerate(_SIGMA_COLS[kind][1]):
                cols[c] = arr[:, j]
    pd.DataFrame(cols).to_csv(path, index=False, float_format="%.10g")

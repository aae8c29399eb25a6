"""Measurement CSV files: reading them, with errors that name the file, row and column.

The schema (joint columns ``q1..qn`` or the model's joint names, ``x, y, z`` in mm, optional
``r11..r33`` and sigma columns) and the :class:`~casadical.measurements.Measurements` type are
described in :mod:`casadical.measurements`, which this module and :mod:`casadical.tabular` share.
Several targets per pose (wide ``x1,y1,z1,x2,…`` columns or long ``pose, target, x, y, z`` rows) are
read here only: the fast reader takes the one-point files.
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from pathlib import Path

import numpy as np

from .measurements import (  # noqa: F401
    _RESERVED,
    _ROT_COLS,
    _SIGMA_COLS,
    MAX_ABS_VALUE,
    ORTHO_REJECT,
    ORTHO_WARN,
    DataError,
    Measurements,
    _finite_array,
    joint_columns,
    joint_names,
    rotation_deviation,
    target_columns,
)
from .model import RobotModel, cell_float, echo, read_text_file
from .tabular import is_parquet, read_fast  # large CSVs and Parquet: pyarrow (None → the careful reader)

__all__ = [
    "Measurements",
    "DataError",
    "load_measurements",
    "write_measurements",
    "joint_names",
    "joint_columns",
    "ORTHO_WARN",
    "ORTHO_REJECT",
]


def _cell_number(src: str, line: int, col: str, cell: str) -> float:
    """One CSV cell as a float, or a :class:`DataError` naming file, row and column (echo cut short)."""
    return cell_float(cell, f"{src}: row {line}, column {col!r}", DataError, finite=False)


def load_measurements(
    path: str | os.PathLike,
    model: RobotModel | None = None,
    require_positions: bool = True,
    check_rotations: bool | None = None,
) -> Measurements:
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

    try:  # a FIFO or device is refused before anything opens it
        check_input_file(path, "measurement file")
    except FileNotFoundError:
        raise DataError(f"{src}: measurement file not found") from None
    except ValueError as exc:
        raise DataError(str(exc)) from None
    fast = None if _several_targets(path) else read_fast(path, model, require_positions)
    if fast is not None:
        if model is not None:  # model file v2 joint limits
            model.warn_outside_limits(fast.q, fast.pose, src)
        return fast
    rows, line_of = _csv_rows(path, src)
    seen, qcols, has_p, has_r = _header(src, rows[0], line_of[0], model, require_positions)
    body = rows[1:]
    if not body:
        raise DataError(f"{src}: the file has a header but no data rows")
    if "target" in seen or target_columns(seen, src, line_of[0]):
        return _load_targets(src, rows, line_of, seen, qcols, has_r, model)
    wanted = qcols + (["x", "y", "z"] if has_p else []) + (_ROT_COLS if has_r else [])
    arr = _numbers(src, body, line_of[1:], seen, wanted, len(rows[0]))
    n = len(qcols)
    q = arr[:, :n]
    p = arr[:, n : n + 3] if has_p else None
    R = None
    if has_r:
        R = arr[:, n + (3 if has_p else 0) :].reshape(-1, 3, 3)
        # rotations are checked only if the model uses them (its first line); otherwise they are ignored data
        check = (model is None or model.has_orientation) if check_rotations is None else check_rotations
        if check:
            _check_rotations(src, R, body, line_of, seen)
    pose = (
        np.array([_pose_label(r, seen, k) for k, r in enumerate(body)])
        if "pose" in seen
        else np.arange(1, len(body) + 1)
    )
    sig = {k: _sigma_columns(src, seen, body, line_of, line_of[0], k) for k in _SIGMA_COLS}
    if model is not None:  # model file v2 joint limits
        model.warn_outside_limits(q, pose, src)
    return Measurements(q, p, R, pose, src, sig["pos"], sig["rot"])


def _csv_rows(path: Path, src: str) -> tuple[list[list[str]], list[int]]:
    """The non-blank rows of a regular UTF-8 CSV and their row numbers in the file (a byte-order mark,
    as spreadsheet exports write, is dropped)."""
    text = read_text_file(path, "measurement file", DataError)
    reader = csv.reader(text.splitlines())
    rows, line_of = [], []
    try:
        for r in reader:
            if any(c.strip() for c in r):
                rows.append(r)
                line_of.append(reader.line_num)
    except csv.Error as exc:  # e.g. a cell longer than the csv module's field limit
        raise DataError(
            f"{src}: row {max(reader.line_num, 1)}: not a readable CSV row ({exc}); expected comma-separated numbers"
        ) from None
    if not rows:
        raise DataError(f"{src}: the file is empty; expected a header row 'q1,...,qn,x,y,z' and one row per pose")
    return rows, line_of


def _header(
    src: str, raw: list[str], hrow: int, model: RobotModel | None, require_positions: bool
) -> tuple[dict[str, int], list[str], bool, bool]:
    """The header's column positions (lower case), joint columns, and whether positions and rotations are present."""
    header = [h.strip().lower() for h in raw]
    seen: dict[str, int] = {}
    for j, h in enumerate(header):
        if h in seen:
            raise DataError(
                f"{src}: row {hrow}: duplicate column header {echo(h)} (columns {seen[h] + 1} and {j + 1}); "
                "rename or remove one"
            )
        seen[h] = j
    qcols, why = joint_columns(seen, model)
    stray = sorted(h for h in seen if h.startswith("q") and h[1:].isdigit() and h not in (qcols or []))
    if stray and (not qcols or qcols[0] == "q1"):
        raise DataError(
            f"{src}: row {hrow}: joint columns must be q1..qn without gaps; found {stray} "
            f"but only {qcols or 'none'} in sequence"
        )
    if not qcols:
        raise DataError(f"{src}: row {hrow}: {why} (header is {echo(','.join(raw))})")
    if model is not None and len(qcols) != model.n_joints:
        raise DataError(
            f"{src}: row {hrow}: the file has {len(qcols)} joint columns (q1..q{len(qcols)}) "
            f"but the model {model.source} has {model.n_joints} joints; "
            "use data measured on this robot or the matching model"
        )
    missing = [c for c in ("x", "y", "z") if c not in seen]
    if target_columns(seen, src, hrow):  # the wide form: x1,y1,z1,x2,...
        missing = []
    if missing and (require_positions or len(missing) < 3):
        raise DataError(f"{src}: row {hrow}: missing column(s) {missing}; positions x,y,z in mm are required")
    rot_present = [c for c in _ROT_COLS if c in seen]
    if rot_present and len(rot_present) != 9:
        raise DataError(
            f"{src}: row {hrow}: rotation columns incomplete: missing "
            f"{[c for c in _ROT_COLS if c not in seen]} (give all of r11..r33 or none)"
        )
    return seen, qcols, not missing, len(rot_present) == 9


def _numbers(
    src: str, body: list[list[str]], lines: list[int], seen: dict[str, int], wanted: list[str], n_header: int
) -> np.ndarray:
    """The ``wanted`` columns of the data rows as floats, each cell checked (finite, plausible)."""
    idx = [seen[c] for c in wanted]
    if all(len(row) >= n_header for row in body):
        # all at once first (a fleet loads thousands of small files: 4× faster); any problem → the loop
        # below, cell by cell in file order, raises the error naming its row and column
        try:
            arr = np.array([[float(row[j].strip()) for j in idx] for row in body], float).reshape(len(body), len(idx))
        except ValueError:
            arr = None
        if arr is not None and np.isfinite(arr).all() and (np.abs(arr) <= MAX_ABS_VALUE).all():
            return arr
    arr = np.empty((len(body), len(wanted)))
    for k, row in enumerate(body):
        i = lines[k]
        if len(row) < n_header:
            raise DataError(f"{src}: row {i}: has {len(row)} cells, the header has {n_header}")
        for j, col in enumerate(wanted):
            arr[k, j] = _checked(src, i, col, row[seen[col]].strip())
    return arr


def _checked(src: str, i: int, col: str, cell: str) -> float:
    """A cell as a finite, plausible float, or a DataError naming file, row and column."""
    v = _cell_number(src, i, col, cell)
    if not math.isfinite(v):
        raise DataError(
            f"{src}: row {i}, column {col!r}: {echo(cell)} is not finite (NaN/inf); remove the pose or fix the value"
        )
    if abs(v) > MAX_ABS_VALUE:
        raise DataError(
            f"{src}: row {i}, column {col!r}: {echo(cell)} is not a plausible value "
            f"(|value| > {MAX_ABS_VALUE:g}); the files hold degrees and millimetres"
        )
    return v


# ------------------------------------------------------------------------------ several targets per pose


def _several_targets(path: Path) -> bool:
    """The CSV's header names several targets (x2…, x1…, or a ``target`` column): the careful reader's."""
    if is_parquet(path):
        return False
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            head = next(csv.reader([fh.readline()]), [])
    except (OSError, csv.Error):
        return False
    low = {h.strip().lower() for h in head}
    return "target" in low or any(len(h) > 1 and h[0] in "xyz" and h[1:].isdigit() for h in low)


def _load_targets(
    src: str,
    rows: list[list[str]],
    line_of: list[int],
    seen: dict[str, int],
    qcols: list[str],
    has_r: bool,
    model: RobotModel | None,
) -> Measurements:
    """Measurements with several targets from the wide (x1,y1,z1,…) or long (pose, target, x, y, z) form."""
    if has_r:
        raise DataError(
            f"{src}: row {line_of[0]}: rotations r11..r33 with several targets are not supported: "
            "several targets are positions only (drop the r columns)"
        )
    one, axes = _SIGMA_COLS["rot"]
    if one in seen or any(c in seen for c in axes):
        raise DataError(f"{src}: row {line_of[0]}: rotation sigmas with several targets: they are positions only")
    body, lines = rows[1:], line_of[1:]
    if "target" in seen:
        q, pts, pose, labels, first = _long_targets(src, body, lines, seen, qcols, len(rows[0]))
    else:
        triples = target_columns(seen, src, line_of[0])
        q = _numbers(src, body, lines, seen, qcols, len(rows[0]))
        pts = _wide_targets(src, body, lines, seen, triples)
        pose = (
            np.array([_pose_label(r, seen, k) for k, r in enumerate(body)])
            if "pose" in seen
            else np.arange(1, len(body) + 1)
        )
        labels, first = list(range(1, len(triples) + 1)), list(range(len(body)))
    sub = [body[k] for k in first]
    sig = _sigma_columns(src, seen, sub, [line_of[0]] + [lines[k] for k in first], line_of[0], "pos")
    if model is not None:
        model.warn_outside_limits(q, pose, src)
    try:
        return Measurements(q, None, None, pose, src, sig, None, pts, labels)
    except ValueError as exc:
        raise DataError(str(exc)) from None


def _wide_targets(
    src: str, body: list[list[str]], lines: list[int], seen: dict[str, int], triples: list[tuple[str, str, str]]
) -> np.ndarray:
    """(M, K, 3) points of the wide columns; three empty cells are a missing target (NaN)."""
    out = np.full((len(body), len(triples), 3), np.nan)
    for k, row in enumerate(body):
        for t, cols in enumerate(triples):
            cells = [row[seen[c]].strip() for c in cols]
            if not any(cells):
                continue
            for j, (c, cell) in enumerate(zip(cols, cells)):
                if not cell:
                    raise DataError(
                        f"{src}: row {lines[k]}, column {c!r}: empty cell, but target {t + 1} has other "
                        "coordinates in this row; give all of x, y, z of a target or leave all three empty"
                    )
                out[k, t, j] = _checked(src, lines[k], c, cell)
        if np.isnan(out[k]).all():
            raise DataError(f"{src}: row {lines[k]}: no target measured in this pose; remove the row")
    return out


def _long_targets(
    src: str, body: list[list[str]], lines: list[int], seen: dict[str, int], qcols: list[str], n_header: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, list[int]]:
    """The long form: rows ``pose, target, q…, x, y, z``, one per target of a pose → (q, points, pose,
    target labels, the first row of each pose)."""
    if "pose" not in seen:
        raise DataError(
            f"{src}: row {lines[0] - 1}: a 'target' column needs a 'pose' column (the rows of a pose share it)"
        )
    arr = _numbers(src, body, lines, seen, qcols + ["x", "y", "z"], n_header)
    n = len(qcols)
    poses = [row[seen["pose"]].strip() for row in body]
    tags = [row[seen["target"]].strip() for row in body]
    for k, t in enumerate(tags):
        if not t or not poses[k]:
            col = "target" if not t else "pose"
            raise DataError(f"{src}: row {lines[k]}, column {col!r}: empty cell; every row names its pose and target")
    labels = _target_order(tags)
    first: dict[str, int] = {}
    where: dict[tuple[str, str], int] = {}
    for k, (p, t) in enumerate(zip(poses, tags)):
        if (p, t) in where:
            raise DataError(
                f"{src}: row {lines[k]}, column 'target': target {t} of pose {p} is given twice "
                f"(also row {lines[where[p, t]]}); keep one"
            )
        where[p, t] = k
        j = first.setdefault(p, k)
        bad = np.flatnonzero(arr[k, :n] != arr[j, :n])
        if bad.size:
            raise DataError(
                f"{src}: row {lines[k]}, column {qcols[bad[0]]!r}: pose {p} has other joint values than in row "
                f"{lines[j]}; the rows of a pose share its joint values (or give the pose another label)"
            )
    order = list(first.values())
    pts = np.full((len(order), len(labels), 3), np.nan)
    slot = {p: m for m, p in enumerate(first)}
    which = {t: c for c, t in enumerate(labels)}
    for k, (p, t) in enumerate(zip(poses, tags)):
        pts[slot[p], which[t]] = arr[k, n:]
    pose = np.array([_pose_label(body[k], seen, k) for k in order])
    return arr[order, :n], pts, pose, [_int_or_text(t) for t in labels], order


def _int_or_text(t: str):
    try:
        v = float(t)
        return int(v) if v.is_integer() else t
    except ValueError:
        return t


def _target_order(tags: list[str]) -> list[str]:
    """Target labels in order: numerically when they are all numbers (1, 2, 10), else as first seen."""
    uniq = list(dict.fromkeys(tags))
    try:
        return sorted(uniq, key=float)
    except ValueError:
        return uniq


def _check_rotations(src: str, R: np.ndarray, body: list[list[str]], line_of: list[int], seen: dict[str, int]) -> None:
    """Reject rotations far from orthonormal, warn about slightly non-orthonormal ones."""
    dev = rotation_deviation(R)
    worst = int(np.argmax(dev))
    where = f"row {line_of[worst + 1]} (pose {_pose_label(body[worst], seen, worst)})"
    if dev[worst] > ORTHO_REJECT:
        raise DataError(
            f"{src}: {where}, columns r11..r33: the rotation is far from orthonormal "
            f"(max |RᵀR − I| = {dev[worst]:.3g} > {ORTHO_REJECT}); check the row order of the matrix"
        )
    if dev[worst] > ORTHO_WARN:
        warnings.warn(
            f"{src}: {int((dev > ORTHO_WARN).sum())} measured rotation(s) slightly non-orthonormal "
            f"(worst {where}: max |RᵀR − I| = {dev[worst]:.2g}); loaded as given",
            stacklevel=3,
        )


def _sigma_columns(src: str, seen: dict, body: list, line_of: list, hrow: int, kind: str) -> np.ndarray | None:
    """Per-row standard deviations (M, 3) from ``sigma_pos_mm``/``sigma_rot_deg`` or per-axis columns."""
    one, axes = _SIGMA_COLS[kind]
    present = [c for c in axes if c in seen]
    if one in seen and present:
        raise DataError(f"{src}: row {hrow}: give either {one!r} or the per-axis columns {axes}, not both")
    if present and len(present) != 3:
        raise DataError(
            f"{src}: row {hrow}: per-axis columns incomplete: missing "
            f"{[c for c in axes if c not in seen]} (give all three or use {one!r})"
        )
    cols = [one] * 3 if one in seen else (axes if present else None)
    if cols is None:
        return None
    out = np.empty((len(body), 3))
    for k, row in enumerate(body):
        for j, col in enumerate(cols):
            cell = row[seen[col]].strip()
            v = _cell_number(src, line_of[k + 1], col, cell)
            if not (math.isfinite(v) and v > 0):
                raise DataError(
                    f"{src}: row {line_of[k + 1]}, column {col!r}: a standard deviation must be "
                    f"finite and > 0, got {echo(cell)}"
                )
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
    if meas.targets is not None:  # the wide form; a missing target: empty cells
        for k in range(meas.n_targets):
            for j, c in enumerate("xyz"):
                cols[f"{c}{k + 1}"] = meas.targets[:, k, j]
    if meas.R is not None:
        for k, c in enumerate(_ROT_COLS):
            cols[c] = meas.R[:, k // 3, k % 3]
    for kind, arr in (("pos", meas.sigma_pos), ("rot", meas.sigma_rot)):
        if arr is not None:
            for j, c in enumerate(_SIGMA_COLS[kind][1]):
                cols[c] = arr[:, j]
    pd.DataFrame(cols).to_csv(path, index=False, float_format="%.10g")

"""Fast reading of large measurement tables (pyarrow), and Parquet input.

:func:`casadical.data.load_measurements` parses CSVs with the ``csv``
module, which names the row and column of every problem but takes about
16 s for 10⁶ poses. For large files it first tries :func:`read_fast`:
pyarrow's multithreaded CSV reader (about 10× faster) on the needed
columns only. Any irregularity — a header problem, a non-numeric or
non-finite cell, a short row, rotations that need a warning — makes it
return None, and the careful parser then produces its exact message (so
errors cost a second read, correct files do not). Parquet files
(``.parquet``/``.pq``) are always read here, with errors naming file,
column and row.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

__all__ = ["read_fast", "is_parquet", "FAST_MIN_BYTES", "frame_csv"]

#: CSV files smaller than this are parsed by the careful reader only
FAST_MIN_BYTES = 1 << 20

_ROT = [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]


def _pool():
    """Arrow's jemalloc pool with immediate purging, else the system allocator.

    The table is freed column by column while it is copied into the final
    arrays; Arrow's default pool (mimalloc) keeps freed pages, so the data
    would be held twice at the peak (measured: 401 → 307 MiB peak RSS for
    10⁶ PUMA poses, scripts/benchmark.py memory rows).
    """
    import pyarrow

    try:
        pool = pyarrow.jemalloc_memory_pool()
        pyarrow.jemalloc_set_decay_ms(0)
        return pool
    except (NotImplementedError, AttributeError):  # a build without jemalloc
        return pyarrow.system_memory_pool()


def is_parquet(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() in (".parquet", ".pq")


def _columns(names: list[str], model, require_positions: bool):
    """Raw column names to read (q… or joint names, x y z, r…, pose) or None if the careful reader must read it."""
    from .measurements import joint_columns

    n_model = model.n_joints if model is not None else None
    low = [h.strip().lower() for h in names]
    if len(set(low)) != len(low):
        return None
    seen = dict(zip(low, names))
    q = joint_columns(seen, model)[0] or []
    stray = [h for h in seen if h.startswith("q") and h[1:].isdigit() and h not in q]
    if not q or stray or (n_model is not None and len(q) != n_model):
        return None
    has_p = all(c in seen for c in "xyz")
    if not has_p and (require_positions or any(c in seen for c in "xyz")):
        return None
    rot = [c for c in _ROT if c in seen]
    if rot and len(rot) != 9:
        return None
    want = q + (list("xyz") if has_p else []) + (_ROT if rot else [])
    sig = _sigma_columns(seen)
    if sig is None:
        return None
    want += [c for k in ("pos", "rot") for c in sig.get(k, [])]
    return [seen[c] for c in want], len(q), has_p, bool(rot), seen.get("pose"), list(sig)


def _sigma_columns(seen: dict) -> dict | None:
    """Per-row σ columns (measurements._SIGMA_COLS): kind → 3 names (one repeated or per axis); None if malformed."""
    from .measurements import _SIGMA_COLS

    out = {}
    for kind, (one, axes) in _SIGMA_COLS.items():
        present = [c for c in axes if c in seen]
        if (one in seen and present) or 0 < len(present) < 3:
            return None  # the careful reader names the problem
        if one in seen or present:
            out[kind] = [one] * 3 if one in seen else list(axes)
    return out


def _arrays(holder: list, cols, n, has_p, has_r, pose_col, src: str, rows_named: bool, sig=(), check_rot=True):
    """Measurements from the table in ``holder`` (taken out of it), filled column by column.

    Each column is copied into its final float64 array (q (M, n), p (M, 3),
    R (M, 3, 3), σ (M, 3)) and then dropped from the table, so at most the
    table plus one column is held: the data once, not three times
    (table → a joint array → the final arrays).
    """
    import pyarrow

    from .measurements import MAX_ABS_VALUE, DataError, Measurements, rotation_deviation

    table = holder.pop()
    M = table.num_rows
    q = np.empty((M, n))
    p = np.empty((M, 3)) if has_p else None
    R = np.empty((M, 3, 3)) if has_r else None
    sigmas = {kind: np.empty((M, 3)) for kind in sig}
    dests = [q[:, j] for j in range(n)] + ([p[:, j] for j in range(3)] if p is not None else [])
    dests += [R.reshape(M, 9)[:, j] for j in range(9)] if R is not None else []
    dests += [sigmas[kind][:, j] for kind in sig for j in range(3)]  # σ columns last, 3 per kind
    pose = None
    if pose_col is not None:
        col = table.column(pose_col)
        if col.type == pyarrow.float64():  # chunk by chunk into the labels: no concatenated float copy
            pose = np.empty(M, int)
            a = 0
            for chunk in col.chunks:
                v = chunk.to_numpy(zero_copy_only=False)
                pose[a : a + len(v)] = v  # truncated as astype(int) truncates
                a += len(v)
        else:
            pv = col.to_numpy(zero_copy_only=False)
            try:
                pose = np.asarray(pv, dtype=float).astype(int)
            except (TypeError, ValueError):
                pose = None
            del pv
        del col
        if pose_col not in cols:
            table = table.drop_columns([pose_col])
    for c in dict.fromkeys(cols):  # a σ column given once for all axes fills three destinations
        targets = [dests[j] for j, cj in enumerate(cols) if cj == c]
        a = 0
        for chunk in table.column(c).chunks:
            v = chunk.to_numpy(zero_copy_only=False)  # float64 without nulls: a view of the Arrow buffer
            bad = ~np.isfinite(v)
            big = np.abs(v) > MAX_ABS_VALUE  # the careful reader's plausibility test (False for NaN)
            if bad.any() or big.any():
                if not rows_named:
                    return None
                k = int(np.argmax(bad | big))
                what = (
                    "not a finite number (NaN/inf or empty); remove the pose or fix the value"
                    if bad[k]
                    else f"{v[k]:.6g} is not a plausible value (|value| > {MAX_ABS_VALUE:g}); the files hold "
                    "degrees and millimetres"
                )
                raise DataError(f"{src}: row {a + k + 1}, column {c!r}: {what}")
            for t in targets:
                t[a : a + len(v)] = v
            a += len(v)
        table = table.drop_columns([c])  # frees the column's buffers (system allocator: back to the OS)
    for kind, s in sigmas.items():
        if not (s > 0).all():
            if not rows_named:
                return None
            raise DataError(f"{src}: a sigma column has a value ≤ 0; standard deviations must be > 0")
    if R is not None and check_rot:
        from .measurements import ORTHO_REJECT, ORTHO_WARN

        dev = rotation_deviation(R)
        if dev.max() > ORTHO_WARN:
            if not rows_named:
                return None  # the careful reader warns or rejects with the row number
            # Parquet has no careful reader to fall back on (it would read the file as text): say it here
            k = int(np.argmax(dev))
            where = f"row {k + 1}" + (f" (pose {pose[k]})" if pose is not None else "")
            if dev[k] > ORTHO_REJECT:
                raise DataError(
                    f"{src}: {where}, columns r11..r33: the rotation is far from orthonormal "
                    f"(max |RᵀR − I| = {dev[k]:.3g} > {ORTHO_REJECT}); check the row order of the matrix"
                )
            import warnings

            warnings.warn(
                f"{src}: {int((dev > ORTHO_WARN).sum())} measured rotation(s) slightly non-orthonormal "
                f"(worst {where}: max |RᵀR − I| = {dev[k]:.2g}); loaded as given",
                stacklevel=3,
            )
    return Measurements(q, p, R, pose, src, sigmas.get("pos"), sigmas.get("rot"))


def _check_numeric(schema, cols, src: str) -> None:
    """Refuse a Parquet column that does not hold numbers (booleans, text, dates): a cast would invent values."""
    import pyarrow.types as pt

    from .measurements import DataError

    for c in dict.fromkeys(cols):
        t = schema.field(c).type
        if not (pt.is_integer(t) or pt.is_floating(t) or pt.is_decimal(t)):
            raise DataError(
                f"{src}: column {c!r} holds {t} values, not numbers; store it as float or integer "
                "(degrees, millimetres)"
            )


def read_fast(path: str | os.PathLike, model=None, require_positions: bool = True):
    """Measurements read by pyarrow, or None if the careful CSV reader must do it.

    Raises DataError for a Parquet file that cannot be read as measurements.
    """
    from .measurements import DataError

    path = Path(path)
    src = str(path)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        if is_parquet(path):
            raise DataError(f"{src}: reading Parquet needs pyarrow (pip install pyarrow)") from None
        return None
    if is_parquet(path):
        import pyarrow.parquet as pq

        try:
            schema = pq.read_schema(path)
        except (OSError, ValueError) as exc:
            raise DataError(f"{src}: not a readable Parquet file ({exc})") from None
        names = schema.names
        sel = _columns(names, model, require_positions)
        if sel is None:
            raise DataError(
                f"{src}: the columns {names} are not q1..qn or the model's joint names, x, y, z "
                "[, r11..r33] without duplicates"
            )
        cols, n, has_p, has_r, pose_col, sig = sel
        _check_numeric(schema, cols + ([pose_col] if pose_col else []), src)
        try:
            table = pq.read_table(path, columns=list(dict.fromkeys(cols + ([pose_col] if pose_col else []))))
            table = table.cast(
                pyarrow.schema(
                    [(c, pyarrow.float64()) if c in cols else table.schema.field(c) for c in table.column_names]
                )
            )
        except (OSError, ValueError, pyarrow.ArrowInvalid, pyarrow.ArrowNotImplementedError) as exc:
            raise DataError(f"{src}: cannot read columns {cols} as numbers ({exc})") from None
        holder = [table]
        del table  # _arrays drops the table's columns as it copies them: no other reference may keep them
        return _arrays(
            holder,
            cols,
            n,
            has_p,
            has_r,
            pose_col,
            src,
            rows_named=True,
            sig=sig,
            check_rot=model is None or model.has_orientation,
        )
    try:
        if path.stat().st_size < FAST_MIN_BYTES:
            return None
        # a byte-order mark (spreadsheet exports) is dropped here as Arrow's reader drops it
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = next(csv.reader(fh))
    except (OSError, StopIteration, UnicodeDecodeError, csv.Error):  # the careful reader names the problem
        return None
    sel = _columns(header, model, require_positions)
    if sel is None:
        return None
    cols, n, has_p, has_r, pose_col, sig = sel
    import pyarrow.csv as pcsv

    try:
        table = pcsv.read_csv(
            path,
            convert_options=pcsv.ConvertOptions(
                include_columns=list(dict.fromkeys(cols + ([pose_col] if pose_col else []))),
                column_types={c: pyarrow.float64() for c in cols + ([pose_col] if pose_col else [])},
            ),
            memory_pool=_pool(),
        )  # freed buffers go back to the OS (mimalloc keeps them)
    except (pyarrow.ArrowInvalid, OSError, ValueError):
        return None
    holder = [table]
    del table
    try:
        return _arrays(holder, cols, n, has_p, has_r, pose_col, src, rows_named=False, sig=sig)
    finally:
        # jemalloc keeps freed pages (per-thread caches, ~50 MB after 10⁶ poses) despite decay 0: give them
        # back now, before the fit and the tables grow the heap (measured: 304 → 252 MiB RSS after loading)
        release = getattr(_pool(), "release_unused", None)
        if release is not None:
            release()


# --------------------------------------------------------------------------------------- small CSV tables


def _csv_cells(values, float_format: str) -> list[str] | None:
    """One column's cells as ``DataFrame.to_csv`` writes them (NaN/None → empty), or None for a kind
    formatted in a way not reproduced here. ``values``: the column's numpy or extension array."""
    import pandas as pd

    dt = values.dtype
    if isinstance(dt, pd.CategoricalDtype):
        cats = list(dt.categories)
        if not all(isinstance(c, str) for c in cats):
            return None
        cats.append("")  # code -1 (a missing value) is the last item
        return [cats[c] for c in values.codes.tolist()]
    if isinstance(dt, np.dtype) and dt == np.float64:
        if np.isfinite(values).all():
            return [float_format % x for x in values.tolist()]
        return ["" if x != x else float_format % x for x in values.tolist()]
    if isinstance(dt, np.dtype) and dt.kind in "iub":  # numpy integers and booleans (not nullable ones)
        return [str(x) for x in values.tolist()]
    if isinstance(dt, pd.StringDtype) or (isinstance(dt, np.dtype) and dt.kind == "O"):
        out = values.tolist()
        for i, x in enumerate(out):
            if not isinstance(x, str):
                if x is None or x is pd.NA or (isinstance(x, float) and x != x):
                    out[i] = ""
                else:
                    return None  # a mixed object column: pandas' own formatting
        return out
    return None


def _column_values(df, i: int):
    """Column ``i``'s array without building a Series (10 µs each: a 43-column summary row paid 0.3 ms)."""
    try:
        return df._mgr.iget_values(i)
    except AttributeError:  # pragma: no cover - another pandas' internals
        return df.iloc[:, i].array


def frame_csv(df, float_format: str = "%.10g") -> str:
    """``df.to_csv(index=False, float_format=float_format)`` for a small table, byte for byte, 2–4× faster.

    Each column is formatted at once (float columns by ``float_format``, NaN empty; integers, booleans,
    strings and categoricals of strings as pandas writes them) and the rows go through the ``csv`` module
    with pandas' dialect (minimal quoting, ``\\n``). A column of another kind, or a table with a
    non-string or repeated column name, is left to pandas. A fleet renders four such tables per robot:
    pandas' writer cost ~0.5 ms each (tests/test_fleet.py compares the two).
    """
    import io

    names = list(df.columns)
    cols = None
    if all(isinstance(n, str) for n in names) and len(set(names)) == len(names) and len(names) > 1:
        cols = [_csv_cells(_column_values(df, i), float_format) for i in range(len(names))]
    if cols is None or any(c is None for c in cols):
        return df.to_csv(index=False, float_format=float_format)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    w.writerows(zip(*cols))
    return buf.getvalue()

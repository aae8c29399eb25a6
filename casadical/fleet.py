"""Fleet calibration: many robots, each with its own model and measurements, in one batch.

A manifest CSV has one row per robot::

    robot_id,model,calibration,validation,method,options
    cell1-r01,r01/model.txt,r01/cal.csv,r01/val.csv,,
    cell1-r02,r02/model.txt,r02/cal.csv,,varpro,max_iter=50;jacobian=kaufman

Paths are absolute or relative to the manifest's folder; ``validation``,
``method`` (default: the command's ``--method``) and ``options``
(``key=value;key=value`` with calibrate's option names) may be empty or
absent. :func:`run_fleet` writes ``DIR/fleet_summary.csv`` (one row per robot)
and ``DIR/<robot_id>/`` laid out as ``casadical calibrate`` lays out its folder,
plus ``fleet.json``: the hash of the robot's inputs, options and casadical
version, with its summary row. A rerun skips every robot whose ``fleet.json``
matches (``force=True`` redoes them), so an interrupted batch resumes.

One robot's failure (bad data, no convergence, a crash) is a row saying why;
the batch goes on. The files are read here, once (a model file many robots
share is parsed once); the measurements travel to the workers by value, in
batches of robots, and the models once per batch (once per worker on Dask:
:mod:`casadical.executor`). A worker returns each robot's files as bytes; the
whole fleet is one atomic output set (``DIR/.casadical-outputs`` lists every
robot's files), committed about once a second while robots finish: an
interrupted batch keeps the robots committed, and a robot's files and its
``fleet.json`` always land in the same commit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .data import Measurements, load_measurements, write_measurements
from .methods import FIT_OPTIONS
from .model import RobotModel, load_model, write_model

__all__ = [
    "FleetError",
    "RobotEntry",
    "read_manifest",
    "run_fleet",
    "calibrate_robot",
    "calibrate_batch",
    "parse_options",
    "redact",
    "SUMMARY_COLUMNS",
    "write_synthetic_fleet",
]

#: columns of fleet_summary.csv
SUMMARY_COLUMNS = (
    "robot_id",
    "method",
    "success",
    "status",
    "iterations",
    "cal_rms_mm",
    "val_mean_mm",
    "val_max_mm",
    "warnings",
    "message",
    "time_s",
    "run",
)
RECORD = "fleet.json"
_SAFE_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_REQUIRED = ("robot_id", "model", "calibration")
_OPTIONAL = ("validation", "method", "options")


class FleetError(ValueError):
    """A manifest that cannot be run; the message names the file, line and column."""


@dataclass(frozen=True)
class RobotEntry:
    """One manifest row, paths resolved."""

    robot_id: str
    model: Path
    calibration: Path
    validation: Path | None
    method: str
    options: dict[str, Any]
    line: int

    @property
    def inputs(self) -> list[Path]:
        return [self.model, self.calibration] + ([self.validation] if self.validation else [])

    def digest(self, figures: bool = False) -> str:
        """Hash of the input files' bytes, the method, the options, the figures switch and casadical's version.

        ``figures`` is part of it: a robot done without report.md and figures/ is redone when they are asked for.
        """
        from . import __version__

        h = hashlib.sha256()
        h.update(
            json.dumps(
                {
                    "casadical": __version__,
                    "robot_id": self.robot_id,
                    "method": self.method,
                    "options": self.options,
                    "figures": bool(figures),
                },
                sort_keys=True,
                default=str,
            ).encode()
        )
        from .outputs import MAX_TEXT_BYTES, input_sha256

        # each input is checked to be a regular file of sane size before a byte is read (a FIFO, /dev/zero)
        for p, what, limit in (
            (self.model, "model file", MAX_TEXT_BYTES),
            (self.calibration, "calibration file", None),
            (self.validation, "validation file", None),
        ):
            h.update(
                b"\0" + ((input_sha256(p, what) if limit is None else input_sha256(p, what, limit)) if p else b"-")
            )
        return h.hexdigest()


@dataclass
class RobotTask:
    """What a worker needs for one robot: everything by value, no paths to re-read."""

    robot_id: str
    model: RobotModel
    cal: Measurements
    val: Measurements | None
    method: str
    options: dict[str, Any]
    model_text: str = ""  # the model file, for the calibrated model.txt (comments kept)
    figures: bool = False  # draw report.md's figures (on the worker)
    model_key: str = ""  # in a batch: model and model_text travel once, in the shared models (see _batches)


@dataclass
class RobotOutcome:
    """A worker's answer: the summary row, and calibrate's tables, model.txt and report when it converged.

    ``report`` is (figure name → PNG bytes, report.md text), drawn on the worker. ``files`` is the robot's
    folder as bytes (name → content, rendered on the worker by :func:`_render`); the rest is then dropped.
    """

    row: dict[str, Any]
    tables: dict[str, pd.DataFrame] | None = None
    uncs: dict = field(default_factory=dict)
    models: dict[str, str] = field(default_factory=dict)
    report: tuple[dict[str, bytes], str] | None = None
    files: dict[str, bytes] | None = None


# ------------------------------------------------------------------------------------------------ manifest


def _value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low == "none":
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text.strip()


def _accepted_options(method: str) -> set[str]:
    """The method's options (the registry, :mod:`casadical.methods`), the Options fields and the fit options."""
    from .methods import get
    from .solvers import Options

    return set(get(method).options) | {f.name for f in dataclasses.fields(Options)} | set(FIT_OPTIONS)


def parse_options(text: str, method: str, where: str = "options") -> dict[str, Any]:
    """``key=value;key=value`` (calibrate's option names, ``-`` or ``_``) → dict, checked against ``method``."""
    out: dict[str, Any] = {}
    accepted = _accepted_options(method)
    for part in filter(None, (p.strip() for p in str(text or "").split(";"))):
        key, eq, val = part.partition("=")
        key = key.strip().replace("-", "_")
        if not eq or not key:
            raise FleetError(f"{where}: {part!r} is not key=value (separate options with ';')")
        if key not in accepted:
            raise FleetError(
                f"{where}: {key!r} is not an option of method {method} (known: {', '.join(sorted(accepted))})"
            )
        out[key] = _value(val)
    _check_values(out, method, where)
    return out


def _check_values(opts: dict[str, Any], method: str, where: str) -> None:
    """The values of an options cell, checked as the API checks them (``f_scale=0``, ``chunk=0`` refused)."""
    from .solvers import Options
    from .solvers.robust import normalize_loss
    from .solvers.spec import check_fit_options, check_method_options

    fields = {f.name for f in dataclasses.fields(Options)}
    try:
        check_method_options(method, {k: v for k, v in opts.items() if k not in fields and k not in FIT_OPTIONS})
        check_fit_options(opts.get("loss", "linear"), opts.get("f_scale"), opts.get("sigma_pos"), opts.get("sigma_rot"))
        normalize_loss(opts.get("loss", "linear"))
        Options(**{k: v for k, v in opts.items() if k in fields})
        if opts.get("orientation", "joint") not in ("joint", "separate", "none"):
            raise ValueError(f"orientation must be joint, separate or none, got {opts['orientation']!r}")
        if not isinstance(opts.get("reject_outliers", False), bool):
            raise ValueError(f"reject_outliers must be true or false, got {opts['reject_outliers']!r}")
    except (TypeError, ValueError) as exc:
        raise FleetError(f"{where}: {exc}") from None


def _resolve(base: Path, text: str) -> Path:
    p = Path(text.strip()).expanduser()
    return p if p.is_absolute() else base / p


def _resolve_model(base: Path, text: str) -> Path:
    """A model path as :func:`_resolve`, or a built-in problem's name (``puma560``) as every command takes it."""
    p = _resolve(base, text)
    if not p.exists() and len(Path(text.strip()).parts) == 1:
        from .problems import builtin_problems

        return builtin_problems().get(text.strip(), p)
    return p


def read_manifest(path: str | Path, default_method: str = "two-step") -> list[RobotEntry]:
    """Read and check a fleet manifest (see the module docstring).

    Raises
    ------
    FleetError
        A missing column, an unsafe or repeated ``robot_id``, an unknown method
        or option, or an empty required cell; the message gives line and column.
    """
    import io

    from .methods import METHODS
    from .model import read_text_file
    from .outputs import MAX_TEXT_BYTES

    path = Path(path)
    text = read_text_file(path, "fleet manifest", FleetError, MAX_TEXT_BYTES)  # FIFO, device, huge: refused
    try:
        df = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise FleetError(f"{path}: not a readable CSV manifest ({_one_line(exc)})") from None
    df.columns = [c.strip() for c in df.columns]
    missing = [c for c in _REQUIRED if c not in df.columns]
    if missing:
        raise FleetError(
            f"{path}: missing column(s) {', '.join(missing)}; a manifest has the header "
            "robot_id,model,calibration,validation[,method,options]"
        )
    unknown = [c for c in df.columns if c not in _REQUIRED + _OPTIONAL]
    if unknown:
        raise FleetError(f"{path}: unknown column(s) {', '.join(unknown)} (known: {', '.join(_REQUIRED + _OPTIONAL)})")
    if df.empty:
        raise FleetError(f"{path}: the manifest lists no robot")
    base, entries = path.parent, []
    seen: dict[str, int] = {}
    for i, row in enumerate(df.to_dict("records")):
        line = i + 2
        where = lambda col: f"{path}, line {line}, column {col}"  # noqa: E731
        rid = row["robot_id"].strip()
        if not _SAFE_ID.match(rid) or rid in (".", ".."):
            raise FleetError(
                f"{where('robot_id')}: {rid!r} is not a safe folder name "
                "(letters, digits, '_', '.', '-'; no '/', not '..')"
            )
        if rid in seen:
            raise FleetError(f"{where('robot_id')}: {rid!r} repeats line {seen[rid]}")
        seen[rid] = line
        for col in ("model", "calibration"):
            if not row[col].strip():
                raise FleetError(f"{where(col)}: empty; give the {col} file of {rid}")
        method = (row.get("method") or "").strip() or default_method
        if method not in METHODS:
            raise FleetError(f"{where('method')}: unknown method {method!r}; choose one of {', '.join(METHODS)}")
        val = (row.get("validation") or "").strip()
        entries.append(
            RobotEntry(
                rid,
                _resolve_model(base, row["model"]),
                _resolve(base, row["calibration"]),
                _resolve(base, val) if val else None,
                method,
                parse_options(row.get("options", ""), method, where("options")),
                line,
            )
        )
    return entries


_QUOTED = re.compile(r"'(?:[^'\\\n]|\\.)*'" + r'|"(?:[^"\\\n]|\\.)*"')
_SAFE_EXCERPT = re.compile(r"^[A-Za-z0-9_.,+ -]{0,16}$")


def redact(message: str, limit: int = 500) -> str:
    """A load error for ``fleet_summary.csv``: quoted excerpts of the input withheld unless short and plain.

    Error messages quote what they could not parse (``got 'root:x:0:0:...'``);
    the summary table outlives the run and is shared, so it never holds more
    of an input than a short excerpt of letters, digits and ``_.,+ -`` (a
    column name, a number): anything else is replaced by ``<N characters
    withheld>``. The message is one line, cut to ``limit`` characters.
    """

    def sub(m: re.Match) -> str:
        inner = m.group(0)[1:-1]
        return m.group(0) if _SAFE_EXCERPT.match(inner) else f"<{len(inner)} characters withheld>"

    text = " ".join(_QUOTED.sub(sub, str(message)).split())
    return text if len(text) <= limit else text[:limit] + " [...]"


def _one_line(exc) -> str:
    return redact(str(exc), 200)


# -------------------------------------------------------------------------------------------- one robot


def _row(robot_id: str, method: str, **kw) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(SUMMARY_COLUMNS, np.nan)
    row.update(
        robot_id=robot_id,
        method=method,
        success=False,
        status="error",
        iterations=0,
        warnings="",
        message="",
        run="new",
    )
    row.update(kw)
    return row


def calibrate_robot(task: RobotTask) -> RobotOutcome:
    """Calibrate one robot (runs on a worker); never raises: a failure is a row saying why."""
    from .pipeline import calibration_tables, split_options
    from .solvers import Options

    t0 = time.perf_counter()
    common, fit, specific = split_options(task.options)
    try:
        results, tables, uncs = calibration_tables(
            task.model,
            task.cal,
            task.val,
            [task.method],
            {task.method: specific},
            Options(**common),
            fit=fit,
            start_residuals=task.figures,  # the start model's residuals are drawn, never written
        )
    except Exception as exc:  # noqa: BLE001 - one robot's failure must not end the batch
        return RobotOutcome(
            _row(
                task.robot_id,
                task.method,
                message=f"{type(exc).__name__}: {exc}"[:500],
                time_s=time.perf_counter() - t0,
            )
        )
    res, s = results[0], tables["summary"].iloc[0]
    # errors only of a converged fit: an underdetermined or diverged one's numbers describe no calibration
    errs = {k: float(s[k]) if res.success else np.nan for k in ("cal_rms_mm", "val_mean_mm", "val_max_mm")}
    row = _row(
        task.robot_id,
        task.method,
        success=bool(res.success),
        status=str(res.status),
        iterations=int(res.iterations),
        **errs,
        warnings="; ".join(getattr(res, "warnings", []) or []),
        message="" if res.success else str(res.message)[:500],
        time_s=time.perf_counter() - t0,
    )
    if not res.success:
        return RobotOutcome(row)
    from .modelbuild import calibrated_model_text

    models = {
        "model.txt": calibrated_model_text(
            task.model,
            res.eta,
            task.model_text,
            f"calibrated by casadical calibrate-many --method {task.method} (robot {task.robot_id})",
        )
    }
    report = _robot_report(task, results, tables, row) if task.figures else None
    row["time_s"] = time.perf_counter() - t0
    return RobotOutcome(row, tables, uncs, models, report)


def _robot_report(task: RobotTask, results, tables, row) -> tuple[dict[str, bytes], str] | None:
    """report.md and its figures (PNG bytes) as ``calibrate`` writes them; drawn here, on the worker.

    A figure that cannot be drawn costs the report, not the robot (a warning in its row).
    """
    import io
    import types

    from .report_figures import draw, figure_jobs, report_markdown

    try:
        figs = {}
        for name, kind, data in figure_jobs(results, tables):
            buf = io.BytesIO()
            draw(kind, data, buf)
            figs[name] = buf.getvalue()
        args = types.SimpleNamespace(data=task.cal.source, validate=task.val.source if task.val else None)
        md = report_markdown(task.model, results, tables, args, list(figs))
    except Exception as exc:  # noqa: BLE001 - matplotlib missing or failing: the tables still count
        row["warnings"] = "; ".join(filter(None, [row["warnings"], f"no report.md: {type(exc).__name__}: {exc}"]))
        return None
    return figs, md.replace("# casadical calibration report", f"# casadical calibration report: {task.robot_id}", 1)


def _load(entry: RobotEntry, figures: bool = False, models: dict | None = None) -> RobotTask:
    """The robot's task; ``models`` ((path, text) → model) parses a model file many robots share once."""
    from .model import ModelError, read_text_file
    from .outputs import MAX_TEXT_BYTES

    text = read_text_file(entry.model, "model file", ModelError, MAX_TEXT_BYTES)
    key = (str(entry.model), text)
    model = models.get(key) if models is not None else None
    if model is None:
        model = load_model(entry.model)
        if models is not None:
            models[key] = model
    cal = load_measurements(entry.calibration, model)
    val = load_measurements(entry.validation, model) if entry.validation else None
    return RobotTask(entry.robot_id, model, cal, val, entry.method, entry.options, text, figures)


class _MemoryFiles:
    """The part of :class:`casadical.outputs.OutputSet` that :func:`casadical.pipeline._write_table` uses,
    into memory: a worker renders a robot's files as bytes, the driver only writes them."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self._tmp: Any = None

    def write_csv(self, name: str, df: pd.DataFrame, **kw) -> None:
        from .tabular import frame_csv

        kw.setdefault("index", False)
        if kw.keys() == {"index", "float_format"} and kw["index"] is False and isinstance(kw["float_format"], str):
            self.files[name] = frame_csv(df, kw["float_format"]).encode("utf-8")  # to_csv's bytes, ~3× faster
        else:
            self.files[name] = df.to_csv(**kw).encode("utf-8")

    def path(self, name: str) -> Path:  # pyarrow's writer (> 10⁴ rows) wants a file: read back in close()
        import tempfile

        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="casadical-fleet-")
        self.files[name] = b""
        return Path(self._tmp.name) / name

    def close(self) -> dict[str, bytes]:
        if self._tmp is not None:
            for name, data in self.files.items():
                if not data:
                    self.files[name] = (Path(self._tmp.name) / name).read_bytes()
            self._tmp.cleanup()
        return self.files


def _render(outcome: RobotOutcome) -> RobotOutcome:
    """The robot's folder as bytes (the files and formats of :func:`casadical.pipeline.write_outputs`)."""
    if outcome.tables is None:
        return RobotOutcome(outcome.row, files={})  # like calibrate, a failed robot gets no tables
    from .pipeline import _write_table

    mem = _MemoryFiles()
    for k in ("parameters", "residuals", "summary", "correlations"):
        if k in outcome.tables:
            _write_table(mem, k, outcome.tables[k], "csv")
    files = mem.close()
    files.update({name: text.encode("utf-8") for name, text in outcome.models.items()})
    if outcome.report is not None:
        figs, md = outcome.report
        files.update({f"figures/{name}": png for name, png in figs.items()})
        files["report.md"] = md.encode("utf-8")
    return RobotOutcome(outcome.row, files=files)


def calibrate_batch(batch: list[RobotTask], models: dict[str, tuple[RobotModel, str]]) -> list[RobotOutcome]:
    """Calibrate a batch of robots on a worker; each outcome carries its folder as bytes (``files``).

    ``models`` (key → (model, model file text)) holds the models of the tasks that name a ``model_key``:
    they travel once per batch (once per worker on Dask), not once per robot. Never raises.
    """
    out = []
    for task in batch:
        if task.model_key:
            model, text = models[task.model_key]
            task = dataclasses.replace(task, model=model, model_text=text, model_key="")
        outcome = calibrate_robot(task)
        try:
            outcome = _render(outcome)
        except Exception as exc:  # noqa: BLE001 - one robot's failure must not end the batch
            row = {**outcome.row, "success": False, "status": "error"}
            row["message"] = f"cannot write its files: {type(exc).__name__}: {exc}"[:500]
            outcome = RobotOutcome(row, files={})
        out.append(outcome)
    return out


def _batches(todo: list[tuple], jobs: int, scheduler: Any) -> tuple[list[list[RobotTask]], dict]:
    """Tasks in batches (a few per worker, at most 16 robots), each model once in the shared ``models``.

    Few, larger tasks: a loky task costs ~0.5 ms and a Dask task ~4 ms to schedule, more than a fit's
    share of it; a batch pickles a model its robots share once.
    """
    import os
    from typing import cast

    workers = 4 if scheduler is not None else 1 if jobs == 1 else (os.cpu_count() or 1) if jobs < 1 else jobs
    size = 1 if workers == 1 and scheduler is None else max(1, min(16, len(todo) // (8 * workers)))
    keys: dict[int, str] = {}
    models: dict[str, tuple[RobotModel, str]] = {}
    tasks = []
    for _, _, t in todo:
        key = keys.setdefault(id(t.model), f"m{len(keys)}")
        models.setdefault(key, (t.model, t.model_text))
        tasks.append(dataclasses.replace(t, model=cast(RobotModel, None), model_text="", model_key=key))
    return [tasks[i : i + size] for i in range(0, len(tasks), size)], models


# ------------------------------------------------------------------------------------------------ records


def _stored_row(folder: Path, digest: str) -> dict[str, Any] | None:
    """The summary row of a complete, up-to-date earlier run of this robot, else None."""
    from .outputs import MAX_TEXT_BYTES, OutputError, _check_inside, _plain_name, read_input_bytes

    try:
        _check_inside(folder.parent, f"{folder.name}/{RECORD}")  # a planted link is never read through
        rec = json.loads(read_input_bytes(folder / RECORD, "fleet record", MAX_TEXT_BYTES).decode("utf-8"))
    except (OSError, ValueError, RecursionError, OutputError):
        return None
    if not isinstance(rec, dict) or rec.get("hash") != digest or not isinstance(rec.get("row"), dict):
        return None
    files = rec.get("files", [])
    if not isinstance(files, list) or not all(
        isinstance(f, str) and _plain_name(f) and (folder / f).is_file() for f in files
    ):
        return None
    return rec.get("row")


def _fleet_set(out: Path, inputs: list[Path], legacy: dict[str, str]):
    """The fleet's one output set (see :class:`_FleetSet`)."""
    from .outputs import OutputSet

    class _FleetSet(OutputSet):
        """The fleet's one atomic set: ``fleet_summary.csv`` and ``<robot_id>/<file>`` for every robot.

        ``legacy`` ('robot/file' → command) lists the files of robot folders written by an older
        casadical (one set per robot, each with its own manifest): they are this command's too. The
        final commit removes the stale files of the robots rewritten now only (a robot that failed
        loses its older tables, as with calibrate); a resumed robot, or one of another manifest, is
        left as it is.
        """

        def __init__(self) -> None:
            super().__init__(out, command="calibrate-many", inputs=inputs)
            self.rewritten: set[str] = set()
            self._known: dict[str, str] | None = None  # the manifest as committed (we hold the lock)

        def _read_manifest(self) -> dict[str, str]:
            # read (and checked) once: re-reading thousands of entries at every checkpoint is quadratic
            if self._known is None:
                self._known = {**legacy, **super()._read_manifest()}
            return dict(self._known)

        def _commit(self, final: bool) -> list[Path]:
            if final and self.out.is_dir():
                kept = [n for n in self._read_manifest() if "/" in n and n.split("/", 1)[0] not in self.rewritten]
                self._written.update(kept)
            names = set(self._pending)
            moved = super()._commit(final)
            if self._known is not None:
                self._known.update(dict.fromkeys(names, self.command))
            return moved

    return _FleetSet()


def _write_robot(o, entry: RobotEntry, digest: str, outcome: RobotOutcome) -> None:
    """Write a finished robot's files into the fleet's set ``o``: calibrate's (if it converged) and ``fleet.json``.

    Both land in the same commit; a record lists its files, so one found without them is redone.
    """
    from . import __version__

    files = outcome.files if outcome.files is not None else _render(outcome).files
    assert files is not None
    rid = entry.robot_id
    for name, data in files.items():
        o.write_bytes(f"{rid}/{name}", data)
    rec = {
        "format": "casadical-fleet 1",
        "hash": digest,
        "casadical": __version__,
        "inputs": [str(p) for p in entry.inputs],
        "files": sorted(files),
        "row": _jsonable(outcome.row),
    }
    o.write_text(f"{rid}/{RECORD}", json.dumps(rec, indent=1) + "\n")
    o.rewritten.add(rid)


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (None if isinstance(v, float) and not np.isfinite(v) else v.item() if isinstance(v, np.generic) else v)
        for k, v in row.items()
    }


def _table(rows: dict[str, dict], order: list[str]) -> pd.DataFrame:
    df = pd.DataFrame([rows[r] for r in order if r in rows], columns=list(SUMMARY_COLUMNS))
    df["success"] = df["success"].astype(bool)
    df["iterations"] = df["iterations"].fillna(0).astype(int)
    for c in ("cal_rms_mm", "val_mean_mm", "val_max_mm", "time_s"):  # None from a stored record → NaN
        df[c] = pd.to_numeric(df[c], errors="coerce").astype(float)
    return df


# ------------------------------------------------------------------------------------------------- batch


def _prepare_batch(
    entries: list[RobotEntry], out: Path, force: bool, rows: dict, write, figures: bool = False
) -> list[tuple]:
    """Skip up-to-date robots, load the others here (once); returns [(entry, digest, task)] to run."""
    from .data import DataError
    from .model import ModelError

    todo = []
    models: dict = {}
    for e in entries:
        try:
            digest = e.digest(figures)
        except (OSError, ValueError) as exc:  # a missing or non-regular input: a row, no record (a rerun retries)
            rows[e.robot_id] = _row(e.robot_id, e.method, message=f"cannot read an input: {redact(str(exc))}")
            continue
        stored = None if force else _stored_row(out / e.robot_id, digest)
        if stored is not None:
            rows[e.robot_id] = {**stored, "run": "resumed"}
            continue
        try:
            task = _load(e, figures, models)
        except (ModelError, DataError, OSError, ValueError) as exc:
            outcome = RobotOutcome(_row(e.robot_id, e.method, message=redact(str(exc))))
            write(e, digest, outcome)
            rows[e.robot_id] = outcome.row
            continue
        todo.append((e, digest, task))
    return todo


def _check_robot_folders(out: Path, entries: list[RobotEntry]) -> dict[str, str]:
    """Refuse planted links and altered manifests in the robot folders; returns their older manifests' files."""
    from .outputs import _check_inside, preflight
    from .outputs import read_manifest as read_outputs

    legacy: dict[str, str] = {}
    for e in entries:  # a robot folder planted as a link (OUT/r01 → elsewhere), or links/entries in it: refused
        _check_inside(out, f"{e.robot_id}/{RECORD}", leaf=False)
        if (out / e.robot_id).is_dir():
            preflight(out / e.robot_id, e.inputs)
            legacy.update({f"{e.robot_id}/{n}": "calibrate-many" for n in read_outputs(out / e.robot_id)})
    return legacy


def run_fleet(
    manifest: str | Path,
    out: str | Path,
    jobs: int = -1,
    scheduler: Any = None,
    force: bool = False,
    default_method: str = "two-step",
    progress: bool = True,
    flush_s: float = 1.0,
    figures: bool = False,
) -> pd.DataFrame:
    """Calibrate every robot of ``manifest`` into ``out``; returns the fleet summary table.

    Parameters
    ----------
    manifest : path
        Fleet manifest CSV (see the module docstring).
    out : path
        Output folder: ``fleet_summary.csv`` and one folder per robot.
    jobs, scheduler
        Where the robots run (:func:`casadical.executor.run_unordered`).
    force : bool
        Redo robots whose outputs are up to date.
    default_method : str
        Method of rows that name none.
    progress : bool
        Progress bar on stderr (on a terminal only).
    flush_s : float
        The finished robots and ``fleet_summary.csv`` are committed at most this often while robots finish
        (and at the end); less often when a commit takes over a tenth of it.
    figures : bool
        Write each converged robot's ``report.md`` and ``figures/`` as ``calibrate`` does (drawn on the
        workers). Off by default, unlike ``calibrate``: for a 30-pose robot the figures cost more than the
        fit and the tables together, so a fleet draws them only when asked (``--figures``). Part of each
        robot's ``fleet.json`` hash.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`SUMMARY_COLUMNS`, in manifest order; ``run`` is ``new`` or ``resumed``.

    Raises
    ------
    FleetError
        If the manifest cannot be run (nothing is written then).
    """
    from .executor import run_unordered
    from .outputs import preflight
    from .progress import Progress

    entries = read_manifest(manifest, default_method)
    out = Path(out)
    inputs = [Path(manifest)] + [p for e in entries for p in e.inputs]
    preflight(out, inputs)
    legacy = _check_robot_folders(out, entries)
    order = [e.robot_id for e in entries]
    rows: dict[str, dict] = {}
    with _fleet_set(out, inputs, legacy) as o:

        def flush(commit: bool = True) -> None:
            o.write_csv("fleet_summary.csv", _table(rows, order), float_format="%.6g")
            if commit:
                o.checkpoint()

        todo = _prepare_batch(entries, out, force, rows, lambda e, d, oc: _write_robot(o, e, d, oc), figures)
        flush()
        last, wait = time.monotonic(), flush_s
        batches, models = _batches(todo, jobs, scheduler)
        where, i = [], 0  # batch → its [(entry, digest, task)]
        for b in batches:
            where.append(todo[i : i + len(b)])
            i += len(b)
        with Progress(len(todo), "calibrate-many", enabled=progress, unit="robot") as bar:
            for done in run_unordered(calibrate_batch, batches, jobs=jobs, scheduler=scheduler, shared=models):
                for k, (e, digest, _) in enumerate(where[done.index]):
                    if done.error:  # lost by the executor: a row, no record, so a rerun retries it
                        rows[e.robot_id] = _row(e.robot_id, e.method, message=f"run lost: {done.error}")
                    else:
                        _write_robot(o, e, digest, done.value[k])
                        rows[e.robot_id] = done.value[k].row
                bar.update(len(where[done.index]))
                if time.monotonic() - last >= wait:
                    t = time.monotonic()
                    flush()
                    last = time.monotonic()
                    # a commit rewrites the summary and the manifest (every robot's files): at most a tenth
                    # of the driver's time, however large the fleet
                    wait = max(flush_s, 10 * (last - t))
        flush(commit=False)  # the set's normal exit commits it
    return _table(rows, order)


# --------------------------------------------------------------------------------------- synthetic fleet


def write_synthetic_fleet(
    folder: str | Path,
    n_robots: int,
    base: str = "puma560",
    n_poses: int = 30,
    noise_mm: float = 0.02,
    seed: int = 0,
    bad: tuple[int, ...] = (),
) -> Path:
    """Write ``n_robots`` simulated robots and their manifest into ``folder``; returns the manifest path.

    Robot ``k`` is the built-in ``base`` model with its parameters perturbed
    (0.5° and 2 mm standard deviation, seed ``seed + k``), measured at
    ``n_poses`` random poses (uniform noise ``noise_mm``) for calibration and
    as many for validation. The start model of every robot is the nominal one.
    Robots listed in ``bad`` get a calibration file with a non-numeric cell.
    """
    from .problems import builtin_problems
    from .solvers.common import _kinematics
    from .synthetic import simulate_measurements

    folder = Path(folder)
    nominal = load_model(builtin_problems()[base])
    kin = _kinematics(nominal)  # one set of Functions: the robots differ in identified values only
    folder.mkdir(parents=True, exist_ok=True)
    write_model(nominal, folder / "nominal.txt", title=f"{base} nominal (start model of every robot)")
    lines = ["robot_id,model,calibration,validation"]
    for k in range(n_robots):
        rng = np.random.default_rng(seed + k)
        eta = nominal.eta_nominal.copy()
        eta[nominal.rot_index] += np.radians(0.5) * rng.standard_normal(nominal.n_rot)
        eta[nominal.trans_index] += 2.0 * rng.standard_normal(nominal.n_trans)
        rid = f"robot{k:04d}"
        d = folder / rid
        d.mkdir(exist_ok=True)
        for name, s in (("cal.csv", seed + k), ("val.csv", seed + 10_000 + k)):
            write_measurements(
                simulate_measurements(nominal, n_poses, seed=s, noise_mm=noise_mm, eta=eta, kin=kin), d / name
            )
        if k in bad:
            text = (d / "cal.csv").read_text().splitlines()
            cells = text[3].split(",")
            cells[-1] = "n/a"
            text[3] = ",".join(cells)
            (d / "cal.csv").write_text("\n".join(text) + "\n")
        lines.append(f"{rid},nominal.txt,{rid}/cal.csv,{rid}/val.csv")
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")
    return folder / "manifest.csv"

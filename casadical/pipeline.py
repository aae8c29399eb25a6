"""One calibration run, step by step: load → solve → analyse → tables → write.

Used by ``casadical calibrate`` (:mod:`casadical.cli.calibrate`) and
``calibrate-many`` (:mod:`casadical.fleet`), so a robot of a fleet gets exactly
the files ``calibrate`` writes. The steps:

* :func:`load_inputs` — model and measurement files → ``(model, cal, val)``;
* :func:`solve_methods` — every method on one prepared problem → results
  (a method that raises is a failed result, never the end of the run);
* :func:`result_tables` — residuals, quality warnings (:mod:`casadical.assess`),
  ``parameters``/``residuals``/``summary``/``correlations`` tables;
* :func:`write_outputs` — the tables, calibrated models and ``report.md`` as
  one output set (:class:`casadical.outputs.OutputSet`).

:func:`calibration_tables` runs solve → tables on loaded data and
:func:`run_calibration` runs load → tables. Nothing below this module
(solvers, analysis, report) imports it; the CLI and the fleet do.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .analysis import PoseResiduals, position_errors, rotation_errors
from .analysis import residuals as residuals_of
from .assess import quality_warnings, unit_hints
from .contact_data import has_contact_columns, load_contacts, setup_residuals
from .data import Measurements, load_measurements
from .methods import FIT_OPTIONS
from .model import RobotModel, load_model
from .outputs import RESIDUALS_ALL_MAX
from .report import ResidualColumns, correlations_table, parameters_table, residual_frame, residual_table, summary_table
from .result import CalibrationResult, Status
from .signals import checkpoint, held
from .solvers import Options, parse_method_spec, prepare, refit_without_outliers, solve_prepared
from .solvers.common import _kinematics, finish
from .solvers.spec import MethodSpec
from .threads import single_thread

if TYPE_CHECKING:  # pragma: no cover
    from .problem import Prepared

__all__ = [
    "load_inputs",
    "run_calibration",
    "calibration_tables",
    "solve_methods",
    "result_tables",
    "write_outputs",
    "calibrated_models",
    "residual_summary",
    "joint_values",
    "split_options",
    "FIT_OPTIONS",
    "RESIDUALS_ALL_MAX",
]


def split_options(options: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """One flat options dict → (:class:`Options` fields, fit options, method options)."""
    fields = {f.name for f in dataclasses.fields(Options)}
    common = {k: v for k, v in options.items() if k in fields}
    fit = {k: v for k, v in options.items() if k in FIT_OPTIONS}
    specific = {k: v for k, v in options.items() if k not in fields and k not in FIT_OPTIONS}
    return common, fit, specific


# ------------------------------------------------------------------------------------------------- load


def load_inputs(
    model_path: str, data_path: str, validate: str | None = None, orientation: str | None = None
) -> tuple[RobotModel, Measurements, Measurements | None]:
    """Read the model (a file or a built-in problem's name) and the calibration and validation data."""
    from .problems import resolve_model

    model = load_model(resolve_model(model_path))
    check = None if orientation is None else orientation != "none"  # rotations checked when the fit uses them
    if has_contact_columns(data_path):  # point/plane columns: socket and plane rows (casadical.contact_data)
        cal: Measurements = load_contacts(data_path, model, check)
    else:
        cal = load_measurements(data_path, model, check_rotations=check)
    val = load_measurements(validate, model, check_rotations=check) if validate else None
    return model, cal, val


def run_calibration(
    model_path: str,
    data_path: str,
    methods: list,
    validate: str | None = None,
    method_options: dict | None = None,
    opts: Options | None = None,
    progress=None,
    fit: dict | None = None,
    fixed: list[str] | None = None,
):
    """Load the files and calibrate with each method; returns (model, results, tables dict, uncertainties).

    See :func:`calibration_tables` for the arguments.
    """
    model, cal, val = load_inputs(model_path, data_path, validate, (fit or {}).get("orientation"))
    fit = dict(fit or {})
    if callable(fit.get("setups")):  # a CLI's setups are built from the model and data just read
        fit["setups"] = fit["setups"](model, cal)
    results, tables, uncs = calibration_tables(model, cal, val, methods, method_options, opts, progress, fit, fixed)
    return model, results, tables, uncs


def calibration_tables(
    model: RobotModel,
    cal: Measurements,
    val: Measurements | None,
    methods: list,
    method_options: dict | None = None,
    opts: Options | None = None,
    progress=None,
    fit: dict | None = None,
    fixed: list[str] | None = None,
    start_residuals: bool = True,
):
    """Calibrate loaded ``model`` on ``cal`` with each method; returns (results, tables dict, uncertainties).

    The computation of ``calibrate`` without file reading (``calibrate-many``
    runs it on a worker with data sent by value). ``methods`` are names or
    specs (``standard:scaling=thesis``); ``method_options`` maps a base
    method name to options applied under the spec's own. ``fit``:
    ``orientation``, ``sigma_pos`` (mm), ``sigma_rot`` (deg), ``loss``,
    ``f_scale``, ``reject_outliers`` (see :func:`casadical.solvers.calibrate`).
    ``tables['_notes']`` holds the notes on the data and model (printed once);
    the uncertainties map each converged method's label to its
    :class:`~casadical.uncertainty.UncertaintyResult` (all picklable). Without ``start_residuals``
    ``tables['_start']`` (the start model's residuals, for the figures only) is not computed.
    """
    # one BLAS thread for the rank, conditioning and uncertainty decompositions too: 1.4 ms for a 6000 × 27
    # SVD on one thread, 0.2 s on two when another process holds a core (casadical.threads)
    with single_thread():
        fit = dict(fit or {})
        fit_cal = cal
        if cal.n_targets > 1 or len(model.tool_groups) > 1:  # several targets: target 1 + a Targets setup
            from .observations.targets import split_targets

            fit_cal, more = split_targets(model, cal, fit.get("sigma_pos"))
            fit["setups"] = [*fit.get("setups", []), *more]
            if val is not None:  # the validation data must have the same targets
                split_targets(model, val)
        results, prep = solve_methods(model, fit_cal, methods, method_options, opts, progress, fit, fixed)
        if fit_cal is not cal:  # several targets: every pose counts, also one without target 1
            for r in results:
                r.n_poses = cal.M
        compile_times(results)
        # with setups the results' η holds the setup's parameters too (prep.model: off the chain)
        tables = result_tables(prep.model, cal, val, results, fit, start_residuals)
        joints = tables.pop("_joints")
        notes = list(prep.messages) + _target_notes(model, tables["residuals"])
        tables.update(_notes=notes, _joints=joints)  # the key order calibrate always had
        uncs = {r.label: r.uncertainty for r in results if r.success and r.uncertainty is not None}
        return results, tables, uncs


# ------------------------------------------------------------------------------------------------ solve


def compile_times(results: list) -> None:
    """Wait for background kernel builds, then put each result's compile seconds in ``timings['compile_s']``.

    A new robot's fused kernel compiles in the background while its first solve runs on CasADi's VM
    (:mod:`casadical.compile`); the command would wait for it at exit anyway, and summary.csv reports it.
    """
    from .compile import join_background

    if any(getattr(r, "compile_timer", None) is not None for r in results):
        # a signal now waits for the build (a second or two) instead of cutting it: the compiler is reaped
        # and the library cached, as at exit (casadical.compile); then the signal ends the command
        with held():
            join_background()
    for r in results:
        ct = getattr(r, "compile_timer", None)
        if ct is not None:
            r.timings["compile_s"] = ct.seconds
            r.compile_timer = None  # values only from here on (results are pickled by fleets)


def solve_methods(
    model: RobotModel,
    cal: Measurements,
    methods: list,
    method_options: dict | None = None,
    opts: Options | None = None,
    progress: Callable[[str], None] | None = None,
    fit: dict | None = None,
    fixed: list[str] | None = None,
):
    """Prepare once and solve with every method; returns (results, prepared problem).

    A method that raises becomes a failed result (``--method all`` goes on with the others).
    """
    fit = dict(fit or {})
    reject = bool(fit.pop("reject_outliers", False))
    solve_kw = {k: fit.pop(k) for k in ("loss", "f_scale") if k in fit}
    opts = opts or Options()
    prep = prepare(model, cal, opts, fixed=fixed, **fit)
    checkpoint()  # a Ctrl-C that CasADi's wrappers swallowed while building the problem (casadical.signals)
    fit["fixed"] = fixed
    results: list[CalibrationResult] = []
    subsets: dict[tuple, Prepared] = {}
    for spec in map(parse_method_spec, methods):
        if progress:
            progress(f"calibrating with {spec.label} ...")
        kw = {**(method_options or {}).get(spec.method, {}), **spec.solver_options}
        try:
            res = _solve_one(model, cal, prep, spec, opts, kw, solve_kw, fit, reject, subsets)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as exc:
            # one method's failure never stops the others (--method all): it is a failed result
            res = finish(
                prep,
                spec.method,
                prep.eta0.copy(),
                f"{Status.FAILED}: {type(exc).__name__}",
                f"{spec.label} raised {type(exc).__name__}: {exc}",
                0,
                [],
                0.0,
                conditioning=False,
            )
            res.variant = getattr(spec, "variant", "") or ""
        checkpoint()
        results.append(res)
        if progress:
            c = res.timings.get("compile_s", 0.0)
            note = f", {c:.1f} s compiling kernels for this robot, once" if c > 0.05 else ""
            progress(f"{res.label}: {res.iterations} iterations, {res.status} ({res.time_s:.2f} s solve{note})")
    return results, prep


def _solve_one(
    model, cal, prep, spec: MethodSpec, opts: Options, kw: dict, solve_kw: dict, fit: dict, reject: bool, subsets: dict
) -> CalibrationResult:
    """One method on the prepared problem (and its refit without outliers if asked)."""
    o = Options(**{**vars(opts), **spec.common_options}) if spec.common_options else opts
    res = solve_prepared(prep, spec.method, o, **solve_kw, **kw)
    if reject:

        def _prep(meas):
            key = tuple(meas.pose)
            if key not in subsets:
                subsets[key] = prepare(model, meas, o, **fit)
            return subsets[key]

        res = refit_without_outliers(
            model, cal, res, _prep, lambda p: solve_prepared(p, spec.method, o, **solve_kw, **kw)
        )
    res.variant = spec.variant
    return res


# ------------------------------------------------------------------------------------- analyse, tables


def result_tables(
    model: RobotModel,
    cal: Measurements,
    val: Measurements | None,
    results: list,
    fit: dict | None = None,
    start_residuals: bool = True,
) -> dict:
    """Residuals, quality warnings (attached to the results) and the output tables of ``calibrate``.

    ``tables['_start']``, the start model's residuals, is drawn in the figures only: without
    ``start_residuals`` it is an empty table (a fleet without figures saves its kinematics and table).
    """
    import pandas as pd

    fit = fit or {}
    sets = {"calibration": cal, "validation": val}
    sig: dict[str, Any] = {"sigma_pos": fit.get("sigma_pos"), "sigma_rot": fit.get("sigma_rot")}
    if len(model.tool_groups) > 1:  # several targets: residuals per target (column 'target')
        residuals, start, kin = _target_residuals(model, sets, results, sig, start_residuals)
        cal = cal.target(0)
    else:
        kin = _kinematics(model)
        setups = fit.get("setups") or []  # their own rows (sockets, planes: casadical.contact_data)
        residuals = residual_frame(
            residuals_of(results, model, kin, sets, **sig) + setup_residuals(results, model, setups)
        )
        start = _start_frame(model, kin, sets, setups) if start_residuals else pd.DataFrame()
    _attach_warnings(model, cal, kin, results, residuals)
    return {
        "parameters": parameters_table(model, results),
        "residuals": residuals,
        "summary": summary_table(results, residuals),
        "correlations": correlations_table(results),
        "_start": start,
        "_joints": joint_values(model, sets),
    }


def _start_frame(model: RobotModel, kin, sets: dict, setups: list):
    """``tables['_start']``: the start model's error per pose, for the figures (method ``start``).

    Columns method, variant, set, pose, error_mm (and rot_error_deg where the set has rotations and the
    model marks them measured): the figures draw only these, so no dx/dy/dz and no outlier flags (whose
    robust scale took 0.14 s for 10⁶ poses); 13 bytes a pose instead of 40.
    """
    eta = model.eta_nominal
    runs = []
    for name, meas in sets.items():
        if meas is None or meas.M == 0:  # e.g. sockets/planes only: no measured point
            continue
        er = rotation_errors(kin, model, eta, meas) if meas.R is not None and model.has_orientation else None
        d = position_errors(kin, model, eta, meas)
        runs.append(PoseResiduals("start", "", name, np.asarray(meas.pose), d, er, np.zeros(meas.M, bool)))
    return residual_frame(runs + setup_residuals([], model, setups, True), errors_only=True)


def _target_notes(model: RobotModel, residuals) -> list[str]:
    """One note on the targets with each method's calibration (and validation) error per target."""
    if "target" not in getattr(residuals, "columns", ()):
        return []
    labels = list(dict.fromkeys(residuals["target"]))
    parts = []
    for (m, v, st), g in residuals.groupby(["method", "variant", "set"], sort=False, observed=True):
        e = g.groupby("target", sort=False)["error_mm"].agg(["mean", "max"])
        per = ", ".join(f"{t}: {e.loc[t, 'mean']:.4g}/{e.loc[t, 'max']:.4g}" for t in labels if t in e.index)
        parts.append(f"{m}{':' + v if v else ''} {st} {per}")
    tools = ", ".join(f"{t} by {g}" for t, g in zip(labels, model.tool_groups))
    return [f"{len(labels)} targets per pose ({tools}); position error mean/max mm per target: " + "; ".join(parts)]


def _target_residuals(model: RobotModel, sets: dict, results: list, sig: dict, with_start: bool = True):
    """(residuals, start residuals, target 1's kinematics) of each target by its own tool block."""
    import pandas as pd

    tools = model.tool_groups
    done: list = []
    start: list = []
    kin0 = None
    for k, g in enumerate(tools):
        kin = _kinematics(model, frozenset(t for t in tools if t != g))
        kin0 = kin0 or kin
        sub = {n: (m.target(k) if m is not None else None) for n, m in sets.items()}
        labels = next((m.target_labels for m in sets.values() if m is not None and m.target_labels), None)
        for out, kw in ((done, {}), (start, {"include_start": True}))[: 2 if with_start else 1]:
            df = residual_table([] if kw else results, model, kin, sub, **sig, **kw)
            if kw:  # the start's errors only, as _start_frame
                df = df[[c for c in ("method", "variant", "set", "pose", "error_mm", "rot_error_deg") if c in df]]
            df.insert(3, "target", (labels or range(1, len(tools) + 1))[k])
            out.append(df)
    return pd.concat(done, ignore_index=True), pd.concat(start, ignore_index=True) if start else pd.DataFrame(), kin0


def joint_values(model: RobotModel, sets: dict) -> dict:
    """``tables['_joints']``: each set's joint values (file units, the residuals' pose order) and axis labels.

    Labels are ``q1 (deg)``, or with the model's joint names (:func:`casadical.data.joint_names`)
    ``q1 shoulder_pan_joint (deg)``; for the residual-versus-joint figures.
    """
    from .data import joint_names

    names = joint_names(model) or [""] * model.n_joints
    labels = [f"q{k} {n} ({e.unit})".replace("  ", " ") for k, (n, e) in enumerate(zip(names, model.joints), 1)]
    return {"labels": labels, "sets": {k: m.q for k, m in sets.items() if m is not None}}


def _attach_warnings(model, cal, kin, results, residuals) -> None:
    """Unit hints on the data and quality warnings on each converged result (casadical.assess)."""
    hints = unit_hints(model, cal, kin)
    cols = ResidualColumns(residuals)
    for res in results:
        mine = cols.of(res)
        errs = {k: cols.values("error_mm", mine & cols.in_set(k)) for k in ("calibration", "validation")}
        se = None
        if res.success:
            with contextlib.suppress(Exception):  # standard errors in file units, NaN where not identified
                d = res.std_errors
                se = np.array([d.get(n, np.nan) for n in model.names], float)
        new = hints + (quality_warnings(res, model, se, errs["calibration"], errs["validation"]) if res.success else [])
        res.warnings.extend(w for w in new if w not in res.warnings)
        res.extra["quality_warnings"] = new


def calibrated_models(model: RobotModel, results: list, model_path: str, data_path: str) -> dict[str, str]:
    """``model.txt`` (one method) or ``model_<method>.txt`` (several) for each converged method.

    B.1 format with the calibrated values as start values (17 significant
    digits), the ``i`` flags and the source file's comments kept, so
    ``fk``, ``identifiability``, ``design``, ``export-c`` and ``export-urdf``
    take it directly. A variant's ``:``, ``=`` and ``,`` become ``_`` in the name.
    """
    import re

    from .modelbuild import calibrated_model_text
    from .problems import resolve_model

    text = Path(resolve_model(model_path)).read_text()
    robot = model.chain_only()  # a setup's parameters (sockets, planes) are not the robot's: last in η
    out = {}
    for r in results:
        if not r.success:
            continue
        name = "model.txt" if len(results) == 1 else f"model_{re.sub(r'[^A-Za-z0-9.-]+', '_', r.label)}.txt"
        out[name] = calibrated_model_text(
            robot,
            np.asarray(r.eta)[: robot.n_params],
            text,
            f"calibrated by casadical calibrate --method {r.label} on {Path(data_path).name}",
        )
    return out


def residual_summary(residuals):
    """Per method and set: poses and error statistics (mm) — ``residuals_summary`` for huge data."""
    import pandas as pd

    rows = []
    for (m, v, st), g in residuals.groupby(["method", "variant", "set"], sort=False, observed=True):
        e = g["error_mm"].to_numpy()
        q = np.percentile(e, [50, 95, 99]) if e.size else [np.nan] * 3
        rows.append(
            {
                "method": m,
                "variant": v,
                "set": st,
                "poses": int(e.size),
                "mean_mm": float(e.mean()),
                "rms_mm": float(np.sqrt(np.mean(e**2))),
                "p50_mm": q[0],
                "p95_mm": q[1],
                "p99_mm": q[2],
                "max_mm": float(e.max()),
            }
        )
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------------------------------ write


def write_outputs(
    out: Path,
    tables: dict,
    uncs=None,
    inputs=(),
    models: dict | None = None,
    fmt: str = "csv",
    residuals: str = "all",
    report=None,
    command: str = "calibrate",
) -> list[Path]:
    """Write the calibration tables, calibrated models and report.md with its figures into ``out`` as one set.

    ``fmt`` is ``csv`` or ``parquet``; ``residuals`` is ``all`` (every pose),
    ``summary`` (``residuals_summary``: statistics per method and set) or
    ``none``. ``uncs`` is unused (correlations come from
    ``tables['correlations']``; kept for callers of the older signature).
    ``report(path_of) → (figure names, report.md text)`` draws the figures to
    ``path_of("figures/NAME")``, or returns a function giving that pair once
    they are drawn (called after the tables are written); None writes no
    report.
    """
    from .outputs import OutputSet

    tabs = {k: tables[k] for k in ("parameters", "residuals", "summary", "correlations") if k in tables}
    res = tabs.pop("residuals", None)
    if res is not None and residuals == "all":
        tabs["residuals"] = res
    elif res is not None and residuals == "summary":
        tabs["residuals_summary"] = residual_summary(res)
    with OutputSet(out, command=command, inputs=inputs) as o:
        # the report first: it may draw its figures in the background while the tables are written
        pending = report(lambda name: o.path(f"figures/{name}")) if report is not None else None
        for k, df in tabs.items():
            _write_table(o, k, df, fmt)
        for name, text in (models or {}).items():
            o.write_text(name, text)
        if pending is not None:
            figs, md = pending() if callable(pending) else pending
            o.write_text("report.md", md)
    return o.committed


def _write_table(o, name: str, df, fmt: str) -> None:
    try:
        import pyarrow as pa
        import pyarrow.csv as pcsv
    except ImportError:
        pa = None
    if fmt == "parquet":
        if pa is None:
            raise ValueError("--format parquet needs pyarrow: pip install 'casadical[large]'")
        df.to_parquet(o.path(f"{name}.parquet"), index=False)
    elif len(df) > 10_000 and pa is not None:  # pyarrow's writer: ~10× pandas' (0.09 s vs 0.9 s, 10⁵ rows)
        pcsv.write_csv(
            pa.Table.from_pandas(df, preserve_index=False),
            o.path(f"{name}.csv"),
            pcsv.WriteOptions(quoting_style="needed"),
        )
    else:
        o.write_csv(f"{name}.csv", df, float_format="%.10g")

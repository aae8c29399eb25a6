"""``casadical calibrate``: calibrate a model on measurements, print a fit report, write the output set.

Outputs (in ``--out DIR``, default ``casadical_out/calibrate``): ``parameters.csv``
(long: one row per method and parameter), ``residuals.csv``, ``summary.csv``,
``correlations.csv`` and ``report.md`` with its figures in ``figures/``.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np

from ..data import load_measurements
from ..model import load_model
from ..report import (SIGN_CONVENTION, correlations_table, fit_report, format_summary, json_summary,
                      parameters_table, residual_table, summary_stats, summary_table)
from ..solvers import METHODS, Options, parse_method_spec, prepare, refit_without_outliers, solve_prepared
from ..solvers.common import _kinematics
from ..threads import single_thread
from ..solvers.spec import METHOD_OPTIONS, MethodSpec
from ..outputs import preflight
from ..assess import quality_warnings, unit_hints
from ..result import Status
from ..solvers.common import finish
from . import positive_float, positive_int
from .options import OUT_HELP, default_out

__all__ = ["register", "run_calibration", "calibration_tables", "write_outputs", "calibrated_models", "method_specs"]

_DEFAULTS = Options()


def method_specs(texts: list[str]) -> list[MethodSpec]:
    """Parse ``--method`` values; ``all`` expands to every method."""
    out: list[MethodSpec] = []
    for t in texts:
        out += [parse_method_spec(m) for m in METHODS] if t == "all" else [parse_method_spec(t)]
    labels = [s.label for s in out]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"--method: {', '.join(dup)} given twice")
    return out


def _method_options(spec: MethodSpec, flags: dict) -> dict:
    """Flag values the method accepts, overridden by the spec's own ``key=value``."""
    kw = {k: v for k, v in flags.items() if v is not None and k in METHOD_OPTIONS[spec.method]}
    kw.update(spec.solver_options)
    return kw


def _solve_one(model, cal, prep, spec: MethodSpec, opts: Options, kw: dict, solve_kw: dict, fit: dict,
               reject: bool, subsets: dict):
    """One method on the prepared problem (and its refit without outliers if asked)."""
    o = Options(**{**vars(opts), **spec.common_options}) if spec.common_options else opts
    res = solve_prepared(prep, spec.method, o, **solve_kw, **kw)
    if reject:
        def _prep(meas):
            key = tuple(meas.pose)
            if key not in subsets:
                subsets[key] = prepare(model, meas, o, **fit)
            return subsets[key]
        res = refit_without_outliers(model, cal, res, _prep,
                                     lambda p: solve_prepared(p, spec.method, o, **solve_kw, **kw))
    res.variant = spec.variant
    return res


def run_calibration(model_path: str, data_path: str, methods: list, validate: str | None = None,
                    method_options: dict | None = None, opts: Options | None = None, progress=None,
                    fit: dict | None = None, fixed: list[str] | None = None):
    """Load the files and calibrate with each method; returns (model, results, tables dict, uncertainties).

    See :func:`calibration_tables` for the arguments.
    """
    from ..problems import resolve_model

    model = load_model(resolve_model(model_path))
    o = (fit or {}).get("orientation")
    check = None if o is None else o != "none"  # rotations are checked when the fit uses them
    cal = load_measurements(data_path, model, check_rotations=check)
    val = load_measurements(validate, model, check_rotations=check) if validate else None
    results, tables, uncs = calibration_tables(model, cal, val, methods, method_options, opts, progress, fit, fixed)
    return model, results, tables, uncs


def calibration_tables(model, cal, val, methods: list, method_options: dict | None = None,
                       opts: Options | None = None, progress=None, fit: dict | None = None,
                       fixed: list[str] | None = None):
    """Calibrate loaded ``model`` on ``cal`` with each method; returns (results, tables dict, uncertainties).

    The computation of ``calibrate`` without file reading (``calibrate-many``
    runs it on a worker with data sent by value). ``methods`` are names or
    specs (``standard:scaling=thesis``); ``method_options`` maps a base
    method name to options applied under the spec's own. ``fit``:
    ``orientation``, ``sigma_pos`` (mm), ``sigma_rot`` (deg), ``loss``,
    ``f_scale``, ``reject_outliers`` (see :func:`casadical.solvers.calibrate`).
    ``tables['_notes']`` holds the notes on the data and model (printed once);
    the uncertainties map each converged method's label to its
    :class:`~casadical.uncertainty.UncertaintyResult` (all picklable).
    """
    # one BLAS thread for the rank, conditioning and uncertainty decompositions too: 1.4 ms for a 6000 × 27
    # SVD on one thread, 0.2 s on two when another process holds a core (casadical.threads)
    with single_thread():
        return _tables(model, cal, val, methods, method_options, opts, progress, fit, fixed)


def _tables(model, cal, val, methods, method_options, opts, progress, fit, fixed):
    fit = dict(fit or {})
    reject = bool(fit.pop("reject_outliers", False))
    solve_kw = {k: fit.pop(k) for k in ("loss", "f_scale") if k in fit}
    opts = opts or Options()
    prep = prepare(model, cal, opts, fixed=fixed, **fit)
    fit["fixed"] = fixed
    kin = _kinematics(model)
    results, subsets = [], {}
    for spec in map(parse_method_spec, methods):
        if progress:
            progress(f"calibrating with {spec.label} ...")
        kw = {**(method_options or {}).get(spec.method, {}), **spec.solver_options}
        try:
            res = _solve_one(model, cal, prep, spec, opts, kw, solve_kw, fit, reject, subsets)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as exc:
            # one method's failure never stops the others (--method all): it is a failed result
            res = finish(prep, spec.method, prep.eta0.copy(), f"{Status.FAILED}: {type(exc).__name__}",
                         f"{spec.label} raised {type(exc).__name__}: {exc}", 0, [], 0.0, conditioning=False)
            res.variant = getattr(spec, "variant", "") or ""
        results.append(res)
        if progress:
            progress(f"{res.label}: {res.iterations} iterations, {res.status} ({res.time_s:.2f} s solve)")
    sets = {"calibration": cal, "validation": val}
    sig = {"sigma_pos": fit.get("sigma_pos"), "sigma_rot": fit.get("sigma_rot")}
    residuals = residual_table(results, model, kin, sets, **sig)
    _attach_warnings(model, cal, kin, results, residuals)
    tables = {
        "parameters": parameters_table(model, results),
        "residuals": residuals,
        "summary": summary_table(results, residuals),
        "correlations": correlations_table(results),
        "_start": residual_table([], model, kin, sets, include_start=True, **sig),
        "_notes": list(prep.messages),
        "_joints": joint_values(model, sets),
    }
    uncs = {r.label: r.uncertainty for r in results if r.success and r.uncertainty is not None}
    return results, tables, uncs


def joint_values(model, sets: dict) -> dict:
    """``tables['_joints']``: each set's joint values (file units, the residuals' pose order) and axis labels.

    Labels are ``q1 (deg)``, or with the model's joint names (:func:`casadical.data.joint_names`)
    ``q1 shoulder_pan_joint (deg)``; for the residual-versus-joint figures.
    """
    from ..data import joint_names

    names = joint_names(model) or [""] * model.n_joints
    labels = [f"q{k} {n} ({e.unit})".replace("  ", " ") for k, (n, e) in enumerate(zip(names, model.joints), 1)]
    return {"labels": labels, "sets": {k: m.q for k, m in sets.items() if m is not None}}


def _attach_warnings(model, cal, kin, results, residuals) -> None:
    """Unit hints on the data and quality warnings on each converged result (casadical.assess)."""
    hints = unit_hints(model, cal, kin)
    for res in results:
        r = residuals[residuals["method"] == res.method]
        if "variant" in r.columns:
            r = r[r["variant"] == res.variant]
        errs = {k: r[r["set"] == k]["error_mm"].to_numpy() for k in ("calibration", "validation")}
        se = None
        if res.success:
            with contextlib.suppress(Exception):  # standard errors in file units, NaN where not identified
                d = res.std_errors
                se = np.array([d.get(n, np.nan) for n in model.names], float)
        new = hints + (quality_warnings(res, model, se, errs["calibration"], errs["validation"])
                       if res.success else [])
        res.warnings.extend(w for w in new if w not in res.warnings)
        res.extra["quality_warnings"] = new


def _print_warnings(results) -> None:
    """Each quality warning once, on a line starting ``warning:``, with the methods it concerns."""
    qw = [r.extra.get("quality_warnings", []) for r in results]
    for w in dict.fromkeys(w for ws in qw for w in ws):
        who = [r.label for r, ws in zip(results, qw) if w in ws]
        prefix = "" if len(who) == len(results) else ", ".join(who) + ": "
        print(f"warning: {prefix}{w}", file=sys.stderr)


def calibrated_models(model, results, model_path: str, data_path: str) -> dict[str, str]:
    """``model.txt`` (one method) or ``model_<method>.txt`` (several) for each converged method.

    B.1 format with the calibrated values as start values (17 significant
    digits), the ``i`` flags and the source file's comments kept, so
    ``fk``, ``identifiability``, ``design``, ``export-c`` and ``export-urdf``
    take it directly. A variant's ``:``, ``=`` and ``,`` become ``_`` in the name.
    """
    import re

    from ..modelbuild import calibrated_model_text

    from ..problems import resolve_model

    text = Path(resolve_model(model_path)).read_text()
    out = {}
    for r in results:
        if not r.success:
            continue
        name = "model.txt" if len(results) == 1 else f"model_{re.sub(r'[^A-Za-z0-9.-]+', '_', r.label)}.txt"
        out[name] = calibrated_model_text(model, r.eta, text,
                                          f"calibrated by casadical calibrate --method {r.label} on "
                                          f"{Path(data_path).name}")
    return out


#: above this many calibration poses ``--residuals`` defaults to ``summary``
RESIDUALS_ALL_MAX = 100_000


def residual_summary(residuals):
    """Per method and set: poses and error statistics (mm) — ``residuals_summary`` for huge data."""
    import pandas as pd

    rows = []
    for (m, v, st), g in residuals.groupby(["method", "variant", "set"], sort=False, observed=True):
        e = g["error_mm"].to_numpy()
        q = np.percentile(e, [50, 95, 99]) if e.size else [np.nan] * 3
        rows.append({"method": m, "variant": v, "set": st, "poses": int(e.size), "mean_mm": float(e.mean()),
                     "rms_mm": float(np.sqrt(np.mean(e ** 2))), "p50_mm": q[0], "p95_mm": q[1], "p99_mm": q[2],
                     "max_mm": float(e.max())})
    return pd.DataFrame(rows)


def write_outputs(out: Path, tables: dict, uncs=None, inputs=(), models: dict | None = None, fmt: str = "csv",
                  residuals: str = "all", report=None) -> list[Path]:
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
    from ..outputs import OutputSet

    tabs = {k: tables[k] for k in ("parameters", "residuals", "summary", "correlations") if k in tables}
    res = tabs.pop("residuals", None)
    if res is not None and residuals == "all":
        tabs["residuals"] = res
    elif res is not None and residuals == "summary":
        tabs["residuals_summary"] = residual_summary(res)
    with OutputSet(out, command="calibrate", inputs=inputs) as o:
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
        pcsv.write_csv(pa.Table.from_pandas(df, preserve_index=False), o.path(f"{name}.csv"),
                       pcsv.WriteOptions(quoting_style="needed"))
    else:
        o.write_csv(f"{name}.csv", df, float_format="%.10g")


def _print_report(args, model, results, tables) -> None:
    """Console output by verbosity: -q nothing, default fit reports + summary, -v also iteration history."""
    if args.quiet:
        return
    print(f"model {model.source}: {model.n_params} parameters (N_R = {model.n_rot}, N_T = {model.n_trans}); "
          f"data {args.data}")
    notes = tables["_notes"]
    if notes:
        print("notes on the data and model:")
        for m in notes:
            print(f"  {m}")
    for r in results:
        print()
        print(fit_report(r, skip_notes=notes, extra_stats=summary_stats(tables["summary"], r)))
        if args.verbose:
            for h in r.history:
                print("    " + ", ".join(f"{k} {v:.6g}" if isinstance(v, float) else f"{k} {v}"
                                         for k, v in h.items()))
    print()
    print(format_summary(tables["summary"]))
    if len(results) > 1:
        v = tables["summary"]["val_mean_mm"].to_numpy()
        if np.all(np.isfinite(v)):
            print(f"\nvalidation mean error spread across methods: {np.ptp(v):.3g} mm")


def _cmd_calibrate(args) -> int:
    from ..figure_worker import FigureWorker

    specs = method_specs(args.method)
    preflight(args.out, [args.model, args.data] + ([args.validate] if args.validate else []))
    # started first: the worker imports matplotlib while this process loads and solves
    with FigureWorker() if not args.no_figures else contextlib.nullcontext() as worker:
        return _calibrate(args, specs, worker)


def _report(model, results, tables, args, worker):
    """``report`` of :func:`write_outputs`: the figures go to ``worker`` (drawn in-process if it fails)."""
    from ..report_figures import draw, figure_jobs, report_markdown

    def report(path_of):
        jobs = [(path_of(name), kind, data) for name, kind, data in figure_jobs(results, tables)]
        figs = [Path(p).name for p, _, _ in jobs]
        md = report_markdown(model, results, tables, args, figs)
        sent = worker is not None and worker.draw(jobs)

        def finish():
            if not (sent and worker.wait()):
                if sent and not args.quiet:
                    print(f"casadical calibrate: note: drawing the figures in-process ({worker.reason})",
                          file=sys.stderr)
                for p, kind, data in jobs:
                    draw(kind, data, p)
            return figs, md
        return finish
    return report


def _calibrate(args, specs: list[MethodSpec], worker) -> int:
    from .. import __version__

    flags = {"scaling": args.scaling, "linear_solver": args.linear_solver, "precision": args.precision,
             "jacobian": args.jacobian, "hessian": args.hessian, "backend": args.backend}
    opts = Options(max_iter=args.max_iter, xtol=args.xtol, ftol=args.ftol, gtol=args.gtol)
    inputs = [args.model, args.data] + ([args.validate] if args.validate else [])
    t0 = time.perf_counter()
    progress = None if args.quiet else (lambda s: print(f"{s} [{time.perf_counter() - t0:.1f} s]", file=sys.stderr,
                                                        flush=True))
    fit = {"orientation": args.orientation, "sigma_pos": args.sigma_pos, "sigma_rot": args.sigma_rot,
           "loss": args.loss, "f_scale": args.f_scale, "reject_outliers": args.reject_outliers}
    model, results, tables, _ = run_calibration(
        args.model, args.data, [s.label for s in specs], args.validate,
        {s.method: _method_options(parse_method_spec(s.method), flags) for s in specs}, opts,
        progress=progress, fit=fit, fixed=args.fixed)
    _print_report(args, model, results, tables)
    _print_warnings(results)
    args.json_doc = json_summary(tables["summary"], tables["parameters"], __version__)
    failed = [r for r in results if not r.success]
    if failed and not args.allow_failure:
        for r in failed:
            what = (r.message.split(" | ")[0] if r.status.startswith(Status.UNDERDETERMINED)
                    else f"did not converge: {r.status}: {r.message}")
            print(f"casadical calibrate: error: {r.label}: {what}", file=sys.stderr)
        print(f"casadical calibrate: nothing written to {args.out} (use --allow-failure to write anyway, "
              "or try --method varpro, which is damped, or a better start model)", file=sys.stderr)
        return 1 if len(results) > 1 else 3
    out = Path(args.out)
    models = calibrated_models(model, results, args.model, args.data)
    from ..compensation import covariance_files  # covariance.csv, read by compensate
    models.update(covariance_files(model, results))
    resid = args.residuals
    if resid is None:
        n_rows = len(tables["residuals"]) // max(len(results), 1)  # poses (calibration + validation) per method
        resid = "all" if n_rows <= RESIDUALS_ALL_MAX else "summary"
        if resid == "summary":
            print(f"casadical calibrate: note: more than {RESIDUALS_ALL_MAX} poses: writing residuals_summary "
                  "instead of every pose's residual (--residuals all writes them)", file=sys.stderr)
    written = write_outputs(out, tables, None, inputs, models, fmt=args.format, residuals=resid,
                            report=None if args.no_figures else _report(model, results, tables, args, worker))
    rel = [p.relative_to(out).as_posix() for p in written]
    print(f"wrote {out}/: {', '.join(sorted(n for n in rel if '/' not in n))}"
          + (f" and {sum('/' in n for n in rel)} figures in figures/" if not args.no_figures else "")
          + f" ({time.perf_counter() - t0:.2f} s)")
    return 0


def _fixed_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected NAME[,NAME...] (see 'casadical info MODEL' for the names)")
    return names


def _method_text(text: str) -> str:
    if text != "all":
        try:
            parse_method_spec(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``calibrate`` subcommand."""
    p = sub.add_parser(
        "calibrate", help="identify the model's parameters from measurements",
        description="Calibrate MODEL on DATA.csv: print an lmfit-style fit report per method (estimates ± "
                    "standard errors in deg/mm, fit statistics, strong correlations, warnings) and write "
                    "parameters.csv, residuals.csv, summary.csv, correlations.csv and report.md (with figures) "
                    f"to --out. {SIGN_CONVENTION}.",
        epilog=f"Methods: {', '.join(METHODS)}; a variant is METHOD:key=value[,key=value], e.g. "
               "standard:scaling=thesis or varpro:jacobian=kaufman (the same names as 'casadical compare'). "
               f"Output folders: {OUT_HELP}.")
    p.add_argument("model", help="model file (appendix B.1 format); its values are the start")
    p.add_argument("data", help="calibration measurements CSV (pose, q1..qn deg/mm or columns named by the "
                        "model's joints, x,y,z mm[, r11..r33])")
    p.add_argument("--method", nargs="+", default=["two-step"], type=_method_text, metavar="METHOD",
                   help=f"one or more of {', '.join(METHODS)}, 'all', or METHOD:key=value[,key=value]")
    p.add_argument("--validate", metavar="VAL.csv", default=None, help="validation measurements")
    p.add_argument("--out", default=default_out("calibrate"), metavar="DIR", help="output folder")
    p.add_argument("--fixed", type=_fixed_list, default=None, metavar="NAME[,NAME...]",
                   help="parameters held at their model values (names as in 'casadical info MODEL')")
    p.add_argument("--max-iter", type=positive_int, default=_DEFAULTS.max_iter, help="iteration limit (≥ 1)")
    p.add_argument("--xtol", type=float, default=_DEFAULTS.xtol,
                   help="step test: ‖Δx ⊘ s‖ ≤ xtol, s = 1 rad for rotations, the data's length scale for "
                        "translations; a small step counts as converged only with the first-order optimality "
                        f"≤ {_DEFAULTS.otol:g} (fixed) or the residual at rounding level, else it is a stall")
    p.add_argument("--ftol", type=float, default=_DEFAULTS.ftol, help="relative cost decrease test (with --xtol)")
    p.add_argument("--gtol", type=float, default=_DEFAULTS.gtol,
                   help="converged when the first-order optimality ‖P_J e‖/‖e‖ ≤ gtol")
    p.add_argument("--scaling", default="none", choices=["none", "thesis", "column-norm", "optimal"],
                   help="column scaling of the standard method")
    p.add_argument("--linear-solver", default="qr", choices=["qr", "normal"], help="standard method's linear solve")
    p.add_argument("--precision", default="float64", choices=["float64", "float32"],
                   help="floating-point precision of the standard method")
    p.add_argument("--jacobian", default="golub-pereyra", choices=["golub-pereyra", "kaufman"],
                   help="varpro's Jacobian of the projected residual")
    p.add_argument("--hessian", default="exact", choices=["exact", "gauss-newton"], help="ipopt's Hessian")
    p.add_argument("--backend", default="auto", choices=["auto", "dense", "gram"],
                   help="two-step/varpro: dense Jacobians or chunked Gram matrices (auto: gram above 20000 poses)")
    p.add_argument("--allow-failure", action="store_true", help="write results even if a method did not converge")
    p.add_argument("--no-figures", action="store_true", help="do not write report.md and its figures")
    p.add_argument("--residuals", choices=["all", "summary", "none"], default=None,
                   help="per-pose residuals: all, a summary per method and set, or none "
                        f"(default: all up to {RESIDUALS_ALL_MAX} poses, summary above)")
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="format of the output tables")
    add_fit_arguments(p)
    p.add_argument("--loss", default="linear", choices=["linear", "huber", "soft_l1", "soft-l1", "cauchy"],
                   help="robust loss (IRLS in the separable solvers; scipy-lm uses scipy's own)")
    p.add_argument("--f-scale", type=positive_float, default=None, metavar="F",
                   help="loss scale: σ units when σ is given, mm otherwise (default 2.5 σ̂)")
    p.add_argument("--reject-outliers", action="store_true",
                   help="refit without the poses flagged as outliers (‖e‖/σ̂ > 4.03), same loss")
    p.set_defaults(func=_cmd_calibrate, handles_quiet=True)


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    """--orientation, --sigma-pos, --sigma-rot (calibrate, identifiability, design)."""
    p.add_argument("--orientation", default=None, choices=["joint", "separate", "none"],
                   help="use measured rotations r11..r33 jointly with positions (default when the model's first "
                        "line marks orientation as measured and the data has them), in the separate sec. 4.3 "
                        "step, or not at all (default otherwise)")
    p.add_argument("--sigma-pos", type=positive_float, default=None, metavar="MM",
                   help="standard deviation of x, y, z (mm); default: column sigma_pos_mm or unit weights")
    p.add_argument("--sigma-rot", type=positive_float, default=None, metavar="DEG",
                   help="standard deviation of each axis of the rotation residual log(R_predᵀR_meas) (deg)")

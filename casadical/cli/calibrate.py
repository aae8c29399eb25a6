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

from .. import methods as registry
from ..outputs import RESIDUALS_ALL_MAX, preflight
from ..result import SIGN_CONVENTION, Status
from ..solvers import Options, parse_method_spec
from ..solvers.spec import MethodSpec
from . import positive_float, positive_int
from .options import OUT_HELP, default_out
from .setup_flags_contacts import _add_contacts_flags, _contacts_setups
from .setup_flags_priors import _add_priors_flags, _priors_setups

__all__ = ["register", "method_specs"]  # and, from casadical.pipeline, the names of _PIPELINE

#: casadical.pipeline's names that stay importable from here; imported on first use, not with this module,
#: so that the figure process is forked before pandas and the pipeline are imported (_cmd_calibrate)
_PIPELINE = {
    "_attach_warnings",
    "_solve_one",
    "calibrated_models",
    "calibration_tables",
    "joint_values",
    "residual_summary",
    "run_calibration",
    "write_outputs",
}


def __getattr__(name: str):
    if name in _PIPELINE:
        from .. import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_DEFAULTS = Options()


def method_specs(texts: list[str]) -> list[MethodSpec]:
    """Parse ``--method`` values; ``all`` expands to every method."""
    out: list[MethodSpec] = []
    for t in texts:
        out += [parse_method_spec(m) for m in registry.method_names()] if t == "all" else [parse_method_spec(t)]
    labels = [s.label for s in out]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"--method: {', '.join(dup)} given twice")
    return out


def _method_options(spec: MethodSpec, flags: dict) -> dict:
    """Flag values the method accepts, overridden by the spec's own ``key=value``."""
    kw = {k: v for k, v in flags.items() if v is not None and k in registry.get(spec.method).options}
    kw.update(spec.solver_options)
    return kw


def _print_warnings(results) -> None:
    """Each quality warning once, on a line starting ``warning:``, with the methods it concerns."""
    qw = [r.extra.get("quality_warnings", []) for r in results]
    for w in dict.fromkeys(w for ws in qw for w in ws):
        who = [r.label for r, ws in zip(results, qw) if w in ws]
        prefix = "" if len(who) == len(results) else ", ".join(who) + ": "
        print(f"warning: {prefix}{w}", file=sys.stderr)


def _print_report(args, model, results, tables) -> None:
    """Console output by verbosity: -q nothing, default fit reports + summary, -v also iteration history."""
    from ..report import fit_report, format_summary, summary_stats

    if args.quiet:
        return
    print(
        f"model {model.source}: {model.n_params} parameters (N_R = {model.n_rot}, N_T = {model.n_trans}); "
        f"data {args.data}"
    )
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
                print("    " + ", ".join(f"{k} {v:.6g}" if isinstance(v, float) else f"{k} {v}" for k, v in h.items()))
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
    # started first, before pandas and the pipeline are imported: the worker imports matplotlib (and warms
    # up) while this process imports, loads and solves
    with FigureWorker() if args.figures else contextlib.nullcontext() as worker:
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
                    print(
                        f"casadical calibrate: note: drawing the figures in-process ({worker.reason})", file=sys.stderr
                    )
                for p, kind, data in jobs:
                    draw(kind, data, p)
            return figs, md

        return finish

    return report


def _calibrate(args, specs: list[MethodSpec], worker) -> int:
    from .. import __version__
    from ..pipeline import calibrated_models, run_calibration, write_outputs
    from ..report import json_summary

    flags = {k: getattr(args, k) for k in METHOD_FLAGS}
    opts = Options(max_iter=args.max_iter, xtol=args.xtol, ftol=args.ftol, gtol=args.gtol)
    inputs = [args.model, args.data] + ([args.validate] if args.validate else [])
    t0 = time.perf_counter()
    progress = (
        None
        if args.quiet
        else (lambda s: print(f"{s} [{time.perf_counter() - t0:.1f} s]", file=sys.stderr, flush=True))
    )
    fit = {
        "orientation": args.orientation,
        "sigma_pos": args.sigma_pos,
        "sigma_rot": args.sigma_rot,
        "loss": args.loss,
        "f_scale": args.f_scale,
        "reject_outliers": args.reject_outliers,
    }
    # built once model and data are read: priors; sockets, planes (the data's point/plane columns), --distance
    fit["setups"] = lambda model, meas: _priors_setups(args, model, meas) + _contacts_setups(args, model, meas)
    model, results, tables, _ = run_calibration(
        args.model,
        args.data,
        [s.label for s in specs],
        args.validate,
        {s.method: _method_options(parse_method_spec(s.method), flags) for s in specs},
        opts,
        progress=progress,
        fit=fit,
        fixed=args.fixed,
    )
    _print_report(args, model, results, tables)
    _print_warnings(results)
    args.json_doc = json_summary(tables["summary"], tables["parameters"], __version__)
    failed = [r for r in results if not r.success]
    if failed and not args.allow_failure:
        for r in failed:
            what = (
                r.message.split(" | ")[0]
                if r.status.startswith(Status.UNDERDETERMINED)
                else f"did not converge: {r.status}: {r.message}"
            )
            print(f"casadical calibrate: error: {r.label}: {what}", file=sys.stderr)
        under = all(r.status.startswith(Status.UNDERDETERMINED) for r in failed)
        damped = all(r.method == "varpro" for r in failed)
        hint = (
            "more poses or fixed parameters, as said above"
            if under
            else "or a better start model"
            if damped
            else "or try --method varpro, which is damped, or a better start model"
        )
        print(
            f"casadical calibrate: nothing written to {args.out} (use --allow-failure to write anyway; {hint})",
            file=sys.stderr,
        )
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
            print(
                f"casadical calibrate: note: more than {RESIDUALS_ALL_MAX} poses: writing residuals_summary "
                "instead of every pose's residual (--residuals all writes them)",
                file=sys.stderr,
            )
    written = write_outputs(
        out,
        tables,
        None,
        inputs,
        models,
        fmt=args.format,
        residuals=resid,
        report=None if not args.figures else _report(model, results, tables, args, worker),
    )
    rel = [p.relative_to(out).as_posix() for p in written]
    print(
        f"wrote {out}/: {', '.join(sorted(n for n in rel if '/' not in n))}"
        + (f" and {sum('/' in n for n in rel)} figures in figures/" if args.figures else "")
        + f" ({time.perf_counter() - t0:.2f} s)"
    )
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
        "calibrate",
        help="identify the model's parameters from measurements",
        description="Calibrate MODEL on DATA.csv: print an lmfit-style fit report per method (estimates ± "
        "standard errors in deg/mm, fit statistics, strong correlations, warnings) and write "
        "parameters.csv, residuals.csv, summary.csv, correlations.csv and report.md (with figures) "
        f"to --out. {SIGN_CONVENTION}.",
        epilog=f"Methods: {'; '.join(f'{e.name}: {e.summary}' for e in registry.METHODS.values())}. "
        "A variant is METHOD:key=value[,key=value], e.g. "
        "standard:scaling=thesis or varpro:jacobian=kaufman (the same names as 'casadical compare'). "
        f"Output folders: {OUT_HELP}.",
    )
    p.add_argument("model", help="model file (appendix B.1 format); its values are the start")
    p.add_argument(
        "data",
        help="calibration measurements CSV (pose, q1..qn deg/mm or columns named by the "
        "model's joints, x,y,z mm[, r11..r33])",
    )
    p.add_argument(
        "--method",
        nargs="+",
        default=["two-step"],
        type=_method_text,
        metavar="METHOD",
        help=f"one or more of {', '.join(registry.method_names())}, 'all', or METHOD:key=value[,key=value]",
    )
    p.add_argument("--validate", metavar="VAL.csv", default=None, help="validation measurements")
    p.add_argument("--out", default=default_out("calibrate"), metavar="DIR", help="output folder")
    p.add_argument(
        "--fixed",
        type=_fixed_list,
        default=None,
        metavar="NAME[,NAME...]",
        help="parameters held at their model values (names as in 'casadical info MODEL')",
    )
    p.add_argument("--max-iter", type=positive_int, default=_DEFAULTS.max_iter, help="iteration limit (≥ 1)")
    p.add_argument(
        "--xtol",
        type=float,
        default=_DEFAULTS.xtol,
        help="step test: ‖Δx ⊘ s‖ ≤ xtol, s = 1 rad for rotations, the data's length scale for "
        "translations; a small step counts as converged only with the first-order optimality "
        f"≤ {_DEFAULTS.otol:g} (fixed) or the residual at rounding level, else it is a stall",
    )
    p.add_argument("--ftol", type=float, default=_DEFAULTS.ftol, help="relative cost decrease test (with --xtol)")
    p.add_argument(
        "--gtol",
        type=float,
        default=_DEFAULTS.gtol,
        help="converged when the first-order optimality ‖P_J e‖/‖e‖ ≤ gtol",
    )
    _method_flags(p)
    p.add_argument("--allow-failure", action="store_true", help="write results even if a method did not converge")
    p.add_argument(
        "--figures",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write report.md and its figures (default: on; calibrate-many's default is off)",
    )
    p.add_argument(
        "--residuals",
        choices=["all", "summary", "none"],
        default=None,
        help="per-pose residuals: all, a summary per method and set, or none "
        f"(default: all up to {RESIDUALS_ALL_MAX} poses, summary above)",
    )
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="format of the output tables")
    add_fit_arguments(p)
    _add_priors_flags(p)
    _add_contacts_flags(p)
    p.add_argument(
        "--loss",
        default="linear",
        choices=["linear", "huber", "soft_l1", "soft-l1", "cauchy"],
        help="robust loss (IRLS in the separable solvers; scipy-lm uses scipy's own)",
    )
    p.add_argument(
        "--f-scale",
        type=positive_float,
        default=None,
        metavar="F",
        help="loss scale: σ units when σ is given, mm otherwise (default 2.5 σ̂)",
    )
    p.add_argument(
        "--reject-outliers",
        action="store_true",
        help="refit without the poses flagged as outliers (‖e‖/σ̂ > 4.03), same loss",
    )
    p.set_defaults(func=_cmd_calibrate, handles_quiet=True)


#: flag → (method, option) of the registry: the flags applied to every method that takes the option
METHOD_FLAGS = {
    "scaling": "standard",
    "linear_solver": "standard",
    "precision": "standard",
    "jacobian": "varpro",
    "hessian": "ipopt",
    "backend": "two-step",
}


def _method_flags(p: argparse.ArgumentParser) -> None:
    """--scaling, --linear-solver, ...: choices, default and help from the method registry."""
    for key, method in METHOD_FLAGS.items():
        opt = registry.get(method).options[key]
        users = [m for m, e in registry.METHODS.items() if key in e.options]
        # default None: unset, each method keeps its own default (a registered method may not accept 'auto')
        p.add_argument(
            f"--{key.replace('_', '-')}",
            default=None,
            choices=list(opt.choices or ()) or None,
            help=f"{'/'.join(users) + ': ' if len(users) > 1 else ''}{opt.doc} (default: {opt.default})",
        )


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    """--orientation, --sigma-pos, --sigma-rot (calibrate, identifiability, design)."""
    p.add_argument(
        "--orientation",
        default=None,
        choices=["joint", "separate", "none"],
        help="use measured rotations r11..r33 jointly with positions (default when the model's first "
        "line marks orientation as measured and the data has them), in the separate sec. 4.3 "
        "step, or not at all (default otherwise)",
    )
    p.add_argument(
        "--sigma-pos",
        type=positive_float,
        default=None,
        metavar="MM",
        help="standard deviation of x, y, z (mm); default: column sigma_pos_mm or unit weights",
    )
    p.add_argument(
        "--sigma-rot",
        type=positive_float,
        default=None,
        metavar="DEG",
        help="standard deviation of each axis of the rotation residual log(R_predᵀR_meas) (deg)",
    )

"""``casadical calibrate``: calibrate a model on measurements and write CSV results."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ..data import load_measurements
from ..model import load_model
from ..outputs import preflight
from ..report import format_result, format_summary, parameters_table, residual_table, summary_table
from ..solvers import METHODS, Options, prepare, refit_without_outliers, solve_prepared
from ..solvers.common import _kinematics
from ..threads import single_thread

__all__ = ["register", "run_calibration", "calibration_tables", "write_outputs"]


def _std_errors(prep, res):
    """Standard errors (file units) of the identified parameters, NaN where fixed/not computable."""
    try:
        from ..uncertainty import parameter_uncertainty
    except ImportError:  # pragma: no cover - module optional during development
        return None, None
    from ..solvers.rows import rows_active, uncertainty_rows
    from ..uncertainty import DENSE_POSES, uncertainty_at
    plain = not (rows_active(prep) or res.extra.get("robust", {}).get("weights") is not None
                 or prep.extra.get("orientation_params"))
    if plain and prep.M > DENSE_POSES:  # many plain position rows: from the Gram matrix, never a 3M-row J
        unc, free = uncertainty_at(prep, res.eta[prep.free]), prep.free
    else:
        e, J, free, names = uncertainty_rows(prep, res)  # weighted rows: every parameter, tool rotations too
        unc = parameter_uncertainty(J, e, names)
    se = np.full(prep.model.n_params, np.nan)
    se[free] = np.asarray(unc.std_error, float)
    se[prep.model.rot_index] = np.degrees(se[prep.model.rot_index])
    return se, unc


def run_calibration(model_path: str, data_path: str, methods: list[str], validate: str | None = None,
                    method_options: dict | None = None, opts: Options | None = None, progress=None,
                    fit: dict | None = None):
    """Calibrate with each method; returns (model, results, tables dict, uncertainties).

    ``fit``: ``orientation``, ``sigma_pos`` (mm), ``sigma_rot`` (deg), ``loss``,
    ``f_scale``, ``reject_outliers`` (see :func:`casadical.solvers.calibrate`).
    """
    model = load_model(model_path)
    cal = load_measurements(data_path, model)
    val = None
    if validate:
        val = load_measurements(validate, model)
    if progress:
        progress(f"loaded {cal.M} poses" + (f" and {val.M} validation poses" if val else ""))
    results, tables, uncs = calibration_tables(model, cal, val, methods, method_options, opts, progress, fit)
    return model, results, tables, uncs


def calibration_tables(model, cal, val, methods: list[str], method_options: dict | None = None,
                       opts: Options | None = None, progress=None, fit: dict | None = None):
    """Calibrate loaded ``model`` on ``cal`` with each method; returns (results, tables dict, uncertainties).

    The computation of ``calibrate`` without file reading (arguments as
    :func:`run_calibration`), so ``calibrate-many`` can run it on a worker
    with data sent by value.
    """
    fit = dict(fit or {})
    reject = bool(fit.pop("reject_outliers", False))
    solve_kw = {k: fit.pop(k) for k in ("loss", "f_scale") if k in fit}
    opts = opts or Options()
    prep = prepare(model, cal, opts, **fit)
    kin = _kinematics(model)
    subsets: dict = {}
    results, stderr, uncs = [], {}, {}
    for m in methods:
        if progress:
            progress(f"calibrating with {m} ...")
        kw = dict((method_options or {}).get(m, {}))
        res = solve_prepared(prep, m, opts, **solve_kw, **kw)
        used = prep
        if reject:
            def _prep(meas):
                key = tuple(meas.pose)
                if key not in subsets:
                    subsets[key] = prepare(model, meas, opts, **fit)
                return subsets[key]
            res = refit_without_outliers(model, cal, res, _prep, lambda p: solve_prepared(p, m, opts, **solve_kw, **kw))
            if res.extra.get("rejected_poses"):
                used = subsets[tuple(cal.pose[~np.asarray(res.extra["outliers"], bool)])]
        results.append(res)
        se, unc = _std_errors(used, res) if res.success else (None, None)
        if se is not None:
            stderr[m] = se
            uncs[m] = unc
        if progress:
            progress(f"{m}: {res.iterations} iterations, {res.status} ({res.time_s:.2f} s solve)")
    residuals = residual_table(results, model, kin, {"calibration": cal, "validation": val},
                               sigma_pos=fit.get("sigma_pos"), sigma_rot=fit.get("sigma_rot"))
    tables = {
        "parameters": parameters_table(model, results, stderr),
        "residuals": residuals,
        "summary": summary_table(results, residuals),
    }
    return results, tables, uncs


def calibrated_models(model, results, model_path: str, data_path: str) -> dict[str, str]:
    """``model.txt`` (one method) or ``model_<method>.txt`` (several) for each converged method.

    B.1 format with the calibrated values as start values (17 significant
    digits), the ``i`` flags and the source file's comments kept, so
    ``fk``, ``identifiability``, ``design``, ``export-c`` and ``export-urdf``
    take it directly.
    """
    from ..modelbuild import calibrated_model_text

    text = Path(model_path).read_text()
    out = {}
    for r in results:
        if not r.success:
            continue
        name = "model.txt" if len(results) == 1 else f"model_{r.method}.txt"
        out[name] = calibrated_model_text(model, r.eta, text,
                                          f"calibrated by casadical calibrate --method {r.method} on "
                                          f"{Path(data_path).name}")
    return out


#: above this many calibration poses ``--residuals`` defaults to ``summary``
RESIDUALS_ALL_MAX = 100_000


def residual_summary(residuals):
    """Per method and set: poses and error statistics (mm) — ``residuals_summary`` for huge data."""
    import pandas as pd

    rows = []
    for (m, st), g in residuals.groupby(["method", "set"], sort=False, observed=True):
        e = g["error_mm"].to_numpy()
        q = np.percentile(e, [50, 95, 99]) if e.size else [np.nan] * 3
        rows.append({"method": m, "set": st, "poses": int(e.size), "mean_mm": float(e.mean()),
                     "rms_mm": float(np.sqrt(np.mean(e ** 2))), "p50_mm": q[0], "p95_mm": q[1], "p99_mm": q[2],
                     "max_mm": float(e.max())})
    return pd.DataFrame(rows)


def write_outputs(out: Path, tables: dict, uncs: dict, inputs=(), models: dict | None = None, fmt: str = "csv",
                  residuals: str = "all") -> list[Path]:
    """Write the calibration tables (and correlations, calibrated models) into ``out`` as one atomic set.

    ``fmt`` is ``csv`` or ``parquet``; ``residuals`` is ``all`` (every pose),
    ``summary`` (``residuals_summary``: statistics per method and set) or ``none``.
    """
    from ..outputs import OutputSet
    from ..uncertainty import correlations_table

    tabs = dict(tables)
    res = tabs.pop("residuals", None)
    if res is not None and residuals == "all":
        tabs["residuals"] = res
    elif res is not None and residuals == "summary":
        tabs["residuals_summary"] = residual_summary(res)
    if uncs:
        tabs["correlations"] = correlations_table(uncs[next(iter(uncs))])
    with OutputSet(out, command="calibrate", inputs=inputs) as o:
        for k, df in tabs.items():
            _write_table(o, k, df, fmt)
        for name, text in (models or {}).items():
            o.write_text(name, text)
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


def _cmd_calibrate(args) -> int:
    methods = list(METHODS) if args.method == "all" else [args.method]
    mo = {"standard": {"scaling": args.scaling, "linear_solver": args.linear_solver, "precision": args.precision}}
    opts = Options(max_iter=args.max_iter)
    inputs = [args.model, args.data] + ([args.validate] if args.validate else [])
    preflight(args.out, inputs)
    t0 = time.perf_counter()
    fit = {"orientation": args.orientation, "sigma_pos": args.sigma_pos, "sigma_rot": args.sigma_rot,
           "loss": args.loss, "f_scale": args.f_scale, "reject_outliers": args.reject_outliers}
    with single_thread():  # BLAS threads cost more than they gain here (casadical.threads)
        model, results, tables, uncs = run_calibration(
            args.model, args.data, methods, args.validate, mo, opts,
            progress=lambda s: print(f"{s} [{time.perf_counter() - t0:.1f} s]", file=sys.stderr, flush=True),
            fit=fit)
    print(f"model {model.source}: {model.n_params} parameters (N_R = {model.n_rot}, N_T = {model.n_trans}); "
          f"data {args.data}")
    for r in results:
        print(format_result(r))
    print()
    print(format_summary(tables["summary"]))
    failed = [r for r in results if not r.success]
    if failed and not args.allow_failure:
        for r in failed:
            print(f"casadical calibrate: error: {r.method} did not converge: {r.status}: {r.message}", file=sys.stderr)
        print(f"casadical calibrate: nothing written to {args.out} (use --allow-failure to write anyway, "
              "or try --method varpro, which is damped, or a better start model)", file=sys.stderr)
        return 3
    out = Path(args.out)
    models = calibrated_models(model, results, args.model, args.data)
    resid = args.residuals
    if resid is None:
        n_rows = len(tables["residuals"]) // max(len(results), 1)  # poses (calibration + validation) per method
        resid = "all" if n_rows <= RESIDUALS_ALL_MAX else "summary"
        if resid == "summary":
            print(f"casadical calibrate: note: more than {RESIDUALS_ALL_MAX} poses: writing residuals_summary "
                  "instead of every pose's residual (--residuals all writes them)", file=sys.stderr)
    written = write_outputs(out, tables, uncs, inputs, models, fmt=args.format, residuals=resid)
    if len(results) > 1:
        v = tables["summary"]["val_mean_mm"].to_numpy()
        if np.all(np.isfinite(v)):
            print(f"\nvalidation mean error spread across methods: {np.ptp(v):.3g} mm")
    print(f"wrote {out}/" + ", ".join(sorted(Path(p).name for p in written if not Path(p).name.startswith(".")))
          + f" ({time.perf_counter() - t0:.2f} s)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="identify the model's parameters from measurements",
                       description="Calibrate MODEL on DATA.csv and write parameters.csv, residuals.csv, summary.csv.")
    p.add_argument("model", help="model file (appendix B.1 format); its values are the start")
    p.add_argument("data", help="calibration measurements CSV (q1..qn deg, x,y,z mm[, r11..r33])")
    p.add_argument("--method", default="two-step", choices=list(METHODS) + ["all"])
    p.add_argument("--scaling", default="none", choices=["none", "thesis", "column-norm", "optimal"],
                   help="column scaling of the standard method")
    p.add_argument("--linear-solver", default="qr", choices=["qr", "normal"], help="standard method's linear solve")
    p.add_argument("--precision", default="float64", choices=["float64", "float32"])
    p.add_argument("--validate", metavar="VAL.csv", help="validation measurements")
    p.add_argument("--out", default="casadical_out", metavar="DIR", help="output folder (default: casadical_out)")
    p.add_argument("--max-iter", type=int, default=100)
    p.add_argument("--allow-failure", action="store_true", help="write results even if a method did not converge")
    add_fit_arguments(p)
    p.add_argument("--loss", default="linear", choices=["linear", "huber", "soft_l1", "soft-l1", "cauchy"],
                   help="robust loss (IRLS in the separable solvers; scipy-lm uses scipy's own)")
    p.add_argument("--f-scale", type=float, default=None, metavar="F",
                   help="loss scale: σ units when σ is given, mm otherwise (default 2.5 σ̂)")
    p.add_argument("--reject-outliers", action="store_true",
                   help="refit without the poses flagged as outliers (‖e‖/σ̂ > 4.03), same loss")
    p.add_argument("--residuals", choices=["all", "summary", "none"], default=None,
                   help="per-pose residuals: all, a summary per method and set, or none "
                        f"(default: all up to {RESIDUALS_ALL_MAX} poses, summary above)")
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="format of the output tables")
    p.set_defaults(func=_cmd_calibrate)


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    """--orientation, --sigma-pos, --sigma-rot (calibrate, identifiability, design)."""
    p.add_argument("--orientation", default=None, choices=["joint", "separate", "none"],
                   help="use measured rotations r11..r33 jointly with positions (default when the model's first "
                        "line marks orientation as measured and the data has them), in the separate sec. 4.3 "
                        "step, or not at all (default otherwise)")
    p.add_argument("--sigma-pos", type=float, default=None, metavar="MM",
                   help="standard deviation of x, y, z (mm); default: column sigma_pos_mm or unit weights")
    p.add_argument("--sigma-rot", type=float, default=None, metavar="DEG",
                   help="standard deviation of each axis of the rotation residual log(R_predᵀR_meas) (deg)")

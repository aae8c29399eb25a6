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
from ..solvers import METHODS, Options, prepare, solve_prepared
from ..solvers.common import _kinematics

__all__ = ["register", "run_calibration"]


def _std_errors(prep, res):
    """Standard errors (file units) of the identified parameters, NaN where fixed/not computable."""
    try:
        from ..uncertainty import parameter_uncertainty
    except ImportError:  # pragma: no cover - module optional during development
        return None, None
    eta_free = res.eta[prep.free]
    e, J = prep.jacobian(eta_free)
    unc = parameter_uncertainty(J, e, prep.free_model.names)
    se = np.full(prep.model.n_params, np.nan)
    se[prep.free] = np.asarray(unc.std_error, float)
    se[prep.model.rot_index] = np.degrees(se[prep.model.rot_index])
    return se, unc


def run_calibration(model_path: str, data_path: str, methods: list[str], validate: str | None = None,
                    method_options: dict | None = None, opts: Options | None = None, progress=None):
    """Calibrate with each method; returns (model, results, tables dict, uncertainties)."""
    model = load_model(model_path)
    cal = load_measurements(data_path, model)
    val = None
    if validate:
        val = load_measurements(validate, model)
    opts = opts or Options()
    prep = prepare(model, cal, opts)
    kin = _kinematics(model)
    results, stderr, uncs = [], {}, {}
    for m in methods:
        if progress:
            progress(f"calibrating with {m} ...")
        kw = dict((method_options or {}).get(m, {}))
        res = solve_prepared(prep, m, opts, **kw)
        results.append(res)
        se, unc = _std_errors(prep, res) if res.success else (None, None)
        if se is not None:
            stderr[m] = se
            uncs[m] = unc
    residuals = residual_table(results, model, kin, {"calibration": cal, "validation": val})
    tables = {
        "parameters": parameters_table(model, results, stderr),
        "residuals": residuals,
        "summary": summary_table(results, residuals),
    }
    return model, results, tables, uncs


def write_outputs(out: Path, tables: dict, uncs: dict, inputs=()) -> list[Path]:
    """Write the calibration tables (and correlations) into ``out`` as one atomic set."""
    from ..outputs import OutputSet

    with OutputSet(out, command="calibrate", inputs=inputs) as o:
        for k, df in tables.items():
            o.write_csv(f"{k}.csv", df, float_format="%.10g")
        if uncs:
            from ..uncertainty import write_correlations_csv
            write_correlations_csv(uncs[next(iter(uncs))], o.path("correlations.csv"))
    return o.committed


def _cmd_calibrate(args) -> int:
    methods = list(METHODS) if args.method == "all" else [args.method]
    mo = {"standard": {"scaling": args.scaling, "linear_solver": args.linear_solver, "precision": args.precision}}
    opts = Options(max_iter=args.max_iter)
    inputs = [args.model, args.data] + ([args.validate] if args.validate else [])
    preflight(args.out, inputs)
    t0 = time.perf_counter()
    model, results, tables, uncs = run_calibration(
        args.model, args.data, methods, args.validate, mo, opts,
        progress=lambda s: print(s, file=sys.stderr, flush=True))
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
    write_outputs(out, tables, uncs, inputs)
    if len(results) > 1:
        v = tables["summary"]["val_mean_mm"].to_numpy()
        if np.all(np.isfinite(v)):
            print(f"\nvalidation mean error spread across methods: {np.ptp(v):.3g} mm")
    print(f"wrote {out}/parameters.csv, residuals.csv, summary.csv"
          + (", correlations.csv" if uncs else "") + f" ({time.perf_counter() - t0:.2f} s)")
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
    p.set_defaults(func=_cmd_calibrate)

"""``casadical compare``: Monte Carlo comparison of the solvers (convergence basin and speed).

The same code runs as ``python scripts/compare_solvers.py``; both call
:mod:`casadical.studies.compare`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import jobs_int, positive_int

__all__ = ["register", "add_arguments", "run", "main"]


def _method_label(text: str) -> str:
    from ..studies.compare import label_of

    try:
        return label_of(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of the comparison (shared by the subcommand and the script)."""
    from ..studies.compare import DEFAULT_METHODS, ROBOTS

    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny design for CI (2 error levels, 1 condition, 1 replicate; < 60 s on 2 cores); "
        "writes to results/quick unless --out is given",
    )
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default: results/)")
    p.add_argument(
        "--jobs",
        type=jobs_int,
        default=-1,
        metavar="N",
        help="worker processes (default -1: all cores; 1: run in this process)",
    )
    p.add_argument(
        "--replicates",
        type=positive_int,
        default=5,
        metavar="N",
        help="replicates per cell of the full design (default 5)",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(DEFAULT_METHODS),
        type=_method_label,
        metavar="METHOD",
        help=f"methods to compare, by label or variant METHOD:key=value (e.g. standard:scaling=thesis); "
        f"default all: {', '.join(DEFAULT_METHODS)}",
    )
    p.add_argument(
        "--robots",
        nargs="+",
        default=list(ROBOTS),
        choices=list(ROBOTS),
        metavar="ROBOT",
        help=f"robots (default all: {', '.join(ROBOTS)})",
    )
    p.add_argument("--max-iter", type=positive_int, default=100, help="iteration limit of every solver (default 100)")
    p.add_argument(
        "--only-seed",
        type=int,
        default=None,
        metavar="SEED",
        help="re-run only the start with this seed (the 'seed' column; same --quick/--replicates) "
        "and print its rows instead of writing the study files",
    )
    p.add_argument("--no-plots", action="store_true", help="write the CSV and report only")
    p.add_argument(
        "--replot",
        action="store_true",
        help="do not run: redo the plots and solver_comparison.md from the CSV in --out",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run on a Dask cluster (tcp://HOST:PORT; needs casadical[distributed]) instead of local processes",
    )


#: table of the runs finished so far, rewritten atomically while a study runs (kept if it is interrupted)
PARTIAL = "solver_comparison_partial.csv"


def _checkpointer(path: Path | None):
    """A ``run_study`` checkpoint that rewrites ``path`` atomically with the finished runs."""
    if path is None:
        return None
    from ..outputs import atomic_write_csv

    def write(rows) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_csv(path, rows)

    return write


def run(args: argparse.Namespace) -> int:
    """Run the comparison described by parsed ``args``."""
    import pandas as pd

    from ..progress import format_duration
    from ..studies.compare import full_design, load_results, quick_design, run_study, write_outputs

    if args.quick:
        design = quick_design(args.methods, args.robots, args.max_iter)
    else:
        if args.replicates < 1:
            raise ValueError("--replicates must be at least 1")
        design = full_design(args.replicates, args.methods, args.robots, args.max_iter)
    out = Path(args.out) if args.out else Path("results") / ("quick" if args.quick else "")
    if args.replot:
        df = load_results(out)
        files = write_outputs(df, out, design, plots=not args.no_plots)
        print("rewrote " + ", ".join(str(f) for f in files))
        return 0
    print(design.describe(), file=sys.stderr)
    partial = None if args.only_seed is not None else out / PARTIAL
    df = run_study(
        design,
        jobs=args.jobs,
        progress=not args.no_progress,
        only_seed=args.only_seed,
        scheduler=args.scheduler,
        checkpoint=_checkpointer(partial),
    )
    if args.only_seed is not None:
        cols = [
            "robot",
            "arm",
            "init_rot_err_deg",
            "init_trans_err_mm",
            "noise_mm",
            "n_poses",
            "replicate",
            "method",
            "reached_global",
            "success",
            "status",
            "iterations",
            "cost_mm2",
            "ref_cost_mm2",
            "max_rot_err_deg",
            "max_trans_err_mm",
            "time_ms",
            "error",
        ]
        with pd.option_context("display.width", 250, "display.max_columns", 30, "display.max_colwidth", 60):
            print(df[cols].to_string(index=False))
        return 0
    files = write_outputs(df, out, design, plots=not args.no_plots)
    if partial is not None:  # the full set is in place: the table of finished runs has served
        partial.unlink(missing_ok=True)
    n_err = int((df.status == "error").sum())
    print(
        f"{len(df)} runs in {format_duration(df.attrs['runtime_s'])} ({n_err} raised); wrote "
        + ", ".join(str(f) for f in files)
    )
    if n_err:  # a run that raised is a defect (a failing solver returns a result), not a study outcome
        first = df.loc[df.status == "error", "error"].iloc[0]
        print(
            f"compare: error: {n_err} of {len(df)} runs raised an exception (first: {first}); "
            "see the 'error' column of the CSV",
            file=sys.stderr,
        )
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``compare`` subcommand."""
    p = sub.add_parser(
        "compare",
        help="Monte Carlo comparison of the solvers (convergence basin, speed)",
        description="Run every solver from perturbed starts on simulated data of the GMF, "
        "PUMA and 7-joint robots; write solver_comparison.csv, "
        "convergence_basin.png, solver_times.png and solver_comparison.md.",
    )
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``scripts/compare_solvers.py``."""
    ap = argparse.ArgumentParser(prog="compare_solvers.py", description=__doc__.splitlines()[0])
    add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        print(f"compare_solvers: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""``casadical calibrate-many``: calibrate a fleet of robots listed in a manifest (see :mod:`casadical.fleet`)."""

from __future__ import annotations

import argparse
import sys

from . import jobs_int

__all__ = ["register"]


def _cmd_calibrate_many(args: argparse.Namespace) -> int:
    import time

    from ..executor import describe
    from ..fleet import run_fleet
    from ..progress import enabled, format_duration

    t0 = time.perf_counter()
    df = run_fleet(
        args.manifest,
        args.out,
        jobs=args.jobs,
        scheduler=args.scheduler,
        force=args.force,
        default_method=args.method,
        progress=enabled() and not args.no_progress,
        figures=args.figures,
    )
    ok = int(df.success.sum())
    resumed = int((df.run == "resumed").sum())
    print(
        f"{len(df)} robots ({resumed} up to date, skipped) on {describe(args.jobs, args.scheduler)} in "
        f"{format_duration(time.perf_counter() - t0)}: {ok} calibrated, {len(df) - ok} failed; "
        f"wrote {args.out}/fleet_summary.csv"
    )
    for r in df[~df.success].itertuples():
        print(f"  {r.robot_id}: {r.status}: {r.message}", file=sys.stderr)
    return 0  # every robot was attempted; failures are rows of the summary


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``calibrate-many`` subcommand."""
    from ..methods import method_names

    p = sub.add_parser(
        "calibrate-many",
        help="calibrate every robot of a manifest CSV (fleet batch, resumable)",
        description="Calibrate each robot listed in MANIFEST.csv (robot_id, model, calibration, validation"
        "[, method, options]; paths relative to the manifest). Writes DIR/fleet_summary.csv and "
        "DIR/<robot_id>/ as calibrate writes its folder. A robot's failure is a row; a rerun skips "
        "robots whose inputs, options and casadical version are unchanged.",
    )
    p.add_argument("manifest", metavar="MANIFEST.csv", help="CSV listing the robots (see the description)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--method",
        default="two-step",
        choices=list(method_names()),
        help="method of rows that name none (default two-step)",
    )
    p.add_argument(
        "--jobs",
        type=jobs_int,
        default=-1,
        metavar="N",
        help="local worker processes (default -1: all cores; 1: this process)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run on a Dask cluster (tcp://HOST:PORT; needs casadical[distributed])",
    )
    p.add_argument("--force", action="store_true", help="redo robots whose outputs are up to date")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument(
        "--figures",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="write report.md and figures/ in each converged robot's folder, as calibrate does "
        "(default: off, the tables only: for a 30-pose robot the figures cost more than the fit "
        "and the tables together, most of a fleet's time; the switch is part of each robot's "
        "fleet.json hash, so turning it on redoes the robots)",
    )
    p.set_defaults(func=_cmd_calibrate_many)

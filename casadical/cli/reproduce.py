"""``casadical reproduce``: regenerate the thesis's results section (sec. 5) into a folder.

See :mod:`casadical.studies.reproduce` for what is computed and written, and
:mod:`casadical.studies.check` for ``--check`` (regenerate into a temporary
folder and compare with the committed results under the reproducibility contract).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "COMMITTED", "COMMITTED_QUICK"]

#: the committed results ``--check`` compares with (paths relative to the checkout)
COMMITTED, COMMITTED_QUICK = "results", "tests/data/reproduce_quick"


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from ..progress import enabled
    from ..studies.reproduce import reproduce

    progress = None if args.quiet or not enabled() else (lambda line: print(line, file=sys.stderr))
    if args.check:
        from ..studies.check import regenerate_and_check

        against = args.against or (COMMITTED_QUICK if args.quick else COMMITTED)
        if not Path(against).is_dir():
            print(
                f"casadical reproduce --check: {against}: no such folder; run from the repository's root or "
                "pass --against DIR",
                file=sys.stderr,
            )
            return 2
        refresh = f"python3 -m casadical reproduce{' --quick' if args.quick else ''} --out {against}"
        return regenerate_and_check(
            lambda tmp: reproduce(tmp, quick=args.quick, progress=progress), against, refresh=refresh
        )
    rep = reproduce(args.out, quick=args.quick, progress=progress)
    for name, path in sorted(rep.paths.items()):
        print(path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``reproduce`` subcommand to ``sub``."""
    p = sub.add_parser(
        "reproduce",
        help="reproduce the thesis's results (sec. 5): CSV tables, Figure 2, REPORT.md",
        description="Regenerate the results section of Ives (1995): GMF SR-110 theoretical calibration "
        "(sec. 5.1), PUMA 560 validation and Figure 2 (sec. 5.2), condition numbers, the "
        "precision/scaling/unit study and REPORT.md. Deterministic (fixed seeds).",
    )
    p.add_argument(
        "--out",
        default="results",
        metavar="DIR",
        help="output folder (reproduce and the studies write to results/, the other commands to "
        "casadical_out/<command>)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="reduced run (< 2 min): fewer fresh poses, sensitivity and precision-study cells; same files",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="regenerate into a temporary folder and compare with the committed results (results/, "
        "or tests/data/reproduce_quick/ with --quick) under the reproducibility contract; prints "
        "every difference beyond it and exits 1 on any (writes nothing)",
    )
    p.add_argument(
        "--against",
        metavar="DIR",
        default=None,
        help="with --check: the folder to compare with (default: results/ or tests/data/reproduce_quick/)",
    )
    # -q/--quiet is the global flag (no progress lines on stderr; the paths written are still printed)
    p.set_defaults(func=_cmd_reproduce, handles_quiet=True)

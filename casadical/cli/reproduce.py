"""``casadical reproduce``: regenerate the thesis's results section (sec. 5) into a folder.

See :mod:`casadical.studies.reproduce` for what is computed and written.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["register"]


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from ..studies.reproduce import reproduce

    from ..progress import enabled

    progress = None if args.quiet or not enabled() else (lambda line: print(line, file=sys.stderr))
    rep = reproduce(args.out, quick=args.quick, progress=progress)
    for name, path in sorted(rep.paths.items()):
        print(path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``reproduce`` subcommand to ``sub``."""
    p = sub.add_parser(
        "reproduce", help="reproduce the thesis's results (sec. 5): CSV tables, Figure 2, REPORT.md",
        description="Regenerate the results section of Ives (1995): GMF SR-110 theoretical calibration "
                    "(sec. 5.1), PUMA 560 validation and Figure 2 (sec. 5.2), condition numbers, the "
                    "precision/scaling/unit study and REPORT.md. Deterministic (fixed seeds).")
    p.add_argument("--out", default="results", metavar="DIR",
                   help="output folder (reproduce and the studies write to results/, the other commands to "
                        "casadical_out/<command>)")
    p.add_argument("--quick", action="store_true",
                   help="reduced run (< 2 min): fewer fresh poses, sensitivity and precision-study cells; same files")
    # -q/--quiet is the global flag (no progress lines on stderr; the paths written are still printed)
    p.set_defaults(func=_cmd_reproduce, handles_quiet=True)

"""Command line: ``casadical info|fk|calibrate|export-c|...``.

Each command lives in its own module exposing ``register(subparsers)``;
this module only assembles them.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

__all__ = ["main", "build_parser"]

#: modules providing subcommands, in the order shown by ``--help``
COMMAND_MODULES = (
    "casadical.cli.basic",
    "casadical.cli.calibrate",
    "casadical.cli.codegen",
    "casadical.cli.analysis",
    "casadical.cli.compare",
    "casadical.cli.reproduce",
)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="casadical",
                                 description="Robot kinematic calibration with CasADi (Ives 1995 and beyond)")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # optional command module not present
            raise
        mod.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    from ..data import DataError
    from ..model import ModelError

    def _show(msg, category, filename, lineno, file=None, line=None):
        print(f"warning: {msg}", file=sys.stderr)

    warnings.showwarning = _show
    try:
        return int(args.func(args) or 0)
    except (ModelError, DataError, FileNotFoundError, ValueError) as exc:
        print(f"casadical {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

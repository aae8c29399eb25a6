"""What every command shares: global flags, ``--config RUN.toml`` and the ``--out`` convention.

Global flags (``--version``, ``-q/--quiet``, ``-v/--verbose``, ``--json``,
``--config``) are added to the main parser *and* to every subcommand, so
they work before or after the command name. A config file's keys are the
long option names of the command with ``_`` for ``-`` (``max_iter = 50``);
they become the parser's defaults, so the command line overrides the file.
"""

from __future__ import annotations

import argparse
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

__all__ = ["add_global_flags", "apply_config", "default_out", "OUT_HELP", "ConfigError", "DefaultsFormatter"]

#: the ``--out`` convention, stated in every command's help
OUT_HELP = (
    "reproduce, compare and the studies write to results/; calibrate and export-c write to "
    "casadical_out/<command>/ and design to casadical_out/design/poses.csv unless --out says otherwise; "
    "fk and identifiability print, and write a CSV only with --out; the other writing commands need --out"
)


class DefaultsFormatter(argparse.HelpFormatter):
    """Help formatter that appends every option's default (unless its help already states it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            not action.option_strings
            or action.required
            or action.default is argparse.SUPPRESS
            or "default" in text.lower()
            or isinstance(action, (argparse._HelpAction, argparse._VersionAction))
        ):
            return text
        d = action.default
        if isinstance(action, (argparse._StoreTrueAction, argparse.BooleanOptionalAction)):
            shown = "on" if d else "off"
        elif isinstance(action, argparse._StoreFalseAction):
            shown = "off" if not d else "on"
        elif d is None:
            shown = "not set"
        elif isinstance(d, (list, tuple)):
            shown = " ".join(map(str, d))
        else:
            shown = str(d)
        return f"{text} (default: {shown.replace('%', '%%')})"


class ConfigError(ValueError):
    """A ``--config`` file that does not fit the command (the message names the file and key)."""


def default_out(command: str) -> str:
    """Default output folder of a command: ``casadical_out/<command>``."""
    return str(Path("casadical_out") / command)


def _global_args(p: argparse.ArgumentParser, version: str, top: bool) -> None:
    """Add the global flags to ``p``; defaults are SUPPRESSed below the top so a subcommand does not reset them."""
    d = (lambda v: v) if top else (lambda v: argparse.SUPPRESS)
    have = set(p._option_string_actions)
    if "--version" not in have:
        p.add_argument("--version", action="version", version=f"casadical {version}", help="print the version and exit")
    if "--quiet" not in have:
        p.add_argument(
            "-q",
            "--quiet",
            action="store_true",
            default=d(False),
            help="print only errors and the files written (default: off)",
        )
    if "--verbose" not in have:
        p.add_argument(
            "-v", "--verbose", action="count", default=d(0), help="print more (repeat for even more; default: off)"
        )
    if "--json" not in have:
        p.add_argument(
            "--json",
            action="store_true",
            default=d(False),
            help="print only a machine-readable JSON summary on stdout; the report and warnings "
            "go to stderr (default: off)",
        )
    if "--config" not in have:
        p.add_argument(
            "--config",
            metavar="RUN.toml",
            default=d(None),
            help="read options from a TOML file: keys are the long option names with '_' "
            "(e.g. max_iter = 50); options on the command line override it (default: none)",
        )


def add_global_flags(ap: argparse.ArgumentParser, sub: argparse._SubParsersAction | None, version: str) -> None:
    """Add the global flags to the main parser and every subcommand parser of ``sub``."""
    _global_args(ap, version, top=True)
    for p in sub.choices.values() if sub is not None else ():
        _global_args(p, version, top=False)


def _long_options(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Config key → action, for every optional argument with a long name."""
    out = {}
    for a in p._actions:
        for s in a.option_strings:
            if s.startswith("--"):
                out[s[2:].replace("-", "_")] = a
    return out


def _convert(action: argparse.Action, key: str, value: Any, src: str) -> Any:
    """Check and convert one config value as the command line would."""
    where = f"{src}: key {key!r}"
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value if isinstance(action, argparse._StoreTrueAction) else not value
    if isinstance(action, argparse.BooleanOptionalAction):  # figures = false, or no_figures = true
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return not value if key.replace("-", "_").startswith("no_") else value
    if isinstance(action, argparse._CountAction):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected a whole number, got {value!r}")
        return value
    many = action.nargs in ("+", "*") or isinstance(action.nargs, int) or isinstance(action, argparse._AppendAction)
    if not many and isinstance(value, list):  # e.g. fixed = ["a", "b"] for --fixed a,b
        value = ",".join(map(str, value))
    items = value if isinstance(value, list) else [value]
    out = []
    for v in items:
        if isinstance(v, (dict, list)):
            raise ConfigError(f"{where}: expected a value, got {v!r}")
        text = str(v).lower() if isinstance(v, bool) else str(v)
        try:
            conv = cast("Callable[[str], Any]", action.type)(text) if action.type else text  # our options: callables
        except (ValueError, TypeError, argparse.ArgumentTypeError) as exc:
            raise ConfigError(f"{where}: bad value {v!r}: {exc}") from None
        if action.choices is not None and conv not in action.choices:
            raise ConfigError(f"{where}: {v!r} is not one of {', '.join(map(str, action.choices))}")
        out.append(conv)
    return out if many else out[0]


def apply_config(parser: argparse.ArgumentParser, path: str) -> dict[str, Any]:
    """Set ``parser``'s defaults from the TOML file ``path`` (re-parse afterwards); returns them.

    Raises
    ------
    ConfigError
        For a file that cannot be read or parsed, an unknown key (naming it
        and the file) or a value the option does not accept.
    """
    from ..model import read_text_file
    from ..outputs import MAX_TEXT_BYTES

    src = str(path)
    # a folder, FIFO (would block), device (/dev/zero never ends) or huge file is refused before reading;
    # bytes that are not UTF-8 are named with their line
    text = read_text_file(path, "config file", ConfigError, MAX_TEXT_BYTES)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML: {exc}") from None
    except RecursionError:  # e.g. a 5000-deep nested array
        raise ConfigError(f"{src}: nested too deeply to be a config file; keys take plain values or lists") from None
    except MemoryError:
        raise ConfigError(
            f"{src}: out of memory while reading the config file; check that it is the right file"
        ) from None
    options = _long_options(parser)
    skip = {"config", "version", "help"}
    defaults = {}
    for key, value in data.items():
        k = key.replace("-", "_")
        if k in skip or k not in options:
            known = ", ".join(sorted(set(options) - skip))
            raise ConfigError(
                f"{src}: unknown key {key!r} for 'casadical {parser.prog.split()[-1]}' "
                f"(keys are the long option names with '_': {known})"
            )
        act = options[k]
        defaults[act.dest] = _convert(act, key, value, src)
    parser.set_defaults(**defaults)
    return defaults

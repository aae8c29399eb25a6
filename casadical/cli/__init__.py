"""Command line: ``casadical info|fk|calibrate|export-c|...``.

Each command lives in its own module exposing ``register(subparsers)``;
this module only assembles them.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import threading
import warnings

from ..signals import Terminated, checkpoint
from .options import OUT_HELP, ConfigError, DefaultsFormatter, add_global_flags, apply_config

__all__ = [
    "main",
    "console_main",
    "build_parser",
    "model_argument",
    "install_signal_handlers",
    "Terminated",
    "os_error_message",
    "positive_int",
    "jobs_int",
    "fraction",
    "positive_float",
]

#: modules providing subcommands, in the order shown by ``--help``
COMMAND_MODULES = (
    "casadical.cli.basic",
    "casadical.cli.calibrate",
    "casadical.cli.fleet",
    "casadical.cli.codegen",
    "casadical.cli.modelio",
    "casadical.cli.analysis",
    "casadical.cli.compare",
    "casadical.cli.reproduce",
    "casadical.cli.compensate",
)

#: every command: (its module, its one-line help). ``casadical --help`` and ``--version`` read only this table,
#: and a command imports only its own module, so the shell path stays light (numpy, pandas and casadi load
#: with the command that needs them). tests/test_cli_startup.py checks it against what the modules register.
COMMANDS = {
    "info": ("casadical.cli.basic", "print a model's parameter table and counts (no model: the installation)"),
    "fk": ("casadical.cli.basic", "forward solutions for a measurement file and their errors"),
    "calibrate": ("casadical.cli.calibrate", "identify the model's parameters from measurements"),
    "calibrate-many": ("casadical.cli.fleet", "calibrate every robot of a manifest CSV (fleet batch, resumable)"),
    "export-c": ("casadical.cli.codegen", "generate self-contained C code (fk, residuals, Jacobians) for a robot"),
    "import-urdf": ("casadical.cli.modelio", "a URDF's base→tip chain as a model file"),
    "export-urdf": ("casadical.cli.modelio", "the template URDF with calibrated joint origins"),
    "import-dh": ("casadical.cli.modelio", "a Denavit-Hartenberg table as a model file"),
    "export-dh": ("casadical.cli.modelio", "a model as a Denavit-Hartenberg table"),
    "upgrade-model": ("casadical.cli.modelio", "rewrite a model file as version 2"),
    "identifiability": ("casadical.cli.analysis", "singular values, observability indices, unidentifiable directions"),
    "design": ("casadical.cli.analysis", "choose K poses of a candidate set by D-optimal design"),
    "compare": ("casadical.cli.compare", "Monte Carlo comparison of the solvers (convergence basin, speed)"),
    "reproduce": (
        "casadical.cli.reproduce",
        "reproduce the thesis's results (sec. 5): CSV tables, Figure 2, REPORT.md",
    ),
    "compensate": ("casadical.cli.compensate", "joint commands that make the calibrated robot reach its targets"),
}

#: global flags that take a value (to find the command's name in argv without parsing)
_VALUE_FLAGS = ("--config",)


def command_in(argv: list[str]) -> str | None:
    """The command named in ``argv`` (the first word that is not a global flag or its value), or None."""
    skip = False
    for tok in argv:
        if skip:
            skip = False
        elif tok in _VALUE_FLAGS:
            skip = True
        elif tok == "--":
            return None
        elif not tok.startswith("-"):
            return tok if tok in COMMANDS else None
    return None


def build_parser(command: str | None = None, full: bool = True) -> argparse.ArgumentParser:
    """The ``casadical`` parser, with the global flags on every subcommand.

    ``full`` (the default) registers every command module, as tests and the docs need. With
    ``full=False`` only ``command``'s module is imported; the other commands are listed by name and help
    (from :data:`COMMANDS`) and cannot run: what :func:`main` uses, so that ``casadical --help``,
    ``--version`` and each command pay only for the imports they need.
    """
    from .. import __version__

    ap = argparse.ArgumentParser(
        prog="casadical",
        description="Robot kinematic calibration with CasADi (Ives 1995 and beyond)",
        epilog=f"Output folders: {OUT_HELP}. Global flags work before or after COMMAND.",
    )
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    wanted = set(COMMAND_MODULES) if full else ({COMMANDS[command][0]} if command in COMMANDS else set())
    for name in COMMAND_MODULES:
        if name not in wanted:
            continue
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # optional command module not present
            raise
        mod.register(sub)
    registered = dict(sub.choices)
    sub.choices.clear()  # the --help order is the table's, whatever registered first
    for name, (_module, text) in COMMANDS.items():
        if name in registered:
            sub.choices[name] = registered.pop(name)
        else:  # listed, not loaded: --help shows it; running it needs build_parser(name)
            sub.add_parser(name, help=text, add_help=False)
    sub.choices.update(registered)  # a command module's command missing from the table still works
    order = list(COMMANDS)
    sub._choices_actions.sort(key=lambda a: order.index(a.dest) if a.dest in order else len(order))
    for p in sub.choices.values():
        p.formatter_class = DefaultsFormatter  # every default shown in --help
        _accept_builtin_models(p)
    add_global_flags(ap, sub, __version__)
    ap.set_defaults(_subparsers=sub)
    return ap


class UnknownModelName(FileNotFoundError):
    """A bare MODEL name that is neither a file nor a built-in problem (exit status 1, like a missing file)."""


def model_argument(text: str) -> str:
    """argparse type of every command's MODEL: a file, or a built-in problem's name (``puma560``).

    One resolver for all commands (:func:`casadical.problems.resolve_model`):
    an existing path wins; a bare name that is neither raises
    :class:`UnknownModelName` (listing the built-in names), which :func:`main`
    reports as the error of a missing file.
    """
    from ..problems import resolve_model

    try:
        return str(resolve_model(text))
    except FileNotFoundError as exc:
        raise UnknownModelName(str(exc)) from None


def _parse(ap: argparse.ArgumentParser, argv: list[str]):
    """``ap.parse_args(argv)``, or the exit status 1 after an unknown MODEL name's one-line error."""
    try:
        return ap.parse_args(argv)
    except UnknownModelName as exc:
        sub = ap.get_default("_subparsers")
        cmd = next((a for a in argv if a in sub.choices), None)
        print(f"casadical {cmd}: error: {_one_line(str(exc))}", file=sys.stderr)
        _json_error(argparse.Namespace(json="--json" in argv, command=cmd), 1, _one_line(str(exc)))
        return 1


def _accept_builtin_models(p: argparse.ArgumentParser) -> None:
    """The positional ``model`` of ``p`` (if any) also takes a built-in problem's name."""
    for a in p._actions:
        if a.dest == "model" and not a.option_strings:
            a.type = model_argument
            if a.help and "built-in" not in a.help:
                a.help += " or a built-in problem's name (puma560, gmf_sr110, ...; 'casadical info' lists them)"


def _run(args: argparse.Namespace) -> int:
    """Run the command; with --json what it prints goes to stderr and stdout gets only the JSON document."""
    import os

    from .. import __version__

    if not args.json:
        if args.quiet and not getattr(args, "handles_quiet", False):
            with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
                return int(args.func(args) or 0)
        return int(args.func(args) or 0)
    stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):
        rc = int(args.func(args) or 0)
    doc = getattr(args, "json_doc", None) or {"casadical": __version__, "command": args.command}
    doc.setdefault("exit_code", rc)
    print(json.dumps(doc, indent=1, allow_nan=False), file=stdout)
    args._json_done = True
    return rc


def _json_error(args, code: int, message: str) -> None:
    """With --json, a command that stopped on an error still prints one JSON document on stdout."""
    if not getattr(args, "json", False) or getattr(args, "_json_done", False):
        return
    from .. import __version__

    doc = {
        "casadical": __version__,
        "command": getattr(args, "command", None),
        "success": False,
        "exit_code": code,
        "error": message,
    }
    with contextlib.suppress(Exception):
        print(json.dumps(doc, indent=1), file=sys.stdout, flush=True)
    args._json_done = True


def install_signal_handlers() -> dict:
    """SIGINT, SIGTERM and SIGHUP unwind the command (outputs roll back): :func:`casadical.signals.install`."""
    from ..signals import install

    return install()


def restore_signal_handlers(old: dict) -> None:
    """Put back what :func:`install_signal_handlers` replaced (``main`` called in-process, e.g. by tests)."""
    from ..signals import restore

    restore(old)


def positive_int(text: str) -> int:
    """argparse type: a whole number ≥ 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number ≥ 1, got {text[:40]!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def jobs_int(text: str) -> int:
    """argparse type: worker count, ≥ 1 or -1 (all cores)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number (≥ 1, or -1 for all cores), got {text[:40]!r}"
        ) from None
    if v == 0 or v < -1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, or -1 for all cores; got {v}")
    return v


def _finite_float(text: str, ok, expected: str, rule: str) -> float:
    """argparse type body: a finite float for which ``ok(v)`` holds."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text[:40]!r}") from None
    if not math.isfinite(v) or not ok(v):
        raise argparse.ArgumentTypeError(f"must be a finite number with {rule}, got {text[:40]!r}")
    return v


def fraction(text: str) -> float:
    """argparse type: a finite number strictly between 0 and 1 (relative tolerances)."""
    return _finite_float(text, lambda v: 0 < v < 1, "a number between 0 and 1", "0 < value < 1")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    return _finite_float(text, lambda v: v > 0, "a positive number", "value > 0")


#: longest line of an error message echoed to the terminal (input text is cut earlier, to ~80 characters)
MAX_LINE = 400


def _one_line(text: str) -> str:
    lines = str(text).splitlines() or [""]
    return "\n".join(ln if len(ln) <= MAX_LINE else ln[:MAX_LINE] + " [...]" for ln in lines[:20])


def os_error_message(exc: OSError) -> str:
    """``PATH: reason`` for an operating-system error, with a hint for the common ones."""
    import errno

    what = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    hints = {
        errno.EACCES: "check the file's permissions",
        errno.EPERM: "check the file's permissions",
        errno.ENOSPC: "free some space or write elsewhere",
        errno.EFBIG: "the file size limit (ulimit -f) was reached; raise it or write elsewhere",
        errno.ELOOP: "a symbolic link loop; fix the link",
        errno.EISDIR: "give a file, not a folder",
        errno.ENOTDIR: "a part of the path is not a folder",
        errno.EROFS: "the file system is read-only; write elsewhere",
    }
    hint = hints.get(exc.errno) if exc.errno is not None else None
    return f"{what}{': ' if what else ''}{reason}" + (f" ({hint})" if hint else "")


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status.

    0 success; 1 an error (one line on stderr) or, with ``--method all``, a
    failed method; 2 a usage error; 3 a calibration that did not converge or
    is underdetermined; 70 an internal error; 130 Ctrl-C; 128+N signal N.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser(command_in(argv), full=False)
    args = _parse(ap, argv)
    if isinstance(args, int):
        return args
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    if args.config:
        try:
            apply_config(args._subparsers.choices[args.command], args.config)
        except (ConfigError, OSError, RecursionError, MemoryError) as exc:  # never a traceback from --config
            msg = (
                str(exc)
                if isinstance(exc, ConfigError)
                else f"{args.config}: cannot read the config file: "
                + (os_error_message(exc) if isinstance(exc, OSError) else type(exc).__name__)
            )
            print(f"casadical {args.command}: error: {_one_line(msg)}", file=sys.stderr)
            _json_error(args, 2, _one_line(msg))
            return 2
        args = _parse(ap, argv)
        if isinstance(args, int):
            return args

    def _show(msg, category, filename, lineno, file=None, line=None):
        print(f"warning: {_one_line(msg)}", file=sys.stderr)

    old_show, warnings.showwarning = warnings.showwarning, _show
    old_handlers = install_signal_handlers()
    try:
        return _run_guarded(args, prog=f"casadical {args.command}")
    finally:
        restore_signal_handlers(old_handlers)
        warnings.showwarning = old_show


def _run_guarded(args, prog: str) -> int:
    """Run the command (:func:`_run`); every error becomes one line on stderr and an exit status."""
    import os

    from ..data import DataError
    from ..model import ModelError
    from ..outputs import OutputError

    def fail(msg: str, code: int = 1) -> int:
        with contextlib.suppress(Exception):
            print(f"{prog}: error: {_one_line(msg)}", file=sys.stderr)
        _json_error(args, code, _one_line(msg))
        return code

    try:
        try:
            return _run(args)
        except Exception:
            # an error that follows a signal CasADi's wrappers swallowed (seen: a conversion that then
            # returned None) is that signal's: exit as interrupted, not as an internal error
            checkpoint()
            raise
    except (ModelError, DataError, OutputError, FileNotFoundError, ValueError, TypeError, OverflowError) as exc:
        return fail(str(exc) if not isinstance(exc, OSError) or exc.filename is None else os_error_message(exc))
    except KeyboardInterrupt:
        with contextlib.suppress(Exception):
            print(f"\n{prog}: interrupted; nothing written by the unfinished step", file=sys.stderr)
        _json_error(args, 130, "interrupted")
        return 130
    except Terminated as exc:
        with contextlib.suppress(Exception):
            print(f"{prog}: terminated by signal {exc.signum}; nothing written by the unfinished step", file=sys.stderr)
        _json_error(args, 128 + exc.signum, f"terminated by signal {exc.signum}")
        return 128 + exc.signum
    except BrokenPipeError:
        # the reader of our stdout went away (``| head``): stop quietly
        with contextlib.suppress(Exception):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except MemoryError:
        return fail("out of memory; use a smaller input (fewer poses or candidates)")
    except RecursionError:
        return fail("input too deeply nested or too large")
    except OSError as exc:
        return fail(os_error_message(exc))
    except Exception as exc:  # never a traceback: one line, and how to get the details
        if os.environ.get("CASADICAL_DEBUG"):
            raise
        return fail(
            f"internal error {type(exc).__name__}: {exc} (set CASADICAL_DEBUG=1 for the traceback "
            "and please report it)",
            code=70,
        )


def console_main() -> None:
    """The ``casadical`` command and ``python -m casadical``: :func:`main`, then a fast exit.

    Tearing the interpreter down (clearing ~700 modules: numpy, pandas,
    casadi, ...) took 0.13–0.3 s of every command on this 2-core machine.
    After ``main`` returns, the interpreter's own first shutdown steps run
    (non-daemon threads joined and thread-exit hooks, e.g.
    concurrent.futures', then the atexit handlers: multiprocessing's,
    tempfile's, logging's), stdout and stderr are flushed, and the process
    ends with ``os._exit``, skipping only the module teardown. Without those
    CPython functions it exits normally. Callers of :func:`main` are unaffected.
    """
    import atexit
    import os
    import signal

    rc = main()
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):  # the work is done: a signal now must not print a traceback
        with contextlib.suppress(AttributeError, ValueError, OSError):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    shutdown = getattr(threading, "_shutdown", None)
    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    if shutdown is None or run_exitfuncs is None:
        sys.exit(rc)
    shutdown()
    run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except BrokenPipeError:  # the reader went away (``| head``), as in main
            rc = rc or 141
        except (AttributeError, OSError, ValueError):
            pass
    os._exit(rc)


if __name__ == "__main__":
    console_main()

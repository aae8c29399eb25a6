"""The signals that stop a command (Ctrl-C, SIGTERM, SIGHUP): handlers that unwind it, and checkpoints.

Python runs a signal's handler in the main thread between two bytecodes, so the
exception it raises can surface inside C++ that is calling back into Python.
CasADi's SWIG wrappers try an argument's conversions one after another and
clear whatever a failed attempt raised, ``KeyboardInterrupt`` included. Seen
here: one Ctrl-C in 14 sent 0.5 s into ``casadical calibrate`` landed in
``DM_from_array`` while the kinematics were being built; the command went on
and wrote its outputs with exit status 0.

The command line's handlers therefore also *record* the signal, and
:func:`checkpoint` raises it again if it has not unwound the command. The
checkpoints sit between the steps of a command, in the solvers' iteration
loops and before outputs are committed, so a swallowed signal costs one step at
most and never lets outputs land. Outside the command line nothing is recorded
and :func:`checkpoint` does nothing.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["Terminated", "install", "restore", "checkpoint", "clear", "held"]

_pending: int | None = None  # the signal a handler raised, until the command's top level has seen it


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM/SIGHUP so that ``finally`` blocks (temporary outputs) run."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _exception(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def _handler(signum, frame):  # pragma: no cover - exercised in subprocess tests
    global _pending
    _pending = signum
    raise _exception(signum)


def install() -> dict:
    """Install the recording handlers; returns the previous ones (for :func:`restore`).

    SIGTERM and SIGHUP unwind like Ctrl-C (outputs roll back) instead of
    killing the process outright. SIGINT is taken over only where Python's own
    ``default_int_handler`` has it (not where it is ignored, as in a background
    job). Only the main thread can install handlers; elsewhere this does nothing.
    """
    old: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    clear()
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None or (sig == signal.SIGINT and signal.getsignal(sig) is not signal.default_int_handler):
            continue
        old[sig] = signal.signal(sig, _handler)
    return old


def restore(old: dict) -> None:
    """Put back what :func:`install` replaced (``main`` called in-process, e.g. by tests), and forget the signal."""
    for sig, handler in old.items():
        signal.signal(sig, handler)
    clear()


def clear() -> None:
    """Forget the recorded signal: the command's top level caught its exception."""
    global _pending
    _pending = None


def checkpoint() -> None:
    """Raise the recorded signal's exception again if something swallowed it (see the module docstring)."""
    if _pending is not None:
        raise _exception(_pending)


@contextlib.contextmanager
def held() -> Iterator[None]:
    """Hold back SIGINT/SIGTERM/SIGHUP while a short critical section (e.g. renames) runs.

    A signal that arrives meanwhile is delivered when the section ends. Cleanup
    (reaping processes) runs in such sections too, so no :func:`checkpoint`
    here: a section that must not start after a signal calls it first.
    """
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)

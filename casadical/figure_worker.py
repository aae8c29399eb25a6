"""Draw the report's figures in a background process while the command computes and writes its tables.

At 10⁵ poses ``casadical calibrate`` spent 1.2 s of its 3.1 s on the
figures (0.3 s importing matplotlib, 0.9 s drawing). :class:`FigureWorker`
forks a process at the start of the command, before pandas and the
pipeline are imported, which imports matplotlib and the drawing module
:mod:`casadical.figure_draw` (numpy and matplotlib only) while the parent
imports, loads the data and solves; after the solve the parent
sends the small figure data of :func:`casadical.report_figures.figure_jobs`
and writes its tables while the worker draws (into the output set's
temporary folder, forking once more to use two cores). The parent waits
for it before committing the output set, so outputs stay atomic.

Failure is never silent and never fatal: if the worker cannot start, dies,
hangs past :data:`TIMEOUT_S` or reports an error, it is stopped and the
figures are drawn in the parent process as before (the same error, if it
is the drawing's, then surfaces there). The worker ignores SIGINT (Ctrl-C
reaches the whole process group; the parent handles it and stops the
worker), exits when the parent goes away, and is stopped in
:meth:`FigureWorker.close` on every path, so no process outlives the command.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import traceback
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # multiprocessing is imported when a worker starts (calibrate --no-figures imports this module)
    from multiprocessing.connection import Connection
    from multiprocessing.process import BaseProcess

__all__ = ["FigureWorker", "TIMEOUT_S", "ENV_DISABLE"]

#: seconds the parent waits for the drawings before drawing them itself
TIMEOUT_S = 120.0
#: seconds the worker gets to stop its drawing children after SIGTERM before it is killed
STOP_S = 2.0
#: set this environment variable (to anything) to draw in-process
ENV_DISABLE = "CASADICAL_NO_FIGURE_WORKER"


def _draw_all(jobs) -> None:
    from .figure_draw import draw

    for path, kind, data in jobs:
        draw(kind, data, path)


def _split(jobs, parts: int) -> list[list]:
    """``jobs`` shared out over ``parts`` processes by cost (kinds weighed by
    :data:`casadical.report_figures.COST`, unknown kinds 1): round-robin left one process with 1.06 s and
    the other with 0.57 s of the PUMA's figures. Two parts of a report's few figures: the most even split
    (every subset tried); else the costliest first to the least loaded. Each part keeps the given order."""
    from itertools import combinations

    from .figure_draw import COST

    weight = [COST.get(j[1], 1.0) if isinstance(j, tuple) and len(j) == 3 else 1.0 for j in jobs]
    parts = max(1, min(parts, len(jobs)))
    if parts == 2 and len(jobs) <= 12:
        n, total = len(jobs), sum(weight)
        # the first even-most subset of the smallest size holding job 0: equal weights give round-robin sizes
        best = min(
            (c for k in range(1, n) for c in combinations(range(n), k) if 0 in c),
            key=lambda c: (abs(total - 2 * sum(weight[i] for i in c)), abs(n - 2 * len(c))),
        )
        groups = [sorted(best), [i for i in range(n) if i not in best]]
    else:
        load, groups = [0.0] * parts, [[] for _ in range(parts)]
        for i in sorted(range(len(jobs)), key=lambda i: -weight[i]):  # stable: equal weights in order
            k = load.index(min(load))
            groups[k].append(i)
            load[k] += weight[i]
    return [[jobs[i] for i in sorted(g)] for g in groups if g]


def _die_with_parent() -> None:
    """Linux: be killed when the parent process ends (prctl PR_SET_PDEATHSIG); elsewhere a no-op."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        pass


_STOP = ("SIGTERM", "SIGHUP")
_KIDS: list[int] = []  # the worker's drawing children, killed and reaped by _stop before it exits


def _stop_signals() -> set:
    return {getattr(signal, n) for n in _STOP if hasattr(signal, n)}


def _stop(signum=None, frame=None) -> None:
    """The worker's SIGTERM/SIGHUP: kill and reap its drawing children, then exit (no orphan, no zombie)."""
    for pid in list(_KIDS):
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except OSError:
            pass
    os._exit(0)


def _fork_child(part, me: int) -> int:
    """Fork a child drawing ``part``; the stop signals are held so its pid is recorded before one can act."""
    sigs = _stop_signals()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    pid = -1
    try:
        pid = os.fork()
        if pid == 0:  # the child draws its part and exits, whatever happens
            code = 1
            try:
                for sg in sigs:
                    signal.signal(sg, signal.SIG_DFL)
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
                _die_with_parent()
                if os.getppid() == me:  # the worker ended before the line above took effect: do nothing
                    _draw_all(part)
                    code = 0
            except BaseException:  # noqa: BLE001 - reported through the exit code; the parent redraws
                traceback.print_exc()
            finally:
                os._exit(code)
        _KIDS.append(pid)
        return pid
    finally:
        if pid != 0:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _draw_parallel(jobs, procs: int) -> None:
    """Draw ``jobs`` over ``procs`` processes (this one and forked children); raises if any part fails."""
    parts = _split(jobs, max(1, procs))
    me = os.getpid()
    kids = [_fork_child(part, me) for part in parts[1:]]
    err = None
    try:
        _draw_all(parts[0])
    except Exception as exc:  # noqa: BLE001 - reaped below, then re-raised
        err = exc
    for pid in kids:
        _, status = os.waitpid(pid, 0)
        _KIDS.remove(pid)
        if status != 0 and err is None:
            err = RuntimeError(f"figure drawing process {pid} failed (status {status})")
    if err is not None:
        raise err


def _serve(conn, parent: int, procs: int) -> None:
    """The worker: import matplotlib, then draw each job list received until None or the parent is gone."""
    _die_with_parent()
    if os.getppid() != parent:  # the parent ended before the line above took effect
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sg in _stop_signals():  # the CLI's handlers unwind the parent's command; here: stop the children, exit
        signal.signal(sg, _stop)
    if hasattr(signal, "pthread_sigmask"):  # forked with them held (FigureWorker.start)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _stop_signals() | {signal.SIGINT})
    try:
        import matplotlib.backends.backend_agg  # noqa: F401 - the import is the point (0.3 s)
        import matplotlib.figure  # noqa: F401

        from . import figure_draw  # noqa: F401 - numpy and matplotlib only: forked before pandas is imported
        # no warm-up figure: measured on the PUMA, one drawn while waiting for the jobs saved 7 ms of 0.63 s
    except Exception:  # noqa: BLE001 - reported on the first job
        pass
    while True:
        while not conn.poll(0.25):
            if os.getppid() != parent:
                return
        try:
            jobs = conn.recv()
        except (EOFError, OSError):
            return
        if jobs is None:
            return
        try:
            _draw_parallel(jobs, procs)
            conn.send(("ok", ""))
        except Exception:  # noqa: BLE001 - the parent falls back to drawing in-process
            conn.send(("error", traceback.format_exc()))


class FigureWorker:
    """A forked process that draws figures; use as a context manager around the command.

    ``start()`` forks (a no-op where ``fork`` is unavailable, or with
    ``$CASADICAL_NO_FIGURE_WORKER`` set); :meth:`draw` hands over jobs
    ``(path, kind, data)``; :meth:`wait` returns True once they are drawn,
    False if they must be drawn in-process (the worker is then stopped).
    """

    def __init__(self, procs: int | None = None):
        self.procs = procs if procs is not None else min(2, os.cpu_count() or 1)
        self.proc: BaseProcess | None = None
        self.conn: Connection | None = None
        self.reason = ""
        self._sent = False
        self._sender: threading.Thread | None = None
        self._send_error: BaseException | None = None

    def __enter__(self) -> FigureWorker:
        return self.start()

    def __exit__(self, *exc) -> Literal[False]:
        self.close()
        return False

    def start(self) -> FigureWorker:
        import multiprocessing as mp

        if os.environ.get(ENV_DISABLE) or "fork" not in mp.get_all_start_methods():
            self.reason = "figure worker disabled" if os.environ.get(ENV_DISABLE) else "no fork on this platform"
            return self
        for stream in (sys.stdout, sys.stderr):  # a forked child would print unflushed text again
            try:
                stream.flush()
            except (AttributeError, OSError, ValueError):
                pass
        try:
            ctx = mp.get_context("fork")
            self.conn, child = ctx.Pipe()
            self.proc = ctx.Process(
                target=_serve, args=(child, os.getpid(), self.procs), daemon=True, name="casadical-figures"
            )
            from .signals import held

            with held():  # a signal inside fork() (its at-fork hooks) was swallowed as "ignored"
                self.proc.start()
            child.close()
        except OSError as exc:
            self.reason = f"could not start the figure worker: {exc}"
            self.close()
        except BaseException:  # Ctrl-C or SIGHUP while starting: __exit__ will not run, so stop it here
            self.close()
            raise
        return self

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def draw(self, jobs) -> bool:
        """Send ``[(path, kind, data), ...]``; False if the worker cannot take them (draw in-process).

        The data go through the pipe from a thread: a worker still importing
        matplotlib reads them only when ready, and the caller goes on meanwhile.
        """
        if not self.alive:
            return False
        msg = [(str(p), k, d) for p, k, d in jobs]

        def send():
            try:
                self.conn.send(msg)
            except BaseException as exc:  # noqa: BLE001 - reported by wait()
                self._send_error = exc

        self._sender = threading.Thread(target=send, name="casadical-figure-data", daemon=True)
        self._sender.start()
        self._sent = True
        return True

    def wait(self, timeout: float = TIMEOUT_S) -> bool:
        """True when the worker has drawn what :meth:`draw` sent; False (worker stopped) otherwise."""
        if not self._sent or self.proc is None:
            return False
        assert self._sender is not None and self.conn is not None  # set by draw() and start() with _sent and proc
        try:
            self._sender.join(timeout)
            if self._send_error is not None or self._sender.is_alive():
                raise OSError(f"could not send the figure data: {self._send_error or 'timed out'}")
            from multiprocessing.connection import wait

            ready = wait([self.conn, self.proc.sentinel], timeout)  # an answer, or the worker's end
            if self.conn in ready:
                status, text = self.conn.recv()
                if status == "ok":
                    self._sent = False
                    return True
                self.reason = f"figure worker failed:\n{text}"
            elif ready:
                self.reason = f"figure worker ended (exit code {self.proc.exitcode})"
            else:
                self.reason = f"figure worker did not finish within {timeout:g} s"
        except (EOFError, OSError) as exc:
            self.reason = f"figure worker died or is unreachable ({type(exc).__name__}: {exc})"
        self.close()
        return False

    def close(self) -> None:
        """Stop the worker (if running) and reap it; it kills and reaps its drawing children first.

        Signals are held meanwhile; should the worker not end within
        :data:`STOP_S` it is killed (its children then die with it, PR_SET_PDEATHSIG).
        """
        from .signals import held

        with held():  # a second Ctrl-C or SIGHUP must not cut this short and leave processes behind
            proc, conn = self.proc, self.conn
            self.proc = self.conn = None
            self._sent = False
            if proc is not None:
                # idle (nothing to lose) or drawing for a run that ends now (error, Ctrl-C): SIGTERM makes it
                # kill and reap its drawing children first; SIGKILL if it does not end soon
                proc.terminate()
                proc.join(STOP_S)
                if proc.exitcode is None:
                    proc.kill()
                    proc.join(5)
            if conn is not None:
                conn.close()

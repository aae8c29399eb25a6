"""BLAS thread limiting for calibration work.

Multithreaded BLAS costs more than it gains on the tall, thin matrices of a
calibration: an SVD of a 6000 × 27 matrix took 1.7 ms on one OpenBLAS thread
and 0.36 s on two on this 2-core machine under load (spinning threads
competing with other processes; the Gram passes run in forked workers
already). :func:`single_thread` holds BLAS/OpenMP at one thread for the
duration of a ``with`` block. The
``threadpoolctl.ThreadpoolController`` is created once and cached: creating
it (and so ``with threadpool_limits(1)``) inspects the loaded libraries,
about 0.7 ms a time, while ``controller.limit(limits=1)`` on the cached
controller costs about 16 µs.
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["single_thread", "limit_threads", "blas_small", "BLAS_SINGLE_WORK"]

_CONTROLLER: list = []


def _controller():
    if not _CONTROLLER:
        try:
            from threadpoolctl import ThreadpoolController

            _CONTROLLER.append(ThreadpoolController())
        except Exception:  # noqa: BLE001 - threadpoolctl missing or unable to inspect: no limiting
            _CONTROLLER.append(None)
    return _CONTROLLER[0]


#: OpenBLAS runs a GEMM of m·n·k below 65536 × GEMM_MULTITHREAD_THRESHOLD (4) on the calling thread: a
#: problem whose rows × parameters² is below it calls no threaded BLAS, and limiting (~14 µs to enter and
#: leave) is a twentieth of its solve (:func:`blas_small`)
BLAS_SINGLE_WORK = 65536 * 4


def blas_small(rows: int, params: int) -> bool:
    """True if a problem of ``rows`` × ``params`` is too small for OpenBLAS to use threads on."""
    return rows * params * params < BLAS_SINGLE_WORK


def single_thread(enable: bool = True):
    """Context manager limiting BLAS/OpenMP thread pools to one thread (no-op if not ``enable``)."""
    c = _controller() if enable else None
    if c is None:
        return contextlib.nullcontext()
    return c.limit(limits=1)


_LIMITED: list = []


def limit_threads(n: int = 1) -> bool:
    """Limit BLAS/OpenMP thread pools of this process to ``n`` for good (a study's worker); True if applied.

    Also sets ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` (unless set) for the
    processes started later. The many small factorisations of a study run 10–50× slower with oversubscribed
    BLAS threads when several runs share the cores.
    """
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))
    if _LIMITED and _LIMITED[-1][0] == n:
        return True
    c = _controller()
    if c is None:
        return False
    _LIMITED.append((n, c.limit(limits=n)))  # kept: the limit holds until the process ends
    return True

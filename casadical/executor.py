"""One executor for batches of independent runs: this process, local workers (joblib/loky) or Dask.

``compare`` (one task per simulated data set) and ``calibrate-many`` (one
task per robot) both hand :func:`run_unordered` a picklable function and a
list of tasks and consume the results as they finish, so a progress bar can
count them and the output table can grow while the batch runs.

* ``jobs=1`` (or a single task): a plain loop in this process.
* otherwise, without a scheduler: joblib's loky process pool (``jobs=-1``: all
  cores). loky limits BLAS threads in its workers to cores / jobs.
* ``scheduler="tcp://HOST:PORT"`` (or a :class:`distributed.Client`): Dask
  distributed, ``Client.map`` + ``as_completed`` (needs ``casadical[distributed]``).
  The nanny of a Dask worker starts it with one BLAS thread.

Each task carries its data by value (a robot's measurements, or the seeds of a
simulated data set), so a worker never re-reads shared paths. What every task
shares (the robots' models) goes once as ``shared``: scattered to every Dask
worker (``Client.scatter(broadcast=True)``, the graph holds its key, not its
bytes; the tasks are scattered too), or pickled with each task for loky (give
few, large tasks: :mod:`casadical.fleet` sends batches of robots). The
CasADi Functions a task needs are built once per worker process (the
Kinematics cache keyed on model structure, and the on-disk compile cache of
:mod:`casadical.compile`), not once per task.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["Finished", "run_unordered", "describe", "connect"]


@dataclass
class Finished:
    """One finished task: its position in the task list and its value, or why it produced none.

    ``error`` is set when the task raised or the executor lost it (a worker
    died); task functions should report expected failures in their value.
    """

    index: int
    value: Any = None
    error: str = ""


def describe(jobs: int = -1, scheduler: Any = None) -> str:
    """A short label of where the runs go (for logs and run records)."""
    if scheduler is not None:
        return f"dask scheduler {getattr(scheduler, 'scheduler_address', scheduler)}"
    return "this process" if jobs == 1 else f"local processes (joblib/loky, jobs={jobs})"


def connect(scheduler: Any):
    """A :class:`distributed.Client` for ``scheduler`` (an address, a cluster or a client).

    Raises
    ------
    ImportError
        With the install hint, when Dask distributed is not installed.
    """
    try:
        from distributed import Client
    except ImportError as exc:  # the extra is optional: say how to get it
        raise ImportError("--scheduler needs Dask distributed: pip install 'casadical[distributed]'") from exc
    if isinstance(scheduler, Client):
        return scheduler
    return Client(scheduler)


_NO_SHARED = object()


def _call(fn: Callable, i: int, task: Any, *shared: Any) -> Finished:
    try:
        return Finished(i, fn(task, *shared))
    except Exception as exc:  # noqa: BLE001 - one task's bug is that task's row, not the end of the batch
        return Finished(i, None, f"{type(exc).__name__}: {exc}"[:300])


def run_unordered(
    fn: Callable[..., Any], tasks: Sequence[Any], jobs: int = -1, scheduler: Any = None, shared: Any = _NO_SHARED
) -> Iterator[Finished]:
    """Run ``fn(task)`` (``fn(task, shared)`` when ``shared`` is given) for every task; yield :class:`Finished`
    in order of completion.

    Parameters
    ----------
    fn : callable
        Picklable (a module-level function); it should not raise for a
        failed run but say so in its value.
    tasks : sequence
        Picklable task descriptions, sent to the workers by value.
    jobs : int
        Local worker processes (``-1``: all cores, ``1``: this process). Ignored with a scheduler.
    scheduler : str, distributed.Client or cluster, optional
        A Dask scheduler address (``tcp://HOST:PORT``), or an object with one.
    shared : optional
        Data every task needs (picklable): sent once to each Dask worker, with each task to loky.

    Yields
    ------
    Finished
    """
    tasks = list(tasks)
    extra = () if shared is _NO_SHARED else (shared,)
    if scheduler is not None:
        yield from _run_dask(fn, tasks, scheduler, extra)
    elif jobs == 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            yield _call(fn, i, t, *extra)
    else:
        from joblib import Parallel, delayed

        par = Parallel(n_jobs=jobs, return_as="generator_unordered", batch_size=1, pre_dispatch="all")
        finished = False
        try:
            yield from par(delayed(_call)(fn, i, t, *extra) for i, t in enumerate(tasks))
            finished = True
        finally:
            if not finished:  # Ctrl-C, SIGTERM (raised by the CLI) or an error: workers end with their parent
                _kill_local_workers()


def _kill_local_workers() -> None:
    """Stop loky's reusable worker processes now (they would otherwise idle on after an interrupted batch)."""
    try:
        from joblib.externals.loky import get_reusable_executor
    except ImportError:  # pragma: no cover - joblib without loky
        return
    try:
        get_reusable_executor().shutdown(wait=False, kill_workers=True)
    except Exception:  # noqa: BLE001 - best effort during an interrupt
        pass


def _run_dask(fn: Callable, tasks: list, scheduler: Any, extra: tuple = ()) -> Iterator[Finished]:
    own = not _is_client(scheduler)
    client = connect(getattr(scheduler, "scheduler_address", scheduler))
    from distributed import as_completed

    try:
        # the data go to the workers directly, once; the graph holds keys (a large graph by value is slow)
        shared = [client.scatter([x], broadcast=True, hash=False)[0] for x in extra]  # [x]: a dict is one object
        data = client.scatter(tasks, hash=False) if tasks else []
        futures = client.map(
            _call, [fn] * len(tasks), range(len(tasks)), data, *[[s] * len(tasks) for s in shared], pure=False
        )
        where = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                try:
                    yield fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost task (worker died) is a row too
                    yield Finished(where[fut.key], None, f"{type(exc).__name__}: {exc}"[:300])
                fut.release()
        finally:
            client.cancel([f for f in futures if not f.done()])
    finally:
        if own:
            client.close()


def _is_client(obj: Any) -> bool:
    try:
        from distributed import Client
    except ImportError:
        return False
    return isinstance(obj, Client)

"""Progress bars on stderr, by `tqdm <https://tqdm.github.io>`_.

A bar is shown only when its stream is a terminal (tqdm's ``disable=None``),
so CI logs and redirected output stay clean. :func:`set_enabled` turns every
bar off for the process (the command line's ``--quiet`` / ``--no-progress``);
``TQDM_DISABLE=1`` in the environment does the same from outside.
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm

__all__ = ["Progress", "format_duration", "set_enabled", "enabled"]

_ENABLED = True


def set_enabled(on: bool) -> None:
    """Turn progress bars on or off for the whole process (``--quiet`` calls ``set_enabled(False)``)."""
    global _ENABLED
    _ENABLED = bool(on)


def enabled() -> bool:
    """Whether progress output is allowed (see :func:`set_enabled`)."""
    return _ENABLED


def format_duration(seconds: float | None) -> str:
    """``h:mm:ss`` or ``mm:ss`` for a duration in seconds (``--:--`` if unknown)."""
    if seconds is None or not seconds == seconds or seconds in (float("inf"), float("-inf")) or seconds < 0:
        return "--:--"
    return tqdm.format_interval(seconds)


class Progress(tqdm):
    """A progress bar of ``total`` units of work: a :class:`tqdm.tqdm` with casadical's defaults.

    Parameters
    ----------
    total : int
        Number of units (e.g. solver runs).
    desc : str
        Label shown before the bar.
    stream : file, optional
        Where to write (default ``sys.stderr``). Nothing is written unless it is a terminal.
    enabled : bool
        If False nothing is written (nor when :func:`set_enabled` turned bars off).
    unit : str
        Name of a unit, for the rate.
    **kw
        Further :class:`tqdm.tqdm` options.

    Use ``update(n)`` and ``close()``, or ``with``.

    Examples
    --------
    >>> with Progress(10, "runs", enabled=False) as bar:
    ...     for _ in range(10):
    ...         bar.update()
    """

    def __init__(
        self, total: int, desc: str = "", stream: TextIO | None = None, enabled: bool = True, unit: str = "run", **kw
    ) -> None:
        kw.setdefault("dynamic_ncols", True)
        kw.setdefault("mininterval", 0.2)
        super().__init__(
            total=max(int(total), 0),
            desc=desc or None,
            unit=unit,
            file=stream if stream is not None else sys.stderr,
            disable=None if (enabled and _ENABLED) else True,  # None: shown only on a TTY
            **kw,
        )

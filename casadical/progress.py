"""A small console progress bar (count/total, rate, ETA) without dependencies.

On a terminal the bar is redrawn in place on one line; when the stream is
not a terminal (CI logs, files) a plain line is written at most every
``log_interval`` seconds, so logs stay short.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` or ``m:ss`` for a duration in seconds (``--:--`` if unknown)."""
    if seconds is None or not seconds == seconds or seconds == float("inf") or seconds < 0:
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Progress of ``total`` units of work, shown on ``stream``.

    Parameters
    ----------
    total : int
        Number of units (e.g. solver runs).
    desc : str
        Label shown before the bar.
    stream : file, optional
        Where to write (default ``sys.stderr``).
    enabled : bool
        If False nothing is written (the counters still work).
    width : int
        Width of the bar in characters.
    min_interval : float
        Minimum seconds between redraws on a terminal.
    log_interval : float
        Minimum seconds between lines when the stream is not a terminal.
    unit : str
        Name of a unit, for the rate.

    Examples
    --------
    >>> with Progress(10, "runs", enabled=False) as bar:
    ...     for _ in range(10):
    ...         bar.update()
    >>> bar.done
    10
    """

    def __init__(self, total: int, desc: str = "", stream: TextIO | None = None, enabled: bool = True,
                 width: int = 28, min_interval: float = 0.2, log_interval: float = 10.0,
                 unit: str = "run") -> None:
        self.total = max(int(total), 0)
        self.desc = desc
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.width = width
        self.min_interval = min_interval
        self.log_interval = log_interval
        self.unit = unit
        self.done = 0
        self.start = time.perf_counter()
        self._last_draw = -1e300
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._closed = False
        self._draw(force=True)

    # ------------------------------------------------------------------
    @property
    def elapsed(self) -> float:
        """Seconds since the bar was created."""
        return time.perf_counter() - self.start

    def line(self) -> str:
        """The current status line (without carriage return)."""
        el = self.elapsed
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "-" * (self.width - filled)
        rate = self.done / el if el > 0 and self.done else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        head = f"{self.desc} " if self.desc else ""
        return (f"{head}[{bar}] {self.done}/{self.total} {100 * frac:5.1f}% "
                f"{rate:6.2f} {self.unit}/s  elapsed {format_duration(el)}  ETA {format_duration(eta)}")

    def _draw(self, force: bool = False) -> None:
        if not self.enabled or self._closed:
            return
        now = time.perf_counter()
        interval = self.min_interval if self._tty else self.log_interval
        if not force and now - self._last_draw < interval:
            return
        self._last_draw = now
        if self._tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def update(self, n: int = 1) -> None:
        """Record ``n`` more finished units and redraw if due."""
        self.done = min(self.done + int(n), self.total) if self.total else self.done + int(n)
        self._draw(force=self.done >= self.total)

    def write(self, message: str) -> None:
        """Print a message above the bar without breaking it."""
        if not self.enabled:
            return
        if self._tty:
            self.stream.write("\r\x1b[K" + message + "\n")
            self._last_draw = -1e300
            self._draw(force=True)
        else:
            self.stream.write(message + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state and end the line."""
        if self._closed:
            return
        if self.enabled:
            if self._tty:
                self._draw(force=True)
                self.stream.write("\n")
            elif self._last_draw < 0 or self.done < self.total:
                self.stream.write(self.line() + "\n")
            self.stream.flush()
        self._closed = True

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

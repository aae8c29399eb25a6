"""Monte Carlo shares with their uncertainty: Wilson 95 % intervals and the interval of a difference.

A share of runs (e.g. "reached the global optimum") from n runs is written
with n and its Wilson score interval, ``65 % (n = 40, 49–78 %)``, by
:func:`share_text`; :mod:`.check` reads that text back. A comparison between
two methods uses Newcombe's hybrid score interval of the difference
(:func:`diff_interval`), so that "method A does better" is claimed only
where the interval excludes 0 and cannot flip on one run's rounding.
"""

from __future__ import annotations

import math

__all__ = ["Z95", "wilson", "diff_interval", "share_text", "significantly_greater"]

#: the two-sided 95 % normal quantile
Z95 = 1.959963984540054


def wilson(k: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of the share k/n, as fractions in [0, 1]; (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def diff_interval(k1: float, n1: int, k2: float, n2: int, z: float = Z95) -> tuple[float, float]:
    """Newcombe's hybrid score interval (method 10) of the difference k1/n1 − k2/n2 (fractions)."""
    p1, p2 = k1 / max(n1, 1), k2 / max(n2, 1)
    l1, u1 = wilson(k1, n1, z)
    l2, u2 = wilson(k2, n2, z)
    d = p1 - p2
    return (d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def significantly_greater(k1: float, n1: int, k2: float, n2: int) -> bool:
    """True when share 1 exceeds share 2 with the 95 % interval of the difference above 0."""
    return diff_interval(k1, n1, k2, n2)[0] > 0


def _pct(x: float) -> str:
    return f"{100 * x:.0f}"


def share_text(k: float, n: int) -> str:
    """``65 % (n = 40, 49–78 %)``: the share k/n in percent with n and its Wilson 95 % interval."""
    lo, hi = wilson(k, n)
    return f"{_pct(k / n) if n else 'n/a'} % (n = {n}, {_pct(lo)}–{_pct(hi)} %)"

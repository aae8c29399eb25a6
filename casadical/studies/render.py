"""Rendering helpers of the studies: number formats, Markdown tables, the claims table, CSV writing.

Compute functions return DataFrames and dataclasses; everything that turns
them into text lives here or in the studies' small ``render_*`` functions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

__all__ = [
    "CSV_FLOAT_FORMAT",
    "ROUNDING_MM2",
    "ROUNDING_MM",
    "g",
    "below",
    "t",
    "md_table",
    "render_claims",
    "write_csv",
    "write_text",
]

#: every CSV of results/ holds floats to 10 significant digits (the stated precision of the regeneration check)
CSV_FLOAT_FORMAT = "%.10g"


def g(x: Any, n: int = 4) -> str:
    """A number with ``n`` significant digits ('∞', 'n/a' for inf / NaN / None, yes/no for bools)."""
    if x is None:
        return "n/a"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    x = float(x)
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "∞"
    if x == 0:
        return "0"
    if 1e-3 <= abs(x) < max(1e4, 10.0**n):
        return f"{x:.{n}g}" if abs(x) < 10.0**n else f"{x:.0f}"
    m, e = f"{x:.{max(n - 1, 0)}e}".split("e")
    return f"{m}·10^{int(e)}"


#: a cost (mm²) below this is rounding noise of an exact fit: printed as "< 10^-18", not as its digits
ROUNDING_MM2 = 1e-18
#: a length (mm) or angle (deg) error below this is rounding noise of an exact fit (10⁻⁹ of a metre-size robot)
ROUNDING_MM = 1e-9
#: a relative spread below this is rounding noise (the CSVs' 10 digits)
ROUNDING_REL = 1e-8
#: a difference between two converged solvers' results (mm, deg) below this is their stopping tests' spread
STOPPING_MM = 1e-6


def below(x: Any, floor: float, n: int = 4, ceiling: float | None = None) -> str:
    """:func:`g`, except that a value at rounding level (``|x| < floor``) is written "< 10^k", not as digits.

    Its digits differ from one CPU to the next (BLAS kernel, SIMD width); the
    text says what the value is — rounding noise — and stays the same. A value
    above ``ceiling`` (a diverged run, a step through a rounding-level pivot)
    is written "> 10^k" for the same reason.
    """
    if x is not None and not isinstance(x, (bool, np.bool_)) and math.isfinite(float(x)):
        if 0 < abs(float(x)) < floor:
            return f"< 10^{int(round(math.log10(floor)))}"
        if ceiling is not None and abs(float(x)) > ceiling:
            return f"> 10^{int(round(math.log10(ceiling)))}"
    return g(x, n)


def _floor_of(col: str) -> float | None:
    """The rounding level of a column, by its unit suffix (None: no floor)."""
    if col.endswith("_mm2") or col.startswith("cost"):
        return ROUNDING_MM2
    if "diff" in col or "minus" in col:
        return STOPPING_MM
    if col.endswith(("_mm", "_deg")) or "_mm_" in col or "_deg_" in col:
        return ROUNDING_MM
    return None


def t(x: float) -> str:
    """A figure quoted by the thesis, with the digits the thesis gives."""
    x = float(x)
    p = next(p for p in range(1, 18) if float(f"{x:.{p}g}") == x)
    s = f"{x:.{p}g}" if 1e-3 <= abs(x) < 1e6 else f"{x:.{max(p - 1, 0)}e}"
    if "e" in s:
        m, e = s.split("e")
        return f"{m}·10^{int(e)}" if m != "1" else f"10^{int(e)}"
    return s


def _cell(v: Any, col: str = "") -> str:
    floor = _floor_of(col)
    if isinstance(v, (float, np.floating)) and floor is not None:
        return below(v, floor)
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return g(v)
    return str(v)


def md_table(
    df: pd.DataFrame,
    cols: list[str],
    headers: list[str] | None = None,
    fmt: dict[str, Callable[[Any], str]] | None = None,
) -> str:
    """A Markdown table of ``df[cols]`` (headers default to the column names; ``fmt`` per column)."""
    headers = headers or cols
    fmt = fmt or {}
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        out.append("| " + " | ".join(fmt[c](r[c]) if c in fmt else _cell(r[c], c) for c in cols) + " |")
    return "\n".join(out)


def render_claims(claims: pd.DataFrame) -> str:
    """The claims table (rows of ``claims.csv``) as Markdown: one row per claim, verdict in bold."""
    df = claims.assign(verdict=claims.verdict.map(lambda v: f"**{v}**"), claim=claims.section + ": " + claims.claim)
    return md_table(
        df,
        ["claim_id", "claim", "thesis", "ours", "verdict", "why"],
        ["id", "Thesis (section): claim", "Thesis's figure", "Ours", "Verdict", "Why"],
    )


def write_csv(df: pd.DataFrame, path: str | Path) -> Path:
    """Write a results table at the stated precision (:data:`CSV_FLOAT_FORMAT`), no index, ``\\n`` line ends."""
    path = Path(path)
    df.to_csv(path, index=False, float_format=CSV_FLOAT_FORMAT, lineterminator="\n")
    return path


def write_text(text: str | Iterable[str], path: str | Path) -> Path:
    """Write Markdown (a string or its lines), ending in one newline."""
    path = Path(path)
    s = text if isinstance(text, str) else "\n".join(text)
    path.write_text(s.rstrip("\n") + "\n")
    return path

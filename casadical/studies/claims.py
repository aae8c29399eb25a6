"""A claim of the thesis, tested: one row of ``results/claims.csv``.

Claims are data. Each study builds its rows next to the computation that
supports them; :func:`casadical.studies.render.render_claims` turns the rows
into the report's table.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass

import pandas as pd

__all__ = ["Claim", "CLAIM_COLUMNS", "VERDICTS", "claims_frame", "verdict"]

#: the columns of claims.csv
CLAIM_COLUMNS = ("claim_id", "section", "claim", "thesis", "ours", "verdict", "why")
#: the verdicts used (a claim may also say which part holds, e.g. "partly")
VERDICTS = ("agree", "partly", "disagree", "not reproduced", "not reproducible: set-up unknown")


@dataclass(frozen=True)
class Claim:
    """A claim of the thesis with its figure, ours, the verdict and a one-line why.

    Attributes
    ----------
    claim_id : str
        Stable identifier (e.g. ``gmf-cond-J``), used to refer to the claim.
    section : str
        Thesis section(s), e.g. ``5.1.1``.
    claim : str
        The claim in the thesis's words (or close to them).
    thesis : str
        The thesis's figure.
    ours : str
        What we computed (formatted from computed values).
    verdict : str
        One of :data:`VERDICTS`.
    why : str
        One line: why this verdict.
    """

    claim_id: str
    section: str
    claim: str
    thesis: str
    ours: str
    verdict: str
    why: str

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise ValueError(f"claim {self.claim_id}: verdict {self.verdict!r} is not one of {VERDICTS}")
        if "\n" in self.why:
            raise ValueError(f"claim {self.claim_id}: 'why' must be one line")


def verdict(ok: bool, partly: bool = False) -> str:
    """``agree`` if ok, else ``partly`` or ``disagree``."""
    return "agree" if ok else ("partly" if partly else "disagree")


def claims_frame(claims: Iterable[Claim]) -> pd.DataFrame:
    """The rows of ``claims.csv`` (columns :data:`CLAIM_COLUMNS`); claim ids must be unique."""
    df = pd.DataFrame([asdict(c) for c in claims], columns=list(CLAIM_COLUMNS))
    dup = df.claim_id[df.claim_id.duplicated()].tolist()
    if dup:
        raise ValueError(f"duplicate claim ids {dup}")
    return df

"""The reproducibility contract of ``results/``, and the one tool that enforces it.

Regenerated results are compared with the committed ones *under tolerances*,
not byte for byte: another CPU (BLAS kernel, SIMD width) rounds differently,
and a solver that stops at rounding level stops at a different rounding-level
point. What must hold on every machine:

* **Tables** (CSV): the same columns, rows and labels; text, flags and
  integer counts equal; each float cell within its column's tolerance,
  ``|new − committed| ≤ abs + rel·|committed|`` (:data:`CLASSES`, chosen per
  table, column and row by :data:`RULES`). Values of a run that diverged in
  both versions are not results and are not compared.
* **Monte Carlo per-run rows** (:data:`FLIP_ROWS`): up to the stated number
  of rows may differ beyond tolerance — runs whose outcome flips on
  rounding (chaotic far starts, singular starts); their number is reported.
* **Prose** (``*.md``, the ``ours``/``why`` cells of ``claims.csv``): the
  text with its numbers taken out must match exactly; each number is
  compared within ``rel`` of the prose class plus one unit of its last
  printed digit. A share written ``65 % (n = 40, 49–78 %)`` (:mod:`.stats`)
  and a count ``k of n`` pass when the new share lies inside the committed
  one's Wilson 95 % interval, or when the 99.9 % interval of the
  difference of the two (Newcombe) contains 0 (two independent samples of
  a chaotic statistic; 99.9 % since a file holds many shares). Lines of the Markdown tables rendered from
  Monte Carlo rows follow the row allowance of their section
  (:data:`FLIP_SECTIONS`).
* A claim's **verdict** must be identical.

Not compared: run times (``*_timings.*``, ``benchmark*``), figures and
``environment.json``. Entry points: ``casadical reproduce --check [--quick]``,
the study scripts' ``--check``, and the test suite (:func:`compare_dirs`).
"""

from __future__ import annotations

import difflib
import fnmatch
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from .stats import diff_interval, wilson

__all__ = [
    "Tol",
    "CLASSES",
    "RULES",
    "FLIP_ROWS",
    "FLIP_SECTIONS",
    "Difference",
    "CheckResult",
    "compare_dirs",
    "compare_files",
    "compare_prose",
    "contract_text",
    "render_result",
    "regenerate_and_check",
    "check_script",
    "EXEMPT",
]


@dataclass(frozen=True)
class Tol:
    """A tolerance class: a cell passes when ``|new − old| ≤ abs + rel·|old|`` (``None`` = not compared)."""

    name: str
    rel: float | None
    abs: float = 0.0
    why: str = ""

    def allows(self, old: float, new: float) -> bool:
        if self.rel is None:
            return True
        if math.isnan(old) or math.isnan(new):
            return math.isnan(old) and math.isnan(new)
        if math.isinf(old) or math.isinf(new):
            return old == new
        return abs(new - old) <= self.abs + self.rel * abs(old)

    def limit(self, old: float) -> float:
        return float("inf") if self.rel is None else self.abs + self.rel * abs(old)

    def __str__(self) -> str:
        if self.rel is None:
            return f"{self.name} (not compared)"
        return f"{self.name} (rel {self.rel:g}, abs {self.abs:g})"


#: the tolerance classes (abs in the column's unit: mm, deg, mm²; dimensionless for condition numbers)
CLASSES: dict[str, Tol] = {
    c.name: c
    for c in (
        Tol("exact", 0.0, 0.0, "text, flags, labels, integer counts, iterations"),
        Tol(
            "double",
            1e-6,
            0.0,
            "float64 dimensionless results (condition numbers at a solver's end point: "
            "observed 1e-7 across BLAS kernels)",
        ),
        Tol(
            "double-mm",
            1e-6,
            1e-9,
            "float64 lengths/angles (mm, deg) at a solver's stopping point (observed 1.4e-7 "
            "across kernels); below 1e-9 is the rounding level of an exact fit",
        ),
        Tol("rounding-mm2", 1e-7, 1e-18, "costs (mm²): below 1e-18 mm² a cost is rounding noise of an exact fit"),
        Tol(
            "difference",
            1e-7,
            1e-9,
            "a difference of two fitted values (cost excess over the reference, mm²; "
            "method − two-step, mm): rounding of what it subtracts",
        ),
        Tol("sdp", 1e-6, 0.0, "SDP-optimal scalings and their condition numbers (Clarabel's own tolerance)"),
        Tol(
            "float32-fit",
            0.5,
            1e-4,
            "single-precision solves: parameter errors/costs are float32 rounding noise "
            "(eps32·cond); compared to the order of magnitude",
        ),
        Tol("float32-cost", 1e-4, 1e-10, "single-precision solves: cost and rms residual"),
        Tol(
            "printed-6",
            1e-5,
            1e-9,
            "tables written at 6 significant digits (robust, orientation, pose selection): one unit of the 6th digit",
        ),
        Tol(
            "diverged",
            None,
            0.0,
            "values of a run that diverged/failed/did not converge in both versions (same "
            "status): where an iteration limit or a blow-up struck is not a result",
        ),
        Tol("prose", 1e-6, 0.0, "numbers in text: rel 1e-6 plus one unit of the last printed digit"),
    )
}


def float32_rows(row) -> bool:
    """Rows of a single-precision solve (precision_study.csv)."""
    return row.get("precision") == "float32"


def sdp_rows(row) -> bool:
    """Rows of an SDP-optimal scaling (conditioning.csv)."""
    return "optimal" in str(row.get("matrix", ""))


#: (file pattern, column regex, row filter or None, class): the first match decides; unmatched floats are
#: 'double-mm' for *_mm / *_deg columns, 'rounding-mm2' for *_mm2, else 'double'; ints, bools, text 'exact'
RULES: list[tuple[str, str, Callable[[pd.Series], bool] | None, str]] = [
    ("precision_study.csv", r"cost_mm2|rms_residual_mm", float32_rows, "float32-cost"),
    ("precision_study.csv", r"param_err_.*|cond_.*", float32_rows, "float32-fit"),
    ("conditioning.csv", r"cond_.*|.*sigma.*|.*eig.*", sdp_rows, "sdp"),
    ("optimal_scaling*.csv", r".*", None, "sdp"),
    ("robust_study.csv", r".*", None, "printed-6"),
    ("orientation_study.csv", r".*", None, "printed-6"),
    ("pose_selection*.csv", r".*", None, "printed-6"),
    ("*.csv", r"cost_excess_mm2|.*_minus_.*", None, "difference"),
    ("*.csv", r".*_mm2", None, "rounding-mm2"),
]

#: per-run Monte Carlo tables: file → (rows that may differ beyond tolerance, as a fraction of the rows, why)
FLIP_ROWS: dict[str, tuple[float, str]] = {
    "multistart_study.csv": (
        0.75,
        "far starts are chaotic for the standard method: between two OpenBLAS kernels "
        "173 of 720 rows differed (the quick run: 18 of 72); the outcomes that flip are "
        "counted by flips_when_nudged",
    ),
    "multistart_minima.csv": (
        1.0,
        "a summary of multistart_study.csv's rows: minima reached by few runs appear or "
        "vanish with them (its shares are checked in claims.csv and REPORT.md)",
    ),
    "solver_comparison.csv": (
        0.35,
        "per-run rows of the convergence-basin Monte Carlo: between two CPUs 965 of "
        "3720 rows differed (334 in iterations, 81 outcomes), mostly the standard method "
        "from far starts and exact-data stops at rounding level",
    ),
    "precision_study.csv": (0.25, "the naive loop and float32 at the PUMA's singular start stop at chaotic points"),
}
#: REPORT.md sections (heading prefix) whose Markdown table rows are rendered from Monte Carlo rows
FLIP_SECTIONS: dict[str, float] = {
    "## Unique solution? Multi-start study": 1.0,
    "## Does the standard method need scaling?": 0.5,
    "## Distinct minima found": 1.0,
}
#: Markdown files whose table rows are all rendered from few-seed studies: share of table rows that may differ
FLIP_TABLES: dict[str, tuple[float, str]] = {
    "robust_study.md": (
        0.2,
        "worst ratio over 10 seeds includes fits that do not converge (plain least squares "
        "with 15 % gross errors): 192.3 → 195.8 between two CPUs",
    )
}
#: columns identifying a row (must match exactly even in a Monte Carlo table)
KEYS: dict[str, tuple[str, ...]] = {
    "multistart_study.csv": ("robot", "init_rot_err_deg", "init_trans_err_mm", "start", "seed", "label"),
    "multistart_minima.csv": ("robot", "minimum"),
}
#: not part of the contract (machine-dependent or binary)
EXEMPT = (
    "*_timings.*",
    "benchmark*",
    "*.png",
    "environment.json",
    "codegen_benchmark.csv",
    "fleet_benchmark.csv",
    "solver_comparison_timings.*",
    "reproduce_timings.csv",
)
#: prose cells of claims.csv (compared as text with numbers); 'verdict' is compared exactly
PROSE_COLUMNS = {"claims.csv": ("ours", "why")}
#: solver messages: the text around the numbers exactly, the numbers (rounding-level diagnostics) not compared
MESSAGE_COLUMNS = {"solver_comparison.csv": ("message", "error")}
_DIVERGED = ("diverged", "failed", "non-finite", "nonfinite")


@dataclass
class Difference:
    """One difference beyond the contract."""

    file: str
    row: str
    column: str
    committed: str
    new: str
    tolerance: str


@dataclass
class CheckResult:
    """The outcome of a comparison: differences beyond the contract, flips used, largest difference per class."""

    differences: list[Difference] = field(default_factory=list)
    flips: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # file → (differing rows, allowed, rows)
    largest: dict[str, tuple[float, str]] = field(default_factory=dict)  # class → (|Δ| / limit, where)
    files: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.differences

    def note(self, cls: str, ratio: float, where: str) -> None:
        if ratio > self.largest.get(cls, (-1.0, ""))[0]:
            self.largest[cls] = (ratio, where)


def tolerance_for(file: str, column: str, row: pd.Series | dict) -> Tol:
    """The tolerance class of one float cell (see :data:`RULES`)."""
    for pat, cols, where, cls in RULES:
        if fnmatch.fnmatch(file, pat) and re.fullmatch(cols, column) and (where is None or where(row)):
            return CLASSES[cls]
    if column.endswith("_mm2"):
        return CLASSES["rounding-mm2"]
    if re.search(r"_(mm|deg)(_|$)", column):
        return CLASSES["double-mm"]
    return CLASSES["double"]


def _fmt(v) -> str:
    if isinstance(v, float):
        return "NaN" if math.isnan(v) else f"{v:.10g}"
    return str(v)


def _diverged(row: dict) -> bool:
    st = str(row.get("status", row.get("outcome", ""))).lower()
    return any(st.startswith(d) for d in _DIVERGED) or str(row.get("success", "")) == "False"


def _row_label(df: pd.DataFrame, i: int, keys: tuple[str, ...]) -> str:
    if keys:
        return ", ".join(f"{k}={_fmt(df.iloc[i][k])}" for k in keys if k in df.columns)
    return str(i + 2)  # the line of the CSV (header = line 1)


def _cell_diffs(file: str, old: dict, new: dict, columns, res: CheckResult, where: str) -> list[Difference]:
    """The cells of one row beyond tolerance (and note the largest difference per class)."""
    out = []
    skip = _diverged(old) and _diverged(new) and old.get("status", 0) == new.get("status", 0)
    for c in columns:
        if file == "claims.csv" and c == "verdict":
            continue  # compared by claim id (compare_claims_verdicts)
        a, b = old[c], new[c]
        if isinstance(a, float) or isinstance(b, float):
            fa: float | None
            fb: float | None
            try:
                fa, fb = float(a), float(b)
            except (TypeError, ValueError):
                fa = fb = None
            if fa is not None and fb is not None:  # both or neither
                tol = CLASSES["diverged"] if skip else tolerance_for(file, c, old)
                if tol.rel is None:
                    continue
                d = abs(fb - fa) if math.isfinite(fa) and math.isfinite(fb) else (0.0 if _same(fa, fb) else math.inf)
                lim = tol.limit(fa)
                if not tol.allows(fa, fb):
                    out.append(Difference(file, where, c, _fmt(fa), _fmt(fb), str(tol)))
                else:  # the largest difference within the contract, per class (the flips are counted apart)
                    res.note(tol.name, d / lim if lim > 0 else 0.0, f"{file} {where} {c}: {_fmt(fa)} → {_fmt(fb)}")
                continue
        if c in MESSAGE_COLUMNS.get(file, ()):
            if _tokens(str(a))[0] != _tokens(str(b))[0]:
                out.append(
                    Difference(file, where, c, str(a), str(b), "exact: the message's text (numbers not compared)")
                )
        elif file in PROSE_COLUMNS and c in PROSE_COLUMNS[file]:
            why = compare_prose(str(a), str(b), res, f"{file} {where} {c}")
            if why:
                out.append(Difference(file, where, c, str(a), str(b), why))
        elif _fmt(a) != _fmt(b):
            out.append(Difference(file, where, c, _fmt(a), _fmt(b), str(CLASSES["exact"])))
    return out


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def _read(path: Path) -> pd.DataFrame:
    # no NA parsing of text ('none' stays 'none'); numbers as numbers
    return pd.read_csv(path, keep_default_na=False, na_values=["", "NaN", "nan"])


def compare_csv(file: str, old_path: Path, new_path: Path, res: CheckResult) -> None:
    """Compare one table under the contract, appending to ``res``."""
    old, new = _read(old_path), _read(new_path)
    if list(old.columns) != list(new.columns):
        res.differences.append(
            Difference(file, "header", "", ",".join(old.columns), ",".join(new.columns), "exact: the same columns")
        )
        return
    keys = KEYS.get(file, ())
    frac = FLIP_ROWS.get(file, (0.0, ""))[0]
    if keys:  # align by key; a missing/extra row counts as a differing row of a Monte Carlo table
        ko = [tuple(_fmt(v) for v in r) for r in old[list(keys)].itertuples(index=False)]
        kn = [tuple(_fmt(v) for v in r) for r in new[list(keys)].itertuples(index=False)]
        at, known = {k: j for j, k in enumerate(kn)}, set(ko)
        pairs = [(i, at.get(k)) for i, k in enumerate(ko)]
        extra = [j for j, k in enumerate(kn) if k not in known]
    else:
        if len(old) != len(new) and not frac:
            res.differences.append(Difference(file, "rows", "", str(len(old)), str(len(new)), "exact: row count"))
            return
        pairs = [(i, i if i < len(new) else None) for i in range(len(old))]
        extra = list(range(len(old), len(new)))
    bad_rows: list[list[Difference]] = []
    for i, j in pairs:
        where = _row_label(old, i, keys)
        if j is None:
            bad_rows.append([Difference(file, where, "(row)", "present", "missing", "Monte Carlo row")])
            continue
        d = _cell_diffs(file, old.iloc[i].to_dict(), new.iloc[j].to_dict(), old.columns, res, where)
        if d:
            bad_rows.append(d)
    bad_rows += [
        [Difference(file, _row_label(new, j, keys), "(row)", "absent", "new", "Monte Carlo row")] for j in extra
    ]
    _settle_rows(file, bad_rows, frac, max(len(old), 1), res)


def _settle_rows(file: str, bad_rows: list[list[Difference]], frac: float, n: int, res: CheckResult) -> None:
    """Differing rows of a Monte Carlo table pass while within its allowance; every other difference counts."""
    if frac:
        allowed = int(math.floor(frac * n))
        res.flips[file] = (len(bad_rows), allowed, n)
        if len(bad_rows) <= allowed:
            return
        res.differences.append(
            Difference(
                file,
                f"{len(bad_rows)} rows",
                "(any)",
                f"≤ {allowed} may differ",
                f"{len(bad_rows)} differ",
                f"Monte Carlo rows: {frac:.0%} of {n}",
            )
        )
    for d in bad_rows:
        res.differences.extend(d)


# ---- prose ---------------------------------------------------------------------------------------------------------

_NUM = r"[-−]?\d+(?:\.\d+)?(?:(?:·10\^|e)[-−+]?\d+)?"
_SHARE = re.compile(r"(\d+(?:\.\d+)?) % \(n = (\d+), (\d+(?:\.\d+)?)–(\d+(?:\.\d+)?) %\)")
_KOFN = re.compile(r"\b(\d+) of (\d+)\b")
_NUMBER = re.compile(r"(?<![\w.])" + _NUM + r"(?![\w])")
_ANY = re.compile(f"(?P<share>{_SHARE.pattern})|(?P<kofn>{_KOFN.pattern})|(?P<num>{_NUMBER.pattern})")


def _tokens(s: str) -> tuple[str, list[tuple[str, tuple]]]:
    """Text with shares, counts and numbers replaced by placeholders, and the values taken out."""
    vals: list[tuple[str, tuple]] = []
    out = []
    pos = 0
    for m in _ANY.finditer(s):
        out.append(s[pos : m.start()])
        kind = next(k for k in ("share", "kofn", "num") if m.group(k) is not None)
        sm = {"share": _SHARE, "kofn": _KOFN, "num": _NUMBER}[kind].fullmatch(m.group(0))
        assert sm is not None  # _ANY is the union of the three patterns
        vals.append((kind, sm.groups() if kind != "num" else (m.group(0),)))
        out.append("\x00" + kind + "\x00")
        pos = m.end()
    out.append(s[pos:])
    return "".join(out), vals


def _num(s: str) -> float:
    s = s.replace("−", "-")
    if "·10^" in s:
        m, e = s.split("·10^")
        return float(m) * 10.0 ** int(e)
    return float(s)


def _unit_last_digit(s: str) -> float:
    s = s.replace("−", "-")
    e = 0
    if "·10^" in s:
        s, ex = s.split("·10^")
        e = int(ex)
    elif "e" in s:
        s, ex = s.split("e")
        e = int(ex)
    dec = len(s.split(".")[1]) if "." in s else 0
    return 10.0 ** (e - dec)


def compare_prose(old: str, new: str, res: CheckResult | None = None, where: str = "") -> str | None:
    """None if ``new`` matches ``old`` under the prose contract, else a one-line reason."""
    so, vo = _tokens(old)
    sn, vn = _tokens(new)
    if so != sn or [k for k, _ in vo] != [k for k, _ in vn]:
        return "exact: the text around the numbers"
    prose = CLASSES["prose"]
    assert prose.rel is not None  # the prose class compares numbers
    for (kind, a), (_, b) in zip(vo, vn):
        if kind == "share":
            p, n, lo, hi = float(a[0]), int(a[1]), float(a[2]), float(a[3])
            pn, nn = float(b[0]), int(b[1])
            if nn != n:
                return f"share: n = {n} → {nn} (the number of runs must match)"
            # the interval's ends are printed to 1 %
            if not (lo - 0.5 <= pn <= hi + 0.5 or _same_share(p / 100 * n, n, pn / 100 * nn, nn)):
                return (
                    f"share {pn:g} % outside the committed {p:g} % (n = {n}, {lo:g}–{hi:g} %) and the "
                    "difference's interval excludes 0"
                )
            if res is not None:
                res.note("share (Wilson 95 %)", _ratio_in(pn, lo, hi, p), f"{where}: {p:g} % → {pn:g} %")
        elif kind == "kofn":
            k, n, kn, nn = int(a[0]), int(a[1]), int(b[0]), int(b[1])
            lo, hi = wilson(k, n)
            if k == kn and n == nn:
                continue
            if not (n and nn and (lo - 1e-12 <= kn / nn <= hi + 1e-12 or _same_share(k, n, kn, nn))):
                return (
                    f"count {kn} of {nn} outside the Wilson 95 % interval of {k} of {n} "
                    f"({100 * lo:.0f}–{100 * hi:.0f} %) and the difference's interval excludes 0"
                )
            if res is not None:
                res.note(
                    "count (Wilson 95 %)", _ratio_in(kn / nn, lo, hi, k / n), f"{where}: {k} of {n} → {kn} of {nn}"
                )
        else:
            x, y = _num(a[0]), _num(b[0])
            lim = prose.rel * abs(x) + max(_unit_last_digit(a[0]), _unit_last_digit(b[0])) * (1 + 1e-9)
            if abs(y - x) > lim:
                return f"number {a[0]} → {b[0]}: beyond {prose} and one unit of the last digit"
            if res is not None and y != x:
                res.note("prose", abs(y - x) / lim, f"{where}: {a[0]} → {b[0]}")
    return None


def _same_share(k: float, n: int, kn: float, nn: int) -> bool:
    """Two independent estimates of one share: the 95 % interval of their difference (Newcombe) contains 0.

    Where every run of a statistic is chaotic (e.g. the runs that flip when
    nudged), the committed and the new value are two independent samples;
    the new value alone then falls outside the committed interval on ~17 %
    of machines. The difference's interval is taken at 99.9 % (:data:`Z_MANY`)
    because a file holds many shares.
    """
    lo, hi = diff_interval(kn, nn, k, n, z=Z_MANY)
    return lo <= 0 <= hi


#: the difference test is two-sided at 99.9 %: solver_comparison.md alone holds ~150 shares, so at 95 % a few
#: would fail by chance on every machine (the far-start standard runs are chaotic: 78 % → 60 % of n = 60 seen)
Z_MANY = 3.2905


def _ratio_in(v: float, lo: float, hi: float, centre: float) -> float:
    """How far ``v`` sits from ``centre`` towards the interval's end (1 = at the end)."""
    if v >= centre:
        return 0.0 if v == centre else (v - centre) / max(hi - centre, 1e-12)
    return (centre - v) / max(centre - lo, 1e-12)


def compare_markdown(file: str, old_path: Path, new_path: Path, res: CheckResult) -> None:
    """Compare Markdown line by line (aligned), numbers under the prose contract; MC table rows may flip."""
    a, b = old_path.read_text().splitlines(), new_path.read_text().splitlines()
    section_a = _sections(a)
    sm = difflib.SequenceMatcher(None, [_tokens(x)[0] for x in a], [_tokens(x)[0] for x in b], autojunk=False)
    flips: dict[str, list[Difference]] = {}
    for op, i1, i2, j1, j2 in sm.get_opcodes():
        for k in range(max(i2 - i1, j2 - j1)):
            i, j = i1 + k, j1 + k
            lo = a[i] if i < i2 else None
            ln = b[j] if j < j2 else None
            why = None if op == "equal" else "exact: line"
            if lo is not None and ln is not None:
                why = compare_prose(lo, ln, res, f"{file} line {i + 1}")
            if why is None:
                continue
            sec = section_a[min(i, len(a) - 1)] if a else ""
            d = Difference(
                file,
                f"line {i + 1 if lo is not None else j + 1}",
                sec[:40],
                lo if lo is not None else "(absent)",
                ln if ln is not None else "(absent)",
                why,
            )
            mc = next((p for p in FLIP_SECTIONS if sec.startswith(p)), None)
            if mc is None and file in FLIP_TABLES:
                mc = ""
            if mc is not None and ((lo or "").startswith("|") or (ln or "").startswith("|")):
                flips.setdefault(mc, []).append(d)
            else:
                res.differences.append(d)
    for sec, ds in flips.items():
        rows = sum(1 for i, x in enumerate(a) if x.startswith("|") and section_a[i].startswith(sec))
        frac = FLIP_SECTIONS[sec] if sec else FLIP_TABLES[file][0]
        _settle_rows(f"{file} [{sec[3:] or 'tables'}]", [[d] for d in ds], frac, rows, res)


def _sections(lines: list[str]) -> list[str]:
    cur, out = "", []
    for x in lines:
        if x.startswith("## "):
            cur = x
        out.append(cur)
    return out


def compare_claims_verdicts(old_path: Path, new_path: Path, res: CheckResult) -> None:
    """A claim's verdict must be identical (checked by claim id, before anything else in claims.csv)."""
    old, new = _read(old_path), _read(new_path)
    vo, vn = dict(zip(old.claim_id, old.verdict)), dict(zip(new.claim_id, new.verdict))
    for cid in sorted(set(vo) | set(vn)):
        if vo.get(cid) != vn.get(cid):
            res.differences.append(
                Difference(
                    "claims.csv",
                    cid,
                    "verdict",
                    str(vo.get(cid, "(absent)")),
                    str(vn.get(cid, "(absent)")),
                    "exact: a verdict must not change",
                )
            )


def _exempt(name: str) -> bool:
    return any(fnmatch.fnmatch(name, p) for p in EXEMPT)


def compare_files(committed: Path, new: Path, names: Iterable[str], res: CheckResult | None = None) -> CheckResult:
    """Compare the named files of two folders under the contract."""
    res = res or CheckResult()
    for name in sorted(names):
        o, n = Path(committed) / name, Path(new) / name
        res.files.append(name)
        if not o.exists() or not n.exists():
            res.differences.append(
                Difference(
                    name,
                    "(file)",
                    "",
                    "present" if o.exists() else "absent",
                    "present" if n.exists() else "absent",
                    "exact: the same files",
                )
            )
            continue
        if name.endswith(".csv"):
            if name == "claims.csv":
                compare_claims_verdicts(o, n, res)
            compare_csv(name, o, n, res)
        elif name.endswith(".md"):
            compare_markdown(name, o, n, res)
        elif o.read_bytes() != n.read_bytes():
            res.differences.append(Difference(name, "(file)", "", "bytes", "differ", "exact: bytes"))
    return res


def compare_dirs(committed: str | Path, new: str | Path, only: Iterable[str] | None = None) -> CheckResult:
    """Compare every file that ``new`` wrote (or ``only`` these names) with ``committed`` under the contract.

    Files exempt from the contract (:data:`EXEMPT`) are skipped; a file the
    regeneration wrote that is not committed, or the reverse (for the files
    the run is responsible for), is a difference.
    """
    committed, new = Path(committed), Path(new)
    names = set(only) if only is not None else {p.name for p in new.iterdir() if p.is_file()}
    names = {n for n in names if not _exempt(n) and (n.endswith(".csv") or n.endswith(".md"))}
    return compare_files(committed, new, names)


def regenerate_and_check(
    generate: Callable[[Path], object],
    committed: str | Path,
    only: Iterable[str] | None = None,
    out: Callable[[str], None] = print,
    refresh: str = "",
) -> int:
    """Run ``generate(tmp)`` into a temporary folder, compare with ``committed``, print the report; 0 if it passes.

    ``only`` restricts the comparison to these file names (a study script
    compares the files it writes); ``refresh`` is the command that rewrites
    the committed files, printed on failure.
    """
    import tempfile

    committed = Path(committed)
    if not committed.is_dir():
        raise FileNotFoundError(
            f"{committed}: no committed results to check against (run from a checkout of the "
            "repository, or pass the folder)"
        )
    with tempfile.TemporaryDirectory(prefix="casadical-check-") as tmp:
        generate(Path(tmp))
        res = compare_dirs(committed, tmp, only)
        out(contract_text())
        out("")
        out(render_result(res, str(committed), "regenerated"))
    if not res.ok and refresh:
        out(f"if the change is meant to alter these results, refresh them with:  {refresh}")
    return 0 if res.ok else 1


def check_script(script: str | Path, argv: list[str], committed: str | Path | None = None) -> int:
    """``python scripts/X.py --check [args]``: rerun the script with ``--out TMP`` and compare what it wrote.

    The comparison covers the files the script writes (under the same
    contract as ``reproduce --check``), against ``committed`` (default: the
    checkout's ``results/``).
    """
    import os
    import subprocess
    import sys

    script = Path(script).resolve()
    committed = Path(committed) if committed else script.parent.parent / "results"
    args = [a for a in argv if a != "--check"]

    def run(tmp: Path) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(script.parent.parent), env.get("PYTHONPATH")]))
        proc = subprocess.run([sys.executable, str(script), *args, "--out", str(tmp)], env=env)
        if proc.returncode:
            raise SystemExit(f"{script.name} failed (exit {proc.returncode}); nothing to check")

    return regenerate_and_check(run, committed, refresh=f"python3 scripts/{script.name} {' '.join(args)}".strip())


def contract_text() -> str:
    """The contract as printed by the checker: tolerance classes, rules, Monte Carlo allowances."""
    out = [
        "Reproducibility contract (casadical/studies/check.py): a float passes when |new − committed| ≤ "
        "abs + rel·|committed|",
        "",
    ]
    w = max(len(c.name) for c in CLASSES.values())
    for c in CLASSES.values():
        lim = "not compared" if c.rel is None else f"rel {c.rel:<6g} abs {c.abs:<6g}"
        out.append(f"  {c.name:<{w}}  {lim:<24} {c.why}")
    out += [
        "",
        "  per table and column (first match; other floats: *_mm/*_deg → double-mm, *_mm2 → rounding-mm2, "
        "else double; text/ints → exact):",
    ]
    for pat, cols, where, cls in RULES:
        out.append(f"    {pat:<22} {cols:<34} {'(' + where.__name__ + ')' if where else '':<16} {cls}")
    out += ["", "  Monte Carlo per-run rows that may differ beyond tolerance (flip on rounding):"]
    out += [f"    {f:<26} ≤ {frac:.0%} of the rows — {why}" for f, (frac, why) in FLIP_ROWS.items()]
    out += [f"    *.md section '{s[3:]}' tables  ≤ {frac:.0%} of their rows" for s, frac in FLIP_SECTIONS.items()]
    out += [f"    {f} tables  ≤ {frac:.0%} of their rows — {why}" for f, (frac, why) in FLIP_TABLES.items()]
    out += [
        "",
        "  prose (REPORT.md, *.md, claims.csv ours/why): text exact; numbers 'prose'; a share "
        "'p % (n = N, lo–hi %)' or a count 'k of n' passes inside the committed Wilson 95 % interval",
        "  (or where the 99.9 % interval of the difference new − committed, Newcombe, contains 0: many shares "
        "per file);",
        "  claims.csv verdict: identical.  Not compared: " + ", ".join(EXEMPT),
    ]
    return "\n".join(out)


def _clip(s: str, n: int) -> str:
    s = str(s)
    return s if len(s) <= n else s[: n - 1] + "…"


def render_result(res: CheckResult, committed: str = "", new: str = "", width: int = 60) -> str:
    """The checker's report: the differences beyond the contract as a table, the flips, the largest differences."""
    out = [f"compared {len(res.files)} files: {committed} (committed) vs {new} (regenerated)"]
    if res.flips:
        out.append("Monte Carlo rows differing beyond tolerance (allowed by the contract):")
        out += [f"  {f}: {k} of {n} rows (≤ {a} allowed)" for f, (k, a, n) in sorted(res.flips.items())]
    if res.largest:
        out.append(
            "largest difference within the contract per class, as a fraction of its tolerance (1 = at the limit):"
        )
        out += [f"  {c:<22} {r:8.3g}  at {_clip(w, 90)}" for c, (r, w) in sorted(res.largest.items())]
    if res.ok:
        out.append("PASS: every difference is within the reproducibility contract")
        return "\n".join(out)
    out.append(f"FAIL: {len(res.differences)} difference(s) beyond the contract:")
    hdr = ("file", "row", "column", "committed", "new", "tolerance")
    rows = [
        (d.file, d.row, d.column, _clip(d.committed, width), _clip(d.new, width), d.tolerance) for d in res.differences
    ]
    ws = [min(max(len(str(r[k])) for r in rows + [hdr]), 60 if k < 3 else width) for k in range(6)]
    out.append("  ".join(h.ljust(w) for h, w in zip(hdr, ws)))
    out += ["  ".join(_clip(c, w).ljust(w) for c, w in zip(r, ws)) for r in rows]
    return "\n".join(out)

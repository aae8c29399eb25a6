"""``report.md`` of ``casadical calibrate`` and its figures, drawn headless (matplotlib's Agg canvas).

Figures: per-pose position error before/after calibration (calibration and
validation sets; the rotation error too for pose fits), residuals per axis,
residuals against each joint's value, parameter changes with ±2σ bars (one
panel per kind, scaled by the changes, longer whiskers clipped and labelled),
and a correlation heat map. Methods that agree within :data:`AGREEMENT` are
drawn once, labelled together (:func:`agreement_groups`). Per-pose axes carry
the pose labels. Above :data:`MAX_POSES_PLOTTED` poses per-pose plots become
sorted-error (quantile) curves and scatter plots and histograms use a fixed
subsample, so drawing stays fast for 10⁶ poses.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from .observations.position import PositionObservation
from .report import SIGN_CONVENTION, fit_report_markdown, format_summary, summary_stats
from .result import CalibrationResult

#: the residual table's position columns, one per row label of the position observation (dx_mm, dy_mm, dz_mm)
_AXES = PositionObservation.row_labels
_DCOLS = [f"d{a}_mm" for a in _AXES]

__all__ = [
    "write_figures",
    "figure_jobs",
    "draw",
    "report_markdown",
    "agreement_groups",
    "MAX_POSES_PLOTTED",
    "FIGURES",
    "AGREEMENT",
    "COST",
]

#: above this many poses per set, per-pose plots aggregate and histograms subsample
MAX_POSES_PLOTTED = 10_000
#: figure file names (per-method ones get ``_<method label>``)
FIGURES = (
    "position_error.png",
    "rotation_error.png",
    "residuals_per_axis.png",
    "residuals_vs_joints.png",
    "parameter_changes.png",
    "correlations_<method>.png",
)


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "_", label).strip("_")


#: approximate width of one character of DejaVu Sans, in inches per point of font size (fixed margins)
_CHAR_IN = 0.6 / 72


def _figure(w: float, h: float, left: float, right: float, bottom: float, top: float):
    """A headless figure with fixed margins in inches (matplotlib's constrained layout cost ~0.35 s per report).

    Titles are set with ``y=1.0``: without it matplotlib measures every tick label of the axes (a
    third of the position-error figure's drawing) to find room above them, where these axes have none.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h)
    return fig


def _log_y(ax) -> None:
    """A log y axis with minor ticks at 2 and 5 of each decade (the default's 8 cost a tick object each)."""
    from matplotlib.ticker import LogLocator

    ax.set_yscale("log")
    ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))


#: relative drawing cost of each figure kind (CPU time on the PUMA, 24 + 23 poses), to share them out
COST = {
    "position_error": 1.0,
    "residuals_vs_joints": 1.1,
    "parameter_changes": 0.9,
    "correlations": 0.85,
    "residuals_per_axis": 0.65,
}


def _gap(fig, h: float, top: float, bottom: float, n: int, gap: float) -> None:
    """Vertical space of ``gap`` inches between ``n`` stacked axes (hspace is a fraction of their height)."""
    if n > 1:
        fig.subplots_adjust(hspace=gap / max((h - top - bottom - (n - 1) * gap) / n, 0.1))


def _save(fig, path) -> None:
    # zlib level 1: a fifth of the encoding time of the default for 10–20 % larger files
    fig.savefig(path, dpi=110, pil_kwargs={"compress_level": 1})


# ------------------------------------------------------------------------------- agreement of methods

#: methods whose results agree within these tolerances are drawn once (one curve, one bar, one map)
AGREE_MM = 1e-4  # every per-pose residual component (mm): 0.1 µm, below any CMM or tracker
AGREE_DEG = 1e-5  # every per-pose rotation error (deg)
AGREE_SIGMA = 0.01  # every estimate, in standard errors of the first method; standard errors within 1 %
AGREE_RHO = 0.01  # every correlation
AGREEMENT = (
    "per-pose residuals within 0.1 µm and rotation errors within 1e-5°, estimates within 0.01 σ, "
    "standard errors within 1 %, correlations within 0.01"
)


def _key_label(key: tuple[str, str]) -> str:
    return f"{key[0]}:{key[1]}" if key[1] else key[0]


def _rows(df: pd.DataFrame, key: tuple[str, str]) -> pd.DataFrame:
    if not len(df):
        return df
    return (
        df[(df["method"] == key[0]) & (df["variant"].fillna("") == key[1])]
        if "variant" in df
        else df[df["method"] == key[0]]
    )


def _close(a, b, atol) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    ok = ~np.isnan(a)
    return bool(np.all(np.abs(a[ok] - b[ok]) <= (atol[ok] if np.ndim(atol) else atol)))


def _params_agree(pa: pd.DataFrame, pb: pd.DataFrame) -> bool:
    if list(pa["name"]) != list(pb["name"]) or list(pa["status"]) != list(pb["status"]):
        return False
    se = pa["std_error"].to_numpy(float)
    est = pa["estimate"].to_numpy(float)
    tol = np.where(np.isfinite(se) & (se > 0), AGREE_SIGMA * se, 1e-9 * (1 + np.abs(est)))
    return _close(est, pb["estimate"], tol) and _close(se, pb["std_error"], 0.01 * np.abs(np.nan_to_num(se)))


def _agree(a, b, tables: dict, by_label: dict) -> bool:
    """Whether runs ``a`` and ``b`` ((method, variant)) agree within the AGREE_* tolerances."""
    ra, rb = (by_label.get(_key_label(k)) for k in (a, b))
    if (ra is not None and not ra.success) or (rb is not None and not rb.success):
        return False  # a failed run is always drawn on its own
    res = tables["residuals"]
    da, db = _rows(res, a), _rows(res, b)
    if len(da) != len(db) or not _close(da[_DCOLS], db[_DCOLS], AGREE_MM):
        return False
    if "rot_error_deg" in res and not _close(da["rot_error_deg"], db["rot_error_deg"], AGREE_DEG):
        return False
    par = tables.get("parameters", pd.DataFrame())
    if "estimate" in par and not _params_agree(_rows(par, a), _rows(par, b)):
        return False
    ca, cb = (
        _correlation_data(r)["C"] if r is not None and r.uncertainty is not None and r.uncertainty.free.any() else None
        for r in (ra, rb)
    )
    return (ca is None) == (cb is None) and (ca is None or _close(ca, cb, AGREE_RHO))


def agreement_groups(results: list[CalibrationResult], tables: dict) -> Sequence[list[tuple[str, str]]]:
    """The runs ((method, variant), in order) grouped by agreement: each group is drawn once.

    A run joins the first group whose first run it agrees with within
    :data:`AGREEMENT`; a failed run is a group of its own.
    """
    res = tables.get("residuals", pd.DataFrame())
    keys = (
        list(dict.fromkeys(res[["method", "variant"]].fillna("").itertuples(index=False, name=None)))
        if len(res)
        else []
    )
    by_label = {r.label: r for r in results}
    groups: list[_Group] = []
    for k in keys:
        for g in groups:
            if _agree(g[0], k, tables, by_label):
                g.append(k)
                break
        else:
            groups.append(_Group([k]))
            r = by_label.get(_key_label(k))
            groups[-1].failed = r is not None and not r.success
    return groups


class _Group(list[tuple[str, str]]):
    """Runs ((method, variant)) that agree; ``failed`` marks a run that did not converge (drawn alone)."""

    failed = False


def _group_label(group) -> str:
    return " = ".join(_key_label(k) for k in group) + (" (not converged)" if getattr(group, "failed", False) else "")


def _agreement_note(groups) -> str:
    """One sentence for the figures: which methods agree (and are drawn once), or ''."""
    many = [g for g in groups if len(g) > 1]
    if not many:
        return ""
    who = "; ".join(_group_label(g) for g in many)
    n = sum(len(g) for g in many)
    what = (
        ("both methods agree" if n == 2 else f"all {n} methods agree")
        if len(many) == 1 and len(groups) == 1
        else f"these methods agree: {who}"
    )
    return f"{what} ({AGREEMENT}): the figures draw them once, labelled together"


# ----------------------------------------------------------------------------------- per-pose errors

#: at most this many pose labels on an x-axis (every k-th above)
MAX_TICKS = 30


def _runs(residuals: pd.DataFrame, start: pd.DataFrame, groups=None) -> list[tuple[str, pd.DataFrame]]:
    """(label, rows) for the start model and each group of agreeing methods (its first run), in order."""
    out = [("before (start model)", start)] if len(start) else []
    if len(residuals):
        if groups is None:
            groups = [
                [k]
                for k in dict.fromkeys(residuals[["method", "variant"]].fillna("").itertuples(index=False, name=None))
            ]
        for g in groups:
            out.append((f"after: {_group_label(g)}", _rows(residuals, g[0])))
    return out


def _position_error_data(
    residuals: pd.DataFrame, start: pd.DataFrame, groups=None, col: str = "error_mm", note: str = ""
) -> dict:
    """Per set, per run: ``col`` per pose with the pose labels, or above MAX_POSES_PLOTTED its 1001 quantiles."""
    sets = [
        s
        for s in ("calibration", "validation")
        if (residuals["set"] == s).any() or (len(start) and (start["set"] == s).any())
    ]
    out = []
    for s in sets:
        curves = []
        for label, df in _runs(residuals, start, groups):
            d = df[df["set"] == s] if col in df else df.iloc[:0]
            e = d[col].to_numpy(float) if len(d) else np.array([])
            if not e.size or not np.isfinite(e).any():
                continue
            if e.size > MAX_POSES_PLOTTED:  # aggregate: sorted errors at 1000 quantiles
                qs = np.linspace(0, 100, 1001)
                curves.append({"label": label, "n": e.size, "x": qs, "y": np.nanpercentile(e, qs)})
            else:
                curves.append({"label": label, "n": e.size, "y": e, "poses": [str(p) for p in d["pose"]]})
        if curves:
            out.append((s, curves))
    return {"sets": out, "col": col, "note": note}


_PER_POSE = {
    "error_mm": ("position error per pose", "‖measured − predicted‖ (mm)"),
    "rot_error_deg": ("rotation error per pose", "angle of R_predᵀR_meas (deg)"),
}


def _pose_ticks(ax, labels: list[str]) -> None:
    """Every pose's label up to MAX_TICKS poses, else every k-th (the labels, never a 0-based index)."""
    n = len(labels)
    step = max(1, -(-n // MAX_TICKS))
    idx = np.arange(0, n, step)
    shown = [_short(labels[i]) for i in idx]
    ax.set_xticks(idx, shown, fontsize=7, rotation=90 if max(map(len, shown), default=0) > 3 else 0)
    if 1 < step and n <= 10 * MAX_TICKS:  # a minor tick per pose while they stay apart (10⁴ ticks took 13 s)
        ax.set_xticks(np.arange(n), minor=True)


#: longest pose label shown on an axis (longer ones keep their end, where labels of a series differ)
MAX_LABEL = 16


def _short(label: str) -> str:
    return label if len(label) <= MAX_LABEL else "…" + label[-(MAX_LABEL - 1) :]


def _draw_position_error(path, data: dict) -> None:
    sets = data["sets"]
    title, ylabel = _PER_POSE[data.get("col", "error_mm")]
    note = data.get("note", "")
    longest = max([len(c["label"]) for _, cs in sets for c in cs] + [10])
    legend_w = min(0.75 + 8 * _CHAR_IN * longest, 3.2)  # long labels wrap at the legend's width
    tick = max([len(_short(p)) for _, cs in sets for c in cs for p in (c.get("poses") or [])] + [0])
    extra = 7 * _CHAR_IN * tick if tick > 3 else 0.0  # room for vertical pose labels
    w, top, bottom = 11, 0.35 + (0.3 if note else 0), 0.7 + extra
    h = 0.6 + 3.4 * len(sets) + (0.25 if note else 0) + extra * len(sets)
    fig = _figure(w, h, left=0.85, right=legend_w, bottom=bottom, top=top)
    _gap(fig, h, top, bottom, len(sets), 1.1 + extra)
    axes = fig.subplots(len(sets), 1, squeeze=False)[:, 0]
    for ax, (s, curves) in zip(axes, sets):
        for c in curves:
            if "x" in c:
                ax.plot(c["x"], c["y"], label=_wrap(c["label"], legend_w))
                ax.set_xlabel(f"pose percentile (%) of {c['n']} poses, sorted by error")
            else:
                small = c["n"] > 100
                ax.plot(
                    np.arange(c["n"]),
                    c["y"],
                    marker="o",
                    ms=2 if small else 3,
                    lw=0.6 if small else 0.8,
                    label=_wrap(c["label"], legend_w),
                )
                ax.set_xlabel("pose label (file order)")
                _pose_ticks(ax, c["poses"])
        _log_y(ax)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}, {s} set", y=1.0)  # y given: no search for room above the axes (see _figure)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if note:
        fig.suptitle(_wrap(note, w - 1, 8), fontsize=8, y=1 - 0.08 / h)
    _save(fig, path)


def _wrap(text: str, width_in: float, points: float = 8) -> str:
    """``text`` wrapped to ``width_in`` inches of DejaVu Sans at ``points``."""
    import textwrap

    return "\n".join(textwrap.wrap(text, max(int(width_in / (points * _CHAR_IN)), 10))) if text else text


def _subsample(df: pd.DataFrame) -> pd.DataFrame:
    if len(df) <= MAX_POSES_PLOTTED:
        return df
    return df.iloc[np.sort(np.random.default_rng(0).choice(len(df), MAX_POSES_PLOTTED, replace=False))]


def _residuals_per_axis_data(residuals: pd.DataFrame, groups=None) -> dict:
    runs = _runs(residuals, pd.DataFrame(), groups)
    hists = []
    for label, df in runs:
        d = _subsample(df[df["set"] == "calibration"])
        hists.append(
            {
                "label": label.removeprefix("after: "),
                "bins": min(40, max(5, len(d) // 3)),
                **{c: d[c].to_numpy() for c in _DCOLS},
            }
        )
    first = residuals if groups is None else _rows(residuals, groups[0][0])
    n = int((first["set"] == "calibration").sum()) // (max(len(runs), 1) if groups is None else 1)
    return {"hists": hists, "n": n}


def _draw_residuals_per_axis(path, data: dict) -> None:
    w, left, right = 10, 0.8, 0.15
    fig = _figure(w, 3.4, left=left, right=right, bottom=0.55, top=0.5)
    k = len(_DCOLS)
    fig.subplots_adjust(wspace=0.35 / ((w - left - right - 0.7) / k))  # room for the edge tick labels
    axes = fig.subplots(1, k, sharey=True)
    for ax, c in zip(axes, _DCOLS):
        for hst in data["hists"]:
            ax.hist(hst[c], bins=hst["bins"], histtype="step", lw=1.2, label=_wrap(hst["label"], 2.6))
        ax.set_xlabel(f"{c[:2]} = measured − predicted (mm)")
        ax.axvline(0, color="0.5", lw=0.6)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("poses (calibration set)")
    n = data["n"]
    axes[0].legend(
        fontsize=7,
        title="method" + (f" ({MAX_POSES_PLOTTED} of {n} poses)" if n > MAX_POSES_PLOTTED else ""),
        title_fontsize=8,
    )
    fig.suptitle("calibration residuals per axis")
    _save(fig, path)


def _parameter_changes_data(params: pd.DataFrame, groups=None) -> dict:
    kinds = [(k, u) for k, u in (("rotation", "deg"), ("translation", "mm")) if (params["kind"] == k).any()]
    names = {k: params[params["kind"] == k]["name"].drop_duplicates().tolist() for k, _ in kinds}
    if groups is None:
        groups = [
            [k] for k in dict.fromkeys(params[["method", "variant"]].fillna("").itertuples(index=False, name=None))
        ]
    out = []
    for g in groups:
        df = _rows(params, g[0])
        if not len(df):
            continue
        bars = {}
        for kind, _ in kinds:
            d = df[df["kind"] == kind].set_index("name").reindex(names[kind])
            err = 2 * d["std_error"].to_numpy(float)
            bars[kind] = (d["change"].to_numpy(float), err)  # NaN: no standard error (a failed fit)
        out.append({"label": _group_label(g), "bars": bars})
    return {"kinds": kinds, "names": names, "groups": out}


def _axis_limit(changes: np.ndarray, errs: np.ndarray) -> float:
    """Half-width of a change panel: set by the changes and the ±2σ bars within twice the largest change.

    A bar reaching further is clipped at the edge and labelled with its value, so one poorly
    determined parameter (the wrist's ±18°) does not squash every other one.
    """
    # a fit that went astray can leave inf/NaN or 1e300 errors: they are clipped, never set the panel
    c = np.abs(np.nan_to_num(changes, nan=0.0, posinf=0.0, neginf=0.0))
    e = np.abs(np.nan_to_num(errs, nan=0.0, posinf=0.0, neginf=0.0))
    top = c.max(initial=0.0)
    reach = c + e
    inside = reach[reach <= 2 * top] if top > 0 else reach
    lim = max(top, inside.max(initial=0.0))
    return 1.12 * lim if 0 < lim < 1e300 else 1.0


def _draw_change_panel(ax, names: list[str], groups: list[dict], kind: str, unit: str) -> None:
    y0 = np.arange(len(names))
    hb = 0.8 / max(len(groups), 1)
    lim = _axis_limit(
        np.concatenate([g["bars"][kind][0] for g in groups]),
        np.nan_to_num(np.concatenate([g["bars"][kind][1] for g in groups])),
    )
    for g, grp in enumerate(groups):
        change, err = np.nan_to_num(grp["bars"][kind][0]), np.asarray(grp["bars"][kind][1], float)
        known = np.isfinite(err)
        err = np.where(known, err, 0.0)
        y = y0 + (g - (len(groups) - 1) / 2) * hb
        color = f"C{g}"
        significant = known & (np.abs(change) > err)  # the ±2σ interval excludes zero
        bars = ax.barh(
            y,
            change,
            height=hb,
            color=[color if s else "none" for s in significant],
            edgecolor=color,
            lw=0.8,
            label=_wrap(grp["label"], 3.0, 7),
        )
        for b, k in zip(bars, known):
            if not k:
                b.set_hatch("////")  # no standard error: significance unknown
        lo, hi = np.maximum(change - err, -lim), np.minimum(change + err, lim)
        ax.hlines(y, lo, hi, color="0.2", lw=0.8)
        # the whiskers' ends: one line of markers per kind of end, not one per end (a Line2D each costs)
        ends: dict[str, tuple[list, list]] = {"<": ([], []), ">": ([], []), "|": ([], [])}
        for yi, a, b, ci, ei in zip(y, lo, hi, change, err):
            for x, clipped, side in ((a, ci - ei < -lim, -1), (b, ci + ei > lim, 1)):
                m = (">" if side > 0 else "<") if clipped else "|" if ei > 0 else ""
                if m:
                    ends[m][0].append(x)
                    ends[m][1].append(yi)
        for m, (xs, ys) in ends.items():
            if xs:
                ax.plot(xs, ys, ls="none", marker=m, ms=4 if m == "|" else 6, color="0.2", clip_on=m == "|")
        for yi, ci, ei in zip(y, change, err):
            if ci + ei > lim or ci - ei < -lim:  # the value of a clipped bar, once, inside the right edge
                ax.annotate(
                    f"±2σ = {ei:.3g} {unit}",
                    (lim, yi),
                    xytext=(-6, 1.5),
                    textcoords="offset points",
                    ha="right",
                    va="bottom",
                    fontsize=6.5,
                    color="0.2",
                )
    ax.set_xlim(-lim, lim)
    ax.set_yticks(y0, names, fontsize=7)
    ax.set_ylim(len(names) - 0.5, -0.5)
    ax.axvline(0, color="0.3", lw=0.6)
    ax.set_xlabel(f"{kind} change = estimate − nominal ({unit}); whiskers ±2σ, ▸ clipped at the edge")
    ax.grid(axis="x", alpha=0.3)


def _draw_parameter_changes(path, data: dict) -> None:
    kinds, names, groups = data["kinds"], data["names"], data["groups"]
    longest = max([len(n) for v in names.values() for n in v] + [4])
    w, left = 9, 0.25 + 7 * _CHAR_IN * longest
    note = _wrap(data.get("note", ""), w - left - 0.6, 7)
    top = 0.4 + (0.14 * (note.count("\n") + 1) if note else 0)
    ncol = min(len(groups), 3)
    bottom = 0.55 + 0.3 + 0.17 * -(-len(groups) // max(ncol, 1))  # the legend goes below the last panel
    h = 0.65 + top + bottom + 0.22 * sum(len(v) for v in names.values())
    fig = _figure(w, h, left=left, right=0.2, bottom=bottom, top=top)
    _gap(fig, h, top, bottom, len(kinds), 0.6)
    axes = fig.subplots(
        len(kinds), 1, squeeze=False, gridspec_kw={"height_ratios": [max(len(names[k]), 1) for k, _ in kinds]}
    )[:, 0]
    for ax, (kind, unit) in zip(axes, kinds):
        _draw_change_panel(ax, names[kind], groups, kind, unit)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="lower center",
        ncol=max(ncol, 1),
        fontsize=7,
        bbox_to_anchor=(0.5, 0.08 / h),
        title="filled: |change| > 2σ (significant); hollow: within 2σ of zero; hatched: no σ",
        title_fontsize=7,
    )
    axes[0].set_title(
        "parameter changes from nominal", fontsize=10, pad=6 + (10 * (note.count("\n") + 1) if note else 0), y=1.0
    )
    if note:
        axes[0].annotate(
            note,
            (0.5, 1.0),
            xycoords="axes fraction",
            xytext=(0, 4),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize=7,
        )
    _save(fig, path)


def _correlation_data(res: CalibrationResult, title: str | None = None) -> dict:
    u = res.uncertainty
    idx = np.flatnonzero(u.free)
    return {
        "C": np.asarray(u.correlation)[np.ix_(idx, idx)],
        "labels": [u.names[i] for i in idx],
        "title": title or f"parameter correlations, {res.label}",
    }


def _draw_correlation_map(path, data: dict) -> None:
    C, labels = data["C"], data["labels"]
    n = len(labels)
    margin = 0.3 + 6 * _CHAR_IN * max([len(s) for s in labels] + [4])
    side = 1.0 + 0.18 * n  # the square map; the colorbar takes a fifth of the width it is given
    w = margin + side / 0.8 + 0.95
    title = _wrap(data["title"], w - 0.4, 9)
    h = margin + side + 0.2 + 0.16 * (title.count("\n") + 1)
    fig = _figure(w, h, left=margin, right=0.95, bottom=margin, top=0.2 + 0.16 * (title.count("\n") + 1))
    ax = fig.subplots()
    im = ax.imshow(C, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), labels, rotation=90, fontsize=6)
    ax.set_yticks(range(n), labels, fontsize=6)
    fig.colorbar(im, ax=ax, label="correlation ρ (dimensionless)", shrink=0.8)
    ax.set_title(title, fontsize=9, y=1.0)
    _save(fig, path)


def _joints_data(tables: dict, groups) -> dict | None:
    """Residuals against each joint's value (calibration and validation sets) of the first converged group."""
    joints = tables.get("_joints")
    res = tables["residuals"]
    if not joints or not groups or not len(res):
        return None
    g = groups[0]
    d = _rows(res, g[0])
    sets = []
    for s in ("calibration", "validation"):
        q = joints["sets"].get(s)
        rows = d[d["set"] == s]
        if q is None or not len(rows) or len(rows) != len(q):
            continue
        pick = np.arange(len(q))
        if len(q) > MAX_POSES_PLOTTED:
            pick = np.sort(np.random.default_rng(0).choice(len(q), MAX_POSES_PLOTTED, replace=False))
        sets.append({"set": s, "n": len(q), "q": np.asarray(q, float)[pick], "d": rows[_DCOLS].to_numpy(float)[pick]})
    if not sets:
        return None
    return {"labels": joints["labels"], "sets": sets, "run": _group_label(g)}


def _draw_residuals_vs_joints(path, data: dict) -> None:
    labels, sets = data["labels"], data["sets"]
    n = len(labels)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    w, h, top, bottom = 11, 0.9 + 2.4 * nrow, 0.85, 0.5
    fig = _figure(w, h, left=0.8, right=0.2, bottom=bottom, top=top)
    _gap(fig, h, top, bottom, nrow, 0.6)
    fig.subplots_adjust(wspace=0.25)
    axes = fig.subplots(nrow, ncol, squeeze=False, sharey=True)
    for j, ax in enumerate(axes.flat):
        if j >= n:
            ax.set_visible(False)
            continue
        for st in sets:
            cal = st["set"] == "calibration"
            for c, axis in enumerate(_AXES):
                ax.plot(
                    st["q"][:, j],
                    st["d"][:, c],
                    ls="none",
                    marker="o" if cal else "^",
                    ms=3,
                    color=f"C{c}",
                    mfc=f"C{c}" if cal else "none",
                    alpha=0.8,
                    label=f"d{axis}, {st['set']}"
                    + (f" ({len(st['q'])} of {st['n']})" if len(st["q"]) < st["n"] else ""),
                )
        ax.axhline(0, color="0.5", lw=0.6)
        ax.set_xlabel(labels[j], fontsize=8)
        ax.grid(alpha=0.3)
        if j % ncol == 0:
            ax.set_ylabel("measured − predicted (mm)")
    handles, names = axes.flat[0].get_legend_handles_labels()
    k = len(_AXES)
    fig.legend(
        handles,
        names,
        loc="upper right",
        ncol=len(sets) * k if len(sets) * k <= 6 else k,
        fontsize=7,
        bbox_to_anchor=(1 - 0.2 / w, 1 - 0.42 / h),
    )
    fig.suptitle(
        _wrap(
            f"residuals against each joint's value after {data['run']}: a trend or a periodic "
            "pattern is an error the geometric model lacks (compliance, gear or encoder errors)",
            w - 1.0,
            9,
        ),
        fontsize=9,
        x=0.8 / w,
        ha="left",
        y=1 - 0.06 / h,
        va="top",
    )
    _save(fig, path)


_DRAW = {
    "position_error": _draw_position_error,
    "residuals_per_axis": _draw_residuals_per_axis,
    "parameter_changes": _draw_parameter_changes,
    "correlations": _draw_correlation_map,
    "residuals_vs_joints": _draw_residuals_vs_joints,
}


def figure_jobs(results: list[CalibrationResult], tables: dict) -> list[tuple[str, str, dict]]:
    """``(file name, kind, data)`` of each figure of the report, in order.

    ``data`` is what :func:`draw` plots: small (per-pose data subsampled or
    aggregated above :data:`MAX_POSES_PLOTTED` poses) and picklable, so a
    background process (:mod:`casadical.figure_worker`) can draw it. Methods
    that agree (:func:`agreement_groups`) are drawn once, labelled together.
    """
    groups = agreement_groups(results, tables)
    note = _agreement_note(groups)
    res, start = tables["residuals"], tables.get("_start", pd.DataFrame())
    jobs = []
    if len(start):
        jobs.append(("position_error.png", "position_error", _position_error_data(res, start, groups, note=note)))
    if len(res) and "rot_error_deg" in res and np.isfinite(res["rot_error_deg"].to_numpy(float)).any():
        jobs.append(
            ("rotation_error.png", "position_error", _position_error_data(res, start, groups, "rot_error_deg", note))
        )
    if len(res):
        jobs.append(("residuals_per_axis.png", "residuals_per_axis", _residuals_per_axis_data(res, groups)))
        vj = _joints_data(tables, [g for g in groups if _converged(g, results)] or groups)
        if vj is not None:
            jobs.append(("residuals_vs_joints.png", "residuals_vs_joints", vj))
    ok = tables["parameters"][tables["parameters"]["status"] == "identified"]
    if len(ok):
        jobs.append(
            (
                "parameter_changes.png",
                "parameter_changes",
                {**_parameter_changes_data(ok, groups or None), "note": note},
            )
        )
    by_label = {r.label: r for r in results}
    for g in groups or [[(r.method, r.variant)] for r in results]:
        r = by_label.get(_key_label(g[0]))
        if r is not None and r.success and r.uncertainty is not None and r.uncertainty.free.any():
            title = f"parameter correlations, {_group_label(g)}" + (" (agree within 0.01)" if len(g) > 1 else "")
            jobs.append((f"correlations_{_slug(r.label)}.png", "correlations", _correlation_data(r, title)))
    return jobs


def _converged(group, results) -> bool:
    r = {x.label: x for x in results}.get(_key_label(group[0]))
    return r is None or bool(r.success)


def draw(kind: str, data: dict, path) -> None:
    """Draw one figure of :func:`figure_jobs` to ``path`` (PNG)."""
    _DRAW[kind](path, data)


def write_figures(folder, results: list[CalibrationResult], tables: dict) -> list[str]:
    """Draw the report's figures in this process; returns the file names written.

    ``folder`` is a folder or a callable giving the path to write a file name
    to (e.g. :meth:`casadical.outputs.OutputSet.path` of ``figures/NAME``).
    """
    path = folder if callable(folder) else (lambda n, d=Path(folder): d / n)
    names = []
    for name, kind, data in figure_jobs(results, tables):
        draw(kind, data, path(name))
        names.append(name)
    return names


_CAPTIONS: dict[str, str] = {
    "position_error.png": "Per-pose position error ‖measured − predicted‖ before (start model) and after "
    "calibration, calibration and validation sets.",
    "rotation_error.png": "Per-pose rotation error (angle of R_predᵀR_meas) before and after calibration.",
    "residuals_per_axis.png": "Calibration residuals per axis (measured − predicted).",
    "residuals_vs_joints.png": "Residuals against each joint's value: a trend or periodic pattern is an error "
    "the geometric model lacks (compliance, gear or encoder errors).",
    "parameter_changes.png": "Change of each identified parameter from nominal with ±2σ bars "
    "(first-order standard errors); hollow bars are within 2σ of zero, bars "
    "reaching beyond the panel are clipped and labelled.",
}


def report_markdown(
    model, results: list[CalibrationResult], tables: dict, args, figure_names: Sequence[str] = ()
) -> str:
    """The text of ``report.md``: inputs, notes, summary, fit report per method, a link to every figure."""
    lines = [
        "# casadical calibration report",
        "",
        f"- model: `{model.source}` ({model.n_params} parameters; N_R = {model.n_rot}, N_T = {model.n_trans})",
        f"- calibration data: `{args.data}` ({results[0].n_poses if results else 0} poses)",
    ]
    if getattr(args, "validate", None):
        lines.append(f"- validation data: `{args.validate}`")
    lines += [f"- methods: {', '.join(r.label for r in results)}", f"- sign convention: {SIGN_CONVENTION}", ""]
    notes = tables.get("_notes", [])
    if notes:
        lines += ["## Notes on the data and model", ""] + [f"- {m}" for m in notes] + [""]
    lines += [
        "## Summary",
        "",
        "```",
        format_summary(tables["summary"]),
        "```",
        "",
        "Files: `parameters.csv` (long: one row per method and parameter, file units), `residuals.csv`, "
        "`summary.csv`, `correlations.csv`.",
        "",
        "## Figures",
        "",
    ]
    note = _agreement_note(agreement_groups(results, tables)) if len(results) > 1 else ""
    if note:
        lines += [f"{note[0].upper() + note[1:]}.", ""]
    caps = dict(_CAPTIONS)
    for g in agreement_groups(results, tables) or [[(r.method, r.variant)] for r in results]:
        caps[f"correlations_{_slug(_key_label(g[0]))}.png"] = (
            f"Correlation matrix of the free parameters, {_group_label(g)}."
        )
    figs = [(f, caps.get(f, f)) for f in figure_names]
    for f, cap in figs:
        lines += [f"![{cap}](figures/{f})", "", f"*{cap}*", ""]
    lines += ["## Fit reports", ""]
    for r in results:
        lines += [
            fit_report_markdown(r, heading="###", skip_notes=notes, extra_stats=summary_stats(tables["summary"], r)),
            "",
        ]
    return "\n".join(lines)

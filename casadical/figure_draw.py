"""The report's figures drawn from plain data: numpy arrays, numbers and strings (matplotlib's Agg canvas).

:mod:`casadical.report_figures` turns results and tables into each figure's
data (:func:`casadical.report_figures.figure_jobs`); this module only draws
them. It imports numpy and, when drawing, matplotlib, and never pandas or
CasADi: the figure process (:mod:`casadical.figure_worker`) is forked before
the command imports those, and imports only this (0.14 s of pandas saved in
the process whose imports are on the figures' critical path).
"""

from __future__ import annotations

import numpy as np

__all__ = ["draw", "COST", "MAX_POSES_PLOTTED", "MAX_TICKS"]


#: above this many poses per set, per-pose plots aggregate and histograms subsample
MAX_POSES_PLOTTED = 10_000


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


#: at most this many pose labels on an x-axis (every k-th above)
MAX_TICKS = 30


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


def _draw_residuals_per_axis(path, data: dict) -> None:
    w, left, right = 10, 0.8, 0.15
    fig = _figure(w, 3.4, left=left, right=right, bottom=0.55, top=0.5)
    cols = [f"d{a}_mm" for a in data["axes"]]
    k = len(cols)
    fig.subplots_adjust(wspace=0.35 / ((w - left - right - 0.7) / k))  # room for the edge tick labels
    axes = fig.subplots(1, k, sharey=True)
    for ax, c in zip(axes, cols):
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
            for c, axis in enumerate(data["axes"]):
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
    k = len(data["axes"])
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


def draw(kind: str, data: dict, path) -> None:
    """Draw one figure of :func:`figure_jobs` to ``path`` (PNG)."""
    _DRAW[kind](path, data)

"""``report.md`` of ``casadical calibrate`` and its figures, drawn headless (matplotlib's Agg canvas).

Figures: per-pose position error before/after calibration (calibration and
validation sets), residuals per axis, parameter changes with ±2σ bars, and
a correlation heat map per method. Above :data:`MAX_POSES_PLOTTED` poses
per-pose plots become sorted-error (quantile) curves and histograms use a
fixed subsample, so drawing stays fast for 10⁶ poses.
"""

from __future__ import annotations

import re
from pathlib import Path
import numpy as np
import pandas as pd

from .report import SIGN_CONVENTION, fit_report_markdown, format_summary, summary_stats
from .result import CalibrationResult

__all__ = ["write_figures", "figure_jobs", "draw", "report_markdown", "MAX_POSES_PLOTTED", "FIGURES"]

#: above this many poses per set, per-pose plots aggregate and histograms subsample
MAX_POSES_PLOTTED = 10_000
#: figure file names (per-method ones get ``_<method label>``)
FIGURES = ("position_error.png", "residuals_per_axis.png", "parameter_changes.png", "correlations_<method>.png")


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "_", label).strip("_")


#: approximate width of one character of DejaVu Sans, in inches per point of font size (fixed margins)
_CHAR_IN = 0.6 / 72


def _figure(w: float, h: float, left: float, right: float, bottom: float, top: float):
    """A headless figure with fixed margins in inches (matplotlib's constrained layout cost ~0.35 s per report)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h)
    return fig


def _gap(fig, h: float, top: float, bottom: float, n: int, gap: float) -> None:
    """Vertical space of ``gap`` inches between ``n`` stacked axes (hspace is a fraction of their height)."""
    if n > 1:
        fig.subplots_adjust(hspace=gap / max((h - top - bottom - (n - 1) * gap) / n, 0.1))


def _save(fig, path) -> None:
    # zlib level 1: a fifth of the encoding time of the default for 10–20 % larger files
    fig.savefig(path, dpi=110, pil_kwargs={"compress_level": 1})


def _runs(residuals: pd.DataFrame, start: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """(label, rows) for the start model and each method, in order."""
    out = [("before (start model)", start)] if len(start) else []
    if len(residuals):
        keys = residuals[["method", "variant"]].drop_duplicates().itertuples(index=False)
        for m, v in keys:
            out.append((f"after: {m}:{v}" if v else f"after: {m}",
                        residuals[(residuals.method == m) & (residuals.variant == v)]))
    return out


def _position_error_data(residuals: pd.DataFrame, start: pd.DataFrame) -> dict:
    """Per set, per run: the errors per pose, or above MAX_POSES_PLOTTED their 1001 quantiles."""
    sets = [s for s in ("calibration", "validation") if len(start) and (start["set"] == s).any()]
    out = []
    for s in sets:
        curves = []
        for label, df in _runs(residuals, start):
            d = df[df["set"] == s]
            e = d["error_mm"].to_numpy()
            if e.size > MAX_POSES_PLOTTED:  # aggregate: sorted errors at 1000 quantiles
                qs = np.linspace(0, 100, 1001)
                curves.append({"label": label, "n": e.size, "x": qs, "y": np.percentile(e, qs)})
            else:
                curves.append({"label": label, "n": e.size, "y": e,
                               "poses": [str(p) for p in d["pose"]] if e.size <= 40 else None})
        out.append((s, curves))
    return {"sets": out}


def _draw_position_error(path, data: dict) -> None:
    sets = data["sets"]
    longest = max([len(c["label"]) for _, cs in sets for c in cs] + [10])
    w, h, top, bottom = 11, 0.6 + 3.4 * len(sets), 0.35, 0.55
    fig = _figure(w, h, left=0.85, right=0.75 + 8 * _CHAR_IN * longest, bottom=bottom, top=top)
    _gap(fig, h, top, bottom, len(sets), 0.95)
    axes = fig.subplots(len(sets), 1, squeeze=False)[:, 0]
    for ax, (s, curves) in zip(axes, sets):
        for c in curves:
            if "x" in c:
                ax.plot(c["x"], c["y"], label=c["label"])
                ax.set_xlabel(f"pose percentile (%) of {c['n']} poses, sorted by error")
            else:
                ax.plot(np.arange(c["n"]), c["y"], marker="o", ms=3, lw=0.8, label=c["label"])
                ax.set_xlabel("pose (file order)")
                if c["poses"] is not None:
                    ax.set_xticks(np.arange(c["n"]), c["poses"], fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("‖measured − predicted‖ (mm)")
        ax.set_title(f"position error per pose, {s} set")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _save(fig, path)


def _subsample(df: pd.DataFrame) -> pd.DataFrame:
    if len(df) <= MAX_POSES_PLOTTED:
        return df
    return df.iloc[np.sort(np.random.default_rng(0).choice(len(df), MAX_POSES_PLOTTED, replace=False))]


def _residuals_per_axis_data(residuals: pd.DataFrame) -> dict:
    runs = _runs(residuals, pd.DataFrame())
    hists = []
    for label, df in runs:
        d = _subsample(df[df["set"] == "calibration"])
        hists.append({"label": label.removeprefix("after: "), "bins": min(40, max(5, len(d) // 3)),
                      **{c: d[c].to_numpy() for c in ("dx_mm", "dy_mm", "dz_mm")}})
    n = len(residuals[residuals["set"] == "calibration"]) // max(len(runs), 1)
    return {"hists": hists, "n": n}


def _draw_residuals_per_axis(path, data: dict) -> None:
    w, left, right = 10, 0.8, 0.15
    fig = _figure(w, 3.4, left=left, right=right, bottom=0.55, top=0.5)
    fig.subplots_adjust(wspace=0.35 / ((w - left - right - 0.7) / 3))  # room for the edge tick labels
    axes = fig.subplots(1, 3, sharey=True)
    for ax, c in zip(axes, ("dx_mm", "dy_mm", "dz_mm")):
        for hst in data["hists"]:
            ax.hist(hst[c], bins=hst["bins"], histtype="step", lw=1.2, label=hst["label"])
        ax.set_xlabel(f"{c[:2]} = measured − predicted (mm)")
        ax.axvline(0, color="0.5", lw=0.6)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("poses (calibration set)")
    n = data["n"]
    axes[0].legend(fontsize=8, title="method" + (f" ({MAX_POSES_PLOTTED} of {n} poses)"
                                                   if n > MAX_POSES_PLOTTED else ""), title_fontsize=8)
    fig.suptitle("calibration residuals per axis")
    _save(fig, path)


def _parameter_changes_data(params: pd.DataFrame) -> dict:
    kinds = [(k, u) for k, u in (("rotation", "deg"), ("translation", "mm")) if (params["kind"] == k).any()]
    names = {k: params[params["kind"] == k]["name"].drop_duplicates().tolist() for k, _ in kinds}
    groups = []
    for (m, v), df in params.groupby(["method", "variant"], sort=False):
        bars = {}
        for kind, _ in kinds:
            d = df[df["kind"] == kind].set_index("name").loc[names[kind]]
            err = 2 * d["std_error"].to_numpy(float)
            bars[kind] = (d["change"].to_numpy(float), np.where(np.isfinite(err), err, 0))
        groups.append({"label": f"{m}:{v}" if v else m, "bars": bars})
    return {"kinds": kinds, "names": names, "groups": groups}


def _draw_parameter_changes(path, data: dict) -> None:
    kinds, names, groups = data["kinds"], data["names"], data["groups"]
    longest = max([len(n) for v in names.values() for n in v] + [4])
    w, h, top, bottom = 9, 1.2 + 0.22 * sum(len(v) for v in names.values()), 0.35, 0.55
    fig = _figure(w, h, left=0.25 + 7 * _CHAR_IN * longest, right=0.2, bottom=bottom, top=top)
    _gap(fig, h, top, bottom, len(kinds), 0.6)
    axes = fig.subplots(len(kinds), 1, squeeze=False,
                        gridspec_kw={"height_ratios": [max(len(names[k]), 1) for k, _ in kinds]})[:, 0]
    hb = 0.8 / max(len(groups), 1)
    for ax, (kind, unit) in zip(axes, kinds):
        y0 = np.arange(len(names[kind]))
        for g, grp in enumerate(groups):
            change, err = grp["bars"][kind]
            ax.barh(y0 + (g - (len(groups) - 1) / 2) * hb, change, height=hb, xerr=err, capsize=2,
                    label=grp["label"], error_kw={"lw": 0.8})
        ax.set_yticks(y0, names[kind], fontsize=7)
        ax.invert_yaxis()
        ax.axvline(0, color="0.3", lw=0.6)
        ax.set_xlabel(f"change = estimate − nominal ({unit}), bars ±2σ")
        ax.grid(axis="x", alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    axes[0].set_title("parameter changes from nominal")
    _save(fig, path)


def _correlation_data(res: CalibrationResult) -> dict:
    u = res.uncertainty
    idx = np.flatnonzero(u.free)
    return {"C": np.asarray(u.correlation)[np.ix_(idx, idx)], "labels": [u.names[i] for i in idx],
            "title": f"parameter correlations, {res.label}"}


def _draw_correlation_map(path, data: dict) -> None:
    C, labels = data["C"], data["labels"]
    n = len(labels)
    margin = 0.3 + 6 * _CHAR_IN * max([len(s) for s in labels] + [4])
    side = 1.0 + 0.18 * n  # the square map; the colorbar takes a fifth of the width it is given
    w, h = margin + side / 0.8 + 0.95, margin + side + 0.35
    fig = _figure(w, h, left=margin, right=0.95, bottom=margin, top=0.35)
    ax = fig.subplots()
    im = ax.imshow(C, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), labels, rotation=90, fontsize=6)
    ax.set_yticks(range(n), labels, fontsize=6)
    fig.colorbar(im, ax=ax, label="correlation ρ (dimensionless)", shrink=0.8)
    ax.set_title(data["title"], fontsize=9)
    _save(fig, path)


_DRAW = {"position_error": _draw_position_error, "residuals_per_axis": _draw_residuals_per_axis,
         "parameter_changes": _draw_parameter_changes, "correlations": _draw_correlation_map}


def figure_jobs(results: list[CalibrationResult], tables: dict) -> list[tuple[str, str, dict]]:
    """``(file name, kind, data)`` of each figure of the report, in order.

    ``data`` is what :func:`draw` plots: small (per-pose data subsampled or
    aggregated above :data:`MAX_POSES_PLOTTED` poses) and picklable, so a
    background process (:mod:`casadical.figure_worker`) can draw it.
    """
    jobs = []
    if len(tables.get("_start", [])):
        jobs.append(("position_error.png", "position_error",
                     _position_error_data(tables["residuals"], tables["_start"])))
    if len(tables["residuals"]):
        jobs.append(("residuals_per_axis.png", "residuals_per_axis", _residuals_per_axis_data(tables["residuals"])))
    ok = tables["parameters"][tables["parameters"]["status"] == "identified"]
    if len(ok):
        jobs.append(("parameter_changes.png", "parameter_changes", _parameter_changes_data(ok)))
    for res in results:
        if res.success and res.uncertainty is not None and res.uncertainty.free.any():
            jobs.append((f"correlations_{_slug(res.label)}.png", "correlations", _correlation_data(res)))
    return jobs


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
    "residuals_per_axis.png": "Calibration residuals per axis (measured − predicted).",
    "parameter_changes.png": "Change of each identified parameter from nominal with ±2σ bars "
                             "(first-order standard errors).",
}


def report_markdown(model, results: list[CalibrationResult], tables: dict, args,
                    figure_names: list[str] = ()) -> str:
    """The text of ``report.md``: inputs, notes, summary, fit report per method, a link to every figure."""
    lines = ["# casadical calibration report", "",
             f"- model: `{model.source}` ({model.n_params} parameters; N_R = {model.n_rot}, N_T = {model.n_trans})",
             f"- calibration data: `{args.data}` ({results[0].n_poses if results else 0} poses)"]
    if getattr(args, "validate", None):
        lines.append(f"- validation data: `{args.validate}`")
    lines += [f"- methods: {', '.join(r.label for r in results)}", f"- sign convention: {SIGN_CONVENTION}", ""]
    notes = tables.get("_notes", [])
    if notes:
        lines += ["## Notes on the data and model", ""] + [f"- {m}" for m in notes] + [""]
    lines += ["## Summary", "", "```", format_summary(tables["summary"]), "```", "",
              "Files: `parameters.csv` (long: one row per method and parameter, file units), `residuals.csv`, "
              "`summary.csv`, `correlations.csv`.", "", "## Figures", ""]
    caps = dict(_CAPTIONS)
    caps.update({f"correlations_{_slug(r.label)}.png": f"Correlation matrix of the free parameters, {r.label}."
                 for r in results})
    figs = [(f, caps.get(f, f)) for f in figure_names]
    for f, cap in figs:
        lines += [f"![{cap}](figures/{f})", "", f"*{cap}*", ""]
    lines += ["## Fit reports", ""]
    for r in results:
        lines += [fit_report_markdown(r, heading="###", skip_notes=notes,
                                      extra_stats=summary_stats(tables["summary"], r)), ""]
    return "\n".join(lines)

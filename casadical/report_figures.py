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

__all__ = ["write_figures", "report_markdown", "MAX_POSES_PLOTTED", "FIGURES"]

#: above this many poses per set, per-pose plots aggregate and histograms subsample
MAX_POSES_PLOTTED = 10_000
#: figure file names (per-method ones get ``_<method label>``)
FIGURES = ("position_error.png", "residuals_per_axis.png", "parameter_changes.png", "correlations_<method>.png")


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "_", label).strip("_")


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _runs(residuals: pd.DataFrame, start: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """(label, rows) for the start model and each method, in order."""
    out = [("before (start model)", start)] if len(start) else []
    if len(residuals):
        keys = residuals[["method", "variant"]].drop_duplicates().itertuples(index=False)
        for m, v in keys:
            out.append((f"after: {m}:{v}" if v else f"after: {m}",
                        residuals[(residuals.method == m) & (residuals.variant == v)]))
    return out


def _position_error(path: Path, residuals: pd.DataFrame, start: pd.DataFrame) -> None:
    sets = [s for s in ("calibration", "validation") if len(start) and (start["set"] == s).any()]
    fig = _figure(11, 0.6 + 3.4 * len(sets))
    axes = fig.subplots(len(sets), 1, squeeze=False)[:, 0]
    for ax, s in zip(axes, sets):
        for label, df in _runs(residuals, start):
            d = df[df["set"] == s]
            e = d["error_mm"].to_numpy()
            if e.size > MAX_POSES_PLOTTED:  # aggregate: sorted errors at 1000 quantiles
                qs = np.linspace(0, 100, 1001)
                ax.plot(qs, np.percentile(e, qs), label=label)
                ax.set_xlabel(f"pose percentile (%) of {e.size} poses, sorted by error")
            else:
                ax.plot(np.arange(e.size), e, marker="o", ms=3, lw=0.8, label=label)
                ax.set_xlabel("pose (file order)")
                if e.size <= 40:
                    ax.set_xticks(np.arange(e.size), [str(p) for p in d["pose"]], fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("‖measured − predicted‖ (mm)")
        ax.set_title(f"position error per pose, {s} set")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.savefig(path, dpi=110)


def _subsample(df: pd.DataFrame) -> pd.DataFrame:
    if len(df) <= MAX_POSES_PLOTTED:
        return df
    return df.iloc[np.sort(np.random.default_rng(0).choice(len(df), MAX_POSES_PLOTTED, replace=False))]


def _residuals_per_axis(path: Path, residuals: pd.DataFrame) -> None:
    fig = _figure(10, 3.4)
    axes = fig.subplots(1, 3, sharey=True)
    runs = _runs(residuals, pd.DataFrame())
    for ax, c in zip(axes, ("dx_mm", "dy_mm", "dz_mm")):
        for label, df in runs:
            d = _subsample(df[df["set"] == "calibration"])
            ax.hist(d[c].to_numpy(), bins=min(40, max(5, len(d) // 3)), histtype="step", lw=1.2,
                    label=label.removeprefix("after: "))
        ax.set_xlabel(f"{c[:2]} = measured − predicted (mm)")
        ax.axvline(0, color="0.5", lw=0.6)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("poses (calibration set)")
    n = len(residuals[residuals["set"] == "calibration"]) // max(len(runs), 1)
    axes[0].legend(fontsize=8, title="method" + (f" ({MAX_POSES_PLOTTED} of {n} poses)"
                                                   if n > MAX_POSES_PLOTTED else ""), title_fontsize=8)
    fig.suptitle("calibration residuals per axis")
    fig.savefig(path, dpi=110)


def _parameter_changes(path: Path, params: pd.DataFrame) -> None:
    kinds = [(k, u) for k, u in (("rotation", "deg"), ("translation", "mm")) if (params["kind"] == k).any()]
    names = {k: params[params["kind"] == k]["name"].drop_duplicates().tolist() for k, _ in kinds}
    fig = _figure(9, 1.2 + 0.22 * sum(len(v) for v in names.values()))
    axes = fig.subplots(len(kinds), 1, squeeze=False,
                        gridspec_kw={"height_ratios": [max(len(names[k]), 1) for k, _ in kinds]})[:, 0]
    groups = list(params.groupby(["method", "variant"], sort=False))
    h = 0.8 / max(len(groups), 1)
    for ax, (kind, unit) in zip(axes, kinds):
        y0 = np.arange(len(names[kind]))
        for g, ((m, v), df) in enumerate(groups):
            d = df[df["kind"] == kind].set_index("name").loc[names[kind]]
            err = 2 * d["std_error"].to_numpy(float)
            ax.barh(y0 + (g - (len(groups) - 1) / 2) * h, d["change"], height=h,
                    xerr=np.where(np.isfinite(err), err, 0), capsize=2, label=f"{m}:{v}" if v else m,
                    error_kw={"lw": 0.8})
        ax.set_yticks(y0, names[kind], fontsize=7)
        ax.invert_yaxis()
        ax.axvline(0, color="0.3", lw=0.6)
        ax.set_xlabel(f"change = estimate − nominal ({unit}), bars ±2σ")
        ax.grid(axis="x", alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    axes[0].set_title("parameter changes from nominal")
    fig.savefig(path, dpi=110)


def _correlation_map(path: Path, res: CalibrationResult) -> None:
    u = res.uncertainty
    idx = np.flatnonzero(u.free)
    C = u.correlation[np.ix_(idx, idx)]
    n = idx.size
    fig = _figure(2.5 + 0.18 * n, 2 + 0.18 * n)
    ax = fig.subplots()
    im = ax.imshow(C, vmin=-1, vmax=1, cmap="RdBu_r")
    labels = [u.names[i] for i in idx]
    ax.set_xticks(range(n), labels, rotation=90, fontsize=6)
    ax.set_yticks(range(n), labels, fontsize=6)
    fig.colorbar(im, ax=ax, label="correlation ρ (dimensionless)", shrink=0.8)
    ax.set_title(f"parameter correlations, {res.label}", fontsize=9)
    fig.savefig(path, dpi=110)


def write_figures(folder, results: list[CalibrationResult], tables: dict) -> list[str]:
    """Draw the report's figures; returns the file names written.

    ``folder`` is a folder or a callable giving the path to write a file name
    to (e.g. :meth:`casadical.outputs.OutputSet.path` of ``figures/NAME``).
    """
    path = folder if callable(folder) else (lambda n, d=Path(folder): d / n)
    names = []
    if len(tables.get("_start", [])):
        _position_error(path("position_error.png"), tables["residuals"], tables["_start"])
        names.append("position_error.png")
    if len(tables["residuals"]):
        _residuals_per_axis(path("residuals_per_axis.png"), tables["residuals"])
        names.append("residuals_per_axis.png")
    ok = tables["parameters"][tables["parameters"]["status"] == "identified"]
    if len(ok):
        _parameter_changes(path("parameter_changes.png"), ok)
        names.append("parameter_changes.png")
    for res in results:
        if res.success and res.uncertainty is not None and res.uncertainty.free.any():
            f = f"correlations_{_slug(res.label)}.png"
            _correlation_map(path(f), res)
            names.append(f)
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

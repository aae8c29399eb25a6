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

from .figure_draw import _DRAW, COST, MAX_POSES_PLOTTED, MAX_TICKS, draw  # noqa: F401 - this module's names too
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


def _run_keys(df: pd.DataFrame) -> list[tuple[str, str]]:
    """Each (method, variant) of ``df`` in order of appearance (by drop_duplicates: walking 10⁶ rows in
    Python took 56 ms a call)."""
    keys = df[["method", "variant"]].drop_duplicates().astype(object).fillna("")
    return list(keys.itertuples(index=False, name=None))


def agreement_groups(results: list[CalibrationResult], tables: dict) -> Sequence[list[tuple[str, str]]]:
    """The runs ((method, variant), in order) grouped by agreement: each group is drawn once.

    A run joins the first group whose first run it agrees with within
    :data:`AGREEMENT`; a failed run is a group of its own.
    """
    res = tables.get("residuals", pd.DataFrame())
    keys = _run_keys(res) if len(res) else []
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


def _runs(residuals: pd.DataFrame, start: pd.DataFrame, groups=None) -> list[tuple[str, pd.DataFrame]]:
    """(label, rows) for the start model and each group of agreeing methods (its first run), in order."""
    out = [("before (start model)", start)] if len(start) else []
    if len(residuals):
        if groups is None:
            groups = [[k] for k in _run_keys(residuals)]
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
    return {"hists": hists, "n": n, "axes": list(_AXES)}


def _parameter_changes_data(params: pd.DataFrame, groups=None) -> dict:
    kinds = [(k, u) for k, u in (("rotation", "deg"), ("translation", "mm")) if (params["kind"] == k).any()]
    names = {k: params[params["kind"] == k]["name"].drop_duplicates().tolist() for k, _ in kinds}
    if groups is None:
        groups = [[k] for k in _run_keys(params)]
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


def _correlation_data(res: CalibrationResult, title: str | None = None) -> dict:
    u = res.uncertainty
    idx = np.flatnonzero(u.free)
    return {
        "C": np.asarray(u.correlation)[np.ix_(idx, idx)],
        "labels": [u.names[i] for i in idx],
        "title": title or f"parameter correlations, {res.label}",
    }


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
    return {"labels": joints["labels"], "sets": sets, "run": _group_label(g), "axes": list(_AXES)}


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

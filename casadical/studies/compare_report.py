"""Render the solver comparison: plots, ``solver_comparison.md`` (exact) and ``solver_comparison_timings.md``.

The compute side is :mod:`casadical.studies.compare`; everything here reads
the results table (``solver_comparison.csv`` joined with
``solver_comparison_timings.csv``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ..outputs import OutputSet
from ..progress import format_duration
from .compare_design import (
    ABS_TOL_PER_POSE,
    COLUMN_DOC,
    COLUMNS,
    REFERENCE_METHODS,
    REL_TOL,
    ROBOTS,
    RUN_KEYS,
    TIMING_COLUMNS,
    TIMING_DOC,
    TRUE_PERTURBATION,
    Design,
)
from .render import write_csv, write_text
from .stats import diff_interval, share_text, significantly_greater

__all__ = [
    "plot_convergence_basin",
    "plot_arms",
    "plot_solver_times",
    "summary_markdown",
    "timings_markdown",
    "write_outputs",
    "load_results",
]


# ---------------------------------------------------------------------------
# plots

_STYLE = {
    "standard-none": ("tab:red", "o", "-"),
    "standard-thesis": ("tab:orange", "s", "-"),
    "standard-colnorm": ("tab:brown", "D", "-"),
    "two-step": ("tab:blue", "^", "--"),
    "varpro-gp": ("tab:green", "v", "--"),
    "varpro-kaufman": ("tab:olive", "P", "--"),
    "ipopt": ("tab:purple", "X", ":"),
    "scipy-lm": ("tab:gray", "*", ":"),
}


def _style(method: str, k: int):
    if method in _STYLE:
        return _STYLE[method]
    cyc = ["tab:cyan", "tab:pink", "k"]
    return cyc[k % len(cyc)], "o", "-."


def _rate_table(df: pd.DataFrame, x: str) -> pd.DataFrame:
    g = df.groupby(["robot", "label", x])["reached_global"]
    return pd.DataFrame({"rate": g.mean() * 100.0, "n": g.size()}).reset_index()


def _basin_axes(ax, sub: pd.DataFrame, methods: Sequence[str], x: str, tick_labels: dict[float, str]) -> None:
    tab = _rate_table(sub, x)
    xs = sorted(tick_labels)
    nm = len(methods)
    for k, m in enumerate(methods):
        t = tab[tab.label == m].sort_values(x)
        if t.empty:
            continue
        color, marker, ls = _style(m, k)
        dodge = 10 ** ((k - (nm - 1) / 2) * 0.018)  # small horizontal offset so coincident lines stay visible
        ax.plot(t[x] * dodge, t["rate"], ls, color=color, marker=marker, ms=6, lw=1.6, label=m, alpha=0.9)
    ax.set_xscale("log")
    ax.set_xticks(xs)
    ax.set_xticklabels([tick_labels[v] for v in xs], fontsize=8)
    ax.minorticks_off()
    ax.set_ylim(-4, 104)
    ax.set_yticks(range(0, 101, 20))
    ax.grid(True, alpha=0.3)


def plot_convergence_basin(df: pd.DataFrame, path: str | os.PathLike, methods: Sequence[str] | None = None) -> None:
    """Success rate (reached the global optimum) against the joint-arm initial error, one panel per robot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = df[df.arm == "joint"]
    methods = list(methods or pd.unique(df.label))
    robots = list(pd.unique(d.robot))
    # x position: the translational error (its levels are evenly spread on a log axis); both in the labels
    lv = d.drop_duplicates("init_trans_err_mm").sort_values("init_trans_err_mm")
    ticks = {t: f"{t:g} mm\n{r:g}°" for r, t in zip(lv.init_rot_err_deg, lv.init_trans_err_mm)}
    fig, axes = plt.subplots(
        1, max(len(robots), 1), figsize=(5.2 * max(len(robots), 1), 4.8), sharey=True, squeeze=False
    )
    for ax, rob in zip(axes[0], robots):
        sub = d[d.robot == rob]
        _basin_axes(ax, sub, methods, "init_trans_err_mm", ticks)
        n = int(sub.groupby(["label", "init_trans_err_mm"]).size().min()) if len(sub) else 0
        ax.set_title(f"{rob}: {ROBOTS.get(rob, ('', None, rob))[2]}\n({n} runs per point)", fontsize=9)
        ax.set_xlabel(
            "initial error level: ± translational [mm] / ± rotational [°]\non every identified parameter (log scale)",
            fontsize=9,
        )
    axes[0][0].set_ylabel("reached global optimum [% of runs]")
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(lab), 8), fontsize=9, frameon=False)
    conds = ", ".join(f"{n:g} mm/{m}" for n, m in sorted(set(zip(d.noise_mm, d.n_poses))))
    fig.suptitle(
        f"Convergence basin: start = true ± error (random signs); pooled over noise/poses ({conds})", fontsize=11
    )
    fig.tight_layout(rect=(0, 0.07, 1, 0.98))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_arms(df: pd.DataFrame, path: str | os.PathLike, methods: Sequence[str] | None = None) -> bool:
    """Single-factor arms: success rate vs rotational error alone and vs translational error alone.

    Returns False (and writes nothing) if the data has no single-factor arms.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centre = df[df.arm.isin(["rot", "trans"])]
    if centre.empty:
        return False
    noise, M = centre.noise_mm.iloc[0], centre.n_poses.iloc[0]
    base = df[(df.arm == "joint") & (df.level == 0) & (df.noise_mm == noise) & (df.n_poses == M)]
    methods = list(methods or pd.unique(df.label))
    robots = list(pd.unique(df.robot))
    fig, axes = plt.subplots(2, len(robots), figsize=(5.2 * len(robots), 8.2), sharey=True, squeeze=False)
    for row, (arm, x, name) in enumerate(
        (("rot", "init_rot_err_deg", "rotational"), ("trans", "init_trans_err_mm", "translational"))
    ):
        d = pd.concat([base, centre[centre.arm == arm]])
        vals = sorted(pd.unique(d[x]))
        unit = "°" if arm == "rot" else " mm"
        other = "translational 1 mm" if arm == "rot" else "rotational 0.1°"
        ticks = {v: f"{v:g}{unit}" for v in vals}
        for ax, rob in zip(axes[row], robots):
            _basin_axes(ax, d[d.robot == rob], methods, x, ticks)
            n = int(d[d.robot == rob].groupby(["label", x]).size().min()) if len(d[d.robot == rob]) else 0
            ax.set_title(f"{rob}: {name} start error only ({other}); {n} runs per point", fontsize=9)
            ax.set_xlabel(f"initial error of every {name} parameter")
        axes[row][0].set_ylabel("reached global optimum [% of runs]")
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(lab), 8), fontsize=9, frameon=False)
    fig.suptitle(f"Single-factor arms at {noise:g} mm noise, {M} poses", fontsize=11)
    fig.tight_layout(rect=(0, 0.04, 1, 0.98))
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True


def plot_solver_times(df: pd.DataFrame, path: str | os.PathLike, methods: Sequence[str] | None = None) -> None:
    """Distribution of solve times per method (box plots, log scale, ms), one box per robot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    methods = list(methods or pd.unique(df.label))
    robots = list(pd.unique(df.robot))
    d = df[(df.status != "error") & np.isfinite(df.time_ms) & (df.time_ms > 0)]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    nr = max(len(robots), 1)
    width = 0.8 / nr
    fig, ax = plt.subplots(figsize=(max(8.0, 1.25 * len(methods) + 2), 5.2))
    for j, rob in enumerate(robots):
        data, pos = [], []
        for i, m in enumerate(methods):
            v = d[(d.robot == rob) & (d.label == m)].time_ms.to_numpy()
            if v.size:
                data.append(v)
                pos.append(i + (j - (nr - 1) / 2) * width)
        if not data:
            continue
        bp = ax.boxplot(
            data,
            positions=pos,
            widths=width * 0.85,
            patch_artist=True,
            whis=(5, 95),
            showfliers=True,
            flierprops={"marker": ".", "ms": 2, "alpha": 0.4},
            medianprops={"color": "k", "lw": 1.5},
        )
        for b in bp["boxes"]:
            b.set_facecolor(colors[j % len(colors)])
            b.set_alpha(0.75)
    med = d.groupby("label").time_ms.median()
    ax.set_xticks(range(len(methods)))
    ax.set_xticklabels([f"{m}\n(median {med.get(m, float('nan')):.3g} ms)" for m in methods], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("solve time per run [ms] (log scale)")
    ax.set_xlabel("method (boxes: 25–75 %, whiskers: 5–95 %, dots: outliers)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(
        [Patch(facecolor=colors[j % len(colors)], alpha=0.75) for j in range(len(robots))],
        robots,
        title="robot",
        fontsize=9,
        loc="upper left",
    )
    ax.set_title(
        f"Solve time per run, all {len(d)} runs (CasADi Functions prebuilt; "
        "IPOPT solver built once per data set, not included)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ---------------------------------------------------------------------------
# Markdown


def _md_table(df: pd.DataFrame, index_name: str | None = None, fmt=None) -> str:
    fmt = fmt or (
        lambda v: (
            f"{v:.0f}"
            if isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v)
            else ("–" if isinstance(v, (float, np.floating)) else str(v))
        )
    )
    cols = [index_name or (df.index.name or "")] + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        lines.append("| " + " | ".join([str(idx)] + [fmt(v) for v in row.to_numpy()]) + " |")
    return "\n".join(lines)


def _f3(v) -> str:
    return f"{v:.3g}" if isinstance(v, (float, np.floating, int, np.integer)) and np.isfinite(v) else "–"


def _largest_reliable(rates: pd.Series, threshold: float = 90.0) -> float:
    """Largest x of the leading run of rates ≥ threshold (NaN if the first is below)."""
    best = float("nan")
    for x, r in rates.sort_index().items():
        if r >= threshold:
            best = x
        else:
            break
    return best


def _methods(df: pd.DataFrame, design: Design | None) -> list[str]:
    methods = list(design.methods) if design else list(pd.unique(df.label))
    return [m for m in methods if m in set(df.label)]


def _variants(df: pd.DataFrame) -> dict[str, str]:
    """label → ``method[:variant]`` (the method vocabulary) for table rows."""
    return {lab: f"{m}:{v}" if v else m for lab, m, v in zip(df.label, df.method, df.variant.fillna(""))}


def _level_labels(j: pd.DataFrame) -> dict[int, str]:
    lv = j.drop_duplicates("level").sort_values("level")
    return {int(r.level): f"{r.init_rot_err_deg:g}°/{r.init_trans_err_mm:g} mm" for r in lv.itertuples()}


def _shares(g) -> pd.Series:
    """A grouped boolean column as share texts "p % (n = N, lo–hi %)" (Wilson 95 %)."""
    k, n = g.sum(), g.size()
    return pd.Series([share_text(int(a), int(b)) for a, b in zip(k, n)], index=k.index)


def _share(mask: pd.Series) -> str:
    return share_text(int(mask.sum()), int(len(mask)))


def _rate(d: pd.DataFrame, methods: list[str], col: str, var: dict[str, str], rename=None) -> pd.DataFrame:
    t = _shares(d.groupby(["label", col]).reached_global).unstack()
    t = t.reindex(methods)
    if rename is not None:
        t = t.rename(columns=rename)
    return t.rename(index=var)


def _header(df: pd.DataFrame, design: Design | None, methods: list[str]) -> list[str]:
    out = [
        "# Solver comparison: convergence basin",
        "",
        "Generated by `scripts/compare_solvers.py` (`casadical compare`) from `solver_comparison.csv`; every "
        "number below is computed from that file. Solve times, which depend on the machine, are in "
        "`solver_comparison_timings.md`.",
        "",
        "## Design",
        "",
    ]
    if design is not None:
        out += [design.describe() + ".", ""]
    out += [
        f"* {len(df)} runs ({df.groupby(['robot', 'noise_mm', 'n_poses', 'replicate']).ngroups} data sets, "
        f"{len(methods)} methods, named `METHOD[:key=value]` as in `casadical calibrate --method`).",
        "* True robots: "
        + "; ".join(f"`{r}` — {ROBOTS[r][2]}" for r in pd.unique(df.robot) if r in ROBOTS)
        + f" (perturbation: rotations N(0, {TRUE_PERTURBATION['rot_deg']}°), translations "
        f"N(0, {TRUE_PERTURBATION['trans_mm']} mm), fixed seeds).",
        "* Start model: every identified parameter = true ± the level (sign uniformly random, seed per run). "
        "Data: joint angles uniform in ±90°, noise uniform in ±noise per coordinate.",
        f"* **Reached the global optimum** ⇔ cost ≤ (1 + {REL_TOL:g})·ref + {ABS_TOL_PER_POSE:g}·M mm², "
        f"ref = lowest cost of the true parameters and of {', '.join(REFERENCE_METHODS)} started from them. "
        "This, not the solver's own success flag, is what the tables count: a solver may stop with its "
        "convergence test met at a local minimum (*other converged point*).",
        "",
    ]
    return out


def _outcome_section(j: pd.DataFrame, methods: list[str], var: dict[str, str]) -> list[str]:
    cnt = j.groupby("label").outcome.value_counts().unstack(fill_value=0).reindex(methods)
    cols = [c for c in ("global optimum", "other converged point", "not converged", "error") if c in cnt.columns]
    tot = cnt.sum(axis=1)
    oc = pd.DataFrame(
        {c: [share_text(int(k), int(n)) for k, n in zip(cnt[c], tot)] for c in cols}, index=cnt.index
    ).rename(index=var)
    keys = ["robot", "noise_mm", "n_poses", "replicate"]
    rows = []
    for rob, d in j.groupby("robot", sort=False):
        per = d.groupby(keys).minimum.max()
        loc = d[d.minimum > 0]
        rows.append(
            {
                "robot": rob,
                "data sets": len(per),
                "with a non-global converged point": int((per > 0).sum()),
                "distinct non-global points": int(loc.groupby(keys).minimum.nunique().sum()),
                "runs ending there": len(loc),
                "cost excess (mm²)": f"{loc.cost_excess_mm2.min():.3g}–{loc.cost_excess_mm2.max():.3g}"
                if len(loc)
                else "–",
                "max. rot. error there (°)": f"{loc.max_rot_err_deg.max():.0f}" if len(loc) else "–",
            }
        )
    mins = pd.DataFrame(rows).set_index("robot")
    return [
        "## Outcome per method [share of runs: n, Wilson 95 % interval] (joint arm, all robots, levels and conditions)",
        "",
        _md_table(oc, "method"),
        "",
        "## Distinct minima found (joint arm; converged end points grouped by cost within each data set)",
        "",
        _md_table(mins, "robot", fmt=lambda v: str(v)),
        "",
    ]


def _rate_sections(j: pd.DataFrame, methods: list[str], var: dict[str, str], lab: dict[int, str]) -> list[str]:
    n = int(j.groupby(["label", "level"]).size().min())
    out = [
        "## Reached the global optimum [share of runs: n, Wilson 95 % interval] vs initial error (joint arm, all "
        "robots and conditions)",
        "",
        f"{n} runs per cell.",
        "",
        _md_table(_rate(j, methods, "level", var, lab), "method \\ initial error"),
        "",
    ]
    for rob in pd.unique(j.robot):
        jr = j[j.robot == rob]
        nr = int(jr.groupby(["label", "level"]).size().min())
        out += [
            f"### {rob} ({nr} runs per cell)",
            "",
            _md_table(_rate(jr, methods, "level", var, lab), "method \\ initial error"),
            "",
        ]
    nz = _rate(j, methods, "noise_mm", var)
    nz.columns = [f"noise {c:g} mm" for c in nz.columns]
    return out + ["## Reached global [%] by noise (joint arm, all levels, all poses)", "", _md_table(nz, "method"), ""]


def _arm_sections(df: pd.DataFrame, methods: list[str], var: dict[str, str]) -> list[str]:
    arms = df[df.arm.isin(["rot", "trans"])]
    if not len(arms):
        return []
    c_noise, c_M = arms.noise_mm.iloc[0], arms.n_poses.iloc[0]
    base = df[(df.arm == "joint") & (df.level == 0) & (df.noise_mm == c_noise) & (df.n_poses == c_M)]
    out = []
    for arm, x, unit, other in (
        ("rot", "init_rot_err_deg", "°", "translational error 1 mm"),
        ("trans", "init_trans_err_mm", " mm", "rotational error 0.1°"),
    ):
        t = _rate(pd.concat([base, arms[arms.arm == arm]]), methods, x, var)
        t.columns = [f"{v:g}{unit}" for v in t.columns]
        out += [
            f"## Single-factor arm '{arm}' ({other}; {c_noise:g} mm, {c_M} poses) [% reached global]",
            "",
            _md_table(t, "method"),
            "",
        ]
    return out


def _iteration_section(ok: pd.DataFrame, methods: list[str], var: dict[str, str]) -> list[str]:
    it = (
        ok.groupby("label")
        .agg(iterations=("iterations", "median"), nfev=("nfev", "median"), njev=("njev", "median"))
        .reindex(methods)
        .rename(index=var)
    )
    return ["## Median iterations and evaluations (all runs)", "", _md_table(it, "method", _f3), ""]


def _basin_notes(j: pd.DataFrame, methods: list[str], lab: dict[int, str]) -> list[str]:
    tr = j.groupby(["label", "level"]).reached_global.mean().unstack() * 100
    top = max(lab)
    g_top = j[j.level == top].groupby("label").reached_global
    at_top = (g_top.mean() * 100).reindex(methods)
    sh_top = _shares(g_top).reindex(methods)
    best = [m for m, v in at_top.items() if v == at_top.max()]
    rest = ", ".join(f"{m} {sh_top[m]}" for m, v in at_top.items() if m not in best and isinstance(sh_top[m], str))
    widest = {m: _largest_reliable(tr.loc[m]) for m in methods if m in tr.index}
    wid = ", ".join(f"{m}: {('up to ' + lab[int(w)]) if np.isfinite(w) else 'none'}" for m, w in widest.items())
    upper = sorted(lab)[-2:]
    g_hi = j[j.level.isin(upper)].groupby("label").reached_global
    hi = g_hi.mean().reindex(methods) * 100
    sh_hi = _shares(g_hi).reindex(methods)
    fam = {
        "separable (two-step, varpro-*)": ["two-step", "varpro-gp", "varpro-kaufman"],
        "full Gauss–Newton (standard-*)": ["standard-none", "standard-thesis", "standard-colnorm"],
        "full damped / NLP (scipy-lm, ipopt)": ["scipy-lm", "ipopt"],
    }
    fam_txt = "; ".join(
        f"{k}: " + ", ".join(f"{m} {sh_hi[m]}" for m in v if m in hi.index and np.isfinite(hi[m]))
        for k, v in fam.items()
        if any(m in hi.index and np.isfinite(hi[m]) for m in v)
    )
    notes = [
        f"At the largest initial error ({lab[top]}) the global optimum is reached most often by "
        f"**{', '.join(best)}** ({sh_top[best[0]]} of runs)" + (f"; {rest}" if rest else "") + ".",
        "Largest initial error up to which a method reaches the global optimum in ≥ 90 % of the runs at every "
        f"smaller level (joint arm, pooled over robots): {wid}.",
        f"At the two largest levels ({', '.join(lab[int(u)] for u in upper)}) pooled: {fam_txt}.",
    ]
    if {"standard-none", "standard-thesis", "standard-colnorm"} <= set(hi.dropna().index):
        g = j[j.label.str.startswith("standard")].groupby(["robot", "level", "label"]).reached_global
        k, n = g.sum().unstack("label"), g.size().unstack("label")
        # "does better" only where the 95 % interval of the difference of the shares is above 0 (Newcombe):
        # a cell cannot flip on one run's rounding
        helps = int(
            sum(
                any(
                    significantly_greater(
                        k.loc[c, s], n.loc[c, s], k.loc[c, "standard-none"], n.loc[c, "standard-none"]
                    )
                    for s in ("standard-thesis", "standard-colnorm")
                )
                for c in k.index
            )
        )
        pooled = lambda m: (int(g_hi.sum()[m]), int(g_hi.size()[m]))  # noqa: E731
        lo = max(
            diff_interval(*pooled(s), *pooled("standard-none"))[0] for s in ("standard-thesis", "standard-colnorm")
        )
        notes.append(
            f"Scaling: {'column scaling does not enlarge' if lo <= 0 else 'column scaling enlarges'} "
            f"the standard method's basin at the two largest levels (none {sh_hi['standard-none']}, thesis "
            f"{sh_hi['standard-thesis']}, column-norm {sh_hi['standard-colnorm']}; "
            f"{'no' if lo <= 0 else 'a'} scaled variant's 95 % interval of scaled − none lies above 0); "
            "a scaled variant does better than the "
            f"unscaled one, with the interval of the difference above 0, in {helps} of {len(k)} robot × "
            "level cells."
        )
    return notes


def _minimum_notes(j: pd.DataFrame, methods: list[str], lab: dict[int, str]) -> list[str]:
    fc = j[j.outcome == "other converged point"]
    runs = j.groupby("label").size()
    per = fc.groupby("label").size().reindex(methods).fillna(0).astype(int)
    # counts of Monte Carlo runs as "k of n" (checked against their Wilson interval by reproduce --check)
    # every method listed (also "0 of n"): which methods have such runs is itself a Monte Carlo outcome
    txt = ", ".join(f"{m} {v} of {runs[m]}" for m, v in per.items() if m in runs.index)
    detail = ""
    if len(fc):
        # where a chaotic run ends is not a result: its cost only as an order of magnitude
        detail = (
            f"; they end at costs above 10^{int(np.floor(np.log10(max(fc.cost_mm2.min(), 1e-300))))} mm² "
            f"(robots: {', '.join(sorted(set(fc.robot)))})"
        )
        shared = fc.groupby(["robot", "noise_mm", "n_poses", "replicate", "minimum"]).label.nunique()
        detail += (
            f"; {int((shared > 1).sum())} of {len(shared)} distinct points are reached by more than one "
            "method, i.e. genuine local minima"
        )
    lucky = j[~j.success & j.reached_global].groupby("label").size().reindex(methods).fillna(0).astype(int)
    lk = ", ".join(f"{m} {int(v)} of {runs[m]}" for m, v in lucky.items() if m in runs.index)
    return [
        f"Runs whose convergence test was met away from the global optimum (*other converged point*, counted as "
        f"failures here): {txt}{detail}.",
        f"Runs at the global optimum without the solver's success flag (e.g. iteration limit hit after "
        f"arriving): {lk}.",
    ]


def _arm_notes(df: pd.DataFrame, methods: list[str]) -> list[str]:
    notes = []
    tarm, rarm = df[df.arm == "trans"], df[df.arm == "rot"]
    if len(tarm):
        tt = tarm.groupby("label").reached_global.mean().reindex(methods) * 100
        st_ = _shares(tarm.groupby("label").reached_global).reindex(methods)
        immune = [m for m, v in tt.items() if v == 100]
        notes.append(
            f"Translational start error alone (up to {tarm.init_trans_err_mm.max():g} mm): 100 % reached by "
            f"{', '.join(immune) or 'no method'}"
            + (
                "; " + ", ".join(f"{m} {st_[m]}" for m, v in tt.items() if m not in immune and isinstance(st_[m], str))
                if len(immune) < len(tt.dropna())
                else ""
            )
            + " (two-step and varpro never use the start translations: t is solved from r)."
        )
    if len(rarm):
        rt = _shares(rarm[rarm.init_rot_err_deg == rarm.init_rot_err_deg.max()].groupby("label").reached_global)
        notes.append(
            f"Rotational start error alone at {rarm.init_rot_err_deg.max():g}°: "
            + ", ".join(f"{m} {v}" for m, v in rt.reindex(methods).dropna().items())
            + "."
        )
    return notes


def _misc_notes(df: pd.DataFrame, j: pd.DataFrame, design: Design | None, methods: list[str]) -> list[str]:
    ok = df[df.status != "error"]
    notes = []
    if len(j) and j.noise_mm.nunique() > 1:
        nzr = _shares(j.groupby("noise_mm").reached_global)
        notes.append(
            "Reached global by measurement noise (all methods and levels of the joint arm): "
            + ", ".join(f"{k:g} mm {v}" for k, v in nzr.items())
            + "."
        )
    errs = df[df.status == "error"]
    notes.append(
        f"Runs that raised an exception (recorded, study continued): {len(errs)}"
        + (f" — first: {errs.error.iloc[0]}" if len(errs) else "")
        + "."
    )
    beat = df[
        np.isfinite(df.cost_mm2) & (df.cost_mm2 < (1 - REL_TOL) * df.ref_cost_mm2 - ABS_TOL_PER_POSE * df.n_poses)
    ]
    notes.append(
        f"Runs that found a lower cost than the reference optimum (reference not global): {len(beat)}"
        + (f" ({', '.join(sorted(set(beat.robot)))})" if len(beat) else "")
        + "."
    )
    if design is not None:
        over = ok[ok.iterations > design.max_iter].groupby("label").size()
        if len(over):
            n_ok = ok.groupby("label").size()
            notes.append(
                f"Iterations above max_iter = {design.max_iter}: "
                + ", ".join(f"{m} {c} of {n_ok[m]} runs" for m, c in over.items())
                + " — scipy-lm's limit is on evaluations (max_nfev = 100·max_iter), not iterations."
            )
    mi = ok[ok.status.str.contains("iteration limit", na=False)].groupby("label").size()
    if len(mi):
        runs = ok.groupby("label").size()
        notes.append(
            "Runs stopped by the iteration limit: "
            + ", ".join(
                f"{m} {int(c)} of {runs[m]}" for m, c in mi.reindex(methods).fillna(0).items() if m in runs.index
            )
            + "."
        )
    re_ = (
        df.drop_duplicates(["robot", "noise_mm", "n_poses", "replicate"])
        .groupby("noise_mm")
        .agg(rot=("ref_max_rot_err_deg", "median"), tr=("ref_max_trans_err_mm", "median"))
    )
    notes.append(
        "Parameter error of the reference optimum itself (median over data sets, vs true): "
        + "; ".join(f"noise {nz:g} mm: {r.rot:.2g}° / {r.tr:.2g} mm" for nz, r in re_.iterrows())
        + "."
    )
    return notes


def summary_markdown(
    df: pd.DataFrame, design: Design | None = None, runtime_s: float | None = None, jobs: int | None = None
) -> str:
    """``solver_comparison.md``: the study's findings, computed from the results table (no timings: exact).

    ``runtime_s`` and ``jobs`` are accepted for compatibility and ignored (see :func:`timings_markdown`).
    """
    methods, var = _methods(df, design), _variants(df)
    j = df[df.arm == "joint"]
    out = _header(df, design, methods)
    notes: list[str] = []
    if len(j):
        lab = _level_labels(j)
        out += _outcome_section(j, methods, var) + _rate_sections(j, methods, var, lab)
        notes += _basin_notes(j, methods, lab) + _minimum_notes(j, methods, lab)
    out += _arm_sections(df, methods, var) + _iteration_section(df[df.status != "error"], methods, var)
    notes += _arm_notes(df, methods) + _misc_notes(df, j, design, methods)
    out += ["## What stands out", ""] + [f"* {s}" for s in notes] + [""]
    out += ["## Columns of solver_comparison.csv", ""] + [f"* `{k}` — {v}" for k, v in COLUMN_DOC.items()] + [""]
    return "\n".join(out)


def timings_markdown(
    df: pd.DataFrame, design: Design | None = None, runtime_s: float | None = None, jobs: int | None = None
) -> str:
    """``solver_comparison_timings.md``: solve times (machine-dependent; excluded from the regeneration check)."""
    methods, var = _methods(df, design), _variants(df)
    ok = df[(df.status != "error") & np.isfinite(df.time_ms)]
    med = ok.groupby(["label", "robot"]).time_ms.median().unstack().reindex(methods)
    med["all"] = ok.groupby("label").time_ms.median().reindex(methods)
    med["all, reached global"] = ok[ok.reached_global].groupby("label").time_ms.median().reindex(methods)
    pct = (
        ok.groupby("label")
        .agg(p95_time_ms=("time_ms", lambda v: float(np.percentile(v, 95))), max_time_ms=("time_ms", "max"))
        .reindex(methods)
    )
    out = [
        "# Solver comparison: solve times",
        "",
        "Machine-dependent companion of `solver_comparison.md`, from `solver_comparison_timings.csv`"
        + (f"; wall time of the study {format_duration(runtime_s)}" if runtime_s else "")
        + (f" with jobs={jobs} on {os.cpu_count()} cores" if jobs is not None else "")
        + ". Times: the solver's "
        "own wall time with the CasADi Functions prebuilt (`time_ms`); IPOPT's solver build (once per data set) "
        "is in `wall_ms` only.",
        "",
        "## Median solve time [ms]",
        "",
        _md_table(med.rename(index=var), "method", _f3),
        "",
        "## 95th percentile and largest solve time [ms]",
        "",
        _md_table(pct.rename(index=var), "method", _f3),
        "",
    ]
    j = ok[ok.arm == "joint"]
    if len(j) and j.n_poses.nunique() > 1:
        c_noise = design.centre[0] if design else j.noise_mm.mode().iloc[0]
        jm = j[j.noise_mm == c_noise]
        mt = jm.groupby(["label", "n_poses"]).time_ms.median().unstack().reindex(methods).rename(index=var)
        mt.columns = [f"M={c}" for c in mt.columns]
        out += [
            f"## Median solve time [ms] by number of poses (joint arm, noise {c_noise:g} mm)",
            "",
            _md_table(mt, "method", _f3),
            "",
        ]
    mall = med["all"]
    if mall.notna().any():
        fast, slow = mall.idxmin(), mall.idxmax()
        out += [
            f"Fastest median solve: **{fast}** ({mall[fast]:.3g} ms); slowest: **{slow}** ({mall[slow]:.3g} ms, "
            f"{mall[slow] / mall[fast]:.0f}× slower).",
            "",
        ]
    out += (
        ["## Columns of solver_comparison_timings.csv", ""]
        + [f"* `{k}` — {v}" for k, v in TIMING_DOC.items()]
        + [f"* `{k}` — as in solver_comparison.csv" for k in RUN_KEYS]
        + [""]
    )
    return "\n".join(out)


def write_outputs(
    df: pd.DataFrame, out_dir: str | os.PathLike, design: Design | None = None, plots: bool = True
) -> list[Path]:
    """Write ``solver_comparison.csv`` / ``.md`` (exact), ``solver_comparison_timings.csv`` / ``.md`` / ``.json``
    (machine-dependent) and the plots to ``out_dir``."""
    out = Path(out_dir)
    fresh = not df.attrs.get("replot")
    # a re-plot rewrites only the reports and figures: a command of its own, so it never removes the CSVs
    with OutputSet(out, command="compare" if fresh else "compare --replot", adopt=True) as o:
        if fresh:
            write_csv(df[list(COLUMNS)], o.path("solver_comparison.csv"))
            write_csv(df[list(RUN_KEYS + TIMING_COLUMNS)], o.path("solver_comparison_timings.csv"))
            o.write_text(
                "solver_comparison_timings.json",
                json.dumps(
                    {
                        "design": design.describe() if design else None,
                        "runtime_s": df.attrs.get("runtime_s"),
                        "jobs": df.attrs.get("jobs"),
                        "cpu_count": os.cpu_count(),
                        "runs": len(df),
                        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                        "python": sys.version.split()[0],
                        "casadi": _casadi_version(),
                    },
                    indent=2,
                )
                + "\n",
            )
        if plots:
            labels = design.methods if design else None
            plot_convergence_basin(df, o.path("convergence_basin.png"), labels)
            if df.arm.isin(["rot", "trans"]).any():
                plot_arms(df, o.path("convergence_basin_arms.png"), labels)
            if np.isfinite(df.time_ms.to_numpy(float)).any():
                plot_solver_times(df, o.path("solver_times.png"), labels)
        write_text(summary_markdown(df, design), o.path("solver_comparison.md"))
        write_text(
            timings_markdown(df, design, df.attrs.get("runtime_s"), df.attrs.get("jobs")),
            o.path("solver_comparison_timings.md"),
        )
    return list(o.committed)


def _casadi_version() -> str:
    import casadi

    return str(casadi.__version__)  # type: ignore[attr-defined]  # casadi's stubs omit __version__


def load_results(out_dir: str | os.PathLike) -> pd.DataFrame:
    """Read ``solver_comparison.csv`` (joined with the timings and the run record, if any) back, e.g. to redo
    plots and reports."""
    out = Path(out_dir)
    df = pd.read_csv(
        out / "solver_comparison.csv",
        keep_default_na=False,
        na_values=["", "nan", "NaN"],
        dtype={"error": str, "message": str, "status": str},
    )
    for c in ("error", "message", "ref_method", "variant"):
        df[c] = df[c].fillna("").astype(str)
    tim = out / "solver_comparison_timings.csv"
    if tim.exists():
        df = df.merge(pd.read_csv(tim), on=list(RUN_KEYS), how="left")
    else:
        for c in TIMING_COLUMNS:
            df[c] = np.nan
    info = out / "solver_comparison_timings.json"
    if info.exists():
        meta = json.loads(info.read_text())
        df.attrs["runtime_s"], df.attrs["jobs"] = meta.get("runtime_s"), meta.get("jobs")
    df.attrs["replot"] = True
    return df

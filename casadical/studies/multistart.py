"""Sec. 3.3 "there is one unique solution to a model": a multi-start study of the calibration cost's minima.

One simulated data set per robot (the compare study's true robots, 30 poses,
uniform ±0.02 mm noise); every method started from the true parameters ±
a start-error level on every parameter (random signs, many starts). A run
*reaches the global optimum* by the compare study's rule
(:func:`casadical.studies.compare.reached_global`); the converged end points
(solver success flag) are grouped into distinct minima by cost (relative
1e-6 + 1e-9 mm²).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from ..solvers import Options, prepare
from .claims import Claim, verdict
from .compare import (
    _with_start,
    limit_blas_threads,
    make_dataset,
    method_variant,
    reference_optimum,
    run_method,
    stable_seed,
    start_parameters,
    true_model,
)
from .config import ReproduceConfig, Reproduction
from .render import md_table
from .stats import share_text, significantly_greater

__all__ = [
    "MULTISTART_ROBOTS",
    "MULTISTART_METHODS",
    "multistart_study",
    "distinct_minima",
    "multistart_facts",
    "multistart_claims",
    "render_multistart",
]

MULTISTART_ROBOTS = ("gmf", "puma")
MULTISTART_METHODS = ("two-step", "standard-none", "standard-thesis", "standard-colnorm", "varpro-kaufman", "scipy-lm")
POSES, NOISE_MM = 30, 0.02
#: relative nudge of the start that tells a chaotic run (its outcome flips) from a stable one
NUDGE = 1e-12
#: columns kept (timings are machine-dependent and left out)
_KEEP = (
    "reached_global",
    "success",
    "status",
    "iterations",
    "cost_mm2",
    "ref_cost_mm2",
    "cost_excess_mm2",
    "max_rot_err_deg",
    "max_trans_err_mm",
)


def multistart_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> pd.DataFrame:
    """Every method from ``cfg.multistart_starts`` random starts per level and robot (``multistart_study.csv``)."""
    limit_blas_threads(1)
    rows = []
    for robot in MULTISTART_ROBOTS:
        true = true_model(robot)
        eta_true = true.eta_nominal
        meas = make_dataset(robot, POSES, NOISE_MM, stable_seed("multistart-data", robot))
        opts = Options(max_iter=100)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prep = prepare(true, meas, opts)
        ref = reference_optimum(prep, eta_true)
        ref["max_rot_err_deg"] = ref["max_trans_err_mm"] = float("nan")
        for rot, tr in cfg.multistart_levels:
            progress(f"  multi-start: {robot}, {rot:g}°/{tr:g} mm × {cfg.multistart_starts}")
            for k in range(cfg.multistart_starts):
                seed = stable_seed("multistart", robot, float(rot), float(tr), k)
                eta0 = start_parameters(true, eta_true, rot, tr, seed)
                p = _with_start(prep, eta0, eta_true)
                # the same start moved by 1e-12 (relative): a run whose outcome changes is chaotic — it would
                # flip on another CPU's rounding as well — and is counted, not hidden
                p_near = _with_start(
                    prep, eta0 * (1 + NUDGE * np.random.default_rng(seed).choice([-1, 1], eta0.size)), eta_true
                )
                for label in MULTISTART_METHODS:
                    out = run_method(p, label, eta_true, ref, opts)
                    near = run_method(p_near, label, eta_true, ref, opts)
                    method, variant = method_variant(label)
                    rows.append(
                        {
                            "robot": robot,
                            "init_rot_err_deg": float(rot),
                            "init_trans_err_mm": float(tr),
                            "start": k,
                            "seed": seed,
                            "method": method,
                            "variant": variant,
                            "label": label,
                            **{c: out[c] for c in _KEEP},
                            "flips_when_nudged": bool(near["reached_global"]) != bool(out["reached_global"]),
                        }
                    )
    df = pd.DataFrame(rows)
    df["outcome"] = np.where(
        df.reached_global, "global optimum", np.where(df.success, "other converged point", "not converged")
    )
    df["minimum"] = _minimum_ids(df)
    return df


def _minimum_ids(df: pd.DataFrame) -> pd.Series:
    """Index of the distinct minimum (0 = global) of each converged run, -1 for the others."""
    ids = pd.Series(-1, index=df.index)
    for robot, grp in df.groupby("robot", sort=False):
        conv = grp[(grp.success | grp.reached_global) & np.isfinite(grp.cost_mm2)]
        ref = float(grp.ref_cost_mm2.iloc[0])
        levels = [ref]
        for c in sorted(conv.cost_mm2):
            if c > levels[-1] * (1 + 1e-6) + 1e-9 * POSES:
                levels.append(c)
        lv = np.array(levels)
        for i, c in conv.cost_mm2.items():
            ids[i] = int(np.argmin(np.abs(np.log(lv) - np.log(max(c, 1e-300)))))
    return ids


def distinct_minima(df: pd.DataFrame) -> pd.DataFrame:
    """One row per robot × distinct converged end point: cost, runs and methods reaching it, parameter error."""
    rows = []
    for (robot, m), grp in df[df.minimum >= 0].groupby(["robot", "minimum"], sort=True):
        by = grp.groupby("label").size()
        rows.append(
            {
                "robot": robot,
                "minimum": int(m),
                "global": m == 0,
                "cost_mm2": float(grp.cost_mm2.median()),
                "runs": int(len(grp)),
                "starts": int(grp.start.nunique() * grp.init_rot_err_deg.nunique()),
                "methods": ", ".join(f"{k} {v}" for k, v in by.items()),
                "n_methods": int(len(by)),
                "max_rot_err_deg": float(grp.max_rot_err_deg.median()),
                "runs_params_elsewhere": int((grp.max_rot_err_deg > 1.0).sum()),
            }
        )
    return pd.DataFrame(rows)


def multistart_facts(rep: Reproduction) -> None:
    """Rates at the largest start error and the scaling comparison (into ``rep.facts``), and the minima table."""
    df = rep.tables["multistart_study"]
    rep.tables["multistart_minima"] = mins = distinct_minima(df)
    grp = df.groupby(["robot", "init_rot_err_deg", "init_trans_err_mm", "label"]).reached_global
    k, n = grp.sum().unstack("label"), grp.size().unstack("label")
    top = df.init_rot_err_deg.max()
    at = df[df.init_rot_err_deg == top].groupby("label").reached_global
    kt, nt = at.sum(), at.size()
    lvl = df[df.init_rot_err_deg == top].iloc[0]
    scaled = ("standard-thesis", "standard-colnorm")
    # "scaling enlarges the basin" in a cell only where the 95 % interval of the difference of the two shares is
    # above 0: a cell where one run flips on rounding cannot flip the count
    helps = int(
        sum(
            significantly_greater(k.loc[c, s], n.loc[c, s], k.loc[c, "standard-none"], n.loc[c, "standard-none"])
            for s in scaled
            for c in k.index
        )
    )
    best = max(scaled, key=lambda s: kt[s])
    rep.facts["multistart_top"] = {
        "level": f"{lvl.init_rot_err_deg:g}°/{lvl.init_trans_err_mm:g} mm",
        "two-step": 100 * float(kt["two-step"] / nt["two-step"]),
        "standard-none": 100 * float(kt["standard-none"] / nt["standard-none"]),
        "share": {m: share_text(int(kt[m]), int(nt[m])) for m in kt.index},
        "standard_scaled_max": 100 * float(kt[best] / nt[best]),
        "standard_scaled_max_share": share_text(int(kt[best]), int(nt[best])),
        "scaling_helps_cells": helps,
        "cells": int(len(k) * len(scaled)),
        "by_method": (100 * kt / nt).to_dict(),
    }
    rep.facts["multistart_chaotic"] = (int(df.flips_when_nudged.sum()), int(len(df)))
    local = mins[(~mins["global"])]
    rep.facts["multistart_local"] = local
    rep.facts["multistart_confirmed"] = local[(local.runs >= 2)]


def multistart_claims(rep: Reproduction) -> list[Claim]:
    """Sec. 3.3: a unique solution."""
    F = rep.facts
    mins, conf, top = rep.tables["multistart_minima"], F["multistart_confirmed"], F["multistart_top"]
    per = ", ".join(f"{r}: {int((mins.robot == r).sum())}" for r in MULTISTART_ROBOTS)
    # the largest error at a local minimum is one chaotic run's end point: said as a fact, not as its digits
    rot = (
        f"; rotational errors at non-global minima reach {'more' if conf.max_rot_err_deg.max() > 90 else 'less'}"
        " than 90°"
        if len(conf)
        else ""
    )
    glob = mins[mins["global"]]
    sym = int(glob.runs_params_elsewhere.sum())
    return [
        Claim(
            "unique-solution",
            "3.3",
            "there is one unique solution to a model",
            "unique",
            f"distinct converged end points per robot — {per} ({len(conf)} non-global point(s) reached by ≥ 2 runs{rot}); "
            f"{sym} of {int(glob.runs.sum())} runs at the global cost end more than 1° from the true rotations "
            f"(equivalent parameter sets); from {top['level']} starts the global optimum is reached by two-step in "
            f"{top['share']['two-step']}, the unscaled standard method in {top['share']['standard-none']} of runs; "
            f"{F['multistart_chaotic'][0]} of {F['multistart_chaotic'][1]} runs change outcome when their start moves by "
            "10^-12 (chaotic: they flip on another CPU's rounding too)",
            verdict(len(conf) == 0 and sym == 0, partly=len(conf) == 0),
            (
                "the cost has local minima away from the optimum, so the solution is unique only near it"
                if len(conf)
                else "no non-global point was reached twice"
            )
            + (
                "; even the optimum's parameters are unique only up to 180° symmetries of the angle parameterisation"
                if sym
                else ""
            ),
        )
    ]


def render_multistart(rep: Reproduction) -> list[str]:
    """The multi-start section of REPORT.md (lines)."""
    df, cfg = rep.tables["multistart_study"], rep.config
    grp = df.groupby(["robot", "init_rot_err_deg", "init_trans_err_mm", "label"]).reached_global
    shares = pd.Series([share_text(int(a), int(b)) for a, b in zip(grp.sum(), grp.size())], index=grp.sum().index)
    tab = shares.unstack("label")[list(MULTISTART_METHODS)].reset_index()
    tab["level"] = [f"{r:g}°/{t:g} mm" for r, t in zip(tab.init_rot_err_deg, tab.init_trans_err_mm)]
    pct: dict[str, Callable[[Any], str]] = {m: str for m in MULTISTART_METHODS}
    return [
        "## Unique solution? Multi-start study, sec. 3.3 (`multistart_study.csv`, `multistart_minima.csv`)",
        "",
        f"One data set per robot ({POSES} poses, uniform ±{NOISE_MM:g} mm noise, the solver comparison's true "
        f"robots); {cfg.multistart_starts} starts per level, each parameter true ± the level with random signs. "
        "Share of runs reaching the global optimum (n runs, Wilson 95 % interval):",
        "",
        md_table(
            tab,
            ["robot", "level"] + list(MULTISTART_METHODS),
            ["robot", "start error"] + list(MULTISTART_METHODS),
            fmt=pct,
        ),
        "",
        f"Chaotic runs: {rep.facts['multistart_chaotic'][0]} of {rep.facts['multistart_chaotic'][1]} runs "
        f"change outcome (global optimum or not) when their start moves by {NUDGE:g} relative "
        "(`flips_when_nudged`); their outcome is decided by rounding, so it may differ on another CPU "
        "(`casadical reproduce --check` allows for them).",
        "",
        "Distinct converged end points (success flag, grouped by cost; minimum 0 is the global optimum):",
        "",
        md_table(
            rep.tables["multistart_minima"],
            ["robot", "minimum", "cost_mm2", "runs", "methods", "max_rot_err_deg", "runs_params_elsewhere"],
            [
                "robot",
                "minimum",
                "cost (mm²)",
                "runs",
                "runs per method",
                "median max. rot. error (°)",
                "runs > 1° from the true rotations",
            ],
        ),
        "",
        "*median max. rot. error* is against the true parameters (wrapped to ±180°): at the global cost a value "
        "near 180° means an equivalent parameter set — e.g. two identified rotations 180° off and some "
        "translations negated give the same forward kinematics — so even the optimum is unique only as a "
        "robot model, not as a parameter vector.",
        "",
    ]

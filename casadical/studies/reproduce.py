"""Reproduce the results section of Ives (1995), sec. 5, and test its claims one by one.

:func:`reproduce` regenerates, deterministically (fixed seeds), every table,
Figure 2, ``claims.csv`` and ``REPORT.md`` into one folder (``results/`` by
default). The studies live in their own modules — each computes tables,
builds its claims (rows of ``claims.csv``) next to them and renders its
section:

==================================  =====================================================
:mod:`.thesis_gmf`                  sec. 5.1: GMF SR-110, theoretical data, without and with error
:mod:`.thesis_puma`                 sec. 5.2: PUMA 560 validation, Figure 2, stopping points
:mod:`.thesis_conditioning`         condition numbers (both conventions, four scalings), GMF sensitivity
:mod:`.thesis_precision`            does the standard method need scaling? precision × solver × unit
:mod:`.thesis_varpro`               the new method as variable projection (Kaufman)
:mod:`.param_count`                 sec. 2.3.2: N = 4R + 2P + 3
:mod:`.multistart`                  sec. 3.3: distinct minima, how often each method reaches the global one
:mod:`.pose_count`                  sec. 2.2: validation error against the number of poses
:mod:`.tool_orientation`            sec. 4.3: the separate tool-orientation step
==================================  =====================================================

Every CSV is written at the stated precision (10 significant digits) and
regenerates within the reproducibility contract of :mod:`.check` on any CPU
(``casadical reproduce --check [--quick]``); the run times go to
``reproduce_timings.csv`` and the versions, BLAS and CPU to
``environment.json``. ``casadical reproduce --quick`` into a scratch folder
is compared with ``tests/data/reproduce_quick/`` by the test suite; refresh
that reference with::

    python3 -m casadical reproduce --quick --out tests/data/reproduce_quick

Entry points: ``casadical reproduce [--out DIR] [--quick] [--only STUDY]`` and
``scripts/reproduce_thesis.py``; the new studies also have scripts of their own.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from ..outputs import OutputSet, preflight
from .claims import claims_frame
from .common import CMM_ACCURACY_MM, CMM_REPEATABILITY_MM, METHOD_SPECS, SINGULAR_RTOL, THESIS, MethodSpec
from .common import is_singular as _singular  # noqa: F401  (old private name)
from .common import param_errors as _param_errors  # noqa: F401
from .config import ReproduceConfig, Reproduction
from .environment import environment_json
from .multistart import multistart_claims, multistart_facts, multistart_study, render_multistart
from .param_count import parameter_count_claims, parameter_count_study, render_parameter_count
from .pose_count import pose_count_claims, pose_count_study, pose_count_summary, render_pose_count
from .render import ROUNDING_MM, below, g, render_claims, t, write_csv, write_text
from .thesis_conditioning import (
    conditioning_claims,
    conditioning_facts,
    conditioning_study,
    render_conditioning,
    sensitivity_study,
)
from .thesis_gmf import gmf_claims, gmf_facts, gmf_study, render_gmf
from .thesis_precision import naive_gauss_newton, precision_claims, precision_facts, precision_study, render_precision
from .thesis_puma import plot_figure2, puma_claims, puma_study, render_puma, stopping_facts
from .thesis_varpro import render_varpro, varpro_checks
from .tool_orientation import appendix_c_study, render_tool_orientation, tool_orientation_claims, tool_orientation_study

__all__ = [
    "THESIS",
    "CMM_ACCURACY_MM",
    "CMM_REPEATABILITY_MM",
    "SINGULAR_RTOL",
    "MethodSpec",
    "METHOD_SPECS",
    "ReproduceConfig",
    "Reproduction",
    "reproduce",
    "gmf_study",
    "puma_study",
    "conditioning_study",
    "sensitivity_study",
    "precision_study",
    "naive_gauss_newton",
    "plot_figure2",
    "write_report",
    "report_text",
    "REVISIONS",
    "STUDIES",
    "run_study",
    "main",
]

#: verdicts changed after the review of issue 16: claim id → (previous verdict, one line why)
REVISIONS: dict[str, tuple[str, str]] = {
    "gmf-cond-J": (
        "consistent (set-up dependent)",
        "switching conventions per figure and a grid spanning >100× "
        "could hardly fail; in σ ours is 0.2–0.43× the thesis's and its set-up is unknown",
    ),
    "gmf-cond-J_thesis": ("consistent (set-up dependent)", "as gmf-cond-J"),
    "gmf-cond-J_p": ("consistent (set-up dependent)", "as gmf-cond-J"),
    "gmf-cond-R_B": (
        "consistent (set-up dependent)",
        "it matched only by switching to λ; σ, the convention the PUMA supports, gives 0.31×",
    ),
    "jp-close-magnitude": (
        "agree (only unit invariance was tested)",
        "J_p's column norms span more than J's; column normalisation lowers its cond by two orders of magnitude",
    ),
    "new-better-conditioned": (
        "partly",
        "the old test compared a scaled J with an unscaled J_p; like for like, and "
        "with the basin and the singular start, the evidence favours the thesis",
    ),
    "puma-standard-better": (
        "partly (blamed early stopping)",
        "early stopping favours the new method, so it does not explain the thesis's sign",
    ),
    "mm-to-inch": (
        "disagree",
        "the claim is not contradicted but not reproduced: the naive loop fails in every "
        "unit, a rank-checked QR step converges in mm",
    ),
}


def _thesis_sections(cfg: ReproduceConfig, rep: Reproduction, say: Callable[[str], None]) -> dict[str, Any]:
    """Sec. 5 proper: GMF, PUMA, condition numbers, precision study (tables into ``rep``)."""
    T, tm = rep.tables, rep.timings
    t0 = time.perf_counter()
    say("sec. 5.1: GMF SR-110 theoretical robot")
    gmf = gmf_study(cfg, say)
    T["gmf_noise_free"], T["gmf_noisy"] = gmf["noise_free"], gmf["noisy"]
    tm["GMF study"], t0 = time.perf_counter() - t0, time.perf_counter()
    say("sec. 5.2: PUMA 560")
    puma = puma_study(cfg, say)
    T["puma_validation_errors"], T["puma_summary"], T["puma_stopping"] = (
        puma["validation"],
        puma["summary"],
        puma["stopping"],
    )
    tm["PUMA study"], t0 = time.perf_counter() - t0, time.perf_counter()
    say("condition numbers")
    T["conditioning"] = conditioning_study(gmf, puma)
    T["conditioning_sensitivity"] = sensitivity_study(cfg, say)
    tm["conditioning"], t0 = time.perf_counter() - t0, time.perf_counter()
    say("precision / scaling / unit study")
    T["precision_study"] = precision_study(cfg, gmf, puma, say)
    tm["precision study"] = time.perf_counter() - t0
    return {"gmf": gmf, "puma": puma}


def _new_studies(
    cfg: ReproduceConfig, rep: Reproduction, say: Callable[[str], None], only: tuple[str, ...] | None = None
) -> None:
    """The claims added by issue 16 (parameter count, multi-start, pose count, tool orientation)."""
    for name in only or tuple(STUDIES):
        t0 = time.perf_counter()
        say(f"study: {name}")
        rep.tables.update(STUDIES[name](cfg, say))
        rep.timings[name] = time.perf_counter() - t0


#: the added studies: name → compute(cfg, progress) returning its tables (also run alone by their scripts)
STUDIES: dict[str, Callable[[ReproduceConfig, Callable[[str], None]], dict[str, pd.DataFrame]]] = {
    "parameter_count": lambda cfg, say: {"parameter_count": parameter_count_study(say)},
    "multistart": lambda cfg, say: {"multistart_study": multistart_study(cfg, say)},
    "pose_count": lambda cfg, say: (lambda df: {"pose_count_study": df, "pose_count_summary": pose_count_summary(df)})(
        pose_count_study(cfg, say)
    ),
    "tool_orientation": lambda cfg, say: {
        "tool_orientation_study": tool_orientation_study(say),
        "tool_orientation_appendix_c": appendix_c_study(say),
    },
}


def _facts_and_claims(rep: Reproduction, parts: dict[str, Any]) -> None:
    gmf_facts(rep, parts["gmf"])
    stopping_facts(rep)
    precision_facts(rep, parts["puma"])
    conditioning_facts(rep, parts["gmf"])
    multistart_facts(rep)
    rep.facts["varpro"] = varpro_checks(parts["puma"])
    rep.claims = (
        parameter_count_claims(rep)
        + multistart_claims(rep)
        + gmf_claims(rep)
        + conditioning_claims(rep)
        + puma_claims(rep)
        + precision_claims(rep)
        + tool_orientation_claims(rep)
        + pose_count_claims(rep)
    )
    order = [
        "2.2",
        "2.3.2",
        "3.2.1.1",
        "3.3",
        "4.2",
        "4.2 / 6",
        "4.3",
        "5.1.1",
        "5.1.2",
        "5.2",
        "5.2 (literal reading)",
        "6",
    ]
    rep.claims.sort(key=lambda c: order.index(c.section) if c.section in order else len(order))
    rep.tables["claims"] = claims_frame(rep.claims)


def _headline(rep: Reproduction) -> list[str]:
    F = rep.facts
    s = rep.tables["puma_summary"].set_index("method")
    nf = rep.tables["gmf_noise_free"].set_index("method")
    methods = [m.label for m in METHOD_SPECS]
    v = s.loc[methods]
    spread = float(v.val_mean_mm.max() - v.val_mean_mm.min())
    d = float(s.loc["standard", "val_mean_mm"] - s.loc["two-step", "val_mean_mm"])
    ms = F["multistart_top"]
    lib_ok = F["prec_lib_unscaled_reached"] == F["prec_lib_unscaled_cells"]
    std_ok = bool(nf.loc["standard", "converged"])
    cond = rep.tables["conditioning"]
    ratios = (
        cond[(cond.robot == "gmf_sr110") & cond.evaluated_at.str.startswith("solution, noise-free")]
        .sigma_over_thesis.dropna()
        .to_numpy()
    )
    return [
        "## Headline",
        "",
        f"* **PUMA 560, real CMM data (sec. 5.2)**: calibrated on the 24 calibration poses and validated on the 23 "
        f"validation poses, {'every method converges and gives' if bool(v.converged.all()) else 'the methods give'} "
        f"a validation error of **{g(v.val_mean_mm.mean())} mm mean, {g(v.val_max_mm.mean())} mm max** (spread of "
        f"the means over the {len(methods)} methods: {g(spread, 2)} mm). The nominal model's error is "
        f"{g(s.loc['nominal', 'val_mean_mm'])} mm mean.",
        f'* The thesis\'s "standard method is less than {t(THESIS["puma_std_better_mm"])} mm better": iterated to '
        f"convergence both methods reach the same minimiser (difference {g(d, 2)} mm). Stopped early they differ by "
        f"the thesis's order — after {F['stop_k_near']} iterations by {g(F['stop_diff_near'], 2)} mm — but in favour "
        f"of **{F['stop_favours']}**, so early stopping does not explain the thesis's sign.",
        f"* **GMF SR-110, theoretical data (sec. 5.1)**: {int(nf.converged.sum())} of {len(nf)} methods recover the "
        f"exact parameters to {below(F['gmf_nf_max_rot_err'], ROUNDING_MM, 2)}° / {below(F['gmf_nf_max_tr_err'], ROUNDING_MM, 2)} mm"
        + (" — including the unscaled standard method, which the thesis says does not converge." if std_ok else ".")
        + " The thesis's GMF condition numbers are **not reproducible**: it gives neither the poses nor the joint "
        f"ranges, and ours (σ convention) are {g(min(ratios), 2)}–{g(max(ratios), 2)}× its values.",
        f"* **The new method's matrices are better conditioned (sec. 6), like for like**: with unit-norm columns "
        f"cond(J_p) = {g(F['puma_J_p_colnorm'], 3)} against cond(J) = {g(F['puma_J_colnorm'])} on the PUMA "
        f"(SDP-optimal: {g(F['puma_J_p_optimal'], 3)} against {g(F['puma_J_optimal'])}); J_p is regular at the "
        f"PUMA's singular nominal start; from {ms['level']} starts two-step reaches the global optimum in "
        f"{ms['share']['two-step']} of runs against {ms['share']['standard-none']} for the standard method, whose "
        "basin "
        + (
            "no column scaling enlarges"
            if ms["scaling_helps_cells"] == 0
            else f"column scaling enlarges (95 % interval of the difference above 0) in only {ms['scaling_helps_cells']} of "
            f"{ms['cells']} robot × level cells"
        )
        + f". But J_p's elements are *not* close in magnitude (column norms spanning "
        f"{g(F['puma_J_p_colratio'], 3)}× on the PUMA).",
        f"* **{'Scaling is not needed' if lib_ok else 'Scaling is sometimes needed'}** by the library's standard "
        f"method: {F['prec_lib_unscaled_reached']} of {F['prec_lib_unscaled_cells']} unscaled runs of the precision "
        f"study reach the least-squares minimum. What breaks a 1995-style Gauss–Newton loop is the PUMA's *singular "
        f"start* without a rank safeguard ({F['prec_naive_fail_puma']} of {F['prec_naive_cells_puma']} naive PUMA "
        f"runs fail — {F['naive_fail_pattern']}); the mm → inch cure is not reproduced.",
        "",
    ]


def _revisions(rep: Reproduction) -> list[str]:
    cl = rep.tables["claims"].set_index("claim_id")
    rows = [
        f"| {cid} | {old} | {cl.loc[cid, 'verdict']} | {why} |"
        for cid, (old, why) in REVISIONS.items()
        if cid in cl.index
    ]
    return (
        [
            "### Verdicts revised after review (issue 16)",
            "",
            "| id | previous verdict | verdict | why |",
            "|---|---|---|---|",
        ]
        + rows
        + [""]
    )


_FILES = (
    ("claims.csv", "the claims table above: claim_id, section, claim, thesis, ours, verdict, why"),
    ("gmf_noise_free.csv", "sec. 5.1.1, one row per method"),
    ("gmf_noisy.csv", "sec. 5.1.2 (uniform ±0.2 mm), one row per method"),
    ("puma_validation_errors.csv", "pose, method, dx_mm, dy_mm, dz_mm, error_mm (measured − predicted)"),
    ("puma_summary.csv", "one row per method (calibration and validation statistics)"),
    ("puma_stopping.csv", "validation error after k iterations"),
    ("figure2_puma_validation.png", "Figure 2, reconstructed (plotted from puma_validation_errors.csv)"),
    ("conditioning.csv", "robot × matrix × evaluation point, thesis value, both conventions, column-norm span"),
    ("conditioning_sensitivity.csv", "GMF condition numbers over M × joint range × seed"),
    ("precision_study.csv", "one row per run of the scaling/precision/unit study"),
    ("parameter_count.csv", "N = 4R + 2P + 3: problem files and generic chains"),
    ("multistart_study.csv", "one row per start × method of the multi-start study"),
    ("multistart_minima.csv", "distinct converged end points per robot"),
    ("pose_count_study.csv", "one row per calibration: robot, poses, val_mean_mm, …"),
    ("pose_count_summary.csv", "mean / median validation error per robot and pose count"),
    ("tool_orientation_study.csv", "the sec. 4.3 tool-orientation step on synthetic data"),
    ("tool_orientation_appendix_c.csv", "the same on Lei's appendix C rotations"),
    ("reproduce_timings.csv", "run time of each part (machine-dependent; not part of the regeneration check)"),
    ("environment.json", "package versions, BLAS kernel and CPU that wrote these files (not compared)"),
)


def report_text(rep: Reproduction) -> str:
    """REPORT.md: headline, the claims table (rendered from ``claims.csv``), then one section per study."""
    cfg = rep.config
    lines = [
        "# Reproduction of Ives (1995), *Robot Calibration without Scaling*",
        "",
        f"Generated by `casadical reproduce{' --quick' if cfg.quick else ''}` ({'quick' if cfg.quick else 'full'} "
        "mode) — every number below is formatted from a value computed by `casadical/studies/`; the only "
        "constants are the thesis's own figures. Re-running the command regenerates this file and the CSV tables "
        "within the reproducibility contract on any CPU (fixed seeds; CSVs at 10 significant digits; check with "
        f"`casadical reproduce --check{' --quick' if cfg.quick else ''}`).",
        "",
    ]
    lines += _headline(rep)
    lines += ["## The thesis's claims, one by one (`claims.csv`)", "", render_claims(rep.tables["claims"]), ""]
    lines += _revisions(rep)
    for render in (
        render_parameter_count,
        render_multistart,
        render_tool_orientation,
        render_gmf,
        render_puma,
        render_conditioning,
        render_precision,
        render_pose_count,
        render_varpro,
    ):
        lines += render(rep)
    lines += [
        "## Files and columns",
        "",
        "Condition numbers are dimensionless: `*_sigma` / `cond_sigma` = σmax/σmin of the matrix, `*_eig` / "
        "`cond_eig` = λmax/λmin of AᵀA. Other columns carry their unit as a suffix (`_mm`, `_mm2`, `_deg`); "
        "`iterations`, `M_poses`, `poses`, `seed`, `pose` are counts/labels.",
        "",
    ]
    lines += [f"* `{n}` — {d}" for n, d in _FILES]
    return "\n".join(lines) + "\n"


def write_report(rep: Reproduction) -> Path:
    """Write ``REPORT.md`` into ``rep.out`` and return its path."""
    return write_text(report_text(rep), rep.out / "REPORT.md")


def _write_tables(rep: Reproduction, o, names) -> None:
    """Every output table in one place (CSV at the stated precision), into the output set ``o``."""
    for name in names:
        write_csv(rep.tables[name], o.path(f"{name}.csv"))
        rep.paths[name] = rep.out / f"{name}.csv"


def reproduce(
    out: str | Path = "results", quick: bool = False, progress: Callable[[str], None] | None = print
) -> Reproduction:
    """Regenerate every table, Figure 2, ``claims.csv`` and ``REPORT.md`` into ``out``.

    Parameters
    ----------
    out : path-like
        Output folder (created if missing).
    quick : bool
        Reduced mode (< 1 min): fewer fresh poses, sensitivity cells, precision-study units, stopping
        iterations, starts and subsets. Writes the same files.
    progress : callable or None
        Receives progress lines; None for silence.

    Returns
    -------
    Reproduction
    """
    from .compare import limit_blas_threads

    limit_blas_threads(1)  # one BLAS thread: the same floating-point results on every run
    say = progress or (lambda s: None)
    cfg = ReproduceConfig.quick_mode() if quick else ReproduceConfig.full()
    rep = Reproduction(cfg, Path(out))
    preflight(rep.out)  # refuse an unusable output folder before minutes of computing
    t_all = time.perf_counter()
    parts = _thesis_sections(cfg, rep, say)
    _new_studies(cfg, rep, say)
    _facts_and_claims(rep, parts)
    rep.timings["total"] = time.perf_counter() - t_all
    with OutputSet(rep.out, command="reproduce", adopt=True) as o:  # all files or none
        _write_tables(rep, o, list(rep.tables))
        rep.paths["figure2"] = rep.out / "figure2_puma_validation.png"
        plot_figure2(pd.read_csv(o.path("puma_validation_errors.csv")), o.path("figure2_puma_validation.png"))
        rep.paths["report"] = o.write_text("REPORT.md", report_text(rep))
        timings = pd.DataFrame({"part": list(rep.timings), "time_s": list(rep.timings.values())})
        rep.paths["timings"] = rep.out / "reproduce_timings.csv"
        write_csv(timings, o.path("reproduce_timings.csv"))
        rep.paths["environment"] = o.write_text("environment.json", environment_json())
    say(f"wrote {len(rep.paths)} files to {rep.out} in {rep.timings['total']:.1f} s")
    return rep


def run_study(
    name: str, out: str | Path = "results", quick: bool = False, progress: Callable[[str], None] | None = print
) -> dict[str, Path]:
    """Run one added study alone (as ``casadical reproduce`` does) and write its CSV tables into ``out``.

    The tables are identical to those :func:`reproduce` writes (same configuration).
    """
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; choose from {', '.join(STUDIES)}")
    from .compare import limit_blas_threads

    limit_blas_threads(1)
    cfg = ReproduceConfig.quick_mode() if quick else ReproduceConfig.full()
    rep = Reproduction(cfg, Path(out))
    preflight(rep.out)
    _new_studies(cfg, rep, progress or (lambda s: None), (name,))
    if name == "multistart":
        multistart_facts(rep)
    with OutputSet(rep.out, command=f"study {name}", adopt=True) as o:
        _write_tables(rep, o, list(rep.tables))
    return rep.paths


def main(argv: list[str] | None = None, study: str | None = None) -> int:
    """``python -m casadical.studies.reproduce [--out DIR] [--quick]`` (or one ``study`` of :data:`STUDIES`)."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        description="Reproduce the results section (sec. 5) of Ives (1995)"
        if study is None
        else f"Run the {study} study of the thesis reproduction"
    )
    ap.add_argument("--out", default="results", help="output folder (default: results)")
    ap.add_argument("--quick", action="store_true", help="reduced run, same files")
    a = ap.parse_args(argv)
    say = lambda line: print(line, file=sys.stderr)  # noqa: E731
    if study is None:
        reproduce(a.out, quick=a.quick, progress=say)
    else:
        for p in run_study(study, a.out, quick=a.quick, progress=say).values():
            print(p)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

"""Condition numbers (sec. 3.2.2, 5.1.1, 5.2, 6): J under four scalings, J_p, R_B; GMF sensitivity to the set-up.

Convention: eq. 3.2 defines cond = λmax/λmin of "the eigenvalues of the
matrix", which for a rectangular matrix can be read as σmax/σmin of the matrix
(σ) or as λmax/λmin of AᵀA = σ² (λ). The thesis's PUMA figures for J_p and R_B
match σ at the nominal start within 1 %, so every comparison with a thesis
figure is made in the σ convention; λ is tabulated for reference.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from ..conditioning import calibration_matrices, column_norm_scaling, condition_numbers
from ..problems import gmf_theoretical
from ..solvers.common import Prepared
from .claims import Claim, verdict
from .common import THESIS, is_singular, optimal_scaling_fn, quiet_prepare
from .config import ReproduceConfig, Reproduction
from .render import g, md_table, t

__all__ = [
    "MATRICES",
    "conditioning_study",
    "sensitivity_study",
    "cond_lookup",
    "conditioning_facts",
    "conditioning_claims",
    "render_conditioning",
]

#: matrix key → description; ``*_optimal`` are SDP-optimal diagonal column scalings
MATRICES = (
    ("J", "J, unscaled (eq. 2.12)"),
    ("J_thesis", "J, translational columns × Σ|t| (sec. 3.2.1.2)"),
    ("J_colnorm", "J, unit-norm columns"),
    ("J_optimal", "J, optimal diagonal column scaling (SDP)"),
    ("J_p", "pseudo-Jacobian J_p (eq. 4.8)"),
    ("J_p_colnorm", "J_p, unit-norm columns"),
    ("J_p_optimal", "J_p, optimal diagonal column scaling (SDP)"),
    ("R_B", "R_B (eq. 4.3)"),
)


def _matrices_at(prep: Prepared, eta_free: np.ndarray) -> dict[str, np.ndarray]:
    mats = calibration_matrices(prep.kin, prep.free_model, eta_free, prep.Q, prep.y)
    out = {{"Jp": "J_p", "RB": "R_B"}.get(k, k): A for k, A in mats.items()}
    out["J_p_colnorm"] = out["J_p"] * column_norm_scaling(out["J_p"])
    return out


def _col_norm_ratio(A: np.ndarray) -> float:
    n = np.linalg.norm(A, axis=0)
    return float(n.max() / n.min()) if n.min() > 0 else float("inf")


def _optimal_cond(A: np.ndarray) -> tuple[float, str]:
    """σ-condition number of ``A`` under the SDP-optimal column scaling, and a note."""
    opt = optimal_scaling_fn()
    if opt is None:  # pragma: no cover - optional
        return float("nan"), "optimal scaling unavailable"
    if is_singular(A):
        return float("inf"), "singular: no scaling makes it regular"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        D, info = opt(A)
    return float(condition_numbers(A * D)["sigma"]), f"SDP {info.get('solver')}, status {info.get('status')}"


def _agreement(sig: float, tv: float, singular: bool) -> tuple[str, float, float, str]:
    """(closest convention, its ratio ours/thesis, σ ratio, agreement class) against a thesis figure."""
    if not np.isfinite(tv):
        return "", float("nan"), float("nan"), ""
    if singular:
        return "n/a", float("nan"), float("nan"), "n/a: singular here"
    rs, re_ = sig / tv, sig**2 / tv
    best, ratio = ("sigma", rs) if abs(math.log(rs)) <= abs(math.log(re_)) else ("eig", re_)
    f = max(ratio, 1 / ratio)
    agree = (
        "within 1 %"
        if f <= 1.01
        else "within 10 %"
        if f <= 1.1
        else "within 2x"
        if f <= 2
        else "same order (within 10x)"
        if f <= 10
        else "no"
    )
    return best, ratio, rs, agree


def _cond_rows(
    robot: str, prep: Prepared, eta_free: np.ndarray, where: str, thesis: dict[str, float], note: str = ""
) -> list[dict]:
    mats = _matrices_at(prep, eta_free)
    rows = []
    for key, descr in MATRICES:
        notes = [note] if note else []
        base = mats["J" if key == "J_optimal" else "J_p" if key == "J_p_optimal" else key]
        sing = is_singular(base)
        if key.endswith("_optimal"):
            sig, extra = _optimal_cond(base)
            notes.append(extra)
            ratio = 1.0
        else:
            sig = float(condition_numbers(base)["sigma"])
            ratio = _col_norm_ratio(base)
        if sing:  # a computed ratio would be rounding noise (and change with any reordering of the arithmetic)
            s = np.linalg.svd(base * column_norm_scaling(base), compute_uv=False)
            notes.append(
                f"exactly singular in exact arithmetic ({int(np.sum(s <= 1e-9 * s[0]))} null direction(s)); "
                "its computed σ ratio is rounding noise, so cond is written as infinite"
            )
            sig = float("inf")
        tv = thesis.get(key, float("nan"))
        best, r_best, r_sig, agree = _agreement(sig, tv, sing)
        rows.append(
            {
                "robot": robot,
                "matrix": key,
                "description": descr,
                "evaluated_at": where,
                "thesis_value": tv,
                "cond_sigma": sig,
                "cond_eig": sig**2 if np.isfinite(sig) else sig,
                "sigma_over_thesis": r_sig,
                "best_convention": best,
                "ours_over_thesis": r_best,
                "agreement": agree,
                "col_norm_ratio": ratio,
                "numerically_singular": sing,
                "note": "; ".join(notes),
            }
        )
    return rows


def conditioning_study(gmf: dict[str, Any], puma: dict[str, Any]) -> pd.DataFrame:
    """Condition numbers of J (4 scalings), J_p (3) and R_B: GMF and PUMA, at the start and the solution.

    ``cond_sigma`` is σmax/σmin of the matrix, ``cond_eig`` λmax/λmin of its
    normal matrix AᵀA (= cond_sigma²); ``col_norm_ratio`` the largest over the
    smallest column norm (how far the matrix's elements are from one magnitude).

    Returns
    -------
    DataFrame
        One row per robot × matrix × evaluation point (``conditioning.csv``).
    """
    g_, gn = gmf["clean"], gmf["noisy_problem"]
    setup = f"M = {g_.data.M}, joints uniform in ±{gmf['range_half']:g}°"
    prep = quiet_prepare(g_.model, g_.data)
    prep_n = quiet_prepare(gn.model, gn.data)
    pu = puma["problem"]
    prep_p = quiet_prepare(pu.model, pu.data)
    th_g, th_p = THESIS["gmf_cond"], THESIS["puma_cond"]
    rows = (
        _cond_rows("gmf_sr110", prep, prep.eta0, "start: perturbed B.2 model", th_g, setup)
        + _cond_rows(
            "gmf_sr110", prep, gmf["results_clean"]["two-step"].eta[prep.free], "solution, noise-free data", th_g, setup
        )
        + _cond_rows(
            "gmf_sr110",
            prep_n,
            gmf["results_noisy"]["two-step"].eta[prep_n.free],
            f"solution, data with ±{gmf['noise_mm']:g} mm error",
            th_g,
            setup,
        )
        + _cond_rows("puma560", prep_p, prep_p.eta0, "start: nominal B.3 model", th_p, "24 calibration poses")
        + _cond_rows(
            "puma560", prep_p, puma["results"]["two-step"].eta[prep_p.free], "solution", th_p, "24 calibration poses"
        )
    )
    return pd.DataFrame(rows)


def sensitivity_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> pd.DataFrame:
    """GMF condition numbers over poses M × joint range × seed, at the start and at the truth.

    The noise-free solution equals the truth, so "solution" values need no
    solve. Columns ``<matrix>_sigma`` are σmax/σmin, ``<matrix>_eig`` λmax/λmin of AᵀA.

    Returns
    -------
    DataFrame
        ``conditioning_sensitivity.csv``.
    """
    rows = []
    for M, half, seed in itertools.product(cfg.sens_M, cfg.sens_range_deg, cfg.sens_seeds):
        progress(f"  sensitivity M={M} ±{half:g}° seed={seed}")
        p = gmf_theoretical(M, seed, 0.0, joint_range_deg=(-half, half))
        prep = quiet_prepare(p.model, p.data)
        assert p.eta_true is not None  # a simulated problem: the truth is known
        for where, eta in (("start", prep.eta0), ("solution", p.eta_true[prep.free])):
            mats = _matrices_at(prep, eta)
            row: dict[str, Any] = {"M_poses": M, "joint_range_deg": half, "seed": seed, "evaluated_at": where}
            for key in ("J", "J_thesis", "J_p", "R_B"):
                s = float(condition_numbers(mats[key])["sigma"])
                row[f"{key}_sigma"], row[f"{key}_eig"] = s, s * s
            rows.append(row)
    return pd.DataFrame(rows)


def cond_lookup(cond: pd.DataFrame, robot: str, matrix: str, where_prefix: str) -> pd.Series:
    """The row of ``conditioning.csv`` for a robot, matrix and evaluation point (by prefix)."""
    sel = cond[(cond.robot == robot) & (cond.matrix == matrix) & cond.evaluated_at.str.startswith(where_prefix)]
    return sel.iloc[0]


def _sensitivity_facts(rep: Reproduction, n_par: int) -> None:
    F, sens = rep.facts, rep.tables["conditioning_sensitivity"]
    st = sens[sens.evaluated_at == "start"]
    cols = ["J_sigma", "J_thesis_sigma", "J_p_sigma", "R_B_sigma", "J_eig"]
    ss = st.groupby(["M_poses", "joint_range_deg"], sort=True)[cols].median().reset_index()
    th = THESIS["gmf_cond"]
    mk = ("J", "J_thesis", "J_p", "R_B")
    score = sum(np.log(ss[f"{k}_sigma"] / th[k]) ** 2 for k in mk)  # closest cell: exploration only
    F["sens_summary"] = ss
    F["sens_best"] = ss.iloc[int(np.argmin(score.to_numpy()))]
    F["sens_rng_sig"] = {k: (float(sens[f"{k}_sigma"].min()), float(sens[f"{k}_sigma"].max())) for k in mk}
    F["sens_inside_sig"] = [k for k, (lo, hi) in F["sens_rng_sig"].items() if lo <= th[k] <= hi]
    F["sens_n_min"] = -(-n_par // 3)
    F["sens_n_par"] = n_par


def conditioning_facts(rep: Reproduction, gmf: dict[str, Any]) -> None:
    """Condition-number summaries used by claims and text (into ``rep.facts``)."""
    F, cond = rep.facts, rep.tables["conditioning"]
    _sensitivity_facts(rep, int(gmf["clean"].model.n_params))
    F["gmf_cond_J_start_sigma"] = float(cond_lookup(cond, "gmf_sr110", "J", "start").cond_sigma)
    sol = {"gmf": ("gmf_sr110", "solution, noise-free"), "puma": ("puma560", "solution")}
    for rob, (robot, where) in sol.items():
        for key, _ in MATRICES:
            r = cond_lookup(cond, robot, key, where)
            F[f"{rob}_{key}"] = float(r.cond_sigma)
            F[f"{rob}_{key}_colratio"] = float(r.col_norm_ratio)
    rel = []
    for key in ("J", "J_thesis", "J_p", "R_B"):
        a = cond_lookup(cond, "gmf_sr110", key, "solution, noise-free").cond_sigma
        b = cond_lookup(cond, "gmf_sr110", key, "solution, data with").cond_sigma
        rel.append(abs(b - a) / a)
    F["gmf_cond_noise_rel_change"] = float(max(rel))
    jp0 = cond_lookup(cond, "puma560", "J_p", "start")
    F["puma_Jp_start_sigma"] = float(jp0.cond_sigma)
    F["puma_Jp_start_regular"] = not bool(jp0.numerically_singular)
    F["puma_J_start_singular"] = bool(cond_lookup(cond, "puma560", "J", "start").numerically_singular)


def _gmf_cond_claims(rep: Reproduction) -> list[Claim]:
    F, cfg, cond = rep.facts, rep.config, rep.tables["conditioning"]
    lo, hi = F["sens_rng_sig"]["J"]
    out = []
    for key, name in (
        ("J", 'J ("modified Jacobian")'),
        ("J_thesis", "J after scaling (sec. 3.2.1)"),
        ("J_p", "J_p"),
        ("R_B", "R_B"),
    ):
        r = cond_lookup(cond, "gmf_sr110", key, "solution, noise-free")
        ok = abs(math.log(r.sigma_over_thesis)) <= math.log(1.1)
        out.append(
            Claim(
                f"gmf-cond-{key}",
                "5.1.1",
                f"GMF cond of {name}",
                t(THESIS["gmf_cond"][key]),
                f"σ {g(r.cond_sigma)} (λ {g(r.cond_eig)}) at the solution, M = {cfg.gmf_M}, ±{g(F['gmf_range_half'])}°; "
                f"σ/thesis = {g(r.sigma_over_thesis, 2)}",
                "agree" if ok else "not reproducible: set-up unknown",
                f"the thesis gives neither M nor the joint ranges; in the σ convention (which the PUMA match supports) ours "
                f"is {g(r.sigma_over_thesis, 2)}× the thesis's, and our M × range grid spans {g(hi / lo, 3)}× for J, so "
                "it is context, not a test",
            )
        )
    return out


def _puma_cond_claims(rep: Reproduction) -> list[Claim]:
    cond, F = rep.tables["conditioning"], rep.facts
    out = []
    for key in ("J", "J_p", "R_B"):
        r0, r1 = cond_lookup(cond, "puma560", key, "start"), cond_lookup(cond, "puma560", key, "solution")
        if key == "J":
            out.append(
                Claim(
                    "puma-cond-J",
                    "5.2",
                    "PUMA cond(J)",
                    t(THESIS["puma_cond"][key]),
                    f"singular at the nominal start; at the solution σ {g(r1.cond_sigma)}, λ {g(r1.cond_eig)}",
                    "disagree",
                    f"J is exactly singular at the nominal start ({F['puma_null']}), so any finite value "
                    "is rounding; at the solution neither convention matches",
                )
            )
            continue
        ok = r0.agreement in ("within 1 %", "within 10 %")
        out.append(
            Claim(
                f"puma-cond-{key}",
                "5.2",
                f"PUMA cond({key})",
                t(THESIS["puma_cond"][key]),
                f"start σ {g(r0.cond_sigma, 5)}, solution σ {g(r1.cond_sigma, 4)} (λ {g(r1.cond_eig)})",
                verdict(ok, partly=r1.agreement in ("within 1 %", "within 10 %", "within 2x")),
                f"matches the σ convention evaluated at the nominal start ({r0.agreement})",
            )
        )
    return out


def _jp_claims(rep: Reproduction) -> list[Claim]:
    F = rep.facts
    inv = F["unit_invariance"]
    cJs = list(inv.iloc[0]["by_unit"].values())
    sp_jp, sp_rb = float(inv.cond_Jp_sigma_rel_spread.max()), float(inv.cond_RB_sigma_rel_spread.max())
    mag_false = F["puma_J_p_colratio"] >= F["puma_J_colratio"] or F["puma_J_p"] / F["puma_J_p_colnorm"] > 10
    return [
        Claim(
            "jp-one-unit",
            "4.2 / 6",
            "J_p's elements all have the same dimensional ratio (hence no scaling)",
            "one unit in J_p",
            f"cond(J_p) relative spread over length units {g(sp_jp, 2)}, cond(R_B) {g(sp_rb, 2)}; cond(J) varies "
            f"{g(min(cJs))}–{g(max(cJs))}",
            verdict(sp_jp < 1e-6 and sp_rb < 1e-6),
            "every column of J_p is a length per radian; R_B is dimensionless",
        ),
        Claim(
            "jp-close-magnitude",
            "4.2",
            "J_p will have elements that are close in magnitude",
            "close in magnitude",
            f"column norms of J_p span {g(F['puma_J_p_colratio'], 3)}× on the PUMA (J: "
            f"{g(F['puma_J_colratio'], 3)}×), {g(F['gmf_J_p_colratio'], 3)}× on the GMF (J: "
            f"{g(F['gmf_J_colratio'], 3)}×); unit-norm columns take cond(J_p) {g(F['puma_J_p'])} → "
            f"{g(F['puma_J_p_colnorm'], 3)} (GMF {g(F['gmf_J_p'], 3)} → {g(F['gmf_J_p_colnorm'], 3)})",
            verdict(not mag_false),
            "one unit is not one magnitude: a rotation near the tool moves the tool point far less than one near "
            "the base, so J_p still needs (and profits from) column scaling",
        ),
    ]


def _better_claim(rep: Reproduction) -> Claim:
    F = rep.facts
    ms = F.get("multistart_top", {})
    ratios = [F[f"{r}_J_colnorm"] / F[f"{r}_J_p_colnorm"] for r in ("gmf", "puma")] + [
        F[f"{r}_J_optimal"] / F[f"{r}_J_p_optimal"] for r in ("gmf", "puma")
    ]
    basin = (
        f"; from {ms['level']} starts two-step reaches the global optimum in {ms['share']['two-step']} of "
        f"runs, the standard method in {ms['share']['standard-none']} (scaled: at most "
        f"{ms['standard_scaled_max_share']}; scaling enlarges its basin, with the 95 % interval of the "
        f"difference above 0, in {ms['scaling_helps_cells']} of {ms['cells']} robot × level cells)"
        if ms
        else ""
    )
    ok = min(ratios) > 2 and F["puma_Jp_start_regular"]
    return Claim(
        "new-better-conditioned",
        "6",
        "the new method's matrices are much better conditioned than the standard method's",
        "much better",
        f"unscaled cond(J)/cond(J_p) = {g(F['gmf_J'] / F['gmf_J_p'], 3)} (GMF), {g(F['puma_J'] / F['puma_J_p'], 3)} "
        f"(PUMA); like for like, unit-norm columns: J_p {g(F['puma_J_p_colnorm'], 3)} vs J "
        f"{g(F['puma_J_colnorm'])} (PUMA), {g(F['gmf_J_p_colnorm'], 3)} vs {g(F['gmf_J_colnorm'], 3)} (GMF); "
        f"SDP-optimal: {g(F['puma_J_p_optimal'], 3)} vs {g(F['puma_J_optimal'])} (PUMA), "
        f"{g(F['gmf_J_p_optimal'], 3)} vs {g(F['gmf_J_optimal'], 3)} (GMF); at the PUMA's singular start J_p is "
        f"regular (σ {g(F['puma_Jp_start_sigma'])}){basin}",
        verdict(ok, partly=min(ratios) > 1),
        f"like for like J_p is {g(min(ratios), 2)}–{g(max(ratios), 3)}× better conditioned and regular where J is "
        "singular; the unscaled ratio overstates the gain on the GMF",
    )


def conditioning_claims(rep: Reproduction) -> list[Claim]:
    """Claims about condition numbers (sec. 4.2, 5.1, 5.2, 6)."""
    rel = rep.facts["gmf_cond_noise_rel_change"]
    noise = Claim(
        "gmf-cond-noise",
        "5.1.2",
        "the condition numbers are the same as without error",
        "same",
        f"largest relative change at the solution {g(rel, 2)}",
        verdict(rel < 0.01, partly=rel < 0.1),
        "the matrices depend on the parameters, which move by the noise-induced error only",
    )
    return _gmf_cond_claims(rep) + [noise] + _puma_cond_claims(rep) + _jp_claims(rep) + [_better_claim(rep)]


def _cond_text(rep: Reproduction) -> str:
    F, cfg, cond = rep.facts, rep.config, rep.tables["conditioning"]
    L = lambda m, w, r="puma560": cond_lookup(cond, r, m, w)  # noqa: E731
    pJs, pJp0, pRB0, pJ1 = L("J", "start"), L("J_p", "start"), L("R_B", "start"), L("J", "solution")
    start_match = all(L(k, "start").agreement == "within 1 %" for k in ("J_p", "R_B"))
    txt = (
        f"PUMA: the thesis's cond(J_p) = {t(THESIS['puma_cond']['J_p'])} and cond(R_B) = "
        f"{t(THESIS['puma_cond']['R_B'])} {'are' if start_match else 'compare with'} our σ-convention values "
        f"**at the nominal start** ({g(pJp0.cond_sigma, 6)} and {g(pRB0.cond_sigma, 3)}; at the solution "
        f"{g(F['puma_J_p'])} and {g(F['puma_R_B'], 3)})"
        + (
            ", so the thesis apparently evaluated them at the start (its first iteration) and took σmax/σmin — "
            "the convention we use for every comparison with a thesis figure"
            if start_match
            else ""
        )
        + ". At that start J is exactly singular (its smallest singular value is at rounding level; we write "
        f"cond = {g(pJs.cond_sigma)}), so the thesis's cond(J) = {t(THESIS['puma_cond']['J'])} cannot be reproduced: it is whatever "
        f"finite number the 1995 arithmetic produced; at the solution cond(J) is {g(pJ1.cond_sigma)} (σ). "
        f"GMF (at the solution, M = {cfg.gmf_M}, ±{g(F['gmf_range_half'])}°): cond(R_B) {g(F['gmf_R_B'])} < "
        f"cond(J_p) {g(F['gmf_J_p'])} < cond(J) {g(F['gmf_J'])} (σ), the ordering the thesis reports, at "
        f"{g(F['gmf_J'] / THESIS['gmf_cond']['J'], 2)}–{g(F['gmf_J_p'] / THESIS['gmf_cond']['J_p'], 2)}× its "
        "values (next section)."
    )
    txt += (
        f" Like for like: with unit-norm columns cond(J) is {g(F['gmf_J_colnorm'])} (GMF) and "
        f"{g(F['puma_J_colnorm'])} (PUMA) against cond(J_p) {g(F['gmf_J_p_colnorm'])} and "
        f"{g(F['puma_J_p_colnorm'])}; with the SDP-optimal diagonal scaling {g(F['gmf_J_optimal'])} and "
        f"{g(F['puma_J_optimal'])} against {g(F['gmf_J_p_optimal'])} and {g(F['puma_J_p_optimal'])}. J_p's "
        f"column norms span {g(F['puma_J_p_colratio'], 3)}× on the PUMA (J's {g(F['puma_J_colratio'], 3)}×): "
        "its elements share a unit, not a magnitude."
    )
    gJo = L("J_optimal", "solution, noise-free", "gmf_sr110")
    r_opt = float(gJo.cond_eig) / THESIS["gmf_cond"]["J_thesis"]
    if abs(r_opt - 1) < 0.01:
        txt += (
            f" Curiously, the λ ratio of the optimally scaled GMF J, {g(gJo.cond_eig, 5)}, equals the thesis's "
            f"scaled-J figure {t(THESIS['gmf_cond']['J_thesis'])} to {g(abs(r_opt - 1) * 100, 2)} %; since the "
            "thesis's other figures are σ ratios, its pose set is unknown and its scaling is the Σ|t| rule, we "
            "take this for a coincidence."
        )
    return txt


def _sens_text(rep: Reproduction) -> str:
    F = rep.facts
    rs, best = F["sens_rng_sig"], F["sens_best"]
    span = {k: rs[k][1] / rs[k][0] for k in rs}
    return (
        f"Over the whole grid ({len(rep.tables['conditioning_sensitivity'])} evaluations) the σ-convention values "
        f"span J {g(rs['J'][0])}–{g(rs['J'][1])} ({g(span['J'], 3)}×), J thesis-scaled {g(rs['J_thesis'][0])}–"
        f"{g(rs['J_thesis'][1])} ({g(span['J_thesis'], 3)}×), J_p {g(rs['J_p'][0])}–{g(rs['J_p'][1])} "
        f"({g(span['J_p'], 3)}×), R_B {g(rs['R_B'][0])}–{g(rs['R_B'][1])} ({g(span['R_B'], 3)}×); the thesis's "
        f"values lie inside the ranges of {', '.join(F['sens_inside_sig']) or 'none'} — which ranges this wide "
        "can hardly fail to do, so this is context, not a test. The grid cell closest to all four thesis values at "
        f"once (least squares in log σ) is M = {int(best.M_poses)}, ±{g(best.joint_range_deg)}°: J "
        f"{g(best.J_sigma)}, J scaled {g(best.J_thesis_sigma)}, J_p {g(best.J_p_sigma)}, R_B {g(best.R_B_sigma)}. "
        f"The values fall with M (the minimum is M = {F['sens_n_min']} for {F['sens_n_par']} parameters and 3 "
        "equations per pose) and with wider joint ranges. Without the thesis's joint angles its GMF figures cannot "
        "be reproduced: verdict *not reproducible: set-up unknown*."
    )


def render_conditioning(rep: Reproduction) -> list[str]:
    """The condition-number section of REPORT.md (lines)."""
    cond, cfg = rep.tables["conditioning"], rep.config
    shown = cond[np.isfinite(cond.thesis_value.to_numpy(float)) | cond.matrix.str.contains("colnorm|optimal")]
    dash = lambda v: v or "—"  # noqa: E731
    return [
        "## Condition numbers (`conditioning.csv`, `conditioning_sensitivity.csv`)",
        "",
        'Eq. 3.2 defines cond = λmax/λmin of "the eigenvalues of the matrix"; for a rectangular matrix that is '
        "σ = σmax/σmin of the matrix or λ = λmax/λmin of AᵀA = σ². The thesis's PUMA figures for J_p and R_B match σ "
        "(below), so **every comparison with a thesis figure uses σ**; λ is given for reference. *σ/thesis* is our "
        "σ value over the thesis's; *col. norm span* is the largest over the smallest column norm.",
        "",
        md_table(
            shown,
            [
                "robot",
                "matrix",
                "evaluated_at",
                "thesis_value",
                "cond_sigma",
                "cond_eig",
                "sigma_over_thesis",
                "agreement",
                "col_norm_ratio",
            ],
            [
                "robot",
                "matrix",
                "evaluated at",
                "thesis",
                "ours σ",
                "ours λ",
                "σ/thesis",
                "agreement",
                "col. norm span",
            ],
            fmt={
                "thesis_value": lambda v: t(v) if np.isfinite(v) else "—",
                "sigma_over_thesis": lambda v: g(v, 3) if np.isfinite(v) else "—",
                "agreement": dash,
            },
        ),
        "",
        _cond_text(rep),
        "",
        "### Sensitivity of the GMF numbers to M and the joint range",
        "",
        f"Median over seeds {', '.join(str(s) for s in cfg.sens_seeds)} of σ-convention condition numbers at the "
        "*start* (perturbed B.2 model); the thesis's figures are "
        + ", ".join(f"{k} {t(v)}" for k, v in THESIS["gmf_cond"].items())
        + ". "
        "This grid is exploration, not tuning: the main GMF case above keeps the library default.",
        "",
        md_table(
            rep.facts["sens_summary"],
            ["M_poses", "joint_range_deg", "J_sigma", "J_thesis_sigma", "J_p_sigma", "R_B_sigma", "J_eig"],
            ["M", "range ± (°)", "J σ", "J thesis-scaled σ", "J_p σ", "R_B σ", "J λ"],
            fmt={"M_poses": lambda v: str(int(v)), "joint_range_deg": lambda v: g(v)},
        ),
        "",
        _sens_text(rep),
        "",
    ]

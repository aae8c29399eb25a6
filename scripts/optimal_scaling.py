"""Optimal column scaling of the calibration Jacobian versus simple rules.

For the GMF SR-110 (theoretical data of sec. 5.1: ``gmf_theoretical()``,
30 poses, seed 0, no noise) and the PUMA 560 (problems/puma560,
calibration.csv), J is evaluated at the two-step solution and we compute
the condition number of

* J unscaled, thesis-scaled (translational columns × Σ|t|), column-normalised
  and optimally scaled (SDP, :func:`casadical.conditioning.optimal_scaling`);
* J with one characteristic length L for all translations (rotational
  columns × 1, translational × L) for L = Σ|t| (the thesis), the mean link
  length, the RMS tool distance from the base, the L equivalent to the
  optimal D (ratio of geometric means) and the best single L (1-D search);
* J_p (eq. 4.8) unscaled, column-normalised and optimally scaled, and R_B.

Both conventions are written: σmax/σmin and λmax/λmin (= σ ratio²). The
thesis's figures are compared in the σ convention: its PUMA cond(J_p) and
cond(R_B) match σmax/σmin at the nominal start within 1 % (results/REPORT.md,
"Condition numbers"). Outputs:

* results/optimal_scaling.csv — one row per (robot, matrix, scaling);
* results/optimal_scaling_factors.csv — the optimal and column-norm factors
  per parameter and their group summaries;
* results/optimal_scaling.md — report-ready prose, every number computed here.

Column suffix ``_1`` marks a dimensionless quantity, ``_mm`` millimetres.

Run: ``python scripts/optimal_scaling.py`` (about 10 s).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from casadical.conditioning import (  # noqa: E402
    best_characteristic_length,
    characteristic_length_scaling,
    characteristic_lengths,
    column_norm_scaling,
    condition_numbers,
    optimal_scaling,
    pseudo_jacobian,
    scaling_summary,
    thesis_scaling,
)
from casadical.kinematics import Kinematics  # noqa: E402
from casadical.problems import gmf_theoretical, puma560  # noqa: E402
from casadical.solvers import calibrate  # noqa: E402

RESULTS = ROOT / "results"
#: a rule "comes close" when its cond (σ ratio) is within this factor of the optimum
CLOSE_FACTOR = 1.5

#: condition numbers printed in the thesis (sec. 5.1.1 and 5.2), for comparison only
THESIS_REPORTED = {
    "gmf_sr110": {"J": 64869.6, "J_thesis": 235.09, "Jp": 55.12, "RB": 14.69},
    "puma560": {"J": 2.788e9, "Jp": 1606.0, "RB": 8.0},
}

RULE_TEXT = {
    "thesis_sum_abs_t": "Σ|t| (the thesis, sec. 3.2.1.2)",
    "mean_link_length": "mean link length",
    "rms_tool_distance": "RMS tool distance from the base",
    "optimal_equivalent": "ratio of the geometric means of the optimal factors",
    "best_single_L": "best single L (1-D search)",
}


def analyse(name: str, model, meas) -> tuple[list[dict], list[dict], dict]:
    """Condition numbers and scale factors of one robot at its two-step solution."""
    res = calibrate(model, meas, method="two-step")
    if not res.success:
        raise RuntimeError(f"{name}: two-step calibration failed: {res.message}")
    eta = res.eta
    kin = Kinematics(model)
    Q = meas.q_internal(model)
    p, J = kin.jacobian_batch(eta, Q)
    r, t = model.split(eta)
    Jp, RB, _ = pseudo_jacobian(kin, r, t, Q)
    D_opt, info = optimal_scaling(J)
    if info["singular"]:
        raise RuntimeError(f"{name}: J singular at the solution: {info['message']}")
    Dp_opt, info_p = optimal_scaling(Jp)
    summ = scaling_summary(D_opt, model)
    Ls = characteristic_lengths(model, eta, p.reshape(-1, 3))
    Ls["optimal_equivalent"] = summ["L_equivalent_mm"]
    L_best, _ = best_characteristic_length(J, model)
    Ls["best_single_L"] = L_best

    rows: list[dict] = []

    def add(matrix: str, scaling: str, A: np.ndarray, L: float = float("nan"), ref: float | None = None) -> None:
        c = condition_numbers(A)
        rows.append(
            {
                "robot": name,
                "matrix": matrix,
                "scaling": scaling,
                "L_mm": L,
                "cond_sigma_1": c["sigma"],
                "cond_eig_1": c["eig"],
                "ratio_to_optimal_sigma_1": c["sigma"] / ref if ref else float("nan"),
                "thesis_reported_cond_1": THESIS_REPORTED.get(name, {}).get(
                    {"none": matrix, "thesis_sum_abs_t": f"{matrix}_thesis"}.get(scaling, "-"), float("nan")
                ),
            }
        )

    c_opt = condition_numbers(J * D_opt)["sigma"]
    add("J", "none", J, ref=c_opt)
    add("J", "column_norm", J * column_norm_scaling(J), ref=c_opt)
    for key in ("thesis_sum_abs_t", "mean_link_length", "rms_tool_distance", "optimal_equivalent", "best_single_L"):
        L = Ls[key]
        D = thesis_scaling(model, eta) if key == "thesis_sum_abs_t" else characteristic_length_scaling(model, L)
        add("J", key, J * D, L, ref=c_opt)
    add("J", "optimal_sdp", J * D_opt, ref=c_opt)
    cp_opt = condition_numbers(Jp * Dp_opt)["sigma"]
    add("Jp", "none", Jp, ref=cp_opt)
    add("Jp", "column_norm", Jp * column_norm_scaling(Jp), ref=cp_opt)
    add("Jp", "optimal_sdp", Jp * Dp_opt, ref=cp_opt)
    add("RB", "none", RB)

    # scale factors, normalised so that the geometric mean over rotational columns is 1
    g_r = summ["geomean_rot"]
    d_cn = column_norm_scaling(J)
    g_cn = np.exp(np.mean(np.log(d_cn[model.rot_index])))
    facs = []
    for i, e in enumerate(model.parameters):
        facs.append(
            {
                "robot": name,
                "parameter": e.name,
                "kind": "rotation" if e.kind == "R" else "translation",
                "unit": "1" if e.kind == "R" else "mm",
                "optimal_factor": D_opt[i] / g_r,
                "column_norm_factor": d_cn[i] / g_cn,
            }
        )
    Dt = D_opt[model.trans_index] / g_r
    Dr = D_opt[model.rot_index] / g_r
    for label, val, unit in (
        ("geomean_rot", 1.0, "1"),
        ("geomean_trans", summ["L_equivalent_mm"], "mm"),
        ("min_trans", float(Dt.min()), "mm"),
        ("max_trans", float(Dt.max()), "mm"),
        ("min_rot", float(Dr.min()), "1"),
        ("max_rot", float(Dr.max()), "1"),
    ):
        cn_vals = {
            "geomean_rot": 1.0,
            "geomean_trans": float(np.exp(np.mean(np.log(d_cn[model.trans_index] / g_cn)))),
            "min_trans": float((d_cn[model.trans_index] / g_cn).min()),
            "max_trans": float((d_cn[model.trans_index] / g_cn).max()),
            "min_rot": float((d_cn[model.rot_index] / g_cn).min()),
            "max_rot": float((d_cn[model.rot_index] / g_cn).max()),
        }
        facs.append(
            {
                "robot": name,
                "parameter": f"summary:{label}",
                "kind": "summary",
                "unit": unit,
                "optimal_factor": val,
                "column_norm_factor": cn_vals[label],
            }
        )
    tn = np.linalg.norm(J[:, model.trans_index], axis=0)
    rn = np.linalg.norm(J[:, model.rot_index], axis=0) / np.sqrt(meas.M)
    meta = {
        "trans_norms_equal": bool(np.allclose(tn, np.sqrt(meas.M), rtol=1e-9)),
        "lever_range": (float(rn.min()), float(rn.max())),
        "name": name,
        "M": meas.M,
        "N": model.n_params,
        "n_rot": model.n_rot,
        "n_trans": model.n_trans,
        "iterations": res.iterations,
        "info": info,
        "info_p": info_p,
        "Ls": Ls,
        "summ": summ,
        "Dt_range": (float(Dt.min()), float(Dt.max())),
        "Dr_range": (float(Dr.min()), float(Dr.max())),
    }
    return rows, facs, meta


def _g(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}g}"


def write_markdown(df: pd.DataFrame, metas: list[dict], path: Path) -> None:
    """Report-ready prose from the computed numbers."""
    out = [
        "# Optimal scaling of the calibration Jacobian",
        "",
        "Written by `scripts/optimal_scaling.py`; every number below is computed by that script.",
        "",
        'The thesis leaves "a general relation for the optimal scale factor" as further research '
        "(sec. 6). With a diagonal column scaling D the best achievable condition number of J·diag(D) "
        "is the optimum of a small semidefinite program (minimise s subject to I ⪯ R diag(w) Rᵀ ⪯ s·I, "
        "w = D², R from a QR of J), which we solve with Clarabel through cvxpy. Condition numbers are "
        'σmax/σmin of the matrix ("σ"); λmax/λmin of the normal matrix is its square ("λ"). The '
        "thesis's figures are σ ratios: its PUMA cond(J_p) and cond(R_B) match σ at the nominal start within "
        "1 % (`REPORT.md`, *Condition numbers*). J is evaluated at the two-step solution.",
        "",
    ]
    for meta in metas:
        name = meta["name"]
        d = df[df.robot == name].set_index(["matrix", "scaling"])
        c = lambda m, s: float(d.loc[(m, s), "cond_sigma_1"])  # noqa: E731
        ce = lambda m, s: float(d.loc[(m, s), "cond_eig_1"])  # noqa: E731
        Ls = meta["Ls"]
        copt = c("J", "optimal_sdp")
        title = (
            "GMF SR-110 (theoretical data, sec. 5.1)"
            if name.startswith("gmf")
            else "PUMA 560 (Lei's CMM data, calibration half)"
        )
        out += [
            f"## {title}",
            "",
            f"{meta['M']} poses, {meta['N']} parameters ({meta['n_rot']} rotational, {meta['n_trans']} "
            f"translational); two-step solution in {meta['iterations']} iterations.",
            "",
            "| matrix | scaling | L (mm) | cond σ | cond λ | σ / optimal |",
            "|---|---|---|---|---|---|",
        ]
        for (m, s), row in d.iterrows():
            L = "" if not np.isfinite(row.L_mm) else _g(row.L_mm)
            rat = "" if not np.isfinite(row.ratio_to_optimal_sigma_1) else f"{row.ratio_to_optimal_sigma_1:.3g}"
            out.append(f"| {m} | {s} | {L} | {_g(row.cond_sigma_1)} | {_g(row.cond_eig_1)} | {rat} |")
        out.append("")
        th = THESIS_REPORTED.get(name, {})
        if th:
            where = (
                "its own, unknown pose set"
                if name.startswith("gmf")
                else "J_p and R_B at the nominal start, not at this solution"
            )
            out.append(
                f"For comparison the thesis prints (σ convention; {where}): "
                + ", ".join(f"{k} {v:g}" for k, v in th.items())
                + "."
            )
            out.append("")
        # verdict on the simple rules
        rules = ["thesis_sum_abs_t", "mean_link_length", "rms_tool_distance"]
        close = [k for k in rules if c("J", k) <= CLOSE_FACTOR * copt]
        best_rule = min(rules, key=lambda k: c("J", k))
        sent = [
            f"Optimal scaling brings cond(J) from {_g(c('J', 'none'))} to {_g(copt)} (σ; λ: "
            f"{_g(ce('J', 'none'))} → {_g(ce('J', 'optimal_sdp'))}). Column normalisation alone gives "
            f"{_g(c('J', 'column_norm'))}, {c('J', 'column_norm') / copt:.3g}× the optimum (van der Sluis "
            f"bounds this factor by √N = {np.sqrt(meta['N']):.3g})."
        ]
        s = meta["summ"]
        sent.append(
            f"The optimal factors, normalised to a geometric mean of 1 over the rotational columns, "
            f"have a geometric mean of {_g(s['L_equivalent_mm'])} mm over the translational columns: "
            f"that ratio is the characteristic length of the optimum. Individually the translational "
            f"factors range over {_g(meta['Dt_range'][0])}–{_g(meta['Dt_range'][1])} mm and the "
            f"rotational ones over {_g(meta['Dr_range'][0])}–{_g(meta['Dr_range'][1])}."
        )
        sent.append(
            f"One characteristic length for all translations (rotational columns × 1, translational × L) "
            f"reaches at best cond {_g(c('J', 'best_single_L'))} (L = {_g(Ls['best_single_L'])} mm), "
            f"{c('J', 'best_single_L') / copt:.3g}× the optimum; using the L equivalent to the optimal "
            f"factors gives {_g(c('J', 'optimal_equivalent'))}."
        )
        rule_txt = "; ".join(
            f"{RULE_TEXT[k]}, L = {_g(Ls[k])} mm: {_g(c('J', k))} ({c('J', k) / copt:.3g}× optimal)" for k in rules
        )
        sent.append(f"The simple rules give: {rule_txt}.")
        if close:
            sent.append(
                f"So {', '.join(RULE_TEXT[k] for k in close)} come{'s' if len(close) == 1 else ''} "
                f"within a factor {CLOSE_FACTOR:g} of the optimum."
            )
        else:
            sent.append(
                f"None of these rules comes within a factor {CLOSE_FACTOR:g} of the optimum; the best of "
                f"them is {RULE_TEXT[best_rule]} ({c('J', best_rule) / copt:.3g}× optimal), while "
                f"per-column normalisation ({c('J', 'column_norm') / copt:.3g}×) does far better than any "
                f"single L."
            )
        if meta["trans_norms_equal"]:
            lo, hi = meta["lever_range"]
            sent.append(
                f"Every translational column of J has norm √M = {np.sqrt(meta['M']):.4g} (at each pose "
                f"it is a column of a rotation matrix), so column normalisation scales all translations "
                f"alike and each rotational column by its own RMS lever arm (column norm / √M, here "
                f"{_g(lo)}–{_g(hi)} mm). Its advantage over any single L therefore comes from treating "
                f"the rotations individually: a rotation near the tool moves the tool point much less "
                f"than one near the base."
            )
        sent.append(
            f"The two-step matrices need no scaling to be far better conditioned than unscaled J: "
            f"cond(J_p) = {_g(c('Jp', 'none'))} and cond(R_B) = {_g(c('RB', 'none'))} (σ); J_p's columns "
            f"share one unit (mm/rad), yet normalising them still lowers its cond to "
            f"{_g(c('Jp', 'column_norm'))} (optimum {_g(c('Jp', 'optimal_sdp'))})."
        )
        out += [" ".join(sent), ""]
    path.write_text("\n".join(out) + "\n")


def main(argv: list[str] | None = None) -> None:
    import argparse

    global RESULTS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS), help="output folder (default: results/)")
    RESULTS = Path(ap.parse_args(argv).out)
    t0 = time.perf_counter()
    RESULTS.mkdir(parents=True, exist_ok=True)
    g = gmf_theoretical()
    p = puma560()
    rows, facs, metas = [], [], []
    for name, pb in (("gmf_sr110", g), ("puma560", p)):
        r, f, m = analyse(name, pb.model, pb.data)
        rows += r
        facs += f
        metas.append(m)
    df = pd.DataFrame(rows)
    df.to_csv(RESULTS / "optimal_scaling.csv", index=False, float_format="%.8g")
    pd.DataFrame(facs).to_csv(RESULTS / "optimal_scaling_factors.csv", index=False, float_format="%.8g")
    write_markdown(df, metas, RESULTS / "optimal_scaling.md")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(df.to_string(index=False, float_format=lambda v: f"{v:.5g}"))
    print(
        f"wrote {RESULTS / 'optimal_scaling.csv'}, optimal_scaling_factors.csv, optimal_scaling.md "
        f"({time.perf_counter() - t0:.1f} s)"
    )


if __name__ == "__main__":
    if "--check" in sys.argv[1:]:  # regenerate into a temporary folder and compare with results/ (check.py)
        from casadical.studies.check import check_script

        sys.exit(check_script(__file__, sys.argv[1:]))
    main()

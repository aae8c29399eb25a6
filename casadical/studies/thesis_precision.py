"""Does the standard method need scaling? (sec. 3.2.1): precision × linear solver × scaling × robot × noise × unit.

*casadical* is the library's standard solver (rank-revealing); *naive* is
the same Gauss–Newton loop without a rank safeguard, as a 1995 code would be.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd
import scipy.linalg as sla

from ..conditioning import column_norm_scaling, thesis_scaling
from ..result import Status
from ..solvers import Options, solve_prepared
from ..solvers.common import Prepared, conditioning_at, is_diverged
from ..synthetic import simulate_measurements
from ..units import rescale_eta, rescale_lengths, unit_factor
from .claims import Claim
from .common import param_errors, quiet_calibrate, quiet_prepare, rms
from .config import ReproduceConfig, Reproduction
from .render import ROUNDING_MM, ROUNDING_MM2, ROUNDING_REL, below, g, md_table

#: float32 solves: parameter errors (deg, mm) and costs (mm²) below these are single-precision rounding noise
F32_FLOOR, F32_COST = 1e-4, 1e-10

__all__ = [
    "naive_gauss_newton",
    "precision_study",
    "unit_invariance",
    "precision_facts",
    "precision_claims",
    "render_precision",
]


def naive_gauss_newton(
    prep: Prepared, opts: Options, precision: str = "float64", linear_solver: str = "qr", scaling: str = "none"
) -> dict[str, Any]:
    """The standard method as a plain 1995-style Gauss–Newton loop, without rank safeguards.

    Identical to :func:`casadical.solvers.standard.solve_standard` (same
    Jacobian, scalings, stopping tests, precision handling) except that the
    step is solved as is: a triangular solve after QR, or Gaussian
    elimination with partial pivoting on JᵀJ — no rank check, no
    minimum-norm fallback. A singular J (such as the PUMA's at its nominal
    start) is not detected.

    Parameters
    ----------
    prep : Prepared
        The problem (its ``free_model`` values are the start).
    opts : Options
        ``max_iter``, ``xtol``, ``ftol``, ``blowup`` as for the library solver.
    precision : {'float64', 'float32'}
        Precision of each step's linear algebra.
    linear_solver : {'qr', 'normal'}
    scaling : {'none', 'thesis'}

    Returns
    -------
    dict
        ``status``, ``success``, ``iterations``, ``eta`` (free parameters),
        ``cost`` (mm², in the problem's unit).
    """
    dtype = np.float32 if precision == "float32" else np.float64
    xtol, ftol = opts.xtol, opts.ftol
    if dtype is np.float32:
        xtol, ftol = max(xtol, 1e-6), max(ftol, 1e-6)
    fm = prep.free_model
    eta = prep.eta0.copy()
    e, J = prep.jacobian(eta)
    cost = cost0 = 0.5 * float(e @ e)
    status = Status.MAX_ITER
    it = 0
    for it in range(1, opts.max_iter + 1):
        D = thesis_scaling(fm, eta) if scaling == "thesis" else np.ones(fm.n_params)
        A = (J * D).astype(dtype)
        b = e.astype(dtype)
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if linear_solver == "normal":
                    z = sla.solve(A.T @ A, A.T @ b, assume_a="gen")
                else:
                    Qf, Rf = np.linalg.qr(A)
                    z = sla.solve_triangular(Rf, Qf.T @ b)
        except (np.linalg.LinAlgError, ValueError):
            status = Status.FAILED + ": singular linear system"
            break
        d = -D * np.asarray(z, float)  # prep.jacobian gives ∂e/∂η = −∂p/∂η
        eta_new = eta + d
        if not np.all(np.isfinite(eta_new)):
            status = Status.NONFINITE
            break
        with np.errstate(all="ignore"):
            e_new, J_new = prep.jacobian(eta_new)
        cost_new = 0.5 * float(e_new @ e_new)
        bad = is_diverged(cost_new, cost0, eta_new, opts)
        if bad:
            status = bad
            eta = eta_new
            cost = cost_new
            break
        dc = cost - cost_new
        eta, e, J, cost = eta_new, e_new, J_new, cost_new
        step = float(np.linalg.norm(d))
        if step <= xtol * (1.0 + np.linalg.norm(eta)):
            status = Status.CONVERGED_STEP
            break
        if 0 <= dc <= ftol * max(cost, 1e-300):
            status = Status.CONVERGED_COST
            break
    return {"status": status, "success": status.startswith("converged"), "iterations": it, "eta": eta, "cost": cost}


def _precision_cases(gmf: dict[str, Any], puma: dict[str, Any]) -> list[dict[str, Any]]:
    """(robot, noise) cases: model, data and truth (the calibrated parameters for the synthetic PUMA)."""
    g_, gn = gmf["clean"], gmf["noisy_problem"]
    pu = puma["problem"]
    eta_puma = puma["results"]["standard"].eta
    syn = simulate_measurements(pu.model.with_parameters(eta_puma), pu.data.M, q_deg=pu.data.q)
    syn.pose = pu.data.pose.copy()
    return [
        {"robot": "gmf_sr110", "noise": "none", "model": g_.model, "data": g_.data, "truth": g_.eta_true},
        {
            "robot": "gmf_sr110",
            "noise": f"uniform ±{gmf['noise_mm']:g} mm",
            "model": gn.model,
            "data": gn.data,
            "truth": gn.eta_true,
        },
        {
            "robot": "puma560",
            "noise": "none (synthetic from calibrated parameters)",
            "model": pu.model,
            "data": syn,
            "truth": eta_puma,
        },
        {"robot": "puma560", "noise": "real CMM data", "model": pu.model, "data": pu.data, "truth": None},
    ]


def _run_cell(prep: Prepared, impl: str, prec: str, ls: str, sc: str, opts: Options) -> tuple:
    """(status, success, iterations, full eta, free eta, cost) of one run in the problem's unit."""
    if impl == "casadical":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = solve_prepared(prep, "standard", opts, scaling=sc, linear_solver=ls, precision=prec)
        return res.status, res.success, res.iterations, res.eta, res.eta[prep.free], res.cost
    out = naive_gauss_newton(prep, opts, prec, ls, sc)
    return out["status"], out["success"], out["iterations"], prep.full_eta(out["eta"]), out["eta"], out["cost"]


def _conds(prep: Prepared, eta_free: np.ndarray) -> tuple[float, float, float, float]:
    nan = float("nan")
    if not (np.all(np.isfinite(eta_free)) and np.max(np.abs(eta_free)) < 1e12):
        return nan, nan, nan, nan
    try:
        with np.errstate(all="ignore"):
            c = conditioning_at(prep, eta_free)
    except (np.linalg.LinAlgError, ValueError):
        return nan, nan, nan, nan
    v = [float(c.get(k, nan)) for k in ("cond_J", "cond_J_thesis", "cond_Jp", "cond_RB")]
    return v[0], v[1], v[2], v[3]


def precision_study(
    cfg: ReproduceConfig, gmf: dict[str, Any], puma: dict[str, Any], progress: Callable[[str], None] = print
) -> pd.DataFrame:
    """The standard method across precision × linear solver × scaling × robot × noise × unit × implementation.

    For each (robot, noise) case the reference is the library's float64,
    QR, unscaled solution in mm. Parameter errors are against the truth for
    the GMF and against that reference for the PUMA (whose truth is
    unknown); costs are converted back to mm². ``at_minimum``: the final
    cost is within 1e-6 (relative) + 1e-9 mm² of the reference cost.

    Returns
    -------
    DataFrame
        ``precision_study.csv``, one row per run.
    """
    opts = Options()
    rows = []
    for case in _precision_cases(gmf, puma):
        model, data = case["model"], case["data"]
        ref = quiet_calibrate(model, data, "standard", scaling="none", linear_solver="qr", precision="float64")
        truth = case["truth"] if case["robot"] == "gmf_sr110" else ref.eta
        err_vs = "truth" if case["robot"] == "gmf_sr110" else "float64-QR-mm solution"
        for unit in cfg.units:
            f = unit_factor(unit)
            prep = quiet_prepare(*rescale_lengths(model, data, f))
            progress(f"  precision study: {case['robot']}, {case['noise']}, {unit}")
            for impl, prec, ls, sc in itertools.product(
                cfg.implementations, cfg.precisions, cfg.linear_solvers, cfg.scalings
            ):
                status, ok, its, eta_full, eta_free, cost = _run_cell(prep, impl, prec, ls, sc, opts)
                cost_mm2 = cost / f**2 if np.isfinite(cost) else float("inf")
                rot_err, tr_err = param_errors(model, rescale_eta(model, eta_full, 1.0 / f), truth)
                cJ, cJt, cJp, cRB = _conds(prep, eta_free)
                rows.append(
                    {
                        "robot": case["robot"],
                        "noise": case["noise"],
                        "unit": unit,
                        "implementation": impl,
                        "precision": prec,
                        "linear_solver": ls,
                        "scaling": sc,
                        "status": status,
                        "converged": bool(ok),
                        "at_minimum": bool(np.isfinite(cost_mm2) and cost_mm2 <= ref.cost * (1 + 1e-6) + 1e-9),
                        "iterations": int(its),
                        "cost_mm2": cost_mm2,
                        "rms_residual_mm": rms(cost_mm2, 3 * data.M),
                        "param_err_rot_deg": rot_err,
                        "param_err_trans_mm": tr_err,
                        "param_err_vs": err_vs,
                        "cond_J_sigma": cJ,
                        "cond_J_thesis_sigma": cJt,
                        "cond_Jp_sigma": cJp,
                        "cond_RB_sigma": cRB,
                    }
                )
    return pd.DataFrame(rows)


def unit_invariance(prec: pd.DataFrame) -> pd.DataFrame:
    """Spread over length units of the condition numbers at the float64 QR unscaled library solutions."""
    sel = prec[
        (prec.implementation == "casadical")
        & (prec.precision == "float64")
        & (prec.linear_solver == "qr")
        & (prec.scaling == "none")
    ]
    rows = []
    for (robot, noise), grp in sel.groupby(["robot", "noise"], sort=False):
        row = {"robot": robot, "noise": noise}
        for c in ("cond_J_sigma", "cond_J_thesis_sigma", "cond_Jp_sigma", "cond_RB_sigma"):
            v = grp[c].to_numpy(float)
            row[c + "_rel_spread"] = float((np.max(v) - np.min(v)) / np.min(v))
        row["by_unit"] = {u: float(x) for u, x in zip(grp.unit, grp.cond_J_sigma)}
        rows.append(row)
    return pd.DataFrame(rows)


def _fail_pattern(nv: pd.DataFrame) -> str:
    bad, pattern = nv[~nv.reached], []
    for col, label in (
        ("linear_solver", "linear solver"),
        ("unit", "unit"),
        ("scaling", "scaling"),
        ("precision", "precision"),
        ("noise", "data set"),
    ):
        vals, allv = sorted(set(bad[col])), sorted(set(nv[col]))
        if len(bad):
            pattern.append(f"every {label}" if vals == allv else f"{label} {'/'.join(vals)} only")
    return ", ".join(pattern) if pattern else "none fail"


def _count_facts(F: dict, prec: pd.DataFrame) -> None:
    lib = prec[prec.implementation == "casadical"]
    lib_un = lib[lib.scaling == "none"]
    nv = prec[(prec.implementation == "naive") & (prec.robot == "puma560")]
    F.update(
        prec_lib_cells=int(len(lib)),
        prec_lib_reached=int(lib.reached.sum()),
        puma_lib_unscaled_cells=int((lib_un.robot == "puma560").sum()),
        puma_lib_unscaled_reached=int(lib_un[lib_un.robot == "puma560"].reached.sum()),
        prec_lib_unscaled_cells=int(len(lib_un)),
        prec_lib_unscaled_reached=int(lib_un.reached.sum()),
        prec_naive_cells_puma=int(len(nv)),
        prec_naive_fail_puma=int((~nv.reached).sum()),
        naive_fail_pattern=_fail_pattern(nv),
    )
    gmf_un = prec[(prec.robot == "gmf_sr110") & (prec.scaling == "none")]
    F["gmf_unscaled_reached"], F["gmf_unscaled_cells"] = int(gmf_un.reached.sum()), int(len(gmf_un))
    pu_un = prec[(prec.robot == "puma560") & (prec.scaling == "none")]
    F["puma_unscaled_by_unit"] = {
        k: (int(grp.reached.sum()), int(len(grp))) for k, grp in pu_un.groupby(["implementation", "unit"], sort=False)
    }
    keys = ["implementation", "robot", "noise", "unit", "precision", "linear_solver"]
    both = pd.DataFrame(
        {
            "unscaled": prec[prec.scaling == "none"].set_index(keys)["reached"],
            "scaled": prec[prec.scaling == "thesis"].set_index(keys)["reached"],
        }
    ).dropna()
    un, sc = both.unscaled.astype(bool), both.scaled.astype(bool)
    F["claim_holds_cells"] = [" / ".join(str(x) for x in k) for k in both[~un & sc].index]
    F["claim_neither_n"], F["claim_cells_n"] = int((~un & ~sc).sum()), int(len(both))


def _step_size(x: float) -> str:
    """A step through a singular system is rounding-determined: said as "< 10^3" (moderate) or "> 10^6"."""
    return below(x, 1e3, 3, 1e6)


def _summary_table(prec: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (impl, robot, noise), grp in prec.groupby(["implementation", "robot", "noise"], sort=False):
        cells = (
            "; ".join(
                f"{r.unit}/{r.precision}/{r.linear_solver}/{r.scaling}: {r.status}"
                + ("" if r.at_minimum else f" (cost {below(r.cost_mm2, ROUNDING_MM2, 3, 1e10)} mm²)")
                for r in grp[~grp.reached].itertuples()
            )
            or "—"
        )
        rows.append(
            {
                "implementation": impl,
                "robot": robot,
                "noise": noise,
                "runs": int(len(grp)),
                "converged": int(grp.converged.sum()),
                "at_minimum": int(grp.reached.sum()),
                "failing_cells": cells,
            }
        )
    return pd.DataFrame(rows)


def _singular_start_facts(F: dict, puma: dict[str, Any]) -> None:
    pu = puma["problem"]
    prep = quiet_prepare(pu.model, pu.data)
    _, J0 = prep.kin.jacobian_batch(prep.eta0, prep.Q)
    _, sv, Vt = np.linalg.svd(J0 * column_norm_scaling(J0))
    k0 = int(np.sum(sv <= 1e-9 * sv[0]))
    involved = sorted({prep.free_model.names[i] for v in Vt[len(sv) - k0 :] for i in np.flatnonzero(np.abs(v) > 0.05)})
    F["puma_null_k"] = k0
    F["puma_null"] = (
        f"{k0} null direction(s), combinations of {', '.join(involved)}: with the nominal tool point on "
        "the joint-6 axis these tilts and shifts move the tool point identically in every pose"
    )
    ctl = quiet_calibrate(pu.model, pu.data, "standard", precision="float64", xtol=1e-6, ftol=1e-6)
    F["float64_relaxed_control"] = dict(
        zip(("rot_deg", "trans_mm"), param_errors(pu.model, ctl.eta, puma["results"]["standard"].eta)),
        iterations=int(ctl.iterations),
    )
    F["first_steps"] = {}
    for ls in ("qr", "normal"):
        o = naive_gauss_newton(prep, Options(max_iter=1), "float64", ls, "none")
        F["first_steps"][ls] = param_errors(pu.model, prep.full_eta(o["eta"]), prep.eta0_full)


def precision_facts(rep: Reproduction, puma: dict[str, Any]) -> None:
    """Summaries of the precision study (into ``rep.facts``)."""
    F = rep.facts
    prec = rep.tables["precision_study"].copy()
    prec["reached"] = prec.converged & prec.at_minimum
    _count_facts(F, prec)
    F["prec_summary"] = _summary_table(prec)
    _singular_start_facts(F, puma)
    F["unit_invariance"] = inv = unit_invariance(prec)
    by_u = inv.iloc[0]["by_unit"]
    F["best_unit"] = min(by_u, key=by_u.get)
    pr = prec[
        (prec.implementation == "casadical")
        & (prec.robot == "puma560")
        & (prec.precision == "float64")
        & prec.noise.str.startswith("real")
        & prec.reached
    ]
    F["unit_param_spread_deg"] = float(pr.param_err_rot_deg.max())
    F["unit_param_spread_mm"] = float(pr.param_err_trans_mm.max())
    F["prec_false_conv"] = prec[
        (prec.implementation == "naive") & (prec.robot == "puma560") & prec.converged & ~prec.at_minimum
    ]
    F["prec_naive_normal_all_reach"] = bool(
        prec[
            (prec.implementation == "naive") & (prec.robot == "puma560") & (prec.linear_solver == "normal")
        ].reached.all()
    )


def precision_claims(rep: Reproduction) -> list[Claim]:
    """The mm → inch claim (sec. 3.2.1.1) and "the new method eliminates the need for scaling" (sec. 6)."""
    F, cfg = rep.facts, rep.config
    by_unit = F["puma_unscaled_by_unit"]
    naive = {u: by_unit[("naive", u)] for u in cfg.units if ("naive", u) in by_unit}
    lib = {u: by_unit[("casadical", u)] for u in cfg.units if ("casadical", u) in by_unit}
    txt = ", ".join(f"{u}: {a}/{n}" for u, (a, n) in naive.items())
    lib_all = all(a == n for a, n in lib.values())
    holds = naive.get("inch", (0, 1))[0] > naive.get("mm", (0, 1))[0]
    return [
        Claim(
            "mm-to-inch",
            "3.2.1.1",
            "converting the PUMA's mm to inches makes the standard method converge",
            "inches converge, mm do not",
            f"naive Gauss–Newton loop (QR + triangular solve, no rank check), unscaled runs reaching the minimum "
            f"from the nominal start per unit — {txt} (only its normal-equation runs); the library's QR "
            f"Gauss–Newton with a rank check: {'every run in every unit' if lib_all else 'not every run'}",
            "agree" if holds else "not reproduced",
            "the naive loop fails from the singular nominal start in mm and in inches alike, and a rank-checked QR "
            "step converges from it in mm: the unit changes cond(J), not the singularity",
        ),
        Claim(
            "scaling-unnecessary",
            "6",
            "the new method eliminates the need for scaling",
            "scaling unnecessary",
            f"true for the two-step method — but the unscaled standard method also reached the minimum in "
            f"{F['gmf_unscaled_reached']} of {F['gmf_unscaled_cells']} GMF runs and, with a rank safeguard, in "
            f"{F['puma_lib_unscaled_reached']} of {F['puma_lib_unscaled_cells']} PUMA runs",
            "partly",
            "scaling was never needed by a least-squares step in floating point; a rank-revealing step at singular "
            "starts is",
        ),
    ]


def _text_units(F: dict) -> str:
    by_unit = F["puma_unscaled_by_unit"]
    parts = ", ".join(f"{impl} {unit}: {a}/{n}" for (impl, unit), (a, n) in by_unit.items())
    impls = sorted({impl for impl, _ in by_unit})
    unit_matters = [i for i in impls if len({by_unit[k][0] for k in by_unit if k[0] == i}) > 1]
    fc = F["prec_false_conv"]
    s = f"**PUMA, unscaled, runs reaching the minimum per unit** — {parts}. "
    s += (
        f"The unit changes the number reaching the minimum for: {', '.join(unit_matters)}. "
        if unit_matters
        else "The number of PUMA runs reaching the minimum does not depend on the unit, for either implementation. "
    )
    if len(fc):
        s += (
            f"The unit does change *how* some naive runs fail: {len(fc)} run(s) in {'/'.join(sorted(set(fc.unit)))} "
            f"({'/'.join(sorted(set(fc.precision)))}, {'/'.join(sorted(set(fc.linear_solver)))}) stop on the step "
            # where a naive run from the singular start stops is decided by rounding: no digits
            "test above the minimum cost instead of diverging — the "
            "relative step test mixes radians and lengths, so it is unit-dependent — but none of them reaches the "
            "minimum (within 10⁻⁶ relative + 10⁻⁹ mm² of the reference cost). "
        )
    s += (
        f"The failures come from the exactly singular J at the nominal start ({F['puma_null_k']} null directions, "
        "see the claims table), which no choice of unit or column scaling repairs — only a rank-revealing "
        "(minimum-norm) or damped step, or a start off the singular set."
    )
    if F["prec_naive_normal_all_reach"]:
        s += (
            " The naive normal-equation runs all converge: rounding perturbs the singular JᵀJ enough for Gaussian "
            "elimination to return a finite step (see the first-step check below). So the thesis's mm → inch "
            "observation is **not reproduced** with the naive loop; it would need a borderline case of this kind."
        )
    return s


def _text_arithmetic(rep: Reproduction) -> str:
    F, prec, cond = rep.facts, rep.tables["precision_study"], rep.tables["conditioning"]
    eps64, eps32 = float(np.finfo(np.float64).eps), float(np.finfo(np.float32).eps)
    lam_max = float(cond[(cond.matrix == "J") & ~cond.numerically_singular.astype(bool)].cond_eig.max())
    pJ_eig = F["puma_J"] ** 2

    def pick(prefix: str) -> pd.DataFrame:
        return prec[
            (prec.implementation == "casadical")
            & (prec.robot == "puma560")
            & prec.noise.str.startswith(prefix)
            & (prec.unit == "mm")
            & (prec.scaling == "none")
        ].set_index(["precision", "linear_solver"])

    real, syn = pick("real"), pick("none")
    e32, e64 = real.loc[("float32", "normal")], real.loc[("float64", "normal")]
    s32n, s32q, s64n = syn.loc[("float32", "normal")], syn.loc[("float32", "qr")], syn.loc[("float64", "normal")]
    ctl = F["float64_relaxed_control"]
    # float32 parameter errors are single-precision rounding noise: one digit, "< 10^-4" below the float32 floor
    pe = lambda r: (
        f"{below(r.param_err_rot_deg, F32_FLOOR, 1)}° / {below(r.param_err_trans_mm, F32_FLOOR, 1)} mm"  # noqa: E731
        if r.name[0] == "float32"
        else f"{below(r.param_err_rot_deg, ROUNDING_MM, 2)}° / {below(r.param_err_trans_mm, ROUNDING_MM, 2)} mm"
    )
    return (
        "In double precision the library's unscaled standard method reaches the minimum on both robots, even with "
        f"normal equations: cond(JᵀJ) (λ convention) is at most {g(lam_max)} at the regular points evaluated here, "
        f"far below 1/ε = {g(1 / eps64, 2)} (ε = machine epsilon). In single precision cond(JᵀJ) = {g(pJ_eig)} for "
        f"the PUMA in mm is {'above' if pJ_eig > 1 / eps32 else 'below'} 1/ε = {g(1 / eps32, 2)}, yet the float32 "
        f"normal-equation iteration still reaches the minimum cost ({g(e32.cost_mm2, 7)} mm² against "
        f"{g(e64.cost_mm2, 7)} in float64), because J and the residual are recomputed in double precision every "
        "iteration: the single-precision solve only perturbs each step (iterative refinement). The arithmetic shows "
        f"in the *parameters* on the zero-residual synthetic PUMA data: float32 normal equations end {pe(s32n)} from "
        f"the truth, float32 QR {pe(s32q)}, float64 normal equations {pe(s64n)} (at costs of {below(s32n.cost_mm2, F32_COST, 2)}, "
        f"{below(s32q.cost_mm2, F32_COST, 2)} and {below(s64n.cost_mm2, ROUNDING_MM2, 2)} mm²) — small residuals, not small errors, sec. 3.2.1.1's "
        f"caveat, but harmless here. On the real data the float32 runs stop after {int(e32.iterations)} iterations "
        f"{pe(e32)} from the float64 solution; a float64 run with the same relaxed tolerances stops after "
        f"{ctl['iterations']} iterations {g(ctl['rot_deg'], 2)}° / {g(ctl['trans_mm'], 2)} mm away — the stopping "
        "rule, not the arithmetic (the real-data problem converges only linearly because its residual is not "
        f"small: {int(e64.iterations)} float64 iterations against {int(s64n.iterations)} on the zero-residual "
        "synthetic data)."
    )


def _grid_text(cfg: ReproduceConfig, n_runs: int) -> str:
    return (
        f"Grid: implementation ({', '.join(cfg.implementations)}) × precision ({', '.join(cfg.precisions)}) × "
        f"linear solver ({', '.join(cfg.linear_solvers)}) × scaling ({', '.join(cfg.scalings)}) × robot (GMF, "
        f"PUMA) × noise (GMF: none / uniform ±{g(cfg.noise_mm)} mm; PUMA: synthetic data from the calibrated "
        f"parameters at the 24 calibration joint sets / the real data) × length unit ({', '.join(cfg.units)}) = "
        f"{n_runs} runs. *casadical* is the library's standard solver (rank-revealing: a singular J gets a "
        "minimum-norm step); *naive* is the same Gauss–Newton loop without that safeguard (QR + triangular "
        "solve, or Gaussian elimination with partial pivoting on JᵀJ), as a 1995 code would be. float32 means "
        "the linear algebra of each step is done in single precision (the step and cost tolerances are relaxed "
        "to 10⁻⁶ there). Costs are converted back to mm², parameter errors to mm and degrees."
    )


def render_precision(rep: Reproduction) -> list[str]:
    """The precision / scaling / unit section of REPORT.md (lines)."""
    F, cfg = rep.facts, rep.config
    holds = F["claim_holds_cells"]
    fs = F["first_steps"]
    inv = F["unit_invariance"].copy()
    inv["J_by_unit"] = inv["by_unit"].apply(lambda d: ", ".join(f"{u}: {g(v)}" for u, v in d.items()))
    spread = ["cond_J_thesis_sigma_rel_spread", "cond_Jp_sigma_rel_spread", "cond_RB_sigma_rel_spread"]
    return [
        "## Does the standard method need scaling? (`precision_study.csv`)",
        "",
        _grid_text(cfg, len(rep.tables["precision_study"])),
        "",
        md_table(
            F["prec_summary"],
            ["implementation", "robot", "noise", "runs", "converged", "at_minimum", "failing_cells"],
            ["implementation", "robot", "noise", "runs", "converged", "reached the minimum", "cells that do not"],
        ),
        "",
        f"**Where the thesis's claim holds** (unscaled fails, thesis-scaled reaches the minimum in the same cell): "
        f"{len(holds)} of {F['claim_cells_n']} cells" + (": " + "; ".join(holds) if holds else "") + ".",
        "",
        f"**Cells where scaling does not help either** (both fail): {F['claim_neither_n']} — listed in the table "
        "above.",
        "",
        _text_units(F),
        "",
        _text_arithmetic(rep),
        "",
        "First step of the naive loop from the PUMA's singular nominal start (real data, mm, float64): "
        + "; ".join(f"{ls}: max |Δr| {_step_size(v[0])}°, max |Δt| {_step_size(v[1])} mm" for ls, v in fs.items())
        + ". The triangular solve divides by a rounding-level pivot and throws the parameters out of range; "
        "Gaussian elimination on JᵀJ happens to return a step of moderate size, after which J is regular and "
        "Gauss–Newton converges.",
        "",
        "**Invariance to the length unit** (library, float64, QR, unscaled, at each unit's solution):",
        "",
        md_table(
            inv,
            ["robot", "noise", "J_by_unit"] + spread,
            [
                "robot",
                "noise",
                "cond(J) σ by unit",
                "rel. spread cond(J thesis-scaled)",
                "rel. spread cond(J_p)",
                "rel. spread cond(R_B)",
            ],
            fmt={c: (lambda v: below(v, ROUNDING_REL, 2)) for c in spread},
        ),
        "",
        "Why: R_B multiplies the translations to give positions, so its entries are dimensionless — a change of unit "
        "does not touch it. Every column of J_p is ∂p/∂r_j: length per radian, so a change of unit multiplies *all* "
        "columns by the same factor and cond(J_p) is unchanged. The same holds for the thesis-scaled J, whose "
        "translational columns are multiplied by Σ|t|, itself a length. The columns of the unscaled J mix ∂p/∂r "
        "(length) and ∂p/∂t (dimensionless): changing the unit rescales only the first group, so cond(J) changes — "
        f'of the units tried it is smallest in {F["best_unit"]}, which is all that "converting mm to inches" does '
        "to J. The solution itself is unit-invariant: over every float64 library run that reaches the minimum, in "
        f"every unit, the PUMA parameters (converted back to mm) stay within {g(F['unit_param_spread_deg'], 2)}° / "
        f"{g(F['unit_param_spread_mm'], 2)} mm of the mm solution.",
        "",
    ]

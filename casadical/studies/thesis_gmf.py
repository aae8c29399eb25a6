"""Sec. 5.1: the GMF SR-110 theoretical robot, without and with measurement error."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from ..kinematics import Kinematics
from ..problems import gmf_theoretical
from ..result import CalibrationResult
from ..synthetic import random_joint_angles
from .claims import Claim, verdict
from .common import METHOD_SPECS, THESIS, param_errors, quiet_calibrate, rms
from .config import ReproduceConfig, Reproduction
from .render import ROUNDING_MM, ROUNDING_MM2, below, g, md_table, t

__all__ = ["gmf_study", "gmf_facts", "gmf_claims", "render_gmf"]


def _gmf_rows(
    prob, specs, kin: Kinematics, Q_fresh: np.ndarray, p_exact: np.ndarray, progress: Callable[[str], None]
) -> tuple[pd.DataFrame, dict[str, CalibrationResult]]:
    model = prob.model
    results: dict[str, CalibrationResult] = {}
    for spec in specs:
        progress(f"  GMF {prob.name}: {spec.label}")
        results[spec.label] = quiet_calibrate(model, prob.data, spec.method, **spec.options)
    ref = results["two-step"]
    p_ref = kin.positions(ref.eta, Q_fresh)
    rows = []
    for spec in specs:
        res = results[spec.label]
        finite = bool(np.all(np.isfinite(res.eta)))
        p_fit = kin.positions(res.eta, Q_fresh) if finite else np.full_like(p_exact, np.nan)
        d_exact = np.linalg.norm(p_fit - p_exact, axis=1)
        d_ref = np.linalg.norm(p_fit - p_ref, axis=1)
        rot_err, tr_err = param_errors(model, res.eta, prob.eta_true)
        rot_ref, tr_ref = param_errors(model, res.eta, ref.eta)
        rows.append(
            {
                "method": spec.label,
                "variant": spec.variant,
                "solver": spec.method,
                "options": ";".join(f"{k}={v}" for k, v in spec.options.items()) or "-",
                "converged": bool(res.success),
                "status": res.status,
                "iterations": int(res.iterations),
                "cost_mm2": float(res.cost),
                "rms_residual_mm": rms(res.cost, 3 * prob.data.M),
                "max_rot_param_err_deg": rot_err,
                "max_trans_param_err_mm": tr_err,
                "max_pos_diff_exact_mm": float(np.max(d_exact)),
                "mean_pos_diff_exact_mm": float(np.mean(d_exact)),
                "max_pos_diff_two_step_mm": float(np.max(d_ref)),
                "max_rot_param_diff_two_step_deg": rot_ref,
                "max_trans_param_diff_two_step_mm": tr_ref,
            }
        )
    return pd.DataFrame(rows), results


def gmf_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Sec. 5.1: calibrate the GMF SR-110 from theoretical data, without and with error.

    Parameters
    ----------
    cfg : ReproduceConfig
    progress : callable
        Receives one line of progress text per step.

    Returns
    -------
    dict
        ``noise_free`` and ``noisy`` (DataFrames), ``results_clean``,
        ``results_noisy`` (label → CalibrationResult), ``clean`` and
        ``noisy_problem`` (Problems), ``fresh_q_deg``.
    """
    lo, hi = cfg.gmf_joint_range_deg
    rng_deg = (lo, hi)
    clean = gmf_theoretical(cfg.gmf_M, cfg.gmf_seed, 0.0, joint_range_deg=rng_deg)
    noisy = gmf_theoretical(cfg.gmf_M, cfg.gmf_seed, cfg.noise_mm, noise="uniform", joint_range_deg=rng_deg)
    kin = Kinematics(clean.model)
    assert clean.true_model is not None  # a simulated problem: the truth is known
    q_fresh = random_joint_angles(clean.true_model, cfg.fresh_poses, np.random.default_rng(cfg.fresh_seed), rng_deg)
    Q_fresh = clean.model.joints_to_internal(q_fresh)
    p_exact = kin.positions(clean.eta_true, Q_fresh)
    nf, res_clean = _gmf_rows(clean, METHOD_SPECS, kin, Q_fresh, p_exact, progress)
    ny, res_noisy = _gmf_rows(noisy, METHOD_SPECS, kin, Q_fresh, p_exact, progress)
    assert noisy.data.p is not None and clean.data.p is not None  # simulated positions
    noise_real = noisy.data.p - clean.data.p
    half = float(max(abs(rng_deg[0]), abs(rng_deg[1])))
    return {
        "range_half": half,
        "noise_mm": float(cfg.noise_mm),
        "noise_free": nf,
        "noisy": ny,
        "results_clean": res_clean,
        "results_noisy": res_noisy,
        "clean": clean,
        "noisy_problem": noisy,
        "fresh_q_deg": q_fresh,
        "noise_max_abs_mm": float(np.max(np.abs(noise_real))),
        "noise_max_norm_mm": float(np.max(np.linalg.norm(noise_real, axis=1))),
    }


def gmf_facts(rep: Reproduction, gmf: dict[str, Any]) -> None:
    """Summaries of the GMF tables used by the claims and the text (into ``rep.facts``)."""
    F = rep.facts
    nf, ny = rep.tables["gmf_noise_free"], rep.tables["gmf_noisy"]
    F["gmf_range_half"] = gmf["range_half"]
    F["noise_max_abs"] = gmf["noise_max_abs_mm"]
    F["noise_max_norm"] = gmf["noise_max_norm_mm"]
    conv_nf, conv_ny = nf[nf.converged], ny[ny.converged]
    F["gmf_nf_max_rot_err"] = float(conv_nf.max_rot_param_err_deg.max())
    F["gmf_nf_max_tr_err"] = float(conv_nf.max_trans_param_err_mm.max())
    F["gmf_ny_max_exact"] = float(conv_ny.max_pos_diff_exact_mm.max())
    F["gmf_ny_max_between"] = float(conv_ny.max_pos_diff_two_step_mm.max())
    F["gmf_nf_max_between"] = float(conv_nf.max_pos_diff_two_step_mm.max())


def gmf_claims(rep: Reproduction) -> list[Claim]:
    """Claims of sec. 5.1 about convergence and the identified models."""
    F = rep.facts
    nf = rep.tables["gmf_noise_free"].set_index("method")
    prec = rep.tables["precision_study"]
    cond_J = F["gmf_cond_J_start_sigma"]
    std, two = nf.loc["standard"], nf.loc["two-step"]
    lib = prec[(prec.robot == "gmf_sr110") & (prec.scaling == "none") & (prec.unit == "mm")]
    ok = int((lib.converged & lib.at_minimum).sum())
    return [
        Claim(
            "gmf-standard-unscaled",
            "5.1.1",
            "the standard method without scaling, translations in mm, does not converge on the GMF",
            "no convergence",
            f"converges in {int(std.iterations)} iterations to cost {below(std.cost_mm2, ROUNDING_MM2, 2)} mm²; {ok} of {len(lib)} "
            "unscaled mm runs of the precision study reach the minimum",
            verdict(ok == 0, partly=ok < len(lib)),
            f"with an exact Jacobian and a least-squares step cond(J) = {g(cond_J)} (σ, at the start) is harmless "
            "in double and single precision; the thesis's failure must come from its implementation, not given",
        ),
        Claim(
            "gmf-new-converges",
            "5.1.1",
            "the new method converges without scaling",
            "converges",
            f"converges in {int(two.iterations)} iterations, parameter error {g(two.max_rot_param_err_deg, 2)}° / "
            f"{g(two.max_trans_param_err_mm, 2)} mm",
            verdict(bool(two.converged)),
            "J_p's columns share one unit; nothing to scale",
        ),
        Claim(
            "gmf-models-identical",
            "5.1.1",
            "the models from each method are identical",
            "identical",
            f"max position difference between converged methods {below(F['gmf_nf_max_between'], ROUNDING_MM, 2)} mm; all recover "
            f"the truth to {below(F['gmf_nf_max_rot_err'], ROUNDING_MM, 2)}° / {below(F['gmf_nf_max_tr_err'], ROUNDING_MM, 2)} mm",
            verdict(F["gmf_nf_max_between"] < 1e-8),
            "same minimiser (zero residual)",
        ),
        Claim(
            "gmf-noisy-negligible",
            "5.1.2",
            "with ≈0.2 mm error, the differences between the methods' models are negligible",
            f"{t(THESIS['gmf_method_diff'])} or less",
            f"max position difference to the two-step model, fresh poses: {g(F['gmf_ny_max_between'], 2)} mm "
            f"(vs {g(F['gmf_ny_max_exact'], 3)} mm to the exact model)",
            verdict(F["gmf_ny_max_between"] <= THESIS["gmf_method_diff"], partly=F["gmf_ny_max_between"] < 1e-6),
            "all methods minimise the same cost; the remainder is their stopping tolerance",
        ),
    ]


def render_gmf(rep: Reproduction) -> list[str]:
    """Section 5.1 of REPORT.md (lines)."""
    cfg, F = rep.config, rep.facts
    nf, ny = rep.tables["gmf_noise_free"], rep.tables["gmf_noisy"]
    return [
        "## 5.1 GMF SR-110 theoretical robot",
        "",
        "Set-up (the thesis states neither the number of poses nor the joint ranges): the *actual* robot is "
        "`problems/gmf_sr110/nominal.txt` (the B.2 values rounded to the nominal design, see its README); "
        f"theoretical measurements are its forward solutions at **M = {cfg.gmf_M} poses** with every joint uniform "
        f"in **±{g(F['gmf_range_half'])}°** (seed {cfg.gmf_seed}); the calibration starts from the perturbed "
        f"appendix B.2 model. Models are compared by forward solutions on **{cfg.fresh_poses} fresh poses** (seed "
        f"{cfg.fresh_seed}, same range) that were not used for calibration.",
        "",
        "### 5.1.1 Without measurement error (`gmf_noise_free.csv`)",
        "",
        md_table(
            nf,
            [
                "method",
                "converged",
                "iterations",
                "cost_mm2",
                "max_rot_param_err_deg",
                "max_trans_param_err_mm",
                "max_pos_diff_exact_mm",
            ],
            [
                "method",
                "converged",
                "iterations",
                "final cost (mm²)",
                "largest rot. param. error (°)",
                "largest transl. param. error (mm)",
                "max position diff. to exact model, fresh poses (mm)",
            ],
        ),
        "",
        "### 5.1.2 With measurement error (`gmf_noisy.csv`)",
        "",
        f"Artificial error: each of x, y, z of every pose independently **uniform in ±{g(cfg.noise_mm)} mm** "
        f"(largest drawn |component| {g(F['noise_max_abs'])} mm, largest error vector length "
        f'{g(F["noise_max_norm"])} mm — the thesis says "approximately 2 tenths of a millimeter or less"). '
        "The same data set is used by every method.",
        "",
        md_table(
            ny,
            [
                "method",
                "converged",
                "iterations",
                "cost_mm2",
                "max_pos_diff_exact_mm",
                "mean_pos_diff_exact_mm",
                "max_pos_diff_two_step_mm",
            ],
            [
                "method",
                "converged",
                "iterations",
                "final cost (mm²)",
                "max diff. to exact model (mm)",
                "mean diff. to exact model (mm)",
                "max diff. to two-step model (mm)",
            ],
        ),
        "",
        f"The identified models differ from the exact one by up to {g(F['gmf_ny_max_exact'], 3)} mm on fresh poses "
        f"(the effect of the ±{g(cfg.noise_mm)} mm error), but from *each other* by at most "
        f"{g(F['gmf_ny_max_between'], 2)} mm: all methods find the same least-squares minimiser, and what is left "
        "is their stopping tolerance.",
        "",
    ]

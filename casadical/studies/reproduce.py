"""Reproduce the results section of Ives (1995), sec. 5, and test its claims.

:func:`reproduce` regenerates, deterministically (fixed seeds), every table,
Figure 2 and ``REPORT.md`` into one folder (``results/`` by default):

==============================  ==============================================
``gmf_noise_free.csv``          sec. 5.1.1: GMF SR-110, theoretical data
``gmf_noisy.csv``               sec. 5.1.2: the same with ±0.2 mm uniform error
``puma_validation_errors.csv``  sec. 5.2: per-pose validation error per method
``puma_summary.csv``            sec. 5.2: one row per method
``puma_stopping.csv``           validation error after k iterations (why the
                                thesis may have seen a 0.02 mm difference)
``figure2_puma_validation.png`` the thesis's (lost) Figure 2, reconstructed
``conditioning.csv``            sec. 5.1.1 / 5.2 condition numbers, both conventions
``conditioning_sensitivity.csv`` GMF condition numbers over M × joint range × seed
``precision_study.csv``         does the standard method need scaling?
                                precision × linear solver × scaling × robot ×
                                noise × length unit × implementation
``REPORT.md``                   every claim of sec. 5–6: thesis vs ours
==============================  ==============================================

Every number in ``REPORT.md`` is formatted from a computed value; the only
constants are the thesis's own figures (:data:`THESIS`).

Entry points: ``casadical reproduce [--out DIR] [--quick]`` and
``scripts/reproduce_thesis.py``.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
import scipy.linalg as sla

from ..conditioning import calibration_matrices, column_norm_scaling, condition_numbers, thesis_scaling
from ..data import Measurements
from ..kinematics import Kinematics
from ..model import RobotModel
from ..problems import gmf_theoretical, puma560
from ..result import CalibrationResult, Status
from ..solvers import Options, calibrate, prepare
from ..solvers.common import Prepared, conditioning_at, is_diverged
from ..synthetic import random_joint_angles, simulate_measurements
from ..units import rescale_eta, rescale_lengths, unit_factor

__all__ = [
    "THESIS", "CMM_ACCURACY_MM", "MethodSpec", "METHOD_SPECS", "ReproduceConfig", "Reproduction",
    "reproduce", "gmf_study", "puma_study", "conditioning_study", "sensitivity_study", "precision_study",
    "naive_gauss_newton", "plot_figure2", "write_report", "main",
]

# ---------------------------------------------------------------------------
# the thesis's own figures (the only numeric constants of the report)

#: condition numbers and other figures quoted in Ives (1995), sec. 5
THESIS: dict[str, Any] = {
    "gmf_cond": {"J": 64869.6, "J_thesis": 235.09, "J_p": 55.12, "R_B": 14.69},
    "puma_cond": {"J": 2.788e9, "J_p": 1606.0, "R_B": 8.0},
    "gmf_method_diff": 1e-9,          # sec. 5.1.2 "1E-9 or less"
    "puma_std_better_mm": 0.02,       # sec. 5.2 "less than 0.02 mm better"
    "noise_mm": 0.2,                  # sec. 5.1.2 "2 tenths of a millimeter or less"
}
#: CMM accuracy and repeatability claimed for Lei's Mitutoya CX-D2 (sec. 5.2), mm
CMM_ACCURACY_MM = 0.1
CMM_REPEATABILITY_MM = 0.01
#: relative singular value (of the column-normalised matrix) below which a matrix is called singular
SINGULAR_RTOL = 1e-12


@dataclass(frozen=True)
class MethodSpec:
    """A solver and its options, under a label used in every table.

    Attributes
    ----------
    label : str
        Name in the CSVs (``method`` column).
    method : str
        Solver of :func:`casadical.solvers.calibrate`.
    options : dict
        Method options.
    description : str
    """

    label: str
    method: str
    options: dict = field(default_factory=dict)
    description: str = ""


#: the methods compared in sec. 5.1 and 5.2
METHOD_SPECS: tuple[MethodSpec, ...] = (
    MethodSpec("standard", "standard", {"scaling": "none"}, "standard method (sec. 2.3), unscaled, Gauss–Newton"),
    MethodSpec("standard-thesis-scaled", "standard", {"scaling": "thesis"},
               "standard method, translational columns × Σ|t| (sec. 3.2.1.2)"),
    MethodSpec("two-step", "two-step", {}, "the thesis's new method (sec. 4)"),
    MethodSpec("varpro-golub-pereyra", "varpro", {"jacobian": "golub-pereyra"},
               "variable projection, exact Golub–Pereyra Jacobian, Levenberg–Marquardt"),
    MethodSpec("varpro-kaufman", "varpro", {"jacobian": "kaufman"},
               "variable projection, Kaufman Jacobian (= J_p), Levenberg–Marquardt"),
    MethodSpec("ipopt", "ipopt", {}, "IPOPT (CasADi nlpsol), full problem, exact Hessian"),
    MethodSpec("scipy-lm", "scipy-lm", {}, "scipy least_squares(method='lm'), full problem"),
)


@dataclass
class ReproduceConfig:
    """Sizes and seeds of the reproduction.

    Attributes
    ----------
    quick : bool
        Reduced mode (fewer fresh poses, sensitivity cells, precision cells).
    gmf_M : int
        Poses of the GMF theoretical data (the thesis does not state M).
    gmf_seed : int
        Seed of the GMF joint angles (and, after them, of the noise).
    gmf_joint_range_deg : tuple
        Range of every GMF joint, degrees (the thesis does not state it).
    noise_mm : float
        Half-width of the uniform error added to each of x, y, z.
    fresh_poses : int
        Poses, not used for calibration, on which GMF models are compared.
    fresh_seed : int
    units : tuple of str
        Length units of the precision study.
    sens_M, sens_range_deg, sens_seeds : tuples
        Grid of the GMF conditioning sensitivity study (range as half-width).
    stopping_iters : int
        Largest iteration count of the PUMA stopping study.
    """

    quick: bool = False
    gmf_M: int = 30
    gmf_seed: int = 0
    gmf_joint_range_deg: tuple[float, float] = (-90.0, 90.0)
    noise_mm: float = 0.2
    fresh_poses: int = 1000
    fresh_seed: int = 12345
    units: tuple[str, ...] = ("mm", "m", "inch")
    precisions: tuple[str, ...] = ("float64", "float32")
    linear_solvers: tuple[str, ...] = ("qr", "normal")
    scalings: tuple[str, ...] = ("none", "thesis")
    implementations: tuple[str, ...] = ("casadical", "naive")
    sens_M: tuple[int, ...] = (10, 15, 20, 30, 60, 100)
    sens_range_deg: tuple[float, ...] = (30.0, 45.0, 90.0, 180.0)
    sens_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    stopping_iters: int = 20

    @classmethod
    def full(cls) -> "ReproduceConfig":
        """The configuration of the committed ``results/``."""
        return cls()

    @classmethod
    def quick_mode(cls) -> "ReproduceConfig":
        """A reduced configuration that runs end to end in well under two minutes."""
        return cls(quick=True, fresh_poses=50, units=("mm", "inch"), sens_M=(15, 30), sens_range_deg=(45.0, 90.0),
                   sens_seeds=(0,), stopping_iters=8)


@dataclass
class Reproduction:
    """Everything :func:`reproduce` computed (tables, summaries, paths)."""

    config: ReproduceConfig
    out: Path
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    facts: dict[str, Any] = field(default_factory=dict)
    paths: dict[str, Path] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------
# helpers

def _quiet_calibrate(model: RobotModel, meas: Measurements, method: str, **kw) -> CalibrationResult:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return calibrate(model, meas, method, **kw)


def _quiet_prepare(model: RobotModel, meas: Measurements) -> Prepared:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return prepare(model, meas, Options())


def _param_errors(model: RobotModel, eta: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(max |Δr| in deg, max |Δt| in mm) between two eta vectors (internal units, mm)."""
    d = np.asarray(eta, float) - np.asarray(ref, float)
    if not np.all(np.isfinite(d)):
        return float("inf"), float("inf")
    rot = float(np.degrees(np.max(np.abs(d[model.rot_index])))) if model.n_rot else 0.0
    tr = float(np.max(np.abs(d[model.trans_index]))) if model.n_trans else 0.0
    return rot, tr


def _rms(cost_mm2: float, n_rows: int) -> float:
    return math.sqrt(2.0 * cost_mm2 / n_rows) if np.isfinite(cost_mm2) and cost_mm2 >= 0 else float("nan")


def _opt_scaling():
    """``conditioning.optimal_scaling`` if available, else None."""
    try:
        from ..conditioning import optimal_scaling
    except (ImportError, AttributeError):  # pragma: no cover - optional
        return None
    return optimal_scaling


def _singular(A: np.ndarray) -> bool:
    if A.size == 0:
        return False
    s = np.linalg.svd(A * column_norm_scaling(A), compute_uv=False)
    return bool(s[-1] <= SINGULAR_RTOL * s[0])


# ---------------------------------------------------------------------------
# sec. 5.1: the GMF SR-110 theoretical robot

def _gmf_rows(prob, specs, kin: Kinematics, Q_fresh: np.ndarray, p_exact: np.ndarray,
              progress: Callable[[str], None]) -> tuple[pd.DataFrame, dict[str, CalibrationResult]]:
    model = prob.model
    results: dict[str, CalibrationResult] = {}
    for spec in specs:
        progress(f"  GMF {prob.name}: {spec.label}")
        results[spec.label] = _quiet_calibrate(model, prob.data, spec.method, **spec.options)
    ref = results["two-step"]
    p_ref = kin.positions(ref.eta, Q_fresh)
    rows = []
    n_rows = 3 * prob.data.M
    for spec in specs:
        res = results[spec.label]
        finite = bool(np.all(np.isfinite(res.eta)))
        p_fit = kin.positions(res.eta, Q_fresh) if finite else np.full_like(p_exact, np.nan)
        d_exact = np.linalg.norm(p_fit - p_exact, axis=1)
        d_ref = np.linalg.norm(p_fit - p_ref, axis=1)
        rot_err, tr_err = _param_errors(model, res.eta, prob.eta_true)
        rot_ref, tr_ref = _param_errors(model, res.eta, ref.eta)
        rows.append({
            "method": spec.label, "solver": spec.method,
            "options": ";".join(f"{k}={v}" for k, v in spec.options.items()) or "-",
            "converged": bool(res.success), "status": res.status, "iterations": int(res.iterations),
            "cost_mm2": float(res.cost), "rms_residual_mm": _rms(res.cost, n_rows),
            "max_rot_param_err_deg": rot_err, "max_trans_param_err_mm": tr_err,
            "max_pos_diff_exact_mm": float(np.max(d_exact)), "mean_pos_diff_exact_mm": float(np.mean(d_exact)),
            "max_pos_diff_two_step_mm": float(np.max(d_ref)),
            "max_rot_param_diff_two_step_deg": rot_ref, "max_trans_param_diff_two_step_mm": tr_ref,
        })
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
    rng_deg = tuple(cfg.gmf_joint_range_deg)
    clean = gmf_theoretical(cfg.gmf_M, cfg.gmf_seed, 0.0, joint_range_deg=rng_deg)
    noisy = gmf_theoretical(cfg.gmf_M, cfg.gmf_seed, cfg.noise_mm, noise="uniform", joint_range_deg=rng_deg)
    kin = Kinematics(clean.model)
    q_fresh = random_joint_angles(clean.true_model, cfg.fresh_poses, np.random.default_rng(cfg.fresh_seed), rng_deg)
    Q_fresh = clean.model.joints_to_internal(q_fresh)
    p_exact = kin.positions(clean.eta_true, Q_fresh)
    nf, res_clean = _gmf_rows(clean, METHOD_SPECS, kin, Q_fresh, p_exact, progress)
    ny, res_noisy = _gmf_rows(noisy, METHOD_SPECS, kin, Q_fresh, p_exact, progress)
    noise_real = noisy.data.p - clean.data.p
    half = float(max(abs(rng_deg[0]), abs(rng_deg[1])))
    return {"range_half": half, "noise_mm": float(cfg.noise_mm), "noise_free": nf, "noisy": ny,
            "results_clean": res_clean, "results_noisy": res_noisy,
            "clean": clean, "noisy_problem": noisy, "fresh_q_deg": q_fresh,
            "noise_max_abs_mm": float(np.max(np.abs(noise_real))),
            "noise_max_norm_mm": float(np.max(np.linalg.norm(noise_real, axis=1)))}


# ---------------------------------------------------------------------------
# sec. 5.2: the PUMA 560 with real measurements

def puma_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Sec. 5.2: calibrate on ``calibration.csv`` with every method, validate on ``validation.csv``.

    Returns
    -------
    dict
        ``validation`` (per-pose errors, one row per pose × method including
        ``nominal``), ``summary`` (one row per method), ``stopping`` (validation
        error after k iterations of standard and two-step), ``results``,
        ``problem``.
    """
    pu = puma560()
    kin = Kinematics(pu.model)
    Qv = pu.validation.q_internal(pu.model)
    Qc = pu.data.q_internal(pu.model)
    results: dict[str, CalibrationResult] = {}
    for spec in METHOD_SPECS:
        progress(f"  PUMA: {spec.label}")
        results[spec.label] = _quiet_calibrate(pu.model, pu.data, spec.method, **spec.options)

    def val_err(eta):
        d = pu.validation.p - kin.positions(eta, Qv)
        return d, np.linalg.norm(d, axis=1)

    rows = []
    preds = {}
    for label, eta in [("nominal", pu.model.eta_nominal)] + [(s.label, results[s.label].eta) for s in METHOD_SPECS]:
        d, e = val_err(eta)
        preds[label] = pu.validation.p - d
        for k in range(pu.validation.M):
            rows.append({"pose": int(pu.validation.pose[k]), "method": label, "dx_mm": d[k, 0], "dy_mm": d[k, 1],
                         "dz_mm": d[k, 2], "error_mm": e[k]})
    val = pd.DataFrame(rows)
    e_ref = val[val.method == "two-step"]["error_mm"].to_numpy()
    summ = []
    for label in ["nominal"] + [s.label for s in METHOD_SPECS]:
        e = val[val.method == label]["error_mm"].to_numpy()
        res = results.get(label)
        cal = np.linalg.norm(pu.data.p - kin.positions(res.eta if res else pu.model.eta_nominal, Qc), axis=1)
        summ.append({
            "method": label, "solver": res.method if res else "-",
            "converged": bool(res.success) if res else False, "status": res.status if res else "uncalibrated",
            "iterations": int(res.iterations) if res else 0,
            "cost_mm2": float(res.cost) if res else 0.5 * float(np.sum(cal ** 2)),
            "cal_mean_mm": float(cal.mean()), "cal_max_mm": float(cal.max()),
            "val_mean_mm": float(e.mean()), "val_rms_mm": float(np.sqrt(np.mean(e ** 2))), "val_max_mm": float(e.max()),
            "val_mean_minus_two_step_mm": float(e.mean() - e_ref.mean()),
            "max_pose_pred_diff_two_step_mm": float(np.max(np.linalg.norm(preds[label] - preds["two-step"], axis=1))),
        })
    summary = pd.DataFrame(summ)
    stop = []
    for k in range(1, cfg.stopping_iters + 1):
        for label in ("standard", "two-step"):
            spec = next(s for s in METHOD_SPECS if s.label == label)
            r = _quiet_calibrate(pu.model, pu.data, spec.method, max_iter=k, **spec.options)
            _, e = val_err(r.eta)
            stop.append({"method": label, "iterations": k, "cost_mm2": float(r.cost),
                         "val_mean_mm": float(e.mean()), "val_max_mm": float(e.max())})
    stopping = pd.DataFrame(stop)
    return {"validation": val, "summary": summary, "stopping": stopping, "results": results, "problem": pu}


def plot_figure2(validation: pd.DataFrame, path: str | Path) -> Path:
    """The thesis's Figure 2: per-pose validation error, standard vs new method.

    Grouped bars per validation pose, each method's mean as a horizontal
    line, the CMM's 0.1 mm accuracy as a reference line and the nominal
    (uncalibrated) model's errors in an inset.

    Parameters
    ----------
    validation : DataFrame
        ``puma_validation_errors.csv`` (needs methods ``standard``,
        ``two-step`` and ``nominal``).
    path : path-like
        PNG to write.

    Returns
    -------
    Path
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    std = validation[validation.method == "standard"].sort_values("pose")
    new = validation[validation.method == "two-step"].sort_values("pose")
    nom = validation[validation.method == "nominal"].sort_values("pose")
    poses = std["pose"].to_numpy()
    x = np.arange(len(poses))
    w = 0.4
    c_std, c_new = "#3B6FB6", "#E08A2E"
    fig, ax = plt.subplots(figsize=(11.5, 5.4), dpi=130)
    e_s, e_n = std["error_mm"].to_numpy(), new["error_mm"].to_numpy()
    ax.bar(x - w / 2, e_s, w, color=c_std, label="standard method (sec. 2.3)")
    ax.bar(x + w / 2, e_n, w, color=c_new, label="new method (two-step, sec. 4)")
    ax.axhline(e_s.mean(), color=c_std, ls="--", lw=1.6, label=f"mean, standard: {e_s.mean():.3f} mm")
    ax.axhline(e_n.mean(), color=c_new, ls=(0, (2, 3)), lw=1.6, label=f"mean, new: {e_n.mean():.3f} mm")
    ax.axhline(CMM_ACCURACY_MM, color="0.25", ls=":", lw=1.6, label=f"CMM accuracy {CMM_ACCURACY_MM:g} mm")
    ymax = max(e_s.max(), e_n.max())
    ax.set_ylim(0, ymax * 1.85)
    ax.set_xlim(-0.7, len(x) - 0.3)
    ax.set_xticks(x, [str(p) for p in poses])
    ax.set_xlabel("validation pose (appendix C, second half of the data)")
    ax.set_ylabel("position error |p_measured − p_predicted| (mm)")
    diff = float(np.max(np.abs(e_s - e_n)))
    ax.set_title("Figure 2 (reconstructed): PUMA 560 validation errors, standard vs new method\n"
                 "calibrated on the first half of the data (24 poses); "
                 f"largest per-pose difference between the methods {diff:.1e} mm", fontsize=11)
    h, lab = ax.get_legend_handles_labels()
    order = [lab.index(x) for x in lab if not x.startswith(("mean", "CMM"))] + \
        [lab.index(x) for x in lab if x.startswith(("mean", "CMM"))]
    ax.legend([h[i] for i in order], [lab[i] for i in order], loc="upper left", fontsize=9, frameon=True)
    ax.grid(axis="y", color="0.9", lw=0.8)
    ax.set_axisbelow(True)
    ins = ax.inset_axes([0.60, 0.60, 0.385, 0.34])
    e_nom = nom["error_mm"].to_numpy()
    ins.bar(x, e_nom, 0.7, color="0.6")
    ins.axhline(e_nom.mean(), color="0.2", ls="--", lw=1.0)
    ins.set_title(f"nominal (uncalibrated) model: mean {e_nom.mean():.1f} mm", fontsize=8.5)
    ins.set_ylabel("error (mm)", fontsize=8)
    ins.set_xticks(x[::2], [str(p) for p in poses[::2]], fontsize=7)
    ins.tick_params(axis="y", labelsize=7)
    ins.set_ylim(0, e_nom.max() * 1.15)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------
# condition numbers

_MATRICES = (
    ("J", "J, unscaled (eq. 2.12)"),
    ("J_thesis", "J, translational columns × Σ|t| (sec. 3.2.1.2)"),
    ("J_colnorm", "J, unit-norm columns"),
    ("J_optimal", "J, optimal diagonal column scaling (SDP)"),
    ("J_p", "pseudo-Jacobian J_p (eq. 4.8)"),
    ("R_B", "R_B (eq. 4.3)"),
)
_KEY = {"J": "J", "J_thesis": "J_thesis", "J_colnorm": "J_colnorm", "J_p": "Jp", "R_B": "RB"}


def _matrices_at(prep: Prepared, eta_free: np.ndarray) -> dict[str, np.ndarray]:
    mats = calibration_matrices(prep.kin, prep.free_model, eta_free, prep.Q, prep.y)
    return {{"Jp": "J_p", "RB": "R_B"}.get(k, k): A for k, A in mats.items()}


def _cond_rows(robot: str, prep: Prepared, eta_free: np.ndarray, where: str, thesis: dict[str, float],
               note: str = "") -> list[dict]:
    mats = _matrices_at(prep, eta_free)
    opt = _opt_scaling()
    rows = []
    for key, descr in _MATRICES:
        extra = ""
        if key == "J_optimal":
            if opt is None:
                continue
            if _singular(mats["J"]):
                sig, sing = float("inf"), True
                extra = "J is singular: no scaling makes it regular"
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    D, info = opt(mats["J"])
                sig, sing = float(condition_numbers(mats["J"] * D)["sigma"]), False
                extra = f"SDP {info.get('solver')}, status {info.get('status')}"
        else:
            A = mats[key]
            sing = _singular(A)
            sig = float(condition_numbers(A)["sigma"])
        tv = thesis.get(key, float("nan"))
        best, ratio, agree = "", float("nan"), ""
        if np.isfinite(tv):
            if sing:
                best, agree = "n/a", "n/a: singular here"
            else:
                rs, re_ = sig / tv, sig ** 2 / tv
                if abs(math.log(rs)) <= abs(math.log(re_)):
                    best, ratio = "sigma", rs
                else:
                    best, ratio = "eig", re_
                f = max(ratio, 1 / ratio)
                agree = ("within 1 %" if f <= 1.01 else "within 10 %" if f <= 1.1 else "within 2x" if f <= 2
                         else "same order (within 10x)" if f <= 10 else "no")
        n = note
        if sing:
            A = mats["J"] if key == "J_optimal" else mats[key]
            s = np.linalg.svd(A * column_norm_scaling(A), compute_uv=False)
            k = int(np.sum(s <= 1e-9 * s[0]))
            n = (n + "; " if n else "") + (f"exactly singular in exact arithmetic ({k} null direction(s)); "
                                           "the finite value is rounding noise")
        if extra:
            n = (n + "; " if n else "") + extra
        rows.append({"robot": robot, "matrix": key, "description": descr, "evaluated_at": where,
                     "thesis_value": tv, "cond_sigma": sig, "cond_eig": sig ** 2 if np.isfinite(sig) else sig,
                     "best_convention": best, "ours_over_thesis": ratio, "agreement": agree,
                     "numerically_singular": sing, "note": n})
    return rows


def conditioning_study(gmf: dict[str, Any], puma: dict[str, Any]) -> pd.DataFrame:
    """Condition numbers of J (4 scalings), J_p and R_B: GMF and PUMA, at the start and the solution.

    ``cond_sigma`` is σmax/σmin of the matrix, ``cond_eig`` λmax/λmin of its
    normal matrix AᵀA (the thesis's eq. 3.2 applied after "the least
    squares method"), = cond_sigma².

    Parameters
    ----------
    gmf : dict
        Output of :func:`gmf_study` (with ``range_half`` and ``noise_mm``).
    puma : dict
        Output of :func:`puma_study`.

    Returns
    -------
    DataFrame
        One row per robot × matrix × evaluation point (``conditioning.csv``).
    """
    rows: list[dict] = []
    g = gmf["clean"]
    setup = f"M = {g.data.M}, joints uniform in ±{gmf['range_half']:g}°"
    prep = _quiet_prepare(g.model, g.data)
    two = gmf["results_clean"]["two-step"]
    rows += _cond_rows("gmf_sr110", prep, prep.eta0, "start: perturbed B.2 model", THESIS["gmf_cond"], setup)
    rows += _cond_rows("gmf_sr110", prep, two.eta[prep.free], "solution, noise-free data", THESIS["gmf_cond"], setup)
    gn = gmf["noisy_problem"]
    prep_n = _quiet_prepare(gn.model, gn.data)
    rows += _cond_rows("gmf_sr110", prep_n, gmf["results_noisy"]["two-step"].eta[prep_n.free],
                       f"solution, data with ±{gmf['noise_mm']:g} mm error", THESIS["gmf_cond"], setup)
    pu = puma["problem"]
    prep_p = _quiet_prepare(pu.model, pu.data)
    rows += _cond_rows("puma560", prep_p, prep_p.eta0, "start: nominal B.3 model", THESIS["puma_cond"],
                       "24 calibration poses")
    rows += _cond_rows("puma560", prep_p, puma["results"]["two-step"].eta[prep_p.free], "solution",
                       THESIS["puma_cond"], "24 calibration poses")
    return pd.DataFrame(rows)


def sensitivity_study(cfg: ReproduceConfig, progress: Callable[[str], None] = print) -> pd.DataFrame:
    """GMF condition numbers over poses M × joint range × seed, at the start and at the truth.

    The noise-free solution equals the truth, so "solution" values need no
    solve. Columns ``<matrix>_sigma`` are σmax/σmin, ``<matrix>_eig`` λmax/λmin of AᵀA.

    Parameters
    ----------
    cfg : ReproduceConfig
        ``sens_M``, ``sens_range_deg`` (half-widths, degrees) and ``sens_seeds``.
    progress : callable

    Returns
    -------
    DataFrame
        ``conditioning_sensitivity.csv``.
    """
    rows = []
    for M, half, seed in itertools.product(cfg.sens_M, cfg.sens_range_deg, cfg.sens_seeds):
        progress(f"  sensitivity M={M} ±{half:g}° seed={seed}")
        p = gmf_theoretical(M, seed, 0.0, joint_range_deg=(-half, half))
        prep = _quiet_prepare(p.model, p.data)
        for where, eta in (("start", prep.eta0), ("solution", p.eta_true[prep.free])):
            mats = _matrices_at(prep, eta)
            row: dict[str, Any] = {"M_poses": M, "joint_range_deg": half, "seed": seed, "evaluated_at": where}
            for key in ("J", "J_thesis", "J_p", "R_B"):
                s = float(condition_numbers(mats[key])["sigma"])
                row[f"{key}_sigma"] = s
                row[f"{key}_eig"] = s * s
            rows.append(row)
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------
# does the standard method need scaling?

def naive_gauss_newton(prep: Prepared, opts: Options, precision: str = "float64", linear_solver: str = "qr",
                       scaling: str = "none") -> dict[str, Any]:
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
        d = D * np.asarray(z, float)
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
    return {"status": status, "success": status.startswith("converged"), "iterations": it, "eta": eta,
            "cost": cost}


def _precision_cases(gmf: dict[str, Any], puma: dict[str, Any]) -> list[dict[str, Any]]:
    """(robot, noise) cases: model, data, truth (or None) and the reference solution source."""
    g, gn = gmf["clean"], gmf["noisy_problem"]
    pu = puma["problem"]
    eta_puma = puma["results"]["standard"].eta
    syn = simulate_measurements(pu.model.with_parameters(eta_puma), pu.data.M, q_deg=pu.data.q)
    syn.pose = pu.data.pose.copy()
    return [
        {"robot": "gmf_sr110", "noise": "none", "model": g.model, "data": g.data, "truth": g.eta_true},
        {"robot": "gmf_sr110", "noise": f"uniform ±{gmf['noise_mm']:g} mm", "model": gn.model, "data": gn.data,
         "truth": gn.eta_true},
        {"robot": "puma560", "noise": "none (synthetic from calibrated parameters)", "model": pu.model, "data": syn,
         "truth": eta_puma},
        {"robot": "puma560", "noise": "real CMM data", "model": pu.model, "data": pu.data, "truth": None},
    ]


def precision_study(cfg: ReproduceConfig, gmf: dict[str, Any], puma: dict[str, Any],
                    progress: Callable[[str], None] = print) -> pd.DataFrame:
    """The standard method across precision × linear solver × scaling × robot × noise × unit × implementation.

    For each (robot, noise) case the reference is the library's float64,
    QR, unscaled solution in mm. Parameter errors are against the truth for
    the GMF and against that reference for the PUMA (whose truth is
    unknown); costs are converted back to mm². ``at_minimum``: the final
    cost is within 1e-6 (relative) + 1e-9 mm² of the reference cost.

    Parameters
    ----------
    cfg : ReproduceConfig
        The grid (``units``, ``precisions``, ``linear_solvers``, ``scalings``,
        ``implementations``).
    gmf, puma : dict
        Outputs of :func:`gmf_study` and :func:`puma_study` (problems and
        the calibrated PUMA parameters for the synthetic case).
    progress : callable

    Returns
    -------
    DataFrame
        ``precision_study.csv``, one row per run.
    """
    opts = Options()
    rows = []
    for case in _precision_cases(gmf, puma):
        model, data = case["model"], case["data"]
        ref = _quiet_calibrate(model, data, "standard", scaling="none", linear_solver="qr", precision="float64")
        truth = case["truth"] if case["robot"] == "gmf_sr110" else ref.eta
        err_vs = "truth" if case["robot"] == "gmf_sr110" else "float64-QR-mm solution"
        n_rows = 3 * data.M
        for unit in cfg.units:
            f = unit_factor(unit)
            m_u, d_u = rescale_lengths(model, data, f)
            prep = _quiet_prepare(m_u, d_u)
            progress(f"  precision study: {case['robot']}, {case['noise']}, {unit}")
            for impl, prec, ls, sc in itertools.product(cfg.implementations, cfg.precisions, cfg.linear_solvers,
                                                        cfg.scalings):
                if impl == "casadical":
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        from ..solvers import solve_prepared
                        res = solve_prepared(prep, "standard", opts, scaling=sc, linear_solver=ls, precision=prec)
                    status, ok, its, eta_full, cost = res.status, res.success, res.iterations, res.eta, res.cost
                    eta_free = eta_full[prep.free]
                else:
                    out = naive_gauss_newton(prep, opts, prec, ls, sc)
                    status, ok, its, cost = out["status"], out["success"], out["iterations"], out["cost"]
                    eta_free = out["eta"]
                    eta_full = prep.full_eta(eta_free)
                cost_mm2 = cost / f ** 2 if np.isfinite(cost) else float("inf")
                eta_mm = rescale_eta(model, eta_full, 1.0 / f)
                rot_err, tr_err = _param_errors(model, eta_mm, truth)
                at_min = bool(np.isfinite(cost_mm2) and cost_mm2 <= ref.cost * (1 + 1e-6) + 1e-9)
                cJ = cJt = cJp = cRB = float("nan")
                if np.all(np.isfinite(eta_free)) and np.max(np.abs(eta_free)) < 1e12:
                    try:
                        with np.errstate(all="ignore"):
                            c = conditioning_at(prep, eta_free)
                        cJ, cJt, cJp, cRB = (c.get("cond_J", np.nan), c.get("cond_J_thesis", np.nan),
                                             c.get("cond_Jp", np.nan), c.get("cond_RB", np.nan))
                    except (np.linalg.LinAlgError, ValueError):
                        pass
                rows.append({
                    "robot": case["robot"], "noise": case["noise"], "unit": unit, "implementation": impl,
                    "precision": prec, "linear_solver": ls, "scaling": sc, "status": status,
                    "converged": bool(ok), "at_minimum": at_min, "iterations": int(its), "cost_mm2": cost_mm2,
                    "rms_residual_mm": _rms(cost_mm2, n_rows), "param_err_rot_deg": rot_err,
                    "param_err_trans_mm": tr_err, "param_err_vs": err_vs,
                    "cond_J_sigma": cJ, "cond_J_thesis_sigma": cJt, "cond_Jp_sigma": cJp, "cond_RB_sigma": cRB,
                })
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------
# checks of the "modern terms" account

def _varpro_checks(puma: dict[str, Any]) -> dict[str, float]:
    """At the PUMA solution: J_p = −(Kaufman Jacobian); size of the Golub–Pereyra extra term;
    two-step = undamped Gauss–Newton with Kaufman's Jacobian."""
    from ..solvers.common import project_out, separable_pieces
    from ..solvers.varpro import golub_pereyra_jacobian, kaufman_jacobian

    pu = puma["problem"]
    prep = _quiet_prepare(pu.model, pu.data)
    fm = prep.free_model
    eta = puma["results"]["two-step"].eta[prep.free]
    r, _ = fm.split(eta)
    sp = separable_pieces(prep.kin, fm, r, prep.Q, prep.y)
    Jp = project_out(prep.kin.drc_batch(r, sp["t"], prep.Q), sp["Q"])
    JK, _ = kaufman_jacobian(prep.kin, r, prep.Q, prep.y, sp)
    JG, _ = golub_pereyra_jacobian(prep.kin, r, prep.Q, prep.y, sp)
    gn = _quiet_calibrate(pu.model, pu.data, "varpro", jacobian="kaufman", damping="none")
    two = puma["results"]["two-step"]
    return {
        "jp_vs_kaufman_rel": float(np.linalg.norm(Jp + JK) / np.linalg.norm(Jp)),
        "gp_term_rel": float(np.linalg.norm(JG - JK) / np.linalg.norm(JK)),
        "gn_kaufman_iterations": int(gn.iterations), "two_step_iterations": int(two.iterations),
        "gn_kaufman_max_param_diff_deg": _param_errors(pu.model, gn.eta, two.eta)[0],
        "gn_kaufman_max_param_diff_mm": _param_errors(pu.model, gn.eta, two.eta)[1],
    }


def _unit_invariance(prec: pd.DataFrame) -> pd.DataFrame:
    """Spread over length units of the condition numbers at the float64 QR unscaled library solutions."""
    sel = prec[(prec.implementation == "casadical") & (prec.precision == "float64") & (prec.linear_solver == "qr")
               & (prec.scaling == "none")]
    rows = []
    for (robot, noise), g in sel.groupby(["robot", "noise"], sort=False):
        row = {"robot": robot, "noise": noise}
        for c in ("cond_J_sigma", "cond_J_thesis_sigma", "cond_Jp_sigma", "cond_RB_sigma"):
            v = g[c].to_numpy(float)
            row[c + "_min"] = float(np.min(v))
            row[c + "_max"] = float(np.max(v))
            row[c + "_rel_spread"] = float((np.max(v) - np.min(v)) / np.min(v))
        row["by_unit"] = {u: float(x) for u, x in zip(g.unit, g.cond_J_sigma)}
        rows.append(row)
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------
# the report

def _g(x: Any, n: int = 4) -> str:
    """A number with ``n`` significant digits ('∞', 'n/a' for inf / NaN)."""
    if x is None:
        return "n/a"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    x = float(x)
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "∞"
    if x == 0:
        return "0"
    if 1e-3 <= abs(x) < max(1e4, 10.0 ** n):
        return f"{x:.{n}g}"
    m, e = f"{x:.{max(n - 1, 0)}e}".split("e")
    return f"{m}·10^{int(e)}"


def _t(x: float) -> str:
    """A figure quoted by the thesis, with the digits the thesis gives."""
    x = float(x)
    p = next(p for p in range(1, 18) if float(f"{x:.{p}g}") == x)
    s = f"{x:.{p}g}" if 1e-3 <= abs(x) < 1e6 else f"{x:.{max(p - 1, 0)}e}"
    if "e" in s:
        m, e = s.split("e")
        return (f"{m}·10^{int(e)}" if m != "1" else f"10^{int(e)}")
    return s


def _md_table(df: pd.DataFrame, cols: list[str], headers: list[str] | None = None,
              fmt: dict[str, Callable[[Any], str]] | None = None) -> str:
    headers = headers or cols
    fmt = fmt or {}
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if c in fmt:
                cells.append(fmt[c](v))
            elif isinstance(v, (bool, np.bool_)):
                cells.append("yes" if v else "no")
            elif isinstance(v, (int, np.integer)):
                cells.append(str(int(v)))
            elif isinstance(v, (float, np.floating)):
                cells.append(_g(v))
            else:
                cells.append(str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _cond_lookup(cond: pd.DataFrame, robot: str, matrix: str, where_prefix: str) -> pd.Series:
    sel = cond[(cond.robot == robot) & (cond.matrix == matrix) & cond.evaluated_at.str.startswith(where_prefix)]
    return sel.iloc[0]


def _verdict(ok: bool, partly: bool = False) -> str:
    return "agree" if ok else ("partly" if partly else "disagree")


def write_report(rep: Reproduction) -> Path:
    """Write ``REPORT.md`` from the computed tables and facts of ``rep``.

    Parameters
    ----------
    rep : Reproduction
        With every table and the facts computed by :func:`reproduce`.

    Returns
    -------
    Path
    """
    cfg, T, F = rep.config, rep.tables, rep.facts
    nf, ny = T["gmf_noise_free"], T["gmf_noisy"]
    summ, stop = T["puma_summary"], T["puma_stopping"]
    cond, prec = T["conditioning"], T["precision_study"]
    inv = F["unit_invariance"]
    vp = F["varpro"]
    half = F["gmf_range_half"]
    L: list[str] = []
    add = L.append

    # --- headline numbers -------------------------------------------------
    s_idx = summ.set_index("method")
    methods = [s.label for s in METHOD_SPECS]
    cal_methods = s_idx.loc[methods]
    v_means = cal_methods["val_mean_mm"].to_numpy(float)
    v_maxs = cal_methods["val_max_mm"].to_numpy(float)
    spread_mean = float(v_means.max() - v_means.min())
    max_pred_diff = float(cal_methods["max_pose_pred_diff_two_step_mm"].max())
    std_minus_new = float(s_idx.loc["standard", "val_mean_mm"] - s_idx.loc["two-step", "val_mean_mm"])
    nominal_mean = float(s_idx.loc["nominal", "val_mean_mm"])
    nominal_max = float(s_idx.loc["nominal", "val_max_mm"])
    all_conv_puma = bool(cal_methods["converged"].all())

    add("# Reproduction of Ives (1995), *Robot Calibration without Scaling*, section 5")
    add("")
    add(f"Generated by `casadical reproduce{' --quick' if cfg.quick else ''}` "
        f"({'quick' if cfg.quick else 'full'} mode) — every number below is formatted from a value computed "
        "by `casadical/studies/reproduce.py`; the only constants are the thesis's own figures. Re-running the command "
        "regenerates this file, the CSV tables and Figure 2 (fixed seeds).")
    add("")
    add("## Headline")
    add("")
    add(f"* **PUMA 560, real CMM data (sec. 5.2)**: calibrated on the 24 calibration poses and validated on the "
        f"23 validation poses, {'every method converges and gives' if all_conv_puma else 'the methods give'} a "
        f"validation error of **{_g(v_means.mean())} mm mean, "
        f"{_g(v_maxs.mean())} mm max** (spread of the means over the {len(methods)} methods: {_g(spread_mean, 2)} mm; "
        f"largest per-pose difference of predicted positions from the two-step model: {_g(max_pred_diff, 2)} mm). "
        f"The nominal (uncalibrated) model's error is {_g(nominal_mean)} mm mean, {_g(nominal_max)} mm max.")
    add(f"* The thesis's \"standard method is less than {_t(THESIS['puma_std_better_mm'])} mm better\" does **not** "
        f"appear: iterated to convergence, both methods minimise the same function and reach the same minimiser "
        f"(standard − two-step mean validation error = {_g(std_minus_new, 2)} mm). Stopped early they differ: "
        f"after {F['stop_k_near']} iterations by {_g(F['stop_diff_near'], 2)} mm (see *Stopping points*) — different "
        "stopping points are the likely source of the thesis's difference.")
    n_conv = int(nf.converged.sum())
    add(f"* **GMF SR-110, theoretical data (sec. 5.1)**: {n_conv} of {len(nf)} methods converge from the perturbed "
        f"B.2 model and recover the exact parameters to {_g(F['gmf_nf_max_rot_err'], 2)}° / "
        f"{_g(F['gmf_nf_max_tr_err'], 2)} mm "
        + (f"— including the **unscaled standard method, which the thesis says does not converge** "
           f"({int(nf.set_index('method').loc['standard', 'iterations'])} iterations here)."
           if bool(nf.set_index("method").loc["standard", "converged"]) else
           "; the unscaled standard method does not converge, as the thesis says."))
    lib_un_ok = F["prec_lib_unscaled_reached"] == F["prec_lib_unscaled_cells"]
    add(f"* **{'Scaling is not needed' if lib_un_ok else 'Scaling is sometimes needed'}** by the library's standard "
        f"method: {F['prec_lib_unscaled_reached']} of its {F['prec_lib_unscaled_cells']} unscaled runs in the "
        "precision "
        f"study (float64/float32 × QR/normal equations × GMF/PUMA × noise × {'/'.join(cfg.units)}) reach the "
        f"least-squares minimum ({F['prec_lib_reached']} of {F['prec_lib_cells']} with and without scaling). What "
        f"breaks the standard method is a *singular start* (the PUMA's nominal model) solved without a rank "
        f"safeguard: {F['prec_naive_fail_puma']} of {F['prec_naive_cells_puma']} PUMA runs of a plain 1995-style "
        f"Gauss–Newton loop fail — {F['naive_fail_pattern']}.")
    add("")

    # --- claims table --------------------------------------------------------
    add("## The thesis's claims, one by one")
    add("")
    add("| # | Thesis (section) | Thesis's figure | Ours | Verdict | Why |")
    add("|---|---|---|---|---|---|")
    claims = F["claims"]
    for i, c in enumerate(claims, 1):
        add(f"| {i} | {c['claim']} | {c['thesis']} | {c['ours']} | **{c['verdict']}** | {c['why']} |")
    add("")

    # --- 5.1 ---------------------------------------------------------------
    add("## 5.1 GMF SR-110 theoretical robot")
    add("")
    add(f"Set-up (the thesis states neither the number of poses nor the joint ranges): the *actual* robot is "
        f"`problems/gmf_sr110/nominal.txt` (the B.2 values rounded to the nominal design, see its README); "
        f"theoretical measurements are its forward solutions at **M = {cfg.gmf_M} poses** with every joint uniform in "
        f"**±{_g(half)}°** (seed {cfg.gmf_seed}); the calibration starts from the perturbed appendix B.2 model. "
        f"Models are compared by forward solutions on **{cfg.fresh_poses} fresh poses** (seed {cfg.fresh_seed}, same "
        f"range) that were not used for calibration.")
    add("")
    add("### 5.1.1 Without measurement error (`gmf_noise_free.csv`)")
    add("")
    add(_md_table(nf, ["method", "converged", "iterations", "cost_mm2", "max_rot_param_err_deg",
                       "max_trans_param_err_mm", "max_pos_diff_exact_mm"],
                  ["method", "converged", "iterations", "final cost (mm²)", "largest rot. param. error (°)",
                   "largest transl. param. error (mm)", "max position diff. to exact model, fresh poses (mm)"]))
    add("")
    add("### 5.1.2 With measurement error (`gmf_noisy.csv`)")
    add("")
    add(f"Artificial error: each of x, y, z of every pose independently **uniform in ±{_g(cfg.noise_mm)} mm** "
        f"(largest drawn |component| {_g(F['noise_max_abs'])} mm, largest error vector length "
        f"{_g(F['noise_max_norm'])} mm — the thesis says \"approximately 2 tenths of a millimeter or less\"). "
        "The same data set is used by every method.")
    add("")
    add(_md_table(ny, ["method", "converged", "iterations", "cost_mm2", "max_pos_diff_exact_mm",
                       "mean_pos_diff_exact_mm", "max_pos_diff_two_step_mm"],
                  ["method", "converged", "iterations", "final cost (mm²)", "max diff. to exact model (mm)",
                   "mean diff. to exact model (mm)", "max diff. to two-step model (mm)"]))
    add("")
    add(f"The identified models differ from the exact one by up to {_g(F['gmf_ny_max_exact'], 3)} mm on fresh poses "
        f"(the effect of the ±{_g(cfg.noise_mm)} mm error), but from *each other* by at most "
        f"{_g(F['gmf_ny_max_between'], 2)} mm: all methods find the same least-squares minimiser, and what is left "
        "is their stopping tolerance.")
    add("")

    # --- 5.2 ------------------------------------------------------------------
    add("## 5.2 PUMA 560 with real measurements (`puma_validation_errors.csv`, `puma_summary.csv`)")
    add("")
    add("Calibrated on `problems/puma560/calibration.csv` (24 poses, appendix C, first half) from the nominal B.3 "
        "model, validated on `validation.csv` (23 poses, second half); error = length of the translation part of "
        "eq. 2.6 (measured − predicted position).")
    add("")
    add(_md_table(summ, ["method", "converged", "iterations", "cost_mm2", "cal_mean_mm", "val_mean_mm", "val_max_mm",
                         "val_mean_minus_two_step_mm", "max_pose_pred_diff_two_step_mm"],
                  ["method", "converged", "iterations", "cost (mm²)", "calibration mean (mm)",
                   "validation mean (mm)", "validation max (mm)", "mean − two-step mean (mm)",
                   "max per-pose prediction diff. to two-step (mm)"]))
    add("")
    add("![Figure 2 (reconstructed): PUMA 560 validation error per pose, standard vs new method]"
        "(figure2_puma_validation.png)")
    add("")
    add(f"*Figure 2 (reconstructed; the original is lost from the text).* Bars: per-pose validation error of the "
        "standard and the new (two-step) method; dashed lines: their means "
        f"({_g(s_idx.loc['standard', 'val_mean_mm'])} "
        f"and {_g(s_idx.loc['two-step', 'val_mean_mm'])} mm — they coincide); dotted line: the CMM's claimed "
        f"accuracy {_t(CMM_ACCURACY_MM)} mm; inset: the nominal model ({_g(nominal_mean)} mm mean).")
    add("")
    add("### Stopping points (`puma_stopping.csv`)")
    add("")
    add("Mean validation error after k iterations (each run restarted from the nominal model with `max_iter = k`):")
    add("")
    piv = stop.pivot(index="iterations", columns="method", values="val_mean_mm").reset_index()
    piv["difference_mm"] = piv["standard"] - piv["two-step"]
    cpiv = stop.pivot(index="iterations", columns="method", values="cost_mm2").reset_index()
    piv["cost_standard"] = cpiv["standard"]
    piv["cost_two_step"] = cpiv["two-step"]
    add(_md_table(piv, ["iterations", "cost_standard", "standard", "cost_two_step", "two-step", "difference_mm"],
                  ["k", "standard: cost (mm²)", "standard: val. mean (mm)", "two-step: cost (mm²)",
                   "two-step: val. mean (mm)", "standard − two-step (mm)"],
                  fmt={"iterations": lambda v: str(int(v))}))
    add("")
    add(f"Differences of the thesis's size ({_t(THESIS['puma_std_better_mm'])} mm) appear only when the methods are "
        f"stopped early: after {F['stop_k_near']} iterations standard − two-step is {_g(F['stop_diff_near'], 2)} mm "
        f"(after {F['stop_k_at_max']}: {_g(F['stop_diff_at_max'], 2)} mm); from k = {F['stop_k_below_001']} on it "
        f"stays below 0.001 mm. Over every pair of stopping points (k_standard, k_two-step) ≥ 2, including "
        f"convergence, the standard method is better by at most {_g(F['stop_std_better_max'], 2)} mm and the new "
        f"method by at most {_g(F['stop_new_better_max'], 2)} mm: early stopping produces differences of the "
        "thesis's order, though here rather in the new method's favour, so the thesis's sign is not reproduced "
        "(its stopping rule, Jacobian and arithmetic are not given). The two-step method's cost falls faster in the "
        "first iterations (each step re-solves all translations exactly), so at a loose tolerance the two methods "
        "stop at different points, and the validation error is not monotone along the iterations. Once both "
        "converge, measurement error affects them identically — the thesis's explanation (\"driven by different "
        "mechanisms\") concerns the path, not the minimiser, which is a property of the cost function.")
    add("")

    # --- conditioning ----------------------------------------------------------
    add("## Condition numbers (`conditioning.csv`, `conditioning_sensitivity.csv`)")
    add("")
    add("The thesis defines cond = λmax/λmin (eq. 3.2) of the matrix \"after the least squares method\" (i.e. of AᵀA). "
        "We give both conventions: σ = σmax/σmin of the matrix itself and λ = λmax/λmin of AᵀA = σ². "
        "*best* says which convention is closer to the thesis's figure, *ours/thesis* by how much.")
    add("")
    shown = cond[np.isfinite(cond.thesis_value.to_numpy(float)) | (cond.matrix.isin(["J_colnorm", "J_optimal"]))]
    add(_md_table(shown, ["robot", "matrix", "evaluated_at", "thesis_value", "cond_sigma", "cond_eig",
                          "best_convention", "ours_over_thesis", "agreement"],
                  ["robot", "matrix", "evaluated at", "thesis", "ours σ", "ours λ", "best", "ours/thesis", "agreement"],
                  fmt={"thesis_value": lambda v: _t(v) if np.isfinite(v) else "—",
                       "ours_over_thesis": lambda v: _g(v, 3) if np.isfinite(v) else "—",
                       "best_convention": lambda v: v or "—", "agreement": lambda v: v or "—"}))
    add("")
    add(F["cond_text"])
    add("")
    add("### Sensitivity of the GMF numbers to M and the joint range")
    add("")
    add(f"Median over seeds {', '.join(str(s) for s in cfg.sens_seeds)} of σ-convention condition numbers at the "
        "*start* (perturbed B.2 model); the thesis's figures are "
        + ", ".join(f"{k} {_t(v)}" for k, v in THESIS["gmf_cond"].items()) + ". "
        "This grid is exploration, not tuning: the main GMF case above keeps the library default.")
    add("")
    add(_md_table(F["sens_summary"], ["M_poses", "joint_range_deg", "J_sigma", "J_thesis_sigma", "J_p_sigma",
                                      "R_B_sigma", "J_eig"],
                  ["M", "range ± (°)", "J σ", "J thesis-scaled σ", "J_p σ", "R_B σ", "J λ"],
                  fmt={"M_poses": lambda v: str(int(v)), "joint_range_deg": lambda v: _g(v)}))
    add("")
    add(F["sens_text"])
    add("")

    # --- precision study ---------------------------------------------------------
    add("## Does the standard method need scaling? (`precision_study.csv`)")
    add("")
    add(f"Grid: implementation ({', '.join(cfg.implementations)}) × precision ({', '.join(cfg.precisions)}) × linear "
        f"solver ({', '.join(cfg.linear_solvers)}) × scaling ({', '.join(cfg.scalings)}) × robot (GMF, PUMA) × noise "
        f"(GMF: none / uniform ±{_g(cfg.noise_mm)} mm; PUMA: synthetic data from the calibrated parameters at the 24 "
        f"calibration joint sets / the real data) × length unit ({', '.join(cfg.units)}) = {len(prec)} runs. "
        "*casadical* is the library's standard solver (rank-revealing: a singular J gets a minimum-norm step); "
        "*naive* is the same Gauss–Newton loop without that safeguard (QR + triangular solve, or Gaussian "
        "elimination with partial pivoting on JᵀJ), as a 1995 code would be. float32 means the linear algebra of "
        "each step is done in single precision (the step and cost tolerances are relaxed to 10⁻⁶ there). "
        "Costs are converted back to mm², parameter errors to mm and degrees.")
    add("")
    add(_md_table(F["prec_summary"], ["implementation", "robot", "noise", "runs", "converged", "at_minimum",
                                      "failing_cells"],
                  ["implementation", "robot", "noise", "runs", "converged", "reached the minimum",
                   "cells that do not"]))
    add("")
    add(F["prec_text"])
    add("")
    add("**Invariance to the length unit** (library, float64, QR, unscaled, at each unit's solution):")
    add("")
    inv2 = inv.copy()
    inv2["J_by_unit"] = inv2["by_unit"].apply(lambda d: ", ".join(f"{u}: {_g(v)}" for u, v in d.items()))
    add(_md_table(inv2, ["robot", "noise", "J_by_unit", "cond_J_thesis_sigma_rel_spread", "cond_Jp_sigma_rel_spread",
                         "cond_RB_sigma_rel_spread"],
                  ["robot", "noise", "cond(J) σ by unit", "rel. spread cond(J thesis-scaled)", "rel. spread cond(J_p)",
                   "rel. spread cond(R_B)"],
                  fmt={c: (lambda v: _g(v, 2)) for c in ["cond_J_thesis_sigma_rel_spread", "cond_Jp_sigma_rel_spread",
                                                          "cond_RB_sigma_rel_spread"]}))
    add("")
    add("Why: R_B multiplies the translations to give positions, so its entries are dimensionless (sums of products "
        "of sines and cosines) — a change of unit does not touch it. Every column of J_p is ∂p/∂r_j: length per "
        "radian, so a change of unit multiplies *all* columns by the same factor and cond(J_p) is unchanged. The "
        "same holds for the thesis-scaled J, whose translational columns are multiplied by Σ|t|, itself a length. "
        "The columns of the unscaled J mix ∂p/∂r (length) and ∂p/∂t (dimensionless): changing the unit rescales "
        f"only the first group, so cond(J) changes — of the units tried it is smallest in {F['best_unit']} (lever "
        "arms of order one), which is all that \"converting mm to inches\" does to J. The solution itself is "
        "unit-invariant: over every float64 library run that reaches the minimum, in every unit, the PUMA "
        f"parameters (converted back to mm) stay within {_g(F['unit_param_spread_deg'], 2)}° / "
        f"{_g(F['unit_param_spread_mm'], 2)} mm of the mm solution.")
    add("")

    # --- modern terms --------------------------------------------------------------
    add("## The new method in modern terms")
    add("")
    add("The tool position is linear in the translational parameters t for fixed rotational parameters r "
        "(eq. 4.1–4.2): P_B = R_B(r)·t + c_B(r). This is a *separable* nonlinear least-squares problem, and the "
        "thesis's procedure is **variable projection** (Golub & Pereyra 1973) with **Kaufman's (1975) Jacobian**:")
    add("")
    add("* Step 1 (sec. 4.1) eliminates t: t(r) = R_B⁺(P_B − c_B), leaving the projected residual "
        "ρ(r) = P⊥(r)·(P_B − c_B(r)) with P⊥ = I − R_B R_B⁺.")
    add("* Step 2 (sec. 4.2): eq. 4.9 gives ∂t/∂r_j = −R_B⁺ (∂R_B/∂r_j) t, so eq. 4.8 is "
        "J_p = P⊥ · ∂(R_B t + c_B)/∂r — exactly Kaufman's approximation of ∂ρ/∂r (up to sign). The exact "
        "Golub–Pereyra Jacobian adds the term −(R_B⁺)ᵀ(∂R_B/∂r)ᵀρ, which vanishes when the residual ρ does.")
    add("* The two-step iteration J_p Δr = E_N is therefore **Gauss–Newton on the variable-projection functional "
        "½‖ρ(r)‖² with Kaufman's Jacobian**; it has the same minimisers as the full problem in (r, t).")
    add("")
    add(f"Checked at the PUMA solution: ‖J_p + J_Kaufman‖/‖J_p‖ = {_g(vp['jp_vs_kaufman_rel'], 2)}; the "
        f"Golub–Pereyra term is {_g(vp['gp_term_rel'], 2)} of ‖J_Kaufman‖ (small because the residual is); "
        f"undamped Gauss–Newton with Kaufman's Jacobian (`varpro`, `damping='none'`) takes "
        f"{vp['gn_kaufman_iterations']} iterations against the two-step method's {vp['two_step_iterations']}, and "
        f"their parameters agree to {_g(vp['gn_kaufman_max_param_diff_deg'], 2)}° / "
        f"{_g(vp['gn_kaufman_max_param_diff_mm'], 2)} mm. "
        "The condition-number gain is the classical one of variable projection: the N_R-column J_p "
        "carries only one kind of unit, while the well-conditioned linear sub-problem (R_B) is solved exactly.")
    add("")

    # --- files -------------------------------------------------------------------
    add("## Files and columns")
    add("")
    add("Condition numbers are dimensionless: `*_sigma` / `cond_sigma` = σmax/σmin of the matrix, `*_eig` / "
        "`cond_eig` = λmax/λmin of AᵀA. Other columns carry their unit as a suffix (`_mm`, `_mm2`, `_deg`); "
        "`iterations`, `M_poses`, `seed`, `pose` are counts/labels.")
    add("")
    for name, descr in [
        ("gmf_noise_free.csv", "sec. 5.1.1, one row per method"),
        ("gmf_noisy.csv", f"sec. 5.1.2 (uniform ±{_g(cfg.noise_mm)} mm), one row per method"),
        ("puma_validation_errors.csv", "pose, method, dx_mm, dy_mm, dz_mm, error_mm (measured − predicted), "
                                       "methods incl. `nominal`"),
        ("puma_summary.csv", "one row per method (calibration and validation statistics)"),
        ("puma_stopping.csv", "validation error after k iterations"),
        ("figure2_puma_validation.png", "Figure 2, reconstructed"),
        ("conditioning.csv", "robot × matrix × evaluation point, thesis value, both conventions"),
        ("conditioning_sensitivity.csv", "GMF condition numbers over M × joint range × seed"),
        ("precision_study.csv", "one row per run of the scaling/precision/unit study"),
    ]:
        add(f"* `{name}` — {descr}")
    add("")
    add("## Run")
    add("")
    add(", ".join(f"{k} {v:.1f} s" for k, v in rep.timings.items()) + ".")
    add("")
    path = rep.out / "REPORT.md"
    path.write_text("\n".join(L))
    return path


# ---------------------------------------------------------------------------
# facts and claims (computed verdicts)

def _facts(rep: Reproduction, gmf: dict[str, Any], puma: dict[str, Any]) -> None:
    cfg, T, F = rep.config, rep.tables, rep.facts
    nf, ny = T["gmf_noise_free"], T["gmf_noisy"]
    summ, stop, cond, sens, prec = (T["puma_summary"], T["puma_stopping"], T["conditioning"],
                                    T["conditioning_sensitivity"], T["precision_study"])
    F["gmf_range_half"] = gmf["range_half"]
    F["noise_max_abs"] = gmf["noise_max_abs_mm"]
    F["noise_max_norm"] = gmf["noise_max_norm_mm"]
    conv_nf = nf[nf.converged]
    F["gmf_nf_max_rot_err"] = float(conv_nf.max_rot_param_err_deg.max())
    F["gmf_nf_max_tr_err"] = float(conv_nf.max_trans_param_err_mm.max())
    conv_ny = ny[ny.converged]
    F["gmf_ny_max_exact"] = float(conv_ny.max_pos_diff_exact_mm.max())
    F["gmf_ny_max_between"] = float(conv_ny.max_pos_diff_two_step_mm.max())
    F["gmf_nf_max_between"] = float(conv_nf.max_pos_diff_two_step_mm.max())

    # stopping study
    piv = stop.pivot(index="iterations", columns="method", values="val_mean_mm")
    d = (piv["standard"] - piv["two-step"]).abs()
    F["stop_max_diff"] = float(d.max())
    F["stop_k_at_max"] = int(d.idxmax())
    F["stop_diff_at_max"] = float((piv["standard"] - piv["two-step"]).loc[d.idxmax()])
    k_near = int((d - THESIS["puma_std_better_mm"]).abs().idxmin())
    F["stop_k_near"] = k_near
    F["stop_diff_near"] = float((piv["standard"] - piv["two-step"]).loc[k_near])
    ks = list(d.index)
    F["stop_k_below_001"] = next((k for k in ks if bool((d.loc[k:] < 1e-3).all())), int(max(ks)))
    # every pair of stopping points (k_standard, k_two_step), k >= 2, and the converged runs
    s_std = list(piv["standard"].loc[2:]) + [float(summ.set_index("method").loc["standard", "val_mean_mm"])]
    s_new = list(piv["two-step"].loc[2:]) + [float(summ.set_index("method").loc["two-step", "val_mean_mm"])]
    F["stop_std_better_max"] = float(max(b - a for a in s_std for b in s_new))
    F["stop_new_better_max"] = float(max(a - b for a in s_std for b in s_new))
    # precision study summaries
    prec = prec.copy()
    prec["reached"] = prec.converged & prec.at_minimum
    lib = prec[prec.implementation == "casadical"]
    F["prec_lib_cells"] = int(len(lib))
    F["prec_lib_reached"] = int(lib.reached.sum())
    lib_un = lib[lib.scaling == "none"]
    F["puma_lib_unscaled_cells"] = int((lib_un.robot == "puma560").sum())
    F["puma_lib_unscaled_reached"] = int(lib_un[lib_un.robot == "puma560"].reached.sum())
    F["prec_lib_unscaled_cells"] = int(len(lib_un))
    F["prec_lib_unscaled_reached"] = int(lib_un.reached.sum())
    nv = prec[(prec.implementation == "naive") & (prec.robot == "puma560")]
    F["prec_naive_cells_puma"] = int(len(nv))
    F["prec_naive_fail_puma"] = int((~nv.reached).sum())
    bad = nv[~nv.reached]
    pattern = []
    for col, label in (("linear_solver", "linear solver"), ("unit", "unit"), ("scaling", "scaling"),
                       ("precision", "precision"), ("noise", "data set")):
        vals = sorted(set(bad[col]))
        allv = sorted(set(nv[col]))
        if len(bad) and vals == allv:
            pattern.append(f"every {label}")
        elif len(bad):
            pattern.append(f"{label} {'/'.join(vals)} only")
    F["naive_fail_pattern"] = ", ".join(pattern) if pattern else "none fail"
    pu = puma["problem"]
    prep = _quiet_prepare(pu.model, pu.data)
    _, J0 = prep.kin.jacobian_batch(prep.eta0, prep.Q)
    _, sv, Vt = np.linalg.svd(J0 * column_norm_scaling(J0))
    k0 = int(np.sum(sv <= 1e-9 * sv[0]))
    involved = sorted({prep.free_model.names[i] for v in Vt[len(sv) - k0:] for i in np.flatnonzero(np.abs(v) > 0.05)})
    F["puma_null_k"] = k0
    F["puma_null"] = (f"{k0} null direction(s), combinations of {', '.join(involved)}: with the nominal tool point on "
                      "the joint-6 axis these tilts and shifts move the tool point identically in every pose")
    ref64 = puma["results"]["standard"]
    ctl = _quiet_calibrate(pu.model, pu.data, "standard", precision="float64", xtol=1e-6, ftol=1e-6)
    F["float64_relaxed_control"] = dict(zip(("rot_deg", "trans_mm"), _param_errors(pu.model, ctl.eta, ref64.eta)),
                                        iterations=int(ctl.iterations))
    F["first_steps"] = {}
    for ls in ("qr", "normal"):
        o = naive_gauss_newton(prep, Options(max_iter=1), "float64", ls, "none")
        F["first_steps"][ls] = _param_errors(pu.model, prep.full_eta(o["eta"]), prep.eta0_full)
    srows = []
    for (impl, robot, noise), g in prec.groupby(["implementation", "robot", "noise"], sort=False):
        bad = g[~g.reached]
        cells = "; ".join(f"{r.unit}/{r.precision}/{r.linear_solver}/{r.scaling}: {r.status}"
                          + ("" if r.converged else "") + ("" if r.at_minimum else f" (cost {_g(r.cost_mm2, 3)} mm²)")
                          for r in bad.itertuples()) or "—"
        srows.append({"implementation": impl, "robot": robot, "noise": noise, "runs": int(len(g)),
                      "converged": int(g.converged.sum()), "at_minimum": int(g.reached.sum()), "failing_cells": cells})
    F["prec_summary"] = pd.DataFrame(srows)
    # where does the thesis's claim hold: unscaled fails and thesis-scaled reaches the minimum, same cell
    keys = ["implementation", "robot", "noise", "unit", "precision", "linear_solver"]
    un = prec[prec.scaling == "none"].set_index(keys)["reached"]
    sc = prec[prec.scaling == "thesis"].set_index(keys)["reached"]
    both = pd.DataFrame({"unscaled": un, "scaled": sc}).dropna()
    holds = both[(~both.unscaled.astype(bool)) & (both.scaled.astype(bool))]
    neither = both[(~both.unscaled.astype(bool)) & (~both.scaled.astype(bool))]
    F["claim_holds_cells"] = [" / ".join(str(x) for x in k) for k in holds.index]
    F["claim_neither_cells"] = [" / ".join(str(x) for x in k) for k in neither.index]
    gmf_un = prec[(prec.robot == "gmf_sr110") & (prec.scaling == "none")]
    F["gmf_unscaled_reached"] = int(gmf_un.reached.sum())
    F["gmf_unscaled_cells"] = int(len(gmf_un))
    pu_un = prec[(prec.robot == "puma560") & (prec.scaling == "none")]
    by_unit = {}
    for (impl, unit), g in pu_un.groupby(["implementation", "unit"], sort=False):
        by_unit[(impl, unit)] = (int(g.reached.sum()), int(len(g)))
    F["puma_unscaled_by_unit"] = by_unit
    txt = []
    txt.append(f"**Where the thesis's claim holds** (unscaled fails, thesis-scaled reaches the minimum in the same "
               f"cell): {len(holds)} of {len(both)} cells"
               + (": " + "; ".join(F['claim_holds_cells']) if len(holds) else "")
               + ".")
    txt.append(f"**Cells where scaling does not help either** (both fail): {len(neither)} — listed in the table above.")
    parts = ", ".join(f"{impl} {unit}: {a}/{n}" for (impl, unit), (a, n) in by_unit.items())
    impls = sorted({impl for impl, _ in by_unit})
    unit_matters = [impl for impl in impls if len({by_unit[(i, u)][0] for (i, u) in by_unit if i == impl}) > 1]
    nv_norm = nv[(nv.linear_solver == "normal")]
    false_conv = nv[nv.converged & ~nv.at_minimum]
    t = (f"**PUMA, unscaled, runs reaching the minimum per unit** — {parts}. ")
    if not unit_matters:
        t += (f"The number of PUMA runs reaching the minimum does not depend on the unit "
              f"({', '.join(sorted(set(nv.unit)))}), for either implementation. ")
    else:
        t += f"The unit changes the number reaching the minimum for: {', '.join(unit_matters)}. "
    if len(false_conv):
        units_fc = sorted(set(false_conv.unit))
        t += (f"The unit does change *how* some naive runs fail: {len(false_conv)} run(s) in "
              f"{'/'.join(units_fc)} ({'/'.join(sorted(set(false_conv.precision)))}, "
              f"{'/'.join(sorted(set(false_conv.linear_solver)))}) stop on the step test at costs of "
              f"{_g(false_conv.cost_mm2.min(), 3)}–{_g(false_conv.cost_mm2.max(), 3)} mm² instead of diverging — "
              "the relative step test mixes radians and lengths, so it is unit-dependent — but none of them reaches "
              "the minimum (within 10⁻⁶ relative + 10⁻⁹ mm² of the reference cost). ")
    t += (f"The failures come from the exactly singular J at the nominal start ({F['puma_null_k']} null directions, "
          "see the claims table), which no choice of unit or column scaling repairs — only a rank-revealing "
          "(minimum-norm) or damped step, or a start off the singular set.")
    if len(nv_norm) and bool(nv_norm.reached.all()):
        t += (" The naive normal-equation runs all converge: rounding perturbs the singular JᵀJ enough for Gaussian "
              "elimination to return a finite step (see the first-step check below). A mm → inch effect on convergence "
              "would need a borderline case of this kind; it is not a property of the scaling.")
    txt.append(t)
    eps64, eps32 = float(np.finfo(np.float64).eps), float(np.finfo(np.float32).eps)
    jrows = cond[(cond.matrix == "J") & ~cond.numerically_singular.astype(bool)]
    lam_max = float(jrows.cond_eig.max())
    pJ_eig = float(_cond_lookup(cond, "puma560", "J", "solution").cond_eig)
    def pick(noise_prefix: str) -> pd.DataFrame:
        return prec[(prec.implementation == "casadical") & (prec.robot == "puma560")
                    & prec.noise.str.startswith(noise_prefix) & (prec.unit == "mm")
                    & (prec.scaling == "none")].set_index(["precision", "linear_solver"])
    real, syn = pick("real"), pick("none")
    e32, e64 = real.loc[("float32", "normal")], real.loc[("float64", "normal")]
    s32n, s32q, s64n = syn.loc[("float32", "normal")], syn.loc[("float32", "qr")], syn.loc[("float64", "normal")]
    ctl = F["float64_relaxed_control"]
    txt.append(f"In double precision the library's unscaled standard method reaches the minimum on both robots, even "
               f"with normal equations: cond(JᵀJ) (λ convention) is at most {_g(lam_max)} at the regular points "
               f"evaluated here, far below 1/ε = {_g(1 / eps64, 2)} (ε = machine epsilon). In single precision "
               f"cond(JᵀJ) = {_g(pJ_eig)} for the PUMA in mm is {'above' if pJ_eig > 1 / eps32 else 'below'} "
               f"1/ε = {_g(1 / eps32, 2)}, yet the float32 normal-equation iteration still reaches the minimum cost "
               f"({_g(e32.cost_mm2, 7)} mm² against {_g(e64.cost_mm2, 7)} in float64), because J and the residual "
               "are recomputed in double precision every iteration: the single-precision solve only perturbs each "
               "step (iterative refinement). The arithmetic shows in the *parameters* on the zero-residual synthetic "
               f"PUMA data: float32 normal equations end {_g(s32n.param_err_rot_deg, 2)}° / "
               f"{_g(s32n.param_err_trans_mm, 2)} mm from the truth, float32 QR {_g(s32q.param_err_rot_deg, 2)}° / "
               f"{_g(s32q.param_err_trans_mm, 2)} mm, float64 normal equations {_g(s64n.param_err_rot_deg, 2)}° / "
               f"{_g(s64n.param_err_trans_mm, 2)} mm (at costs of {_g(s32n.cost_mm2, 2)}, {_g(s32q.cost_mm2, 2)} and "
               f"{_g(s64n.cost_mm2, 2)} mm²) — small residuals, not small errors, sec. 3.2.1.1's caveat, but harmless "
               f"here. On the real data the float32 runs stop after {int(e32.iterations)} iterations "
               f"{_g(e32.param_err_rot_deg, 2)}° / {_g(e32.param_err_trans_mm, 2)} mm from the float64 solution; a "
               f"float64 run with the same relaxed tolerances stops after {ctl['iterations']} iterations "
               f"{_g(ctl['rot_deg'], 2)}° / {_g(ctl['trans_mm'], 2)} mm away — the stopping rule, not the arithmetic "
               "(the real-data problem converges only linearly because its residual is not small: "
               f"{int(e64.iterations)} "
               f"float64 iterations against {int(s64n.iterations)} on the zero-residual synthetic data).")
    fs = F["first_steps"]
    txt.append("First step of the naive loop from the PUMA's singular nominal start (real data, mm, float64): "
               + "; ".join(f"{ls}: max |Δr| {_g(v[0], 3)}°, max |Δt| {_g(v[1], 3)} mm" for ls, v in fs.items())
               + ". The triangular solve divides by a rounding-level pivot and throws the parameters out of range; "
               "Gaussian elimination on JᵀJ happens to return a step of moderate size, after which J is regular "
               "and Gauss–Newton converges.")
    F["prec_text"] = "\n\n".join(txt)

    # sensitivity summary
    st = sens[sens.evaluated_at == "start"]
    cols = ["J_sigma", "J_thesis_sigma", "J_p_sigma", "R_B_sigma", "J_eig"]
    ss = st.groupby(["M_poses", "joint_range_deg"], sort=True)[cols].median().reset_index()
    F["sens_summary"] = ss
    th = THESIS["gmf_cond"]
    # closest cell (sum of squared log ratios, σ convention) — exploration only
    score = sum(np.log(ss[f"{k}_sigma"] / th[k]) ** 2 for k in ("J", "J_thesis", "J_p", "R_B"))
    best = ss.iloc[int(np.argmin(score.to_numpy()))]
    mk = ("J", "J_thesis", "J_p", "R_B")
    rng_sig = {k: (float(sens[f"{k}_sigma"].min()), float(sens[f"{k}_sigma"].max())) for k in mk}
    rng_eig = {k: (float(sens[f"{k}_eig"].min()), float(sens[f"{k}_eig"].max())) for k in mk}
    inside_sig = [k for k in rng_sig if rng_sig[k][0] <= th[k] <= rng_sig[k][1]]
    inside_eig = [k for k in rng_eig if rng_eig[k][0] <= th[k] <= rng_eig[k][1]]
    F["sens_best"] = best
    n_par = int(gmf["clean"].model.n_params)
    n_min = -(-n_par // 3)
    F["sens_inside_sig"], F["sens_inside_eig"] = inside_sig, inside_eig
    F["sens_rng_sig"] = rng_sig
    F["sens_text"] = (
        f"Over the whole grid ({len(sens)} evaluations) the σ-convention values span J "
        f"{_g(rng_sig['J'][0])}–{_g(rng_sig['J'][1])}, J thesis-scaled {_g(rng_sig['J_thesis'][0])}–"
        f"{_g(rng_sig['J_thesis'][1])}, J_p {_g(rng_sig['J_p'][0])}–{_g(rng_sig['J_p'][1])}, R_B "
        f"{_g(rng_sig['R_B'][0])}–{_g(rng_sig['R_B'][1])}: the thesis's four values lie inside the σ ranges for "
        f"{', '.join(inside_sig) if inside_sig else 'none'} and inside the λ ranges for "
        f"{', '.join(inside_eig) if inside_eig else 'none'}. The grid cell closest to all four thesis values at once "
        f"(least squares in log σ) is M = {int(best.M_poses)}, ±{_g(best.joint_range_deg)}°: J {_g(best.J_sigma)}, "
        f"J scaled {_g(best.J_thesis_sigma)}, J_p {_g(best.J_p_sigma)}, R_B {_g(best.R_B_sigma)}. Over the grid, "
        "cond(J) varies by a factor "
        f"{_g(rng_sig['J'][1] / rng_sig['J'][0], 3)}, cond(J_p) by {_g(rng_sig['J_p'][1] / rng_sig['J_p'][0], 3)} "
        f"and cond(R_B) by {_g(rng_sig['R_B'][1] / rng_sig['R_B'][0], 3)}; they fall with M (the minimum is "
        f"M = {n_min} for {n_par} parameters and 3 equations per pose) and with wider joint ranges. The thesis's GMF "
        "figures are thus consistent with the σ convention and a set-up like the closest cell, but they cannot be "
        "pinned down without the thesis's joint angles.")

    # conditioning text
    pJs = _cond_lookup(cond, "puma560", "J", "start")
    start_match = all(_cond_lookup(cond, "puma560", k, "start").agreement == "within 1 %" for k in ("J_p", "R_B"))
    pJp0 = _cond_lookup(cond, "puma560", "J_p", "start")
    pJp1 = _cond_lookup(cond, "puma560", "J_p", "solution")
    pRB0 = _cond_lookup(cond, "puma560", "R_B", "start")
    pRB1 = _cond_lookup(cond, "puma560", "R_B", "solution")
    pJ1 = _cond_lookup(cond, "puma560", "J", "solution")
    pJc = _cond_lookup(cond, "puma560", "J_colnorm", "solution")
    gJ1 = _cond_lookup(cond, "gmf_sr110", "J", "solution")
    gJc = _cond_lookup(cond, "gmf_sr110", "J_colnorm", "solution")
    gJp1 = _cond_lookup(cond, "gmf_sr110", "J_p", "solution")
    gRB1 = _cond_lookup(cond, "gmf_sr110", "R_B", "solution")
    try:
        pJo = _cond_lookup(cond, "puma560", "J_optimal", "solution")
        gJo = _cond_lookup(cond, "gmf_sr110", "J_optimal", "solution")
        opt_txt = (f" The optimal diagonal scaling (SDP) brings cond(J) down to {_g(gJo.cond_sigma)} (GMF) and "
                   f"{_g(pJo.cond_sigma)} (PUMA) — below cond(J_p) on both robots; unit-norm columns alone give "
                   f"{_g(gJc.cond_sigma)} and {_g(pJc.cond_sigma)}.")
        F["opt_gmf"], F["opt_puma"] = float(gJo.cond_sigma), float(pJo.cond_sigma)
        r_opt = float(gJo.cond_eig) / THESIS["gmf_cond"]["J_thesis"]
        if abs(r_opt - 1) < 0.01:
            opt_txt += (f" Curiously, the λ ratio of the optimally scaled GMF J, {_g(gJo.cond_eig, 5)}, equals the "
                        f"thesis's scaled-J figure {_t(THESIS['gmf_cond']['J_thesis'])} to "
                        f"{_g(abs(r_opt - 1) * 100, 2)} %; "
                        "since the thesis's other GMF figures do not match this set-up and its scaling is the "
                        "Σ|t| rule, we take this for a coincidence.")
    except IndexError:  # pragma: no cover - optimal scaling unavailable
        opt_txt = ""
        F["opt_gmf"] = F["opt_puma"] = float("nan")
    F["cond_text"] = (
        f"PUMA: the thesis's cond(J_p) = {_t(THESIS['puma_cond']['J_p'])} and cond(R_B) = "
        f"{_t(THESIS['puma_cond']['R_B'])} {'are' if start_match else 'compare with'} our σ-convention values "
        "**at the nominal start** "
        f"({_g(pJp0.cond_sigma, 6)} and {_g(pRB0.cond_sigma, 3)}; at the solution {_g(pJp1.cond_sigma)} and "
        f"{_g(pRB1.cond_sigma, 3)})"
        + (", so the thesis apparently evaluated them at the start (its first iteration) and took σmax/σmin (the "
           "square root of eq. 3.2's λ ratio)" if start_match else "")
        + f". At that start J is exactly singular (our computed σ ratio "
        f"{_g(pJs.cond_sigma, 2)} is rounding noise), so the thesis's cond(J) = {_t(THESIS['puma_cond']['J'])} "
        f"cannot be reproduced: it is whatever finite number the 1995 arithmetic produced; at the solution "
        f"cond(J) is {_g(pJ1.cond_sigma)} (σ) / {_g(pJ1.cond_eig)} (λ). GMF (at the solution, M = {cfg.gmf_M}, "
        f"±{_g(F['gmf_range_half'])}°): cond(R_B) {_g(gRB1.cond_sigma)} < cond(J_p) {_g(gJp1.cond_sigma)} < cond(J) "
        f"{_g(gJ1.cond_sigma)} (σ), the ordering the thesis reports, but the values depend on the poses (next "
        "table)." + opt_txt)

    # PUMA unit-invariance
    F["unit_invariance"] = _unit_invariance(prec)
    by_u = F["unit_invariance"].iloc[0]["by_unit"]
    F["best_unit"] = min(by_u, key=by_u.get)
    pr = prec[(prec.implementation == "casadical") & (prec.robot == "puma560") & (prec.precision == "float64")
              & prec.noise.str.startswith("real") & prec.converged & prec.at_minimum]
    F["unit_param_spread_deg"] = float(pr.param_err_rot_deg.max())
    F["unit_param_spread_mm"] = float(pr.param_err_trans_mm.max())
    F["varpro"] = _varpro_checks(puma)
    F["claims"] = _claims(rep)


def _claims(rep: Reproduction) -> list[dict[str, str]]:
    cfg, T, F = rep.config, rep.tables, rep.facts
    nf = T["gmf_noise_free"].set_index("method")
    summ = T["puma_summary"].set_index("method")
    cond = T["conditioning"]
    prec = T["precision_study"]
    inv = F["unit_invariance"]
    methods = [s.label for s in METHOD_SPECS]
    C: list[dict[str, str]] = []

    def cl(claim, thesis, ours, verdict, why):
        C.append({"claim": claim, "thesis": thesis, "ours": ours, "verdict": verdict, "why": why})

    std = nf.loc["standard"]
    lib_gmf = prec[(prec.robot == "gmf_sr110") & (prec.scaling == "none") & (prec.unit == "mm")]
    lib_ok = int((lib_gmf.converged & lib_gmf.at_minimum).sum())
    cl("5.1.1: the standard method without scaling, translations in mm, does not converge on the GMF",
       "no convergence",
       f"converges in {int(std.iterations)} iterations to cost {_g(std.cost_mm2, 2)} mm²; {lib_ok} of {len(lib_gmf)} "
       "unscaled mm runs of the precision study reach the minimum",
       _verdict(lib_ok == 0, partly=lib_ok < len(lib_gmf)),
       "With an exact Jacobian and a least-squares step, cond(J) = "
       f"{_g(_cond_lookup(cond, 'gmf_sr110', 'J', 'start').cond_sigma)} "
       "(σ, at the start) is harmless in double and even in single precision; the thesis's failure must come from "
       "its implementation (Jacobian of eq. 2.8–2.9, linear solver, tolerances, arithmetic), which is not given.")

    def gmf_cond(key: str, name: str) -> None:
        r = _cond_lookup(cond, "gmf_sr110", key, "solution")
        in_s, in_e = key in F["sens_inside_sig"], key in F["sens_inside_eig"]
        if r.agreement in ("within 1 %", "within 10 %"):
            verdict = "agree"
        elif in_s or in_e:
            verdict = "consistent (set-up dependent)"
        else:
            verdict = "disagree"
        where = " and ".join(w for w, f in (("σ", in_s), ("λ", in_e)) if f) or "neither convention"
        cl(f"5.1.1: GMF cond of {name}", _t(THESIS["gmf_cond"][key]),
           f"σ {_g(r.cond_sigma)}, λ {_g(r.cond_eig)} (solution; M = {cfg.gmf_M}, ±{_g(F['gmf_range_half'])}°)",
           verdict,
           f"closest here: {r.best_convention} convention, ours/thesis {_g(r.ours_over_thesis, 3)}; the value depends "
           f"strongly on M and the joint ranges, which the thesis does not state; over our M × range grid the "
           f"thesis's value is inside the range of {where}")

    gmf_cond("J", "J (\"modified Jacobian\")")
    gmf_cond("J_thesis", "J after scaling (sec. 3.2.1)")
    two = nf.loc["two-step"]
    cl("5.1.1: the new method converges without scaling", "converges",
       f"converges in {int(two.iterations)} iterations, parameter error {_g(two.max_rot_param_err_deg, 2)}° / "
       f"{_g(two.max_trans_param_err_mm, 2)} mm", _verdict(bool(two.converged)),
       "J_p's columns share one unit; nothing to scale")
    gmf_cond("J_p", "J_p")
    gmf_cond("R_B", "R_B")
    cl("5.1.1: the models from each method are identical", "identical",
       f"max position difference between converged methods {_g(F['gmf_nf_max_between'], 2)} mm; all recover the "
       f"truth to {_g(F['gmf_nf_max_rot_err'], 2)}° / {_g(F['gmf_nf_max_tr_err'], 2)} mm",
       _verdict(F["gmf_nf_max_between"] < 1e-8), "same minimiser (zero residual)")
    cl("5.1.2: with ≈0.2 mm error, the differences between the methods' models are negligible",
       f"{_t(THESIS['gmf_method_diff'])} or less",
       f"max position difference to the two-step model, fresh poses: {_g(F['gmf_ny_max_between'], 2)} mm "
       f"(vs {_g(F['gmf_ny_max_exact'], 3)} mm to the exact model)",
       _verdict(F["gmf_ny_max_between"] <= THESIS["gmf_method_diff"], partly=F["gmf_ny_max_between"] < 1e-6),
       "all methods minimise the same cost; the remainder is their stopping tolerance")
    # cond same with noise
    rel = []
    for key in ("J", "J_thesis", "J_p", "R_B"):
        a = _cond_lookup(cond, "gmf_sr110", key, "solution, noise-free").cond_sigma
        b = _cond_lookup(cond, "gmf_sr110", key, "solution, data with").cond_sigma
        rel.append(abs(b - a) / a)
    cl("5.1.2: the condition numbers are the same as without error", "same",
       f"largest relative change at the solution {_g(max(rel), 2)}", _verdict(max(rel) < 0.01, partly=max(rel) < 0.1),
       "the matrices depend on the parameters, which move by the noise-induced error only")
    for key in ("J", "J_p", "R_B"):
        r0 = _cond_lookup(cond, "puma560", key, "start")
        r1 = _cond_lookup(cond, "puma560", key, "solution")
        if key == "J":
            ours = (f"singular at the nominal start; at the solution σ {_g(r1.cond_sigma)}, λ {_g(r1.cond_eig)}")
            verdict = "disagree"
            why = (f"J is exactly singular at the nominal start ({F['puma_null']}), so any finite value is rounding; "
                   "at the solution neither convention matches")
        else:
            ours = f"start σ {_g(r0.cond_sigma, 5)}, solution σ {_g(r1.cond_sigma, 4)} (λ {_g(r1.cond_eig)})"
            ok = r0.agreement in ("within 1 %", "within 10 %")
            verdict = _verdict(ok, partly=r1.agreement in ("within 1 %", "within 10 %", "within 2x"))
            why = f"matches the σ convention evaluated at the nominal start ({r0.agreement})"
        cl(f"5.2: PUMA cond({key})", _t(THESIS["puma_cond"][key]), ours, verdict, why)
    d = float(summ.loc["standard", "val_mean_mm"] - summ.loc["two-step", "val_mean_mm"])
    cl("5.2: the standard method's average validation error is less than 0.02 mm better than the new method's",
       f"< {_t(THESIS['puma_std_better_mm'])} mm better",
       f"standard − two-step = {_g(d, 2)} mm (means {_g(summ.loc['standard', 'val_mean_mm'])} and "
       f"{_g(summ.loc['two-step', 'val_mean_mm'])} mm); stopped early: {_g(F['stop_diff_near'], 2)} mm after "
       f"{F['stop_k_near']} iterations, standard better by at most {_g(F['stop_std_better_max'], 2)} mm over all "
       "pairs of stopping points", "partly",
       "the difference is below 0.02 mm, but neither method is better: both reach the same minimiser; differences of "
       "the thesis's order appear only at early stopping points")
    mx = float(summ.loc[methods, "max_pose_pred_diff_two_step_mm"].max())
    cl("5.2: per-pose differences between the methods are well below the CMM accuracy", f"< {_t(CMM_ACCURACY_MM)} mm",
       f"max per-pose prediction difference {_g(mx, 2)} mm", _verdict(mx < CMM_ACCURACY_MM), "same minimiser")
    vm = float(summ.loc["two-step", "val_mean_mm"])
    vx = float(summ.loc["two-step", "val_max_mm"])
    cl("5.2 (literal reading): \"the difference between each calculated and measured pose was well below the CMM "
       "accuracy\"", f"< {_t(CMM_ACCURACY_MM)} mm",
       f"validation error {_g(vm)} mm mean, {_g(vx)} mm max (calibration mean "
       f"{_g(summ.loc['two-step', 'cal_mean_mm'])} mm)", _verdict(vx < CMM_ACCURACY_MM),
       "if meant literally: even on the calibration poses the geometric model leaves more than the CMM accuracy, so "
       "errors the model cannot represent (non-geometric ones, perhaps compliance or gearing) remain; Figure 2 is "
       "lost, so the intended reading is unknown")
    by_unit = F["puma_unscaled_by_unit"]
    pm = {u: by_unit.get(("naive", u)) for u in cfg.units}
    txt = ", ".join(f"{u}: {a}/{n}" for u, (a, n) in pm.items() if (a, n) is not None)
    same = len({a for a, n in pm.values()}) == 1
    cl("3.2.1.1: converting the PUMA's mm to inches makes the standard method converge",
       "inches converge, mm do not",
       f"unscaled naive Gauss–Newton runs reaching the minimum per unit — {txt}; library solver: all units converge",
       _verdict(not same and pm.get("inch", (0, 1))[0] > pm.get("mm", (0, 1))[0]),
       "the PUMA's failure is the singular nominal start, which is unit-independent; the unit changes cond(J) only")
    ri = inv.iloc[0]
    cJs = list(ri["by_unit"].values())
    cl("4.2 / 6: J_p's elements all have the same dimensional ratio (hence no scaling)", "one unit in J_p",
       f"cond(J_p) relative spread over units {_g(float(inv.cond_Jp_sigma_rel_spread.max()), 2)}, cond(R_B) "
       f"{_g(float(inv.cond_RB_sigma_rel_spread.max()), 2)}; cond(J) varies {_g(min(cJs))}–{_g(max(cJs))}",
       _verdict(float(inv.cond_Jp_sigma_rel_spread.max()) < 1e-6 and float(inv.cond_RB_sigma_rel_spread.max()) < 1e-6),
       "every column of J_p is a length per radian; R_B is dimensionless")
    pJp = _cond_lookup(cond, "puma560", "J_p", "solution").cond_sigma
    pJ = _cond_lookup(cond, "puma560", "J", "solution").cond_sigma
    gJp = _cond_lookup(cond, "gmf_sr110", "J_p", "solution").cond_sigma
    gJ = _cond_lookup(cond, "gmf_sr110", "J", "solution").cond_sigma
    pJc = _cond_lookup(cond, "puma560", "J_colnorm", "solution").cond_sigma
    cl("6: the new method's matrices are much better conditioned than the standard method's",
       "much better", f"cond(J)/cond(J_p) = {_g(gJ / gJp, 3)} (GMF), {_g(pJ / pJp, 3)} (PUMA); but cond(J, unit-norm "
       f"columns) = {_g(pJc)} < cond(J_p) = {_g(pJp)} on the PUMA; optimal scaling {_g(F['opt_puma'])}",
       "partly", "true against the unscaled J (in mm); a simple column scaling of J does as well or better")
    ms = [summ.loc[m, "val_mean_mm"] for m in methods]
    cl("6: no significant difference in accuracy between the methods", "none significant",
       f"validation means {_g(min(ms))}–{_g(max(ms))} mm over {len(methods)} methods",
       _verdict(max(ms) - min(ms) < 1e-3),
       "same minimiser")
    cl("6: the new method eliminates the need for scaling", "scaling unnecessary",
       f"true for the two-step method — but the unscaled standard method also reached the minimum in "
       f"{F['gmf_unscaled_reached']} of {F['gmf_unscaled_cells']} GMF runs and, with a rank safeguard, in "
       f"{F['puma_lib_unscaled_reached']} of {F['puma_lib_unscaled_cells']} PUMA runs",
       "partly", "scaling was never needed by a least-squares step in floating point; what is needed is a "
       "rank-revealing step at singular starts")
    return C


# ---------------------------------------------------------------------------
# driver

def reproduce(out: str | Path = "results", quick: bool = False, progress: Callable[[str], None] | None = print
              ) -> Reproduction:
    """Regenerate every table, Figure 2 and REPORT.md into ``out``.

    Parameters
    ----------
    out : path-like
        Output folder (created if missing).
    quick : bool
        Reduced mode (< 2 min): fewer fresh poses, sensitivity cells,
        precision-study units and stopping iterations. Writes the same files.
    progress : callable or None
        Receives progress lines; None for silence.

    Returns
    -------
    Reproduction
    """
    say = progress or (lambda s: None)
    cfg = ReproduceConfig.quick_mode() if quick else ReproduceConfig.full()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = Reproduction(cfg, out)
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    say("sec. 5.1: GMF SR-110 theoretical robot")
    gmf = gmf_study(cfg, say)
    rep.tables["gmf_noise_free"], rep.tables["gmf_noisy"] = gmf["noise_free"], gmf["noisy"]
    rep.timings["GMF study"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    say("sec. 5.2: PUMA 560")
    puma = puma_study(cfg, say)
    rep.tables["puma_validation_errors"] = puma["validation"]
    rep.tables["puma_summary"] = puma["summary"]
    rep.tables["puma_stopping"] = puma["stopping"]
    rep.paths["figure2"] = plot_figure2(puma["validation"], out / "figure2_puma_validation.png")
    rep.timings["PUMA study"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    say("condition numbers")
    rep.tables["conditioning"] = conditioning_study(gmf, puma)
    rep.tables["conditioning_sensitivity"] = sensitivity_study(cfg, say)
    rep.timings["conditioning"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    say("precision / scaling / unit study")
    rep.tables["precision_study"] = precision_study(cfg, gmf, puma, say)
    rep.timings["precision study"] = time.perf_counter() - t0

    for name, df in rep.tables.items():
        p = out / f"{name}.csv"
        df.to_csv(p, index=False, float_format="%.10g")
        rep.paths[name] = p
    _facts(rep, gmf, puma)
    rep.timings["total"] = time.perf_counter() - t_all
    rep.paths["report"] = write_report(rep)
    say(f"wrote {len(rep.paths)} files to {out} in {rep.timings['total']:.1f} s")
    return rep


def main(argv: list[str] | None = None) -> int:
    """``python -m casadical.studies.reproduce [--out DIR] [--quick]``."""
    import argparse

    ap = argparse.ArgumentParser(description="Reproduce the results section (sec. 5) of Ives (1995)")
    ap.add_argument("--out", default="results", help="output folder (default: results)")
    ap.add_argument("--quick", action="store_true", help="reduced run (< 2 min), same files")
    a = ap.parse_args(argv)
    reproduce(a.out, quick=a.quick)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

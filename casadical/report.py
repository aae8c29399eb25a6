"""Tables and text reports of calibration results (formatting lives apart from solving).

Formatting only: what is computed from a fit (residuals, outlier flags, rank,
uncertainty) comes from :mod:`casadical.analysis` and the result's attached
analysis; nothing here runs kinematics or solves (:func:`residual_table`
keeps its old signature as a thin wrapper of :func:`casadical.analysis.residuals`
and :func:`residual_frame`).

Sign convention everywhere: residuals are **measured − predicted**
(``dx_mm = x_measured − x_predicted``); ``change`` is estimate − nominal.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .analysis import PoseResiduals, position_errors
from .result import SIGN_CONVENTION

if TYPE_CHECKING:  # pragma: no cover - annotations only: the result type imports nothing from here
    from .data import Measurements
    from .kinematics import Kinematics
    from .model import RobotModel
    from .result import CalibrationResult

__all__ = [
    "ResidualColumns",
    "residual_table",
    "residual_frame",
    "summary_table",
    "parameters_table",
    "correlations_table",
    "format_result",
    "format_summary",
    "position_errors",
    "fit_statistics",
    "fit_report",
    "fit_report_markdown",
    "json_summary",
    "parameter_status",
    "summary_stats",
    "SIGN_CONVENTION",
    "PARAMETER_COLUMNS",
    "PRIOR_COLUMNS",
    "prior_marks",
]

#: columns of parameters.csv, in order
PARAMETER_COLUMNS = (
    "method",
    "variant",
    "name",
    "kind",
    "axis",
    "unit",
    "status",
    "nominal",
    "estimate",
    "change",
    "std_error",
)
#: columns parameters.csv gets when a fit has priors: the prior σ (in the row's `unit`) and the mark
PRIOR_COLUMNS = ("prior_sigma", "prior_dominated")
#: |ρ| above which correlations are listed in the fit report
CORRELATION_REPORT = 0.9


#: above this many rows :func:`residual_frame` builds the frame around its float block (no copy)
_BLOCK_ROWS = 10_000


def residual_frame(residuals: Sequence[PoseResiduals], errors_only: bool = False) -> pd.DataFrame:
    """Per-pose errors: method, variant, set, pose, dx_mm, dy_mm, dz_mm, error_mm, outlier (and rot_error_deg).

    Formats what :func:`casadical.analysis.residuals` computed: dx/dy/dz are
    measured − predicted; ``rot_error_deg`` is the geodesic angle of
    R_predᵀR_meas (the norm of the rotation vector), present for the sets
    whose rotations were used (NaN for the others); ``outlier`` the flags as given.
    ``method``, ``variant`` and ``set`` are categorical (10⁶ poses: 1 byte a row,
    not a string each), the columns are filled in place, not concatenated. With ``errors_only`` the
    frame has method, variant, set, pose, error_mm (and rot_error_deg) only: no components, no flags.
    """
    if not residuals:
        return pd.DataFrame()
    n = sum(len(r.pose) for r in residuals)
    stops = np.cumsum([0] + [len(r.pose) for r in residuals])
    # dx, dy, dz, error_mm filled set by set into one (4, n) block that becomes the frame's float block
    # as it is (10⁶ poses: no concatenated copy of the errors, no copy when the frame is built)
    block = np.empty((1 if errors_only else 4, n))
    for k, r in enumerate(residuals):
        d = np.asarray(r.position, float).reshape(-1, 3)
        if not errors_only:
            block[:3, stops[k] : stops[k + 1]] = d.T
        err = block[-1, stops[k] : stops[k + 1]]
        for a in range(0, len(d), _BLOCK_ROWS):  # in chunks: no (M, 3) temporary of the squares
            err[a : a + _BLOCK_ROWS] = np.linalg.norm(d[a : a + _BLOCK_ROWS], axis=1)
    names = ["error_mm"] if errors_only else ["dx_mm", "dy_mm", "dz_mm", "error_mm"]
    cols: dict = {}
    for key in ("method", "variant", "set"):
        cats = list(dict.fromkeys(getattr(r, key) for r in residuals))
        codes = np.empty(n, np.int8 if len(cats) < 128 else np.int16)  # pandas' own code type: no recast
        for k, r in enumerate(residuals):
            codes[stops[k] : stops[k + 1]] = cats.index(getattr(r, key))
        cols[key] = pd.Categorical.from_codes(codes, categories=cats)
    cols["pose"] = _pose_column([np.asarray(r.pose) for r in residuals])
    tail: dict = {}
    if any(r.rotation is not None for r in residuals):
        rot = np.full(n, np.nan)
        for k, r in enumerate(residuals):
            if r.rotation is not None:  # = geodesic angle (atan2)
                rot[stops[k] : stops[k + 1]] = np.degrees(np.linalg.norm(r.rotation, axis=1))
        if residuals[0].rotation is not None:
            tail["rot_error_deg"] = rot
    if not errors_only:
        tail["outlier"] = np.concatenate([np.asarray(r.outlier, bool).reshape(-1) for r in residuals])
    if "rot_error_deg" not in tail and any(r.rotation is not None for r in residuals):
        tail["rot_error_deg"] = rot  # where pd.concat of the sets put it
    if n <= _BLOCK_ROWS:  # one constructor (inserting columns costs more than copying a small block)
        return pd.DataFrame({**cols, **dict(zip(names, block)), **tail})
    df = pd.DataFrame(block.T, columns=names, copy=False)
    for i, (key, v) in enumerate(cols.items()):
        df.insert(i, key, v)
    for key, v in tail.items():
        df[key] = v
    return df


def _pose_column(poses: list[np.ndarray]) -> np.ndarray:
    """The sets' pose labels as one column: int32 when they are integers that fit (4 bytes a row), else as given."""
    if poses and all(p.dtype.kind in "iu" and (not p.size or (-(2**31) <= p.min() and p.max() < 2**31)) for p in poses):
        if sum(p.size for p in poses):  # filled set by set: no int64 copy of them all first (10⁶ poses: 8 MB)
            return np.concatenate(poses, dtype=np.int32, casting="unsafe")  # values checked to fit
    p = np.concatenate(poses) if poses else np.empty(0, np.int64)
    return p


def residual_table(
    results: list[CalibrationResult],
    model: RobotModel,
    kin: Kinematics,
    sets: Mapping[str, Measurements | None],
    sigma_pos: float | None = None,
    sigma_rot: float | None = None,
    include_start: bool = False,
) -> pd.DataFrame:
    """:func:`residual_frame` of :func:`casadical.analysis.residuals` (the old one-call form).

    dx/dy/dz are measured − predicted. ``rot_error_deg`` is the geodesic angle
    of R_predᵀR_meas (atan2, accurate near zero), present when the set has
    rotations and they were used (or the model marks them as measured).
    ``outlier``: ‖e‖/σ̂ > √χ²₃(0.999) per pose
    (:func:`casadical.analysis.flag_outliers`), σ̂ = σ (flags ``sigma_pos`` mm /
    ``sigma_rot`` deg or the set's sigma columns) else 1.4826·MAD; for the
    calibration set the flags of the fit itself. With ``include_start`` the
    start (nominal) model's errors come first, with method ``start``.
    """
    from .analysis import residuals

    return residual_frame(residuals(results, model, kin, sets, sigma_pos, sigma_rot, include_start))


def _stats(e: np.ndarray) -> tuple[float, float, float]:
    if e.size == 0:
        return (float("nan"),) * 3
    return float(e.mean()), float(np.sqrt(np.mean(e**2))), float(e.max())


def _counts(res: CalibrationResult) -> dict[str, float]:
    """Poses, rows, free/fixed parameters, dof and redundancy (rows per free parameter) of one fit."""
    n = len(res.names)
    n_fixed = len(set(res.fixed) & set(res.names))
    n_free = n - n_fixed
    rows = res.n_residuals
    dof = rows - n_free
    return {
        "n_poses": res.n_poses,
        "n_rows": rows,
        "n_free": n_free,
        "n_fixed": n_fixed,
        "dof": dof,
        "redundancy": rows / n_free if n_free else float("nan"),
    }


class ResidualColumns:
    """The residual table's columns as arrays, and each result's rows as masks (no DataFrame per selection).

    ``summary.csv`` and the quality warnings select every result's calibration and validation rows;
    boolean indexing of the DataFrame cost ~1 ms a selection for a 30-pose fit, and for 10⁶ poses it
    copies every column. A categorical column is compared by its codes.
    """

    def __init__(self, residuals: pd.DataFrame) -> None:
        self.df = residuals
        self.n = len(residuals)
        self.columns = set(residuals.columns)
        self._sets: dict[str, np.ndarray] = {}

    def eq(self, col: str, value) -> np.ndarray:
        """Mask of the rows whose ``col`` is ``value`` (all False for a missing column)."""
        if col not in self.columns:
            return np.zeros(self.n, bool)
        s = self.df[col]
        if isinstance(s.dtype, pd.CategoricalDtype):
            cats = s.cat.categories
            return s.cat.codes.to_numpy() == cats.get_loc(value) if value in cats else np.zeros(self.n, bool)
        return np.asarray(s.to_numpy() == value, bool)

    def of(self, res: CalibrationResult) -> np.ndarray:
        """Mask of ``res``'s rows: its method, and its variant where the table has variants."""
        m = self.eq("method", res.method)
        return m & self.eq("variant", res.variant) if "variant" in self.columns else m

    def in_set(self, name: str) -> np.ndarray:
        if name not in self._sets:
            self._sets[name] = self.eq("set", name)
        return self._sets[name]

    def values(self, col: str, mask: np.ndarray) -> np.ndarray:
        """``col`` at the rows of ``mask`` (empty for a missing column); every row: a read-only view, no copy."""
        if col not in self.columns:
            return np.array([])
        v = self.df[col].to_numpy()
        if mask.all():  # one method on one set (10⁶ poses: an 8 MB copy saved per selection)
            v = v.view()
            v.flags.writeable = False
            return v
        return v[mask]


def summary_table(results: list[CalibrationResult], residuals: pd.DataFrame) -> pd.DataFrame:
    """One row per result with the columns of ``summary.csv`` (also the ``--json`` method fields)."""
    rows = []
    cols = ResidualColumns(residuals)
    cal_rows, val_rows = cols.in_set("calibration"), cols.in_set("validation")
    has_rot = "rot_error_deg" in cols.columns
    for res in results:
        mine = cols.of(res) if cols.n else np.ones(0, bool)
        cal = cols.values("error_mm", mine & cal_rows)
        val = cols.values("error_mm", mine & val_rows)
        cm, cr, cx = _stats(cal)
        vm, vr, vx = _stats(val)
        rot = {}
        for rows_of, key in ((cal_rows, "cal"), (val_rows, "val")):
            col = cols.values("rot_error_deg", mine & rows_of) if has_rot else np.array([])
            mean, _, mx = _stats(col[~np.isnan(col)])
            rot[f"{key}_rot_mean_deg"], rot[f"{key}_rot_max_deg"] = mean, mx
        n_out = int(cols.values("outlier", mine & cal_rows).sum()) if "outlier" in cols.columns else 0
        rot_used = has_rot and bool((~np.isnan(cols.values("rot_error_deg", mine))).any())
        c = res.conditioning
        k = _counts(res)
        # a weighted (σ, robust, orientation) fit's res.cost is in σ units: cost_mm2 stays ½Σ‖e_pos‖² in mm²
        weighted = bool(res.extra.get("weighted_cost", False))
        cost_mm2 = 0.5 * float(np.sum(cal**2)) if weighted and cal.size else res.cost
        pos_dof = k["dof"] if not weighted else (3 * cal.size - k["n_free"] if not rot_used else 0)
        rows.append(
            {
                "method": res.method,
                "variant": res.variant,
                "scaling": res.options.get("scaling", "none"),
                "success": res.success,
                "status": res.status,
                "iterations": res.iterations,
                "cost_mm2": cost_mm2,
                "cost_weighted": res.cost if weighted else float("nan"),
                "cal_mean_mm": cm,
                "cal_rms_mm": cr,
                "cal_max_mm": cx,
                "val_mean_mm": vm,
                "val_rms_mm": vr,
                "val_max_mm": vx,
                **rot,
                "orientation": res.extra.get("orientation", "none"),
                "loss": res.options.get("loss", "linear"),
                "chi2_per_dof": res.extra.get("chi2_per_dof", np.nan),
                "n_outliers": n_out,
                "n_poses": k["n_poses"],
                "n_rows": k["n_rows"],
                "n_free": k["n_free"],
                "n_fixed": k["n_fixed"],
                "dof": k["dof"],
                "redundancy": k["redundancy"],
                "sigma_hat_mm": math.sqrt(2 * cost_mm2 / pos_dof)
                if pos_dof > 0 and np.isfinite(cost_mm2)
                else float("nan"),
                "cond_J": c.get("cond_J", np.nan),
                "cond_J_scaled": c.get("cond_J_scaled", np.nan),
                "cond_Jp": c.get("cond_Jp", np.nan),
                "cond_RB": c.get("cond_RB", np.nan),
                "cond_J_eig": c.get("cond_J_eig", np.nan),
                "cond_J_scaled_eig": c.get("cond_J_scaled_eig", np.nan),
                "cond_Jp_eig": c.get("cond_Jp_eig", np.nan),
                "cond_RB_eig": c.get("cond_RB_eig", np.nan),
                "nfev": res.nfev,
                "njev": res.njev,
                "time_s": res.time_s,
                "compile_s": res.timings.get("compile_s", 0.0),
                # identifiability of what was solved (rank as in `casadical identifiability`) and warnings
                "rank": res.rank,
                "warnings": " | ".join(res.warnings),
                **_prior_summary(res),
            }
        )
    return pd.DataFrame(rows)


def _prior_summary(res: CalibrationResult) -> dict[str, float]:
    """summary.csv's prior columns of a fit with priors ({} without: the file is unchanged)."""
    priors, dom = prior_marks(res)
    if not priors:
        return {}
    return {"n_priors": len(priors), "n_prior_dominated": len(dom)}


def parameter_status(res: CalibrationResult) -> list[str]:
    """Per parameter: ``identified``, ``fixed-user`` or ``fixed-unidentifiable``."""
    user, fixed = set(res.fixed_user), set(res.fixed)
    return ["fixed-user" if n in user else "fixed-unidentifiable" if n in fixed else "identified" for n in res.names]


def prior_marks(res: CalibrationResult) -> tuple[dict[str, float], set[str]]:
    """(prior σ per parameter in file units, the prior-dominated ones) of a fit with priors; ({}, set()) without.

    A parameter is prior-dominated when its posterior σ exceeds the prior σ / √2: the data add less
    information about it than the prior (:mod:`casadical.observations.priors`). The posterior σ is the
    one of the measurement σ as given, (JᵀJ)⁻¹ of the stacked rows with the prior rows: the standard
    error divided by σ̂ (the standard errors are scaled by σ̂² = χ²/dof; the mark is not).
    """
    from .observations.priors import prior_dominated

    priors = dict(res.extra.get("priors") or {})
    if not priors or not res.success:
        return priors, set()
    u = res.uncertainty
    s2 = u.sigma2 if u is not None else float("nan")
    scale = math.sqrt(s2) if np.isfinite(s2) and s2 > 0 else 1.0
    return priors, set(prior_dominated(priors, {n: v / scale for n, v in res.std_errors.items()}))


def parameters_table(
    model: RobotModel, results: list[CalibrationResult], std_errors: dict[str, np.ndarray] | None = None
) -> pd.DataFrame:
    """``parameters.csv``, long (one row per method and parameter), file units (deg, mm).

    Columns :data:`PARAMETER_COLUMNS`; ``change`` = estimate − nominal;
    ``std_error`` NaN for fixed parameters and for fits that did not converge.
    ``std_errors`` (method label → array in file units) overrides the
    result's own :attr:`~CalibrationResult.std_errors`.
    """
    params = model.parameters
    names = [e.name for e in params]
    n, k = len(params), len(results)
    if not results:
        return pd.DataFrame(columns=list(PARAMETER_COLUMNS))
    nominal = np.array([e.value for e in params], float)
    est, se, prior_sigma, prior_dom, status = np.empty((k, n)), np.empty((k, n)), np.empty((k, n)), [], []
    for i, res in enumerate(results):
        est[i] = model.eta_to_file_units(res.eta)
        if std_errors and res.label in std_errors:
            se[i] = np.asarray(std_errors[res.label], float)
        elif res.success:
            d = res.std_errors  # a property: computed once, not once per parameter
            se[i] = [d[m] for m in names]
        else:
            se[i] = np.nan
        priors, dom = prior_marks(res)
        prior_sigma[i] = [priors.get(m, np.nan) for m in names]
        prior_dom += [int(m in dom) for m in names]
        status += parameter_status(res)
    # one constructor for every method's rows (a frame per method and a concat cost more than the fit)
    cols = {
        "method": [r.method for r in results for _ in range(n)],
        "variant": [r.variant for r in results for _ in range(n)],
        "name": names * k,
        "kind": ["rotation" if e.kind == "R" else "translation" for e in params] * k,
        "axis": [e.axis.lower() for e in params] * k,
        "unit": [e.unit for e in params] * k,
        "status": status,
        "nominal": np.tile(nominal, k),
        "estimate": est.ravel(),
        "change": (est - nominal).ravel(),
        "std_error": se.ravel(),
    }
    # the prior columns only when a fit has priors (parameters.csv of a fit without them is unchanged)
    if any(r.extra.get("priors") for r in results):
        cols.update(prior_sigma=prior_sigma.ravel(), prior_dominated=np.array(prior_dom, np.int64))
    return pd.DataFrame(cols)


def correlations_table(results: list[CalibrationResult]) -> pd.DataFrame:
    """``correlations.csv``: every pair of free parameters of every converged method.

    Columns method, variant, name_a, name_b, correlation_1 (dimensionless),
    abs_gt_threshold (1 if |ρ| > threshold_1); sorted by method, then |ρ| descending.
    """
    frames = []
    for res in results:
        u = res.uncertainty if res.success else None
        if u is None:
            continue
        idx = np.flatnonzero(u.free)
        a, b = np.triu_indices(idx.size, 1)
        rho = u.correlation[idx[a], idx[b]]
        order = np.argsort(-np.where(np.isfinite(rho), np.abs(rho), -1.0), kind="stable")
        names = np.asarray(u.names)
        frames.append(
            pd.DataFrame(
                {
                    "method": res.method,
                    "variant": res.variant,
                    "name_a": names[idx[a]][order],
                    "name_b": names[idx[b]][order],
                    "correlation_1": rho[order],
                    "abs_gt_threshold": (np.isfinite(rho[order]) & (np.abs(rho[order]) > u.threshold)).astype(int),
                    "threshold_1": u.threshold,
                }
            )
        )
    cols = ["method", "variant", "name_a", "name_b", "correlation_1", "abs_gt_threshold", "threshold_1"]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=cols)


# ------------------------------------------------------------------------------------------ fit report


def _g(v: float, fmt: str = ".6g") -> str:
    return "nan" if v is None or not np.isfinite(v) else format(v, fmt)


def fit_statistics(
    res: CalibrationResult, sigma_mm: float | None = None, extra: Sequence[tuple[str, str]] = ()
) -> list[tuple[str, str]]:
    """(label, value) rows of the fit statistics block of :func:`fit_report`.

    ``sigma_mm`` is the known measurement σ (mm per coordinate); with it
    χ²/dof = ‖e‖²/(σ²·dof) is shown. ``extra`` rows (e.g. orientation
    statistics) are appended.
    """
    k = _counts(res)
    user = len(set(res.fixed_user) & set(res.names))
    joint = k["n_rows"] == 6 * k["n_poses"]
    weighted = bool(res.extra.get("weighted_cost"))
    by_kind = res.extra.get("rows_by_kind")  # setups: rows of several kinds (targets, contacts, priors)
    what = (
        "; ".join(
            f"{kind}: {n // max(per, 1)} × {per} row{'s' if per > 1 else ''}" for kind, (n, per) in by_kind.items()
        )
        if by_kind
        else f"{'x, y, z and 3 rotation rows' if joint else 'x, y, z'} per pose"
    )
    rows = [
        ("poses", f"{k['n_poses']}"),
        ("residual rows", f"{k['n_rows']} ({what})"),
        ("free parameters", f"{k['n_free']}"),
        ("fixed parameters", f"{k['n_fixed']} ({user} by the user, {k['n_fixed'] - user} unidentifiable)"),
        ("degrees of freedom", f"{k['dof']}"),
        ("redundancy", f"{_g(k['redundancy'], '.3f')} (rows per free parameter)"),
        ("cost ½‖e‖²", f"{_g(res.cost)} " + ("(weighted rows, e in σ units)" if weighted else "mm²")),
    ]
    n_pos = 3 * k["n_poses"]
    if n_pos and np.isfinite(res.cost) and not weighted:
        rows.append(("RMS residual", f"{_g(math.sqrt(2 * res.cost / n_pos))} mm (per coordinate)"))
        if not joint and k["dof"] > 0:
            rows.append(("σ̂ = √(‖e‖²/dof)", f"{_g(math.sqrt(2 * res.cost / k['dof']))} mm"))
    chi2 = res.extra.get("chi2_per_dof")
    if chi2 is not None and np.isfinite(chi2):
        rows.append(("χ²/dof", f"{_g(chi2, '.4g')} (measurement σ given)"))
    elif sigma_mm and k["dof"] > 0 and not weighted:
        rows.append(("χ²/dof", f"{_g(2 * res.cost / (sigma_mm**2 * k['dof']), '.4g')} (σ = {sigma_mm:g} mm)"))
    u = res.uncertainty if res.success else None
    if u is not None and k["n_free"]:  # the one rank definition (casadical.analysis.fit_rank), as summary.csv
        full = "full" if res.rank == k["n_free"] else "RANK-DEFICIENT"
        rows.append(("rank of J at the solution", f"{res.rank} of {k['n_free']} free ({full})"))
    priors, dom = prior_marks(res)
    if priors:
        shown = ", ".join(sorted(dom)[:8]) + (" …" if len(dom) > 8 else "")
        rows.append(
            (
                "priors (MAP)",
                f"{len(priors)} parameters pulled toward nominal ({len(priors)} of the residual rows); "
                f"{len(dom)} prior-dominated (posterior σ > prior σ/√2)" + (f": {shown}" if dom else ""),
            )
        )
    ori = res.extra.get("orientation_step")
    if ori:
        rows.append(("tool rotation RMS", f"{_g(math.degrees(ori['rot_rms_rad']), '.4g')} deg"))
    c = res.conditioning
    if c:
        rows.append(
            (
                "cond (σmax/σmin)",
                ", ".join(
                    f"{lab} {_g(c[key], '.4g')}"
                    for key, lab in (
                        ("cond_J", "J"),
                        ("cond_J_scaled", "J scaled"),
                        ("cond_Jp", "J_p"),
                        ("cond_RB", "R_B"),
                    )
                    if key in c
                ),
            )
        )
    return rows + list(extra)


def summary_stats(summary: pd.DataFrame, res: CalibrationResult) -> list[tuple[str, str]]:
    """Extra fit-statistics rows for ``res`` from its ``summary.csv`` row: errors per set, orientation, outliers."""
    if not len(summary):
        return []
    row = summary[(summary["method"] == res.method) & (summary["variant"] == res.variant)]
    if not len(row):
        return []
    r = row.iloc[0]
    out = []
    for key, name in (("cal", "calibration"), ("val", "validation")):
        if np.isfinite(r.get(f"{key}_mean_mm", np.nan)):
            out.append(
                (
                    f"{name} position error",
                    f"mean {_g(r[f'{key}_mean_mm'], '.4g')}, "
                    f"RMS {_g(r[f'{key}_rms_mm'], '.4g')}, max {_g(r[f'{key}_max_mm'], '.4g')} mm",
                )
            )
        if np.isfinite(r.get(f"{key}_rot_mean_deg", np.nan)):
            out.append(
                (
                    f"{name} rotation error",
                    f"mean {_g(r[f'{key}_rot_mean_deg'], '.4g')}, "
                    f"max {_g(r[f'{key}_rot_max_deg'], '.4g')} deg (geodesic)",
                )
            )
    if r.get("orientation", "none") != "none":
        out.append(("orientation data", f"{r['orientation']}"))
    if r.get("loss", "linear") != "linear" or r.get("n_outliers", 0):
        out.append(
            (
                "robust loss / outliers",
                f"{r.get('loss', 'linear')}, {int(r.get('n_outliers', 0))} pose(s) flagged in the calibration set",
            )
        )
    return out


def _status_line(res: CalibrationResult) -> str:
    head = "converged" if res.success else "NOT CONVERGED"
    status = res.status
    # "converged — converged: cost tolerance" would say it twice
    if status.startswith(head):
        status = status[len(head) :].lstrip(" :—-")
    elif not res.success and status.startswith("not converged"):
        status = status[len("not converged") :].lstrip(" :—-")
    return head + (f" ({status})" if status else "")


def _param_rows(res: CalibrationResult) -> list[tuple[str, str, str, str, str, str]]:
    se = res.std_errors if res.success else {}
    p0 = dict(zip(res.names, res.eta0 * res._scale()))
    priors, dom = prior_marks(res)
    rows = []
    for n, st in zip(res.names, parameter_status(res)):
        v, s = res.params[n], se.get(n, float("nan"))
        unit = res.units[res.names.index(n)] if res.units else ""
        pm = f"± {s:.4g}" if np.isfinite(s) else ("(fixed)" if st != "identified" else "± nan")
        rel = f"({100 * abs(s / v):.2f}%)" if np.isfinite(s) and v != 0 else ""
        mark = ""
        if n in priors:
            mark = f", prior σ {priors[n]:.4g}" + (" PRIOR-DOMINATED" if n in dom else "")
        rows.append((n, f"{v:.6g}", pm, unit, f"{v - p0[n]:+.4g}", st + (f" {rel}" if rel else "") + mark))
    return rows


def _correlations(res: CalibrationResult, threshold: float) -> list[tuple[str, str, float]]:
    u = res.uncertainty if res.success else None
    if u is None:
        return []
    idx = np.flatnonzero(u.free)
    out = [
        (u.names[i], u.names[j], float(u.correlation[i, j]))
        for a, i in enumerate(idx)
        for j in idx[a + 1 :]
        if np.isfinite(u.correlation[i, j]) and abs(u.correlation[i, j]) > threshold
    ]
    return sorted(out, key=lambda t: -abs(t[2]))


def fit_report(
    res: CalibrationResult,
    sigma_mm: float | None = None,
    extra_stats: Sequence[tuple[str, str]] = (),
    threshold: float = CORRELATION_REPORT,
    skip_notes: Sequence[str] = (),
) -> str:
    """lmfit-style text report: status, fit statistics, parameters ± standard error, correlations, warnings.

    Parameters are in file units (deg, mm); ``change`` = estimate − nominal;
    only correlations with |ρ| > ``threshold`` are listed. Warnings in
    ``skip_notes`` (printed once for all methods by the caller) are left out.
    """
    lines = [
        f"[[Fit: {res.label}]] {_status_line(res)}; {res.iterations} iterations, {res.time_s * 1e3:.1f} ms",
        "[[Fit statistics]]",
    ]
    stats = fit_statistics(res, sigma_mm, extra_stats)
    w = max(len(a) for a, _ in stats)
    lines += [f"    {a:<{w}}  {b}" for a, b in stats]
    lines.append("[[Parameters]] (file units: deg, mm; change = estimate − nominal)")
    rows = [("name", "estimate", "± std. error", "unit", "change", "status (|std. error / estimate|)")]
    rows += _param_rows(res)
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    for r in rows:
        lines.append(
            "    "
            + "  ".join(f"{r[i]:<{widths[i]}}" if i in (0, 2, 3) else f"{r[i]:>{widths[i]}}" for i in range(5))
            + f"  {r[5]}"
        )
    corr = _correlations(res, threshold)
    if corr:
        lines.append(f"[[Correlations]] (|ρ| > {threshold:g})")
        lines += [f"    C({a}, {b}) = {rho:+.4f}" for a, b, rho in corr]
    notes = [w for w in res.warnings if w not in set(skip_notes)]
    notes += [f"message: {res.message}"] if not res.success else []
    if notes:
        lines.append("[[Warnings]]")
        lines += [f"    {n}" for n in notes]
    lines.append(f"({SIGN_CONVENTION})")
    return "\n".join(lines)


def fit_report_markdown(
    res: CalibrationResult,
    sigma_mm: float | None = None,
    heading: str = "###",
    threshold: float = CORRELATION_REPORT,
    skip_notes: Sequence[str] = (),
    extra_stats: Sequence[tuple[str, str]] = (),
) -> str:
    """The fit report as Markdown tables (for notebooks and ``report.md``); see :func:`fit_report`."""
    out = [
        f"{heading} {res.label}: {_status_line(res)}",
        "",
        f"{res.iterations} iterations, {res.time_s * 1e3:.1f} ms.",
        "",
        "| statistic | value |",
        "|---|---|",
    ]
    out += [f"| {a} | {b} |" for a, b in fit_statistics(res, sigma_mm, extra_stats)]
    out += [
        "",
        "Parameters in file units (deg, mm); change = estimate − nominal.",
        "",
        "| name | estimate | ± std. error | unit | change | status |",
        "|---|---:|---|---|---:|---|",
    ]
    out += [f"| {' | '.join(r)} |" for r in _param_rows(res)]
    corr = _correlations(res, threshold)
    if corr:
        out += ["", f"Correlations with |ρ| > {threshold:g}:", ""]
        out += [f"- C({a}, {b}) = {rho:+.4f}" for a, b, rho in corr]
    notes = [w for w in res.warnings if w not in set(skip_notes)]
    if notes:
        out += ["", "Warnings:", ""] + [f"- {w}" for w in notes]
    out += ["", f"Sign convention: {SIGN_CONVENTION}."]
    return "\n".join(out)


def format_result(res: CalibrationResult) -> str:
    """A few lines describing one result."""
    lines = [
        f"{res.label}: {_status_line(res)}",
        f"  iterations {res.iterations}, cost ½‖e‖² = {res.cost:.6g} mm², time {res.time_s * 1e3:.1f} ms",
    ]
    c = res.conditioning
    if c:
        lines.append(
            "  cond (σmax/σmin): J {:.4g}, J scaled {:.4g}, J_p {:.4g}, R_B {:.4g}".format(
                c.get("cond_J", np.nan),
                c.get("cond_J_scaled", np.nan),
                c.get("cond_Jp", np.nan),
                c.get("cond_RB", np.nan),
            )
        )
    for w in res.warnings:
        lines.append(f"  note: {w}")
    if not res.success:
        lines.append(f"  message: {res.message}")
    return "\n".join(lines)


def format_summary(summary: pd.DataFrame) -> str:
    """The main columns of ``summary.csv`` as a console table."""
    cols = [
        "method",
        "variant",
        "success",
        "iterations",
        "cost_mm2",
        "cal_rms_mm",
        "val_mean_mm",
        "val_max_mm",
        "time_s",
        "compile_s",
    ]
    df = summary.copy()
    if "variant" in df and not df["variant"].astype(bool).any():
        cols.remove("variant")
    cols = [c for c in cols if c in df and (c != "compile_s" or (df[c] > 0).any())]
    return df[cols].to_string(index=False, float_format=lambda v: f"{v:.6g}")


def _clean(v):
    """JSON-safe scalar: numpy → Python, NaN/inf → None."""
    if isinstance(v, (np.generic,)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def json_summary(summary: pd.DataFrame, parameters: pd.DataFrame, version: str) -> dict:
    """The ``--json`` document: ``{"casadical": VERSION, "methods": [summary row + "parameters"]}``.

    Each method object has every ``summary.csv`` column and ``parameters``,
    a list of ``{"name", "unit", "status", "nominal", "estimate", "std_error"}``
    in file units. NaN is written as null.
    """
    methods = []
    for row in summary.to_dict("records"):
        p = parameters[(parameters["method"] == row["method"]) & (parameters["variant"] == row.get("variant", ""))]
        item = {k: _clean(v) for k, v in row.items()}
        item["parameters"] = [
            {k: _clean(r[k]) for k in ("name", "unit", "status", "nominal", "estimate", "std_error")}
            for r in p.to_dict("records")
        ]
        methods.append(item)
    return {"casadical": version, "methods": methods}

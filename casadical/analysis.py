"""What is computed from a finished fit: rank, conditioning, uncertainty, residuals, outlier flags.

A :class:`~casadical.result.CalibrationResult` holds values. What costs more
than the fit itself (condition numbers, the covariance of the parameters)
or needs the prepared data is computed here, on first access, by a
:class:`FitAnalysis` the solver front end attaches as ``res.analysis``;
``res.rank``, ``res.conditioning`` and ``res.uncertainty`` delegate to it.

:attr:`FitAnalysis.rank` is casadical's one rank definition of a fit: the
numerical rank (:func:`casadical.identifiability.numerical_rank`, tolerance
:data:`~casadical.identifiability.NULL_RTOL` of the column-normalised J) of
the weighted stacked rows the fit used — σ and robust weights, orientation
rows and the tool rotations they identify included — the same as
``casadical identifiability`` on those rows and as the fit report.

Outliers: pose i is flagged if its *studentized* residual exceeds
√χ²₃(0.999) ≈ 4.03: r_i = (I − H_ii)^(−1/2)·e_i/σ̂ with H_ii the pose's 3 × 3
block of the hat matrix J(JᵀJ)⁻¹Jᵀ (a fitted residual has covariance
σ²(I − H_ii), smaller than σ², most for poses of high leverage: the raw
1.4826·MAD of e comes out 3–18 % low, √(dof/rows) on average); σ̂ = σ when
given, else a robust and efficient scale of the r_i: 1.4826·MAD, then twice
the RMS of the poses below the threshold, divided by √0.99487 (the mean of
χ²₃ truncated at its 0.999 quantile, over 3). Without leverages (many
poses, rotation residuals) e is scaled by √(rows/dof) instead. Clean
Gaussian data gives the nominal 0.1 % false alarms (tests/test_trust.py).

This module never imports :mod:`casadical.solvers` (the import-linter layers contract): it reads the
prepared problem (:mod:`casadical.problem`), its rows (:mod:`casadical.observations`) and the Gram
evaluators (:mod:`casadical.evaluators`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from .identifiability import NULL_RTOL, numerical_rank
from .limits import DENSE_POSES
from .observations.rows import residual_jacobian

if TYPE_CHECKING:  # pragma: no cover
    from .data import Measurements
    from .kinematics import Kinematics
    from .model import RobotModel
    from .result import CalibrationResult
    from .uncertainty import UncertaintyResult

__all__ = [
    "MAD_FLOOR",
    "OUTLIER_THRESHOLD",
    "TRUNCATED_MEAN",
    "FitAnalysis",
    "conditioning_at",
    "conditioning_rows",
    "PoseResiduals",
    "fit_rank",
    "flag_outliers",
    "mad_sigma",
    "pose_leverage",
    "pose_residuals",
    "position_errors",
    "rank_rows",
    "residuals",
    "robust_scale",
    "rotation_errors",
    "studentize",
]

#: per-pose threshold of ‖e‖/σ̂: √χ²₃(0.999)
OUTLIER_THRESHOLD = 4.0331422236561565  # √χ²₃(0.999) = sqrt(scipy.stats.chi2.ppf(0.999, 3)); importing
# scipy.stats costs ~0.6–3 s per CLI start (tests/test_large_data.py checks the value)
#: floors of the MAD σ̂ for flagging (mm, rad): residuals of exact data are rounding, not outliers
MAD_FLOOR = (1e-6, 1e-9)
#: E[χ²₃ | χ²₃ < q]/3 for q = χ²₃(0.999): the consistency factor of the truncated RMS scale
#: (= F_χ²₅(q)/F_χ²₃(q); tests/test_trust.py checks it with scipy.stats)
TRUNCATED_MEAN = 0.9948712017082229


# ------------------------------------------------------------------------------------------ the fit's analysis


class FitAnalysis:
    """Rank, conditioning and uncertainty of one fit, each computed on first access and cached.

    Parameters
    ----------
    prep : Prepared
        The prepared problem the fit solved (its rows: σ, robust and orientation rows).
    result : CalibrationResult
        The fit; its final ``eta`` (after a separate orientation step) and
        robust weights (``extra['robust']['weights']``) are read at access.
    eta_free : ndarray, optional
        Free parameters for the condition numbers (default ``result.eta[prep.free]``).
    scaling : ndarray, optional
        Column scaling of ``cond_J_scaled`` (default the thesis scaling).
    conditioning : bool
        False: no condition numbers (an unsolved, underdetermined result).
    """

    def __init__(
        self,
        prep: Any,
        result: CalibrationResult,
        eta_free: np.ndarray | None = None,
        scaling: np.ndarray | None = None,
        conditioning: bool = True,
    ):
        self.prep, self.result = prep, result
        self._eta = None if eta_free is None else np.array(eta_free, dtype=float)
        self._scaling = scaling
        self._want_conditioning = conditioning
        self._cache: dict[str, Any] = {}

    def computed(self, name: str) -> bool:
        """True once ``name`` (``rank``, ``conditioning``, ``uncertainty``) has been computed."""
        return name in self._cache

    def _eta_free(self) -> np.ndarray:
        return self._eta if self._eta is not None else np.asarray(self.result.eta, float)[self.prep.free]

    def _finite(self) -> bool:
        return bool(np.all(np.isfinite(self._eta_free())))

    @property
    def rank(self) -> int:
        """Numerical rank of the weighted stacked rows the fit used (:func:`fit_rank`)."""
        if "rank" not in self._cache:
            ok = self.prep.free.any() and self._finite()
            self._cache["rank"] = fit_rank(self.prep, self.result) if ok else 0
        return self._cache["rank"]

    @property
    def conditioning(self) -> dict[str, float]:
        """Condition numbers at the solution (:func:`conditioning_at`)."""
        if "conditioning" not in self._cache:
            ok = self._want_conditioning and self._finite()
            self._cache["conditioning"] = (
                dict(conditioning_at(self.prep, self._eta_free(), self._scaling)) if ok else {}
            )
        return self._cache["conditioning"]

    @property
    def uncertainty(self) -> UncertaintyResult | None:
        """First-order covariance of all parameters (:func:`casadical.uncertainty.result_uncertainty`)."""
        if "uncertainty" not in self._cache:
            from .uncertainty import result_uncertainty

            self._cache["uncertainty"] = result_uncertainty(self.prep, self.result) if self._finite() else None
        return self._cache["uncertainty"]

    def __repr__(self) -> str:
        return f"FitAnalysis({self.result.label!r}, computed={sorted(self._cache)})"


def _pose_subset(prep: Any, idx: np.ndarray) -> Any:
    """A shallow copy of ``prep`` with the poses ``idx`` only (rows' σ, rotations and robust factors too)."""
    M = prep.M

    def take(a):
        return a[idx] if a is not None and np.ndim(a) and len(a) == M else a

    rows = prep.rows
    if rows is not None:
        rows = replace(rows, sp=take(rows.sp), sr=take(rows.sr), Rm=take(rows.Rm), robust=take(rows.robust))
    P = np.ascontiguousarray(prep.P[idx])
    return replace(
        prep,
        Q=np.ascontiguousarray(prep.Q[idx]),
        P=P,
        y=P.reshape(-1),
        Tm=take(prep.Tm),
        rows=rows,
        rank_index=None,  # the subset is the rank's poses
        pose_labels=take(prep.pose_labels),
        caches={},  # caches hold per-pose data of the full set
    )


def rank_rows(prep: Any, result: CalibrationResult) -> tuple[np.ndarray, list[str]]:
    """The rows that decide the rank of ``result``: (∂e/∂η, names) over at most ``RANK_POSES`` poses.

    The weighted stacked rows of the fit (σ, the final robust weights,
    orientation rows; in separate mode the orientation rows and the tool
    rotations as well), as for the standard errors, on the fixed pose
    subset ``prep.extra['rank_index']`` for many poses (the rank is generic).
    """
    from .uncertainty import uncertainty_rows

    idx = prep.extra.get("rank_index")
    idx = None if idx is None else np.asarray(idx)[np.asarray(idx) < prep.M]
    if idx is not None and idx.size < prep.M:
        w = result.extra.get("robust", {}).get("weights")
        sub = SimpleNamespace(eta=result.eta, extra={} if w is None else {"robust": {"weights": np.asarray(w)[idx]}})
        # uncertainty_rows reads eta and extra only: the namespace stands in for the result
        prep, result = _pose_subset(prep, idx), cast("CalibrationResult", sub)
    _, J, _, names = uncertainty_rows(prep, result)
    return J, names


def fit_rank(prep: Any, result: CalibrationResult, rtol: float = NULL_RTOL) -> int:
    """THE rank of a fit: :func:`~casadical.identifiability.numerical_rank` of :func:`rank_rows`.

    Counts every row the fit used (orientation rows included), so a
    full-pose fit of the tool rotations has full rank, as in ``casadical
    identifiability`` and the fit report.
    """
    J, _ = rank_rows(prep, result)
    return numerical_rank(J, rtol)


# ------------------------------------------------------------------------------------------ residuals


#: poses per chunk of :func:`position_errors` (a multiple of the compiled batch, casadical.batch.CHUNK)
ERROR_CHUNK = 1 << 16


def position_errors(kin: Kinematics, model: RobotModel, eta: np.ndarray, meas: Measurements) -> np.ndarray:
    """Measured − predicted positions (M, 3), mm.

    Chunk by chunk: the joint values are converted to internal units and the positions predicted 65536
    poses at a time, so only the result is of the set's size (10⁶ poses: 24 MB, not a 48 MB converted
    copy of q, its contiguous copy and the 24 MB predicted positions besides).
    """
    meas.check_model(model)
    p = meas.p
    if p is None:
        raise ValueError(f"{meas.source}: no measured positions")
    if meas.M <= ERROR_CHUNK:
        return p - kin.positions(eta, model.joints_to_internal(meas.q))
    d = np.empty((meas.M, 3))
    for a in range(0, meas.M, ERROR_CHUNK):
        b = min(a + ERROR_CHUNK, meas.M)
        np.subtract(p[a:b], kin.positions(eta, model.joints_to_internal(meas.q[a:b])), out=d[a:b])
    return d


def rotation_errors(kin: Kinematics, model: RobotModel, eta: np.ndarray, meas: Measurements) -> np.ndarray:
    """Rotation residuals log(R_predᵀR_meas) (M, 3), rad."""
    from .rotations import so3_log

    if meas.R is None:
        raise ValueError(f"{meas.source}: no measured rotations")
    T = kin.fk_batch(eta, meas.q_internal(model))
    return so3_log(T[:, :3, :3], meas.R)


@dataclass
class PoseResiduals:
    """Per-pose residuals of one parameter set on one measurement set (measured − predicted).

    Attributes
    ----------
    method, variant, set : str
    pose : ndarray (M,)
        The set's pose labels.
    position : ndarray (M, 3)
        dx, dy, dz in mm.
    rotation : ndarray (M, 3) or None
        Rotation vectors log(R_predᵀR_meas) in rad, when rotations are measured and used.
    outlier : ndarray of bool (M,)
    """

    method: str
    variant: str
    set: str
    pose: np.ndarray
    position: np.ndarray
    rotation: np.ndarray | None
    outlier: np.ndarray


def _sigma_rows(meas: Measurements, sigma_pos: float | None, sigma_rot: float | None):
    sp = np.full((meas.M, 3), sigma_pos) if sigma_pos is not None else meas.sigma_pos
    sr = np.full((meas.M, 3), sigma_rot) if sigma_rot is not None else meas.sigma_rot
    return sp, (None if sr is None else np.radians(sr))


def pose_residuals(
    kin: Kinematics,
    model: RobotModel,
    eta: np.ndarray,
    meas: Measurements,
    use_rot: bool = False,
    sigma_pos: float | None = None,
    sigma_rot: float | None = None,
    flags: np.ndarray | None = None,
    label: tuple[str, str, str] = ("", "", ""),
    known: np.ndarray | None = None,
) -> PoseResiduals:
    """Residuals of ``eta`` on ``meas`` and their outlier flags (``flags``, e.g. the fit's own, win
    when they have one entry per pose; else :func:`flag_outliers` with σ from the flags or the set's
    sigma columns, or the robust scale). ``known``: position residuals already computed (the fit
    statistics'), used if they are those of ``meas`` (:func:`_same_errors`)."""
    d = (
        known
        if known is not None and _same_errors(known, kin, model, eta, meas)
        else position_errors(kin, model, eta, meas)
    )
    er = rotation_errors(kin, model, eta, meas) if (meas.R is not None and use_rot) else None
    if flags is None or len(flags) != meas.M:
        sp, sr = _sigma_rows(meas, sigma_pos, sigma_rot)
        flags, _ = flag_outliers(d, er, sp, sr if er is not None else None)
    return PoseResiduals(*label, np.asarray(meas.pose), d, er, np.asarray(flags, bool))


def _same_errors(known: np.ndarray, kin: Kinematics, model: RobotModel, eta: np.ndarray, meas: Measurements) -> bool:
    """Whether ``known`` are ``meas``'s position residuals at ``eta``: the shape, and 64 poses spread over the
    set recomputed bit for bit (the fit may have seen another set, e.g. without its outliers)."""
    if meas.p is None or known.shape != (meas.M, 3):
        return False
    idx = np.unique(np.linspace(0, meas.M - 1, 64).astype(int))
    sub = meas.p[idx] - kin.positions(eta, model.joints_to_internal(meas.q[idx]))
    return bool(np.array_equal(sub, known[idx]))


def residuals(
    results: list[CalibrationResult],
    model: RobotModel,
    kin: Kinematics,
    sets: Mapping[str, Measurements | None],
    sigma_pos: float | None = None,
    sigma_rot: float | None = None,
    include_start: bool = False,
) -> list[PoseResiduals]:
    """:func:`pose_residuals` of every result (and the start model first, with ``include_start``) on every set.

    Rotation residuals where a set has rotations and the fit used them (or the
    model marks them as measured); on the calibration set the fit's own
    outlier flags (``res.extra['outliers']``). Formatted by
    :func:`casadical.report.residual_frame`.
    """
    runs: list[tuple[str, str, np.ndarray, dict, bool]] = (
        [("start", "", model.eta_nominal, {}, model.has_orientation)] if include_start else []
    )
    runs += [
        (
            res.method,
            res.variant,
            res.eta,
            res.extra,
            res.extra.get("orientation", "none") != "none" or model.has_orientation,
        )
        for res in results
    ]
    out = []
    for method, variant, eta, extra, use_rot in runs:
        for name, meas in sets.items():
            if meas is None or meas.M == 0:  # e.g. sockets/planes only: no measured point
                continue
            flags = extra.get("outliers") if name == "calibration" else None
            known = extra.pop("_position_errors", None) if name == "calibration" else None  # once: 24 MB at 10⁶
            out.append(
                pose_residuals(
                    kin, model, eta, meas, use_rot, sigma_pos, sigma_rot, flags, (method, variant, name), known
                )
            )
    return out


# ------------------------------------------------------------------------------------------ outlier flags


def _median(x: np.ndarray, overwrite: bool = False) -> float:
    """``np.median`` of a non-empty 1-d float array, bit for bit: its partition (the middle one or two
    and the largest, where a NaN sorts) and the mean of the middle (a/1, or (a + b)/2); NaN if any is NaN.

    ~1.5 against ~7 µs for a small array (the dispatch, axis handling and ``np.mean`` of ``np.median``).
    """
    n = x.size
    h = n // 2
    kth = [h - 1, h, n - 1] if n % 2 == 0 else [h, n - 1]
    if overwrite:
        x.partition(kth)
        part = x
    else:
        part = np.partition(x, kth)
    last = float(part[n - 1])
    if last != last:  # NaN
        return last
    return float(part[h]) if n % 2 else (float(part[h - 1]) + float(part[h])) / 2


def mad_sigma(e: np.ndarray) -> float:
    """Robust σ of residual components: 1.4826 · median |e − median(e)|."""
    e = np.asarray(e, float).ravel()
    if not e.size:
        return float("nan")
    d = e - _median(e)
    np.abs(d, out=d)  # one temporary of e's size, not three (10⁶ poses: 24 MB each)
    return float(1.4826 * _median(d, overwrite=True))


def pose_leverage(J: np.ndarray, M: int, svd: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Blocks H_ii (M, 3, 3) of the hat matrix of J (3M × N, rows pose by pose), from an SVD (rank-safe).

    ``svd``: (U, s) of J or of J with its columns scaled (the same hat matrix), if already computed.
    """
    U, s = svd if svd is not None else np.linalg.svd(np.asarray(J, float)[: 3 * M], full_matrices=False)[:2]
    U = U[:, s > 1e-12 * s[0]] if s.size and s[0] > 0 else U[:, :0]
    Ui = U.reshape(M, 3, -1)
    return np.einsum("mik,mjk->mij", Ui, Ui)


def studentize(e: np.ndarray, H: np.ndarray | None = None, factor: float = 1.0) -> np.ndarray:
    """r_i = (I − H_ii)^(−1/2)·e_i per pose (or factor·e_i without H); components of a pose with
    leverage ≈ 1 along a direction (a pose that alone fixes a parameter) are set to 0 there."""
    e = np.asarray(e, float)
    if H is None:
        return e * factor
    w, V = np.linalg.eigh(np.eye(3)[None] - H)
    c = np.einsum("mji,mj->mi", V, e)
    c = np.where(w > 1e-8, c / np.sqrt(np.maximum(w, 1e-8)), 0.0)
    return np.einsum("mij,mj->mi", V, c)


def robust_scale(r: np.ndarray, floor: float) -> float:
    """σ̂ of studentized residuals (M, 3): 1.4826·MAD, then twice the truncated RMS (module docstring)."""
    s = max(mad_sigma(r), floor)
    sq = (r * r).sum(axis=1)  # (array methods and math.sqrt: the same numbers, without numpy's wrappers)
    for _ in range(2):
        keep = sq <= (OUTLIER_THRESHOLD * s) ** 2
        n = int(np.count_nonzero(keep))
        if not n:
            break
        s = max(math.sqrt(float(sq[keep].sum()) / (3 * n * TRUNCATED_MEAN)), floor)
    return s


def flag_outliers(
    ep: np.ndarray,
    er: np.ndarray | None = None,
    sp: np.ndarray | None = None,
    sr: np.ndarray | None = None,
    leverage: np.ndarray | None = None,
    factor: float = 1.0,
    studentized: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Outlier flags per pose.

    Parameters
    ----------
    ep : (M, 3) position residuals, mm
    er : (M, 3) rotation residuals, rad, or None
    sp, sr : (M, 3) σ (mm, rad) or None (then the robust scale of the studentized residuals)
    leverage : (M, 3, 3), optional
        Hat-matrix blocks of the position rows (:func:`pose_leverage`, of the
        σ-weighted J when σ is given); None for data the fit did not use.
    factor : float
        Without ``leverage``: e is scaled by this (√(rows/dof) for fitted residuals, 1 for validation).
    studentized : (M, 3), optional
        The position rows' studentized residuals if already computed (what :func:`studentize` of
        ``ep / sp`` or ``ep`` with ``leverage`` and ``factor`` gives; the fit statistics' compiled kernel,
        :func:`casadical.evaluators.gram.studentized_residuals`); ``leverage`` and ``factor`` are then unused
        for them.

    Returns
    -------
    flags : bool (M,)
    info : dict with the σ̂ used (``sigma_pos_mm``, ``sigma_rot_deg``), the threshold and ``ratio`` (M,),
        each pose's studentized ‖r_i‖/σ̂ of the position rows
    """
    info: dict[str, Any] = {"threshold": OUTLIER_THRESHOLD}
    if sp is not None:
        r = studentize(ep / sp, leverage, factor) if studentized is None else studentized
        s = 1.0
        info["sigma_pos_mm"] = float(np.mean(sp))
    else:
        r = studentize(ep, leverage, factor) if studentized is None else studentized
        s = robust_scale(r, MAD_FLOOR[0])
        info["sigma_pos_mm"] = float(s)
    ratio = np.sqrt((r * r).sum(axis=1)) / s  # np.linalg.norm(r, axis=1), without its wrapper
    info["ratio"] = ratio
    flags = ratio > OUTLIER_THRESHOLD
    if er is not None:
        rr = studentize(er / sr if sr is not None else er, None, factor)
        s = 1.0 if sr is not None else robust_scale(rr, MAD_FLOOR[1])
        info["sigma_rot_deg"] = float(np.degrees(np.mean(sr))) if sr is not None else float(np.degrees(s))
        flags |= np.linalg.norm(rr, axis=1) / s > OUTLIER_THRESHOLD
    return flags, info


# ------------------------------------------------------------------------------------------ conditioning


def conditioning_at(prep: Any, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict[str, float]:
    """Condition numbers of J (unscaled, scaled, thesis-scaled, column-norm), J_p and R_B at eta.

    Each as σmax/σmin (``cond_X``) and λmax/λmin of the normal matrix (``cond_X_eig``).
    ``cond_J_scaled`` uses ``scaling`` if given, else the thesis scaling. Of
    the weighted stacked rows when the problem has σ, robust weights or
    orientation rows; from the Gram matrices above ``DENSE_POSES`` poses
    (no 3M × N matrix).
    """
    from .conditioning import calibration_matrices, condition_numbers
    from .observations.rows import rows_active

    if rows_active(prep):
        return conditioning_rows(prep, eta_free, scaling)
    fm = prep.free_model
    if prep.M > DENSE_POSES and fm.n_rot and fm.n_trans:  # from Gram matrices: no 3M × N matrix
        from .evaluators.gram import gram_conditioning

        return gram_conditioning(prep, eta_free, scaling)
    mats = calibration_matrices(prep.kin, fm, eta_free, prep.Q, prep.y)
    mats["J_scaled"] = mats["J"] * scaling if scaling is not None else mats["J_thesis"]
    out = {}
    for k, A in mats.items():
        c = condition_numbers(A)
        out[f"cond_{k}"] = c["sigma"]
        out[f"cond_{k}_eig"] = c["eig"]
    return out


def conditioning_rows(prep, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict[str, float]:
    """Condition numbers (as :func:`conditioning_at`) of the weighted stacked rows."""
    from .conditioning import column_norm_scaling, condition_numbers, thesis_scaling
    from .evaluators.linalg import project_out
    from .observations.rows import separable, stacked_drc

    fm = prep.free_model
    if prep.M > DENSE_POSES and fm.n_rot and fm.n_trans:  # one weight per pose: from the Gram kernels
        from .evaluators.weighted import weighted_conditioning

        out = weighted_conditioning(prep, eta_free, scaling)
        if out is not None:
            return out
    _, Je = residual_jacobian(prep, eta_free)
    mats = {"J": Je, "J_thesis": Je * thesis_scaling(fm, eta_free), "J_colnorm": Je * column_norm_scaling(Je)}
    if fm.n_rot and fm.n_trans:
        r, _ = fm.split(eta_free)
        sp = separable(prep, r)
        mats["Jp"] = project_out(stacked_drc(prep, r, sp), sp["Q"])
        w = prep.rows.pos_w() if prep.rows is not None else None  # sockets/planes only: no main rows
        if getattr(prep, "setups", None):  # the setups' rows with t too: the triangular factor of the weighted stack
            mats["RB"] = sp["R"]
        else:
            mats["RB"] = sp["RB"] if w is None else sp["RB"] * w[:, None]
    mats["J_scaled"] = Je * scaling if scaling is not None else mats["J_thesis"]
    out = {}
    for k, A in mats.items():
        c = condition_numbers(A)
        out[f"cond_{k}"] = c["sigma"]
        out[f"cond_{k}_eig"] = c["eig"]
    return out

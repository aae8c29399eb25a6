"""Weighted measurement rows: positions and orientations in one least-squares problem.

For M poses the residual is the stack

    e(r, t) = [ W_p (y − R_B(r) t − c_B(r)) ]      3M position rows (1/σ_pos, per axis)
              [ W_r φ(r)                    ]      3M orientation rows, φ = log(R_predᵀ R_meas)

with W = diag(1/σ) and the cost Σ(e/σ)² / 2. The orientation rows depend on
r only, so the problem stays separable: they are rows of the separable
system whose t-coefficients are zero. ``t(r)`` is the weighted least-squares
solution of the position rows, the projection P⊥ acts on the position rows
only, and the orientation rows join the projected residual and J_p as they
are. Written as "prediction" rows, the orientation block has A = 0 and
c = −W_r φ(r), so the solvers' formulas (ρ = y − A t − c, J_p = P⊥ ∂(A t + c)/∂r)
hold unchanged for the whole stack once the orthonormal factor of A is padded
with zero rows.

Without weights, robust weights or orientation rows every function here
returns exactly what the position-only code returns (bit-identical results).
Robust (IRLS) weights multiply a pose's rows by √w_i.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..data import Measurements
from ..model import RobotModel
# the measurement model and its observation objects live in casadical.observations
from ..observations import ORIENTATION_MODES, Rows, build_rows, decide_orientation  # noqa: F401
from ..observations import PoseObservation, PositionObservation
from ..observations import stack as _stack
from ..problem import DENSE_POSES

__all__ = ["ORIENTATION_MODES", "Rows", "decide_orientation", "build_rows", "rows_active", "separable",
           "stacked_drc", "residual_jacobian", "weighted_residual", "block_residuals", "mad_sigma",
           "gram_fallback_note", "StackedKinematics", "DEFAULT_ANALYSIS_SIGMA"]

#: σ (mm, rad) used by identifiability/design to combine rows when none is given:
#: 1 mm ≙ 1 mrad, i.e. a 1 m lever arm
DEFAULT_ANALYSIS_SIGMA = (1.0, 1e-3)


def rows_active(prep) -> bool:
    """True if the problem has weights, robust weights or orientation rows."""
    rows = getattr(prep, "rows", None)
    return rows is not None and (rows.sp is not None or rows.robust is not None or rows.joint)


def gram_fallback_note(prep) -> str | None:
    """A note if a gram backend was asked for but the rows need the dense path.

    Plain position rows and position rows with one weight per pose (isotropic σ,
    robust factors: :func:`.streaming_weighted.pose_weights`) run on the gram kernels.
    """
    if not rows_active(prep):
        return None
    from .streaming_weighted import pose_weights
    if pose_weights(prep) is not None:
        return None
    return ("the gram backend does not take orientation rows or per-axis σ yet; solved with the dense backend")


# ---------------------------------------------------------------------------
# the separable pieces of the weighted stack

def separable(prep, r: np.ndarray) -> dict:
    """t(r) and the pieces of eq. 4.3–4.9 for the weighted stack of ``prep.observations``
    (:func:`casadical.observations.stack.stacked_separable`: keys ``RB``, ``cB``, ``t``, ``rho``,
    ``Q``, ``R``, ``wrho_pos`` and, with orientation rows, ``D_rot``)."""
    if not rows_active(prep):  # plain positions: the thesis's pieces, bit for bit
        from .common import separable_pieces

        sp = separable_pieces(prep.kin, prep.free_model, r, prep.Q, prep.y)
        sp["wrho_pos"] = sp["rho"]
        return sp
    return _stack.stacked_separable(prep.observations, prep.kin, r, prep.Q)


def stacked_drc(prep, r: np.ndarray, sp: dict) -> np.ndarray:
    """∂(A t + c)/∂r of the weighted stack at (r, sp['t']) (position rows then orientation rows)."""
    if not rows_active(prep):
        return prep.kin.drc_batch(r, sp["t"], prep.Q)
    return _stack.stacked_drc(prep.observations, prep.kin, r, sp, prep.Q)


def residual_jacobian(prep, eta_free: np.ndarray, rows: Rows | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted stacked residual e (measured − prediction) and ∂e/∂η over the free parameters
    (:meth:`casadical.problem.Prepared.jacobian`; ``rows`` replaces ``prep.rows``)."""
    if rows is None:
        return prep.jacobian(eta_free)
    return _stack.stacked_jacobian(_stack.observations_for(prep.P, rows), prep.kin, eta_free, prep.Q)


def weighted_residual(prep, eta_free: np.ndarray) -> np.ndarray:
    """Weighted stacked residual without the Jacobian (:meth:`casadical.problem.Prepared.residual`)."""
    return prep.residual(eta_free)


def block_residuals(kin, model: RobotModel, eta: np.ndarray, meas: Measurements,
                    with_rot: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Unweighted per-pose residuals: positions (M, 3) mm and rotation vectors (M, 3) rad."""
    from ..rotations import so3_log

    Q = meas.q_internal(model)
    T = kin.fk_batch(eta, Q)
    ep = meas.p - T[:, :3, 3]
    er = so3_log(T[:, :3, :3], meas.R) if (with_rot and meas.R is not None) else None
    return ep, er


def mad_sigma(e: np.ndarray) -> float:
    """Robust σ of residual components: 1.4826 · median |e − median(e)|."""
    e = np.asarray(e, float).ravel()
    if not e.size:
        return float("nan")
    d = e - np.median(e)
    np.abs(d, out=d)  # one temporary of e's size, not three (10⁶ poses: 24 MB each)
    return float(1.4826 * np.median(d, overwrite_input=True))


def with_rows(prep, rows: Rows, eta0_full: np.ndarray | None = None):
    """A shallow copy of ``prep`` with other rows (and optionally another start)."""
    kw = {"rows": rows}
    if eta0_full is not None:
        kw["eta0_full"] = np.asarray(eta0_full, float).copy()
    return replace(prep, **kw)


# ---------------------------------------------------------------------------
# analysis: stacked rows for identifiability and design

class StackedKinematics:
    """A :class:`~casadical.kinematics.Kinematics` look-alike whose ``jacobian_batch``
    returns weighted position and orientation rows, interleaved per pose (6 rows).

    The orientation rows are the Jacobian of log(R(η)ᵀ R_m) at R_m = R(η), the
    tool-frame angular Jacobian; they need no measured rotations, so candidate
    sets work too. Everything else is delegated to the wrapped Kinematics.
    """

    def __init__(self, kin, sigma_pos_mm: float, sigma_rot_rad: float):
        self._kin = kin
        self.sigma = (float(sigma_pos_mm), float(sigma_rot_rad))
        self.rows_per_pose = PoseObservation.rows_per_pose()  # position and orientation rows, interleaved

    def __getattr__(self, name):
        return getattr(self._kin, name)

    def jacobian_batch(self, eta, Q) -> tuple[np.ndarray, np.ndarray]:
        p, J = self._kin.jacobian_batch(eta, Q)
        R = self._kin.fk_batch(eta, Q)[:, :3, :3]
        phi, Jr = self._kin.rot_log_batch(eta, Q, R)
        M, N = R.shape[0], J.shape[1]
        sp, sr = self.sigma
        Js = np.concatenate([J.reshape(M, -1, N) / sp, Jr.reshape(M, -1, N) / sr], axis=1)
        ps = np.concatenate([p.reshape(M, -1) / sp, phi.reshape(M, -1) / sr], axis=1)
        return ps.ravel(), Js.reshape(-1, N)

    def rc_batch(self, r, Q) -> tuple[np.ndarray, np.ndarray]:
        """Weighted R_B, c_B with the orientation rows (zero t-coefficients) below the position rows."""
        RB, cB = self._kin.rc_batch(r, Q)
        sp = self.sigma[0]
        return np.vstack([RB / sp, np.zeros_like(RB)]), np.concatenate([cB / sp, np.zeros_like(cB)])

    def drc_batch(self, r, t, Q) -> np.ndarray:
        """Weighted ∂(R_B t + c_B)/∂r with the orientation rows' ∂φ/∂r below (order of :meth:`rc_batch`)."""
        sp, sr = self.sigma
        D = self._kin.drc_batch(r, t, Q) / sp
        R = self._kin.fk_batch(self._kin.model.join(r, t), Q)[:, :3, :3]
        _, Jr = self._kin.rot_log_batch(r, Q, R, wrt="r")
        return np.vstack([D, -Jr / sr])


def conditioning_rows(prep, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict[str, float]:
    """Condition numbers (as :func:`~.common.conditioning_at`) of the weighted stacked rows."""
    from ..conditioning import column_norm_scaling, condition_numbers, thesis_scaling
    from .common import project_out

    fm = prep.free_model
    if prep.M > DENSE_POSES and fm.n_rot and fm.n_trans:  # one weight per pose: from the Gram kernels
        from .streaming_weighted import weighted_conditioning
        out = weighted_conditioning(prep, eta_free, scaling)
        if out is not None:
            return out
    _, Je = residual_jacobian(prep, eta_free)
    mats = {"J": Je, "J_thesis": Je * thesis_scaling(fm, eta_free), "J_colnorm": Je * column_norm_scaling(Je)}
    if fm.n_rot and fm.n_trans:
        r, _ = fm.split(eta_free)
        sp = separable(prep, r)
        mats["Jp"] = project_out(stacked_drc(prep, r, sp), sp["Q"])
        w = prep.rows.pos_w()
        mats["RB"] = sp["RB"] if w is None else sp["RB"] * w[:, None]
    mats["J_scaled"] = Je * scaling if scaling is not None else mats["J_thesis"]
    out = {}
    for k, A in mats.items():
        c = condition_numbers(A)
        out[f"cond_{k}"] = c["sigma"]
        out[f"cond_{k}_eig"] = c["eig"]
    return out


# ---------------------------------------------------------------------------
# σ estimation and fit statistics

#: floors of estimated σ (exact data would otherwise give zero weights' inverses)
_SIGMA_FLOOR = (1e-9, 1e-12)


def estimate_joint_sigmas(prep, solve_fn, robust: bool = False, rounds: int = 2) -> None:
    """Joint rows without σ: estimate σ_pos and σ_rot from the residuals of joint fits.

    Starts from 1 mm ≙ 1 mrad and re-estimates twice (variance components:
    σ̂²_k = ‖e_k‖²/(m_k (1 − n/m)) per block k, or 1.4826·MAD for a robust
    loss). Sets ``prep.rows.sp``/``sr`` in place, so every method solved on
    this ``prep`` uses the same weights.
    """
    rows, M = prep.rows, prep.M
    sp, sr = DEFAULT_ANALYSIS_SIGMA
    for _ in range(rounds):
        trial = replace(rows, sp=np.full((M, 3), sp), sr=np.full((M, 3), sr))
        res = solve_fn(with_rows(prep, trial))
        eta = res.eta[prep.free]
        ep = prep.y - prep.kin.positions(eta, prep.Q).ravel()
        from ..rotations import so3_log
        er = so3_log(prep.kin.fk_batch(eta, prep.Q)[:, :3, :3], rows.Rm).ravel()
        if robust:
            sp, sr = mad_sigma(ep), mad_sigma(er)
        else:
            f = max(1.0 - prep.free.sum() / float(with_rows(prep, trial).n_rows), 1e-3)
            sp, sr = float(np.sqrt(np.mean(ep ** 2) / f)), float(np.sqrt(np.mean(er ** 2) / f))
        sp, sr = max(sp, _SIGMA_FLOOR[0]), max(sr, _SIGMA_FLOOR[1])
    rows.sp, rows.sr = np.full((M, 3), sp), np.full((M, 3), sr)
    rows.sigma_note = (f"σ not given: estimated from the residuals of the joint fit, σ_pos {sp:.3g} mm, "
                       f"σ_rot {np.degrees(sr):.3g}° ({'1.4826·MAD' if robust else 'variance components'}); "
                       "give --sigma-pos/--sigma-rot to fix them")
    prep.messages.append(rows.sigma_note)


def fit_statistics(prep, res) -> dict:
    """χ² of the weighted rows at the solution, dof, χ²/dof (σ given) and outlier flags per pose."""
    from ..problem import _kinematics
    from .robust import flag_outliers
    from ..rotations import so3_log

    rows = prep.rows if prep.rows is not None else Rows()
    out: dict = {"orientation": prep.extra.get("orientation", "none"), "sigma_note": rows.sigma_note}
    if not np.all(np.isfinite(res.eta)):
        return out
    hit = prep.extra.get("kin_full")  # the full model's Kinematics: hashing the model costs ~10 µs a time
    kin = hit[1] if hit is not None and hit[0] is prep.model else _kinematics(prep.model)
    prep.extra["kin_full"] = (prep.model, kin)
    plain = rows.Rm is None and rows.sp is None  # unit-weight position rows: e is ep, one evaluation
    if rows.Rm is not None:
        T = kin.fk_batch(res.eta, prep.Q)
        ep = prep.P - T[:, :3, 3]
        er = so3_log(T[:, :3, :3], rows.Rm)
    else:  # positions only: compiled chunks for many poses (fk_batch's map(M) takes ~30 s at 10⁶)
        ep = prep.P - _positions(kin, res.eta, prep.Q)
        er = None
    e = ep.ravel() if plain else weighted_residual(with_rows(prep, replace(rows, robust=None)), res.eta[prep.free])
    dof = int(e.size - prep.free.sum())
    out.update(chi2=float(e @ e), dof=dof,
               chi2_per_dof=float(e @ e) / dof if (rows.sigma_given and dof > 0) else float("nan"))
    given = rows.sigma_given or rows.sp is not None
    lev, factor = _leverage(prep, res, rows, given, e.size, dof)
    flags, info = flag_outliers(ep, er, rows.sp if given else None, rows.sr if given else None,
                                leverage=lev, factor=factor)
    out.update(outliers=flags, n_outliers=int(flags.sum()), outlier_sigma={k: v for k, v in info.items()
                                                                          if k != "ratio"})
    out.update(plausibility(prep, res, kin, ep))
    near = _near_directions(prep, res)
    out["near_directions"] = [d.text for d in near]
    if near:
        from ..identifiability import near_message
        out["fit_warnings"].append(near_message(near))
    out["fit_warnings"] = _residual_warnings(prep, res, ep, flags, info, out) + out["fit_warnings"]
    return out


#: above this many poses the outlier test scales residuals by √(rows/dof) instead of per-pose leverages
LEVERAGE_POSES = DENSE_POSES


def _leverage(prep, res, rows: Rows, given: bool, n_rows: int, dof: int):
    """(H_ii blocks or None, factor) for :func:`.robust.flag_outliers` at the solution.

    The position rows' hat matrix, of the σ- and robust-weighted J the fit
    used; with orientation rows, or many poses, None and √(rows/dof).
    """
    from .robust import pose_leverage

    factor = float(np.sqrt(n_rows / dof)) if dof > 0 else 1.0
    if rows.Rm is not None or prep.M > LEVERAGE_POSES or prep.free_model.n_params == 0 or dof <= 0:
        return None, factor
    try:
        _, J = prep.kin.jacobian_batch(res.eta[prep.free][: prep.free_model.n_params], prep.Q)
    except Exception:  # noqa: BLE001 - a diagnosis, never a reason to lose the fit
        return None, factor
    J = np.asarray(J, float)
    k = PositionObservation.rows_per_pose()  # the position rows of each pose
    if given and rows.sp is not None:
        J = J / np.broadcast_to(rows.sp, (prep.M, k)).reshape(-1, 1)
    w = res.extra.get("robust", {}).get("weights")
    if w is not None:
        J = J * np.repeat(np.sqrt(np.asarray(w, float)), k)[:, None]
    if not np.all(np.isfinite(J)):
        return None, factor
    return pose_leverage(J, prep.M), 1.0


def _near_directions(prep, res) -> list:
    """Nearly unidentifiable directions of the free parameters' position J at the solution (≤ 2000 poses)."""
    from ..identifiability import NEAR_RTOL, NULL_RTOL, nearly_unidentifiable

    if prep.free_model.n_params < 2:
        return []
    idx = prep.extra.get("rank_index")
    Q = prep.Q if idx is None else prep.Q[idx[idx < prep.M]]
    try:
        _, J = prep.kin.jacobian_batch(res.eta[prep.free][: prep.free_model.n_params], Q)
    except Exception:  # noqa: BLE001 - a diagnosis, never a reason to lose the fit
        return []
    d = np.linalg.norm(J, axis=0)
    if not np.all(d > 0):
        return []
    s = np.linalg.svd(J / d, compute_uv=False)
    if s.size == 0 or s[-1] > NEAR_RTOL * s[0]:  # the common case: one SVD of the small J, no naming
        return []
    return nearly_unidentifiable(J, prep.free_model.names, NEAR_RTOL, NULL_RTOL)


#: a pose whose ‖e‖/σ̂ exceeds this many times the outlier threshold is a gross error (χ²₃ ≈ 65: p ≈ 1e-13)
GROSS_FACTOR = 2.0
#: χ²/dof above this with σ given: σ is too small for these residuals
CHI2_DOF_WARN = 2.0


def _residual_warnings(prep, res, ep: np.ndarray, flags: np.ndarray, info: dict, stats: dict) -> list[str]:
    """Gross errors under the linear loss, and χ²/dof > 2 with σ given."""
    from .robust import OUTLIER_THRESHOLD

    out = []
    robust = res.extra.get("robust") or res.options.get("loss", "linear") != "linear"
    ratio = info.get("ratio", np.linalg.norm(ep, axis=1) / max(info.get("sigma_pos_mm", np.nan), 1e-300))
    gross = np.flatnonzero(ratio > GROSS_FACTOR * OUTLIER_THRESHOLD)
    if gross.size and not robust and gross.size < prep.M / 2:
        labels = prep.extra.get("pose_labels")
        names = [str(labels[i]) if labels is not None and len(labels) == prep.M else str(i + 1) for i in gross]
        shown = ", ".join(names[:10]) + (f" and {len(names) - 10} more" if len(names) > 10 else "")
        out.append(f"pose(s) {shown}: studentized residual up to {float(ratio[gross].max()):.3g} σ̂ (σ̂ = "
                   f"{info['sigma_pos_mm']:.3g} mm), far beyond the rest (> {GROSS_FACTOR * OUTLIER_THRESHOLD:.3g} σ̂): "
                   "a gross error (a wrong joint value, a mis-seated target) pulls the whole least-squares fit; "
                   "refit with --loss huber --reject-outliers (API: loss='huber', reject_outliers=True)")
    c = stats.get("chi2_per_dof", float("nan"))
    if np.isfinite(c) and c > CHI2_DOF_WARN:
        out.append(f"χ²/dof = {c:.3g} > {CHI2_DOF_WARN:g} with σ given: the residuals are larger than σ says "
                   "(σ too small, or an effect the model lacks); outlier flags and standard errors that use σ "
                   "are then too many and too small")
    return out


#: a calibrated robot leaves an RMS position error below this fraction of the workspace scale (0.05 % for
#: the thesis PUMA, 0.01 % for the GMF): more means the data cannot be this robot's
FIT_RMS_FRACTION = 0.01
#: a calibration corrects link geometry by millimetres: a translation (after the first joint) changed by more
#: than this fraction of the workspace scale is a different robot, not a correction (PUMA: 3.7 mm of 640)
LINK_CHANGE_FRACTION = 0.1


def plausibility(prep, res, kin, ep: np.ndarray) -> dict:
    """The fit's scale checks: can the data belong to this model?

    The workspace scale S is the larger of the data's RMS distance from the
    origin and the nominal model's at the same joint values (all-zero or
    collapsed positions cannot make it small). Returns ``cal_rms_mm``,
    ``nominal_rms_mm``, ``scale_mm``, ``max_link_change`` (name, mm) and
    ``fit_warnings`` (sentences) when the calibrated RMS error exceeds
    :data:`FIT_RMS_FRACTION`·S or a translation after the first joint
    moved by more than :data:`LINK_CHANGE_FRACTION`·S.
    """
    from ..problem import length_scale

    model = prep.model
    idx = prep.extra.get("rank_index")
    idx = np.arange(prep.M) if idx is None else idx[idx < prep.M]
    with np.errstate(all="ignore"):
        nom = _positions(kin, prep.eta0_full, np.ascontiguousarray(prep.Q[idx]))
    P = prep.P[idx]
    S = max(length_scale(P), length_scale(nom))
    nominal_rms = float(np.sqrt(np.mean(np.sum((P - nom) ** 2, axis=1))))
    rms = float(np.sqrt(np.mean(np.sum(ep ** 2, axis=1))))
    first_joint = next((i for i, e in enumerate(model.elements) if e.is_active), len(model.elements))
    link = {id(e) for e in model.elements[first_joint + 1:] if e.kind == "T"}
    change = np.abs(res.eta - res.eta0)
    cand = [(change[k], e.name) for k, e in enumerate(model.parameters) if id(e) in link]
    worst = max(cand) if cand else (0.0, "")
    out = {"cal_rms_mm": rms, "nominal_rms_mm": nominal_rms, "scale_mm": S,
           "max_link_change": (worst[1], float(worst[0])), "fit_warnings": []}
    why = ("the data may not belong to this model (another robot's data, joint values that do not match the "
           "positions, shifted rows, wrong units or a collapsed measurement), or the fit found a false minimum "
           "from a poor start")
    if not rms <= FIT_RMS_FRACTION * S:
        out["fit_warnings"].append(
            f"calibration RMS error {rms:.3g} mm is {100 * rms / S:.2g} % of the workspace scale {S:.3g} mm "
            f"(nominal model: {nominal_rms:.3g} mm); a calibrated robot leaves < {100 * FIT_RMS_FRACTION:g} %: {why}")
    if worst[0] > LINK_CHANGE_FRACTION * S:
        out["fit_warnings"].append(
            f"the fit moved {worst[1]} by {worst[0]:.3g} mm, {100 * worst[0] / S:.2g} % of the workspace scale "
            f"{S:.3g} mm; a calibration corrects link geometry by far less (< {100 * LINK_CHANGE_FRACTION:g} %): "
            f"{why}")
    return out


def _positions(kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Tool positions (M, 3), mm: :meth:`Kinematics.positions`, for a few poses through a
    ``Function.buffer()`` call (the DM conversions of ``Function.__call__`` cost ~50 µs, most of a
    small solve's fit statistics)."""
    M = Q.shape[0]
    if not 0 < M <= 256 or not Q.flags.c_contiguous:
        return kin.positions(eta, Q)
    from ..compile import NativeFunction

    key = ("position_buffer", M)
    f = kin._maps.get(key)
    if f is None:  # eta is one input for all poses (not repeated M times)
        f = NativeFunction(kin.position.map(f"position_b{M}", "serial", M, [1], []))
        kin._maps[key] = f
    return f.raw(Q, np.asarray(eta, float))[0].reshape(M, 3).copy()  # a C-ordered (M, n) Q is n × M column-major


def uncertainty_rows(prep, res) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Weighted rows (e, ∂e/∂η), free mask over the model and free names at ``res``, for standard errors.

    Uses the final robust weights, and in separate mode adds the orientation
    rows and the tool rotations (σ as given, else each block's RMS residual),
    so every identified parameter, the tool rotations included, gets one.
    """
    from ..problem import _kinematics

    rows = prep.rows if prep.rows is not None else Rows()
    w = res.extra.get("robust", {}).get("weights")
    rows_u = replace(rows, robust=None if w is None else np.sqrt(w))
    orient = prep.extra.get("orientation_params", [])
    p = with_rows(prep, rows_u)
    if orient and rows.Rm is not None:
        model = prep.model
        free = prep.free | np.isin(model.names, orient)
        fm = model.with_known([n for n, f in zip(model.names, free) if not f])
        kin = _kinematics(fm)
        sp, sr = rows.sp, rows.sr
        if sp is None or sr is None:
            T = kin.fk_batch(res.eta[free], prep.Q)
            from ..rotations import so3_log
            ep = prep.P - T[:, :3, 3]
            er = so3_log(T[:, :3, :3], rows.Rm)
            sp = np.full((prep.M, 3), max(float(np.sqrt(np.mean(ep ** 2))), _SIGMA_FLOOR[0])) if sp is None else sp
            sr = np.full((prep.M, 3), max(float(np.sqrt(np.mean(er ** 2))), _SIGMA_FLOOR[1])) if sr is None else sr
        p = replace(prep, free=free, free_model=fm, kin=kin, rows=replace(rows_u, mode="joint", sp=sp, sr=sr))
    e, J = residual_jacobian(p, res.eta[p.free])
    return e, J, p.free, list(p.free_model.names)

"""What every solver shares: the prepared problem, tolerances, rank checks,
divergence tests and result assembly (the analysis of a result — rank,
conditioning, uncertainty — lives in :mod:`casadical.analysis`; aliases here)."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..analysis import FitAnalysis
from ..conditioning import calibration_matrices, condition_numbers, conditioning_at  # noqa: F401 - aliases
from ..data import Measurements
from ..identifiability import NEAR_RTOL, NULL_RTOL, structural_rank
from ..kinematics import Kinematics
from ..model import RobotModel
from ..result import CalibrationResult, Status
from ..uncertainty import result_uncertainty  # noqa: F401 - moved to the analysis layer; alias
from .rows import Rows, build_rows, decide_orientation, rows_active, weighted_residual

__all__ = ["Options", "Prepared", "prepare", "random_configurations", "model_unidentifiable",
           "length_scale", "rank_at", "underdetermined_result", "check_options", "residual_floor",
           "step_scales", "optimality", "optimality_gram", "stop_test", "verify_optimality", "min_norm_lstsq", "finish", "result_uncertainty",
           "is_diverged", "nielsen_update",
           "RANK_RTOL", "separable_pieces", "project_out", "NEAR_RTOL", "CHI2_TOL", "CHI2_ITERS",
           "min_relative_sv", "StatisticalStop"]

#: relative singular-value tolerance (of the column-normalised J) for rank decisions: the same as
#: ``casadical identifiability`` (one definition, :func:`casadical.identifiability.numerical_rank`)
RANK_RTOL = NULL_RTOL
#: above this many poses, conditioning and standard errors at the solution come from the Gram matrices
#: (``gram_conditioning``, ``uncertainty_at``); imported from here by the analysis layer
DENSE_POSES = 20_000
#: at most this many poses (a fixed random subset) are used for rank decisions
RANK_POSES = 2000
#: statistical convergence: accepted steps that lower χ² (cost in units of σ̂²/2, σ̂² = 2·cost/dof) by less
#: than this, CHI2_ITERS times in a row, no longer change the fit (10³ more iterations to gain one unit)
CHI2_TOL = 1e-3
CHI2_ITERS = 3
#: ... while the decrease the Gauss–Newton model still predicts is below this many χ² units (0.1 standard error)
CHI2_REMAINING = 1e-2


def min_relative_sv(JtJ: np.ndarray) -> float:
    """Smallest singular value of the column-normalised J relative to its largest, from JᵀJ."""
    d = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
    ev = np.linalg.eigvalsh(JtJ / np.outer(d, d))
    return float(np.sqrt(max(ev[0], 0.0) / ev[-1])) if ev.size and ev[-1] > 0 else 0.0


class StatisticalStop:
    """Stops an LM iteration that only crawls along nearly unidentifiable directions.

    After each accepted step with cost decrease ``dc``: when χ² fell by less
    than :data:`CHI2_TOL` for :data:`CHI2_ITERS` steps in a row and the
    column-normalised J has a relative singular value below
    :data:`NEAR_RTOL` (or ``always`` and the first-order optimality ``opt``
    is within ``otol``, as for the other step and cost tests), and the
    decrease the Gauss–Newton model still predicts, opt²·dof χ² units, is
    below :data:`CHI2_REMAINING`, the fit no longer changes
    and the remaining motion is along directions the data does not determine.
    """

    def __init__(self, dof: int, always: bool = False, otol: float = 1e-4):
        self.dof, self.always, self.otol, self.count = max(int(dof), 1), always, otol, 0

    def __call__(self, dc: float, cost: float, JtJ_fn, opt: float) -> tuple[str, str] | None:
        dchi2 = dc * self.dof / max(cost, 1e-300)
        self.count = self.count + 1 if 0 <= dchi2 <= CHI2_TOL else 0
        # and the Gauss–Newton model's remaining decrease (opt²·cost, in χ² units opt²·dof) is insignificant:
        # never at a point that is not nearly stationary
        if self.count < CHI2_ITERS or not opt * opt * self.dof <= CHI2_REMAINING:
            return None
        rel = min_relative_sv(JtJ_fn())
        # without a nearly unidentifiable direction the Gauss–Newton prediction is reliable: opt ≤ otol as well
        if not (rel < NEAR_RTOL or (self.always and opt <= self.otol)):
            return None
        why = (f"nearly unidentifiable direction(s): relative singular value {rel:.1e} < {NEAR_RTOL:g}"
               if rel < NEAR_RTOL else "after the damped fallback")
        return Status.CONVERGED_COST, (f"the fit no longer changes: χ² fell by less than {CHI2_TOL:g} per "
                                       f"iteration for {CHI2_ITERS} iterations and the predicted further "
                                       f"decrease is {opt * opt * self.dof:.1e} < {CHI2_REMAINING:g} ({why})")


@dataclass
class Options:
    """Stopping and safety settings common to all solvers.

    Every stopping threshold sits at least 100× above the rounding level of
    its quantity, and none mixes units, so that a run stops at the same
    iteration on every machine and a huge start value cannot fake convergence.
    A run is reported as converged only when first-order optimality holds
    (``gtol``), or the residual is at rounding level (exact data).

    Attributes
    ----------
    max_iter : int
        Iteration limit.
    xtol : float
        Step test ‖Δx ⊘ s‖ ≤ xtol with s = 1 rad for rotations and the data's
        length scale L (RMS distance of the measured points from the origin)
        for translations: unit-consistent and independent of ‖x‖.
    ftol : float
        Relative cost decrease of an accepted step ≤ ftol.
    gtol : float
        First-order optimality ‖P_J e‖ / ‖e‖ ≤ gtol stops as converged: the
        cosine between the residual and the Jacobian's range (independent of
        any column scaling; the remaining Gauss–Newton step is about
        gtol·√dof standard errors, and would lower the cost by a fraction gtol²).
    otol : float
        A step or cost test counts as convergence only if the optimality is
        ≤ otol too (or the residual is at rounding level); a tiny step
        without it is reported as a stall, never as success.
    blowup : float
        Declare divergence when cost > blowup·max(cost₀, 1).
    fix_unidentifiable : bool
        Fix parameters unidentifiable for the model itself (rank at random
        joint configurations) at nominal (with a warning); if False they stay
        free and the minimum-norm step is used.
    """

    max_iter: int = 100
    xtol: float = 1e-9
    ftol: float = 1e-12
    gtol: float = 1e-8
    otol: float = 1e-4
    blowup: float = 1e8
    fix_unidentifiable: bool = True

    def __post_init__(self) -> None:
        check_options(self)


def check_options(o: "Options") -> None:
    """Refuse option values that cannot mean anything (NaN, negative, a zero iteration limit...)."""
    import math

    if isinstance(o.max_iter, bool) or not isinstance(o.max_iter, (int, np.integer)) or o.max_iter < 1:
        raise ValueError(f"max_iter must be a whole number ≥ 1, got {o.max_iter!r}")
    for name in ("xtol", "ftol", "gtol", "otol"):
        v = getattr(o, name)
        if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or not 0 <= v < 1:
            raise ValueError(f"{name} must be a finite number in [0, 1), got {v!r}")
    if not isinstance(o.blowup, (int, float, np.floating)) or not o.blowup > 0 or not math.isfinite(o.blowup):
        raise ValueError(f"blowup must be a finite number > 0, got {o.blowup!r}")


@dataclass
class Prepared:
    """A problem ready for a solver: the reduced (free-parameter) model and its data.

    ``free_model`` has every fixed parameter turned into a known constant, so
    solvers see only free parameters; :meth:`full_eta` maps back.
    """

    model: RobotModel
    free_model: RobotModel
    kin: Kinematics
    Q: np.ndarray           # (M, n) internal units
    P: np.ndarray           # (M, 3) mm
    y: np.ndarray           # stacked measured positions (3M,)
    free: np.ndarray        # bool mask over the model's parameters
    fixed: list[str]
    messages: list[str]
    eta0_full: np.ndarray
    Tm: np.ndarray | None = None  # (M, 4, 4) measured poses if orientation data is used
    singular_start: bool = False
    setup_s: float = 0.0
    extra: dict = field(default_factory=dict)
    rows: "Rows | None" = None  # weights and orientation rows (solvers/rows.py); None = plain positions

    @property
    def M(self) -> int:
        return self.Q.shape[0]

    @property
    def eta0(self) -> np.ndarray:
        return self.eta0_full[self.free]

    def full_eta(self, eta_free: np.ndarray) -> np.ndarray:
        out = self.eta0_full.copy()
        out[self.free] = eta_free
        return out

    def residual(self, eta_free: np.ndarray) -> np.ndarray:
        """Stacked position residuals y − p(eta) (3M,), mm."""
        return self.y - self.kin.positions(eta_free, self.Q).ravel()

    def cost(self, eta_free: np.ndarray) -> float:
        """½‖e‖² of the (weighted, stacked) residual: mm² for plain position rows."""
        e = weighted_residual(self, eta_free) if rows_active(self) else self.residual(eta_free)
        return 0.5 * float(e @ e)

    def jacobian(self, eta_free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(residual y − p, ∂p/∂eta) at eta_free."""
        p, J = self.kin.jacobian_batch(eta_free, self.Q)
        return self.y - p, J


_KIN_CACHE: dict[int, tuple[RobotModel, Kinematics]] = {}


def _kinematics(model: RobotModel) -> Kinematics:
    """Kinematics for a model, cached by its structure and known values.

    Identified values are inputs of the Functions, so models that differ only
    in them (different start guesses) share one Kinematics.
    """
    key = hash((model.flags, tuple((e.kind, e.mode, e.status, e.axis, 0.0 if e.is_identified else e.value)
                                   for e in model.elements)))
    hit = _KIN_CACHE.get(key)
    if hit is None:
        if len(_KIN_CACHE) > 64:
            _KIN_CACHE.clear()
        hit = (model, Kinematics(model))
        _KIN_CACHE[key] = hit
    return hit[1]


def orientation_only(model: RobotModel) -> list[str]:
    """Identified rotations after the chain's last translation: positions do not
    depend on them, only orientation data can identify them (sec. 2.3.2, 4.3)."""
    last_t = max((i for i, e in enumerate(model.elements) if e.kind == "T"), default=-1)
    return [e.name for i, e in enumerate(model.elements)
            if i > last_t and e.kind == "R" and e.is_identified and not e.is_active]


def random_configurations(model: RobotModel, Q: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` random joint configurations within the joints' ranges (internal units).

    Revolute joints: uniform in their limits when the model has them
    (``model.joint_limits``, e.g. from a URDF), else in [−π, π]. Prismatic
    joints: their limits, else the span of the given ``Q`` widened by 100 mm.
    """
    rng = np.random.default_rng(seed)
    limits = getattr(model, "joint_limits", None)
    limits = [None] * model.n_joints if limits is None else limits
    out = np.empty((n, model.n_joints))
    for j, e in enumerate(model.joints):
        lim = limits[j] if j < len(limits) else None
        if lim is not None and np.all(np.isfinite(lim)) and lim[1] > lim[0]:
            lo, hi = float(lim[0]), float(lim[1])
        elif e.kind == "R":
            lo, hi = -np.pi, np.pi
        else:
            lo, hi = (float(Q[:, j].min()) - 100.0, float(Q[:, j].max()) + 100.0) if len(Q) else (-100.0, 100.0)
        out[:, j] = rng.uniform(lo, hi, n)
    return out


def _plausible(model: RobotModel, eta: np.ndarray, L: float) -> np.ndarray:
    """``eta`` with rotations wrapped to (−π, π] and translations clipped to ±10 L: a start value of 10¹⁵
    (a typo, or a unit mix-up) must not make the model look unidentifiable."""
    out = np.array(eta, float)
    r, t = model.rot_index, model.trans_index
    out[r] = np.angle(np.exp(1j * out[r]))
    out[t] = np.clip(out[t], -10 * L, 10 * L)
    return out


def model_unidentifiable(model: RobotModel, Q: np.ndarray, known: set[str], seed: int = 0,
                         P: np.ndarray | None = None) -> list[str]:
    """Parameters unidentifiable for the *model itself*: rank at random in-range configurations.

    J is evaluated at random joint configurations (at least 2N/3 + 20 of
    them) and random parameters near the model's values (made plausible:
    angles wrapped, translations within ±10 times the data's length scale
    ``P``); parameters along
    its null directions (one distinct parameter per direction, see
    :func:`casadical.identifiability.dependent_parameters`) are returned.
    The user's poses play no part: a deficiency of theirs is reported as
    underdetermined data, never fixed silently.
    """
    from ..identifiability import dependent_parameters, random_near_nominal

    L = length_scale(None if P is None else P)
    out: list[str] = []
    for _ in range(3):  # fixing can (rarely) expose a further direction
        known_now = known | set(out)
        sub = model.with_known([n for n in model.names if n in known_now]) if known_now else model
        if sub.n_params == 0:
            break
        Qr = random_configurations(model, Q, max(2 * sub.n_params // 3 + 20, 30), seed)
        eta = random_near_nominal(sub, _plausible(sub, sub.eta_nominal, L), seed)
        _, J = _kinematics(sub).jacobian_batch(eta, Qr)
        dep = dependent_parameters(J, sub.names, RANK_RTOL)
        if not dep:
            break
        out += dep
    return out


def _orientation_split(model: RobotModel, meas: Measurements, fixed: list[str], use_orientation: bool):
    """Tool rotations: identified from orientation data (``use_orientation``), or fixed (sec. 2.3.2)."""
    orient = [n for n in orientation_only(model) if n not in fixed]
    msgs = []
    if orient and not use_orientation:
        why = ("the model's first line says no orientation data" if not model.has_orientation
               else "the data has no r11..r33 columns" if meas.R is None else "orientation data not used")
        msgs.append(f"tool rotations {orient} cannot be identified from positions ({why}); "
                    "kept at nominal (sec. 2.3.2)")
        fixed = fixed + orient
        orient = []
    return fixed, orient, use_orientation, msgs


def prepare(model: RobotModel, meas: Measurements, opts: Options, use_orientation: bool | None = None,
            fixed: list[str] | None = None, orientation: str | None = None,
            sigma_pos: float | None = None, sigma_rot: float | None = None) -> Prepared:
    """Check data against the model, decide which parameters are free, build the Functions.

    The position solvers see ``free_model``: every parameter not free for the
    position solve is a known constant there. Tool rotations (orientation-only
    parameters) are never part of it; with orientation data they are listed
    in ``extra['orientation_params']`` and identified in a separate small
    standard step (sec. 4.3), without it they stay at nominal (sec. 2.3.2).
    Parameters unidentifiable for the model itself (rank at random in-range
    joint configurations, :func:`model_unidentifiable`) are fixed at nominal
    with a warning unless ``opts.fix_unidentifiable`` is False. If the
    user's poses then leave the free parameters rank-deficient, or give no
    degrees of freedom, ``extra['underdetermined']`` says so and every
    solver returns ``success=False`` with status ``underdetermined: …``.

    ``orientation`` ('joint' | 'separate' | 'none'; default joint when the
    model's first line marks orientation as measured and the data has
    r11..r33, else none; ``use_orientation=False`` means none) and the
    standard deviations ``sigma_pos`` (mm) / ``sigma_rot`` (deg) — or the
    data's sigma columns — define ``prep.rows`` (:mod:`.rows`). In joint
    mode the tool rotations are free parameters of every solver.
    """
    t0 = time.perf_counter()
    check_measurements(meas, model)
    msgs: list[str] = []
    fixed = list(dict.fromkeys(model.resolve_names(fixed or [])))  # old (v1) names are aliases
    fixed_user = list(fixed)
    unknown = set(fixed) - set(model.names)
    if unknown:
        raise ValueError(f"cannot fix {sorted(unknown)}: not parameters of {model.source}")
    mode = decide_orientation(model, meas, "none" if use_orientation is False else orientation)
    fixed, orient, use_orientation, m = _orientation_split(model, meas, fixed, mode != "none")
    msgs += m
    Q = meas.q_internal(model)
    not_pos = set(fixed) | set(orient)
    dep = model_unidentifiable(model, Q, not_pos, P=meas.p)
    if dep:
        if opts.fix_unidentifiable:
            fixed += dep
            not_pos |= set(dep)
            msg = (f"unidentifiable for this model at any poses: {dep}; fixed at nominal "
                   f"(rank at random joint configurations, tolerance {RANK_RTOL:g} of the column-normalised J)")
            warnings.warn(msg, stacklevel=3)
        else:
            msg = f"unidentifiable parameters {dep} left free (minimum-norm steps)"
        msgs.append(msg)
    free = np.array([n not in not_pos for n in model.names])
    free_model = model.with_known([n for n in model.names if n in not_pos]) if not_pos else model
    kin = _kinematics(free_model)
    # rank decisions need only a few hundred poses: use a fixed subsample for large M
    idx = (np.arange(len(Q)) if len(Q) <= RANK_POSES
           else np.sort(np.random.default_rng(0).choice(len(Q), RANK_POSES, replace=False)))
    extra = {"orientation_params": orient, "rank_index": idx, "length_scale": length_scale(meas.p),
             "pose_labels": meas.pose}
    singular_start = False
    if free_model.n_params:
        eta_r = _plausible(free_model, free_model.eta_nominal, extra["length_scale"])
        sr = structural_rank(kin, free_model, Q[idx], eta=eta_r, rtol=RANK_RTOL)
        singular_start = bool(sr.singular_at_eta)
        under = underdetermined_message(free_model, meas, sr)
        if under:
            extra["underdetermined"] = under
        elif singular_start:
            msgs.append(f"singular start: J is rank-deficient at the start point ({sr.rank - sr.rank_at_eta} "
                        f"null direction(s): {'; '.join(d.text for d in sr.directions_at_eta)}) but has full "
                        "rank at random points near it, so the deficiency is the start's, not the model's (e.g. "
                        "the nominal tool point on the last joint axis); the first step is minimum-norm/damped")
    else:
        extra["underdetermined"] = ("no free parameters", f"{model.source}: no parameter is left to identify "
                                    f"(fixed: {fixed}); mark parameters 'i' in the model file")
    Tm = meas.T if use_orientation else None
    rows = build_rows(meas, mode, sigma_pos, sigma_rot)
    extra.update({"orientation": mode, "fixed_user": fixed_user})
    if mode == "joint" and orient:  # tool rotations join every solver's parameters (orientation rows see them)
        free = free | np.isin(model.names, orient)
        free_model = model.with_known([n for n, f in zip(model.names, free) if not f])
        kin = _kinematics(free_model)
        extra.update({"orientation_params": [], "joint_orientation_params": orient})
    if rows.sigma_note:
        msgs.append(rows.sigma_note)
    # P and y are views of the measured positions (one copy of the data; no solver writes to them)
    P = np.ascontiguousarray(meas.p, dtype=float)
    return Prepared(model, free_model, kin, Q, P, P.reshape(-1), free, fixed, msgs,
                    model.eta_nominal, Tm, singular_start, time.perf_counter() - t0, extra=extra, rows=rows)


def check_measurements(meas: Measurements, model: RobotModel) -> None:
    """Calibration data must match the model and hold finite positions."""
    if not isinstance(model, RobotModel):
        raise TypeError(f"model must be a RobotModel (casadical.load_model(path)), got {type(model).__name__}")
    if not isinstance(meas, Measurements):
        hint = (" (a DataFrame: write it to CSV and use casadical.load_measurements, or build "
                "Measurements(q_deg, p_mm))") if type(meas).__name__ == "DataFrame" else ""
        raise TypeError(f"meas must be casadical.Measurements, got {type(meas).__name__}{hint}")
    meas.check_model(model)
    if meas.p is None:
        raise ValueError(f"{meas.source}: calibration data needs measured positions x, y, z")
    if model.n_params == 0:
        raise ValueError(f"{model.source}: the model has no identified parameters (no 'i' T matrices); "
                         "mark the parameters to calibrate with 'i', e.g. 't,c,i,x'")
    if meas.M == 0:
        raise ValueError(f"{meas.source}: no poses")


def length_scale(P: np.ndarray | None) -> float:
    """Characteristic length (mm) of the data: RMS distance of the measured points from the origin, ≥ 1 mm."""
    if P is None or len(P) == 0:
        return 1.0
    return max(1.0, float(np.sqrt(np.mean(np.sum(np.asarray(P, float) ** 2, axis=1)))))


def underdetermined_message(fm: RobotModel, meas: Measurements, sr) -> tuple[str, str] | None:
    """(status detail, message) when the poses cannot determine the free parameters, else None."""
    from ..identifiability import dependent_parameters

    n_free, M = fm.n_params, meas.M
    rows = 3 * M
    rank = sr.rank  # best rank at the start and random points near it: a property of the poses
    if rank >= n_free and rows > n_free:
        return None
    more_rank = -(-(n_free - rank) // 3) if rank < n_free else 0
    more_dof = (n_free - rows) // 3 + 1 if rows <= n_free else 0
    more = max(more_rank, more_dof, 1)
    if rows <= n_free:
        detail = f"{M} pose{'' if M == 1 else 's'} give{'s' if M == 1 else ''} {rows} equations for {n_free} free parameters (dof {rows - n_free})"
    else:
        detail = f"the {M} poses give rank {rank} for {n_free} free parameters"
    fix = ""
    if rank < n_free:
        dirs = sr.directions_structural or sr.directions_at_eta
        names = [d.terms[0][0] for d in dirs][: n_free - rank]
        try:
            _, J = _kinematics(fm).jacobian_batch(fm.eta_nominal, meas.q_internal(fm)[:RANK_POSES])
            names = dependent_parameters(J, fm.names, RANK_RTOL) or names
        except Exception:  # pragma: no cover - the names above are the fallback
            pass
        shown = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
        fix = f", or fix {len(names)} parameter(s) ({shown})"
    msg = (f"{meas.source}: underdetermined: {detail}. Measure at least {more} more pose(s) at distinct joint "
           f"configurations spread over the joint ranges{fix}. Nothing was solved.")
    return detail, msg


def min_norm_lstsq(A: np.ndarray, b: np.ndarray, rtol: float = 1e-12) -> tuple[np.ndarray, int]:
    """Minimum-norm least-squares solution by SVD, singular values below rtol·σmax cut.

    Returns (x, rank).
    """
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if s.size == 0:
        return np.zeros(A.shape[1]), 0
    keep = s > rtol * s[0]
    x = Vt[keep].T @ ((U[:, keep].T @ b) / s[keep])
    return x, int(keep.sum())


def nielsen_update(lam: float, nu: float, gain: float, accepted: bool) -> tuple[float, float]:
    """Levenberg–Marquardt damping update of Nielsen (1999): (λ, ν) after a trial step.

    Accepted (gain ratio > 0): λ ← λ·max(1/3, 1 − (2·min(gain, 1) − 1)³), ν ← 2;
    rejected: λ ← λ·ν, ν ← 2ν.
    """
    if accepted:
        return lam * max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3), 2.0
    return lam * nu, 2.0 * nu


#: a residual norm below this many ulps of the data's length scale (per √row) is rounding noise
RESIDUAL_FLOOR_ULPS = 1e4
#: ... and so is one below this fraction of it: measurement files carry ~10 significant digits
#: (casadical writes %.10g), so exact data read back from a file is exact only to ~1e-10 of its scale
RESIDUAL_FLOOR_REL = 1e-9


def residual_floor(prep: Prepared, eps: float | None = None, ulps: float = RESIDUAL_FLOOR_ULPS) -> float:
    """‖e‖ (mm) at which a residual is rounding noise of precision ``eps``: exact data, nothing left to fit."""
    L = prep.extra.get("length_scale") or length_scale(prep.P)
    eps = np.finfo(float).eps if eps is None else eps
    scale, n = L, prep.y.size
    rows = prep.rows
    if rows is not None and rows_active(prep):  # weighted rows: residuals in units of σ
        w = rows.pos_w()
        scale = L * (float(np.max(w)) if w is not None and w.size else 1.0)
        if rows.joint and rows.sr is not None:
            scale = max(scale, float(np.max(rows.rot_w())))
            n *= 2
    return max(ulps * eps, RESIDUAL_FLOOR_REL) * scale * np.sqrt(max(n, 1))


def step_scales(model: RobotModel, prep: Prepared, which: str = "all") -> np.ndarray:
    """Scale of each parameter for the step test: 1 rad for rotations, L mm for translations."""
    L = prep.extra.get("length_scale") or length_scale(prep.P)
    if which == "rot":
        return np.ones(model.n_rot)
    is_rot = np.zeros(model.n_params, bool)
    is_rot[model.rot_index] = True
    return np.where(is_rot, 1.0, L)


def optimality(J: np.ndarray, e: np.ndarray, Je_step: np.ndarray | None = None) -> float:
    """First-order optimality ‖P_J e‖ / ‖e‖ (0 at a least-squares stationary point, ≤ 1).

    ``Je_step`` = J·Δx of a Gauss–Newton step already computed (then
    ‖J Δx‖ = ‖P_J e‖ and nothing is factorised).
    """
    en = float(np.linalg.norm(e))
    if not en > 0:
        return 0.0
    if Je_step is None:
        x, _ = min_norm_lstsq(J, e)
        Je_step = J @ x
    return min(1.0, float(np.linalg.norm(Je_step)) / en)


def optimality_gram(JtJ: np.ndarray, Jte: np.ndarray, dx: np.ndarray, ee: float) -> float:
    """:func:`optimality` from normal equations: ‖P_J e‖² = (Jᵀe)ᵀ Δx for the Gauss–Newton Δx."""
    if not ee > 0:
        return 0.0
    return min(1.0, math.sqrt(max(float(Jte @ dx), 0.0) / ee))  # floats: small solves call this every iteration


def stop_test(prep: Prepared, opts: Options, it: int, step_scaled: float, dc: float, cost: float,
              opt: float | None, gtol: float | None = None, ftol: float | None = None,
              xtol: float | None = None, otol: float | None = None,
              floor: float | None = None, opt_new=None) -> tuple[str, str] | None:
    """The shared stopping decision after an accepted step; None to go on.

    ``step_scaled`` = ‖Δx ⊘ s‖ (:func:`step_scales`), ``dc`` the cost decrease
    of the step, ``cost`` the new cost, ``opt`` the first-order optimality
    measured at the start of the step (:func:`optimality`). Converged: the
    optimality test (``gtol``) holds; or a step/cost test holds with the
    residual at rounding level; or neither the step nor the cost move any
    more while the optimality is within ``otol`` (working precision); or
    the last relative cost decrease and the predicted remaining one (opt²)
    are both below ``ftol``. A tiny step without optimality within
    ``otol`` is a stall (not success).
    ``opt_new``, a callable giving the optimality at the new point, is
    called only when a step/cost test holds and ``opt`` (which lags one
    step behind) does not settle it.
    """
    gtol = opts.gtol if gtol is None else gtol
    ftol = opts.ftol if ftol is None else ftol
    xtol = opts.xtol if xtol is None else xtol
    otol = max(opts.otol if otol is None else otol, gtol)
    at_floor = math.sqrt(max(2.0 * cost, 0.0)) <= (residual_floor(prep) if floor is None else floor)
    small_step = step_scaled <= xtol
    small_cost = abs(dc) <= ftol * max(cost, 1e-300) if small_step else 0 <= dc <= ftol * max(cost, 1e-300)
    if opt is not None and opt <= gtol:
        return Status.CONVERGED_GRAD, (f"first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} ≤ {gtol:g} "
                                       f"after {it} iterations")
    if (small_step or small_cost) and at_floor:
        what = Status.CONVERGED_STEP if small_step else Status.CONVERGED_COST
        return what, (f"{'scaled step' if small_step else 'relative cost change'} below tolerance with the "
                      f"residual at rounding level ({np.sqrt(2 * cost):.2e}) after {it} iterations")
    if not small_step:
        if small_cost:  # the last decrease and the predicted remaining one (opt²) are both below ftol
            opt = opt_new() if opt_new is not None else opt
            if opt is not None and opt * opt <= ftol:
                return Status.CONVERGED_COST, (f"relative cost change {abs(dc) / max(cost, 1e-300):.1e} and "
                                               f"predicted further decrease {opt * opt:.1e} below {ftol:g} "
                                               f"after {it} iterations")
        return None
    if opt_new is not None:  # the optimality at the new point (``opt`` lags one step behind)
        opt = opt_new()
        if opt <= gtol:
            return Status.CONVERGED_GRAD, (f"first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} ≤ {gtol:g} "
                                           f"after {it} iterations")
    if opt is not None and opt <= otol:
        if small_cost:  # neither the parameters nor the cost move any more: working precision reached
            return Status.CONVERGED_STEP, (f"no further progress (scaled step {step_scaled:.2e}, relative cost "
                                           f"change {abs(dc) / max(cost, 1e-300):.1e}) at optimality {opt:.2e}, "
                                           f"after {it} iterations")
        return None
    return Status.STALLED, (f"step ‖Δx‖ = {step_scaled:.2e} (scaled) below tolerance after {it} iterations "
                            f"but first-order optimality {opt if opt is not None else float('nan'):.2e} "
                            f"> {otol:g}: not a minimum (a better start, --method varpro, or fewer "
                            "parameters may help)")


def verify_optimality(prep: Prepared, eta_free: np.ndarray, status: str, message: str,
                      opts: Options) -> tuple[str, str, float]:
    """For external solvers (scipy, Ipopt): a claimed convergence must pass the optimality test."""
    if not status.startswith("converged") or not np.all(np.isfinite(eta_free)):
        return status, message, float("nan")
    if rows_active(prep):
        from .rows import residual_jacobian
        e, J = residual_jacobian(prep, eta_free)
    else:
        e, J = prep.jacobian(eta_free)
    opt = optimality(J, e)
    if opt <= max(opts.otol, opts.gtol) or np.linalg.norm(e) <= residual_floor(prep):
        return status, message, opt
    return Status.STALLED, (f"{message}; but first-order optimality ‖P_J e‖/‖e‖ = {opt:.2e} > {opts.otol:g}: "
                            "stopped short of a minimum"), opt


def is_diverged(cost: float, cost0: float, x: np.ndarray, opts: Options) -> str | None:
    """A reason string if the iteration has diverged, else None."""
    if not math.isfinite(cost) or not np.isfinite(x).all():  # math/ndarray methods: cheap on small solves
        return Status.NONFINITE
    if cost > opts.blowup * max(cost0, 1.0):
        return Status.DIVERGED
    return None


def separable_pieces(kin: Kinematics, model: RobotModel, r: np.ndarray, Q: np.ndarray, y: np.ndarray):
    """t(r) by least squares and the pieces of eq. 4.3–4.9.

    Returns dict with R_B, c_B, t, rho (= y − R_B t − c_B), QR factors of R_B.
    """
    import scipy.linalg as sla  # imported when used: ~0.2 s per CLI start otherwise
    RB, cB = kin.rc_batch(r, Q)
    rhs = y - cB
    Qf, Rf = np.linalg.qr(RB)
    t = sla.solve_triangular(Rf, Qf.T @ rhs)
    rho = rhs - RB @ t
    return {"RB": RB, "cB": cB, "t": t, "rho": rho, "Q": Qf, "R": Rf}


def project_out(Dm: np.ndarray, Qf: np.ndarray) -> np.ndarray:
    """J_p = (I − R_B R_B⁺) D (eq. 4.8 with ∂t/∂r from eq. 4.9), given D = ∂(R_B t + c_B)/∂r
    and the orthonormal factor Qf of R_B's QR (reused from the solve for t)."""
    return Dm - Qf @ (Qf.T @ Dm)


def layout(prep: Prepared) -> dict:
    """Per-problem constants of every solve, computed once per ``prep``: the free model's ``rot``
    and ``trans`` index arrays and ``n_params``, the model's ``names`` and ``units``
    (the model's properties rebuild their lists on each access, ~5 µs a time)."""
    hit = prep.extra.get("layout")
    if hit is not None and hit[0] is prep.free_model and hit[1] is prep.model:
        return hit[2]
    fm = prep.free_model
    lay = {"rot": fm.rot_index, "trans": fm.trans_index, "n_params": fm.n_params,
           "names": list(prep.model.names), "units": [e.unit for e in prep.model.parameters]}
    prep.extra["layout"] = (fm, prep.model, lay)
    return lay


def split_join(prep: Prepared, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """η of the free model from (r, t): :meth:`RobotModel.join` with the cached :func:`layout`."""
    lay = layout(prep)
    eta = np.empty(lay["n_params"])
    eta[lay["rot"]] = r
    eta[lay["trans"]] = t
    return eta


def finish(prep: Prepared, method: str, eta_free: np.ndarray, status: str, message: str,
           iterations: int, history: list[dict], t_solve: float, nfev: int = 0, njev: int = 0,
           options: dict | None = None, extra: dict | None = None,
           scaling: np.ndarray | None = None, conditioning: bool = True,
           cost: float | None = None) -> CalibrationResult:
    """Assemble a :class:`CalibrationResult` and attach its :class:`~casadical.analysis.FitAnalysis`.

    The result holds values; rank, condition numbers (at ``eta_free``, with
    ``scaling``; none if ``conditioning`` is False) and standard errors are
    computed by the analysis on first access.
    """
    lay = layout(prep)
    eta_full = prep.full_eta(eta_free)
    if cost is None:
        cost = prep.cost(eta_free) if np.all(np.isfinite(eta_free)) else float("nan")
    if status.startswith("converged") and not rows_active(prep):
        # a stationary point whose RMS error exceeds the workspace itself is a false minimum (e.g. from a
        # 1e15 mm start value): never a success
        rms, L = np.sqrt(2.0 * cost / max(prep.M, 1)), prep.extra.get("length_scale") or length_scale(prep.P)
        if not rms <= L:
            status, message = Status.FAILED, (f"{message}; but the RMS error {rms:.3g} mm exceeds the data's "
                                              f"length scale {L:.3g} mm: a false minimum far from the data "
                                              "(check the start values and units)")
    success = status.startswith("converged")
    msgs = list(prep.messages)
    full_msg = message if not msgs else message + " | " + " | ".join(msgs)
    n_free = int(prep.free.sum())
    rows = 3 * prep.M
    res = CalibrationResult(
        n_free=n_free, dof=rows - n_free, redundancy=rows / n_free if n_free else float("nan"),
        method=method, success=success, status=status, message=full_msg, eta=eta_full,
        eta0=prep.eta0_full.copy(), names=list(lay["names"]), cost=cost, iterations=iterations,
        nfev=nfev, njev=njev, history=history, time_s=t_solve,
        timings={"setup_s": prep.setup_s, "solve_s": t_solve},
        fixed=list(prep.fixed), warnings=msgs, options=dict(options or {}), extra=dict(extra or {}),
        units=list(lay["units"]), fixed_user=list(prep.extra.get("fixed_user", [])),
        n_poses=prep.M, n_residuals=int(prep.y.size) * (2 if _joint_rows(prep) else 1))
    res.extra.setdefault("weighted_cost", bool(rows_active(prep)))  # cost in σ units, not mm²
    # rank, conditioning and uncertainty: computed on first access by the analysis layer (conditioning at
    # this eta; rank and uncertainty at the result's final eta, after an orientation step)
    res.analysis = FitAnalysis(prep, res, eta_free, scaling, conditioning)
    return res


def _joint_rows(prep: Prepared) -> bool:
    return prep.rows is not None and prep.rows.mode == "joint" and prep.rows.Rm is not None


def rank_at(prep: Prepared, eta_free: np.ndarray) -> int:
    """The rank (:func:`casadical.analysis.fit_rank`) of the rows ``prep`` fits, at ``eta_free``.

    The weighted stacked rows (σ, orientation rows) of the free parameters on
    the rank subset of poses: the definition of ``casadical identifiability``.
    """
    from types import SimpleNamespace

    from ..analysis import fit_rank

    return fit_rank(prep, SimpleNamespace(eta=prep.full_eta(np.asarray(eta_free, float)), extra={}))


def underdetermined_result(prep: Prepared, method: str) -> CalibrationResult | None:
    """The result every solver returns, unsolved, when the poses cannot determine the parameters."""
    under = prep.extra.get("underdetermined")
    if not under:
        return None
    detail, msg = under
    return finish(prep, method, prep.eta0.copy(), f"{Status.UNDERDETERMINED}: {detail}", msg, 0, [], 0.0,
                  conditioning=False)

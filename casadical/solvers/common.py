"""What every solver shares: the prepared problem, tolerances, rank checks,
divergence tests, conditioning at the solution and result assembly."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from ..conditioning import calibration_matrices, condition_numbers
from ..data import Measurements
from ..identifiability import structural_rank
from ..kinematics import Kinematics
from ..model import RobotModel
from ..result import CalibrationResult, Status
from .rows import Rows, build_rows, decide_orientation, rows_active, weighted_residual

__all__ = ["Options", "Prepared", "prepare", "min_norm_lstsq", "finish", "result_uncertainty", "is_diverged",
           "nielsen_update", "RANK_RTOL", "separable_pieces", "project_out"]

#: relative singular-value tolerance (of the column-normalised J) for rank decisions
RANK_RTOL = 1e-9
#: above this many poses, conditioning at the solution comes from the Gram matrices (streaming.gram_conditioning)
DENSE_POSES = 20_000
#: at most this many poses (a fixed random subset) are used for rank decisions
RANK_POSES = 2000


@dataclass
class Options:
    """Stopping and safety settings common to all solvers.

    Attributes
    ----------
    max_iter : int
        Iteration limit.
    xtol : float
        Stop when ‖Δx‖ ≤ xtol·(xtol + ‖x‖).
    ftol : float
        Stop when the relative cost decrease is ≤ ftol (and the step was accepted).
    gtol : float
        Stop when ‖Jᵀe‖∞ ≤ gtol (LM-type solvers).
    blowup : float
        Declare divergence when cost > blowup·max(cost₀, 1).
    fix_unidentifiable : bool
        Fix structurally unidentifiable parameters at nominal (with a warning);
        if False they stay free and the minimum-norm step is used.
    """

    max_iter: int = 100
    xtol: float = 1e-10
    ftol: float = 1e-14
    gtol: float = 1e-10
    blowup: float = 1e8
    fix_unidentifiable: bool = True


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


def prepare(model: RobotModel, meas: Measurements, opts: Options, use_orientation: bool | None = None,
            fixed: list[str] | None = None, orientation: str | None = None,
            sigma_pos: float | None = None, sigma_rot: float | None = None) -> Prepared:
    """Check data against the model, decide which parameters are free, build the Functions.

    The position solvers see ``free_model``: every parameter not free for the
    position solve is a known constant there. Tool rotations (orientation-only
    parameters) are never part of it; with orientation data they are listed
    in ``extra['orientation_params']`` and identified in a separate small
    standard step (sec. 4.3), without it they stay at nominal (sec. 2.3.2).
    Structurally unidentifiable parameters are fixed at nominal (with a
    warning) unless ``opts.fix_unidentifiable`` is False.

    ``orientation`` ('joint' | 'separate' | 'none'; default joint when the
    model's first line marks orientation as measured and the data has
    r11..r33, else none; ``use_orientation=False`` means none) and the
    standard deviations ``sigma_pos`` (mm) / ``sigma_rot`` (deg) — or the
    data's sigma columns — define ``prep.rows`` (:mod:`.rows`). In joint
    mode the tool rotations are free parameters of every solver.
    """
    t0 = time.perf_counter()
    meas.check_model(model)
    if meas.p is None:
        raise ValueError(f"{meas.source}: calibration data needs measured positions x, y, z")
    msgs: list[str] = []
    fixed = list(fixed or [])
    fixed_user = list(fixed)
    unknown = set(fixed) - set(model.names)
    if unknown:
        raise ValueError(f"cannot fix {sorted(unknown)}: not parameters of {model.source}")
    mode = decide_orientation(model, meas, "none" if use_orientation is False else orientation)
    use_orientation = mode != "none"
    orient = [n for n in orientation_only(model) if n not in fixed]
    if orient and not use_orientation:
        why = ("the model's first line says no orientation data" if not model.has_orientation
               else "the data has no r11..r33 columns" if meas.R is None else "orientation data not used")
        msgs.append(f"tool rotations {orient} cannot be identified from positions ({why}); "
                    "kept at nominal (sec. 2.3.2)")
        fixed += orient
        orient = []
    Q = meas.q_internal(model)
    eta0 = model.eta_nominal
    # rank decisions need only a few hundred poses: use a fixed subsample for large M
    Qr = Q if len(Q) <= RANK_POSES else Q[np.sort(np.random.default_rng(0).choice(len(Q), RANK_POSES, replace=False))]
    not_pos = set(fixed) | set(orient)
    sub = model.with_known([n for n in model.names if n in not_pos]) if not_pos else model
    # rank at the start and at random points near it: structural deficiency vs a singular start
    sr = structural_rank(_kinematics(sub), sub, Qr, rtol=RANK_RTOL)
    dep = [d.terms[0][0] for d in sr.directions_structural]  # each direction's own leading parameter
    if dep:
        descr = "; ".join(d.text for d in sr.directions_structural)
        if opts.fix_unidentifiable:
            fixed += dep
            not_pos |= set(dep)
            msg = (f"unidentifiable from this data and model: {dep} (null directions: {descr}); "
                   f"fixed at nominal (rank tolerance {RANK_RTOL:g} of the column-normalised J)")
            warnings.warn(msg, stacklevel=3)
        else:
            msg = f"unidentifiable parameters {dep} left free (minimum-norm steps; null directions: {descr})"
        msgs.append(msg)
    free = np.array([n not in not_pos for n in model.names])
    free_model = model.with_known([n for n in model.names if n in not_pos]) if not_pos else model
    kin = _kinematics(free_model)
    singular_start = bool(sr.singular_at_eta)
    if singular_start:
        where = "" if dep else f": {'; '.join(d.text for d in sr.directions_at_eta)}"
        msgs.append(f"singular start: J is rank-deficient at the start point ({sr.rank - sr.rank_at_eta} null "
                    f"direction(s){where}) but has full rank at random points near it, so the deficiency is the "
                    "start's, not the model's (e.g. the nominal tool point on the last joint axis); "
                    "the first step is minimum-norm/damped")
    Tm = meas.T if use_orientation else None
    rows = build_rows(meas, mode, sigma_pos, sigma_rot)
    extra = {"orientation_params": orient, "orientation": mode, "fixed_user": fixed_user}
    if mode == "joint" and orient:  # tool rotations join every solver's parameters (orientation rows see them)
        free = free | np.isin(model.names, orient)
        free_model = model.with_known([n for n, f in zip(model.names, free) if not f])
        kin = _kinematics(free_model)
        extra = {"orientation_params": [], "joint_orientation_params": orient, "orientation": mode,
                 "fixed_user": fixed_user}
    if rows.sigma_note:
        msgs.append(rows.sigma_note)
    return Prepared(model, free_model, kin, Q, meas.p.copy(), meas.p.ravel().copy(), free, fixed, msgs,
                    eta0, Tm, singular_start, time.perf_counter() - t0, extra=extra, rows=rows)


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


def is_diverged(cost: float, cost0: float, x: np.ndarray, opts: Options) -> str | None:
    """A reason string if the iteration has diverged, else None."""
    if not np.isfinite(cost) or not np.all(np.isfinite(x)):
        return Status.NONFINITE
    if cost > opts.blowup * max(cost0, 1.0):
        return Status.DIVERGED
    return None


def separable_pieces(kin: Kinematics, model: RobotModel, r: np.ndarray, Q: np.ndarray, y: np.ndarray):
    """t(r) by least squares and the pieces of eq. 4.3–4.9.

    Returns dict with R_B, c_B, t, rho (= y − R_B t − c_B), QR factors of R_B.
    """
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


def finish(prep: Prepared, method: str, eta_free: np.ndarray, status: str, message: str,
           iterations: int, history: list[dict], t_solve: float, nfev: int = 0, njev: int = 0,
           options: dict | None = None, extra: dict | None = None,
           scaling: np.ndarray | None = None, conditioning: bool = True,
           cost: float | None = None) -> CalibrationResult:
    """Assemble a :class:`CalibrationResult` (with conditioning at the solution)."""
    eta_full = prep.full_eta(eta_free)
    success = status.startswith("converged")
    if cost is None:
        cost = prep.cost(eta_free) if np.all(np.isfinite(eta_free)) else float("nan")
    cond_fn = None
    finite = bool(np.all(np.isfinite(eta_free)))
    if conditioning and finite:
        x = np.array(eta_free, dtype=float)
        cond_fn = lambda: conditioning_at(prep, x, scaling)  # noqa: E731 - computed on first access
    msgs = list(prep.messages)
    full_msg = message if not msgs else message + " | " + " | ".join(msgs)
    res = CalibrationResult(
        method=method, success=success, status=status, message=full_msg, eta=eta_full,
        eta0=prep.eta0_full.copy(), names=list(prep.model.names), cost=cost, iterations=iterations,
        nfev=nfev, njev=njev, history=history, time_s=t_solve,
        timings={"setup_s": prep.setup_s, "solve_s": t_solve}, conditioning_fn=cond_fn,
        fixed=list(prep.fixed), warnings=msgs, options=dict(options or {}), extra=dict(extra or {}),
        units=[e.unit for e in prep.model.parameters], fixed_user=list(prep.extra.get("fixed_user", [])),
        n_poses=prep.M, n_residuals=int(prep.y.size) * (2 if _joint_rows(prep) else 1))
    res.extra.setdefault("weighted_cost", bool(rows_active(prep)))  # cost in σ units, not mm²
    if finite:  # computed on first access, at the result's final eta (after an orientation step)
        res.uncertainty_fn = lambda: result_uncertainty(prep, res)
    return res


def _joint_rows(prep: Prepared) -> bool:
    return prep.rows is not None and prep.rows.mode == "joint" and prep.rows.Rm is not None


def result_uncertainty(prep: Prepared, res: CalibrationResult):
    """First-order parameter uncertainty of ``res`` over all of the model's parameters.

    From the weighted rows the fit used (:func:`casadical.solvers.rows.uncertainty_rows`:
    robust weights, orientation rows and tool rotations included); many plain
    position rows from the Gram matrix (:func:`casadical.uncertainty.uncertainty_at`),
    never a 3M-row J. Fixed parameters get NaN rows/columns; internal units (rad, mm).
    """
    from ..uncertainty import DENSE_POSES, UncertaintyResult, parameter_uncertainty, uncertainty_at
    from .rows import uncertainty_rows

    plain = not (rows_active(prep) or res.extra.get("robust", {}).get("weights") is not None
                 or prep.extra.get("orientation_params"))
    if plain and prep.M > DENSE_POSES:
        u, free = uncertainty_at(prep, res.eta[prep.free]), prep.free
    else:
        e, J, free, names = uncertainty_rows(prep, res)
        u = parameter_uncertainty(J, e, names)
    N, idx = prep.model.n_params, np.flatnonzero(free)
    cov, corr, std = np.full((N, N), np.nan), np.full((N, N), np.nan), np.full(N, np.nan)
    cov[np.ix_(idx, idx)] = u.covariance
    corr[np.ix_(idx, idx)] = u.correlation
    std[idx] = u.std_error
    return UncertaintyResult(list(prep.model.names), np.asarray(free, bool).copy(), u.sigma2, u.dof, cov, std,
                             corr, u.flagged, u.threshold, u.rank, u.warnings)


def conditioning_at(prep: Prepared, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict[str, float]:
    """Condition numbers of J (unscaled, scaled, thesis-scaled, column-norm), J_p and R_B at eta.

    Each as σmax/σmin (``cond_X``) and λmax/λmin of the normal matrix (``cond_X_eig``).
    ``cond_J_scaled`` uses ``scaling`` if given, else the thesis scaling.
    """
    if rows_active(prep):
        from .rows import conditioning_rows
        return conditioning_rows(prep, eta_free, scaling)
    fm = prep.free_model
    if prep.M > DENSE_POSES and fm.n_rot and fm.n_trans:  # from Gram matrices: no 3M × N matrix
        from .streaming import gram_conditioning
        return gram_conditioning(prep, eta_free, scaling)
    mats = calibration_matrices(prep.kin, fm, eta_free, prep.Q, prep.y)
    mats["J_scaled"] = mats["J"] * scaling if scaling is not None else mats["J_thesis"]
    out = {}
    for k, A in mats.items():
        c = condition_numbers(A)
        out[f"cond_{k}"] = c["sigma"]
        out[f"cond_{k}_eig"] = c["eig"]
    return out

"""What every solver shares: the prepared problem, tolerances, rank checks,
divergence tests, conditioning at the solution and result assembly."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from ..conditioning import column_norm_scaling, condition_numbers, thesis_scaling
from ..data import Measurements
from ..kinematics import Kinematics
from ..model import RobotModel
from ..result import CalibrationResult, Status

__all__ = ["Options", "Prepared", "prepare", "min_norm_lstsq", "finish", "is_diverged", "nielsen_update",
           "RANK_RTOL", "separable_pieces", "pseudo_jacobian"]

#: relative singular-value tolerance (of the column-normalised J) for rank decisions
RANK_RTOL = 1e-9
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
        e = self.residual(eta_free)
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


def _normalised_svd(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    D = column_norm_scaling(J)
    s = np.linalg.svd(J * D, compute_uv=False)
    return s, D


def structural_dependent(kin: Kinematics, model: RobotModel, Q: np.ndarray, eta: np.ndarray,
                         seed: int = 12345, n_points: int = 2) -> tuple[list[int], list[str]]:
    """Parameters that are unidentifiable for every parameter value (not just at ``eta``).

    J is evaluated at ``n_points`` random points near ``eta`` (rotations
    ±0.02 rad, translations ±2 mm); a column is dependent only if it is
    dependent at all of them. The choice of which column of a dependent set
    to drop comes from pivoted QR of the column-normalised J.
    """
    rng = np.random.default_rng(seed)
    scale = np.where(np.isin(np.arange(model.n_params), model.rot_index), 0.02, 2.0)
    dep_sets = []
    descr = []
    for _ in range(n_points):
        e = eta + rng.uniform(-1, 1, eta.size) * scale
        _, J = kin.jacobian_batch(e, Q)
        Jn = J * column_norm_scaling(J)
        _, Rq, piv = sla.qr(Jn, mode="economic", pivoting=True)
        d = np.abs(np.diag(Rq))
        rank = int(np.sum(d > RANK_RTOL * d[0])) if d.size else 0
        dep_sets.append(set(piv[rank:].tolist()))
        if rank < J.shape[1]:
            _, s, Vt = np.linalg.svd(Jn)
            for v in Vt[rank:]:
                big = np.argsort(-np.abs(v))[:4]
                descr.append(" + ".join(f"{v[i]:+.2f}·{model.names[i]}" for i in big if abs(v[i]) > 0.05))
    dep = sorted(set.intersection(*dep_sets)) if dep_sets else []
    return dep, descr


def orientation_only(model: RobotModel) -> list[str]:
    """Identified rotations after the chain's last translation: positions do not
    depend on them, only orientation data can identify them (sec. 2.3.2, 4.3)."""
    last_t = max((i for i, e in enumerate(model.elements) if e.kind == "T"), default=-1)
    return [e.name for i, e in enumerate(model.elements)
            if i > last_t and e.kind == "R" and e.is_identified and not e.is_active]


def prepare(model: RobotModel, meas: Measurements, opts: Options, use_orientation: bool | None = None,
            fixed: list[str] | None = None) -> Prepared:
    """Check data against the model, decide which parameters are free, build the Functions.

    The position solvers see ``free_model``: every parameter not free for the
    position solve is a known constant there. Tool rotations (orientation-only
    parameters) are never part of it; with orientation data they are listed
    in ``extra['orientation_params']`` and identified in a separate small
    standard step (sec. 4.3), without it they stay at nominal (sec. 2.3.2).
    Structurally unidentifiable parameters are fixed at nominal (with a
    warning) unless ``opts.fix_unidentifiable`` is False.
    """
    t0 = time.perf_counter()
    meas.check_model(model)
    if meas.p is None:
        raise ValueError(f"{meas.source}: calibration data needs measured positions x, y, z")
    msgs: list[str] = []
    fixed = list(fixed or [])
    unknown = set(fixed) - set(model.names)
    if unknown:
        raise ValueError(f"cannot fix {sorted(unknown)}: not parameters of {model.source}")
    has_R = meas.R is not None and model.has_orientation
    use_orientation = has_R if use_orientation is None else bool(use_orientation and has_R)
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
    sub_kin = _kinematics(sub)
    dep, descr = structural_dependent(sub_kin, sub, Qr, sub.eta_nominal)
    if dep:
        names = [sub.names[i] for i in dep]
        if opts.fix_unidentifiable:
            fixed += names
            not_pos |= set(names)
            msg = (f"unidentifiable from this data and model: {names} (null directions: {'; '.join(descr[:len(dep)])}); "
                   f"fixed at nominal (rank tolerance {RANK_RTOL:g} of the column-normalised J)")
            warnings.warn(msg, stacklevel=3)
        else:
            msg = f"unidentifiable parameters {names} left free (minimum-norm steps)"
        msgs.append(msg)
    free = np.array([n not in not_pos for n in model.names])
    free_model = model.with_known([n for n in model.names if n in not_pos]) if not_pos else model
    kin = _kinematics(free_model)
    # a singular start is not an unidentifiable model
    _, J0 = kin.jacobian_batch(free_model.eta_nominal, Qr)
    s0, _ = _normalised_svd(J0)
    singular_start = bool(s0.size and s0[-1] <= RANK_RTOL * s0[0]) and not dep
    if singular_start:
        k = int(np.sum(s0 <= RANK_RTOL * s0[0]))
        msgs.append(f"singular start: J at the start parameters has {k} null direction(s) although the model is "
                    "identifiable (e.g. the nominal tool point on the last joint axis); first step is minimum-norm/damped")
    Tm = meas.T if use_orientation else None
    return Prepared(model, free_model, kin, Q, meas.p.copy(), meas.p.ravel().copy(), free, fixed, msgs,
                    eta0, Tm, singular_start, time.perf_counter() - t0,
                    extra={"orientation_params": orient})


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


def pseudo_jacobian(Dm: np.ndarray, Qf: np.ndarray) -> np.ndarray:
    """J_p = (I − R_B R_B⁺) D (eq. 4.8 with ∂t/∂r from eq. 4.9), given D = ∂(R_B t + c_B)/∂r."""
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
    if conditioning and np.all(np.isfinite(eta_free)):
        x = np.array(eta_free, dtype=float)
        cond_fn = lambda: conditioning_at(prep, x, scaling)  # noqa: E731 - computed on first access
    msgs = list(prep.messages)
    full_msg = message if not msgs else message + " | " + " | ".join(msgs)
    return CalibrationResult(
        method=method, success=success, status=status, message=full_msg, eta=eta_full,
        eta0=prep.eta0_full.copy(), names=list(prep.model.names), cost=cost, iterations=iterations,
        nfev=nfev, njev=njev, history=history, time_s=t_solve,
        timings={"setup_s": prep.setup_s, "solve_s": t_solve}, conditioning_fn=cond_fn,
        fixed=list(prep.fixed), warnings=msgs, options=dict(options or {}), extra=dict(extra or {}))


def conditioning_at(prep: Prepared, eta_free: np.ndarray, scaling: np.ndarray | None = None) -> dict[str, float]:
    """Condition numbers of J (unscaled, scaled, thesis-scaled, column-norm), J_p and R_B at eta.

    Each as σmax/σmin (``cond_X``) and λmax/λmin of the normal matrix (``cond_X_eig``).
    ``cond_J_scaled`` uses ``scaling`` if given, else the thesis scaling.
    """
    fm = prep.free_model
    _, J = prep.kin.jacobian_batch(eta_free, prep.Q)
    D_th = thesis_scaling(fm, eta_free)
    D_cn = column_norm_scaling(J)
    mats = {"J": J, "J_scaled": J * (scaling if scaling is not None else D_th),
            "J_thesis": J * D_th, "J_colnorm": J * D_cn}
    r, _ = fm.split(eta_free)
    if fm.n_rot and fm.n_trans:
        sp = separable_pieces(prep.kin, fm, r, prep.Q, prep.y)
        Dm = prep.kin.drc_batch(r, sp["t"], prep.Q)
        mats["Jp"] = pseudo_jacobian(Dm, sp["Q"])
        mats["RB"] = sp["RB"]
    out = {}
    for k, A in mats.items():
        c = condition_numbers(A)
        out[f"cond_{k}"] = c["sigma"]
        out[f"cond_{k}_eig"] = c["eig"]
    return out

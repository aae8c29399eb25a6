"""Compensation: joint commands that make the *calibrated* robot reach a target, for a controller that
only knows the nominal kinematics; and program transfer from one calibrated robot to another.

Frames
------
* **measurement (cell) frame**: the frame of the calibration data; the calibrated model's FK lands here.
* **controller frame**: the nominal model's root frame.
* **registration** ``T_reg``: the rigid transform with the least Σ‖T·p_nom(qᵢ) − p_cal(qᵢ)‖² over the
  registration poses (the calibration poses when given, else 1000 seeded configurations within the joint
  ranges), closed form (Kabsch/Umeyama without scale) on the tool positions. It makes "where the
  controller's frame sits in the cell" well defined whatever the split between base placement and the
  first joint's origin (``base.*`` or ``j1.*`` parameters): it depends on the two FKs only.

The defined solution
--------------------
For a target pose ``T*`` (or a position when it has no rotation) and a seed ``q₀``::

    q_cmd = argmin ‖q − q₀‖   subject to   FK_cal(q) = T*

(joint units: rad, mm), solved to convergence with the exact CasADi Jacobian J of the residual g
(position mm; rotation L·vee(skew(R*ᵀR(q))), L = 1000 mm, for conditioning):

* as many equations as joints: Newton, Δq = −J⁻¹g, the isolated solution on the seed's branch;
* more joints than equations (positions on a 6-joint arm, poses on a 7-joint arm): minimum-norm Newton
  steps Δq = −J⁺g onto the target first, then SQP steps on the KKT system with the exact Lagrangian
  Hessian H = I + Σλᵢ∇²gᵢ, which slide along the solution set to the point closest to the seed (the
  fixed point has g = 0 and q − q₀ ∈ range(Jᵀ): the KKT conditions). See :func:`_sqp_step`.

Steps are bounded (0.2 rad, 50 mm per joint), so the iterate moves continuously from the seed and stays
on its elbow / wrist branch; a square problem whose det J changes sign between seed and solution crossed
a singularity and is reported ``singular``, as is one that does not converge from a near-singular seed
or converges at rank loss (:data:`SINGULAR_PIVOT`). A solution outside the joint limits (model file v2's
``joint_limits``) is reported ``joint-limit`` (no joints are returned for it; no active set yet).

The same step Function, one call per iteration, is the kernel of the generated C
(:mod:`casadical.compensation_c`), so both give the same solution and status.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from .model import Element, ModelError, RobotModel

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

__all__ = [
    "compensate",
    "Compensator",
    "CompensationResult",
    "registration",
    "kabsch",
    "tcp_model",
    "covariance_files",
    "read_covariance_csv",
    "STATUSES",
    "ROT_SCALE_MM",
    "columns",
]

STATUSES = ("ok", "unreachable", "singular", "joint-limit")
#: rotation rows of the residual are rad × this (mm): 1 mrad weighs like 1 mm (conditioning only)
ROT_SCALE_MM = 1000.0
#: largest step per joint per iteration: revolute (rad), prismatic (mm)
STEP_MAX = (0.2, 50.0)
#: registration RMS (mm) above which the nominal model cannot be this robot's
REGISTRATION_MAX_MM = 50.0
#: targets solved together (memory of the working arrays ∝ BLOCK)
BLOCK = 65536
#: the iteration limit (Gauss–Newton steps)
MAX_ITER = 48
#: convergence: last step (rad/mm) and residuals
TOL_STEP = 1e-11
TOL_POS_MM = 1e-8
TOL_ROT_RAD = 1e-11
#: singularity measure: the smallest Cholesky pivot of J Jᵀ over its largest diagonal entry (≈ (σ_min/σ_max)²,
#: zero exactly when J loses rank); below SINGULAR_PIVOT at a solution, or below UNCONVERGED_PIVOT where the
#: solve did not converge from a seed, the status is ``singular``
SINGULAR_PIVOT = 1e-14
UNCONVERGED_PIVOT = 1e-3


# ---------------------------------------------------------------------------
# models and frames


def _limits(model: RobotModel) -> np.ndarray:
    """(n, 2) joint limits in internal units (±inf where open); model file v2's ``joint_limits`` if present."""
    lim = getattr(model, "joint_limits", None)
    if lim is None:
        return np.tile([-np.inf, np.inf], (model.n_joints, 1))
    lim = np.asarray(lim, float)
    if lim.shape != (model.n_joints, 2):
        raise ModelError(f"{model.source}: joint_limits has shape {lim.shape}, expected ({model.n_joints}, 2)")
    return lim


def tcp_model(model: RobotModel, tcp: Sequence[float] | None) -> RobotModel:
    """``model`` with its tool replaced by a known TCP in the last joint's frame, or ``model`` if None.

    ``tcp`` = (x, y, z) mm or (x, y, z, rx, ry, rz) mm/deg: T_tcp = Trans(x, y, z)·Rx(rx)·Ry(ry)·Rz(rz).
    The chain up to and including the last joint is kept with its values (and parameter names).
    """
    if tcp is None:
        return model
    tcp = [float(v) for v in tcp]
    if len(tcp) not in (3, 6) or not all(math.isfinite(v) for v in tcp):
        raise ValueError(f"--tcp: expected X,Y,Z[,RX,RY,RZ] (mm, deg), finite; got {tcp}")
    last = max(i for i, e in enumerate(model.elements) if e.is_active)
    head = list(model.elements[: last + 1])
    tail = [Element("T", "C", "K", a, v) for a, v in zip("XYZ", tcp[:3])]
    tail += [Element("R", "C", "K", a, v) for a, v in zip("XYZ", tcp[3:])]
    # the joint limits come along: a read-only property of model v2, derived from the (kept) joint elements
    return RobotModel(model.flags, tuple(head + tail), model.source)


def kabsch(P_from: np.ndarray, P_to: np.ndarray) -> np.ndarray:
    """The rigid T (4×4) minimising Σ‖R·a + t − b‖² for rows a of ``P_from``, b of ``P_to`` (Umeyama, no scale)."""
    A, B = np.asarray(P_from, float), np.asarray(P_to, float)
    ca_, cb = A.mean(0), B.mean(0)
    H = (A - ca_).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cb - R @ ca_
    return T


def registration_poses(model: RobotModel, M: int = 1000, seed: int = 0) -> np.ndarray:
    """M seeded configurations (internal units) uniform within the joint limits (±180°, ±500 mm where open)."""
    lim = _limits(model)
    wide = np.array([[-np.pi, np.pi] if e.kind == "R" else [-500.0, 500.0] for e in model.joints])
    lo = np.where(np.isfinite(lim[:, 0]), lim[:, 0], wide[:, 0])
    hi = np.where(np.isfinite(lim[:, 1]), lim[:, 1], wide[:, 1])
    return np.random.default_rng(seed).uniform(lo, hi, (M, model.n_joints))


def registration(cal: RobotModel, nominal: RobotModel, poses: np.ndarray) -> tuple[np.ndarray, float]:
    """``(T_reg, rms_mm)``: Kabsch of the nominal onto the calibrated tool positions over ``poses``."""
    from .kinematics import Kinematics

    pc = Kinematics(cal).positions(cal.eta_nominal, poses)
    pn = Kinematics(nominal).positions(nominal.eta_nominal, poses)
    T = kabsch(pn, pc)
    rms = float(np.sqrt(np.mean(np.sum((pn @ T[:3, :3].T + T[:3, 3] - pc) ** 2, axis=1))))
    return T, rms


# ---------------------------------------------------------------------------
# the kernel: bounded Gauss–Newton steps on the KKT system


def _residual_sx(model: RobotModel, q, eta, pt, Rt, pose: bool):
    """(g, J = ∂g/∂q, θ) in SX: g = position − target (mm) [; L·vee(skew(R*ᵀR(q)))], θ the rotation angle.

    The rotation rows are L·sin θ·axis: zero at the target (and at θ = π, which the convergence test on
    θ = atan2(‖s‖, c) excludes), with the derivative of the log at the solution, and cheaper than the log.
    """
    key = (_structure_key(model), pose, "g")
    G = _FN.get(key)
    if G is None:
        n, N = model.n_joints, model.n_params
        qs, es, ps, Rs = ca.SX.sym("q", n), ca.SX.sym("eta", N), ca.SX.sym("p", 3), ca.SX.sym("R", 3, 3)
        T = _kin(model).fk(qs, es)
        g = T[:3, 3] - ps
        A = ca.mtimes(Rs.T, T[:3, :3])
        sv = 0.5 * ca.vertcat(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])
        theta = ca.atan2(ca.norm_2(sv), 0.5 * (A[0, 0] + A[1, 1] + A[2, 2] - 1.0))
        if pose:
            g = ca.vertcat(g, ROT_SCALE_MM * sv)
        G = _FN[key] = ca.Function("residual", [qs, es, ps, Rs], [g, ca.jacobian(g, qs), theta])
    return G(q, eta, pt, Rt)


_KIN: dict = {}


def _kin(model: RobotModel):
    from .kinematics import Kinematics

    key = id(model)
    k = _KIN.get(key)
    if k is None or k.model is not model:
        k = _KIN[key] = Kinematics(model)
    return k


def _chol_factor(A) -> list:
    """Lower Cholesky factor (list of rows of SX) of a small SPD SX matrix: a fixed expression, the same in C."""
    m = A.shape[0]
    L: list[list[Any]] = [[None] * m for _ in range(m)]
    for i in range(m):
        for j in range(i + 1):
            s = A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))
            L[i][j] = ca.sqrt(s) if i == j else s / L[j][j]
    return L


def _chol_solve(A, b):
    """Solve A x = b for a small SPD SX matrix by Cholesky; returns (x, pivot ratio min L_ii² / max A_ii).

    The pivot ratio is the singularity measure (≈ (σ_min/σ_max)² of J for A = J Jᵀ; NaN or 0 at rank loss).
    """
    m = A.shape[0]
    L = _chol_factor(A)
    y = [None] * m
    for i in range(m):
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0))) / L[i][i]
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, m)), ca.SX(0))) / L[i][i]
    piv = ca.vertcat(*[L[i][i] ** 2 for i in range(m)])
    return ca.vertcat(*x), ca.mmin(piv) / ca.fmax(ca.mmax(ca.diag(A)), 1e-300)


def _bounds(model: RobotModel) -> ca.DM:
    return ca.DM([STEP_MAX[0] if e.kind == "R" else STEP_MAX[1] for e in model.joints])


def kernel_function(model: RobotModel, pose: bool, name: str = "compensate_step") -> ca.Function:
    """One bounded step towards the defined solution (Newton / SQP, see :func:`_sqp_step`) and the tests at its start.

    ``f(x, eta) → (q_next, step, pos_res, rot_res, pivot_ratio, J)`` with ``x = [q (n); q₀ (n); p* (3);
    R* (9, column-major)]`` in internal units: ``step`` = ‖Δq‖∞ (rad/mm) before bounding; the residuals
    (mm, rad), the singularity measure and J (m × n) are at ``q``. The iterate is converged at q when
    step ≤ :data:`TOL_STEP` and the residuals are within :data:`TOL_POS_MM`, :data:`TOL_ROT_RAD`.
    """
    n, N = model.n_joints, model.n_params
    x = ca.SX.sym("x", 2 * n + 12)
    eta = ca.SX.sym("eta", N)
    q, q0, pt, Rt = x[:n], x[n : 2 * n], x[2 * n : 2 * n + 3], ca.reshape(x[2 * n + 3 :], 3, 3)
    g, J, theta = _residual_sx(model, q, eta, pt, Rt, pose)
    if J.shape[0] == n:  # square: Newton, Δq = −J⁻¹g (the d terms cancel exactly; forming them costs digits)
        lam, ratio = _chol_solve(ca.mtimes(J, J.T), -g)
        dq = ca.mtimes(J.T, lam)
    else:
        dq, ratio = _sqp_step(model, q, q0, eta, pt, Rt, pose, g, J)
    size = ca.mmax(ca.fabs(dq) / _bounds(model))
    q_next = q + ca.fmin(1.0, 1.0 / ca.fmax(size, 1e-300)) * dq
    return ca.Function(
        name,
        [x, eta],
        [q_next, ca.mmax(ca.fabs(dq)), ca.norm_2(g[:3]), theta, ratio, ca.densify(J)],
        ["x", "eta"],
        ["q_next", "step", "pos_res", "rot_res", "pivot_ratio", "J"],
    )


def _sqp_step(model: RobotModel, q, q0, eta, pt, Rt, pose: bool, g, J):
    """The KKT Newton (SQP) step of min ½‖q − q₀‖² s.t. g(q) = 0 with the exact Lagrangian Hessian.

    dq = r + t: r = −J⁺g onto the target, t in the null space of J from the reduced system
    (P H P + I − P) t = −P (d + H r), H = I + Σ λᵢ ∇²gᵢ, λ = −(J Jᵀ)⁻¹ J d, P = I − J⁺J. Where the reduced
    Hessian is not positive definite (the factorisation fails) the Gauss–Newton step r − P d is taken.
    """
    n, m = J.shape[1], J.shape[0]
    d = q - q0
    A = ca.mtimes(J, J.T)
    Jp = ca.horzcat(*[_chol_solve(A, J[:, j])[0] for j in range(n)])  # (J Jᵀ)⁻¹ J
    lam_g, ratio = _chol_solve(A, g)
    lam = -ca.mtimes(Jp, d)
    key = (_structure_key(model), pose, "h")
    Hf = _FN.get(key)
    if Hf is None:
        qs, es = ca.SX.sym("q", n), ca.SX.sym("eta", model.n_params)
        ps, Rs, ls = ca.SX.sym("p", 3), ca.SX.sym("R", 3, 3), ca.SX.sym("lam", m)
        gs = _residual_sx(model, qs, es, ps, Rs, pose)[0]
        Hf = _FN[key] = ca.Function("lagrangian_hessian", [qs, es, ps, Rs, ls], [ca.hessian(ca.dot(ls, gs), qs)[0]])
    H = ca.SX.eye(n) + Hf(q, eta, pt, Rt, lam)
    P = ca.SX.eye(n) - ca.mtimes(J.T, Jp)
    r = -ca.mtimes(J.T, lam_g)
    B = ca.mtimes(ca.mtimes(P, H), P) + ca.mtimes(J.T, Jp)
    t, _ = _chol_solve(0.5 * (B + B.T), -ca.mtimes(P, d + ca.mtimes(H, r)))
    gn = r - ca.mtimes(P, d)
    ok = ca.sum1(ca.fabs(t)) < 1e300  # False for NaN
    return ca.if_else(ok, r + t, gn), ratio


class _Evaluator:
    """A compiled Function over rows: fixed-size chunks for many rows, the single-row library for few."""

    def __init__(self, f: ca.Function):
        from .batch import pose_map
        from .compile import native

        self.many = pose_map(f)
        self.one = native(f)
        self.f = f

    def __call__(self, X: np.ndarray, eta: np.ndarray) -> list[np.ndarray]:
        if len(X) >= 64 or self.one is None:
            return self.many(X, eta)
        rows = [[np.ravel(o, order="F") for o in self.one(x, eta)] for x in X]  # column-major, as pose_map
        return [np.array([r[i] for r in rows]) for i in range(self.f.n_out())]


# ---------------------------------------------------------------------------
# the solver over many targets


@dataclass
class Solution:
    """Solves of one model over M targets (internal units)."""

    q: np.ndarray  # (M, n), the final iterate (valid where status is ok)
    status: np.ndarray  # (M,) str
    message: np.ndarray  # (M,) str
    iterations: np.ndarray  # (M,) int
    pos_res: np.ndarray  # (M,) mm
    rot_res: np.ndarray  # (M,) rad


class _Solver:
    """The defined solution for one model and one target kind (pose or position), mapped over targets."""

    def __init__(self, model: RobotModel, pose: bool):
        self.model, self.pose = model, pose
        self.m = 6 if pose else 3
        if model.n_joints < self.m:
            raise ValueError(
                f"{model.source}: {model.n_joints} joints cannot meet a {'pose' if pose else 'position'}"
                f" target ({self.m} equations); give position-only targets (no r11..r33)"
            )
        # keyed by structure only (eta is an input): one compiled kernel per robot structure
        self.step = _cached_fn(model, pose)
        self.limits = _limits(model)

    def pack(self, seeds: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Kernel input rows ``[q; q₀; p*; R* column-major]`` for seeds (M, n) and targets (M, 4, 4)."""
        M, n = seeds.shape
        x = np.empty((M, 2 * n + 12))
        x[:, :n] = seeds
        x[:, n : 2 * n] = seeds
        x[:, 2 * n : 2 * n + 3] = targets[:, :3, 3]
        x[:, 2 * n + 3 :] = targets[:, :3, :3].transpose(0, 2, 1).reshape(M, 9)
        return x

    def solve(
        self, seeds: np.ndarray, targets: np.ndarray, max_iter: int = MAX_ITER, anchored: bool = True
    ) -> Solution:
        """Solve from ``seeds`` (M, n) to ``targets`` (M, 4, 4); step k is taken from q_k unless q_k is converged.

        Two phases when there are more joints than equations: Newton's minimum-norm steps onto the target
        first (the anchor q₀ follows the iterate, so d = 0), then, once there, the steps with the anchor at
        the seed, which only slide along the solution set to the point closest to the seed (a full pull
        towards a distant seed from off the set can cycle). ``anchored=False`` stops after the first phase
        (an IK start, not the defined solution).
        """
        M, n = seeds.shape
        if M > BLOCK:  # block by block: the working arrays (J, copies of x) stay bounded for 10⁶ targets
            parts = [
                self.solve(seeds[a : a + BLOCK], targets[a : a + BLOCK], max_iter, anchored) for a in range(0, M, BLOCK)
            ]
            return Solution(
                *(
                    np.concatenate([getattr(p, f) for p in parts])
                    for f in ("q", "status", "message", "iterations", "pos_res", "rot_res")
                )
            )
        eta = self.model.eta_nominal
        x = self.pack(seeds, targets)
        it = np.full(M, max_iter)
        conv = np.zeros(M, bool)
        phase = np.full(M, 1 if self.m < n else 2)  # square: the anchor does not enter the step
        pos, rot, ratio, ratio0 = (np.zeros(M) for _ in range(4))
        sign, sign0 = np.zeros(M), np.zeros(M)
        todo = np.arange(M)
        for k in range(max_iter + 1):  # k = max_iter only evaluates the tests at the last iterate
            free = todo[phase[todo] == 1]
            x[free, n : 2 * n] = x[free, :n]
            qn, st, pr, rr, ra, Jf = self.step(x[todo], eta)
            ra = np.where(np.isfinite(ra[:, 0]), ra[:, 0], 0.0)  # NaN: the factorisation broke down
            pos[todo], rot[todo], ratio[todo] = pr[:, 0], rr[:, 0], ra
            c = self._converged(st[:, 0], pr[:, 0], rr[:, 0])
            if self.m == n:  # the sign of det J, at the seed and where the iteration stops
                at = np.ones(len(todo), bool) if k in (0, max_iter) else c
                with np.errstate(invalid="ignore"):
                    sg = np.sign(np.linalg.det(Jf[at].reshape(-1, n, n).transpose(0, 2, 1)))
                if k == 0:
                    sign0[todo] = sg
                sign[todo[at]] = sg
            if k == 0:
                ratio0[:] = ratio
            onto = c & (phase[todo] == 1) & anchored  # on the target: now slide to the seed's nearest point
            phase[todo[onto]] = 2
            x[todo[onto], n : 2 * n] = seeds[todo[onto]]
            c &= ~onto
            conv[todo[c]] = True
            it[todo[c]] = k
            stop = c | (k == max_iter)
            move = ~stop & ~onto
            x[todo[move], :n] = qn[move]
            todo = todo[~stop]
            if todo.size == 0:
                break
        status, message = self._status(x[:, :n], conv, pos, rot, ratio, ratio0, sign, sign0)
        return Solution(x[:, :n].copy(), status, message, it, pos, rot)

    def _converged(self, step, pos, rot) -> np.ndarray:
        ok = (step <= TOL_STEP) & (pos <= TOL_POS_MM)
        return ok & (rot <= TOL_ROT_RAD) if self.pose else ok

    def _status(self, q, conv, pos, rot, ratio, ratio0, sign, sign0):
        M, n = q.shape
        status = np.full(M, "ok", dtype=object)
        message = np.full(M, "", dtype=object)
        bad = ~conv
        sing = bad & (ratio0 < UNCONVERGED_PIVOT)  # an out-of-reach target ends stretched out: singular too
        status[bad] = "unreachable"
        message[bad] = [
            f"no solution from the seed: residual {p:.3g} mm / {np.degrees(r):.3g} deg after "
            f"{MAX_ITER} bounded steps (target outside the workspace or the seed's branch)"
            for p, r in zip(pos[bad], rot[bad] if self.pose else np.zeros(bad.sum()))
        ]
        status[sing] = "singular"
        message[sing] = [
            f"no convergence from a seed near a singularity (J Jᵀ pivot ratio {v:.2g}; residual {p:.3g} mm)"
            for v, p in zip(ratio0[sing], pos[sing])
        ]
        at = conv & (ratio < SINGULAR_PIVOT)
        status[at] = "singular"
        message[at] = [f"the solution is at a singularity (J Jᵀ pivot ratio {v:.2g})" for v in ratio[at]]
        if self.m == n:  # square: a sign change of det J means another branch than the seed's
            flip = conv & ~at & (sign != sign0)
            status[flip] = "singular"
            message[flip] = (
                "the solve crossed a singularity (det J changed sign): the solution is on "
                "another elbow/wrist branch than the seed"
            )
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        out = (status == "ok") & ((q < lo - 1e-12) | (q > hi + 1e-12)).any(1)
        status[out] = "joint-limit"
        message[out] = [_limit_message(self.model, qi, lo, hi) for qi in q[out]]
        return status, message


def _limit_message(model: RobotModel, q, lo, hi) -> str:
    j = int(np.argmax(np.maximum(lo - q, q - hi)))
    f = (lambda v: f"{math.degrees(v):.4g} deg") if model.joints[j].kind == "R" else (lambda v: f"{v:.4g} mm")
    return f"the solution needs q{j + 1} = {f(q[j])}, outside its limits [{f(lo[j])}, {f(hi[j])}]"


_FN: dict = {}


def _structure_key(model: RobotModel) -> tuple:
    """What the kernel's expression depends on: the element types and the known values."""
    return tuple((e.kind, e.mode, e.status, e.axis, e.value if not e.is_identified else None) for e in model.elements)


def _cached_fn(model: RobotModel, pose: bool) -> _Evaluator:
    key = (_structure_key(model), pose, "k")
    f = _FN.get(key)
    if f is None:
        f = _FN[key] = _Evaluator(kernel_function(model, pose))
    return f


# ---------------------------------------------------------------------------
# the compensation of a batch of targets


@dataclass
class CompensationResult:
    """What :func:`compensate` computed. ``values`` holds the columns of ``compensated.csv``.

    Attributes
    ----------
    values : pandas.DataFrame
        One row per target: pose, q1..qn (deg/mm, NaN unless ok), x_ctrl..r33_ctrl, error_before_mm,
        rot_error_before_deg, error_after_mm, rot_error_after_deg, sigma_pred_mm, status, message,
        iterations.
    T_reg : ndarray (4, 4)
        Controller frame → measurement frame (mm).
    registration_rms_mm : float
        RMS position residual of the registration over its poses.
    q_cmd : ndarray (M, n)
        Commanded joints, internal units (rad, mm), NaN unless ok.
    q_nominal : ndarray (M, n)
        What the controller would command uncompensated (its nominal IK of T_reg⁻¹·target; the joint
        targets themselves for joint and transfer targets), NaN where its IK failed.
    kind : str
        ``cartesian``, ``joint`` or ``transfer``.
    pose_targets : bool
        Whether rotations were matched (else positions only).
    notes : list of str
    """

    values: pd.DataFrame
    T_reg: np.ndarray
    registration_rms_mm: float
    q_cmd: np.ndarray
    q_nominal: np.ndarray
    kind: str
    pose_targets: bool
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> np.ndarray:
        return (self.values["status"] == "ok").to_numpy()


def columns(n: int) -> list[str]:
    """The columns of ``compensated.csv`` for an n-joint robot."""
    rc = [f"r{i}{j}_ctrl" for i in (1, 2, 3) for j in (1, 2, 3)]
    return (
        ["pose"]
        + [f"q{j + 1}" for j in range(n)]
        + ["x_ctrl", "y_ctrl", "z_ctrl"]
        + rc
        + [
            "error_before_mm",
            "rot_error_before_deg",
            "error_after_mm",
            "rot_error_after_deg",
            "sigma_pred_mm",
            "status",
            "message",
            "iterations",
        ]
    )


class Compensator:
    """Prepared compensation of one calibrated robot against the nominal model its controller runs.

    Parameters
    ----------
    cal_model : RobotModel
        Calibrated model (its values are the calibrated parameters).
    nominal_model : RobotModel
        The controller's model: same joints (kinds, order).
    tcp : sequence of 3 or 6 floats, optional
        Production tool in the last joint's frame (mm, deg); default: each model's own tool.
    covariance : (names, ndarray) , optional
        Covariance of the calibrated parameters (internal units) over ``names``; None: no sigma_pred.
    poses : ndarray (M, n), optional
        Registration poses (internal units): the calibration poses; default 1000 seeded configurations.
    """

    def __init__(
        self,
        cal_model: RobotModel,
        nominal_model: RobotModel,
        tcp: Sequence[float] | None = None,
        covariance: tuple[list[str], np.ndarray] | None = None,
        poses: np.ndarray | None = None,
    ):
        _check_compatible(cal_model, nominal_model)
        self.notes: list[str] = []
        self.cal = tcp_model(cal_model, tcp)
        self.nom = tcp_model(nominal_model, tcp)
        self.n = self.cal.n_joints
        if poses is None:
            poses = registration_poses(self.cal)
            self.notes.append(
                "T_reg over 1000 seeded configurations within the joint ranges (no calibration poses given)"
            )
        self.T_reg, self.registration_rms_mm = registration(self.cal, self.nom, np.asarray(poses, float))
        if self.registration_rms_mm > REGISTRATION_MAX_MM:
            raise ModelError(
                f"{nominal_model.source} is not the nominal model of {cal_model.source}: after the "
                f"best rigid registration their tool positions still differ by "
                f"{self.registration_rms_mm:.4g} mm RMS (> {REGISTRATION_MAX_MM:g} mm); give the "
                "model this robot's controller runs (and the same --tcp for both)"
            )
        self._solvers: dict = {}
        self.cov = None if covariance is None else _covariance_for(self.cal, *covariance)
        if tcp is not None and covariance is not None:
            self.notes.append("sigma_pred_mm: the --tcp is taken as exact (no uncertainty of the tool)")

    def solver(self, which: str, pose: bool) -> _Solver:
        key = (which, pose)
        if key not in self._solvers:
            self._solvers[key] = _Solver(self.cal if which == "cal" else self.nom, pose)
        return self._solvers[key]

    def fk(self, which: str, Q: np.ndarray) -> np.ndarray:
        """Poses (M, 4, 4) of the calibrated (``cal``) or nominal (``nom``) model; NaN rows stay NaN."""
        m = self.cal if which == "cal" else self.nom
        from .batch import pose_map

        Q = np.asarray(Q, float)
        good = np.isfinite(Q).all(1)
        if good.all():  # a view of the mapped output (column-major per pose): no copy of M × 16
            return pose_map(_kin(m).fk)(Q, m.eta_nominal)[0].reshape(-1, 4, 4).transpose(0, 2, 1)
        out = np.full((len(Q), 4, 4), np.nan)
        if good.any():
            T = pose_map(_kin(m).fk)(Q[good], m.eta_nominal)[0]
            out[good] = T.reshape(-1, 4, 4).transpose(0, 2, 1)
        return out

    def center(self) -> np.ndarray:
        lim = _limits(self.nom)
        fin = np.isfinite(lim).all(1)
        return np.where(fin, np.where(fin[:, None], lim, 0.0).mean(1), 0.0)

    def sigma_pred(self, Q: np.ndarray) -> np.ndarray:
        """√trace(J Σ Jᵀ) (mm) at each row of Q, J = ∂p/∂eta of the calibrated model; NaN without Σ."""
        M = len(Q)
        if self.cov is None:
            return np.full(M, np.nan)
        from .batch import pose_map

        out = np.full(M, np.nan)
        good = np.isfinite(Q).all(1)
        if not good.any():
            return out
        w, V = np.linalg.eigh(self.cov)
        S = V * np.sqrt(np.clip(w, 0.0, None))  # Σ = S Sᵀ
        N = self.cal.n_params
        f = pose_map(_kin(self.cal).position_jacobian)
        idx = np.flatnonzero(good)
        for a in range(0, idx.size, BLOCK):  # J is 3·N values a target: blocks keep 10⁶ targets in memory
            rows = idx[a : a + BLOCK]
            _, J = f(Q[rows], self.cal.eta_nominal)
            J = J.reshape(-1, N, 3).transpose(0, 2, 1)
            out[rows] = np.sqrt((np.einsum("mij,jk->mik", J, S) ** 2).sum((1, 2)))
        return out

    def run(
        self,
        targets: np.ndarray | None = None,
        q: np.ndarray | None = None,
        source: Compensator | None = None,
        pose: bool | None = None,
        labels: Sequence | None = None,
        max_iter: int = MAX_ITER,
    ) -> CompensationResult:
        """Compensate targets; see :func:`compensate` (here ``source`` is a prepared source model)."""
        notes = list(self.notes)
        if targets is None:
            if q is None:
                raise ValueError("give targets (Cartesian) or q (joint targets)")
            q = np.asarray(q, float)
            kind = "transfer" if source is not None else "joint"
            T = source.fk("cal", q) if source is not None else np.einsum("ij,mjk->mik", self.T_reg, self.fk("nom", q))
            if pose is None:  # a rotation the calibration did not measure is not worth matching
                pose = self.n >= 6 and self.cal.has_orientation
                if self.n >= 6 and not pose:
                    notes.append(
                        "positions only: the calibrated model has no orientation measurements "
                        "(its first line), so its tool rotation is not calibrated"
                    )
            seeds, q_before = q, q
        else:
            kind = "cartesian"
            T, has_rot = _as_poses(targets)
            if pose is None:
                pose = has_rot and self.cal.has_orientation
                if has_rot and not pose:
                    notes.append(
                        "r11..r33 of the targets not matched: the calibrated model has no orientation "
                        "measurements (its first line), so its tool rotation is not calibrated"
                    )
            T_ctrl = np.einsum("ij,mjk->mik", np.linalg.inv(self.T_reg), T)
            if q is None:
                notes.append(
                    "no seeds: each target starts from the nominal IK of T_reg⁻¹·target from the "
                    "centre of the joint ranges"
                )
                start = np.tile(self.center(), (len(T), 1))
            else:
                start = np.asarray(q, float)
            nom = self.solver("nom", pose).solve(start, T_ctrl, max_iter, anchored=q is not None)
            q_before = np.where((nom.status == "ok")[:, None], nom.q, np.nan)
            seeds = np.where(np.isfinite(q_before), q_before, start)
        sol = self.solver("cal", pose).solve(np.ascontiguousarray(seeds), T, max_iter)
        ok = sol.status == "ok"
        q_cmd = np.where(ok[:, None], sol.q, np.nan)
        values = self._table(T, q_cmd, q_before, sol, pose, labels)
        return CompensationResult(values, self.T_reg, self.registration_rms_mm, q_cmd, q_before, kind, pose, notes)

    def _table(self, T, q_cmd, q_before, sol: Solution, pose: bool, labels):
        """``compensated.csv``'s table: its float columns one Fortran-ordered block that pandas takes without
        a copy, the poses' forward kinematics block by block (at 10⁶ targets a dict of columns cost a
        200 MB consolidating copy, and each (M, 4, 4) pose array 128 MB)."""
        import pandas as pd

        from .rotations import geodesic_angle

        M, n = q_cmd.shape
        cols = columns(n)
        floats = cols[1 : cols.index("status")]  # q…, x/y/z_ctrl, r11…r33_ctrl, the errors and sigma_pred_mm
        F = np.empty((M, len(floats)), order="F")
        for j, e in enumerate(self.cal.joints):
            F[:, j] = np.degrees(q_cmd[:, j]) if e.kind == "R" else q_cmd[:, j]
        for a in range(0, M, BLOCK):
            b = min(a + BLOCK, M)
            Tb = self.fk("cal", q_before[a:b])
            F[a:b, n + 12] = np.linalg.norm(Tb[:, :3, 3] - T[a:b, :3, 3], axis=1)
            F[a:b, n + 13] = np.degrees(geodesic_angle(Tb[:, :3, :3], T[a:b, :3, :3])) if pose else np.nan
            Tc = self.fk("nom", q_cmd[a:b])
            F[a:b, n : n + 3] = Tc[:, :3, 3]
            F[a:b, n + 3 : n + 12] = Tc[:, :3, :3].reshape(b - a, 9)  # r11, r12, …, r33
        ok = sol.status == "ok"
        F[:, n + 14] = np.where(ok, sol.pos_res, np.nan)
        F[:, n + 15] = np.where(ok, np.degrees(sol.rot_res), np.nan) if pose else np.nan
        F[:, n + 16] = self.sigma_pred(q_cmd)
        df = pd.DataFrame(F, columns=floats, copy=False)
        df.insert(0, "pose", labels if labels is not None else np.arange(1, M + 1))
        df["status"] = sol.status
        df["message"] = sol.message
        df["iterations"] = sol.iterations
        return df


def _check_compatible(a: RobotModel, b: RobotModel) -> None:
    ka, kb = [e.kind for e in a.joints], [e.kind for e in b.joints]
    if ka != kb:
        raise ModelError(
            f"{a.source} and {b.source} are not the same robot: joints {''.join(ka)} vs "
            f"{''.join(kb)} (R revolute, T prismatic); give the nominal model of this robot"
        )


def _as_poses(targets) -> tuple[np.ndarray, bool]:
    """Targets (M, 3) positions or (M, 4, 4) poses → ((M, 4, 4), has_rotation)."""
    t = np.asarray(targets, float)
    if t.ndim == 2 and t.shape[1] == 3:
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, 3] = t
        return T, False
    if t.ndim == 3 and t.shape[1:] == (4, 4):
        return t, True
    raise ValueError(f"targets: expected (M, 3) positions or (M, 4, 4) poses, got shape {t.shape}")


def compensate(
    cal_model: RobotModel,
    nominal_model: RobotModel,
    targets=None,
    q=None,
    *,
    source: RobotModel | None = None,
    tcp: Sequence[float] | None = None,
    covariance: tuple[list[str], np.ndarray] | None = None,
    poses: np.ndarray | None = None,
    pose: bool | None = None,
    labels: Sequence | None = None,
) -> CompensationResult:
    """Joint commands for the calibrated robot, computed for a controller that knows the nominal model.

    Parameters
    ----------
    cal_model, nominal_model : RobotModel
        The calibrated robot and the model its controller believes in.
    targets : ndarray (M, 3) or (M, 4, 4), optional
        Cartesian targets in the measurement frame (mm); then ``q`` (M, n), if given, are the seeds.
    q : ndarray (M, n), optional
        Without ``targets``: joint targets (internal units), whose intended pose is T_reg·FK_nom(q), or with
        ``source`` the joints taught on robot A, whose intended pose is FK_A(q).
    source : RobotModel, optional
        Calibrated model of robot A (program transfer A → ``cal_model``).
    tcp : 3 or 6 floats, optional
        Production tool in the last joint's frame (mm, deg).
    covariance : (names, ndarray), optional
        Parameter covariance of ``cal_model`` (internal units), e.g. from :func:`read_covariance_csv`.
    poses : ndarray (M, n), optional
        Registration poses (the calibration poses); default 1000 seeded configurations.
    pose : bool, optional
        Match rotations too; default: when the targets have rotations (joint targets: n ≥ 6 joints).
    labels : sequence, optional
        The ``pose`` column.

    Returns
    -------
    CompensationResult
    """
    comp = Compensator(cal_model, nominal_model, tcp, covariance, poses)
    src = None
    if source is not None:
        _check_compatible(cal_model, source)
        src = Compensator(source, nominal_model, tcp, None, poses)
    return comp.run(targets, q, src, pose, labels)


# ---------------------------------------------------------------------------
# covariance.csv (written by calibrate, read by compensate)


def _covariance_for(model: RobotModel, names: list[str], C: np.ndarray) -> np.ndarray:
    """Σ over ``model.names`` (internal units): the entries of ``names``; zero for parameters not in it."""
    idx = {nm: i for i, nm in enumerate(names)}
    N = model.n_params
    out = np.zeros((N, N))
    pos = [(a, idx[nm]) for a, nm in enumerate(model.names) if nm in idx]
    for a, i in pos:
        for b, j in pos:
            out[a, b] = C[i, j]
    return np.nan_to_num(out)


def covariance_table(result, model: RobotModel):
    """The free parameters' covariance in file units (deg², deg·mm, mm²): name, unit, then one column per name."""

    C = result.covariance
    free = [nm for nm in C.index if np.isfinite(C.loc[nm, nm])]
    unit = {e.name: e.unit for e in model.parameters}
    df = C.loc[free, free].reset_index(drop=True)
    df.insert(0, "unit", [unit.get(nm, "") for nm in free])
    df.insert(0, "name", free)
    return df


def covariance_files(model: RobotModel, results) -> dict[str, str]:
    """``covariance.csv`` (one method) or ``covariance_<label>.csv`` beside each ``model_<label>.txt``.

    For ``calibrate``: the covariance of the free parameters of every converged result, file units.
    """
    import re

    out = {}
    for r in results:
        if not r.success or r.uncertainty is None:
            continue
        name = "covariance.csv" if len(results) == 1 else f"covariance_{re.sub(r'[^A-Za-z0-9.-]+', '_', r.label)}.csv"
        out[name] = covariance_table(r, model).to_csv(index=False, float_format="%.17g")
    return out


def read_covariance_csv(path: str | os.PathLike, model: RobotModel) -> tuple[list[str], np.ndarray]:
    """``(names, Σ)`` in internal units from a ``covariance.csv``; ValueError naming the file and the fix."""
    from .model import cell_float, read_text_file

    text = read_text_file(path, "covariance file")
    rows = [ln.split(",") for ln in text.splitlines() if ln.strip()]
    if not rows or rows[0][:2] != ["name", "unit"]:
        raise ValueError(
            f"{path}:1: not a covariance.csv (its header must start 'name,unit'); "
            "use the covariance.csv that 'casadical calibrate' writes"
        )
    names = rows[0][2:]
    if len(rows) - 1 != len(names) or [r[0] for r in rows[1:]] != names:
        raise ValueError(f"{path}: the rows must list the same names as the header columns, in order")
    known = {e.name: e for e in model.parameters}
    missing = [nm for nm in names if nm not in known]
    if missing:
        raise ValueError(
            f"{path}: {', '.join(missing[:3])} not parameters of {model.source}; "
            "use the covariance.csv written with this model"
        )
    C = np.empty((len(names), len(names)))
    for i, r in enumerate(rows[1:]):
        if len(r) != len(names) + 2:
            raise ValueError(f"{path}:{i + 2}: expected {len(names) + 2} cells, got {len(r)}")
        for j, cell in enumerate(r[2:]):
            C[i, j] = cell_float(cell, f"{path}:{i + 2}, column {names[j]}", ValueError)
    f = np.array([math.pi / 180.0 if known[nm].kind == "R" else 1.0 for nm in names])
    return names, C * np.outer(f, f)

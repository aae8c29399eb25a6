"""Symbolic kinematics in CasADi SX: forward solution and the R·t = P factorisation.

The factorisation of eq. 4.1–4.2 is built *structurally*: walking the chain
from base to tool we keep the rotation product so far, ``Rot``. An identified
translation along axis a contributes the column ``Rot · e_a`` to R, a known
translation its vector ``Rot · e_a · value`` to c, and a prismatic joint its
vector ``Rot · e_a · q`` to c. Hence ``p = R(r, q) · t + c(r, q)`` with R and c
functions of the rotational parameters r and the joints q only: r never
multiplies t, by construction.

All inputs are in internal units: radians for rotations, millimetres for
lengths.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from .model import SETUP_GROUP, RobotModel
from .rotations import so3_log_sx

__all__ = ["Kinematics", "rotation_matrix", "pose_error_vector", "SETUP_GROUP", "off_chain"]


def _exact_trig(deg: float) -> tuple[float, float] | None:
    """cos/sin of a multiple of 90° exactly (keeps orthogonal rotations exact and sparse)."""
    k = deg / 90.0
    if abs(k - round(k)) < 1e-12:
        return [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(round(k)) % 4]
    return None


def rotation_matrix(axis: int, c, s):
    """Elementary rotation (appendix A) from cos/sin values (SX or float)."""
    if axis == 0:
        rows = [[1, 0, 0], [0, c, -s], [0, s, c]]
    elif axis == 1:
        rows = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    else:
        rows = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


def off_chain(e, skip: frozenset[str] = frozenset()) -> bool:
    """True for an element the chain walk passes over: a setup parameter or one of the groups ``skip``."""
    return e.group.startswith(SETUP_GROUP) or e.group in skip


def _walk(model: RobotModel, q, r, trig=None, visit=None, skip: frozenset[str] = frozenset()):
    """Walk the chain. Returns (Rot, Rcols, c): p = Rcols @ t + c.

    Elements off the chain (:func:`off_chain`: setup parameters, groups ``setup.*``, and the
    groups in ``skip``, e.g. the other tool blocks of a model with several targets) keep their
    place in r and t but act on nothing: zero columns of R and of ∂/∂r.

    ``q``, ``r`` are SX vectors. If ``trig = (cq, sq, cr, sr)`` is given, the
    cosines and sines of the joints and rotational parameters are taken from
    it instead of being formed from q and r (kernels that get them
    precomputed); q is then used only for prismatic joints. ``visit``, if
    given, is called in chain order with ``("r", j, Rot[:, a])`` before each
    identified rotation r_j (its axis in base coordinates) and with
    ``("t", k, Rot[:, a], v)`` for each translation (k its index in t or
    None; v the vector it adds to c, None for an identified one).
    """
    Rot = ca.SX.eye(3)
    cols = []
    c = ca.SX.zeros(3, 1)
    ir = it = iq = 0
    for e in model.elements:
        a = e.axis_index
        if off_chain(e, skip):
            if e.is_identified and not e.is_active:
                if e.kind == "R":
                    ir += 1
                else:
                    cols.append(ca.SX.zeros(3, 1))
                    it += 1
            continue
        if e.kind == "R":
            if e.is_active:
                cs = (trig[0][iq], trig[1][iq]) if trig else (ca.cos(q[iq]), ca.sin(q[iq]))
                iq += 1
                Rot = ca.mtimes(Rot, rotation_matrix(a, *cs))
            elif e.is_identified:
                cs = (trig[2][ir], trig[3][ir]) if trig else (ca.cos(r[ir]), ca.sin(r[ir]))
                if visit:
                    visit("r", ir, Rot[:, a])
                ir += 1
                Rot = ca.mtimes(Rot, rotation_matrix(a, *cs))
            else:
                ex = _exact_trig(e.value)
                cs = ex if ex is not None else (math.cos(e.internal_value), math.sin(e.internal_value))
                Rot = ca.mtimes(Rot, rotation_matrix(a, *cs))
        else:
            col = Rot[:, a]
            v = None
            if e.is_active:
                v = col * q[iq]
                c = c + v
                iq += 1
            elif e.is_identified:
                cols.append(col)
                it += 1
            else:
                v = col * e.value
                c = c + v
            if visit:
                visit("t", it - 1 if v is None else None, col, v)
    Rcols = ca.horzcat(*cols) if cols else ca.SX.zeros(3, 0)
    return Rot, Rcols, c


def pose_error_vector(T_c, T_m):
    """Error of eq. 2.6: ``T_c⁻¹ T_m − I`` → (dx, dy, dz, δφx, δφy, δφz).

    The rotational part is the skew-symmetric part of the 3×3 block (the
    average of its two estimates), which is robust to slightly
    non-orthonormal measured rotations.
    """
    Rc = T_c[:3, :3]
    pc = T_c[:3, 3]
    Rm = T_m[:3, :3]
    pm = T_m[:3, 3]
    D = ca.mtimes(Rc.T, Rm) - ca.SX.eye(3) if isinstance(T_c, ca.SX) else Rc.T @ Rm - np.eye(3)
    d = ca.mtimes(Rc.T, pm - pc) if isinstance(T_c, ca.SX) else Rc.T @ (pm - pc)
    phi = [(D[2, 1] - D[1, 2]) / 2, (D[0, 2] - D[2, 0]) / 2, (D[1, 0] - D[0, 1]) / 2]
    if isinstance(T_c, ca.SX):
        return ca.vertcat(d, *phi)
    return np.concatenate([np.ravel(d), phi])


class Kinematics:
    """Named CasADi Functions for one robot model.

    Attributes
    ----------
    fk : casadi.Function
        ``fk(q, eta) → T`` (4×4, mm).
    position : casadi.Function
        ``position(q, eta) → p`` (3).
    position_jacobian : casadi.Function
        ``position_jacobian(q, eta) → (p, ∂p/∂eta)`` (3, 3×N).
    rc : casadi.Function
        ``rc(r, q) → (R, c)``: the factorisation ``p = R t + c`` (3×N_T, 3).
    drc : casadi.Function
        ``drc(r, t, q) → ∂(R t + c)/∂r`` (3×N_R), exact by AD.
    pose_error : casadi.Function
        ``pose_error(q, eta, Tm) → e`` (6), eq. 2.6, and
        ``pose_error_jacobian(q, eta, Tm) → (e, ∂e/∂eta)``.
    """

    def __init__(self, model: RobotModel, skip: tuple[str, ...] | frozenset[str] = ()):
        self.skip = frozenset(skip)
        tools = [g for g in model.tool_groups if g not in self.skip]
        if len(tools) > 1:
            model.require_single_tool("the kinematics and solvers (Kinematics(model, skip=other tool blocks))")
        self.model = model
        n, N, NR, NT = model.n_joints, model.n_params, model.n_rot, model.n_trans
        q = ca.SX.sym("q", n)
        eta = ca.SX.sym("eta", N)
        r = ca.SX.sym("r", NR)
        t = ca.SX.sym("t", NT)
        Tm = ca.SX.sym("Tm", 4, 4)

        # factorised form in (r, t)
        Rot_r, R, c = _walk(model, q, r, skip=self.skip)
        p_rt = ca.mtimes(R, t) + c
        self.rc = ca.Function("rc", [r, q], [R, c], ["r", "q"], ["R", "c"])
        self.drc = ca.Function("drc", [r, t, q], [ca.jacobian(p_rt, r)], ["r", "t", "q"], ["dp_dr"])
        self.p_rt = ca.Function("p_rt", [r, t, q], [p_rt], ["r", "t", "q"], ["p"])

        # the same expressions in eta (eta = [r; t] scattered in chain order)
        r_of_eta = eta[list(model.rot_index)] if NR else ca.SX.zeros(0, 1)
        t_of_eta = eta[list(model.trans_index)] if NT else ca.SX.zeros(0, 1)
        Rot, Re, ce = _walk(model, q, r_of_eta, skip=self.skip)
        p = ca.mtimes(Re, t_of_eta) + ce
        T = ca.vertcat(ca.horzcat(Rot, p), ca.horzcat(ca.SX.zeros(1, 3), ca.SX.ones(1, 1)))
        self.fk = ca.Function("fk", [q, eta], [T], ["q", "eta"], ["T"])
        self.position = ca.Function("position", [q, eta], [p], ["q", "eta"], ["p"])
        self.position_jacobian = ca.Function(
            "position_jacobian", [q, eta], [p, ca.jacobian(p, eta)], ["q", "eta"], ["p", "J"]
        )
        e6 = pose_error_vector(T, Tm)
        self.pose_error = ca.Function("pose_error", [q, eta, Tm], [e6], ["q", "eta", "Tm"], ["e"])
        self.pose_error_jacobian = ca.Function(
            "pose_error_jacobian", [q, eta, Tm], [e6, ca.jacobian(e6, eta)], ["q", "eta", "Tm"], ["e", "J"]
        )
        self._maps: dict[tuple[str, int], ca.Function] = {}
        self._buffers: dict[int, Any] = {}  # pose count → NativeFunction of the densified Jacobian map
        self._rot_sym = (q, eta, r, Rot, Rot_r)  # for the rotation-log Functions, built on first use
        self._rot_fns: dict[str, ca.Function] = {}

    def rot_log_function(self, wrt: str = "eta", jacobian: bool = True) -> ca.Function:
        """Rotation residual ``φ = log(R_predᵀ R_m)`` (3, rad) and optionally ``∂φ/∂wrt``.

        ``wrt='eta'``: ``rot_log(q, eta, Rm)``; ``wrt='r'``: ``rot_log_r(r, q, Rm)``
        (the factorised parameters: φ depends on r only, never on t).
        Built on first use (most problems have no orientation data).
        """
        key = f"{wrt}{int(jacobian)}"
        f = self._rot_fns.get(key)
        if f is None:
            q, eta, r, Rot, Rot_r = self._rot_sym
            Rm = ca.SX.sym("Rm", 3, 3)
            x, R = (eta, Rot) if wrt == "eta" else (r, Rot_r)
            phi = so3_log_sx(R, Rm)
            outs, onames = ([phi, ca.jacobian(phi, x)], ["phi", "J"]) if jacobian else ([phi], ["phi"])
            name = "rot_log" if wrt == "eta" else "rot_log_r"
            ins, inames = ([q, eta, Rm], ["q", "eta", "Rm"]) if wrt == "eta" else ([r, q, Rm], ["r", "q", "Rm"])
            f = ca.Function(name + ("_jac" if jacobian else ""), ins, outs, inames, onames)
            self._rot_fns[key] = f
        return f

    def rot_log_batch(self, x, Q, Rm, wrt: str = "eta") -> tuple[np.ndarray, np.ndarray]:
        """Stacked rotation residuals (3M,) rad and their Jacobian (3M × len(x)).

        ``x`` is eta (``wrt='eta'``) or r (``wrt='r'``); ``Rm`` (M, 3, 3) the measured rotations.
        """
        Qt = self._q(Q)
        M = Qt.shape[1]
        key = (f"rot_log_{wrt}", M)
        fmap = self._maps.get(key)
        if fmap is None:
            fmap = self.rot_log_function(wrt).map(M)
            self._maps[key] = fmap
        Rm_h = np.asarray(Rm, float).transpose(1, 0, 2).reshape(3, 3 * M)
        x = np.asarray(x, float)
        phi, J = fmap(Qt, x, Rm_h) if wrt == "eta" else fmap(x, Qt, Rm_h)
        return phi.full().T.ravel(), _stack_blocks(J.full(), M, x.size)

    # --- batched numeric evaluation --------------------------------------
    def mapped(self, name: str, M: int) -> ca.Function:
        """``getattr(self, name).map(M)``, cached."""
        key = (name, M)
        f = self._maps.get(key)
        if f is None:
            f = getattr(self, name).map(M)
            self._maps[key] = f
        return f

    def position_jacobian_dense(self) -> ca.Function:
        """:attr:`position_jacobian` with J densified, (q, η) → (p 3, J 3 × N), cached: a ``Function.buffer()``
        call, or a map with η one input for all poses, needs dense outputs (the fit statistics' J)."""
        key = ("position_jacobian_dense", 1)
        f = self._maps.get(key)
        if f is None:
            pj = self.position_jacobian
            q, e = ca.SX.sym("q", pj.size1_in(0)), ca.SX.sym("eta", pj.size1_in(1))
            p, J = pj(q, e)
            f = ca.Function("position_jacobian_dense", [q, e], [p, ca.densify(J)])
            self._maps[key] = f
        return f

    def _q(self, Q: np.ndarray) -> np.ndarray:
        """Q (M, n) as n × M; a clear error, not CasADi's ("Degenerate map operation"), for a wrong shape."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        n = self.model.n_joints
        if Q.ndim != 2 or Q.shape[1] != n or Q.shape[0] == 0:
            raise ValueError(
                f"Q must have shape (M, {n}) with M ≥ 1 (joint values of {self.model.source}, "
                f"internal units), got shape {Q.shape}"
            )
        return Q.T  # n × M

    def _vec(self, x, size: int, what: str) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.size != size or (a.ndim > 1 and max(a.shape) != size):
            raise ValueError(f"{what} must have {size} values for {self.model.source}, got shape {a.shape}")
        return a.ravel()

    def fk_batch(self, eta, Q) -> np.ndarray:
        """Poses (M, 4, 4) for joint values Q (M, n) in internal units."""
        Qt = self._q(Q)
        M = Qt.shape[1]
        out = self.mapped("fk", M)(Qt, self._vec(eta, self.model.n_params, "eta")).full()  # 4 × 4M
        return out.reshape(4, M, 4).transpose(1, 0, 2)

    def positions(self, eta, Q) -> np.ndarray:
        """Tool positions (M, 3) in mm."""
        Q = self._q(Q).T
        eta = self._vec(eta, self.model.n_params, "eta")
        if Q.shape[0] > 256:  # compiled fixed-size chunks: linear in M (map(M) is not)
            from .batch import pose_map

            return pose_map(self.position)(Q, eta)[0]
        return self.mapped("position", Q.shape[0])(Q.T, eta).full().T

    def jacobian_batch(self, eta, Q) -> tuple[np.ndarray, np.ndarray]:
        """Stacked positions (3M,) and position Jacobian J (3M × N), eq. 2.10/2.12.

        Up to 256 poses through a ``Function.buffer()`` call of the densified map, η one input for all
        poses (``Function.__call__``'s DM conversions were 138 µs of 182 for the PUMA's 24 poses; a fleet
        robot's rank decisions make eight such calls): the same expressions, the same numbers
        (:meth:`jacobian_call`, tests/test_fit_quality_fast.py).
        """
        Qt = self._q(Q)
        M = Qt.shape[1]
        if not 0 < M <= 256:
            return self.jacobian_call(eta, Q)
        N = self.model.n_params
        nf = self._buffers.get(M)
        if nf is None:
            from .compile import NativeFunction

            f = self.position_jacobian_dense().map(f"position_jacobian_b{M}", "serial", M, [1], [])
            nf = self._buffers[M] = NativeFunction(f)
        p, J = nf.raw(np.ascontiguousarray(Qt.T), self._vec(eta, N, "eta"))  # (column-major: 3 × M, 3 × N·M)
        return p.copy(), J.reshape(M, N, 3).transpose(0, 2, 1).reshape(3 * M, N)

    def jacobian_call(self, eta, Q) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`jacobian_batch` through ``Function.__call__`` of ``position_jacobian.map(M)``."""
        Qt = self._q(Q)
        M = Qt.shape[1]
        p, J = self.mapped("position_jacobian", M)(Qt, self._vec(eta, self.model.n_params, "eta"))
        N = self.model.n_params
        return p.full().T.ravel(), _stack_blocks(J.full(), M, N)

    def rc_batch(self, r, Q) -> tuple[np.ndarray, np.ndarray]:
        """R_B (3M × N_T) and c_B (3M,) of eq. 4.3 (with known translations in c)."""
        Qt = self._q(Q)
        M = Qt.shape[1]
        R, c = self.mapped("rc", M)(self._vec(r, self.model.n_rot, "r (the rotation parameters)"), Qt)
        return _stack_blocks(R.full(), M, self.model.n_trans), c.full().T.ravel()

    def drc_batch(self, r, t, Q) -> np.ndarray:
        """∂(R_B t + c_B)/∂r (3M × N_R)."""
        Qt = self._q(Q)
        M = Qt.shape[1]
        D = self.mapped("drc", M)(
            self._vec(r, self.model.n_rot, "r (the rotation parameters)"),
            self._vec(t, self.model.n_trans, "t (the translation parameters)"),
            Qt,
        )
        return _stack_blocks(D.full(), M, self.model.n_rot)

    def pose_errors(self, eta, Q, Tm) -> tuple[np.ndarray, np.ndarray]:
        """Stacked 6-row errors of eq. 2.6 (6M,) and their Jacobian (6M × N).

        ``Tm`` has shape (M, 4, 4).
        """
        Qt = self._q(Q)
        M = Qt.shape[1]
        Tm_h = np.asarray(Tm, float).transpose(1, 0, 2).reshape(4, 4 * M)
        e, J = self.mapped("pose_error_jacobian", M)(Qt, self._vec(eta, self.model.n_params, "eta"), Tm_h)
        return e.full().T.ravel(), _stack_blocks(J.full(), M, self.model.n_params)


def _stack_blocks(A: np.ndarray, M: int, ncol: int) -> np.ndarray:
    """Horizontally mapped blocks (rows × ncol·M) → vertically stacked (rows·M × ncol)."""
    rows = A.shape[0]
    if ncol == 0:
        return np.zeros((rows * M, 0))
    return A.reshape(rows, M, ncol).transpose(1, 0, 2).reshape(rows * M, ncol)

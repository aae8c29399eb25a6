"""The Gram evaluator: two-step and variable-projection normal equations from small Gram matrices.

Every quantity an iteration needs is a sum over poses of small products:

* pass A at r:      G_RR = Σ RᵢᵀRᵢ, g_Ry = Σ Rᵢᵀyᵢ, Σ yᵢᵀyᵢ        (yᵢ = pᵢ − cᵢ)
  → t = G_RR⁻¹ g_Ry                                              (eq. 4.3)
* pass B at (r, t): Σ DᵢᵀDᵢ, Σ RᵢᵀDᵢ, Σ Dᵢᵀeᵢ, Σ Rᵢᵀeᵢ, Σ eᵢᵀeᵢ and
  (for Golub–Pereyra) Σ (∂Rᵢ/∂r)ᵀeᵢ                               (eᵢ = yᵢ − Rᵢ t)
  → J_pᵀJ_p = ΣDᵀD − (ΣRᵀD)ᵀ G_RR⁻¹ (ΣRᵀD),  J_pᵀρ = ΣDᵀe − (ΣRᵀD)ᵀ G_RR⁻¹ ΣRᵀe.

So memory is independent of the number of poses M. The normal equations
are safe here because the separable matrices are well conditioned (cond R_B
≈ 8, so cond(G_RR) ≈ 64; cond J_p ≈ 10³), which is exactly the thesis's
point — the standard method's J (10⁵–10⁹) would lose everything.

The per-pose kernels are CasADi Functions mapped over a chunk with
``reduce_out`` and compiled to native code where a compiler is present; for
large M the chunks are spread over the machine's cores with forked workers.

Every kernel takes one weight per pose (1 for data, 0 for padding): the
weights wᵢ = ωᵢ/σᵢ² of pose-weighted rows (:mod:`.weighted`) are an
argument of the passes, so weighted and unweighted fits share the kernels.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from typing import TYPE_CHECKING, ClassVar

import casadi as ca
import numpy as np

from ..compile import NativeFunction
from ..identifiability import NEAR_RTOL
from ..kinematics import _walk
from .gram_blocks import gram_blocks
from .hat import studentize_function
from .linalg import all_finite, optimality_gram
from .sx_linalg import chol_solve, cholesky, projection

if TYPE_CHECKING:  # duck-typed: the evaluators sit below the solvers
    from ..problem import Prepared

__all__ = [
    "GramEvaluator",
    "GramKernels",
    "GramPoint",
    "gram_at",
    "gram_conditioning",
    "joint_features",
    "kernels_for",
    "positions_jacobian",
    "studentized_residuals",
]

_KERNELS: dict = {}
_WORK: dict = {}  # data shared with forked workers


#: poses per call of the small kernels (and the padding unit of the fused iteration)
SMALL = 8
#: poses per call between SMALL and ``chunk`` (fewer Python-level calls for a few thousand poses)
MID = 256
#: the fused one-call iteration is compiled for these pose capacities (multiples of SMALL)
FUSED_CAPACITIES = tuple(range(SMALL, 65, SMALL))


class GramKernels:
    """Chunked evaluators of the pass-A and pass-B sums for one model.

    One shared library per model (and Jacobian kind) serves every number of
    poses: maps over ``chunk`` poses (the bulk) and over :data:`SMALL`
    poses (the rest, the last call padded with zero-weight poses), and the
    fused iteration (:meth:`fused`) for up to 64 poses.
    """

    def __init__(self, kin, chunk: int = 4096, compile: bool = True, golub_pereyra: bool = False):
        fm = kin.model
        self.NR, self.NT, self.n = fm.n_rot, fm.n_trans, fm.n_joints
        self.chunk = int(chunk)
        self.gp = golub_pereyra
        self._nB = 6 if golub_pereyra else 5
        sizes = sorted({SMALL, MID, self.chunk}) if self.chunk > MID else sorted({SMALL, self.chunk})
        self.sizes = sizes[::-1]
        self._kin = kin
        self._stacked: tuple | None = None  # the fused iteration's per-pose Functions (_stacked_pose_functions)
        self.N = kin.position_jacobian.size1_in(1)  # the full model's parameters (the fit statistics' J)
        names = self._names(sizes)
        from ..compile import KernelGroup, kernel_calls

        # one library for the chunked passes (compiled before use), one per fused capacity (a cold one is
        # compiled in the background while the first small solve runs on CasADi's virtual machine)
        # (the position Jacobian for the fit statistics at a small fit's solution shares its fused library;
        # -O3, no fast-math, so the same numbers: PUMA varpro 0.93 -> 0.89 ms, two-step 0.68 -> 0.67 ms,
        # scripts/bench_small_solve.py, 3 runs each; the C loops vectorised at -O3 only: 11.8 against 14.0 µs
        # a call at -O2; no contraction into FMA, which gcc does by default where the CPU has it (not
        # x86-64's baseline): the library computes the bits of the VM that serves a cold cache)
        groups = {
            "maps": KernelGroup(tuple(k for k in names if k[0] not in "FJS")),
            **{
                f"F{F}": KernelGroup((f"F{F}", f"J{F}", f"S{F}"), flags=("-O3", "-ffp-contract=off"), background=True)
                for F in FUSED_CAPACITIES
            },
        }
        self._compile = compile
        calls = kernel_calls(
            "gram_gp" if golub_pereyra else "gram",
            _kernel_key(fm, self.chunk),
            names,
            groups,
            lambda keys: self._build(fm, sizes, keys),
            enable=compile,
        )
        self.native = calls.native  # compiled (now or, for a cold fused capacity, in the background)
        self._calls = calls
        self._fused = {F: f"F{F}" for F in FUSED_CAPACITIES}  # fused(M) looks its call up in self._calls
        self._ones = {C: np.ones((1, C)) for C in sizes}

    def _names(self, sizes) -> dict[str, str]:
        """Call key → Function name: ``A<C>``/``B<C>`` the pass maps, ``F<F>`` the fused iterations."""
        b = "gram_bg" if self.gp else "gram_b"
        out = {}
        for C in sizes:
            out[f"A{C}"], out[f"B{C}"] = f"gram_a_{C}", f"{b}_{C}"
        out.update({f"F{F}": f"gram_fused{'_gp' if self.gp else ''}_{F}" for F in FUSED_CAPACITIES})
        out.update({f"J{F}": f"position_jacobian_{F}" for F in FUSED_CAPACITIES})
        out.update({f"S{F}": f"studentize_{self.N}_{F}" for F in FUSED_CAPACITIES})
        return out

    def _build(self, fm, sizes, keys=None) -> dict:
        """The kernels as CasADi Functions, keyed as :meth:`_names` (only ``keys`` if given)."""
        out = {}
        if keys is None or any(k[0] not in "FJS" for k in keys):  # a 4096-map: 0.17 s
            fA, fB = self._pose_functions(fm, self.gp)
            for C in sizes:
                out[f"A{C}"] = fA.map(f"gram_a_{C}", "serial", C, [0], [0, 1, 2])
                out[f"B{C}"] = fB.map(f"{fB.name()}_{C}", "serial", C, [0, 1], list(range(self._nB)))
        out.update({f"F{F}": self._fused_function(F) for F in FUSED_CAPACITIES if keys is None or f"F{F}" in keys})
        out.update({f"J{F}": self._jacobian_function(F) for F in FUSED_CAPACITIES if keys is None or f"J{F}" in keys})
        out.update(
            {f"S{F}": studentize_function(self.N, F) for F in FUSED_CAPACITIES if keys is None or f"S{F}" in keys}
        )
        return out if keys is None else {k: out[k] for k in keys}

    def _jacobian_function(self, F: int) -> ca.Function:
        """Positions and position Jacobian of F poses (:attr:`Kinematics.position_jacobian`, densified, mapped
        with η one input for all poses): (Q n × F, η) → (p 3 × F, J 3 × N·F)."""
        return self._kin.position_jacobian_dense().map(f"position_jacobian_{F}", "serial", F, [1], [])

    def small_call(self, kind: str, M: int) -> NativeFunction | None:
        """The compiled kernel of the fit statistics beside the fused iteration for M poses (padded to a
        multiple of SMALL): ``kind`` "J" (:meth:`_jacobian_function`) or "S" (:func:`.hat.studentize_function`).
        None if M > 64 or it is not compiled (yet): on CasADi's virtual machine a buffer of the densified map
        is faster (:meth:`casadical.kinematics.Kinematics.jacobian_batch`), and numpy than the VM."""
        F = -(-M // SMALL) * SMALL
        if F not in self._fused:
            return None
        call = self._calls[f"{kind}{F}"]
        return call if isinstance(call, NativeFunction) else None

    @staticmethod
    def _pose_functions(fm, golub_pereyra: bool):
        """Per-pose pass-A and pass-B sums as SX Functions of (cos/sin r, [t], features, p, w)."""
        NR, NT = fm.n_rot, fm.n_trans
        cs, t, x, p, w, q, trig = _pose_symbols(fm)
        _, R, c = _walk(fm, q, None, trig)
        y = p - c
        # the weight enters as √w on the factors (w is 1, or 0 for padding poses: the same numbers
        # as w·(product), a few dozen multiplications per pose instead of one per output entry)
        sw = ca.sqrt(w)
        Rw, yw = sw * R, sw * y
        fA = ca.Function("gram_a", [cs, x, p, w], [ca.triu(ca.mtimes(Rw.T, Rw)), ca.mtimes(Rw.T, yw), ca.dot(yw, yw)])
        # pass B walks the chain once for R, c (the same operations as _walk) and D
        R, c, D, zs, before = _rotation_derivatives(fm, q, trig, t)
        Rw = sw * R
        e = p - c - ca.mtimes(R, t)
        Dw, ew = sw * D, sw * e
        outs = [
            ca.triu(ca.mtimes(Dw.T, Dw)),
            ca.mtimes(Rw.T, Dw),
            ca.mtimes(Dw.T, ew),
            ca.mtimes(Rw.T, ew),
            ca.dot(ew, ew),
        ]
        if golub_pereyra:  # Σ w (∂R/∂r_j)ᵀ e, e held fixed: G[k, j] = z_j · (R[:, k] × e) (see _rotation_derivatives)
            G = ca.SX.zeros(NT, NR)
            for k, js in enumerate(before):
                if js:
                    u = ca.cross(Rw[:, k], ew)
                    for j in js:
                        G[k, j] = ca.dot(zs[j], u)
            outs.append(G)
        fB = ca.Function("gram_bg" if golub_pereyra else "gram_b", [cs, t, x, p, w], outs)
        return fA, fB

    @staticmethod
    def _stacked_pose_functions(fm, golub_pereyra: bool):
        """Per-pose factors of the fused iteration, one column per coordinate (x, y, z), for
        :func:`.gram_blocks.gram_blocks`: pass A (cs, x, p, w) → [R | y]ᵀ, (N_T+1) × 3; pass B
        (cs, t, x, p, w) → [D | e | R (| W)]ᵀ with W_j = e × z_j (Σ RᵀW masked by the rotations before each
        translation is the Golub–Pereyra Σ (∂R/∂r)ᵀe), all weighted by √w; and the mask."""
        NR, NT = fm.n_rot, fm.n_trans
        cs, t, x, p, w, q, trig = _pose_symbols(fm)
        sw = ca.sqrt(w)
        _, R, c = _walk(fm, q, None, trig)
        sA = ca.Function("stack_a", [cs, x, p, w], [ca.horzcat(sw * R, sw * (p - c)).T])
        R, c, D, zs, before = _rotation_derivatives(fm, q, trig, t)
        ew = sw * (p - c - ca.mtimes(R, t))
        cols = [sw * D, ew, sw * R]
        if golub_pereyra:
            cols.append(ca.horzcat(*[ca.cross(ew, z) for z in zs]) if zs else ca.SX.zeros(3, 0))
        sB = ca.Function("stack_bg" if golub_pereyra else "stack_b", [cs, t, x, p, w], [ca.horzcat(*cols).T])
        mask = np.zeros((NT, NR))
        for k, js in enumerate(before):
            mask[k, js] = 1.0
        return sA, sB, mask

    def _fused_function(self, F: int) -> ca.Function:
        """One call per iteration for up to F poses: r → (JᵀJ, Jᵀρ, ½Σeᵀe, t, Δr, the scalars of :func:`_aux`).

        Pass A, the solve for t (Cholesky of G_RR), pass B, the projection onto the normal
        equations of J_p (plus the Golub–Pereyra term if the kernels have
        it) and the Gauss–Newton step with the damping of
        :func:`_damped_solve` (10⁻¹⁰ of the largest diagonal entry; by Cholesky,
        NaN where even the damped JᵀJ is not positive definite: numpy's solve then), all in
        generated code: the per-call overhead of small numpy linear algebra
        is most of a small solve's time otherwise. The per-pose factors are
        stacked and their sums over poses formed by the C loop of
        :mod:`.gram_blocks` (not by the chunked passes' per-pose sums of
        :meth:`_pose_functions`: their scalar code was ~70 % of the kernel's
        time).
        """
        NR, NT = self.NR, self.NT
        if self._stacked is None:  # one symbolic build for every capacity
            self._stacked = self._stacked_pose_functions(self._kin.model, self.gp)
        sA, sB, mask = self._stacked
        A = sA.map(f"stack_a_f{F}", "serial", F, [0], [])
        B = sB.map(f"{sB.name()}_f{F}", "serial", F, [0, 1], [])
        nA, nB = NT + 1, sB.size1_out(0)
        gA = gram_blocks(nA, F, ((0, nA, 0, nA),))
        De, Rs = (0, NR + 1), (NR + 1, NR + 1 + NT)  # the D and e rows of pass B's stack, then R's
        gp = self.gp and NR > 0  # (no rotation parameters: no Golub–Pereyra term)
        gB = gram_blocks(nB, F, ((*De, *De), (*Rs, *De)) + (((*Rs, nB - NR, nB),) if gp else ()))
        r = ca.MX.sym("r", NR)
        X = ca.MX.sym("X", 3 * self.n, F)
        P = ca.MX.sym("P", 3, F)
        W = ca.MX.sym("W", 1, F)
        cs = ca.vertcat(ca.cos(r), ca.sin(r))
        GA = gA(A(cs, X, P, W))
        U = cholesky(NT)(GA[:NT, :NT])  # G_RR = UᵀU, factorised once for its three solves
        t = chol_solve(NT, 1)(U, GA[:NT, NT])
        outs = gB(B(cs, t, X, P, W))
        JtJ, Jtr = projection(NT, NR, gp)(U, *outs, *([ca.DM(mask)] if gp else []))
        ee = outs[0][NR, NR]
        lam = 1e-10 * ca.mmax(ca.diag(JtJ))  # (not positive definite even so: NaNs, and GramPoint's numpy solve)
        dr = chol_solve(NR, 1)(cholesky(NR)(JtJ + lam * ca.MX.eye(NR)), Jtr)
        return ca.Function(
            f"gram_fused{'_gp' if self.gp else ''}_{F}", [r, X, P, W], [JtJ, Jtr, 0.5 * ee, t, dr, _aux(JtJ, Jtr, dr)]
        )

    def fused(self, M: int):
        """The fused iteration for M poses (padded to a multiple of SMALL), or None if M > 64."""
        F = -(-M // SMALL) * SMALL
        return self._calls[self._fused[F]] if F in self._fused else None

    def _chunks(self, Q, P, start, stop, w=None):
        """(key, x, p, w) per kernel call over poses start..stop, ``w`` the pose weights (None: ones).

        P (M, 3) is C-ordered, so P[a:b] is the 3×C column-major block the
        kernels expect (no copy). Q is either the joint values (M, n), whose
        features [cos q, sin q, q] are then formed call by call (memory
        independent of M), or the features themselves (M, 3n). Whole
        ``chunk``-pose calls first, then SMALL-pose calls; only the last one
        is padded with zero-weight poses.
        """
        S = SMALL
        raw = Q.shape[1] == self.n
        a = start
        while a < stop:
            C_ = next((C for C in self.sizes if stop - a >= C), S)
            b = min(a + C_, stop)
            Qa = joint_features(None, Q[a:b]) if raw else Q[a:b]
            if b - a == C_:
                yield C_, Qa, P[a:b], self._ones[C_] if w is None else np.ascontiguousarray(w[None, a:b])
            else:
                Qc = np.zeros((S, 3 * self.n))
                Pc = np.zeros((S, 3))
                W = np.zeros((1, S))
                Qc[: b - a] = Qa
                Pc[: b - a] = P[a:b]
                W[0, : b - a] = 1.0 if w is None else w[a:b]
                yield S, Qc, Pc, W
            a = b

    def pass_a(self, r, Q, P, start=0, stop=None, w=None):
        """(Σ RᵀWR, Σ RᵀWy, Σ yᵀWy) over poses start..stop; ``w`` the pose weights (None: ones)."""
        stop = Q.shape[0] if stop is None else stop
        RR = np.zeros((self.NT, self.NT))
        Ry = np.zeros(self.NT)
        yy = 0.0
        cs = _cs(r)
        for C, Qc, Pc, W in self._chunks(Q, P, start, stop, w):
            a, b, c = self._calls[f"A{C}"](cs, Qc, Pc, W)
            RR += a
            Ry += b.ravel()
            yy += float(c.ravel()[0])
        return _sym(RR), Ry, yy

    def pass_b(self, r, t, Q, P, start=0, stop=None, w=None):
        """The pass-B sums at (r, t) over poses start..stop (module docstring); ``w`` as :meth:`pass_a`."""
        stop = Q.shape[0] if stop is None else stop
        NR, NT = self.NR, self.NT
        out = [np.zeros((NR, NR)), np.zeros((NT, NR)), np.zeros(NR), np.zeros(NT), 0.0, np.zeros((NT, NR))]
        if not self.gp:
            out[5] = None
        cs = _cs(r)
        t = np.asarray(t, float)
        for C, Qc, Pc, W in self._chunks(Q, P, start, stop, w):
            res = self._calls[f"B{C}"](cs, t, Qc, Pc, W)
            out[0] += res[0]
            out[1] += res[1]
            out[2] += res[2].ravel()
            out[3] += res[3].ravel()
            out[4] += float(res[4].ravel()[0])
            if self.gp:
                out[5] += res[5]
        out[0] = _sym(out[0])
        return out


def _pose_symbols(fm):
    """The per-pose kernels' symbols: cos/sin of r (the parameters), t, the pose's features x = [cos q, sin q,
    q] (cos/sin of the joints and q for prismatic ones, precomputed once per solve: trig is most of a pose's
    cost otherwise), the measured point p and the weight w; and q and the trig tuple of :func:`_walk`."""
    NR, NT, n = fm.n_rot, fm.n_trans, fm.n_joints
    cs = ca.SX.sym("cs", 2 * NR)
    t = ca.SX.sym("t", NT)
    x = ca.SX.sym("x", 3 * n)
    p = ca.SX.sym("p", 3)
    w = ca.SX.sym("w")
    return cs, t, x, p, w, x[2 * n :], (x[:n], x[n : 2 * n], cs[:NR], cs[NR:])


def _aux(JtJ: ca.MX, Jtr: ca.MX, dr: ca.MX) -> ca.MX:
    """The fused iteration's scalars for :class:`GramPoint`: [(−Jᵀρ)ᵀΔr, ΔrᵀΔr, Σ diag U, min diag U,
    min diag JᵀJ] with UᵀU = JᵀJ − n·NEAR_RTOL²·diag(JᵀJ) (:func:`.sx_linalg.cholesky`): the optimality's ‖P_J e‖²,
    the step's finiteness, and the proof of :func:`casadical.problem._relative_sv_below` (finite, positive
    pivots and diagonal: the relative singular values exceed NEAR_RTOL), in generated code."""
    n = JtJ.size1()
    if n == 0:
        return ca.MX.zeros(5, 1)
    d = ca.diag(JtJ)
    U = cholesky(n)(JtJ - (n * NEAR_RTOL * NEAR_RTOL) * ca.diag(d))
    return ca.vertcat(ca.dot(Jtr, dr), ca.dot(dr, dr), ca.sum1(ca.diag(U)), ca.mmin(ca.diag(U)), ca.mmin(d))


def _rotation_derivatives(fm, q, trig, t):
    """R and c of :func:`casadical.kinematics._walk`; D = ∂(R t + c)/∂r (3 × N_R) at fixed t, by
    geometry; the rotation axes z_j and, per translation parameter k, the rotation parameters
    before it (for ∂R[:, k]/∂r_j = z_j × R[:, k]), collected during the same walk.

    An identified
    rotation r_j about axis a turns everything after it about its axis in
    base coordinates, z_j = Rot[:, a]; so ∂p/∂r_j = z_j × s_j, with s_j the
    sum of the translation vectors after it, and ∂R[:, k]/∂r_j = z_j × R[:, k]
    for the translations k after it (zero before). A few hundred operations
    per pose where differentiating the walk took thousands (the per-pose
    kernels are the cost of a small solve).
    """
    steps, zs, before = [], [], []  # steps in chain order: ("r", z_j) or ("t", the vector it adds)

    def visit(kind, j, axis, v=None):
        if kind == "r":
            steps.append(("r", axis))
            zs.append(axis)
        else:
            steps.append(("t", axis * t[j] if v is None else v))
            if v is None:
                before.append(list(range(len(zs))))

    _, R, c = _walk(fm, q, None, trig, visit)
    cols, s_ = [], ca.SX.zeros(3, 1)
    for st in reversed(steps):
        if st[0] == "t":
            s_ = s_ + st[1]
        else:
            cols.append(ca.cross(st[1], s_))
    D = ca.horzcat(*cols[::-1]) if cols else ca.SX.zeros(3, 0)
    return R, c, D, zs, before


class _VMCall:
    """The interface of :class:`NativeFunction` on CasADi's virtual machine (no compiler)."""

    def __init__(self, f: ca.Function):
        self.f = f
        self.shapes = [(f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]

    def __call__(self, *inputs):
        args = []
        for x, shp in zip(inputs, self.shapes):
            a = np.asarray(x, float)
            args.append(a if a.shape == shp else a.ravel().reshape(shp, order="F"))
        return [np.asarray(v.full()) for v in self.f(*args)]

    def raw(self, *inputs):
        return [v.ravel(order="F") for v in self(*inputs)]


def _cs(r) -> np.ndarray:
    r = np.asarray(r, float)
    return np.concatenate([np.cos(r), np.sin(r)])


def _sym(U: np.ndarray) -> np.ndarray:
    """Full symmetric matrix from its upper triangle."""
    return U + np.triu(U, 1).T


def _kernel_key(fm, chunk: int) -> list[str]:
    """What the Gram kernels' generated code depends on (the key of :func:`casadical.compile.cached_library`).

    The chain's structure with the values of its known constant elements
    (compiled in as constants; identified values and joint offsets are
    inputs or ignored), the chunk size, and the bytes of the modules that
    write the expressions.
    """
    from .. import compile as _compile
    from .. import kinematics, model, rotations
    from . import gram_blocks, hat, sx_linalg

    chain = ";".join(
        f"{e.kind}{e.mode}{e.status}{e.axis}" + ("" if e.is_active or e.is_identified else repr(float(e.value)))
        for e in fm.elements
    )
    return [
        chain,
        f"chunk={chunk}",
        f"near_rtol={NEAR_RTOL!r}",
        _compile.source_digest(
            __file__,
            gram_blocks.__file__,
            hat.__file__,
            sx_linalg.__file__,
            kinematics.__file__,
            rotations.__file__,
            model.__file__,
            _compile.__file__,
        ),
    ]


def joint_features(model, Q: np.ndarray) -> np.ndarray:
    """Per-pose kernel input [cos q, sin q, q] (M, 3n), C-ordered."""
    Q = np.asarray(Q, float)
    return np.ascontiguousarray(np.hstack([np.cos(Q), np.sin(Q), Q]))


def kernels_for(kin, chunk: int = 4096, golub_pereyra: bool = False) -> GramKernels:
    """The kernels of a model, built (and compiled) once per process; independent of the pose count."""
    key = (kin, chunk, golub_pereyra)  # the object, not id(): a freed id can be reused
    k = _KERNELS.get(key)
    if k is None:
        k = GramKernels(kin, chunk, golub_pereyra=golub_pereyra)
        _KERNELS[key] = k
    return k


# --- parallel passes over forked workers -------------------------------------------


def _worker(args):
    which, r, t, a, b = args
    k, Q, P, w = _WORK["k"], _WORK["Q"], _WORK["P"], _WORK["w"]
    if which == "A":
        return k.pass_a(r, Q, P, a, b, w)
    return k.pass_b(r, t, Q, P, a, b, w)


class _Passes:
    """Runs passes serially or over a pool of forked workers (for large M); ``w`` the pose weights."""

    def __init__(self, k: GramKernels, Q, P, workers: int, w: np.ndarray | None = None):
        self.k, self.Q, self.P, self.w = k, Q, P, w
        M = Q.shape[0]
        self.pool = None
        if workers > 1 and M >= 4 * k.chunk and "fork" in mp.get_all_start_methods():
            _WORK.update(k=k, Q=Q, P=P, w=w)
            self.pool = mp.get_context("fork").Pool(workers)
            cuts = np.linspace(0, M, workers + 1).astype(int)
            # chunk-aligned ranges so padding happens once per worker at most
            edges = [int(round(e / k.chunk)) * k.chunk for e in cuts[:-1]] + [M]
            self.ranges = [(edges[i], edges[i + 1]) for i in range(workers) if edges[i + 1] > edges[i]]

    def _run(self, which, r, t):
        if self.pool is None:
            if which == "A":
                return self.k.pass_a(r, self.Q, self.P, w=self.w)
            return self.k.pass_b(r, t, self.Q, self.P, w=self.w)
        parts = self.pool.map(_worker, [(which, r, t, a, b) for a, b in self.ranges])
        tot = list(parts[0])
        for p in parts[1:]:
            for i, v in enumerate(p):
                tot[i] = None if v is None else tot[i] + v
        return tuple(tot)

    def a(self, r):
        return self._run("A", r, None)

    def b(self, r, t):
        return self._run("B", r, t)

    def close(self):
        if self.pool is not None:
            self.pool.close()
            self.pool.join()
            _WORK.clear()


def _t_from_a(RR, Ry):
    """t = G_RR⁻¹ g_Ry; G_RR is SPD with cond ≈ cond(R_B)² (≈ 64 for the PUMA)."""
    np.linalg.cholesky(RR)  # raises LinAlgError if not positive definite
    return np.linalg.solve(RR, Ry), RR


def _projected_normal(cf, B):
    DD, RD, De, Re, ee, G = B
    X = np.linalg.solve(cf, np.column_stack([RD, Re]))
    X, XRe = X[:, :-1], X[:, -1]  # G_RR⁻¹ ΣRᵀD
    JtJ = DD - RD.T @ X  # J_pᵀJ_p
    Jtr = De - RD.T @ XRe  # J_pᵀρ
    return JtJ, Jtr, 0.5 * ee


def _gp_extra(cf, G):
    """Golub–Pereyra addition to JᵀJ: Gᵀ G_RR⁻¹ G (the cross terms vanish since P⊥R_B = 0)."""
    return G.T @ np.linalg.solve(cf, G)


def _damped_solve(A, b, lam_rel: float = 1e-13):
    """Solve A x = b for symmetric PSD A; minimum-norm-like damping if A is (near) singular."""
    d = np.diag(A)
    scale = max(float(d.max(initial=0.0)), 1e-300)
    try:
        Ad = A + (lam_rel * scale) * np.eye(len(b))
        return np.linalg.solve(Ad, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=1e-12)[0]


def _dgesv():
    global _DGESV
    if _DGESV is None:  # imported on first use: scipy.linalg is not needed to import casadical
        from scipy.linalg import lapack

        _DGESV = lapack.dgesv
    return _DGESV


_DGESV = None


def _solve_or_lstsq(A, b):
    """A⁻¹b, or the least-squares solution (rcond 10⁻¹²) if A is singular.

    LAPACK's dgesv directly (what ``np.linalg.solve`` calls): 1.6 µs against
    4.8 µs for a 12 × 12 system, where every LM trial step solves one.
    """
    _, _, x, info = _dgesv()(A, b)
    if info == 0:
        return x
    if info < 0:  # an illegal argument: let numpy say what
        return np.linalg.solve(A, b)
    return np.linalg.lstsq(A, b, rcond=1e-12)[0]


def _fused_inputs(prep: Prepared, k: GramKernels):
    """The fused kernel's per-pose inputs, padded to a multiple of SMALL (zero weight), once per ``prep``."""
    hit = prep.extra.get("fused_inputs")
    if hit is not None and hit[0] is prep.Q and hit[1] is prep.P:
        return hit[2]
    M = prep.M
    F = -(-M // SMALL) * SMALL
    X = np.zeros((F, 3 * k.n))
    X[:M] = joint_features(prep.free_model, prep.Q)
    Pp = np.zeros((F, 3))
    Pp[:M] = prep.P
    W = np.zeros((1, F))
    W[0, :M] = 1.0
    prep.extra["fused_inputs"] = (prep.Q, prep.P, (X, Pp, W))
    return X, Pp, W


class _FusedCall:
    """The fused kernel bound to one problem's poses: a ``Function.buffer()`` of its own with the
    per-pose inputs set once, so an iteration sets only r (:meth:`NativeFunction.raw` checks and
    sets every input on every call, ~7 µs of a ~35 µs call for the PUMA).

    Returns the output buffers themselves (valid until the next call).
    """

    def __init__(self, nf: NativeFunction, X: np.ndarray, P: np.ndarray, W: np.ndarray):
        f = nf.f
        self.nf = nf
        self.buf, self._eval = f.buffer()
        self.r = np.zeros(nf.in_sizes[0][0])
        # C-ordered (F, k) arrays are the kernel's k × F column-major inputs; the buffer holds pointers only
        self._keep = [self.r] + [np.ascontiguousarray(a, dtype=float) for a in (X, P, W)]
        for i, a in enumerate(self._keep):
            self.buf.set_arg(i, memoryview(a.reshape(-1)))  # type: ignore[call-arg]  # casadi's stub: size is optional
        # the outputs are consecutive slices of one array: an evaluation's results are copied out at once
        nnz = [f.sparsity_out(i).nnz() for i in range(f.n_out())]
        cuts = np.cumsum([0, *(max(k, 1) for k in nnz)]).tolist()  # an empty output still gets a buffer entry
        self._slices = [slice(a, a + k) for a, k in zip(cuts[:-1], nnz)]  # Python ints: numpy's index slowly
        self.flat = np.zeros(cuts[-1])
        self.out = [self.flat[s] for s in self._slices]
        for i, o in enumerate(self.out):
            self.buf.set_res(i, memoryview(o))  # type: ignore[call-arg, arg-type]  # casadi's stub: size is optional; numpy's declares __buffer__ for 3.12+ only

    def __call__(self, r) -> list[np.ndarray]:
        self.r[:] = r
        self._eval()
        if _BUFFER_RET(self.buf):  # FunctionBuffer.ret without its Python wrapper (~0.3 µs a call)
            raise RuntimeError(f"{self.nf.name}: evaluation failed")
        return self.out

    def __reduce__(self):  # a C buffer cannot be pickled: a copy of the problem builds its own
        return (_no_call, ())


_BUFFER_RET = getattr(getattr(ca, "_casadi", None), "FunctionBuffer_ret", None) or (lambda buf: buf.ret())


def _no_call():
    return None


def _fused_call(prep: Prepared, k: GramKernels, fused):
    """The fused kernel for ``prep`` as a callable ``r → outputs``, built once per problem and kernel."""
    X, Pp, W = _fused_inputs(prep, k)
    if not isinstance(fused, NativeFunction):  # the virtual machine (no compiler)
        return lambda r: fused.raw(r, X, Pp, W)
    key = "fused_call_gp" if k.gp else "fused_call"
    hit = prep.extra.get(key)
    if hit is not None and hit.nf is fused and hit._keep[1] is X:
        return hit
    call = _FusedCall(fused, X, Pp, W)
    prep.extra[key] = call
    return call


def _small_kernels(prep: Prepared) -> GramKernels | None:
    """The Gram kernels built for ``prep.kin`` (either pass B) if the fit statistics' small calls can be in
    their library: poses and rotation parameters (without any, the fused kernel in that library does not
    compile, CasADi 3.8's code for its empty inputs; the kernels' own solvers do not ask for it then)."""
    k = _KERNELS.get((prep.kin, 4096, False)) or _KERNELS.get((prep.kin, 4096, True))
    return k if k is not None and prep.M > 0 and k.NR > 0 else None


def positions_jacobian(prep: Prepared, eta_free: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Tool positions (M, 3) and position Jacobian (3M × N) at ``eta_free`` (free-model order) for up to 64
    poses, from the compiled kernel beside the fused iteration's (:meth:`GramKernels._jacobian_function`);
    None for more poses or where the Gram kernels are not built for ``prep.kin``.

    One buffer call for the PUMA's 24 poses (~10 µs with the reshaping, against ~65 µs for the two through
    buffers on CasADi's virtual machine); the same expressions (:attr:`Kinematics.position_jacobian`): the
    same numbers (bit for bit on this machine).
    """
    M = prep.M
    k = _small_kernels(prep)
    call = k.small_call("J", M) if k is not None else None
    if k is None or call is None:
        return None
    hit = prep.caches.get("padded_q")
    if hit is None or hit[0] is not prep.Q:
        F = -(-M // SMALL) * SMALL
        Qp = np.zeros((F, k.n))
        Qp[:M] = prep.Q
        hit = (prep.Q, Qp)
        prep.caches["padded_q"] = hit
    Qp = hit[1]
    p, J = call.raw(Qp, np.asarray(eta_free, float))  # column-major: p 3 × F, J 3 × N·F
    F, N = Qp.shape[0], J.size // (3 * Qp.shape[0])
    pos = p.reshape(F, 3)[:M].copy()
    return pos, J.reshape(F, N, 3)[:M].transpose(0, 2, 1).reshape(3 * M, N)


def studentized_residuals(prep: Prepared, A: np.ndarray, ep: np.ndarray) -> np.ndarray | None:
    """Each pose's studentized position residual (M, 3), r_i = (I − H_ii)^(−1/2)·e_i with H the hat matrix
    of A, in one compiled call that also proves A well conditioned (:func:`.hat.studentize_function`, beside
    :func:`positions_jacobian`'s kernel); None where that kernel is not compiled, for more than 64 poses, for
    an A of other than the free parameters' columns, or where the proof fails (a nearly rank-deficient J:
    numpy's SVD then, :func:`casadical.fit_quality._range_basis`).

    ``A``: a basis of the position J's range (3M × N, rows pose by pose): the column-normalised J, or an
    orthonormal basis; ``ep``: (M, 3).
    """
    M = prep.M
    k = _small_kernels(prep)
    call = k.small_call("S", M) if k is not None and A.shape == (3 * M, k.N) else None
    if call is None:
        return None
    F = -(-M // SMALL) * SMALL
    if F == M:
        Ap, Ep = np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(ep, dtype=float)
    else:  # padding poses: A_i = 0, e_i = 0 give r_i = 0, dropped
        Ap, Ep = np.zeros((3 * F, A.shape[1])), np.zeros((F, 3))
        Ap[: 3 * M], Ep[:M] = A, ep
    r, proof = call.raw(Ap, Ep)
    if not (math.isfinite(proof[0]) and proof[1] > 0):
        return None
    return r.reshape(F, 3)[:M].copy()


def gram_at(prep: Prepared, eta_free: np.ndarray, chunk: int = 4096, workers: int | None = None) -> dict:
    """Normal matrices at ``eta_free`` from one pass A and one pass B over all poses.

    Returns ``G`` = JᵀJ of the position Jacobian (free-model parameter
    order; J = [∂p/∂r, ∂p/∂t] = [D, R_B]), ``sse`` = ‖e‖² (mm²), ``JtJp``
    = J_pᵀJ_p at t(r) (eq. 4.8) and ``RR`` = R_BᵀR_B — memory independent of M.
    """
    eta_free = np.asarray(eta_free, float)
    hit = prep.extra.get("gram_at")
    if hit is not None and hit[0] == eta_free.tobytes():  # standard errors and conditioning share it
        return hit[1]
    out = normal_matrices(prep, eta_free, chunk, workers)
    prep.extra["gram_at"] = (eta_free.tobytes(), out)
    return out


def normal_matrices(
    prep: Prepared,
    eta_free: np.ndarray,
    chunk: int = 4096,
    workers: int | None = None,
    weights: np.ndarray | None = None,
) -> dict:
    """The dict of :func:`gram_at` for pose weights ``weights`` (None: unweighted), not cached.

    One pass A, one pass B at ``eta_free``'s t and, if t(r) differs from
    it, one more pass B at t(r) for J_pᵀJ_p.
    """
    r, t = prep.free_model.split(np.asarray(eta_free, float))
    Q = np.ascontiguousarray(prep.Q, dtype=float)
    P = np.ascontiguousarray(prep.P, dtype=float)
    passes = _Passes(
        kernels_for(prep.kin, chunk, False), Q, P, (os.cpu_count() or 1) if workers is None else workers, weights
    )
    try:
        RR, Ry, _ = passes.a(r)
        DD, RD, _, _, ee, _ = passes.b(r, t)
        t_r = np.linalg.solve(RR, Ry)
        moved = np.max(np.abs(t_r - t), initial=0.0) > 1e-12 * (1 + np.abs(t).max())
        DDr, RDr = passes.b(r, t_r)[:2] if moved else (DD, RD)
    finally:
        passes.close()
    return _gram_dict(prep, RR, DD, RD, ee, DDr, RDr)


def _gram_dict(prep, RR, DD, RD, ee, DDr=None, RDr=None) -> dict:
    fm = prep.free_model
    DDr, RDr = (DD, RD) if DDr is None else (DDr, RDr)
    ri, ti = fm.rot_index, fm.trans_index
    G = np.empty((fm.n_params, fm.n_params))
    G[np.ix_(ri, ri)] = DD
    G[np.ix_(ti, ri)] = RD
    G[np.ix_(ri, ti)] = RD.T
    G[np.ix_(ti, ti)] = RR
    JtJp = DDr - RDr.T @ np.linalg.solve(RR, RDr)
    return {"G": G, "sse": float(ee), "JtJp": 0.5 * (JtJp + JtJp.T), "RR": RR}


def _cond_eig(A: np.ndarray) -> tuple[float, float]:
    """(σmax/σmin, λmax/λmin) of the matrix whose normal matrix is A."""
    lam = np.linalg.eigvalsh(0.5 * (A + A.T))
    if lam.size == 0:
        return float("nan"), float("nan")
    if lam[0] <= 0:
        return float("inf"), float("inf")
    e = float(lam[-1] / lam[0])
    return float(np.sqrt(e)), e


def gram_conditioning(
    prep: Prepared, eta_free: np.ndarray, scaling: np.ndarray | None = None, g: dict | None = None
) -> dict[str, float]:
    """The condition numbers of :func:`casadical.solvers.common.conditioning_at` from normal matrices.

    Same keys; for many poses (no 3M × N matrix is formed). The eigenvalues
    of a normal matrix resolve about 10⁻¹⁴ of the largest, so σ ratios
    above ~10⁷ are approximate. ``g``: the normal matrices (:func:`gram_at`'s
    dict) if the caller has them (weighted rows: :func:`.weighted.weighted_gram`).
    """
    from ..conditioning import thesis_scaling

    g = gram_at(prep, eta_free) if g is None else g
    G = g["G"]
    dg = np.diag(G)
    cn = np.where(dg > 0, 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0)), 1.0)
    th = thesis_scaling(prep.free_model, eta_free)
    sc = scaling if scaling is not None else th
    mats = {
        "J": G,
        "J_thesis": th[:, None] * G * th[None, :],
        "J_colnorm": cn[:, None] * G * cn[None, :],
        "Jp": g["JtJp"],
        "RB": g["RR"],
        "J_scaled": sc[:, None] * G * sc[None, :],
    }
    out = {}
    for k, A in mats.items():
        out[f"cond_{k}"], out[f"cond_{k}_eig"] = _cond_eig(A)
    return out


# --- the evaluator ------------------------------------------------------------------


class GramPoint:
    """The normal equations of the projected problem at one r (see :class:`.Point`).

    ``JtJ`` = JᵀJ and ``Jtr`` = −Jᵀρ of the variable-projection Jacobian J = ∂ρ/∂r
    (J_pᵀJ_p and J_pᵀρ for two-step), ``cost`` = ½‖ρ‖², ``t`` = t(r).
    """

    __slots__ = ("JtJ", "Jtr", "_aux", "_dr", "_gn", "cost", "r", "t")

    def __init__(self, r, JtJ, Jtr, cost, t, dr, aux=None):
        self.r, self.JtJ, self.Jtr, self.cost, self.t, self._dr = r, JtJ, Jtr, cost, t, dr
        self._aux = aux  # the fused kernel's scalars (:func:`_aux`), or None
        self._gn = None

    def gauss_newton(self, count: bool = True) -> tuple[np.ndarray, float, dict]:
        """(Δr, optimality at r, history fields): the fused kernel's step, or :func:`_damped_solve` (10⁻¹⁰)."""
        if self._gn is None:
            dr, aux = self._dr, self._aux
            if aux is not None and dr is not None and math.isfinite(aux[1]):  # ΔrᵀΔr finite: so is every entry
                ee = 2.0 * self.cost
                self._gn = (dr, min(1.0, math.sqrt(max(aux[0], 0.0) / ee)) if ee > 0 else 0.0, {})
                return self._gn
            if dr is None or not all_finite(dr):  # no fused step, or QR of a singular JᵀJ
                dr = _damped_solve(self.JtJ, self.Jtr, 1e-10)
            self._gn = (dr, optimality_gram(self.JtJ, self.Jtr, dr, 2.0 * self.cost), {})
        return self._gn

    def proven_near(self) -> bool:
        """True if the fused kernel proved every relative singular value of J above NEAR_RTOL (False: not
        proved here; :func:`casadical.problem._relative_sv_below` decides)."""
        a = self._aux
        return a is not None and a[4] > 0 and a[3] > 0 and math.isfinite(a[2])

    def optimality(self) -> float:
        return self.gauss_newton()[1]

    def damped(self, lam: float | None, dvec: np.ndarray) -> np.ndarray:
        """The Levenberg–Marquardt step (JᵀJ + λ diag(dvec)) Δr = −Jᵀρ."""
        A = self.JtJ.copy()
        A.flat[:: A.shape[0] + 1] += lam * dvec  # the diagonal, without index arrays
        return _solve_or_lstsq(A, self.Jtr)

    def predicted(self, dr: np.ndarray) -> float:
        """The Gauss–Newton model's cost at r + Δr."""
        return self.cost - float(dr @ self.Jtr) + 0.5 * float(dr @ self.JtJ @ dr)

    def col_sq(self) -> np.ndarray:
        return self.JtJ.diagonal()

    def normal(self) -> np.ndarray:
        return self.JtJ


class GramEvaluator:
    """The projected problem's normal equations from chunked Gram sums (memory independent of M).

    Parameters
    ----------
    prep
        The prepared problem (duck-typed: ``kin``, ``Q``, ``P``, ``M``, ``extra``, ``free_model``).
    chunk, workers
        Poses per kernel call; processes for large M (default: all cores).
    golub_pereyra : bool
        Add the Golub–Pereyra term to JᵀJ (variable projection's exact Jacobian).
    weights : array (M,), optional
        One weight per pose (:func:`.weighted.pose_weights`); None: unweighted, where up to 64 poses
        take one call of the fused kernel per evaluation.
    """

    kind = "gram"
    #: the Gauss–Newton step and the optimality come with every point: the loops test before the step
    normal_step = True
    #: a pass whose G_RR is not positive definite ends the solve (status failed)
    errors: tuple = (np.linalg.LinAlgError,)
    #: history fields of every two-step row
    row_tag: ClassVar[dict] = {"phase": "full"}
    opt_label = ""

    def __init__(
        self,
        prep: Prepared,
        chunk: int = 4096,
        workers: int | None = None,
        golub_pereyra: bool = False,
        weights: np.ndarray | None = None,
    ):
        k = kernels_for(prep.kin, chunk, golub_pereyra)
        self.k, self.gp, self.prep = k, golub_pereyra, prep
        self.n_rows = 3 * prep.M
        self.evaluations = 0
        self.last = None  # (r, t, G_RR, pass B) of the last chunked evaluation, for gram_at at the solution
        self.weighted = weights is not None
        self._aux: list | None = None  # the last fused evaluation's scalars (None: chunked passes)
        fused = None if self.weighted else k.fused(prep.M)
        self.fused = fused is not None
        Q = np.ascontiguousarray(prep.Q, dtype=float)
        P = np.ascontiguousarray(prep.P, dtype=float)
        if self.fused:
            self._call = _fused_call(prep, k, fused)
            self.passes = _Passes(k, Q, P, 1)
            self.evaluate = self._evaluate_fused  # type: ignore[method-assign]  # one call per evaluation
        else:
            self.passes = _Passes(k, Q, P, (os.cpu_count() or 1) if workers is None else workers, weights)

    @property
    def nfev(self) -> int:
        return self.evaluations

    njev = nfev

    def _evaluate_fused(self, r):
        self.evaluations += 1
        call = self._call
        out = call(r)
        NR = self.k.NR
        if isinstance(call, _FusedCall):  # one copy of the output buffer, viewed per output
            flat = call.flat.copy()
            sJ, sr, sc, st, sd, sa = call._slices
            self._aux = flat[sa].tolist()  # for the point made of this evaluation (start, point)
            return flat[sJ].reshape(NR, NR), flat[sr], float(flat[sc.start]), flat[st], flat[sd]
        JtJ, Jtr, c, t, dr, aux = (o.copy() for o in out)
        self._aux = aux.tolist()
        return JtJ.reshape(NR, NR), Jtr, float(c[0]), t, dr

    def evaluate(self, r):
        """r → (JᵀJ, −Jᵀρ, ½‖ρ‖², t(r), Δr or None): one pass A, one pass B (or one fused call)."""
        self.evaluations += 1
        RR, Ry, _ = self.passes.a(r)
        t, cf = _t_from_a(RR, Ry)
        B = self.passes.b(r, t)
        if not self.weighted:
            self.last = (np.array(r, float), t, RR, B)  # the normal matrices at (r, t(r)), for gram_at
        JtJ, Jtr, c = _projected_normal(cf, B)
        if self.gp:
            JtJ = JtJ + _gp_extra(cf, B[5])
        return JtJ, Jtr, c, t, None

    def start(self, r, jacobian: bool = False) -> GramPoint:
        JtJ, Jtr, c, t, dr = self.evaluate(r)
        return GramPoint(r, JtJ, Jtr, c, t, dr, self._aux)

    def point(self, r) -> GramPoint | None:
        """The point r + Δr of a trial step; None if r is not finite."""
        if not all_finite(r):
            return None
        JtJ, Jtr, c, t, dr = self.evaluate(r)
        return GramPoint(r, JtJ, Jtr, c, t, dr, self._aux)

    def finish(self, r, eta_free) -> None:
        """If the last passes were at the final r, keep their normal matrices (:func:`gram_at`'s cache):
        standard errors and conditioning at the solution then need no further pass over the poses."""
        last = self.last
        if last is None or not np.array_equal(last[0], np.asarray(r, float)) or not np.all(np.isfinite(eta_free)):
            return
        _, _, RR, B = last
        self.prep.extra["gram_at"] = (
            np.asarray(eta_free, float).tobytes(),
            _gram_dict(self.prep, RR, B[0], B[1], B[4]),
        )

    def close(self) -> None:
        self.passes.close()

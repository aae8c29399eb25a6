"""Two-step and variable projection from small Gram matrices, accumulated in chunks.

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
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import time

import casadi as ca
import numpy as np

from ..compile import compiled, native
from ..result import Status
from ..kinematics import _walk
from .common import Options, Prepared, finish, is_diverged, nielsen_update

__all__ = ["GramKernels", "two_step_gram", "varpro_gram", "kernels_for"]

_KERNELS: dict = {}
_WORK: dict = {}  # data shared with forked workers


class GramKernels:
    """Chunked evaluators of the pass-A and pass-B sums for one model."""

    def __init__(self, kin, chunk: int = 4096, compile: bool = True, golub_pereyra: bool = False):
        fm = kin.model
        self.NR, self.NT, self.n = fm.n_rot, fm.n_trans, fm.n_joints
        self.chunk = int(chunk)
        NR, NT, n = self.NR, self.NT, self.n
        # parameters: cos/sin of r; per pose: cos/sin of the joints and q (for prismatic
        # joints), precomputed once per solve — trig is most of a pose's cost otherwise
        cs = ca.SX.sym("cs", 2 * NR)
        cr, sr = cs[:NR], cs[NR:]
        t = ca.SX.sym("t", NT)
        x = ca.SX.sym("x", 3 * n)
        cq, sq, q = x[:n], x[n:2 * n], x[2 * n:]
        p = ca.SX.sym("p", 3)
        w = ca.SX.sym("w")
        _, R, c = _walk(fm, q, None, (cq, sq, cr, sr))
        y = p - c
        RR = ca.mtimes(R.T, R)
        fA = ca.Function("gram_a", [cs, x, p, w],
                         [w * ca.triu(RR), w * ca.mtimes(R.T, y), w * ca.dot(y, y)])
        e = y - ca.mtimes(R, t)
        pt = ca.mtimes(R, t) + c
        # chain rule through (cos r, sin r): ∂/∂r = −sin r ∂/∂cos r + cos r ∂/∂sin r
        D = ca.mtimes(ca.jacobian(pt, cr), ca.diag(-sr)) + ca.mtimes(ca.jacobian(pt, sr), ca.diag(cr))
        outs = [w * ca.triu(ca.mtimes(D.T, D)), w * ca.mtimes(R.T, D), w * ca.mtimes(D.T, e),
                w * ca.mtimes(R.T, e), w * ca.dot(e, e)]
        if golub_pereyra:
            ef = ca.SX.sym("ef", 3)
            Rte = ca.mtimes(R.T, ef)
            G = ca.mtimes(ca.jacobian(Rte, cr), ca.diag(-sr)) + ca.mtimes(ca.jacobian(Rte, sr), ca.diag(cr))
            outs.append(w * ca.substitute(G, ef, e))  # Σ (∂R/∂r_j)ᵀ e, e held fixed
        self.gp = golub_pereyra
        fB = ca.Function("gram_bg" if golub_pereyra else "gram_b", [cs, t, x, p, w], outs)
        C = self.chunk
        A = fA.map("gram_a_map", "serial", C, [0], [0, 1, 2])
        B = fB.map(fB.name() + "_map", "serial", C, [0, 1], list(range(len(outs))))
        self._A_sym, self._B_sym = A, B
        self._fused = None
        self._compile = compile
        self.native = False
        if compile:
            nA, nB = native(A), native(B)
            if nA is not None and nB is not None:
                self.A, self.B, self.native = nA, nB, True
            else:
                A, B = compiled(A), compiled(B)
        if not self.native:
            self.A = lambda *x, _f=A: [v.full() for v in _f(*x)]
            self.B = lambda *x, _f=B: [v.full() for v in _f(*x)]
        self._ones = np.ones((1, C))

    def fused(self):
        """One native call per iteration for a single chunk: r → (JᵀJ, Jᵀρ, ½Σeᵀe, t).

        Pass A, the solve for t (QR), pass B and the projection onto the
        normal equations of J_p (plus the Golub–Pereyra term if the kernels
        have it) in one generated function; None if it cannot be compiled.
        """
        if self._fused is None:
            self._fused = False
            if self._compile and self.native:
                NR, C = self.NR, self.chunk
                r = ca.MX.sym("r", NR)
                X = ca.MX.sym("X", 3 * self.n, C)
                P = ca.MX.sym("P", 3, C)
                W = ca.MX.sym("W", 1, C)
                cs = ca.vertcat(ca.cos(r), ca.sin(r))
                RRu, Ry, _ = self._A_sym(cs, X, P, W)
                RR = RRu + ca.triu(RRu, False).T
                t = ca.solve(RR, Ry, "qr")
                outs = self._B_sym(cs, t, X, P, W)
                DDu, RD, De, Re, ee = outs[:5]
                DD = DDu + ca.triu(DDu, False).T
                Xs = ca.solve(RR, ca.horzcat(RD, Re), "qr")
                JtJ = DD - ca.mtimes(RD.T, Xs[:, :NR])
                Jtr = De - ca.mtimes(RD.T, Xs[:, NR])
                if self.gp:
                    G = outs[5]
                    JtJ = JtJ + ca.mtimes(G.T, ca.solve(RR, G, "qr"))
                f = ca.Function("gram_fused" + ("_gp" if self.gp else ""), [r, X, P, W], [JtJ, Jtr, 0.5 * ee, t])
                nf = native(f)
                if nf is not None:
                    self._fused = nf
        return self._fused or None

    def _chunks(self, Q, P, start, stop):
        """(x, p, w) per chunk. P (M, 3) is C-ordered, so P[a:b] is the 3×C column-major
        block the kernels expect (no copy). Q is either the joint values (M, n), whose
        features [cos q, sin q, q] are then formed chunk by chunk (memory independent
        of M), or the features themselves (M, 3n)."""
        C = self.chunk
        raw = Q.shape[1] == self.n
        for a in range(start, stop, C):
            b = min(a + C, stop)
            Qa = joint_features(None, Q[a:b]) if raw else Q[a:b]
            if b - a == C:
                yield Qa, P[a:b], self._ones
            else:  # pad the last chunk with zero-weight poses
                Pc = np.zeros((C, 3))
                W = np.zeros((1, C))
                Qc = np.zeros((C, 3 * self.n))
                Qc[:b - a] = Qa
                Pc[:b - a] = P[a:b]
                W[0, :b - a] = 1.0
                yield Qc, Pc, W

    def _qp(self, Qc, Pc):
        if self.native:
            return Qc, Pc
        return Qc.T, Pc.T

    def pass_a(self, r, Q, P, start=0, stop=None):
        stop = Q.shape[0] if stop is None else stop
        RR = np.zeros((self.NT, self.NT))
        Ry = np.zeros(self.NT)
        yy = 0.0
        cs = _cs(r)
        for Qc, Pc, W in self._chunks(Q, P, start, stop):
            a, b, c = self.A(cs, *self._qp(Qc, Pc), W)
            RR += a
            Ry += b.ravel()
            yy += float(c.ravel()[0])
        return _sym(RR), Ry, yy

    def pass_b(self, r, t, Q, P, start=0, stop=None):
        stop = Q.shape[0] if stop is None else stop
        NR, NT = self.NR, self.NT
        out = [np.zeros((NR, NR)), np.zeros((NT, NR)), np.zeros(NR), np.zeros(NT), 0.0, np.zeros((NT, NR))]
        if not self.gp:
            out[5] = None
        cs = _cs(r)
        t = np.asarray(t, float)
        for Qc, Pc, W in self._chunks(Q, P, start, stop):
            res = self.B(cs, t, *self._qp(Qc, Pc), W)
            out[0] += res[0]
            out[1] += res[1]
            out[2] += res[2].ravel()
            out[3] += res[3].ravel()
            out[4] += float(res[4].ravel()[0])
            if self.gp:
                out[5] += res[5]
        out[0] = _sym(out[0])
        return out


def _cs(r) -> np.ndarray:
    r = np.asarray(r, float)
    return np.concatenate([np.cos(r), np.sin(r)])


def _sym(U: np.ndarray) -> np.ndarray:
    """Full symmetric matrix from its upper triangle."""
    return U + np.triu(U, 1).T


def joint_features(model, Q: np.ndarray) -> np.ndarray:
    """Per-pose kernel input [cos q, sin q, q] (M, 3n), C-ordered."""
    Q = np.asarray(Q, float)
    return np.ascontiguousarray(np.hstack([np.cos(Q), np.sin(Q), Q]))


def kernels_for(kin, chunk: int = 4096, golub_pereyra: bool = False) -> GramKernels:
    key = (kin, chunk, golub_pereyra)  # the object, not id(): a freed id can be reused
    k = _KERNELS.get(key)
    if k is None:
        k = GramKernels(kin, chunk, golub_pereyra=golub_pereyra)
        _KERNELS[key] = k
    return k


# --- parallel passes over forked workers -------------------------------------------

def _worker(args):
    which, r, t, a, b = args
    k, Q, P = _WORK["k"], _WORK["Q"], _WORK["P"]
    if which == "A":
        return k.pass_a(r, Q, P, a, b)
    return k.pass_b(r, t, Q, P, a, b)


class _Passes:
    """Runs passes serially or over a pool of forked workers (for large M)."""

    def __init__(self, k: GramKernels, Q, P, workers: int):
        self.k, self.Q, self.P = k, Q, P
        M = Q.shape[0]
        self.pool = None
        if workers > 1 and M >= 4 * k.chunk and "fork" in mp.get_all_start_methods():
            _WORK.update(k=k, Q=Q, P=P)
            self.pool = mp.get_context("fork").Pool(workers)
            edges = np.linspace(0, M, workers + 1).astype(int)
            # chunk-aligned ranges so padding happens once per worker at most
            edges = [int(round(e / k.chunk)) * k.chunk for e in edges[:-1]] + [M]
            self.ranges = [(edges[i], edges[i + 1]) for i in range(workers) if edges[i + 1] > edges[i]]

    def _run(self, which, r, t):
        if self.pool is None:
            return self.k.pass_a(r, self.Q, self.P) if which == "A" else self.k.pass_b(r, t, self.Q, self.P)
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
    X, XRe = X[:, :-1], X[:, -1]                 # G_RR⁻¹ ΣRᵀD
    JtJ = DD - RD.T @ X                       # J_pᵀJ_p
    Jtr = De - RD.T @ XRe                     # J_pᵀρ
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


def _setup(prep: Prepared, chunk: int, workers: int | None, golub_pereyra: bool = False):
    """Kernels, passes and an evaluator ``r → (JᵀJ, Jᵀρ, cost, t)`` for a prepared problem."""
    kin = prep.kin
    k = kernels_for(kin, min(chunk, prep.M), golub_pereyra)
    Q = np.ascontiguousarray(prep.Q, dtype=float)
    P = np.ascontiguousarray(prep.P, dtype=float)
    if workers is None:
        workers = os.cpu_count() or 1
    passes = _Passes(k, Q, P, workers)
    fused = k.fused() if prep.M == k.chunk else None
    if fused is not None:
        Q = joint_features(prep.free_model, Q)  # one chunk: form the features once
    counts = {"passes": 0}

    if fused is not None:
        W = np.ones((1, k.chunk))

        def evaluate(r):
            counts["passes"] += 2
            JtJ, Jtr, c, t = fused(r, Q, P, W)
            return JtJ, Jtr.ravel(), float(c.ravel()[0]), t.ravel()
    else:
        def evaluate(r):
            counts["passes"] += 2
            RR, Ry, _ = passes.a(r)
            t, cf = _t_from_a(RR, Ry)
            B = passes.b(r, t)
            JtJ, Jtr, c = _projected_normal(cf, B)
            if golub_pereyra:
                JtJ = JtJ + _gp_extra(cf, B[5])
            return JtJ, Jtr, c, t
    return passes, evaluate, counts, fused is not None


def two_step_gram(prep: Prepared, opts: Options, chunk: int = 4096, workers: int | None = None,
                  warm_start: int | None = 20000):
    """The two-step method (sec. 4) from chunked Gram matrices.

    Each iteration: t from G_RR t = g_Ry (eq. 4.3), then the Gauss–Newton
    step J_pᵀJ_p Δr = J_pᵀρ (eq. 4.5, normal equations of the
    pseudo-Jacobian). A (near-)singular J_pᵀJ_p — the PUMA's nominal start —
    gets a tiny Levenberg damping (10⁻¹⁰ of its largest diagonal entry).

    Parameters
    ----------
    chunk : int
        Poses per kernel call.
    workers : int, optional
        Processes for large M (default: all cores).
    warm_start : int or None
        If M exceeds 5× this, first iterate on a fixed random subsample of
        this many poses (seed 0), then continue on all poses: the result is
        the full-data optimum, reached with fewer full passes.
    """
    t0 = time.perf_counter()
    fm = prep.free_model
    r, _ = fm.split(prep.eta0)
    history: list[dict] = []
    extra: dict = {"backend": "gram", "chunk": chunk}
    M = prep.M
    if warm_start and M > 5 * warm_start:
        r = _warm_start(prep, warm_start, lambda sub: two_step_gram(sub, opts, chunk=chunk, workers=1,
                                                                   warm_start=None), history, extra)
    passes, evaluate, counts, fused = _setup(prep, chunk, workers)
    extra["fused"] = fused
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    it = 0
    t = np.full(fm.n_trans, np.nan)
    cost = float("nan")
    try:
        JtJ, Jtr, cost, t = evaluate(r)
        cost0 = cost
        history.append({"iteration": 0, "cost": cost, "step_norm": 0.0, "phase": "full"})
        for it in range(1, opts.max_iter + 1):
            dr = _damped_solve(JtJ, Jtr, 1e-10)
            step = float(np.linalg.norm(dr))
            if step <= opts.xtol * (1.0 + np.linalg.norm(r)):
                status, message = Status.CONVERGED_STEP, f"step ‖Δr‖ = {step:.2e} below tolerance after {it} iterations"
                history.append({"iteration": it, "cost": cost, "step_norm": step, "phase": "full"})
                break
            r_new = r + dr
            if not np.all(np.isfinite(r_new)):
                status, message = Status.NONFINITE, f"non-finite step at iteration {it}"
                break
            JtJ_n, Jtr_n, cost_n, t_n = evaluate(r_new)
            history.append({"iteration": it, "cost": cost_n, "step_norm": step, "phase": "full"})
            bad = is_diverged(cost_n, cost0, t_n, opts)
            if bad:
                status, message = bad, f"diverged at iteration {it} (cost {cost_n:.3g} from {cost0:.3g})"
                break
            r, JtJ, Jtr, cost, t = r_new, JtJ_n, Jtr_n, cost_n, t_n
    except np.linalg.LinAlgError as exc:
        status, message = Status.FAILED, f"Gram matrix not positive definite: {exc}"
    finally:
        passes.close()
    eta = fm.join(r, t)
    ok = np.all(np.isfinite(eta))
    return finish(prep, "two-step", eta, status, message, it, history, time.perf_counter() - t0,
                  nfev=counts["passes"] // 2, njev=counts["passes"] // 2, options={"backend": "gram"}, extra=extra,
                  conditioning=M <= 200_000, cost=cost if ok and np.isfinite(cost) else None)


def varpro_gram(prep: Prepared, opts: Options, jacobian: str = "golub-pereyra", chunk: int = 4096,
                workers: int | None = None, lam0: float = 1e-3, warm_start: int | None = 20000):
    """Variable projection with Levenberg–Marquardt damping from chunked Gram matrices.

    JᵀJ of the Golub–Pereyra Jacobian is J_pᵀJ_p + Gᵀ G_RR⁻¹ G with
    G = Σ(∂Rᵢ/∂r)ᵀeᵢ (the cross terms vanish since P⊥R_B = 0), and Jᵀρ = −J_pᵀρ.
    ``warm_start`` as in :func:`two_step_gram`.
    """
    t0 = time.perf_counter()
    fm = prep.free_model
    r, _ = fm.split(prep.eta0)
    history: list[dict] = []
    extra: dict = {}
    if warm_start and prep.M > 5 * warm_start:
        r = _warm_start(prep, warm_start, lambda sub: varpro_gram(sub, opts, jacobian, chunk, 1, lam0, None),
                        history, extra)
        lam0 = 1e-6  # near the optimum: start almost undamped
    passes, evaluate, counts, fused = _setup(prep, chunk, workers, golub_pereyra=(jacobian == "golub-pereyra"))
    extra["fused"] = fused
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    it = 0
    t = np.full(fm.n_trans, np.nan)
    cost = float("nan")
    try:
        JtJ, Jtr, cost, t = evaluate(r)
        cost0 = cost
        history.append({"iteration": 0, "cost": cost, "step_norm": 0.0})
        dscale = np.zeros(fm.n_rot)
        lam, nu = lam0, 2.0
        for it in range(1, opts.max_iter + 1):
            if np.max(np.abs(Jtr), initial=0.0) <= opts.gtol:
                status, message = Status.CONVERGED_GRAD, "gradient below tolerance"
                it -= 1
                break
            dscale = np.maximum(dscale, np.diag(JtJ))
            Dm = np.diag(np.where(dscale > 0, dscale, 1.0))
            accepted = False
            while True:
                dr = _damped_solve(JtJ + lam * Dm, Jtr, 0.0)
                r_new = r + dr
                new = None
                if np.all(np.isfinite(r_new)):
                    try:
                        new = evaluate(r_new)
                    except np.linalg.LinAlgError:
                        new = None
                cost_new = new[2] if new is not None and np.isfinite(new[2]) else float("inf")
                pred = cost - float(dr @ Jtr) + 0.5 * float(dr @ JtJ @ dr)
                gain = (cost - cost_new) / max(cost - pred, 1e-300)
                accepted = bool(np.isfinite(cost_new) and gain > 0)
                lam, nu = nielsen_update(lam, nu, gain, accepted)
                if accepted or lam > 1e16:
                    break
            step = float(np.linalg.norm(dr))
            if not accepted:
                status, message = Status.CONVERGED_COST, "no decrease possible along the damped step"
                break
            dc = cost - cost_new
            r = r_new
            JtJ, Jtr, cost, t = new
            history.append({"iteration": it, "cost": cost, "step_norm": step, "lambda": lam})
            if step <= opts.xtol * (1.0 + np.linalg.norm(r)):
                status, message = Status.CONVERGED_STEP, f"step below tolerance after {it} iterations"
                break
            if 0 <= dc <= opts.ftol * max(cost, 1e-300):
                status, message = Status.CONVERGED_COST, f"relative cost change below tolerance after {it} iterations"
                break
            if is_diverged(cost, cost0, r, opts):
                status, message = Status.DIVERGED, f"diverged at iteration {it}"
                break
    except np.linalg.LinAlgError as exc:
        status, message = Status.FAILED, f"Gram matrix not positive definite: {exc}"
    finally:
        passes.close()
    eta = fm.join(r, t)
    ok = np.all(np.isfinite(eta))
    return finish(prep, "varpro", eta, status, message, it, history, time.perf_counter() - t0,
                  nfev=counts["passes"] // 2, njev=counts["passes"] // 2,
                  options={"backend": "gram", "jacobian": jacobian}, extra=extra,
                  conditioning=prep.M <= 200_000, cost=cost if ok and np.isfinite(cost) else None)


def _warm_start(prep: Prepared, n: int, solve_sub, history: list, extra: dict) -> np.ndarray:
    """Solve on a fixed random subsample of ``n`` poses (seed 0); the r to continue from."""
    idx = np.sort(np.random.default_rng(0).choice(prep.M, n, replace=False))
    P = prep.P[idx]
    res_sub = solve_sub(dataclasses.replace(prep, Q=prep.Q[idx], P=P, y=P.ravel()))
    extra["warm_start"] = {"poses": n, "iterations": res_sub.iterations, "status": res_sub.status}
    history.extend({**h, "phase": "subsample"} for h in res_sub.history)
    r, _ = prep.free_model.split(res_sub.eta[prep.free])
    return r

"""The thesis's new method (Ives 1995, sec. 4.1–4.3): the default solver.

Each iteration
1. solves the translational parameters in closed form, ``R_B t = P_B − c_B``
   by least squares (eq. 4.3);
2. forms the pseudo-Jacobian ``J_p = ∂R_B/∂r·t + R_B·∂t/∂r`` (eq. 4.8) with
   ``R_B ∂t/∂r = −∂R_B/∂r·t`` solved by least squares (eq. 4.9) — which is
   ``J_p = (I − R_B R_B⁺)·∂(R_B t + c_B)/∂r``, Kaufman's variable-projection
   Jacobian — and takes the Gauss–Newton step ``J_p Δr = E_N`` (eq. 4.5).

``∂R_B/∂r`` is exact (CasADi AD of the symbolic factorisation). Undamped,
like the thesis; a rank-deficient J_p (singular start) gets the minimum-norm
step.
"""

from __future__ import annotations

import time

import numpy as np

from ..result import Status
from .common import Options, Prepared, finish, is_diverged, min_norm_lstsq, optimality, project_out, stop_test
from .rows import gram_fallback_note, separable, stacked_drc

__all__ = ["solve_two_step"]


def solve_two_step(prep: Prepared, opts: Options, backend: str = "auto", chunk: int = 4096,
                   workers: int | None = None, warm_start: int | None = 20000):
    """Run the two-step method on a prepared problem.

    Parameters
    ----------
    backend : {'auto', 'dense', 'gram'}
        ``dense`` stacks R_B (3M × N_T) and uses QR; ``gram`` accumulates the
        small Gram matrices pose-chunk by pose-chunk in compiled kernels
        (memory independent of M; one compiled library per model serves
        every pose count; see :mod:`.streaming`); ``auto`` (the default)
        is ``gram``.
    chunk, workers, warm_start
        Options of the gram backend (:func:`.streaming.two_step_gram`).
    """
    if backend not in ("auto", "dense", "gram"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'gram', got {backend!r}")
    want_gram = backend in ("gram", "auto")
    # orientation rows and per-axis σ need the dense path (auto chooses it; an explicit gram request gets a note);
    # one σ per pose and robust weights run on the Gram kernels (streaming_weighted)
    note = gram_fallback_note(prep) if backend == "gram" else None
    if want_gram and gram_fallback_note(prep) is None:
        from .streaming import two_step_gram
        return two_step_gram(prep, opts, chunk=chunk, workers=workers, warm_start=warm_start)
    fm, kin, Q, y = prep.free_model, prep.kin, prep.Q, prep.y
    t0 = time.perf_counter()
    r, t = fm.split(prep.eta0)
    history = []
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    sp = separable(prep, r)
    cost = 0.5 * float(sp["rho"] @ sp["rho"])
    cost0 = cost
    history.append({"iteration": 0, "cost": cost, "step_norm": 0.0})
    nfev = njev = 1
    it = 0
    for it in range(1, opts.max_iter + 1):
        Dm = stacked_drc(prep, r, sp)
        njev += 1
        Jp = project_out(Dm, sp["Q"])
        dr, rank = min_norm_lstsq(Jp, sp["rho"])
        opt = optimality(Jp, sp["rho"], Jp @ dr)  # at r, before the step
        r_new = r + dr
        sp_new = separable(prep, r_new)
        nfev += 1
        cost_new = 0.5 * float(sp_new["rho"] @ sp_new["rho"])
        step = float(np.linalg.norm(dr))  # rotations only: radians, scale 1
        history.append({"iteration": it, "cost": cost_new, "step_norm": step, "rank_Jp": rank, "optimality": opt})
        bad = is_diverged(cost_new, cost0, r_new, opts)
        if bad:
            status, message = bad, f"diverged at iteration {it} (cost {cost_new:.3g} from {cost0:.3g})"
            break
        r, sp = r_new, sp_new
        dc = cost - cost_new
        cost = cost_new
        stop = stop_test(prep, opts, it, step, dc, cost, opt,
                         opt_new=lambda: optimality(project_out(stacked_drc(prep, r, sp), sp["Q"]), sp["rho"]))
        if stop:
            status, message = stop
            break
    eta = fm.join(r, sp["t"])
    res = finish(prep, "two-step", eta, status, message, it, history, time.perf_counter() - t0,
                 nfev=nfev, njev=njev, options={"backend": "dense"},
                 cost=0.5 * float(sp["rho"] @ sp["rho"]))  # ρ is the residual at (r, t(r))
    if note:
        res.warnings.append(note)
        res.message += " | " + note
    return res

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

Safeguard (``fallback=True``, the default). Kaufman's J_p drops the
curvature term of the exact Jacobian, and the steps are undamped: on a
large residual (a parameter fixed away from its true value, e.g. the
README's ``--fixed tool.tz`` on the PUMA) the Gauss–Newton step can
overshoot, and near a flat direction (axes almost parallel) the method
crawls. When a step raises the cost by more than :data:`RISE_TOL` (the step
is refused), or the cost decrease shrinks by less than a factor
:data:`STALL_RATE` per iteration for :data:`STALL_ITERS` iterations in a
row, the solve continues from the best point with the Golub–Pereyra
Jacobian and Levenberg–Marquardt damping (:func:`.varpro.solve_varpro`) for
the remaining iterations; the result is still ``two-step``, its message and
``extra['fallback']`` say where and why. On the thesis's PUMA and GMF runs
the decrease shrinks by a factor ≈ 0.08 or faster per iteration and the
cost never rises, so they never switch. ``fallback=False`` is the thesis's
method alone.
"""

from __future__ import annotations

import time

import numpy as np

from ..result import Status
from .common import Options, Prepared, finish, is_diverged, min_norm_lstsq, optimality, project_out, stop_test
from .rows import gram_fallback_note, separable, stacked_drc

__all__ = ["solve_two_step", "ProgressWatch", "continue_with_varpro", "RISE_TOL", "STALL_RATE", "STALL_ITERS"]

#: a step that raises the cost by more than this fraction is refused (rounding moves it by ~1e-15)
RISE_TOL = 1e-6
#: a cost decrease larger than this fraction of the previous one counts as slow progress ...
STALL_RATE = 0.5
#: ... and this many slow iterations in a row as a stall (linear convergence too slow to finish)
STALL_ITERS = 5


class ProgressWatch:
    """Decides when the undamped two-step iteration hands over to damped Golub–Pereyra steps."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.prev_dc = float("nan")
        self.slow = 0

    def rise(self, cost: float, cost_new: float) -> str | None:
        """The reason to refuse the step from ``cost`` to ``cost_new``, or None."""
        if self.enabled and cost_new > cost * (1.0 + RISE_TOL):
            return f"the undamped step raised the cost from {cost:.6g} to {cost_new:.6g}"
        return None

    def stall(self, dc: float) -> str | None:
        """After an accepted step with cost decrease ``dc``: the reason to hand over, or None."""
        slow = self.prev_dc > 0 and dc > STALL_RATE * self.prev_dc
        self.slow = self.slow + 1 if slow else 0
        self.prev_dc = dc
        if self.enabled and self.slow >= STALL_ITERS:
            return (f"the cost decrease shrank by less than {STALL_RATE:g}× per iteration for {STALL_ITERS} "
                    "iterations (a flat direction: Kaufman's J_p lacks the curvature term)")
        return None


def continue_with_varpro(prep: Prepared, opts: Options, eta_free: np.ndarray, it: int, history: list[dict],
                         t0: float, nfev: int, njev: int, why: str, dense: bool):
    """Finish a two-step solve from ``eta_free`` (after ``it`` iterations) with damped Golub–Pereyra steps."""
    import dataclasses

    from .varpro import solve_varpro

    sub = dataclasses.replace(prep, eta0_full=prep.full_eta(eta_free))
    o = dataclasses.replace(opts, max_iter=max(opts.max_iter - it, 1))
    res = solve_varpro(sub, o, jacobian="golub-pereyra", backend="dense" if dense else "auto", warm_start=None,
                       statistical=True)
    res.method = "two-step"
    res.eta0 = prep.eta0_full.copy()
    res.history = history + [{**h, "iteration": h["iteration"] + it, "phase": "golub-pereyra"}
                             for h in res.history[1:]]
    res.iterations += it
    res.nfev += nfev
    res.njev += njev
    res.time_s = time.perf_counter() - t0
    res.timings["solve_s"] = res.time_s
    res.options = {"backend": "dense" if dense else "gram", "fallback": True}
    res.extra["fallback"] = {"iteration": it, "reason": why}
    res.message = (f"{why} at iteration {it}: continued with Golub–Pereyra steps and Levenberg–Marquardt "
                   f"damping; " + res.message)
    return res


def solve_two_step(prep: Prepared, opts: Options, backend: str = "auto", chunk: int = 4096,
                   workers: int | None = None, warm_start: int | None = 20000, fallback: bool = True):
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
    fallback : bool
        Hand over to damped Golub–Pereyra steps when a step raises the cost
        or progress stalls (module docstring); False: the thesis's method alone.
    """
    if backend not in ("auto", "dense", "gram"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'gram', got {backend!r}")
    want_gram = backend in ("gram", "auto")
    # orientation rows and per-axis σ need the dense path (auto chooses it; an explicit gram request gets a note);
    # one σ per pose and robust weights run on the Gram kernels (streaming_weighted)
    note = gram_fallback_note(prep) if backend == "gram" else None
    if want_gram and gram_fallback_note(prep) is None:
        from .streaming import two_step_gram
        return two_step_gram(prep, opts, chunk=chunk, workers=workers, warm_start=warm_start, fallback=fallback)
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
    watch, handover = ProgressWatch(fallback), None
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
        handover = watch.rise(cost, cost_new) if not bad else None
        if handover:  # refuse the step: continue from r
            history.pop()
            break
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
        handover = watch.stall(dc)
        if handover:
            break
    eta = fm.join(r, sp["t"])
    if handover:
        return continue_with_varpro(prep, opts, eta, it, history, t0, nfev, njev, handover, dense=True)
    res = finish(prep, "two-step", eta, status, message, it, history, time.perf_counter() - t0,
                 nfev=nfev, njev=njev, options={"backend": "dense"},
                 cost=0.5 * float(sp["rho"] @ sp["rho"]))  # ρ is the residual at (r, t(r))
    if note:
        res.warnings.append(note)
        res.message += " | " + note
    return res

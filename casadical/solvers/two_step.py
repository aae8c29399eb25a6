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

One loop (:func:`two_step_loop`) runs on either evaluator (:mod:`casadical.evaluators`):
the dense one (the stacked R_B and J_p, QR and SVD) or the Gram one (chunked
Gram matrices in compiled kernels, memory independent of M).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..evaluators import Evaluator
from ..result import Status
from ..signals import checkpoint
from .common import Options, Prepared, finish, is_diverged, layout, may_stop, residual_floor, split_join, stop_test
from .rows import gram_fallback_note

__all__ = [
    "RISE_TOL",
    "STALL_ITERS",
    "STALL_RATE",
    "ProgressWatch",
    "continue_with_varpro",
    "solve_two_step",
    "two_step_loop",
]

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
            return (
                f"the cost decrease shrank by less than {STALL_RATE:g}× per iteration for {STALL_ITERS} "
                "iterations (a flat direction: Kaufman's J_p lacks the curvature term)"
            )
        return None


def continue_with_varpro(
    prep: Prepared,
    opts: Options,
    eta_free: np.ndarray,
    it: int,
    history: list[dict],
    t0: float,
    nfev: int,
    njev: int,
    why: str,
    dense: bool,
):
    """Finish a two-step solve from ``eta_free`` (after ``it`` iterations) with damped Golub–Pereyra steps."""
    import dataclasses

    from .varpro import solve_varpro

    sub = dataclasses.replace(prep, eta0_full=prep.full_eta(eta_free))
    o = dataclasses.replace(opts, max_iter=max(opts.max_iter - it, 1))
    res = solve_varpro(
        sub, o, jacobian="golub-pereyra", backend="dense" if dense else "auto", warm_start=None, statistical=True
    )
    res.method = "two-step"
    res.eta0 = prep.eta0_full.copy()
    res.history = history + [{**h, "iteration": h["iteration"] + it, "phase": "golub-pereyra"} for h in res.history[1:]]
    res.iterations += it
    res.nfev += nfev
    res.njev += njev
    res.time_s = time.perf_counter() - t0
    res.timings["solve_s"] = res.time_s
    res.options = {"backend": "dense" if dense else "gram", "fallback": True}
    res.extra["fallback"] = {"iteration": it, "reason": why}
    res.message = (
        f"{why} at iteration {it}: continued with Golub–Pereyra steps and Levenberg–Marquardt damping; " + res.message
    )
    return res


def solve_two_step(
    prep: Prepared,
    opts: Options,
    backend: str = "auto",
    chunk: int = 4096,
    workers: int | None = None,
    warm_start: int | None = 20000,
    fallback: bool = True,
):
    """Run the two-step method on a prepared problem.

    Parameters
    ----------
    backend : {'auto', 'dense', 'gram'}
        ``dense`` stacks R_B (3M × N_T) and uses QR; ``gram`` accumulates the
        small Gram matrices pose-chunk by pose-chunk in compiled kernels
        (memory independent of M; one compiled library per model serves
        every pose count; see :mod:`casadical.evaluators.gram`); ``auto`` (the
        default) is ``gram``. Orientation rows and per-axis σ need the dense
        path (``auto`` chooses it; an explicit ``gram`` request gets a note);
        one σ per pose and robust weights run on the Gram kernels.
    chunk, workers
        Poses per kernel call; processes for large M (default: all cores).
    warm_start : int or None
        Gram backend: if M exceeds 5× this, first iterate on a fixed random
        subsample of this many poses (seed 0), then continue on all poses: the
        result is the full-data optimum, reached with fewer full passes.
    fallback : bool
        Hand over to damped Golub–Pereyra steps when a step raises the cost
        or progress stalls (module docstring); False: the thesis's method alone.
    """
    if backend not in ("auto", "dense", "gram"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'gram', got {backend!r}")
    note = gram_fallback_note(prep) if backend == "gram" else None
    gram = backend in ("gram", "auto") and gram_fallback_note(prep) is None
    return _two_step(prep, opts, gram, chunk, workers, warm_start, fallback, note)


def _two_step(
    prep: Prepared,
    opts: Options,
    gram: bool,
    chunk: int,
    workers: int | None,
    warm_start: int | None,
    fallback: bool,
    note: str | None = None,
):
    from .varpro import evaluator, warm_start_r

    t0 = time.perf_counter()
    r = prep.eta0[layout(prep)["rot"]]
    history: list[dict] = []
    extra: dict = {"backend": "gram", "chunk": chunk} if gram else {}
    if gram and warm_start and prep.M > 5 * warm_start:
        r = warm_start_r(
            prep, warm_start, lambda sub: _two_step(sub, opts, True, chunk, 1, None, fallback), history, extra
        )
    ev = evaluator(prep, gram, chunk, workers)
    if gram:
        extra["fused"] = ev.fused
    p, it, status, message, handover = two_step_loop(prep, opts, ev, r, history, ProgressWatch(fallback))
    r, t = (p.r, p.t) if p is not None else (r, np.full(len(layout(prep)["trans"]), np.nan))
    eta = split_join(prep, r, t)
    if handover and np.all(np.isfinite(eta)):
        res = continue_with_varpro(prep, opts, eta, it, history, t0, ev.nfev, ev.njev, handover, dense=not gram)
        res.extra.update(extra)
        return res
    ev.finish(r, eta)
    ok = np.all(np.isfinite(eta)) and p is not None and np.isfinite(p.cost)
    res = finish(
        prep,
        "two-step",
        eta,
        status,
        message,
        it,
        history,
        time.perf_counter() - t0,
        nfev=ev.nfev,
        njev=ev.njev,
        options={"backend": ev.kind},
        extra=extra,
        conditioning=True,
        cost=p.cost if ok else None,
    )  # ρ is the residual at (r, t(r))
    if note:
        res.warnings.append(note)
        res.message += " | " + note
    return res


def two_step_loop(
    prep: Prepared, opts: Options, ev: Evaluator, r: np.ndarray, history: list[dict], watch: ProgressWatch
):
    """The two-step iteration from r on an evaluator.

    Each iteration: t(r) (eq. 4.3), then the Gauss–Newton step J_p Δr = ρ
    (eq. 4.5; the evaluator solves it: SVD of J_p, or the normal equations with
    a tiny Levenberg damping, 10⁻¹⁰ of the largest diagonal entry, for the
    PUMA's singular nominal start). With the Gram evaluator, whose points
    bring their step and optimality, the stopping tests run before each step
    too. Appends to ``history``; closes the evaluator.

    Returns
    -------
    (last accepted point or None, iterations, status, message, handover reason or None)
    """
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    floor = residual_floor(prep)  # per problem, not per iteration
    it, p, handover, tag, eager = 0, None, None, ev.row_tag, ev.normal_step
    try:
        p = ev.start(r)
        cost0 = p.cost
        history.append({"iteration": 0, "cost": p.cost, "step_norm": 0.0, **tag})
        for it in range(1, opts.max_iter + 1):
            checkpoint()  # a Ctrl-C swallowed inside a CasADi call (casadical.signals)
            dr, opt, info = p.gauss_newton()
            step = math.sqrt(float(dr @ dr))  # rotations only: radians, scale 1
            # the shared tests before the step (no cost test: dc < 0); they can stop only at optimality
            # ≤ gtol or a step ≤ xtol (stop_test's branches), so the call is skipped otherwise
            if eager and (step <= opts.xtol or opt <= opts.gtol):
                stop = stop_test(prep, opts, it, step, -1.0, p.cost, opt, floor=floor)
                if stop:
                    status, message = stop
                    history.append({"iteration": it, "cost": p.cost, "step_norm": step, **tag})
                    break
            q = ev.point(p.r + dr)
            if q is None:
                status, message = Status.NONFINITE, f"non-finite step at iteration {it}"
                break
            bad = is_diverged(q.cost, cost0, q.t, opts)
            handover = watch.rise(p.cost, q.cost) if not bad else None
            if handover:  # refuse the step: continue from r
                break
            history.append({"iteration": it, "cost": q.cost, "step_norm": step, **info, **tag})
            if bad:
                status, message = bad, f"diverged at iteration {it} (cost {q.cost:.3g} from {cost0:.3g})"
                break
            dc, p = p.cost - q.cost, q
            if eager:  # the optimality at the new point comes with it
                opt_q = p.gauss_newton()[1]
                stop = (
                    stop_test(prep, opts, it, step, dc, p.cost, opt_q, floor=floor)
                    if may_stop(opts, step, dc, p.cost, opt_q)
                    else None
                )
            else:  # the optimality at r (one step behind); at the new point only if a test needs it
                stop = stop_test(
                    prep,
                    opts,
                    it,
                    step,
                    dc,
                    p.cost,
                    opt,
                    floor=floor,
                    opt_new=lambda p=p: p.gauss_newton(count=False)[1],
                )
            if stop:
                status, message = stop
                break
            handover = watch.stall(dc)
            if handover:
                break
    except ev.errors as exc:
        status, message = Status.FAILED, f"Gram matrix not positive definite: {exc}"
    finally:
        ev.close()
    return p, it, status, message, handover

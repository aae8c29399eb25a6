"""The standard method (Ives 1995, sec. 2.3): Gauss–Newton on all parameters at once.

Rows are the position errors (eq. 2.12), weighted by 1/σ when σ is given,
and with orientation rows (``--orientation joint``) also the rotation
residuals log(R_predᵀR_meas) / σ_rot (:mod:`.rows`). Each iteration solves ``E = −J Δη`` (eq. 2.10) in the
least-squares sense, optionally with the columns of J scaled:

* ``scaling='none'`` — as is;
* ``'thesis'`` — translational columns × Σ|t| (sec. 3.2.1.2);
* ``'column-norm'`` — unit-norm columns;
* ``'optimal'`` — the SDP-optimal diagonal scaling of
  :func:`casadical.conditioning.optimal_scaling`, computed once.

``linear_solver='qr'`` uses an orthogonal factorisation;
``'normal'`` forms JᵀJ and solves it by Gaussian elimination with partial
pivoting, as 1995 codes did. ``precision='float32'`` does that linear algebra
in single precision, to study the thesis's numerics (residuals and Jacobians
are still evaluated in double precision). To keep every stopping threshold
100× above single precision's rounding level (~10⁻⁷), float32 raises
``xtol`` and ``ftol`` to at least 10⁻⁵, ``gtol`` to 10⁻³, ``otol`` to 10⁻² and
takes the rounding level of the residual from single precision — so a float32
run stops earlier than a float64 one by design, not only because of its
arithmetic.

Every iteration checks the rank of the (scaled) J by SVD; a rank-deficient
J (e.g. the PUMA's singular nominal start) gets the minimum-norm step.
Stopping is shared with the other solvers (:func:`.common.stop_test`): the
step test scales rotations by 1 rad and translations by the data's length
scale, and convergence needs first-order optimality.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from ..conditioning import column_norm_scaling, thesis_scaling
from ..methods import get as _entry
from ..result import Status
from ..signals import checkpoint
from .common import Options, Prepared, finish, is_diverged, optimality, residual_floor, step_scales, stop_test
from .rows import residual_jacobian, rows_active

__all__ = ["solve_standard", "SCALINGS", "LINEAR_SOLVERS", "PRECISIONS"]

# the choices are the method registry's (casadical.methods): one list for the CLI, the spec parser and this check
SCALINGS, LINEAR_SOLVERS, PRECISIONS = (
    _entry("standard").options[k].choices for k in ("scaling", "linear_solver", "precision")
)

#: cut-off of singular values (relative to σmax of the scaled J) for the minimum-norm step
STEP_RCOND = 1e-9


def _solve_step(A: np.ndarray, b: np.ndarray, linear_solver: str, dtype) -> tuple[np.ndarray, int, str]:
    """Least-squares A z ≈ b; minimum-norm when A is rank-deficient. Returns (z, rank, how)."""
    import scipy.linalg as sla  # imported when used: ~0.2 s per CLI start otherwise

    A = A.astype(dtype, copy=False)
    b = b.astype(dtype, copy=False)
    s = np.linalg.svd(A, compute_uv=False)
    rank = int(np.sum(s > STEP_RCOND * s[0])) if s.size else 0
    if rank < A.shape[1]:
        z = np.linalg.lstsq(A, b, rcond=STEP_RCOND)[0]
        return z.astype(float), rank, "min-norm"
    if linear_solver == "normal":
        N = A.T @ A
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", sla.LinAlgWarning)
                z = sla.solve(N, A.T @ b, assume_a="gen", check_finite=True)
            if caught:  # Gaussian elimination went ahead on an ill-conditioned JᵀJ, as 1995 codes did
                return z.astype(float), rank, "normal (ill-conditioned)"
        except (np.linalg.LinAlgError, ValueError):
            z = np.linalg.lstsq(A, b, rcond=STEP_RCOND)[0]
            return z.astype(float), rank, "min-norm (normal equations singular)"
        return z.astype(float), rank, "normal"
    Qf, Rf = np.linalg.qr(A)
    z = sla.solve_triangular(Rf, Qf.T @ b)
    return z.astype(float), rank, "qr"


def _check_choices(scaling: str, linear_solver: str, precision: str) -> None:
    if scaling not in SCALINGS:
        raise ValueError(f"scaling must be one of {SCALINGS}, got {scaling!r}")
    if linear_solver not in LINEAR_SOLVERS:
        raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {linear_solver!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")


def _tolerances(prep: Prepared, opts: Options, dtype) -> tuple:
    """(xtol, ftol, gtol, otol, residual floor) for the precision of the solve."""
    xtol, ftol, gtol, otol, floor = opts.xtol, opts.ftol, opts.gtol, opts.otol, None
    if dtype is np.float32:  # single precision: thresholds 100× above its rounding level too
        xtol, ftol, gtol, otol = max(xtol, 1e-5), max(ftol, 1e-5), max(gtol, 1e-3), max(otol, 1e-2)
        floor = residual_floor(prep, float(np.finfo(np.float32).eps), ulps=1e2)
    return xtol, ftol, gtol, otol, floor


class _Scaler:
    """The column scaling D of each iteration; the SDP-optimal one is computed once (at the start)."""

    def __init__(self, scaling: str, fm) -> None:
        self.scaling, self.fm, self.D_opt = scaling, fm, None

    def __call__(self, eta: np.ndarray, Je: np.ndarray) -> np.ndarray:
        if self.scaling == "none":
            return np.ones(self.fm.n_params)
        if self.scaling == "thesis":
            return thesis_scaling(self.fm, eta)
        if self.scaling == "column-norm":
            return column_norm_scaling(Je)
        if self.D_opt is not None:
            return self.D_opt
        from ..conditioning import optimal_scaling

        D_try, info = optimal_scaling(Je)
        if not info.get("singular", False):
            self.D_opt = D_try
        return D_try


def solve_standard(
    prep: Prepared, opts: Options, scaling: str = "none", linear_solver: str = "qr", precision: str = "float64"
):
    """Run the standard method on a prepared problem (rows as in ``prep.rows``)."""
    _check_choices(scaling, linear_solver, precision)
    dtype = np.float32 if precision == "float32" else np.float64
    xtol, ftol, gtol, otol, floor = _tolerances(prep, opts, dtype)
    p = prep
    pose_rows = rows_active(prep)
    fm, kin, Q = p.free_model, p.kin, p.Q

    def residual_jac(eta):
        if pose_rows:
            return residual_jacobian(p, eta)
        pos, J = kin.jacobian_batch(eta, Q)
        return p.y - pos, -J

    t0 = time.perf_counter()
    eta = p.eta0.copy()
    e, Je = residual_jac(eta)
    cost = cost0 = 0.5 * float(e @ e)
    history = [{"iteration": 0, "cost": cost, "step_norm": 0.0}]
    nfev = njev = 1
    status, message = Status.MAX_ITER, f"iteration limit {opts.max_iter} reached"
    it = 0
    last_D = np.ones(fm.n_params)
    s_scale = step_scales(fm, p)
    scale = _Scaler(scaling, fm)
    for it in range(1, opts.max_iter + 1):
        checkpoint()  # a Ctrl-C swallowed inside a CasADi call (casadical.signals)
        D = last_D = scale(eta, Je)
        z, rank, how = _solve_step(Je * D, -e, linear_solver, dtype)
        # optimality at eta, before the step (measured in double precision whatever the solve's precision)
        opt = optimality(Je, e, None if dtype is np.float32 else (Je * D) @ z)
        d_eta = D * z
        eta_new = eta + d_eta
        if not np.all(np.isfinite(eta_new)):
            status, message = Status.NONFINITE, f"non-finite step at iteration {it} ({how} solve)"
            history.append({"iteration": it, "cost": float("nan"), "step_norm": float("nan"), "solve": how})
            break
        e_new, Je_new = residual_jac(eta_new)
        nfev += 1
        njev += 1
        cost_new = 0.5 * float(e_new @ e_new)
        step = float(np.linalg.norm(d_eta))
        history.append(
            {"iteration": it, "cost": cost_new, "step_norm": step, "rank": rank, "solve": how, "optimality": opt}
        )
        bad = is_diverged(cost_new, cost0, eta_new, opts)
        if bad:
            status, message = bad, f"diverged at iteration {it} (cost {cost_new:.3g} from {cost0:.3g})"
            break
        dc = cost - cost_new
        eta, e, Je, cost = eta_new, e_new, Je_new, cost_new
        stop = stop_test(
            p,
            opts,
            it,
            float(np.linalg.norm(d_eta / s_scale)),
            dc,
            cost,
            opt,
            gtol,
            ftol,
            xtol,
            otol,
            floor,
            opt_new=lambda: optimality(Je, e),
        )
        if stop:
            status, message = stop
            break
    joint = pose_rows and prep.rows is not None and prep.rows.joint
    extra = {
        "rows": ("weighted position + orientation" if joint else "weighted position")
        if pose_rows
        else "position (eq. 2.12)"
    }
    res = finish(
        p,
        "standard",
        eta,
        status,
        message,
        it,
        history,
        time.perf_counter() - t0,
        nfev=nfev,
        njev=njev,
        options={"scaling": scaling, "linear_solver": linear_solver, "precision": precision},
        extra=extra,
        scaling=None if scaling == "none" else last_D,
        cost=cost,
    )  # ½eᵀe of the rows solved, at eta
    return res

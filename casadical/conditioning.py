"""Condition numbers and column scalings of calibration Jacobians.

The thesis (eq. 3.2) defines cond(A) = λmax/λmin but quotes numbers that
look like σmax/σmin for some matrices: every function here reports both
conventions, ``sigma`` = σmax/σmin of A and ``eig`` = λmax/λmin of AᵀA
(= sigma²). Which one the thesis's numbers are is an empirical question:
its PUMA values for J_p (1606) and R_B (8) match ``sigma`` at the nominal
start (see results/REPORT.md), although its eq. 3.2 and the phrase "after
the least squares method was applied" suggest ``eig``.

Beyond the thesis (which left "the optimal scale factor" as further
research, sec. 6) :func:`optimal_scaling` computes the diagonal column
scaling that minimises cond(J·diag(D)) exactly, by a semidefinite program.

Conventions
-----------
A scaling is a vector ``D`` of column factors: the scaled matrix is
``J * D`` (= J·diag(D)). Multiplying the columns of the translational
parameters by L is the same as expressing those parameters in units of
L mm, which is what the thesis's sec. 3.2.1.2 scaling does with L = Σ|t|.
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from .model import RobotModel

if TYPE_CHECKING:  # pragma: no cover
    from .kinematics import Kinematics

__all__ = [
    "condition_numbers",
    "thesis_scaling",
    "column_norm_scaling",
    "optimal_scaling",
    "SINGULAR_RTOL",
    "pseudo_jacobian",
    "calibration_matrices",
    "characteristic_length_scaling",
    "characteristic_lengths",
    "best_characteristic_length",
    "scaling_summary",
    "conditioning_report",
    "positive_definite",
]

#: σmin/σmax of the column-normalised J below which J is treated as singular
SINGULAR_RTOL = 1e-10


def _numpy_cholesky():
    """numpy's private Cholesky gufunc, which ``np.linalg.cholesky`` calls inside ~5 µs of argument checks
    and ``errstate`` (a 12 × 12 or 27 × 27 Gram matrix of a small fit); None where numpy lacks it."""
    try:
        from numpy.linalg import _umath_linalg

        return _umath_linalg.cholesky_lo
    except (ImportError, AttributeError):
        return None


_CHOLESKY = _numpy_cholesky()


def positive_definite(B: np.ndarray) -> bool:
    """Whether the symmetric ``B`` has a Cholesky factorisation (LAPACK's dpotrf; ``B`` is not changed).

    The proofs of good conditioning use it on a shifted Gram matrix: a factorisation of AᵀA − δ·I shows
    λmin(AᵀA) > δ without computing eigenvalues (:func:`casadical.problem.StatisticalStop`'s test, the
    fit statistics' range basis). A NaN factor counts as a failure (it need not raise).
    """
    if _CHOLESKY is not None:
        with np.errstate(all="ignore"):  # a failed factorisation is NaN (numpy's wrapper raises on the flag)
            return math.isfinite(float(_CHOLESKY(B, signature="d->d").trace()))
    try:
        return bool(np.isfinite(np.trace(np.linalg.cholesky(B))))
    except np.linalg.LinAlgError:
        return False


def condition_numbers(A: np.ndarray) -> dict[str, float]:
    """σmax/σmin of A and λmax/λmin of AᵀA (inf when singular).

    Returns
    -------
    dict with keys ``sigma`` and ``eig``.
    """
    A = np.asarray(A, dtype=float)
    if A.size == 0:
        return {"sigma": float("nan"), "eig": float("nan")}
    s = np.linalg.svd(A, compute_uv=False)
    smin = s[-1] if A.shape[0] >= A.shape[1] else 0.0
    sig = float(s[0] / smin) if smin > 0 else float("inf")
    return {"sigma": sig, "eig": sig**2}


def thesis_scaling(model: RobotModel, eta: np.ndarray) -> np.ndarray:
    """Sec. 3.2.1.2 scaling: translational columns × S, S = Σ|t| (mm); rotational columns × 1.

    Multiplying a translational column by S is the same as expressing those
    parameters in units of S mm.
    """
    eta = np.asarray(eta, dtype=float)
    D = np.ones(model.n_params)
    ti = model.trans_index
    S = float(np.sum(np.abs(eta[ti]))) if len(ti) else 1.0
    D[ti] = S if S > 0 else 1.0
    return D


def column_norm_scaling(J: np.ndarray) -> np.ndarray:
    """Scale factors making every column of J D unit-norm (zero columns → 1)."""
    n = np.linalg.norm(np.asarray(J, float), axis=0)
    return np.where(n > 0, 1.0 / np.where(n > 0, n, 1.0), 1.0)


# ---------------------------------------------------------------------------
# optimal scaling by semidefinite programming


def _sdp_weights(R: np.ndarray, solver: str) -> tuple[np.ndarray | None, float, str]:
    """min s s.t. I ⪯ R diag(w) Rᵀ ⪯ s I; returns (w, s, status)."""
    import cvxpy as cp

    n = R.shape[1]
    w = cp.Variable(n)
    s = cp.Variable()
    M = R @ cp.diag(w) @ R.T
    M = (M + M.T) / 2  # symmetric by construction; makes it explicit for cvxpy
    I = np.eye(R.shape[0])
    prob = cp.Problem(cp.Minimize(s), [M - I >> 0, s * I - M >> 0, w >= 0])
    kw: dict[str, Any] = {}
    if solver == "SCS":
        kw = {"eps": 1e-9, "max_iters": 20000}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "solution may be inaccurate": we check the result by SVD
        prob.solve(solver=solver, **kw)
    if w.value is None or s.value is None:
        return None, float("inf"), str(prob.status)
    return np.maximum(np.asarray(w.value, float).ravel(), 0.0), float(s.value), str(prob.status)


def _solver_list(solver: str | None) -> list[str]:
    import cvxpy as cp

    installed = set(cp.installed_solvers())
    if solver is not None:
        s = solver.upper()
        if s not in installed:
            raise ValueError(f"SDP solver {solver!r} is not installed; installed: {sorted(installed)}")
        return [s]
    return [s for s in ("CLARABEL", "SCS") if s in installed]


def optimal_scaling(
    J: np.ndarray, solver: str | None = None, rtol: float = SINGULAR_RTOL, refine: int = 2
) -> tuple[np.ndarray, dict]:
    """Column scaling D minimising cond(J·diag(D)) (2-norm), by an SDP.

    Method: precondition J by unit-norm columns (A = J·diag(d0)); take the
    n×n R of a QR of A, so that A·diag(D') and R·diag(D') have the same
    singular values and cond(A D')² = λmax/λmin of R diag(w) Rᵀ with
    w = D'². Minimise s over (w, s) subject to I ⪯ R diag(w) Rᵀ ⪯ s·I
    (homogeneous, so λmin ≥ 1 fixes the scale): a linear SDP. Then
    D = d0·√w and the optimal cond is √s. The SDP is re-solved ``refine``
    times with the current D as preconditioner (this recovers digits the
    interior-point solver loses when cond is large); the best D measured by
    SVD is kept.

    Parameters
    ----------
    J : ndarray (m, n), m ≥ n
    solver : {'CLARABEL', 'SCS'}, optional
        Default: Clarabel, falling back to SCS if Clarabel fails.
    rtol : float
        J is treated as singular when σmin/σmax of the column-normalised
        J is below ``rtol``.
    refine : int
        Extra SDP passes with the current solution as preconditioner.

    Returns
    -------
    D : ndarray (n,)
        Column factors, normalised so that their geometric mean is 1
        (cond is invariant to a common factor). For a singular J the
        column-norm scaling is returned.
    info : dict
        ``cond_opt`` (σ ratio of J·diag(D), measured by SVD),
        ``cond_opt_eig`` (its square, λ ratio), ``cond_sdp`` (√s reported by
        the solver), ``cond_before`` (σ ratio of J), ``cond_colnorm``,
        ``solver``, ``status``, ``singular``, ``message``, ``passes``.

    Notes
    -----
    The optimal D need not be unique (the SDP optimum can be degenerate);
    the optimal cond is. Column-norm scaling is within a factor √n of the
    optimum (van der Sluis, 1969).
    """
    J = np.asarray(J, dtype=float)
    if J.ndim != 2 or J.shape[1] == 0:
        raise ValueError(f"J must be a 2-D matrix with at least one column, got shape {J.shape}")
    m, n = J.shape
    d0 = column_norm_scaling(J)
    A = J * d0
    before = condition_numbers(J)["sigma"] if m >= n else float("inf")
    info: dict[str, Any] = {
        "cond_before": before,
        "cond_colnorm": float("inf"),
        "cond_opt": float("inf"),
        "cond_opt_eig": float("inf"),
        "cond_sdp": float("inf"),
        "solver": None,
        "status": "not solved",
        "singular": False,
        "message": "",
        "passes": 0,
    }
    sv = np.linalg.svd(A, compute_uv=False) if m >= n else np.zeros(n)
    zero_cols = np.linalg.norm(J, axis=0) == 0
    if m < n or zero_cols.any() or sv[-1] <= rtol * sv[0]:
        why = (
            f"J has fewer rows ({m}) than columns ({n})"
            if m < n
            else f"J has zero column(s) {np.flatnonzero(zero_cols).tolist()}"
            if zero_cols.any()
            else f"σmin/σmax of the column-normalised J is {sv[-1] / sv[0]:.3g} ≤ {rtol:g}"
        )
        info.update(
            singular=True,
            status="singular",
            message=f"J is (numerically) singular ({why}): no scaling makes it regular; "
            "returned the column-norm scaling. Check identifiability "
            "(casadical identifiability) or evaluate J at non-degenerate parameters.",
        )
        return d0, info
    info["cond_colnorm"] = float(sv[0] / sv[-1])

    best_D, best_c, errors = _sdp_passes(J, d0, info, _solver_list(solver), refine)
    if info["solver"] is None:
        info["message"] = "SDP failed (" + "; ".join(errors) + "); returned the column-norm scaling"
        info["status"] = "failed"
    best_D = best_D / np.exp(np.mean(np.log(best_D)))
    info["cond_opt"] = float(best_c)
    info["cond_opt_eig"] = float(best_c) ** 2
    if not info["message"]:
        info["message"] = (
            f"optimal cond {best_c:.6g} (σ ratio) vs {before:.6g} unscaled and "
            f"{info['cond_colnorm']:.6g} column-normalised ({info['solver']})"
        )
    return best_D, info


def _sdp_passes(
    J: np.ndarray, d0: np.ndarray, info: dict[str, Any], solvers: list[str], refine: int
) -> tuple[np.ndarray, float, list[str]]:
    """The SDP of :func:`optimal_scaling`, re-solved with the best D so far as preconditioner.

    Tries ``solvers`` in turn until one succeeds; updates ``info`` (``passes``,
    ``solver``, ``status``, ``cond_sdp``). Returns (best D, its σ ratio, errors).
    """
    best_D, best_c = d0.copy(), info["cond_colnorm"]
    errors: list[str] = []
    for name in solvers:
        pre = d0.copy()
        for _ in range(1 + max(0, int(refine))):
            R = cast(np.ndarray, np.linalg.qr(J * pre, mode="r"))  # numpy's stubs: a QRResult for every mode
            try:
                w, s, status = _sdp_weights(R, name)
            except Exception as exc:  # solver crash: try the next one
                errors.append(f"{name}: {exc}")
                break
            if w is None or not np.all(np.isfinite(w)) or not np.all(w > 0):
                errors.append(f"{name}: status {status}")
                break
            info["passes"] += 1
            D = pre * np.sqrt(w)
            c = condition_numbers(J * D)["sigma"]
            if info["solver"] is None:
                info.update(solver=name, status=status)
            improved = c < best_c * (1 - 1e-7)
            if c < best_c:
                best_D, best_c = D, c
                info["cond_sdp"] = math.sqrt(max(s, 0.0))
            if not improved and info["passes"] > 1:
                break
            pre = best_D / np.exp(np.mean(np.log(best_D)))
        if info["solver"] is not None:
            break
    return best_D, best_c, errors


# ---------------------------------------------------------------------------
# two-step matrices


def _project_out(D: np.ndarray, R_B: np.ndarray) -> np.ndarray:
    """(I − R_B R_B⁺)·D: D with its component in the range of R_B removed."""
    if R_B.shape[1] == 0:
        return D
    return D - R_B @ np.linalg.lstsq(R_B, D, rcond=None)[0]


def pseudo_jacobian(
    kin: Kinematics, r: np.ndarray, t: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two-step pseudo-Jacobian J_p (eq. 4.8) and R_B, c_B (eq. 4.3).

    J_p = D + R_B·∂t/∂r with R_B·∂t/∂r = −D (eq. 4.9 solved by least
    squares), i.e. J_p = (I − R_B R_B⁺)·D with D = ∂(R_B t + c_B)/∂r: the
    variable-projection Jacobian of Kaufman (1975).

    Parameters
    ----------
    kin : Kinematics
    r, t : ndarray
        Rotational and translational parameters (rad, mm).
    Q : ndarray (M, n)
        Joint values, internal units.

    Returns
    -------
    J_p : ndarray (3M, N_R)
    R_B : ndarray (3M, N_T)
    c_B : ndarray (3M,)
    """
    R_B, c_B = kin.rc_batch(r, Q)
    return _project_out(kin.drc_batch(r, t, Q), R_B), R_B, c_B


def calibration_matrices(
    kin: Kinematics, model: RobotModel, eta: np.ndarray, Q: np.ndarray, y: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The matrices whose conditioning the thesis discusses, at ``eta``.

    Returns ``J`` (∂p/∂eta, 3M × N), ``J_thesis`` and ``J_colnorm`` (J with
    the thesis's and with unit-norm column scaling), and — if the model has
    both kinds of parameters — ``Jp`` (eq. 4.8) and ``RB`` (eq. 4.3). With
    measured positions ``y`` (3M,), J_p is taken at t(r) = R_B⁺(y − c_B),
    the point where the two-step method evaluates it; otherwise at eta's t.
    """
    eta = np.asarray(eta, float)
    _, J = kin.jacobian_batch(eta, Q)
    mats = {"J": J, "J_thesis": J * thesis_scaling(model, eta), "J_colnorm": J * column_norm_scaling(J)}
    if model.n_rot and model.n_trans:
        r, t = model.split(eta)
        R_B, c_B = kin.rc_batch(r, Q)
        if y is not None:
            t = np.linalg.lstsq(R_B, np.asarray(y, float) - c_B, rcond=None)[0]
        mats["Jp"] = _project_out(kin.drc_batch(r, t, Q), R_B)
        mats["RB"] = R_B
    return mats


# ---------------------------------------------------------------------------
# simple rules: one characteristic length for all translations


def characteristic_length_scaling(model: RobotModel, L: float) -> np.ndarray:
    """Rotational columns × 1, translational columns × L (translations in units of L mm)."""
    D = np.ones(model.n_params)
    D[model.trans_index] = float(L)
    return D


def characteristic_lengths(model: RobotModel, eta: np.ndarray, positions: np.ndarray | None = None) -> dict[str, float]:
    """Candidate characteristic lengths L (mm) of simple scaling rules.

    Returns
    -------
    dict
        ``thesis_sum_abs_t``: Σ|t| over the identified translations (sec. 3.2.1.2);
        ``mean_link_length``: mean over joint groups (and the tool) of the
        Euclidean length of the group's translations (identified and known),
        groups of zero length left out;
        ``rms_tool_distance``: RMS distance of the tool point from the base
        over the poses (needs ``positions`` (M, 3) in mm).
    """
    eta = np.asarray(eta, float)
    out = {"thesis_sum_abs_t": float(np.sum(np.abs(eta[model.trans_index])))}
    vals = dict(zip(model.names, eta))
    groups: dict[str, np.ndarray] = {}
    for e in model.elements:
        if e.kind != "T" or e.is_active:
            continue
        v = vals.get(e.name, e.value) if e.is_identified else e.value
        vec = groups.setdefault(e.group, np.zeros(3))
        vec[e.axis_index] += v
    lengths = [float(np.linalg.norm(v)) for v in groups.values() if np.linalg.norm(v) > 0]
    out["mean_link_length"] = float(np.mean(lengths)) if lengths else float("nan")
    if positions is not None:
        P = np.asarray(positions, float).reshape(-1, 3)
        out["rms_tool_distance"] = float(np.sqrt(np.mean(np.sum(P**2, axis=1))))
    return out


def best_characteristic_length(
    J: np.ndarray, model: RobotModel, bounds_mm: tuple[float, float] = (1e-2, 1e6)
) -> tuple[float, float]:
    """The single L minimising cond(J·diag(1 | L)) (1-D search in log L).

    Returns
    -------
    (L_mm, cond_sigma)
    """
    from scipy.optimize import minimize_scalar

    def f(logL: float) -> float:
        return math.log(condition_numbers(J * characteristic_length_scaling(model, math.exp(logL)))["sigma"])

    lo, hi = math.log(bounds_mm[0]), math.log(bounds_mm[1])
    grid = np.linspace(lo, hi, 61)
    vals = [f(g) for g in grid]
    k = int(np.argmin(vals))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    res = minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 1e-6})
    x = float(res.x) if res.fun <= vals[k] else float(grid[k])
    return math.exp(x), math.exp(min(res.fun, vals[k]))


def scaling_summary(D: np.ndarray, model: RobotModel) -> dict[str, float]:
    """Geometric means of D over rotational and translational columns.

    Their ratio (translational / rotational) is the characteristic length
    L (mm per rad) of an equivalent two-group scaling.
    """
    D = np.asarray(D, float)
    g_r = float(np.exp(np.mean(np.log(D[model.rot_index])))) if model.n_rot else float("nan")
    g_t = float(np.exp(np.mean(np.log(D[model.trans_index])))) if model.n_trans else float("nan")
    return {"geomean_rot": g_r, "geomean_trans": g_t, "L_equivalent_mm": g_t / g_r}


def conditioning_report(
    kin: Kinematics, model: RobotModel, eta: np.ndarray, Q: np.ndarray, solver: str | None = None, optimal: bool = True
) -> dict[str, Any]:
    """Condition numbers of J and of the two-step matrices at ``eta``.

    Returns
    -------
    dict
        ``cond_J``, ``cond_J_thesis``, ``cond_J_colnorm``, ``cond_J_optimal``,
        ``cond_Jp``, ``cond_Jp_colnorm``, ``cond_RB`` as σmax/σmin and the
        same keys with suffix ``_eig`` as λmax/λmin of the normal matrix;
        ``D_optimal`` (scale factors), ``optimal_info``.
    """
    mats = calibration_matrices(kin, model, eta, Q)
    J = mats["J"]
    if "Jp" in mats:
        mats["Jp_colnorm"] = mats["Jp"] * column_norm_scaling(mats["Jp"])
    out: dict[str, Any] = {}
    if optimal:
        D, info = optimal_scaling(J, solver=solver)
        mats["J_optimal"] = J * D
        out["D_optimal"] = D
        out["optimal_info"] = info
    for k, A in mats.items():
        c = condition_numbers(A)
        out[f"cond_{k}"] = c["sigma"]
        out[f"cond_{k}_eig"] = c["eig"]
    return out

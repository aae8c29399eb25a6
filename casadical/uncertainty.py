"""Parameter uncertainty of a least-squares calibration.

At the solution of min ½‖e(η)‖² with e = p_meas − p(η) (mm), the usual
first-order (Gauss–Newton) covariance of the free parameters is

    Cov(η_f) = σ² (J_fᵀ J_f)⁻¹,   σ² = ‖e‖² / (m − n_free),

with m the number of residuals (3M for M position measurements) and J_f
the columns of J of the free parameters. It assumes independent,
identically distributed measurement errors of variance σ² and is exact
for a linear model. Parameters held fixed (``free`` excludes them) get NaN
rows and columns.

The inverse is formed from the SVD of the column-normalised J_f, so that
the mixed units (mm/rad and mm/mm) do not cost accuracy.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .conditioning import column_norm_scaling
from .limits import DENSE_POSES
from .model import RobotModel

__all__ = [
    "UncertaintyResult",
    "parameter_uncertainty",
    "uncertainty_from_gram",
    "uncertainty_at",
    "result_uncertainty",
    "std_error_file_units",
    "write_correlations_csv",
    "correlations_table",
    "CORRELATION_FLAG",
    "DENSE_POSES",
]

#: |ρ| above which a pair of parameters is flagged as strongly correlated
CORRELATION_FLAG = 0.9


@dataclass
class UncertaintyResult:
    """First-order uncertainty of the identified parameters.

    Attributes
    ----------
    names : list of str
        All parameters, in the order of the columns of J.
    free : ndarray of bool (N,)
        Which parameters were estimated.
    sigma2 : float
        Estimated measurement variance σ² = ‖e‖²/(m − n_free), mm².
    dof : int
        Degrees of freedom m − n_free.
    covariance : ndarray (N, N)
        Internal units (rad, mm); NaN rows/columns for non-free parameters.
    std_error : ndarray (N,)
        Standard errors in internal units (rad, mm); NaN for non-free.
    correlation : ndarray (N, N)
        Correlation coefficients (NaN for non-free).
    flagged : list of (name_a, name_b, rho)
        Pairs with |ρ| > ``threshold``, strongest first.
    threshold : float
    rank : int
        Numerical rank of the column-normalised J_f (n_free if regular).
    warnings : list of str
    """

    names: list[str]
    free: np.ndarray
    sigma2: float
    dof: int
    covariance: np.ndarray
    std_error: np.ndarray
    correlation: np.ndarray
    flagged: list[tuple[str, str, float]] = field(default_factory=list)
    threshold: float = CORRELATION_FLAG
    rank: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def sigma(self) -> float:
        """Estimated measurement standard deviation σ (mm)."""
        return float(np.sqrt(self.sigma2))

    def std_error_of(self, name: str) -> float:
        """Standard error of one parameter, internal units."""
        return float(self.std_error[self.names.index(name)])

    def table(self, model: RobotModel | None = None):
        """DataFrame: name, std_error in internal units (and in file units if ``model`` is given)."""
        import pandas as pd

        df = pd.DataFrame({"name": self.names, "free": self.free})
        if model is not None:
            df["unit"] = [e.unit for e in model.parameters]
            df["std_error_file_units"] = std_error_file_units(self, model)
        df["std_error_internal"] = self.std_error
        return df


def parameter_uncertainty(
    J: np.ndarray,
    residuals: np.ndarray,
    names: Sequence[str],
    free: Sequence[bool] | Sequence[str] | None = None,
    threshold: float = CORRELATION_FLAG,
    rcond: float = 1e-12,
) -> UncertaintyResult:
    """Covariance, standard errors and correlations of the parameters.

    Parameters
    ----------
    J : ndarray (m, N)
        Jacobian of the predictions (or of the residuals: the sign does not
        matter) at the solution, internal units.
    residuals : ndarray (m,)
        Residuals at the solution (mm).
    names : sequence of str
        The N parameter names.
    free : bool mask (N,) or list of names, optional
        The estimated parameters; default all.
    threshold : float
        |ρ| above which pairs are flagged.
    rcond : float
        Singular values of the column-normalised J_f below ``rcond``·σmax
        are treated as zero; a rank-deficient J_f gets infinite standard
        errors along the null directions (reported as inf) and a warning.

    Returns
    -------
    UncertaintyResult
    """
    J = np.asarray(J, float)
    e = np.asarray(residuals, float).ravel()
    names = list(names)
    m, N = J.shape
    if len(names) != N:
        raise ValueError(f"J has {N} columns but {len(names)} names were given")
    if e.size != m:
        raise ValueError(f"J has {m} rows but {e.size} residuals were given")
    if free is None:
        mask = np.ones(N, bool)
    else:
        chosen: list[Any] = list(free)
        if chosen and isinstance(chosen[0], str):
            unknown = set(chosen) - set(names)
            if unknown:
                raise KeyError(f"free names not among the parameters: {sorted(unknown)}")
            mask = np.array([n in set(chosen) for n in names])
        else:
            mask = np.asarray(chosen, bool)
            if mask.size != N:
                raise ValueError(f"free mask has {mask.size} entries, expected {N}")
    idx = np.flatnonzero(mask)
    nf = idx.size
    dof = m - nf
    msgs: list[str] = []
    if dof <= 0:
        msgs.append(f"no degrees of freedom: {m} residuals for {nf} free parameters; σ² is undefined")
        sigma2 = float("nan")
    else:
        sigma2 = float(e @ e) / dof
    cov = np.full((N, N), np.nan)
    rank = 0
    if nf:
        Jf = J[:, idx]
        d = column_norm_scaling(Jf)
        _, s, Vt = np.linalg.svd(Jf * d, full_matrices=False)  # only s and V: U (m × n) is not needed
        cov, rank = _covariance(cov, idx, d, s, Vt, sigma2, rcond, names, msgs)
    return _assemble(names, mask, idx, sigma2, dof, cov, threshold, rank, msgs)


def _covariance(cov, idx, d, s, Vt, sigma2, rcond, names, msgs):
    """σ² D (AᵀA)⁺ D from the SVD A = U diag(s) Vt of the column-normalised J_f (A = J_f D)."""
    nf = idx.size
    tol = rcond * (s[0] if s.size else 0.0)
    keep = s > tol
    rank = int(keep.sum())
    inv_s2 = np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0)
    C = (Vt.T * inv_s2) @ Vt  # (Aᵀ A)⁺ for A = J_f D
    C = sigma2 * (d[:, None] * C * d[None, :])
    if rank < nf:
        # parameters with a component in the null space are not determined
        Vnull = Vt[~keep].T
        bad = np.abs(Vnull).max(axis=1) > 1e-6 if Vnull.size else np.zeros(nf, bool)
        for j in np.flatnonzero(bad):
            C[j, :] = np.where(np.arange(nf) == j, np.inf, np.nan)
            C[:, j] = np.where(np.arange(nf) == j, np.inf, np.nan)
        msgs.append(
            f"J of the free parameters is rank deficient ({rank} < {nf}); "
            f"parameters {[names[idx[j]] for j in np.flatnonzero(bad)]} are not determined "
            "(infinite standard error)"
        )
    cov[np.ix_(idx, idx)] = C
    return cov, rank


def _assemble(names, mask, idx, sigma2, dof, cov, threshold, rank, msgs) -> UncertaintyResult:
    nf = idx.size
    var = np.diag(cov).copy()
    std = np.sqrt(var)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr[~np.isfinite(corr)] = np.nan
    for i in idx:
        if np.isfinite(std[i]):
            corr[i, i] = 1.0
    flagged = []
    for a in range(nf):
        for b in range(a + 1, nf):
            i, j = idx[a], idx[b]
            rho = corr[i, j]
            if np.isfinite(rho) and abs(rho) > threshold:
                flagged.append((names[i], names[j], float(rho)))
    flagged.sort(key=lambda x: -abs(x[2]))
    return UncertaintyResult(names, mask, sigma2, dof, cov, std, corr, flagged, threshold, rank, msgs)


def uncertainty_from_gram(
    G: np.ndarray, sse: float, m: int, names: Sequence[str], threshold: float = CORRELATION_FLAG, rcond: float = 1e-7
) -> UncertaintyResult:
    """Covariance, standard errors and correlations from the normal matrix G = JᵀJ (N × N).

    The same quantities as :func:`parameter_uncertainty`, with memory and time
    independent of the number of residuals m: the column-normalised
    A = J D has AᵀA = D G D, whose eigenvalues are the squared singular
    values of A. ``sse`` is ‖e‖² (mm²). Forming G squares the condition
    number, so the rank tolerance ``rcond`` (on singular values) is 10⁻⁷
    here (eigenvalues resolved to about 10⁻¹⁴ of the largest); the
    column-normalised J of a calibration is far better conditioned than that.
    All parameters are free (pass the free parameters' G).
    """
    G = np.asarray(G, float)
    names = list(names)
    N = G.shape[0]
    if G.shape != (N, N) or len(names) != N:
        raise ValueError(f"G must be square with one row per name ({len(names)} names, G {G.shape})")
    msgs: list[str] = []
    dof = int(m) - N
    if dof <= 0:
        msgs.append(f"no degrees of freedom: {m} residuals for {N} free parameters; σ² is undefined")
        sigma2 = float("nan")
    else:
        sigma2 = float(sse) / dof
    mask = np.ones(N, bool)
    idx = np.arange(N)
    cov = np.full((N, N), np.nan)
    rank = 0
    if N:
        dg = np.diag(G)
        d = np.where(dg > 0, 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0)), 1.0)
        lam, V = np.linalg.eigh(d[:, None] * G * d[None, :])
        order = np.argsort(lam)[::-1]
        s = np.sqrt(np.clip(lam[order], 0.0, None))
        cov, rank = _covariance(cov, idx, d, s, V[:, order].T, sigma2, rcond, names, msgs)
    return _assemble(names, mask, idx, sigma2, dof, cov, threshold, rank, msgs)


def uncertainty_at(prep, eta_free: np.ndarray, threshold: float = CORRELATION_FLAG) -> UncertaintyResult:
    """Uncertainty of the free parameters of a prepared problem at ``eta_free``.

    Up to ``DENSE_POSES`` poses from the SVD of J (exact); above, from
    the normal matrix accumulated pose-chunk by pose-chunk in the compiled
    Gram kernels (``gram_at``), never holding J. Names are the free model's.
    """
    names = prep.free_model.names
    if prep.M <= DENSE_POSES or not (prep.free_model.n_rot and prep.free_model.n_trans):
        e, J = prep.jacobian(eta_free)
        return parameter_uncertainty(J, e, names, threshold=threshold)
    from .evaluators.gram import gram_at

    g = gram_at(prep, eta_free)
    return uncertainty_from_gram(g["G"], g["sse"], 3 * prep.M, names, threshold=threshold)


def result_uncertainty(prep, res) -> UncertaintyResult:
    """First-order parameter uncertainty of the fit ``res`` over all of the model's parameters.

    From the weighted rows the fit used (robust weights, orientation rows and
    tool rotations included); many plain position rows from the Gram matrix
    (:func:`uncertainty_at`), many pose-weighted rows from the weighted Gram
    matrix, never a 3M-row J. Fixed parameters get NaN rows/columns;
    internal units (rad, mm).
    """
    from .observations.rows import rows_active

    plain = not (
        rows_active(prep)
        or res.extra.get("robust", {}).get("weights") is not None
        or prep.extra.get("orientation_params")
    )
    u = None
    many = prep.M > DENSE_POSES
    if plain and many:
        u, free = uncertainty_at(prep, res.eta[prep.free]), prep.free
    elif many:  # one weight per pose (σ, robust): from the weighted Gram matrix
        u, free = weighted_uncertainty(prep, res), prep.free
    if u is None:
        e, J, free, names = uncertainty_rows(prep, res)
        u = parameter_uncertainty(J, e, names)
    N, idx = prep.model.n_params, np.flatnonzero(free)
    cov, corr, std = np.full((N, N), np.nan), np.full((N, N), np.nan), np.full(N, np.nan)
    cov[np.ix_(idx, idx)] = u.covariance
    corr[np.ix_(idx, idx)] = u.correlation
    std[idx] = u.std_error
    return UncertaintyResult(
        list(prep.model.names),
        np.asarray(free, bool).copy(),
        u.sigma2,
        u.dof,
        cov,
        std,
        corr,
        u.flagged,
        u.threshold,
        u.rank,
        u.warnings,
    )


def std_error_file_units(result: UncertaintyResult, model: RobotModel) -> np.ndarray:
    """Standard errors in file units: degrees for rotations, mm for translations."""
    if list(model.names) != list(result.names):
        raise ValueError("the model's parameters do not match the uncertainty result's names")
    return model.eta_to_file_units(result.std_error)


def correlations_table(result: UncertaintyResult):
    """Every pair of free parameters (i < j) as a DataFrame, sorted by decreasing |ρ|.

    Columns ``name_a, name_b, correlation_1`` (dimensionless), ``abs_gt_threshold``
    (1 if |ρ| exceeds the threshold) and ``threshold_1``.
    """
    import pandas as pd

    idx = np.flatnonzero(result.free)
    rows = []
    for a in range(idx.size):
        for b in range(a + 1, idx.size):
            i, j = idx[a], idx[b]
            rows.append((result.names[i], result.names[j], float(result.correlation[i, j])))
    rows.sort(key=lambda r: -(abs(r[2]) if np.isfinite(r[2]) else -1.0))
    return pd.DataFrame(
        {
            "name_a": [r[0] for r in rows],
            "name_b": [r[1] for r in rows],
            "correlation_1": [round(r[2], 6) if np.isfinite(r[2]) else np.nan for r in rows],
            "abs_gt_threshold": [int(np.isfinite(r[2]) and abs(r[2]) > result.threshold) for r in rows],
            "threshold_1": result.threshold,
        }
    )


def write_correlations_csv(result: UncertaintyResult, path: str | os.PathLike) -> None:
    """Write :func:`correlations_table` as CSV (``nan`` where undefined)."""
    correlations_table(result).to_csv(path, index=False, na_rep="nan")


def uncertainty_rows(prep, res) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Weighted rows (e, ∂e/∂η), free mask over the model and free names at ``res``, for standard errors.

    Uses the final robust weights, and in separate mode adds the orientation
    rows and the tool rotations (σ as given, else each block's RMS residual),
    so every identified parameter, the tool rotations included, gets one.
    """
    from .observations import Rows
    from .observations.rows import SIGMA_FLOOR, residual_jacobian, with_rows
    from .problem import _kinematics

    rows = prep.rows if prep.rows is not None else Rows()
    w = res.extra.get("robust", {}).get("weights")
    rows_u = replace(rows, robust=None if w is None else np.sqrt(w))
    orient = prep.extra.get("orientation_params", [])
    p = with_rows(prep, rows_u)
    if orient and rows.Rm is not None:
        model = prep.model
        free = prep.free | np.isin(model.names, orient)
        fm = model.with_known([n for n, f in zip(model.names, free) if not f])
        kin = _kinematics(fm)
        sp, sr = rows.sp, rows.sr
        if sp is None or sr is None:
            T = kin.fk_batch(res.eta[free], prep.Q)
            from .rotations import so3_log

            ep = prep.P - T[:, :3, 3]
            er = so3_log(T[:, :3, :3], rows.Rm)
            sp = np.full((prep.M, 3), max(float(np.sqrt(np.mean(ep**2))), SIGMA_FLOOR[0])) if sp is None else sp
            sr = np.full((prep.M, 3), max(float(np.sqrt(np.mean(er**2))), SIGMA_FLOOR[1])) if sr is None else sr
        p = replace(prep, free=free, free_model=fm, kin=kin, rows=replace(rows_u, mode="joint", sp=sp, sr=sr))
    e, J = residual_jacobian(p, res.eta[p.free])
    return e, J, p.free, list(p.free_model.names)


def weighted_uncertainty(prep, res):
    """Standard errors of a fit on pose-weighted rows from :func:`weighted_gram` (free parameters), or None.

    The rows :func:`uncertainty_rows` would stack: the fit's σ and its
    final robust weights. None (the dense rows then) with orientation
    parameters of the separate step, or rows not of one weight per pose.
    """
    from .evaluators.weighted import weighted_gram
    from .observations import Rows
    from .observations.rows import with_rows

    if prep.extra.get("orientation_params") or not (prep.free_model.n_rot and prep.free_model.n_trans):
        return None
    rw = res.extra.get("robust", {}).get("weights")
    rows = prep.rows if prep.rows is not None else Rows()
    p = with_rows(prep, replace(rows, robust=None if rw is None else np.sqrt(np.asarray(rw, float))))
    g = weighted_gram(p, res.eta[prep.free])
    if g is None:
        return None
    return uncertainty_from_gram(g["G"], g["sse"], prep.n_rows, list(prep.free_model.names))

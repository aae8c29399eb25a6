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

import csv
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .conditioning import column_norm_scaling
from .model import RobotModel

__all__ = ["UncertaintyResult", "parameter_uncertainty", "std_error_file_units", "write_correlations_csv",
           "CORRELATION_FLAG"]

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


def parameter_uncertainty(J: np.ndarray, residuals: np.ndarray, names: Sequence[str],
                          free: Sequence[bool] | Sequence[str] | None = None,
                          threshold: float = CORRELATION_FLAG, rcond: float = 1e-12) -> UncertaintyResult:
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
        free = list(free)
        if free and isinstance(free[0], str):
            unknown = set(free) - set(names)
            if unknown:
                raise KeyError(f"free names not among the parameters: {sorted(unknown)}")
            mask = np.array([n in set(free) for n in names])
        else:
            mask = np.asarray(free, bool)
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
        U, s, Vt = np.linalg.svd(Jf * d, full_matrices=False)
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
            msgs.append(f"J of the free parameters is rank deficient ({rank} < {nf}); "
                        f"parameters {[names[idx[j]] for j in np.flatnonzero(bad)]} are not determined "
                        "(infinite standard error)")
        cov[np.ix_(idx, idx)] = C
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


def std_error_file_units(result: UncertaintyResult, model: RobotModel) -> np.ndarray:
    """Standard errors in file units: degrees for rotations, mm for translations."""
    if list(model.names) != list(result.names):
        raise ValueError("the model's parameters do not match the uncertainty result's names")
    return model.eta_to_file_units(result.std_error)


def write_correlations_csv(result: UncertaintyResult, path: str | os.PathLike) -> None:
    """Write every pair of free parameters (i < j): ``name_a, name_b, correlation_1, abs_gt_threshold``.

    ``correlation_1`` is dimensionless (unit 1); ``abs_gt_threshold`` is 1
    if |ρ| exceeds the threshold (also in the ``threshold_1`` column).
    Pairs are sorted by decreasing |ρ|.
    """
    idx = np.flatnonzero(result.free)
    rows = []
    for a in range(idx.size):
        for b in range(a + 1, idx.size):
            i, j = idx[a], idx[b]
            rho = float(result.correlation[i, j])
            rows.append((result.names[i], result.names[j], rho))
    rows.sort(key=lambda r: -(abs(r[2]) if np.isfinite(r[2]) else -1.0))
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name_a", "name_b", "correlation_1", "abs_gt_threshold", "threshold_1"])
        for a, b, rho in rows:
            flag = int(np.isfinite(rho) and abs(rho) > result.threshold)
            w.writerow([a, b, f"{rho:.6f}" if np.isfinite(rho) else "nan", flag, result.threshold])

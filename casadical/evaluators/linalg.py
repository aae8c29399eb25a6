"""Small dense linear algebra shared by the evaluators and the solvers (no casadical imports).

Moved from :mod:`casadical.solvers.common` (aliases stay there) so that the
evaluators, which sit below the solvers, need not import them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["all_finite", "min_norm_lstsq", "optimality", "optimality_gram", "project_out"]


def all_finite(a: np.ndarray) -> bool:
    """``np.isfinite(a).all()`` for a small 1-d array, in a fifth of its time (0.3 against 1.6 µs for 12 entries).

    A sum of floats is finite only if every term is (a NaN or an infinity carries through); a non-finite sum
    of finite terms (an overflow) is settled by numpy.
    """
    return math.isfinite(sum((a if a.ndim == 1 else a.ravel()).tolist())) or bool(np.isfinite(a).all())


def min_norm_lstsq(A: np.ndarray, b: np.ndarray, rtol: float = 1e-12) -> tuple[np.ndarray, int]:
    """Minimum-norm least-squares solution by SVD, singular values below rtol·σmax cut.

    Returns (x, rank).
    """
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if s.size == 0:
        return np.zeros(A.shape[1]), 0
    keep = s > rtol * s[0]
    x = Vt[keep].T @ ((U[:, keep].T @ b) / s[keep])
    return x, int(keep.sum())


def optimality(J: np.ndarray, e: np.ndarray, Je_step: np.ndarray | None = None) -> float:
    """First-order optimality ‖P_J e‖ / ‖e‖ (0 at a least-squares stationary point, ≤ 1).

    ``Je_step`` = J·Δx of a Gauss–Newton step already computed (then
    ‖J Δx‖ = ‖P_J e‖ and nothing is factorised).
    """
    en = float(np.linalg.norm(e))
    if not en > 0:
        return 0.0
    if Je_step is None:
        x, _ = min_norm_lstsq(J, e)
        Je_step = J @ x
    return min(1.0, float(np.linalg.norm(Je_step)) / en)


def optimality_gram(JtJ: np.ndarray, Jte: np.ndarray, dx: np.ndarray, ee: float) -> float:
    """:func:`optimality` from normal equations: ‖P_J e‖² = (Jᵀe)ᵀ Δx for the Gauss–Newton Δx."""
    if not ee > 0:
        return 0.0
    return min(1.0, math.sqrt(max(float(Jte @ dx), 0.0) / ee))  # floats: small solves call this every iteration


def project_out(Dm: np.ndarray, Qf: np.ndarray) -> np.ndarray:
    """J_p = (I − R_B R_B⁺) D (eq. 4.8 with ∂t/∂r from eq. 4.9), given D = ∂(R_B t + c_B)/∂r
    and the orthonormal factor Qf of R_B's QR (reused from the solve for t)."""
    return Dm - Qf @ (Qf.T @ Dm)

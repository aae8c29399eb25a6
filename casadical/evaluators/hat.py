"""Studentized position residuals of a small fit in generated code (the fit statistics' outlier test).

:func:`studentize_function` writes, per pose, r_i = (I − H_ii)^(−1/2)·e_i with H_ii = A_i G⁻¹ A_iᵀ the pose's
block of the hat matrix of A (the column-normalised J; G = AᵀA = UᵀU by Cholesky, so H_ii = w_iᵀw_i with
w_i = U⁻ᵀA_iᵀ), the symmetric inverse square root through a cyclic Jacobi eigendecomposition of the 3 × 3
matrix I − H_ii; and the proof that A is well conditioned (a Cholesky factorisation of G −
GRAM_RTOL²·trace(G)·I: every relative singular value above :data:`GRAM_RTOL`, so the factor of G is
accurate and no direction is nearly unidentifiable). It is what :func:`casadical.analysis.pose_leverage`
then :func:`casadical.analysis.studentize` compute from an orthonormal basis of A's range (numpy's QR or
SVD, a batched LAPACK ``eigh`` and three ``einsum`` calls): the same r to rounding (Jacobi's eigenvalues
are at least as accurate as LAPACK's; r is a function of I − H_ii, independent of the eigenvectors chosen
for a repeated eigenvalue; H_ii from G's factor is accurate to cond(A)²·ε, ~1e-11 where the proof
holds), and the same rule for a direction of leverage ≈ 1 (eigenvalue of I − H_ii at most 1e-8: that
component 0). One call beside the fused iteration (:mod:`.gram`) replaces the QR, the proof and the
studentization in numpy.
"""

from __future__ import annotations

import casadi as ca

from .gram_blocks import gram_blocks
from .sx_linalg import cholesky, forward_function

__all__ = ["GRAM_RTOL", "JACOBI_SWEEPS", "pose_function", "studentize_function"]

#: relative singular value of the column-normalised J above which it counts as well conditioned (proved by a
#: shifted Cholesky factorisation): 10× the near-direction test's NEAR_RTOL
GRAM_RTOL = 1e-4

#: cyclic Jacobi sweeps over the three pairs of a 3 × 3 symmetric matrix. It converges quadratically: on the
#: PUMA-sized random cases of tests/test_fit_quality_fast.py r is off LAPACK's by 5e-11 after three sweeps and
#: at rounding after four (the same r as after six, also for nearly repeated eigenvalues and leverage ≈ 1);
#: each sweep costs ~2.7 µs for 24 poses
JACOBI_SWEEPS = 4


def _rotate(B: list[list], V: list[list], p: int, q: int) -> None:
    """One Jacobi rotation zeroing B[p][q] (Numerical Recipes' stable form), applied to B and to V (B = V Λ Vᵀ)."""
    apq, app, aqq = B[p][q], B[p][p], B[q][q]
    off = apq == 0
    theta = (aqq - app) / (2 * ca.if_else(off, 1, apq))
    # t = sign(θ)/(|θ| + √(θ²+1)), the smaller root; 0 where B[p][q] is already 0
    t = ca.if_else(off, 0, ca.sign(theta + (theta == 0)) / (ca.fabs(theta) + ca.sqrt(theta * theta + 1)))
    c = 1 / ca.sqrt(t * t + 1)
    s = t * c
    k = 3 - p - q  # the third index
    bkp, bkq = B[k][p], B[k][q]
    B[p][p], B[q][q] = app - t * apq, aqq + t * apq
    B[p][q] = B[q][p] = ca.SX(0)
    B[k][p] = B[p][k] = c * bkp - s * bkq
    B[k][q] = B[q][k] = s * bkp + c * bkq
    for row in V:
        vp, vq = row[p], row[q]
        row[p], row[q] = c * vp - s * vq, s * vp + c * vq


def studentize_function(N: int, F: int, floor: float = 1e-8) -> ca.Function:
    """(A N × 3F, e 3 × F) → (r 3 × F, proof 2 × 1): each pose's studentized residual and the proof
    (module docstring): A is well conditioned where proof[0] is finite and proof[1] > 0.

    ``A``'s columns 3i..3i+2 are A_iᵀ (so a C-ordered J of 3F × N rows, pose by pose, is the input as it
    is); any basis of the range serves (an orthonormal one too: G = I). Padding poses (A_i = 0, e_i = 0)
    give r_i = 0. ``floor``: eigenvalues of I − H_ii at most this give 0
    (:func:`casadical.analysis.studentize`'s 1e-8).
    """
    pose = pose_function(N, floor)
    A = ca.MX.sym("A", N, 3 * F)
    E = ca.MX.sym("e", 3, F)
    G = gram_blocks(N, F, ((0, N, 0, N),))(A)
    Us = cholesky(N)(G - (GRAM_RTOL**2 * ca.trace(G)) * ca.MX.eye(N))
    proof = ca.vertcat(ca.sum1(ca.diag(Us)), ca.mmin(ca.diag(Us)))
    Wt = forward_function(N, 3 * F)(cholesky(N)(G), A)  # w_i = U⁻ᵀA_iᵀ of every pose: H_ii = w_iᵀw_i
    r = pose.map(f"studentize_pose_{N}_{F}", "serial", F, [], [])(Wt, E)
    return ca.Function(f"studentize_{N}_{F}", [A, E], [r, proof])


def pose_function(N: int, floor: float = 1e-8) -> ca.Function:
    """(w N × 3, e 3) → r: one pose's studentized residual with H_ii = wᵀw (w = U⁻ᵀA_iᵀ; or the pose's rows
    of an orthonormal basis, transposed)."""
    w = ca.SX.sym("w", N, 3)
    e = ca.SX.sym("e", 3)
    H = ca.mtimes(w.T, w)
    B = [[(1 if i == j else 0) - H[i, j] for j in range(3)] for i in range(3)]
    V = [[ca.SX(1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
    for _ in range(JACOBI_SWEEPS):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            _rotate(B, V, p, q)
    Vm = ca.vertcat(*[ca.horzcat(*row) for row in V])
    lam = ca.vertcat(B[0][0], B[1][1], B[2][2])
    c = ca.mtimes(Vm.T, e)
    g = ca.if_else(lam > floor, 1 / ca.sqrt(ca.fmax(lam, floor)), 0)
    return ca.Function("studentize_pose", [w, e], [ca.mtimes(Vm, g * c)])

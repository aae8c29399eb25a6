"""Studentized position residuals of a small fit in generated code (the fit statistics' outlier test).

:func:`studentize_function` writes, per pose, r_i = (I − H_ii)^(−1/2)·e_i with H_ii = U_i U_iᵀ the pose's
block of the hat matrix (U an orthonormal basis of J's range, U_i its three rows), the symmetric inverse
square root through a cyclic Jacobi eigendecomposition of the 3 × 3 matrix I − H_ii. It is what
:func:`casadical.analysis.pose_leverage` then :func:`casadical.analysis.studentize` compute (a batched LAPACK
``eigh`` and three ``einsum`` calls, ~46 µs of the PUMA's fit statistics against ~18 µs for one call compiled
beside the fused iteration, :mod:`.gram`, medians of 5000 calls): the same r to rounding (Jacobi's eigenvalues are at least as accurate as
LAPACK's; r is a function of I − H_ii, independent of the eigenvectors chosen for a repeated eigenvalue), and
the same rule for a direction of leverage ≈ 1 (eigenvalue of I − H_ii at most 1e-8: that component 0).
"""

from __future__ import annotations

import casadi as ca

__all__ = ["JACOBI_SWEEPS", "studentize_function"]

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
    """(Ut N × 3F, e 3 × F) → r 3 × F: each pose's studentized residual (module docstring).

    ``Ut``'s columns 3i..3i+2 are U_iᵀ (so a C-ordered U of 3F × N rows, pose by pose, is the input as it is);
    ``floor``: eigenvalues of I − H_ii at most this give 0 (:func:`casadical.analysis.studentize`'s 1e-8).
    """
    u = ca.SX.sym("u", N, 3)
    e = ca.SX.sym("e", 3)
    H = ca.mtimes(u.T, u)
    B = [[(1 if i == j else 0) - H[i, j] for j in range(3)] for i in range(3)]
    V = [[ca.SX(1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
    for _ in range(JACOBI_SWEEPS):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            _rotate(B, V, p, q)
    Vm = ca.vertcat(*[ca.horzcat(*row) for row in V])
    w = ca.vertcat(B[0][0], B[1][1], B[2][2])
    c = ca.mtimes(Vm.T, e)
    g = ca.if_else(w > floor, 1 / ca.sqrt(ca.fmax(w, floor)), 0)
    r = ca.mtimes(Vm, g * c)
    f = ca.Function("studentize_pose", [u, e], [r])
    return f.map(f"studentize_{N}_{F}", "serial", F, [], [])

"""Small dense linear algebra as CasADi scalar (SX) Functions: Cholesky factors and triangular solves.

Scalar code computes the same operations compiled and on CasADi's virtual machine (which serves a cold
kernel cache while a library compiles), and costs no per-operation dispatch: CasADi's QR of an MX
matrix factorises anew for every solve, and its MX products of small dense matrices run sparse index
loops. Used by the fused small-solve kernel (:mod:`.gram`) and the studentization (:mod:`.hat`).
"""

from __future__ import annotations

import casadi as ca

__all__ = ["cholesky", "chol_solve", "forward"]


def cholesky(n: int) -> ca.Function:
    """G (n × n, symmetric positive definite) → U, upper triangular, UᵀU = G (CasADi's ``chol``; G's upper
    triangle is read). A G that is not positive definite gives NaNs (the square root of a negative pivot):
    the callers test for them (the fused iteration's point is then not finite, as QR's infinities made it,
    and a proof of conditioning fails)."""
    G = ca.SX.sym("G", n, n)
    return ca.Function(f"chol_{n}", [G], [ca.chol(G)])


def forward(U: ca.SX, B: ca.SX) -> list:
    """The rows of U⁻ᵀB (U upper triangular): forward substitution."""
    y: list = []
    for i in range(U.size1()):  # Uᵀ y = B
        acc = B[i, :]
        for j in range(i):
            acc = acc - U[j, i] * y[j]
        y.append(acc / U[i, i])
    return y


def chol_solve(n: int, k: int) -> ca.Function:
    """(U, B) → G⁻¹B for G = UᵀU (:func:`cholesky`), B n × k: two triangular substitutions."""
    U = ca.SX.sym("U", n, n)
    B = ca.SX.sym("B", n, k)
    y = forward(U, B)
    x: list = [None] * n
    for i in reversed(range(n)):  # U x = y
        acc = y[i]
        for j in range(i + 1, n):
            acc = acc - U[i, j] * x[j]
        x[i] = acc / U[i, i]
    return ca.Function(f"chol_solve_{n}_{k}", [U, B], [ca.vertcat(*x) if n else ca.SX.zeros(0, k)])

"""Small dense linear algebra of the compiled small-fit kernels: Cholesky factors, triangular solves and
the variable-projection normal equations, each as a scalar (SX) Function with a C loop for its body.

Each Function is built by Python loops in the order of its C loop, operation for operation (``acc = acc −
a·b`` in the same order of k, the same divisions and square roots), so CasADi's virtual machine, which
serves a cold kernel cache while a library compiles, computes the library's bits. The generated library
runs the loop (:func:`casadical.compile.register_c_body`) instead of CasADi's unrolled scalar code: a
few hundred bytes of machine code where the unrolled code of the PUMA's projection was 83 KB and of a
27 × 27 Cholesky factor 113 KB, which a small fit's first iteration after other work read from memory
(CasADi's QR of an MX matrix, the alternative, factorises anew for every solve). No operation's inputs
are constants (a mask is an input): CasADi simplifies x·1, 0 − x and the like in scalar code, C does not.
"""

from __future__ import annotations

from functools import cache

import casadi as ca

from ..compile import register_c_body

__all__ = ["cholesky", "chol_solve", "forward_function", "projection"]


def _chol(G: ca.SX, n: int) -> ca.SX:
    """U (upper; UᵀU = G from G's upper triangle), row by row of U, each entry's operations in the order
    of :func:`_chol_c` (a row operation is the same operation on each of its entries)."""
    rows: list[ca.SX] = []
    for j in range(n):
        acc = G[j, j]
        for k in range(j):
            acc = acc - rows[k][0, j] * rows[k][0, j]
        d = ca.sqrt(acc)
        tail = G[j, j + 1 :]
        for k in range(j):
            tail = tail - rows[k][0, j] * rows[k][0, j + 1 :]
        rows.append(ca.horzcat(ca.SX.zeros(1, j), d, tail / d))
    return ca.densify(ca.vertcat(*rows)) if n else ca.SX.zeros(0, 0)


def _chol_c(n: int, G: str, U: str) -> list[str]:
    """C of :func:`_chol`: ``G`` and ``U`` column-major n × n (entry (r, c) at r + n·c)."""
    return [
        f"  for (j = 0; j < {n * n}; ++j) {U}[j] = 0;",
        f"  for (j = 0; j < {n}; ++j) {{",
        f"    acc = {G}[j + {n}*j];",
        f"    for (k = 0; k < j; ++k) acc = acc - {U}[k + {n}*j]*{U}[k + {n}*j];",
        f"    d = sqrt(acc); {U}[j + {n}*j] = d;",
        f"    for (i = j + 1; i < {n}; ++i) {{",
        f"      acc = {G}[j + {n}*i];",
        f"      for (k = 0; k < j; ++k) acc = acc - {U}[k + {n}*j]*{U}[k + {n}*i];",
        f"      {U}[j + {n}*i] = acc / d;",
        "    }",
        "  }",
    ]


def _forward(U: ca.SX, B: ca.SX) -> ca.SX:
    """Y = U⁻ᵀB (U upper triangular, B n × k) by rows: the operations of :func:`_forward_c` per entry."""
    n, k = B.shape
    Y: list[ca.SX] = []
    for i in range(n):
        acc = B[i, :]
        for j in range(i):
            acc = acc - U[j, i] * Y[j]
        Y.append(acc / U[i, i])
    return ca.vertcat(*Y) if n else ca.SX.zeros(0, k)


def _forward_c(
    n: int, k: int, U: str, B: str, Y: str, ldb: int | None = None, tb: bool = False, row_major: bool = False
) -> list[str]:
    """C of :func:`_forward`; B (n × k) at ``B[i + n·c]``, or ``B[c + ldb·i]`` if ``tb`` (B's transpose stored).

    Row by row of Y with the k columns innermost, in a row-major copy: each entry's operations in their
    order (B, then − U[j,i]·Y[j,c] for j ascending, then / U[i,i]), k independent sums at once, which gcc
    vectorises (one entry at a time, each subtraction waited on the last: the studentization's U⁻ᵀA of
    72 columns took 13.6 µs)."""
    b = f"{B}[c + {ldb}*i]" if tb else f"{B}[i + {n}*c]"
    return _rows_c(
        n,
        k,
        f"      for (c = 0; c < {k}; ++c) yi[c] = {b};",
        "j = 0; j < i; ++j",
        f"{U}[j + {n}*i]",
        f"{U}[i + {n}*i]",
        f"for (i = 0; i < {n}; ++i)",
        Y,
        row_major,
    )


def _rows_c(n: int, k: int, init: str, js: str, uji: str, uii: str, rows: str, Y: str, row_major=False) -> list[str]:
    """A triangular substitution row by row (``rows``: the order of i), the k columns of a row innermost;
    the result column-major in ``Y`` (from a row-major copy), or ``row_major`` in ``Y`` itself."""
    yr = Y if row_major else "yr_"
    out = [
        "  {",
        f"    casadi_real {'' if row_major else f'yr_[{max(n * k, 1)}], '}*yi;",
        f"    {rows} {{",
        f"      yi = {yr} + {k}*i;",
        init,
        f"      for ({js}) {{ d = {uji}; for (c = 0; c < {k}; ++c) yi[c] = yi[c] - d*{yr}[c + {k}*j]; }}",
        f"      d = {uii}; for (c = 0; c < {k}; ++c) yi[c] = yi[c] / d;",
        "    }",
    ]
    if not row_major:
        out.append(f"    for (c = 0; c < {k}; ++c) for (i = 0; i < {n}; ++i) {Y}[i + {n}*c] = yr_[c + {k}*i];")
    return out + ["  }"]


_DECL = "  casadi_int i, j, k, c, a, b;\n  casadi_real acc, d;\n  (void)i; (void)j; (void)k; (void)c; (void)a; (void)b; (void)d;\n"


def _body(lines: list[str], sizes: list[int], scratch: int = 0) -> str:
    """A C body: the declarations, ``scratch`` doubles on the stack (``casadi_real w_[…]``), and a refusal
    of a null input of nonzero size (CasADi's "all zeros", which these kernels' callers never pass)."""
    guard = " || ".join(f"!arg[{i}]" for i, n in enumerate(sizes) if n > 0) or "0"
    decl = _DECL + (f"  casadi_real w_[{scratch}];\n" if scratch else "")
    return decl + f"  if ({guard}) return 1;\n" + "\n".join(lines) + "\n  return 0;\n"


@cache  # one Function per size: CasADi's code generator writes each Function object once
def cholesky(n: int) -> ca.Function:
    """G (n × n, symmetric positive definite) → U, upper triangular, UᵀU = G (G's upper triangle is read).
    A G that is not positive definite gives NaNs (the square root of a negative pivot): the callers test
    for them (the fused iteration's point is then not finite, and a proof of conditioning fails)."""
    G = ca.SX.sym("G", n, n)
    name = f"casadical_chol_{n}"
    register_c_body(name, _body(["  if (!res[0]) return 0;", *_chol_c(n, "arg[0]", "res[0]")], [n * n]))
    return ca.Function(name, [G], [_chol(G, n)])


@cache
def forward_function(n: int, k: int) -> ca.Function:
    """(U, B) → U⁻ᵀB, U n × n upper triangular, B n × k (the studentization's w_i = U⁻ᵀA_iᵀ of every pose)."""
    U, B = ca.SX.sym("U", n, n), ca.SX.sym("B", n, k)
    name = f"casadical_forward_{n}_{k}"
    register_c_body(
        name, _body(["  if (!res[0]) return 0;", *_forward_c(n, k, "arg[0]", "arg[1]", "res[0]")], [n * n, n * k])
    )
    return ca.Function(name, [U, B], [_forward(U, B)])


@cache
def chol_solve(n: int, k: int) -> ca.Function:
    """(U, B) → G⁻¹B for G = UᵀU (:func:`cholesky`), B n × k: U⁻ᵀ then U⁻¹, back substitution from the
    last row (j ascending in each sum)."""
    U, B = ca.SX.sym("U", n, n), ca.SX.sym("B", n, k)
    Y = _forward(U, B)
    X: list = [None] * n
    for i in reversed(range(n)):
        acc = Y[i, :]
        for j in range(i + 1, n):
            acc = acc - U[i, j] * X[j]
        X[i] = acc / U[i, i]
    name = f"casadical_chol_solve_{n}_{k}"
    lines = [
        "  casadi_real *X = res[0], *Y = w_;",
        "  if (!X) return 0;",
        *_forward_c(n, k, "arg[0]", "arg[1]", "Y"),
        *_rows_c(
            n,
            k,
            f"      for (c = 0; c < {k}; ++c) yi[c] = Y[i + {n}*c];",
            f"j = i + 1; j < {n}; ++j",
            f"arg[0][i + {n}*j]",
            f"arg[0][i + {n}*i]",
            f"for (i = {n - 1}; i >= 0; --i)",
            "X",
        ),
    ]
    register_c_body(name, _body(lines, [n * n, n * k], max(n * k, 1)))
    return ca.Function(name, [U, B], [ca.vertcat(*X) if n else ca.SX.zeros(0, k)])


@cache
def projection(NT: int, NR: int, gp: bool) -> ca.Function:
    """Pass B's blocks → the projected normal equations, with G_RR = UᵀU (:func:`cholesky`):
    (U, K1 = [D e]ᵀ[D e], K2 = [D e]ᵀR(, K3 = WᵀR, mask)) → (JᵀJ, −Jᵀρ).

    JᵀJ = ΣDᵀD − ZᵀZ and −Jᵀρ = ΣDᵀe − Zᵀz with [Z z] = U⁻ᵀ(ΣRᵀ[D e]) (so JᵀJ is symmetric by
    construction); Golub–Pereyra adds YᵀY, Y = U⁻ᵀG, G = ΣRᵀW times the 0/1 ``mask`` of the pairs
    (translation k, rotation j before it) (an input: a constant would be simplified in scalar code).
    """
    n1 = NR + 1
    U, K1, K2 = ca.SX.sym("U", NT, NT), ca.SX.sym("K1", n1, n1), ca.SX.sym("K2", n1, NT)
    ins = [U, K1, K2]
    rows = _minus_gram(K1, _forward(U, K2.T), NR, -1)  # [JᵀJ | −Jᵀρ] = K1[:NR] − ZzᵀZz (Zz = U⁻ᵀK2ᵀ)
    JtJ, Jtr = rows[:, :NR], rows[:, NR]
    lines = [
        "  casadi_real *JtJ = res[0], *Jtr = res[1], *Z = w_, *Y = w_ + " + str(NT * n1) + ", s;",
        "  const casadi_real *U = arg[0], *K1 = arg[1], *K2 = arg[2];",
        "  if (!JtJ || !Jtr) return 1;",
        *_forward_c(NT, n1, "U", "K2", "Z", ldb=n1, tb=True, row_major=True),
        *_gram_rows_c(NT, NR, n1, "Z", "JtJ", "Jtr", "K1", "-"),
    ]
    work = NT * n1
    if gp:
        K3, Mk = ca.SX.sym("K3", NR, NT), ca.SX.sym("mask", NT, NR)
        ins += [K3, Mk]
        JtJ = _minus_gram(JtJ, _forward(U, K3.T * Mk), NR, 1)  # + YᵀY, Y = U⁻ᵀ(K3ᵀ ∘ mask)
        lines += [
            "  {",
            "    const casadi_real *K3 = arg[3], *Mk = arg[4];",
            "    casadi_real *G = Y + " + str(NT * NR) + ";",
            f"    for (j = 0; j < {NR}; ++j) for (i = 0; i < {NT}; ++i) G[i + {NT}*j] = K3[j + {NR}*i]*Mk[i + {NT}*j];",
            *["  " + x for x in _forward_c(NT, NR, "U", "G", "Y", row_major=True)],
            *["  " + x for x in _gram_rows_c(NT, NR, NR, "Y", "JtJ", None, "JtJ", "+")],
            "  }",
        ]
        work += 2 * NT * NR
    name = f"casadical_projection_{NT}_{NR}{'_gp' if gp else ''}"
    register_c_body(name, _body(lines, [x.numel() for x in ins], max(work, 1)))
    return ca.Function(name, ins, [JtJ, Jtr])


def _minus_gram(K: ca.SX, Z: ca.SX, NR: int, sign: int) -> ca.SX:
    """Rows a < NR of K ∓ ZᵀZ (``sign`` −1 or +1): s = Z[0,a]·Z[0,:], then + Z[k,a]·Z[k,:] in k's order
    (the operations of :func:`_minus_dot_c` per entry); K as it is where Z has no rows."""
    out = []
    for a in range(NR):
        if Z.size1() == 0:
            out.append(K[a, :])
            continue
        s = Z[0, a] * Z[0, :]
        for k in range(1, Z.size1()):
            s = s + Z[k, a] * Z[k, :]
        out.append(K[a, :] - s if sign < 0 else K[a, :] + s)
    return ca.vertcat(*out) if out else ca.SX.zeros(0, K.size2())


def _gram_rows_c(NT: int, NR: int, m: int, Z: str, out: str, last: str | None, K: str, op: str) -> list[str]:
    """C of :func:`_minus_gram`: rows a < NR of K op ZᵀZ for a row-major Z (NT × m, ``Z[b + m·k]``), the b of a
    row innermost (independent sums, vectorised); columns b < NR to ``out`` (NR × NR), b = NR to ``last``.
    ``K`` is m wide (K1) for "-", ``out`` itself for "+"."""
    ldk = m if op == "-" else NR
    lines = ["  {", f"    casadi_real s_[{max(m, 1)}];", f"    for (a = 0; a < {NR}; ++a) {{"]
    if NT:
        lines += [
            f"      d = {Z}[a]; for (b = 0; b < {m}; ++b) s_[b] = d*{Z}[b];",
            f"      for (k = 1; k < {NT}; ++k) {{ d = {Z}[a + {m}*k]; for (b = 0; b < {m}; ++b) s_[b] = s_[b] + d*{Z}[b + {m}*k]; }}",
            f"      for (b = 0; b < {NR}; ++b) {out}[a + {NR}*b] = {K}[a + {ldk}*b] {op} s_[b];",
        ]
    else:  # no translations: K as it is
        lines.append(f"      for (b = 0; b < {NR}; ++b) {out}[a + {NR}*b] = {K}[a + {ldk}*b];")
    if last is not None:
        lines.append(f"      {last}[a] = {K}[a + {ldk}*{NR}]" + (f" {op} s_[{NR}];" if NT else ";"))
    return lines + ["    }", "  }"]

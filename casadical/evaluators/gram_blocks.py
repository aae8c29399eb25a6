"""Blocks of S Sᵀ for stacked per-pose rows, in hand-written C: the fused small-solve kernel's sums over poses.

The fused iteration (:meth:`.gram.GramKernels._fused_function`) stacks each pose's weighted factors
(three rows per pose: x, y, z) as the columns of an n × 3F matrix S and needs blocks of S Sᵀ: G_RR and
g_Ry for t, then ΣDᵀD, ΣRᵀD, ΣDᵀe, ΣRᵀe, Σeᵀe (and the Golub–Pereyra ΣRᵀW). As CasADi scalar code
(per-pose products, summed over the map) they were about 70 % of the kernel; CasADi's ``mtimes`` of
dense MX is slower still (sparse index loops). The loop of :func:`c_body` runs over the poses and adds
each pose's three rows at once, ``g[b] += (s0·x0[b] + s1·x1[b]) + s2·x2[b]``, contiguous in b, which
gcc vectorises with SSE2: part of every x86-64 CPU, and without FMA, so the same bits on every one.

:func:`gram_blocks` returns CasADi's serial map of the per-pose products with its outputs summed
(cleared, then each pose's 3-term products added in pose order): what CasADi's virtual machine
evaluates while the library compiles, and the same operations in the same order as the C loop, so
the VM computes the library's bits and a result does not depend on whether the kernel cache was warm.
Its name is registered with :func:`casadical.compile.register_c_body`: the generated library runs the
C loop in place of the map's body.
"""

from __future__ import annotations

import casadi as ca

from ..compile import register_c_body

__all__ = ["gram_blocks", "c_body"]

Block = tuple[int, int, int, int]


def _name(n: int, F: int, blocks: tuple[Block, ...]) -> str:
    return f"casadical_gram_{n}x{3 * F}_" + "_".join("_".join(map(str, b)) for b in blocks)


def gram_blocks(n: int, F: int, blocks: tuple[Block, ...]) -> ca.Function:
    """S (n × 3F) → one output per block ``(a0, a1, b0, b1)``: S[b0:b1] S[a0:a1]ᵀ, (b1−b0) × (a1−a0).

    Column-major, an output holds for each a its b's contiguously: the C loop's order. A block with
    equal ranges is symmetric (both triangles are written).
    """
    for a0, a1, b0, b1 in blocks:
        if not (0 <= a0 <= a1 <= n and 0 <= b0 <= b1 <= n):  # (an empty range: an empty block)
            raise ValueError(f"gram_blocks: block {(a0, a1, b0, b1)} outside 0..{n}")
    name = _name(n, F, blocks)
    X = ca.SX.sym("x", n, 3)  # one pose: (x_b0·x_a0 + x_b1·x_a1) + x_b2·x_a2 (SX's mtimes order)
    pose = ca.Function(f"{name}_pose", [X], [ca.mtimes(X[b0:b1, :], X[a0:a1, :].T) for a0, a1, b0, b1 in blocks])
    # CasADi writes the summing map as a plain map (map<F>_<pose>) and a sum: both unused by the C loop
    register_c_body(name, c_body(n, F, blocks), unused=(f"map{F}_{name}_pose", f"{name}_pose"))
    # the map's sum: cleared, then each pose's products added in pose order (CasADi's Map with reduce_out)
    return pose.map(name, "serial", F, [], list(range(len(blocks))))


def c_body(n: int, F: int, blocks: tuple[Block, ...]) -> str:
    """The C body of :func:`gram_blocks` (CasADi's calling convention: ``arg[0]`` = S, ``res[k]`` = block k;
    a null input is zeros, a null output is not wanted)."""
    lines = [
        "  const casadi_real *S = arg[0], *x0, *x1, *x2;",
        "  casadi_real *g, *ga, s0, s1, s2;",
        "  casadi_int i, a, b;",
    ]
    # cleared, then every pose's products added: the operations of gram_blocks' map
    for k, (a0, a1, b0, b1) in enumerate(blocks):
        na, nb = a1 - a0, b1 - b0
        sym = (a0, a1) == (b0, b1)
        lines += [
            f"  /* block {k}: S[{b0}:{b1}] S[{a0}:{a1}]^T{' (symmetric: upper half, then mirrored)' if sym else ''} */",
            f"  g = res[{k}];",
            "  if (g) {",
            f"    for (a = 0; a < {na * nb}; ++a) g[a] = 0;",
            f"    if (S) for (i = 0; i < {F}; ++i) {{",
            f"      x0 = S + {3 * n}*i; x1 = x0 + {n}; x2 = x1 + {n};",
            f"      for (a = 0; a < {na}; ++a) {{",
            f"        s0 = x0[{a0}+a]; s1 = x1[{a0}+a]; s2 = x2[{a0}+a]; ga = g + {nb}*a;",
            f"        for (b = {'a' if sym else '0'}; b < {nb}; ++b) "
            f"ga[b] += (s0*x0[{b0}+b] + s1*x1[{b0}+b]) + s2*x2[{b0}+b];",
            "      }",
            "    }",
        ]
        if sym:
            lines.append(f"    for (a = 1; a < {na}; ++a) for (b = 0; b < a; ++b) g[{nb}*a+b] = g[{nb}*b+a];")
        lines.append("  }")
    lines.append("  return 0;")
    return "\n".join(lines) + "\n"

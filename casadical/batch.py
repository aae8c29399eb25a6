"""Per-pose CasADi Functions evaluated over many poses in fixed-size compiled chunks.

``Function.map(M)`` for each new pose count M costs time superlinear in M
(about 1.7 s for 10⁵ and 32 s for 10⁶ PUMA positions on CasADi's virtual
machine). Here a Function is mapped over a fixed chunk of poses once,
compiled (one cached library per Function; see :mod:`.compile`), and called
chunk by chunk, the last chunk padded — time linear in M, memory beyond the
output independent of it.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from .compile import NativeFunction, compiled

__all__ = ["PoseMap", "pose_map"]

#: poses per call
CHUNK = 2048

_MAPS: dict = {}


class _VM:
    def __init__(self, f: ca.Function):
        self.f = f

    def raw(self, *args):
        return [np.asarray(v.full()).ravel(order="F") for v in self.f(*args)]


class PoseMap:
    """``f(q, *common) → outputs`` for every row of Q, the outputs stacked row by row.

    Parameters
    ----------
    f : casadi.Function
        First input: one pose's joint values (n × 1); the others are shared
        by all poses. Dense outputs.
    chunk : int
        Poses per compiled call.
    """

    def __init__(self, f: ca.Function, chunk: int = CHUNK):
        self.chunk = int(chunk)
        self.n = f.size1_in(0)
        if not all(f.sparsity_out(i).is_dense() for i in range(f.n_out())):  # outputs stored densely per pose
            ins: Any = f.sx_in() if f.is_a("SXFunction") else f.mx_in()  # casadi's stubs: SX and MX lists apart
            f = ca.Function(f.name() + "_dense", ins, [ca.densify(o) for o in f.call(ins)])
        self.out_sizes = [f.size1_out(i) * f.size2_out(i) for i in range(f.n_out())]
        mapped = f.map(f"{f.name()}_chunk{self.chunk}", "serial", self.chunk, list(range(1, f.n_in())), [])
        g = compiled(mapped)
        self.native = g is not mapped
        self.call = NativeFunction(g) if self.native else _VM(mapped)

    def __call__(self, Q: np.ndarray, *common) -> list[np.ndarray]:
        """Outputs (M, size of output i) for joint values Q (M, n), internal units."""
        Q = np.ascontiguousarray(Q, dtype=float)
        M, C = Q.shape[0], self.chunk
        outs = [np.empty((M, k)) for k in self.out_sizes]
        shared = [np.asarray(c, float) for c in common]
        pad = None
        for a in range(0, M, C):
            b = min(a + C, M)
            Qc = Q[a:b]
            if b - a < C:
                pad = np.zeros((C, self.n)) if pad is None else pad
                pad[: b - a] = Qc
                Qc = pad
            args = (Qc.T, *shared) if not self.native else (Qc, *shared)
            for o, v in zip(outs, self.call.raw(*args)):
                o[a:b] = v.reshape(C, -1)[: b - a]
        return outs


def pose_map(f: ca.Function, chunk: int = CHUNK) -> PoseMap:
    """The :class:`PoseMap` of ``f``, built (and compiled) once per process."""
    key = (f, chunk)
    pm = _MAPS.get(key)
    if pm is None:
        pm = PoseMap(f, chunk)
        _MAPS[key] = pm
    return pm


def pose_jacobian_chunks(kin, eta: np.ndarray, Q: np.ndarray, chunk: int = CHUNK):
    """Yield (start, J) with J (C, 3, N): per-pose position Jacobians chunk by chunk (compiled)."""
    f = pose_map(kin.position_jacobian, chunk)
    N = kin.model.n_params
    Q = np.ascontiguousarray(Q, dtype=float)
    for a in range(0, Q.shape[0], chunk):
        _, J = f(Q[a : a + chunk], np.asarray(eta, float))
        yield a, J.reshape(-1, N, 3).transpose(0, 2, 1)  # each pose's 3 × N block is stored column-major


def normal_matrix(kin, eta: np.ndarray, Q: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Σ_i (J_i D)ᵀ(J_i D) over all poses (N × N), J_i the position Jacobian; memory independent of M."""
    N = kin.model.n_params
    G = np.zeros((N, N))
    for _, J in pose_jacobian_chunks(kin, eta, Q):
        A = J.reshape(-1, N) if scale is None else J.reshape(-1, N) * scale
        G += A.T @ A
    return G

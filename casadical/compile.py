"""Compile CasADi Functions to native code where a C compiler is present.

:func:`compiled` generates C with ``casadi.CodeGenerator``, builds a shared
library with the system compiler (``$CC`` or ``gcc``/``cc``) and loads it
with ``casadi.external``. Libraries are cached by a hash of the generated
source in ``$CASADICAL_CACHE`` (default ``~/.cache/casadical``). Without a
compiler, or if compilation fails, the original Function (CasADi's virtual
machine) is returned, with the reason in :data:`LAST_FALLBACK`.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

__all__ = ["compiled", "native", "NativeFunction", "compiler", "cache_dir", "LAST_FALLBACK"]

#: reason of the most recent fallback to the virtual machine ('' if none)
LAST_FALLBACK = ""

_LOADED: dict[str, ca.Function] = {}


def compiler() -> str | None:
    """Path of the C compiler used, or None."""
    cc = os.environ.get("CC")
    for cand in ([cc] if cc else []) + ["gcc", "cc", "clang"]:
        path = shutil.which(cand)
        if path:
            return path
    return None


def cache_dir() -> Path:
    d = Path(os.environ.get("CASADICAL_CACHE", Path.home() / ".cache" / "casadical"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def compiled(f: ca.Function, flags: tuple[str, ...] = ("-O2",), enable: bool | None = None) -> ca.Function:
    """A natively compiled equivalent of ``f`` (or ``f`` itself if that is not possible).

    Parameters
    ----------
    f : casadi.Function
    flags : tuple of str
        Extra compiler flags.
    enable : bool, optional
        Force on/off; default on unless ``$CASADICAL_NO_COMPILE`` is set.
    """
    global LAST_FALLBACK
    if enable is None:
        enable = not os.environ.get("CASADICAL_NO_COMPILE")
    if not enable:
        LAST_FALLBACK = "compilation disabled"
        return f
    cc = compiler()
    if cc is None:
        LAST_FALLBACK = "no C compiler found"
        return f
    name = f.name()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(f)
            cg.generate(tmp + os.sep)
            src = Path(tmp, f"{name}.c").read_text()
        key = hashlib.sha1((src + " ".join(flags) + cc).encode()).hexdigest()[:16]
        hit = _LOADED.get(key)
        if hit is not None:
            return hit
        d = cache_dir()
        so = d / f"{name}_{key}.so"
        if not so.exists():
            c = d / f"{name}_{key}.c"
            c.write_text(src)
            tmp_so = d / f".{name}_{key}.{os.getpid()}.so"
            subprocess.run([cc, *flags, "-shared", "-fPIC", str(c), "-o", str(tmp_so), "-lm"],
                           check=True, capture_output=True, timeout=600)
            tmp_so.replace(so)
        g = ca.external(name, str(so))
        g._casadical_so = str(so)  # for NativeFunction
        _LOADED[key] = g
        LAST_FALLBACK = ""
        return g
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        LAST_FALLBACK = f"compilation failed: {exc}"
        return f


class NativeFunction:
    """Call a compiled CasADi Function through ctypes with numpy buffers.

    Skips the DM conversions of CasADi's Python wrapper, which dominate the
    cost of small calls (tens of µs). Inputs must be dense; outputs are
    returned as dense numpy arrays (column-major storage is respected).

    Parameters
    ----------
    f : casadi.Function
        The Function (used for names and sparsities).
    so : path
        Shared library built from ``f``'s generated code.
    """

    def __init__(self, f: ca.Function, so: str | os.PathLike):
        import ctypes

        import numpy as np

        self._np = np
        self.name = f.name()
        self.lib = ctypes.CDLL(str(so))
        self.fn = getattr(self.lib, self.name)
        self.fn.restype = ctypes.c_int
        work = getattr(self.lib, self.name + "_work")
        sz = [ctypes.c_longlong() for _ in range(4)]
        if work(*[ctypes.byref(s) for s in sz]):
            raise RuntimeError(f"{self.name}_work failed")
        n_arg, n_res, n_iw, n_w = (s.value for s in sz)
        for nm in ("_incref", "_checkout"):
            h = getattr(self.lib, self.name + nm, None)
            if h is not None:
                h()
        self.iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self.w = np.zeros(max(n_w, 1))
        self.arg = (ctypes.c_void_p * max(n_arg, 1))()
        self.res = (ctypes.c_void_p * max(n_res, 1))()
        self.in_shapes = []
        for i in range(f.n_in()):
            sp = f.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"{self.name}: input {i} is sparse; NativeFunction needs dense inputs")
            self.in_shapes.append((sp.size1(), sp.size2()))
        self.out = []
        for i in range(f.n_out()):
            sp = f.sparsity_out(i)
            buf = np.zeros(max(sp.nnz(), 1))
            self.res[i] = buf.ctypes.data
            rows = np.asarray(sp.row(), dtype=int)
            cols = np.repeat(np.arange(sp.size2()), np.diff(np.asarray(sp.colind(), dtype=int)))
            self.out.append((buf, sp.is_dense(), (sp.size1(), sp.size2()), rows, cols, sp.nnz()))
        self._keep = []
        self._c_iw = self.iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong))
        self._c_w = self.w.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self.fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]

    def __call__(self, *inputs):
        np = self._np
        keep = []
        for i, (x, shp) in enumerate(zip(inputs, self.in_shapes)):
            a = np.asarray(x, dtype=float)
            if a.size != shp[0] * shp[1]:
                raise ValueError(f"{self.name}: input {i} has {a.size} entries, expected {shp}")
            if a.ndim == 2 and a.shape == shp and not a.flags.f_contiguous:
                a = np.asfortranarray(a)
            elif not (a.flags.c_contiguous or a.flags.f_contiguous):
                a = np.ascontiguousarray(a)
            keep.append(a)
            self.arg[i] = a.ctypes.data
        if self.fn(self.arg, self.res, self._c_iw, self._c_w, 0):
            raise RuntimeError(f"{self.name}: evaluation failed")
        outs = []
        for buf, dense, shp, rows, cols, nnz in self.out:
            if dense:
                outs.append(buf[:nnz].reshape(shp, order="F").copy())
            else:
                d = np.zeros(shp)
                d[rows, cols] = buf[:nnz]
                outs.append(d)
        return outs


def native(f: ca.Function, flags: tuple[str, ...] = ("-O2",)) -> NativeFunction | None:
    """Compile ``f`` and wrap it as a :class:`NativeFunction`, or None if not possible."""
    g = compiled(f, flags)
    if g is f:
        return None
    so = getattr(g, "_casadical_so", None)
    if so is None:
        return None
    try:
        return NativeFunction(f, so)
    except (OSError, AttributeError, RuntimeError, ValueError) as exc:
        global LAST_FALLBACK
        LAST_FALLBACK = f"native wrapper failed: {exc}"
        return None

"""Compile CasADi Functions to native code where a C compiler is present.

:func:`compiled` (one Function) and :func:`compiled_library` (several in one
shared library, one compiler run) generate C with ``casadi.CodeGenerator``,
build it with the system compiler (``$CC`` or ``gcc``/``cc``/``clang``) and
load it with ``casadi.external``. :func:`cached_library` finds a library by
a key of what determines its code instead, so a warm cache never builds the
symbolic Functions nor generates their C. Without a compiler, or if
compilation fails, the original Functions (CasADi's virtual machine) are
returned, with the reason in :data:`LAST_FALLBACK`.

The kernel cache is an attack surface — a library in it is loaded into the
process — so it is guarded:

* the cache directory (``$CASADICAL_CACHE``, default ``~/.cache/casadical``)
  must be a real directory owned by the user; it is made (or tightened to)
  mode 0700. If that is not possible, a private temporary directory is used
  for this process instead (reason in :data:`CACHE_NOTE`);
* libraries are built under unique temporary names and renamed into place,
  so concurrent first runs never see a half-written file;
* the SHA-256 of each library is recorded beside it (``.so.sha256``) after a
  successful build and checked before every load; a mismatch (truncated
  file, another model's kernel under the expected name) means a rebuild,
  at most once per library and process;
* a file owned by someone else or writable by group/others is never loaded.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["compiled", "compiled_library", "cached_library", "source_digest", "native", "NativeFunction",
           "compiler", "cache_dir", "LAST_FALLBACK", "CACHE_NOTE"]

#: reason of the most recent fallback to the virtual machine ('' if none)
LAST_FALLBACK = ""
#: why the configured cache directory was not used ('' if it was)
CACHE_NOTE = ""

_LOADED: dict[str, dict[str, ca.Function]] = {}   # key → {name: external Function}
_REBUILT: set[str] = set()                        # keys rebuilt after a digest mismatch
_PRIVATE: list[Path] = []                         # this process's fallback cache dir
_NOTED: set[str] = set()                          # fallback reasons already reported


def compiler() -> str | None:
    """Path of the C compiler used, or None."""
    cc = os.environ.get("CC")
    for cand in ([cc] if cc else []) + ["gcc", "cc", "clang"]:
        path = shutil.which(cand)
        if path:
            return path
    return None


def _private_dir(reason: str) -> Path:
    global CACHE_NOTE
    if not _PRIVATE:
        _PRIVATE.append(Path(tempfile.mkdtemp(prefix="casadical-cache-")))  # mkdtemp: mode 0700
    CACHE_NOTE = f"{reason}; using the private directory {_PRIVATE[0]} for this process"
    return _PRIVATE[0]


def _owned_private(st: os.stat_result) -> bool:
    return st.st_uid == os.getuid() and not (st.st_mode & (stat.S_IWGRP | stat.S_IWOTH))


def cache_dir() -> Path:
    """The kernel cache directory: owned by the user, mode 0700 (else a private temp dir)."""
    global CACHE_NOTE
    d = Path(os.environ.get("CASADICAL_CACHE") or Path.home() / ".cache" / "casadical")
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(d)
        if not stat.S_ISDIR(st.st_mode):
            return _private_dir(f"kernel cache {d} is not a directory (or is a symbolic link)")
        if st.st_uid != os.getuid():
            return _private_dir(f"kernel cache {d} is owned by another user (uid {st.st_uid})")
        if stat.S_IMODE(st.st_mode) != 0o700:
            os.chmod(d, 0o700)  # ours: tighten (group/others could plant or swap libraries)
    except OSError as exc:
        return _private_dir(f"kernel cache {d} unusable ({exc})")
    CACHE_NOTE = ""
    return d


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _elf_complete(so: Path) -> str:
    """'' if ``so`` is a whole ELF shared object of this machine's word size, else what is wrong.

    A library cut short (its segments or section table reach past the end of
    the file) would be mapped and then fault with SIGBUS on first use, which
    no Python code can catch: it is refused before ``dlopen`` instead.
    """
    import struct
    import sys

    try:
        size = os.path.getsize(so)
        with open(so, "rb") as fh:
            head = fh.read(64)
            if len(head) < 52 or head[:4] != b"\x7fELF":
                return "not an ELF file"
            wide = head[4] == 2
            if wide != (sys.maxsize > 2 ** 32) or head[5] not in (1, 2):
                return "an ELF file of another word size"
            e = "<" if head[5] == 1 else ">"
            if wide:
                phoff, shoff = struct.unpack_from(e + "QQ", head, 0x20)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(e + "HHHH", head, 0x36)
            else:
                phoff, shoff = struct.unpack_from(e + "II", head, 0x1C)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(e + "HHHH", head, 0x2A)
            if struct.unpack_from(e + "H", head, 0x10)[0] != 3:   # ET_DYN
                return "not a shared object"
            if phnum == 0 or phoff + phnum * phentsize > size or shoff + shnum * shentsize > size:
                return f"truncated ({size} bytes; its headers reach past the end)"
            fh.seek(phoff)
            table = fh.read(phnum * phentsize)
        for i in range(phnum):
            if wide:
                off, filesz = struct.unpack_from(e + "Q", table, i * phentsize + 8)[0], \
                    struct.unpack_from(e + "Q", table, i * phentsize + 32)[0]
            else:
                off, filesz = struct.unpack_from(e + "I", table, i * phentsize + 4)[0], \
                    struct.unpack_from(e + "I", table, i * phentsize + 16)[0]
            if off + filesz > size:
                return f"truncated ({size} bytes; segment {i} ends at byte {off + filesz})"
    except (OSError, struct.error) as exc:
        return f"unreadable ({exc})"
    return ""


def _recorded_digest(dig: Path) -> str:
    """The hex digest recorded in ``dig`` ('' if it is not one: garbage bytes mean a mismatch, not an error)."""
    try:
        with open(dig, "rb") as fh:
            text = fh.read(200).decode("ascii").strip()
    except (OSError, UnicodeDecodeError):
        return ""
    return text if len(text) == 64 and all(c in "0123456789abcdef" for c in text) else ""


def _verified(so: Path) -> bool:
    """True if ``so`` is ours, not writable by others, a whole ELF library, and matches its recorded digest."""
    dig = so.with_name(so.name + ".sha256")
    try:
        st, sd = os.lstat(so), os.lstat(dig)
    except OSError:
        return False
    if not (stat.S_ISREG(st.st_mode) and stat.S_ISREG(sd.st_mode) and _owned_private(st) and _owned_private(sd)):
        return False
    want = _recorded_digest(dig)
    return bool(want) and not _elf_complete(so) and want == _sha256(so)


def _loads_in_child(so: str) -> str:
    """'' if a fresh process can ``dlopen`` ``so``; else why not (a crash there cannot take this process down)."""
    import sys

    code = "import ctypes, sys; ctypes.CDLL(sys.argv[1])"
    try:
        p = subprocess.run([sys.executable, "-I", "-S", "-c", code, so], capture_output=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"test load failed: {exc}"
    if p.returncode != 0:
        how = f"signal {-p.returncode}" if p.returncode < 0 else f"exit {p.returncode}"
        return f"test load in a child process failed ({how}): {p.stderr.decode(errors='replace')[-200:].strip()}"
    return ""


def _subreaper() -> None:
    """Linux: orphaned descendants are reparented to this process, not init (so they can be reaped here)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)   # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        pass


def _run_group(cmd: list[str], timeout: float) -> None:
    """Run ``cmd`` in its own process group; on any exit but success the whole group is killed and reaped.

    ``gcc`` runs ``cc1``, ``as`` and ``ld`` as its own children: killing
    only ``gcc`` (what ``subprocess.run`` does on Ctrl-C or SIGHUP) left
    ``cc1`` running after casadical had exited (issue 23 A.9).
    """
    import signal

    _subreaper()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except BaseException:   # Ctrl-C, SIGHUP/SIGTERM (the CLI's Terminated), the timeout
        from .outputs import _signals_held

        with _signals_held():   # a second signal must not cut the reaping short
            with contextlib.suppress(OSError):
                os.killpg(p.pid, signal.SIGKILL)   # the group exists while its leader is unreaped
            with contextlib.suppress(OSError, ValueError):
                p.wait()
            # gcc's own children (cc1, as), orphaned by its death, are ours to reap (we are a subreaper)
            with contextlib.suppress(ChildProcessError, OSError):
                while os.waitpid(-p.pid, 0)[0] > 0:
                    pass
        raise
    if p.returncode:
        raise subprocess.CalledProcessError(p.returncode, cmd, out, err)


def _build(cc: str, src: str, flags: tuple[str, ...], so: Path) -> None:
    """Compile ``src`` into ``so``: unique temporary names, digest first, then rename."""
    d = so.parent
    fd, c_tmp = tempfile.mkstemp(prefix=f".{so.stem}.", suffix=".c", dir=d)
    so_tmp = c_tmp[:-2] + ".so"
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(src)
        _run_group([cc, *flags, "-shared", "-fPIC", c_tmp, "-o", so_tmp, "-lm"], timeout=600)
        os.chmod(so_tmp, 0o700)
        bad = _elf_complete(Path(so_tmp)) or _loads_in_child(so_tmp)   # once per build: never a crash here
        if bad:
            raise RuntimeError(f"the library built for {so.name} is unusable: {bad}")
        # the digest goes in before the library: a reader never sees a new library without it
        _atomic_write(so.with_name(so.name + ".sha256"), _sha256(Path(so_tmp)).encode())
        os.replace(so_tmp, so)
    finally:
        Path(c_tmp).unlink(missing_ok=True)
        Path(so_tmp).unlink(missing_ok=True)


def _generate(functions: list[ca.Function], name: str) -> str:
    """The C source of ``functions`` in one file (CasADi's code generator)."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        return Path(tmp, f"{name}.c").read_text()


def _ensure_built(so: Path, key: str, cc: str, flags: tuple[str, ...], source) -> None:
    """Build ``so`` from ``source()`` unless it is ours and matches its digest (at most one rebuild)."""
    if _verified(so):
        return
    if so.exists() and key in _REBUILT:
        raise RuntimeError(f"{so} does not match its digest even after a rebuild")
    if so.exists():
        _REBUILT.add(key)
    _build(cc, source(), flags, so)
    if not _verified(so):
        raise RuntimeError(f"{so} does not match its digest after building it")


def _load(so: Path, names) -> dict[str, ca.Function]:
    lib = {}
    for n in names:
        g = ca.external(n, str(so))
        g._casadical_so = str(so)
        lib[n] = g
    return lib


def _note_fallback() -> None:
    """Say (once per reason) that the kernels run on CasADi's virtual machine: correct, only slower."""
    import warnings

    if LAST_FALLBACK not in _NOTED:
        _NOTED.add(LAST_FALLBACK)
        warnings.warn(f"native kernels unavailable, using CasADi's virtual machine (same results, slower): "
                      f"{LAST_FALLBACK[:300]}", stacklevel=3)


def _compiler_or_reason(enable: bool | None) -> tuple[str | None, str]:
    if enable is None:
        enable = not os.environ.get("CASADICAL_NO_COMPILE")
    if not enable:
        return None, "compilation disabled"
    cc = compiler()
    return cc, "" if cc else "no C compiler found"


def compiled_library(functions: list[ca.Function], name: str, flags: tuple[str, ...] = ("-O2",),
                     enable: bool | None = None) -> dict[str, ca.Function]:
    """Compile several Functions into one cached shared library.

    Parameters
    ----------
    functions : list of casadi.Function
        Distinct names; dependencies shared between them are generated once.
    name : str
        Prefix of the library's file name.
    flags : tuple of str
        Extra compiler flags.
    enable : bool, optional
        Force on/off; default on unless ``$CASADICAL_NO_COMPILE`` is set.

    Returns
    -------
    dict
        Function name → native Function; the inputs themselves (VM) if
        compilation is not possible (reason in :data:`LAST_FALLBACK`).
    """
    global LAST_FALLBACK
    vm = {f.name(): f for f in functions}
    cc, why = _compiler_or_reason(enable)
    if cc is None:
        LAST_FALLBACK = why
        return vm
    try:
        src = _generate(functions, name)
        key = hashlib.sha256("\0".join([src, " ".join(flags), cc, ca.__version__]).encode()).hexdigest()[:20]
        hit = _LOADED.get(key)
        if hit is not None:
            return hit
        so = cache_dir() / f"{name}_{key}.so"
        _ensure_built(so, key, cc, flags, lambda: src)
        lib = _LOADED[key] = _load(so, vm)
        LAST_FALLBACK = ""
        return lib
    except (OSError, subprocess.SubprocessError, RuntimeError, ValueError) as exc:
        LAST_FALLBACK = f"compilation failed: {exc}"
        _note_fallback()
        return vm


def source_digest(*files: str | os.PathLike) -> str:
    """SHA-256 of the given files' bytes (the Python sources that generate a kernel), for :func:`cached_library`."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def cached_library(name: str, key_parts: list[str], names: list[str], build, flags: tuple[str, ...] = ("-O2",),
                   enable: bool | None = None) -> dict[str, ca.Function]:
    """Like :func:`compiled_library`, keyed by the inputs that determine the code: a warm cache builds nothing.

    :func:`compiled_library` generates the C source to find the library;
    for large kernels building the symbolic Functions and generating their
    code costs more than loading them (0.2 s for the Gram kernels). Here
    the key is ``key_parts`` (the caller lists everything the generated code
    depends on: model structure, sizes, and :func:`source_digest` of the
    modules that write the expressions) plus the flags, the compiler and
    the CasADi version, and ``build()`` is called only on a miss, or for
    the virtual-machine fallback. The cache's guards are those of
    :func:`compiled_library` (0700 directory, digest checked before every
    load, one rebuild on a mismatch).

    Parameters
    ----------
    name : str
        Prefix of the library's file name.
    key_parts : list of str
    names : list of str
        Names of the Functions in the library (those ``build()`` returns).
    build : callable
        ``build() → list of casadi.Function`` named ``names``.
    flags, enable
        As for :func:`compiled_library`.

    Returns
    -------
    dict
        Function name → native Function, or ``build()``'s Functions (VM) if
        compilation is not possible (reason in :data:`LAST_FALLBACK`).
    """
    global LAST_FALLBACK
    cc, why = _compiler_or_reason(enable)
    built: list = []

    def funcs():
        if not built:
            built.extend(build())
            got = sorted(f.name() for f in built)
            if got != sorted(names):
                raise ValueError(f"{name}: build() made {got}, expected {sorted(names)}")
        return built

    if cc is None:
        LAST_FALLBACK = why
        return {f.name(): f for f in funcs()}
    key = hashlib.sha256("\0".join(["cached", name, *key_parts, " ".join(flags), cc, ca.__version__])
                         .encode()).hexdigest()[:20]
    hit = _LOADED.get(key)
    if hit is not None:
        return hit
    try:
        so = cache_dir() / f"{name}_{key}.so"
        _ensure_built(so, key, cc, flags, lambda: _generate(funcs(), name))
        lib = _LOADED[key] = _load(so, names)
        LAST_FALLBACK = ""
        return lib
    except (OSError, subprocess.SubprocessError, RuntimeError, ValueError) as exc:
        LAST_FALLBACK = f"compilation failed: {exc}"
        _note_fallback()
        return {f.name(): f for f in funcs()}


def compiled(f: ca.Function, flags: tuple[str, ...] = ("-O2",), enable: bool | None = None) -> ca.Function:
    """A natively compiled equivalent of ``f`` (or ``f`` itself if that is not possible)."""
    return compiled_library([f], f.name(), flags, enable)[f.name()]


class NativeFunction:
    """Evaluate a CasADi Function through ``Function.buffer()`` on numpy arrays.

    The buffer call skips the DM conversions of CasADi's Python wrapper, which
    dominate small calls: on a trivial compiled Function 0.12 µs per call
    against 4.6 µs through a hand-written ctypes caller and ~150 µs for the
    PUMA's fused iteration through ``Function.__call__`` (measured by
    ``scripts/benchmark.py``, rows ``call:*``). Inputs must be dense; each
    input's memory is read in CasADi's column-major order, so a C-ordered
    ``(C, 3)`` array serves as a ``3 × C`` input without a copy.

    Parameters
    ----------
    f : casadi.Function
        Any Function (usually a native one from :func:`compiled`).
    """

    def __init__(self, f: ca.Function, so: str | os.PathLike | None = None):
        self.f = f
        self.name = f.name()
        self.buf, self._eval = f.buffer()
        self.in_sizes = []
        for i in range(f.n_in()):
            sp = f.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"{self.name}: input {i} is sparse; NativeFunction needs dense inputs")
            self.in_sizes.append((sp.size1(), sp.size2()))
        self.out = []
        for i in range(f.n_out()):
            sp = f.sparsity_out(i)
            buf = np.zeros(max(sp.nnz(), 1))
            self.buf.set_res(i, memoryview(buf))
            rows = np.asarray(sp.row(), dtype=int)
            cols = np.repeat(np.arange(sp.size2()), np.diff(np.asarray(sp.colind(), dtype=int)))
            self.out.append((buf, sp.is_dense(), (sp.size1(), sp.size2()), rows, cols, sp.nnz()))
        self._keep: list = [None] * f.n_in()

    def raw(self, *inputs) -> list[np.ndarray]:
        """Evaluate; the output buffers themselves (nonzeros, column-major), valid until the next call."""
        for i, (x, shp) in enumerate(zip(inputs, self.in_sizes)):
            a = x if isinstance(x, np.ndarray) and x.dtype == np.float64 else np.asarray(x, dtype=float)
            if a.size != shp[0] * shp[1]:
                raise ValueError(f"{self.name}: input {i} has {a.size} entries, expected {shp}")
            if a.ndim == 2 and a.shape == shp:
                a = (a if a.flags.f_contiguous else np.asfortranarray(a)).T  # column-major memory, as a C view
            elif not a.flags.c_contiguous:
                a = np.ascontiguousarray(a)
            self._keep[i] = a  # the buffer holds only a pointer
            self.buf.set_arg(i, memoryview(a))
        self._eval()
        if self.buf.ret():
            raise RuntimeError(f"{self.name}: evaluation failed")
        return [o[0] for o in self.out]

    def __call__(self, *inputs) -> list[np.ndarray]:
        """Evaluate; dense output arrays (copies) of the Function's output shapes."""
        self.raw(*inputs)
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
    global LAST_FALLBACK
    g = compiled(f, flags)
    if g is f:
        return None
    try:
        return NativeFunction(g)
    except (AttributeError, RuntimeError, ValueError) as exc:
        LAST_FALLBACK = f"native wrapper failed: {exc}"
        return None

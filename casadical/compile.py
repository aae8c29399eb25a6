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
import dataclasses
import hashlib
import os
import re
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = [
    "compiled",
    "compiled_library",
    "cached_library",
    "source_digest",
    "native",
    "NativeFunction",
    "compiler",
    "cache_dir",
    "LAST_FALLBACK",
    "CACHE_NOTE",
    "KernelGroup",
    "KernelCalls",
    "kernel_calls",
    "join_background",
    "compile_seconds",
    "compile_timer",
    "CompileTimer",
    "VMFunction",
    "register_c_body",
]

#: reason of the most recent fallback to the virtual machine ('' if none)
LAST_FALLBACK = ""
#: why the configured cache directory was not used ('' if it was)
CACHE_NOTE = ""

_LOADED: dict[str, dict[str, ca.Function]] = {}  # key → {name: external Function}
_REBUILT: set[str] = set()  # keys rebuilt after a digest mismatch
_PRIVATE: list[Path] = []  # this process's fallback cache dir
_NOTED: set[str] = set()  # fallback reasons already reported
_CHILDREN: set = set()  # running compiler processes (each leads its own group)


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


def _write_digest(path: Path, digest: str) -> None:
    """Write ``digest`` to ``path`` atomically (:func:`casadical.outputs.atomic_file`), mode 0600."""
    from .outputs import atomic_file

    with atomic_file(path, what="kernel digest") as tmp:
        tmp.write_bytes(digest.encode())
        os.chmod(tmp, 0o600)  # atomic_file gives outputs the umask's mode; the cache's files stay private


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
            if wide != (sys.maxsize > 2**32) or head[5] not in (1, 2):
                return "an ELF file of another word size"
            e = "<" if head[5] == 1 else ">"
            if wide:
                phoff, shoff = struct.unpack_from(e + "QQ", head, 0x20)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(e + "HHHH", head, 0x36)
            else:
                phoff, shoff = struct.unpack_from(e + "II", head, 0x1C)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(e + "HHHH", head, 0x2A)
            if struct.unpack_from(e + "H", head, 0x10)[0] != 3:  # ET_DYN
                return "not a shared object"
            if phnum == 0 or phoff + phnum * phentsize > size or shoff + shnum * shentsize > size:
                return f"truncated ({size} bytes; its headers reach past the end)"
            fh.seek(phoff)
            table = fh.read(phnum * phentsize)
        for i in range(phnum):
            if wide:
                off, filesz = (
                    struct.unpack_from(e + "Q", table, i * phentsize + 8)[0],
                    struct.unpack_from(e + "Q", table, i * phentsize + 32)[0],
                )
            else:
                off, filesz = (
                    struct.unpack_from(e + "I", table, i * phentsize + 4)[0],
                    struct.unpack_from(e + "I", table, i * phentsize + 16)[0],
                )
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

        ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        pass


def _run_group(cmd: list[str], timeout: float, cwd: str | None = None) -> None:
    """Run ``cmd`` in its own process group (see :func:`_run_groups`)."""
    _run_groups([cmd], timeout, cwd)


def _run_groups(cmds: list[list[str]], timeout: float, cwd: str | None = None) -> None:
    """Run ``cmds`` at once, each in its own process group; on any exit but success every group is killed
    and reaped.

    ``gcc`` runs ``cc1``, ``as`` and ``ld`` as its own children: killing
    only ``gcc`` (what ``subprocess.run`` does on Ctrl-C or SIGHUP) left
    ``cc1`` running after casadical had exited (issue 23 A.9).
    """
    import signal

    _subreaper()
    procs: list = []
    t_end = time.monotonic() + timeout
    try:
        for cmd in cmds:
            procs.append(
                subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, cwd=cwd)
            )
            _CHILDREN.add(procs[-1])  # a background build's compiler is killed if the join at exit is interrupted
        outs = [p.communicate(timeout=max(0.0, t_end - time.monotonic())) for p in procs]
    except BaseException:  # Ctrl-C, SIGHUP/SIGTERM (the CLI's Terminated), the timeout
        from .signals import held

        with held():  # a second signal must not cut the reaping short
            for p in procs:
                with contextlib.suppress(OSError):
                    os.killpg(p.pid, signal.SIGKILL)  # the group exists while its leader is unreaped
            for p in procs:
                with contextlib.suppress(OSError, ValueError):
                    p.wait()
                # gcc's own children (cc1, as), orphaned by its death, are ours to reap (we are a subreaper)
                with contextlib.suppress(ChildProcessError, OSError):
                    while os.waitpid(-p.pid, 0)[0] > 0:
                        pass
        raise
    finally:
        for p in procs:
            _CHILDREN.discard(p)
    for p, cmd, (out, err) in zip(procs, cmds, outs):
        if p.returncode:
            raise subprocess.CalledProcessError(p.returncode, cmd, out, err)


_FUNCTION = re.compile(
    r"^static int (casadi_f\d+)\((const casadi_real\*\* arg, casadi_real\*\* res, "
    r"casadi_int\* iw, casadi_real\* w, int mem)\) \{\n",
    re.M,
)


_CALL = re.compile(r"\bcasadi_f\d+\(")


def _split(src: str) -> list[str]:
    """CasADi's C of one library as translation units to compile at once: ``[src]``, or, on a machine with
    two cores or more, the file with its largest leaf functions (calling no other generated function)
    moved to a second unit, up to half of the file.

    The generated per-pose kernels are single functions of thousands of
    lines, and gcc's time is about linear in them: the PUMA's fused kernel
    (pass A 1170 lines, pass B 2350) compiled in ~0.75 s as two units where
    one took 1.2 s; its library now has several functions of 5–25 KB
    (per-pose passes, the position Jacobian, the studentization). The
    second unit is the file's preamble (helpers and constants, renamed by
    CasADi's ``CODEGEN_PREFIX``; its exported configuration functions made
    static) and the functions, hidden visibility; in the first each body
    becomes a call of its moved copy.
    """
    if (os.cpu_count() or 1) < 2:
        return [src]
    defs = list(_FUNCTION.finditer(src))
    spans = [(m, src.find("\n}\n", m.end())) for m in defs]
    if not spans or any(e < 0 for _, e in spans):
        return [src]
    leaves = sorted(
        ((m, e + 3) for m, e in spans if not _CALL.search(src, m.end(), e)), key=lambda me: me[0].start() - me[1]
    )
    moved: list[tuple[re.Match, int]] = []
    size = 0
    for m, end in leaves:  # the largest, then the next largest while the second unit stays at most half the file
        if not moved or size + end - m.start() <= len(src) // 2:
            moved.append((m, end))
            size += end - m.start()
    if size < max(20_000, len(src) // 4):  # small: one unit is as fast
        return [src]
    hidden = '__attribute__((visibility("hidden")))'
    unit = (
        f"#define CASADI_CODEGEN_PREFIX\n#define CODEGEN_PREFIX casadical_part_\n"
        f"#define CASADI_SYMBOL_EXPORT static __attribute__((unused))\n{src[: defs[0].start()]}"
    )
    first = src
    for m, end in sorted(moved, key=lambda me: -me[0].start()):  # from the end: earlier offsets stay valid
        name, params = m.group(1), m.group(2)
        ext = f"casadical_part_{name[len('casadi_') :]}"
        unit += f"{hidden} int {name}({params}) {{\n{src[m.end() : end]}"
        stub = f"{hidden} int {ext}({params});\nstatic int {name}({params}) {{ return {ext}(arg, res, iw, w, mem); }}\n"
        first = first[: m.start()] + stub + first[end:]
    return [first, unit]


def _build(cc: str, src: str, flags: tuple[str, ...], so: Path) -> None:
    """Compile ``src`` into ``so``: in a private temporary folder, digest first, then rename.

    A large file is compiled as two units at once (:func:`_split`) and linked.
    The sources keep fixed names, given relative to that folder: gcc writes
    the source's name into the library, so builds of one source are byte
    for byte the same whichever process made them. With unique names they
    differed, and a process that raced another to build the same kernel
    could find the other's digest beside its own library ("does not match
    its digest after building it", 2 in 8 runs of test_concurrent_first_runs).
    """
    units = _split(src)
    _notice(max(len(u) for u in units), flags)  # the units compile at once: the largest sets the time
    tmp = tempfile.mkdtemp(prefix=f".{so.stem}.", dir=so.parent)
    files = [f"{so.stem}.c"] + [f"{so.stem}.{i}.c" for i in range(1, len(units))]
    objs = [f[:-2] + ".o" for f in files]
    so_tmp = Path(tmp, so.name)
    try:
        for f, text in zip(files, units):
            Path(tmp, f).write_text(text)
        if len(units) == 1:
            _run_group([cc, *flags, "-shared", "-fPIC", files[0], "-o", so.name, "-lm"], timeout=600, cwd=tmp)
        else:
            _run_groups([[cc, *flags, "-fPIC", "-c", f, "-o", o] for f, o in zip(files, objs)], timeout=600, cwd=tmp)
            _run_group([cc, *flags, "-shared", "-fPIC", *objs, "-o", so.name, "-lm"], timeout=600, cwd=tmp)
        os.chmod(so_tmp, 0o700)
        bad = _elf_complete(so_tmp) or _loads_in_child(str(so_tmp))  # once per build: never a crash here
        if bad:
            raise RuntimeError(f"the library built for {so.name} is unusable: {bad}")
        # the digest goes in before the library: a reader never sees a new library without it
        _write_digest(so.with_name(so.name + ".sha256"), _sha256(so_tmp))
        os.replace(so_tmp, so)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


#: Function name → hand-written C body put in place of CasADi's in generated code (:func:`register_c_body`)
_C_BODIES: dict[str, tuple[str, tuple[str, ...]]] = {}


def register_c_body(name: str, body: str, unused: tuple[str, ...] = ()) -> None:
    """Have :func:`_generate` compile ``body`` for the Function called ``name`` wherever CasADi writes one.

    ``body`` is the inside of a function in CasADi's calling convention (``arg``, ``res``, ``iw``, ``w``,
    ``mem``; return 0 on success) and must compute what the Function computes; the Function itself is
    what CasADi's virtual machine evaluates. The name must determine the body (a second registration of
    a name with another body is an error): libraries are cached by their generated source. ``unused``:
    Functions that CasADi's body called and ``body`` does not; their code is dropped where nothing else
    calls it (the scalar code of a Gram map's per-pose products was 8000 lines of the PUMA's library).
    """
    old = _C_BODIES.setdefault(name, (body, tuple(unused)))
    if old != (body, tuple(unused)):
        raise ValueError(f"register_c_body: {name} is registered with another body")


def _substitute_bodies(src: str) -> tuple[str, int]:
    """``src`` with the bodies of the registered Functions replaced (:func:`register_c_body`), and their count."""
    count = 0
    for name, (body, unused) in _C_BODIES.items():
        got = _function_span(src, name)
        if got is None:
            continue
        _, start, end = got
        src = src[:start] + body + src[end:]
        count += 1
        for dead in unused:
            got = _function_span(src, dead)
            if got is not None and src.count(f"{got[0]}(") == 1:  # its definition only: nothing calls it
                at = src.find(f"/* {dead}:(")
                src = src[:at] + src[got[2] + 2 :]
    return src, count


def _function_span(src: str, name: str) -> tuple[str, int, int] | None:
    """(C name, start, end) of the body of the generated Function ``name`` (after its opening brace, at its
    closing brace), or None if ``src`` has none."""
    at = src.find(f"/* {name}:(")
    if at < 0:
        return None
    m = _FUNCTION.search(src, at)
    end = src.find("\n}\n", m.end()) if m is not None else -1
    if m is None or end < 0 or src.find("*/\n", at) + 3 != m.start():
        raise RuntimeError(f"the generated code of {name} is not where it was expected")
    return m.group(1), m.end(), end + 1


def _generate(functions: list[ca.Function], name: str) -> str:
    """The C source of ``functions`` in one file (CasADi's code generator), with the registered C bodies."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        return _substitute_bodies(Path(tmp, f"{name}.c").read_text())[0]


def _ensure_built(so: Path, key: str, cc: str, flags: tuple[str, ...], source) -> bool:
    """Build ``so`` from ``source()`` unless it is ours and matches its digest (at most one rebuild).

    True if it built (generated and compiled), False if the cached library was used.
    """
    if _verified(so):
        return False
    if so.exists() and key in _REBUILT:
        raise RuntimeError(f"{so} does not match its digest even after a rebuild")
    if so.exists():
        _REBUILT.add(key)
    _build(cc, source(), flags, so)
    if not _verified(so):
        raise RuntimeError(f"{so} does not match its digest after building it")
    return True


def _load(so: Path, names) -> dict[str, ca.Function]:
    lib = {}
    for n in names:
        g = ca.external(n, str(so))
        g._casadical_so = str(so)  # type: ignore[attr-defined]  # a tag on the casadi object: its library
        lib[n] = g
    return lib


def _note_fallback() -> None:
    """Say (once per reason) that the kernels run on CasADi's virtual machine: correct, only slower."""
    import warnings

    if LAST_FALLBACK not in _NOTED:
        _NOTED.add(LAST_FALLBACK)
        warnings.warn(
            f"native kernels unavailable, using CasADi's virtual machine (same results, slower): {LAST_FALLBACK[:300]}",
            stacklevel=3,
        )


def _compiler_or_reason(enable: bool | None) -> tuple[str | None, str]:
    if enable is None:
        enable = not os.environ.get("CASADICAL_NO_COMPILE")
    if not enable:
        return None, "compilation disabled"
    cc = compiler()
    return cc, "" if cc else "no C compiler found"


def compiled_library(
    functions: list[ca.Function], name: str, flags: tuple[str, ...] = ("-O2",), enable: bool | None = None
) -> dict[str, ca.Function]:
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
        key = hashlib.sha256("\0".join([src, " ".join(flags), cc, ca.__version__]).encode()).hexdigest()[:20]  # type: ignore[attr-defined]  # casadi's stubs omit __version__
        hit = _LOADED.get(key)
        if hit is not None:
            return hit
        so = cache_dir() / f"{name}_{key}.so"
        _timed(_ensure_built, so, key, cc, flags, lambda: src)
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


def cached_library(
    name: str,
    key_parts: list[str],
    names: list[str],
    build,
    flags: tuple[str, ...] = ("-O2",),
    enable: bool | None = None,
) -> dict[str, ca.Function]:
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
    key = hashlib.sha256(
        "\0".join(["cached", name, *key_parts, " ".join(flags), cc, ca.__version__]).encode()  # type: ignore[attr-defined]  # casadi's stubs omit __version__
    ).hexdigest()[:20]
    hit = _LOADED.get(key)
    if hit is not None:
        return hit
    try:
        so = cache_dir() / f"{name}_{key}.so"
        _timed(_ensure_built, so, key, cc, flags, lambda: _generate(funcs(), name))
        lib = _LOADED[key] = _load(so, names)
        LAST_FALLBACK = ""
        return lib
    except (OSError, subprocess.SubprocessError, RuntimeError, ValueError) as exc:
        LAST_FALLBACK = f"compilation failed: {exc}"
        _note_fallback()
        return {f.name(): f for f in funcs()}


# --- compile time: a process-wide clock, timers for blocks, the terminal notice ------------------

#: compiler seconds per KiB of generated C by optimisation flag, for the notice's estimate (gcc 12 on
#: the 2-core benchmark machine: the PUMA's 105 KiB fused kernel takes 1.2 s at -O2, 0.85 s at -O1)
_RATE = {"-O0": 0.003, "-O1": 0.008, "-O2": 0.011, "-O3": 0.012, "-Os": 0.010}
_LOCK = threading.RLock()
_CLOCK = {"seconds": 0.0, "waited": 0.0, "builds": 0}
_TIMERS: list = []  # open compile_timer() blocks
_NOTICE: list = []  # [True] once the notice was shown
_PENDING: dict = {}  # library key → _Background build (running or finished)
_ATEXIT: list = []  # join_background registered with atexit
_FAILED: dict = {}  # library key → why its build failed (VM for it from then on)


@dataclasses.dataclass
class CompileTimer:
    """Kernel compilation attributed to a block of code (see :func:`compile_timer`).

    Attributes
    ----------
    seconds : float
        Generation, compiler and checks of the builds started in the block;
        a background build counts once it has finished (call
        :func:`join_background` first to be sure it has).
    waited : float
        The part the block itself was blocked on (synchronous builds): what
        to subtract from a timer around the block to get its solve time.
    builds : int
        Libraries built.
    """

    seconds: float = 0.0
    waited: float = 0.0
    builds: int = 0


@contextlib.contextmanager
def compile_timer():
    """Context: a :class:`CompileTimer` collecting the kernel compilation started inside it.

    Examples
    --------
    >>> with compile_timer() as ct:     # doctest: +SKIP
    ...     res = solve(...)
    >>> join_background(); res.time_s - ct.waited, ct.seconds   # doctest: +SKIP
    """
    t = CompileTimer()
    with _LOCK:
        _TIMERS.append(t)
    try:
        yield t
    finally:
        with _LOCK:
            _TIMERS.remove(t)


def compile_seconds(waited: bool = False) -> float:
    """Seconds of kernel generation and compilation in this process so far.

    Parameters
    ----------
    waited : bool
        Only what callers were blocked on (synchronous builds and
        :func:`join_background`), not the background builds themselves.
    """
    with _LOCK:
        return _CLOCK["waited" if waited else "seconds"]


def _account(seconds: float, timers: list, waited: bool, count: int = 1) -> None:
    """Add ``seconds`` of compilation (``count`` libraries) to the clock and ``timers``; ``waited``: blocking."""
    with _LOCK:
        for t in timers:
            t.seconds += seconds
            t.builds += count
            if waited:
                t.waited += seconds
        _CLOCK["seconds"] += seconds
        _CLOCK["builds"] += count
        if waited:
            _CLOCK["waited"] += seconds


def _timed(ensure, *args) -> None:
    """``ensure(*args)`` (:func:`_ensure_built`), its time on the clock if it built (the caller waited)."""
    with _LOCK:
        timers = list(_TIMERS)
    t0 = time.perf_counter()
    if ensure(*args):
        _account(time.perf_counter() - t0, timers, waited=True)


def _notice(src_bytes: int, flags: tuple[str, ...]) -> None:
    """Once per process, on a terminal only: say that a compile is coming and about how long it takes."""
    if _NOTICE or os.environ.get("PYTEST_CURRENT_TEST") or os.environ.get("CASADICAL_QUIET_COMPILE"):
        return
    try:
        if not sys.stderr.isatty():
            return
    except (AttributeError, ValueError):  # replaced or closed stderr
        return
    _NOTICE.append(True)
    rate = next((_RATE[f] for f in reversed(flags) if f in _RATE), _RATE["-O2"])
    est = max(0.1, rate * src_bytes / 1024)
    print(f"compiling kernels for this robot, once: ~{est:.1f} s", file=sys.stderr, flush=True)


# --- kernels loaded group by group on first use; a cold group compiled in the background ---------


class _Background:
    """One library built in a thread (the compiler itself is a child process in its own group)."""

    def __init__(self, so: Path, key: str, cc: str, flags: tuple[str, ...], src: str):
        with _LOCK:
            self.timers = list(_TIMERS)
        self.so = so
        self.error: Exception | None = None
        self.thread = threading.Thread(
            target=self._run, args=(key, cc, flags, src), daemon=True, name=f"casadical-compile-{so.stem}"
        )
        if not _ATEXIT:
            import atexit

            _ATEXIT.append(atexit.register(join_background))  # daemon thread: joined here, no compiler outlives us
        self.thread.start()

    def _run(self, key, cc, flags, src) -> None:
        t0 = time.perf_counter()
        try:
            _ensure_built(self.so, key, cc, flags, lambda: src)
        except (OSError, subprocess.SubprocessError, RuntimeError, ValueError) as exc:
            self.error = exc
        finally:
            _account(time.perf_counter() - t0, self.timers, waited=False, count=0)

    def done(self) -> bool:
        return not self.thread.is_alive()


def join_background(timeout: float | None = None) -> float:
    """Wait for this process's background kernel builds; the seconds waited.

    Runs at interpreter exit too (``atexit``): no compiler process outlives
    the command, and the next run finds the library in the cache. If the
    wait is interrupted (Ctrl-C), the compilers are killed and reaped.
    """
    t0 = time.perf_counter()
    with _LOCK:
        timers = list(_TIMERS)
    try:
        for b in list(_PENDING.values()):
            b.thread.join(timeout)
    except BaseException:
        from .signals import held

        with held():
            for p in list(_CHILDREN):
                with contextlib.suppress(OSError):
                    os.killpg(p.pid, 9)
            for b in list(_PENDING.values()):
                b.thread.join(5.0)  # the thread reaps its compiler and removes its temporary files
        raise
    waited = time.perf_counter() - t0
    with _LOCK:  # blocking, but not more compilation (the builds count their own time)
        _CLOCK["waited"] += waited
        for t in timers:
            t.waited += waited
    return waited


@dataclasses.dataclass(frozen=True)
class KernelGroup:
    """Call keys compiled into one library, and how.

    Attributes
    ----------
    keys : tuple of str
        Call keys (see :class:`KernelCalls`) in the library.
    flags : tuple of str
        Compiler flags.
    background : bool
        On a cold cache, serve the calls from CasADi's virtual machine at
        once and compile in a background thread; the calls switch to the
        library when asked for again after it is ready (and the next
        process loads it). For kernels a solve calls a few times (the fused
        iteration of a small fit); bulk kernels are compiled before use.
    """

    keys: tuple
    flags: tuple = ("-O2",)
    background: bool = False


class KernelCalls(Mapping):
    """Call key → :class:`NativeFunction` (or :class:`VMFunction`), each group's library loaded or built on first use.

    A warm group is loaded from the cache (no symbolic Function is built);
    a cold one is compiled now, or in the background
    (:attr:`KernelGroup.background`) while its calls run on CasADi's
    virtual machine (the same operations: results agree to rounding). The
    library key is that of :func:`cached_library` plus the group's name.
    Look a call up again (``calls[key]``) to get the native one once ready.

    Parameters
    ----------
    name : str
        Prefix of the libraries' file names.
    key_parts : list of str
        What the generated code depends on (as for :func:`cached_library`).
    names : dict
        Call key → name of the CasADi Function.
    groups : dict
        Group name → :class:`KernelGroup`; every key in exactly one group.
    build : callable
        ``build(keys) → {key: casadi.Function}`` for some keys (the symbolic
        Functions; called only on a cache miss or for the VM).
    enable : bool, optional
        As for :func:`compiled_library`.
    """

    def __init__(
        self,
        name: str,
        key_parts: list[str],
        names: dict[str, str],
        groups: dict[str, KernelGroup],
        build: Callable[[list[str]], dict],
        enable: bool | None = None,
    ):
        self.name, self._names, self._groups, self._make = name, dict(names), dict(groups), build
        self._group_of = {k: g for g, grp in self._groups.items() for k in grp.keys}
        missing = set(self._names) ^ set(self._group_of)
        if missing:
            raise ValueError(f"{name}: keys not in exactly one group: {sorted(missing)}")
        self.cc, self.reason = _compiler_or_reason(enable)
        self._key_parts = list(key_parts)
        self._ready: dict = {}  # key → its final call (native, or the VM for good)
        self._vm: dict = {}  # key → VM call (while a background build runs)
        self._funcs: dict = {}  # key → symbolic Function

    @property
    def native(self) -> bool:
        """True if the calls are to be compiled (a compiler is present and enabled)."""
        return self.cc is not None

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, key: str) -> NativeFunction | VMFunction:
        try:
            return self._ready[key]
        except KeyError:
            return self._resolve(key)

    def is_native(self, key: str) -> bool:
        """True if ``self[key]`` is (now) a compiled library's Function, not the virtual machine."""
        return hasattr(self[key].f, "_casadical_so")

    def _functions(self, keys) -> list:
        todo = [k for k in keys if k not in self._funcs]
        if todo:
            made = self._make(todo)
            for k in todo:
                f = made[k]
                if f.name() != self._names[k]:
                    raise ValueError(f"{self.name}: build() made {f.name()} for {k}, expected {self._names[k]}")
                self._funcs[k] = f
        return [self._funcs[k] for k in keys]

    def _vm_call(self, key: str, final: bool) -> VMFunction:
        call = self._vm.get(key)
        if call is None:
            call = self._vm[key] = VMFunction(self._functions([key])[0])
        if final:
            self._ready[key] = call
        return call

    def _lib_key(self, g: str) -> str:
        parts = ["kernels", self.name, g, *self._key_parts, " ".join(self._groups[g].flags), self.cc, ca.__version__]  # type: ignore[attr-defined]  # casadi's stubs omit __version__
        return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:20]

    def _fallback(self, key: str, exc: BaseException) -> VMFunction:
        global LAST_FALLBACK
        LAST_FALLBACK = f"compilation failed: {exc}"
        _note_fallback()
        for k in self._groups[self._group_of[key]].keys:
            self._vm_call(k, True)
        return self._ready[key]

    def _resolve(self, key: str) -> NativeFunction | VMFunction:
        global LAST_FALLBACK
        g = self._group_of[key]  # KeyError for an unknown key, as a dict
        grp = self._groups[g]
        if self.cc is None:
            LAST_FALLBACK = self.reason
            return self._vm_call(key, True)
        lk = self._lib_key(g)
        fnames = [self._names[k] for k in grp.keys]
        try:
            if lk in _FAILED:  # another instance's build of this library failed: not again in this process
                raise _FAILED[lk]
            lib = _LOADED.get(lk)
            if lib is None:
                so = cache_dir() / f"{self.name}_{g.lower()}_{lk}.so"
                pending = _PENDING.get(lk)
                if pending is not None and not pending.done():
                    return self._vm_call(key, False)
                if pending is not None:
                    del _PENDING[lk]
                    if pending.error is not None:
                        raise pending.error
                elif grp.background and not _verified(so):
                    t0 = time.perf_counter()  # the symbolic Functions (the VM needs them too) and their C
                    src = _generate(self._functions(grp.keys), f"{self.name}_{g.lower()}")
                    with _LOCK:
                        timers = list(_TIMERS)
                    _account(time.perf_counter() - t0, timers, waited=True)
                    _PENDING[lk] = _Background(so, lk, self.cc, grp.flags, src)
                    return self._vm_call(key, False)
                else:
                    _timed(
                        _ensure_built,
                        so,
                        lk,
                        self.cc,
                        grp.flags,
                        lambda: _generate(self._functions(grp.keys), f"{self.name}_{g.lower()}"),
                    )
                lib = _LOADED[lk] = _load(so, fnames)
            self._ready.update({k: NativeFunction(lib[self._names[k]]) for k in grp.keys})
            return self._ready[key]
        except (OSError, subprocess.SubprocessError, RuntimeError, ValueError) as exc:
            _FAILED[lk] = exc
            return self._fallback(key, exc)


def kernel_calls(
    name: str,
    key_parts: list[str],
    names: dict[str, str],
    groups: dict[str, KernelGroup],
    build: Callable[[list[str]], dict],
    enable: bool | None = None,
) -> KernelCalls:
    """The :class:`KernelCalls` of a set of kernels (see there for the parameters)."""
    return KernelCalls(name, key_parts, names, groups, build, enable)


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
            self.buf.set_res(i, memoryview(buf))  # type: ignore[call-arg, arg-type]  # casadi's stub: size is optional; numpy's declares __buffer__ for 3.12+ only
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
            self.buf.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]  # casadi's stub: size is optional; numpy's declares __buffer__ for 3.12+ only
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


class VMFunction:
    """The interface of :class:`NativeFunction` on CasADi's virtual machine (through ``Function.__call__``).

    Outputs have their true sizes, also empty ones (a model without
    rotation parameters), where a buffer needs at least one element.
    """

    def __init__(self, f: ca.Function):
        self.f = f
        self.name = f.name()
        self.in_sizes = [(f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]

    def __call__(self, *inputs) -> list[np.ndarray]:
        """Evaluate; dense output arrays of the Function's output shapes."""
        args = []
        for x, shp in zip(inputs, self.in_sizes):
            a = np.asarray(x, float)
            args.append(a if a.shape == shp else a.ravel().reshape(shp, order="F"))
        return [np.asarray(v.full()) for v in self.f.call(args)]

    def raw(self, *inputs) -> list[np.ndarray]:
        """Evaluate; the outputs' entries in column-major order."""
        return [v.ravel(order="F") for v in self(*inputs)]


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

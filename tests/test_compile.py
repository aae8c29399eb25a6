"""The kernel cache: permissions, digests, atomic and concurrent builds (casadical.compile)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import casadical.compile as cmp
from casadical.compile import NativeFunction, cache_dir, compiled, compiler

REPO = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler")


def _fn(name="sq", k=2.0):
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [k * x * x])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("CASADICAL_CACHE", str(d))
    monkeypatch.setattr(cmp, "_LOADED", {})
    monkeypatch.setattr(cmp, "_REBUILT", set())
    monkeypatch.setattr(cmp, "_FAILED", {})
    return d


def _so(d: Path, name: str) -> Path:
    (so,) = [p for p in d.glob(f"{name}_*.so")]
    return so


def test_cache_dir_made_private(cache):
    cache.mkdir(mode=0o755)
    os.chmod(cache, 0o755)
    assert cache_dir() == cache
    assert stat.S_IMODE(os.stat(cache).st_mode) == 0o700
    assert cmp.CACHE_NOTE == ""


def test_cache_dir_of_another_user_is_not_used(cache, monkeypatch):
    cache.mkdir()
    real = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: real + 12345)
    d = cache_dir()
    assert d != cache and "owned by another user" in cmp.CACHE_NOTE
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700


def test_cache_path_that_is_a_file_or_symlink(cache, tmp_path):
    cache.write_text("not a directory")
    assert cache_dir() != cache and str(cache) in cmp.CACHE_NOTE
    cache.unlink()
    real = tmp_path / "real"
    real.mkdir()
    cache.symlink_to(real)
    assert cache_dir() != cache


@needs_cc
def test_build_records_digest_and_loads(cache):
    g = compiled(_fn())
    so = _so(cache, "sq")
    assert g._casadical_so == str(so)
    assert (so.parent / (so.name + ".sha256")).read_text() == cmp._sha256(so)
    assert stat.S_IMODE(os.stat(so).st_mode) & 0o077 == 0
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # no temporary files left
    np.testing.assert_allclose(g([1, 2, 3]).full().ravel(), [2, 8, 18])


@needs_cc
@pytest.mark.parametrize("damage", ["truncate", "other-model", "world-writable", "no-digest"])
def test_damaged_library_is_rebuilt_not_loaded(cache, damage):
    compiled(_fn("other", 5.0))
    compiled(_fn())
    so = _so(cache, "sq")

    def replace(data: bytes):  # a new file (never rewrite a library this process has mapped)
        tmp = so.with_name("damaged")
        tmp.write_bytes(data)
        os.replace(tmp, so)

    if damage == "truncate":
        replace(so.read_bytes()[:100])
    elif damage == "other-model":  # another kernel under the expected name (its own digest left beside it)
        replace(_so(cache, "other").read_bytes())
    elif damage == "world-writable":
        os.chmod(so, 0o777)
    else:
        (so.parent / (so.name + ".sha256")).unlink()
    assert not cmp._verified(so)
    cmp._LOADED.clear()  # a new process
    g = compiled(_fn())
    assert cmp.LAST_FALLBACK == ""
    np.testing.assert_allclose(g([1, 2, 3]).full().ravel(), [2, 8, 18])
    assert cmp._verified(so)


@needs_cc
def test_persistent_mismatch_falls_back_to_vm(cache, monkeypatch):
    f = _fn()
    compiled(f)
    cmp._LOADED.clear()
    monkeypatch.setattr(cmp, "_verified", lambda so: False)  # e.g. a file swapped after every build
    g = compiled(f)
    assert g is f and "digest" in cmp.LAST_FALLBACK


@needs_cc
def test_concurrent_first_runs(cache):
    """Several processes building the same new kernel at once all get a valid library."""
    code = (
        "import casadi as ca, numpy as np; from casadical.compile import compiled, LAST_FALLBACK; "
        "import casadical.compile as c; x = ca.SX.sym('x', 3); "
        "g = compiled(ca.Function('race', [x], [ca.sin(x) * 7])); "
        "assert c.LAST_FALLBACK == '', c.LAST_FALLBACK; "
        "print(float(g([1, 2, 3]).full()[1, 0]))"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO), CASADICAL_CACHE=str(cache))
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e
        assert abs(float(o.strip()) - 7 * np.sin(2)) < 1e-12
    assert cmp._verified(_so(cache, "race"))


@needs_cc
def test_builds_of_one_source_are_byte_identical(tmp_path):
    """What makes concurrent first runs safe: whoever built it, a library matches the digest beside it."""
    src = cmp._generate([ca.Function("same", [ca.SX.sym("x", 2)], [ca.SX.sym("x", 2) * 0 + 3])], "same")
    libs = []
    for d in ("a", "b"):
        (tmp_path / d).mkdir(mode=0o700)
        so = tmp_path / d / "same_0.so"
        cmp._build(str(compiler()), src, ("-O1",), so)
        libs.append(so.read_bytes())
        assert sorted(p.name for p in (tmp_path / d).iterdir()) == ["same_0.so", "same_0.so.sha256"]
    assert libs[0] == libs[1]


def test_unprivileged_user_does_not_use_a_foreign_cache(cache):
    """As another user (privileges dropped), a cache owned by root is never used."""
    if os.getuid() != 0:
        pytest.skip("needs root to drop privileges")
    cache.mkdir()
    code = "import casadical.compile as c; d = c.cache_dir(); assert str(d) != %r, d; print(c.CACHE_NOTE)" % str(cache)
    env = dict(os.environ, PYTHONPATH=str(REPO), CASADICAL_CACHE=str(cache), HOME="/tmp")
    try:
        subprocess.run([sys.executable, "-c", "pass"], user=65534, check=True, capture_output=True, timeout=60)
    except (subprocess.CalledProcessError, PermissionError, OSError):
        pytest.skip("the interpreter is not accessible to an unprivileged user here")
    p = subprocess.run([sys.executable, "-c", code], user=65534, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "private directory" in p.stdout


@needs_cc
def test_native_function_buffer_layouts(cache):
    x = ca.SX.sym("x", 2, 3)
    y = ca.SX.sym("y", 3)
    f = ca.Function("lay", [x, y], [ca.mtimes(x, y), x.T])
    nf = NativeFunction(compiled(f))
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(2, 3)), rng.normal(size=3)
    for Xin in (X, np.asfortranarray(X), X[:, ::1]):
        a, b = nf(Xin, Y)
        np.testing.assert_allclose(a.ravel(), X @ Y, rtol=1e-14)
        np.testing.assert_allclose(b, X.T, rtol=1e-14)
    # a C-ordered (3, 2) array is read as the 2 × 3 column-major input (the kernels' chunk layout)
    a, _ = nf(np.ascontiguousarray(X.T), Y)
    np.testing.assert_allclose(a.ravel(), X @ Y, rtol=1e-14)
    with pytest.raises(ValueError, match="entries"):
        nf(np.zeros(5), Y)


def _counting_build(calls: list, k=2.0):
    def build():
        calls.append(1)
        return [_fn("csq", k)]

    return build


@needs_cc
def test_cached_library_builds_only_on_a_miss(cache):
    """A warm cache loads the library by its key without building the Functions or generating C."""
    calls: list = []
    lib = cmp.cached_library("csq", ["k=2"], ["csq"], _counting_build(calls))
    assert len(calls) == 1 and cmp.LAST_FALLBACK == ""
    so = _so(cache, "csq")
    assert lib["csq"]._casadical_so == str(so) and cmp._verified(so)
    cmp._LOADED.clear()  # a new process
    lib = cmp.cached_library("csq", ["k=2"], ["csq"], _counting_build(calls))
    assert len(calls) == 1, "a warm cache built the Functions"
    np.testing.assert_allclose(lib["csq"]([1, 2, 3]).full().ravel(), [2, 8, 18])
    # another key (e.g. another model structure) is another library
    lib = cmp.cached_library("csq", ["k=5"], ["csq"], _counting_build(calls, 5.0))
    assert len(calls) == 2 and len(list(cache.glob("csq_*.so"))) == 2
    np.testing.assert_allclose(lib["csq"]([1, 2, 3]).full().ravel(), [5, 20, 45])


@needs_cc
def test_cached_library_damaged_is_rebuilt_and_vm_fallback(cache, monkeypatch):
    calls: list = []
    cmp.cached_library("csq", ["k=2"], ["csq"], _counting_build(calls))
    so = _so(cache, "csq")
    tmp = so.with_name("damaged")
    tmp.write_bytes(so.read_bytes()[:100])
    os.replace(tmp, so)  # truncated under its name, digest left beside it
    cmp._LOADED.clear()
    lib = cmp.cached_library("csq", ["k=2"], ["csq"], _counting_build(calls))
    assert len(calls) == 2 and cmp._verified(so) and cmp.LAST_FALLBACK == ""
    np.testing.assert_allclose(lib["csq"]([1, 2, 3]).full().ravel(), [2, 8, 18])
    # a mismatch that persists after a rebuild: the virtual machine, never the file
    cmp._LOADED.clear()
    monkeypatch.setattr(cmp, "_verified", lambda so: False)
    lib = cmp.cached_library("csq", ["k=2"], ["csq"], _counting_build(calls))
    assert not hasattr(lib["csq"], "_casadical_so") and "digest" in cmp.LAST_FALLBACK


def test_cached_library_without_compiler_and_wrong_names(cache, monkeypatch):
    calls: list = []
    monkeypatch.setenv("CASADICAL_NO_COMPILE", "1")
    lib = cmp.cached_library("csq", ["k=2"], ["csq"], _counting_build(calls))
    assert len(calls) == 1 and not hasattr(lib["csq"], "_casadical_so")
    assert cmp.LAST_FALLBACK == "compilation disabled"
    with pytest.raises(ValueError, match="expected"):
        cmp.cached_library("csq", ["k=2"], ["other"], _counting_build(calls))


# ------------------------------------------------------------------ issue 23 A.8 and A.10: hostile cache files


@needs_cc
@pytest.mark.parametrize("cut", [100, 0.5, -1])
def test_truncated_library_with_matching_digest_is_never_loaded(cache, cut):
    """A library cut short whose .sha256 was rewritten to match: refused by the ELF check (it would SIGBUS)."""
    compiled(_fn())
    so = _so(cache, "sq")
    data = so.read_bytes()
    n = cut if isinstance(cut, int) and cut > 0 else len(data) + cut if isinstance(cut, int) else int(len(data) * cut)
    tmp = so.with_name("damaged")
    tmp.write_bytes(data[:n])
    os.chmod(tmp, 0o700)
    os.replace(tmp, so)
    (so.parent / (so.name + ".sha256")).write_text(cmp._sha256(so))
    assert "truncated" in cmp._elf_complete(so) or "not an ELF" in cmp._elf_complete(so)
    assert not cmp._verified(so)
    cmp._LOADED.clear()
    g = compiled(_fn())  # rebuilt (once), not loaded
    np.testing.assert_allclose(g([1, 2, 3]).full().ravel(), [2, 8, 18])
    assert cmp._verified(so) and cmp._elf_complete(so) == ""


def test_elf_check_refuses_what_is_not_a_library(tmp_path):
    f = tmp_path / "x.so"
    f.write_bytes(b"\x7fELF")
    assert cmp._elf_complete(f)
    f.write_bytes(b"garbage" * 100)
    assert cmp._elf_complete(f) == "not an ELF file"
    assert cmp._elf_complete(Path(sys.executable).resolve()) in ("", "not a shared object")  # whole, but an executable


@needs_cc
@pytest.mark.parametrize(
    "garbage",
    [b"\xbc\xff\x00 random bytes", b"", b"0" * 64, b"x" * 10_000_000],
    ids=["binary", "empty", "zeros", "huge"],
)
def test_garbage_digest_means_rebuild_not_a_failed_fit(cache, garbage):
    """A .sha256 of random bytes raised UnicodeDecodeError inside the solver: the PUMA fit ended 'not converged'."""
    compiled(_fn())
    so = _so(cache, "sq")
    (so.parent / (so.name + ".sha256")).write_bytes(garbage)
    assert not cmp._verified(so)
    cmp._LOADED.clear()
    g = compiled(_fn())
    assert cmp.LAST_FALLBACK == ""
    np.testing.assert_allclose(g([1, 2, 3]).full().ravel(), [2, 8, 18])


@needs_cc
def test_build_whose_library_crashes_on_load_falls_back_to_vm(cache, monkeypatch):
    monkeypatch.setattr(cmp, "_loads_in_child", lambda so: "test load in a child process failed (signal 7)")
    monkeypatch.setattr(cmp, "_NOTED", set())
    f = _fn()
    with pytest.warns(UserWarning, match="using CasADi's virtual machine .*signal 7"):
        g = compiled(f)
    assert g is f and "signal 7" in cmp.LAST_FALLBACK
    assert not list(cache.glob("sq_*.so")), "an unusable library is never put in the cache"


@needs_cc
def test_child_load_check_sees_a_crash(tmp_path):
    bad = tmp_path / "bad.so"
    bad.write_bytes(b"\x7fELF" + b"\0" * 60)
    assert "failed" in cmp._loads_in_child(str(bad))


# --- kernels compiled group by group; cold groups in the background (issue 28) ---------------------


def _kernel_set(calls: list, k=2.0):
    """Two groups: 'bulk' (compiled before use) and 'small' (compiled in the background when cold)."""
    x = ca.SX.sym("x", 3)
    fs = {
        "bulk": ca.Function("kbulk", [x], [k * ca.sin(x) * x]),
        "small": ca.Function("ksmall", [x], [ca.cos(x) + k * x]),
    }

    def build(keys):
        calls.append(tuple(keys))
        return {key: fs[key] for key in keys}

    groups = {"bulk": cmp.KernelGroup(("bulk",)), "small": cmp.KernelGroup(("small",), background=True)}
    return cmp.kernel_calls("kset", [f"k={k}"], {key: f.name() for key, f in fs.items()}, groups, build), fs


@needs_cc
def test_background_group_serves_the_vm_then_the_library(cache):
    calls: list = []
    kc, fs = _kernel_set(calls)
    x = np.array([0.1, -0.7, 2.0])
    with cmp.compile_timer() as ct:
        first = kc["small"]
        assert not kc.is_native("small")  # the VM now; the compiler runs in a thread
        vm = first(x)[0].copy()
        cmp.join_background()
    assert kc.is_native("small") and kc["small"] is not first
    np.testing.assert_allclose(kc["small"](x)[0], vm, rtol=1e-12, atol=1e-12)  # VM and native agree
    np.testing.assert_allclose(vm.ravel(), fs["small"](x).full().ravel(), rtol=0, atol=0)
    assert ct.builds == 1 and ct.seconds > 0 and ct.waited >= 0
    assert len(list(cache.glob("kset_small_*.so"))) == 1 and calls == [("small",)]
    cmp._LOADED.clear()  # a new process: loads the library, builds nothing
    kc2, _ = _kernel_set(calls)
    assert kc2.is_native("small") and calls == [("small",)]


@needs_cc
def test_bulk_group_is_built_before_use_and_timed(cache):
    calls: list = []
    kc, fs = _kernel_set(calls)
    w0 = cmp.compile_seconds(waited=True)
    with cmp.compile_timer() as ct:
        assert kc.is_native("bulk")  # compiled synchronously: native at once
    assert ct.builds == 1 and ct.waited > 0 and cmp.compile_seconds(waited=True) - w0 >= ct.waited - 1e-9
    x = np.array([0.3, 0.2, -1.0])
    np.testing.assert_allclose(kc["bulk"](x)[0].ravel(), fs["bulk"](x).full().ravel(), rtol=1e-12, atol=1e-12)
    assert calls == [("bulk",)] and not list(cache.glob("kset_small_*.so"))  # the other group: untouched
    with pytest.raises(KeyError):
        kc["nope"]


def test_kernel_calls_without_compiler(cache, monkeypatch):
    monkeypatch.setenv("CASADICAL_NO_COMPILE", "1")
    calls: list = []
    kc, _ = _kernel_set(calls)
    assert not kc.native and not kc.is_native("small") and not kc.is_native("bulk")
    assert cmp.LAST_FALLBACK == "compilation disabled"
    assert not any(b.so.name.startswith("kset") for b in cmp._PENDING.values())
    with pytest.raises(ValueError, match="exactly one group"):
        cmp.kernel_calls("bad", [], {"a": "fa"}, {}, lambda keys: {})


_COLD = """
import sys, casadi as ca, numpy as np, casadical.compile as c
x = ca.SX.sym("x", 3)
f = ca.Function("kproc", [x], [ca.exp(x) * x])
kc = c.kernel_calls("kproc", ["v1"], {"f": "kproc"}, {"f": c.KernelGroup(("f",), background=True)},
                    lambda keys: (print("built", file=sys.stderr), {"f": f})[1])
print("native" if kc.is_native("f") else "vm", float(kc["f"]([1.0, 2.0, 3.0])[0].sum()))
"""


@needs_cc
def test_background_compile_is_joined_at_exit_and_used_next_run(cache):
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST"}
    env.update(CASADICAL_CACHE=str(cache), PYTHONPATH=str(REPO))
    run = [sys.executable, "-c", _COLD]
    p1 = subprocess.run(run, capture_output=True, text=True, env=env, timeout=300)
    assert p1.returncode == 0, p1.stderr
    assert p1.stdout.split()[0] == "vm" and "built" in p1.stderr
    assert "compiling kernels" not in p1.stderr  # stderr is not a terminal
    assert len(list(cache.glob("kproc_f_*.so"))) == 1  # the exit waited for the compiler
    p2 = subprocess.run(run, capture_output=True, text=True, env=env, timeout=300)
    assert p2.returncode == 0 and p2.stdout.split()[0] == "native" and "built" not in p2.stderr
    assert p2.stdout.split()[1] == p1.stdout.split()[1]  # same numbers from the VM and the library


@needs_cc
def test_compile_notice_on_a_terminal_only(cache):
    import pty

    env = {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST"}
    env.update(CASADICAL_CACHE=str(cache), PYTHONPATH=str(REPO))
    master, slave = pty.openpty()
    try:
        p = subprocess.run([sys.executable, "-c", _COLD], stdout=subprocess.PIPE, stderr=slave, env=env, timeout=300)
        os.close(slave)
        out = b""
        with pytest.raises(OSError):  # EIO once the child's end is closed and drained
            while chunk := os.read(master, 4096):
                out += chunk
    finally:
        os.close(master)
    assert p.returncode == 0
    assert out.decode().count("compiling kernels for this robot, once: ~") == 1


@needs_cc
@pytest.mark.parametrize("method", ["two-step", "varpro"])
def test_puma_cold_fit_on_the_vm_equals_the_native_fit(cache, method, monkeypatch):
    """The first small fit of a model runs on the VM while its fused kernel compiles; the next one is native."""
    import casadical as cc
    from casadical.evaluators import gram as streaming  # the kernels moved from solvers/streaming.py
    from casadical.solvers import Options, prepare, solve_prepared
    from casadical.solvers.streaming import kernels_for

    monkeypatch.setattr(streaming, "_KERNELS", {})  # a new process: no kernels loaded yet

    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    cold = solve_prepared(prep, method, backend="gram")
    assert any(b.so.parent == cache for b in cmp._PENDING.values())  # it ran on the VM, compiling meanwhile
    k = kernels_for(prep.kin, 4096, method == "varpro")
    F = f"F{-(-prep.M // 8) * 8}"
    cmp.join_background()
    assert k._calls.is_native(F)
    warm = solve_prepared(prepare(pu.model, pu.data, Options()), method, backend="gram")
    assert cold.success and warm.success and cold.extra["fused"] and warm.extra["fused"]
    assert cold.iterations == warm.iterations
    np.testing.assert_allclose(warm.eta, cold.eta, rtol=1e-12, atol=1e-12)
    assert abs(warm.cost / cold.cost - 1) < 1e-12


@needs_cc
def test_large_function_compiled_as_two_units(cache, monkeypatch):
    """A generated file whose largest function is most of it compiles as two units at once, same numbers."""
    x = ca.SX.sym("x", 6)
    e = x
    for i in range(250):
        e = ca.sin(e) * 0.5 + ca.cos(x * (i % 7)) * e[::-1]
    f = ca.Function("big", [x], [e, ca.dot(e, x)])
    src = cmp._generate([f], "big")
    assert len(cmp._split(src)) == 2
    with monkeypatch.context() as m:
        m.setattr(os, "cpu_count", lambda: 1)
        assert cmp._split(src) == [src]
    g = compiled(f)
    assert hasattr(g, "_casadical_so")
    v = np.linspace(-1, 1, 6)
    for a, b in zip(g(v), f(v)):
        np.testing.assert_allclose(a.full(), b.full(), rtol=1e-12, atol=1e-12)


@needs_cc
def test_failed_background_build_falls_back_once_per_process(cache, monkeypatch):
    """A compiler that fails: the calls stay on the VM (warned once) and no later instance compiles again."""
    monkeypatch.setattr(cmp, "_NOTED", set())
    monkeypatch.setattr(cmp, "compiler", lambda: "/bin/false")
    calls: list = []
    kc, fs = _kernel_set(calls, k=7.0)
    kc["small"]
    cmp.join_background()
    with pytest.warns(UserWarning, match="virtual machine"):
        assert not kc.is_native("small")
    x = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(kc["small"](x)[0].ravel(), fs["small"](x).full().ravel(), rtol=0, atol=0)
    n = len(cmp._PENDING)
    kc2, _ = _kernel_set(calls, k=7.0)
    assert not kc2.is_native("small") and len(cmp._PENDING) == n and "compilation failed" in cmp.LAST_FALLBACK

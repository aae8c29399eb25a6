"""The chunked Gram-matrix solves give the same answer as the dense QR ones."""

from __future__ import annotations

import numpy as np
import pytest

import casadical as cc
from casadical.compile import NativeFunction, compiled, compiler, native
from casadical.solvers import Options, prepare, solve_prepared
from casadical.solvers.streaming import GramKernels, joint_features


def _synthetic(M: int, seed: int = 0):
    pu = cc.puma560()
    m = pu.model
    rng = np.random.default_rng(seed)
    eta = m.eta_nominal + rng.normal(0, 1, m.n_params) * np.where(
        np.isin(np.arange(m.n_params), m.rot_index), 0.005, 1.0
    )
    true = m.with_parameters(eta)
    data = cc.simulate_measurements(true, M, seed=seed, noise_mm=0.05, noise="gaussian", joint_range_deg=(-150, 150))
    return m, data, eta


@pytest.fixture(scope="module")
def synth():
    m, data, eta = _synthetic(3000)
    prep = prepare(m, data, Options())
    return prep, eta


@pytest.mark.parametrize("method,opts", [("two-step", {}), ("varpro", {}), ("varpro", {"jacobian": "kaufman"})])
def test_gram_equals_dense_puma(method, opts):
    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    dense = solve_prepared(prep, method, backend="dense", **opts)
    gram = solve_prepared(prep, method, backend="gram", **opts)
    assert dense.success and gram.success
    assert abs(gram.cost / dense.cost - 1) < 1e-10
    # the PUMA optimum is flat along j6's near-singular directions: compare predictions
    kin = cc.Kinematics(pu.model)
    Qv = pu.validation.q_internal(pu.model)
    assert np.abs(kin.positions(gram.eta, Qv) - kin.positions(dense.eta, Qv)).max() < 1e-6


@pytest.mark.parametrize("chunk,workers,warm", [(500, 1, None), (700, 2, None), (4096, 1, 200)])
def test_gram_equals_dense_many_poses(synth, chunk, workers, warm):
    """Several chunks (with a padded last one), forked workers, and the subsample warm start."""
    prep, eta_true = synth
    dense = solve_prepared(prep, "two-step", backend="dense")
    gram = solve_prepared(prep, "two-step", backend="gram", chunk=chunk, workers=workers, warm_start=warm)
    assert dense.success and gram.success, gram.message
    assert abs(gram.cost / dense.cost - 1) < 1e-11
    np.testing.assert_allclose(gram.eta, dense.eta, atol=1e-8)
    if warm:
        assert gram.extra["warm_start"]["poses"] == warm
    # and statistically consistent with the truth (noise 0.05 mm, 3000 poses)
    assert np.abs(gram.eta - eta_true).max() < 0.05


@pytest.mark.parametrize("warm", [None, 300])
def test_varpro_gram_equals_dense_many_poses(synth, warm):
    prep, _ = synth
    dense = solve_prepared(prep, "varpro", backend="dense")
    gram = solve_prepared(prep, "varpro", backend="gram", chunk=800, workers=1, warm_start=warm)
    assert abs(gram.cost / dense.cost - 1) < 1e-11
    np.testing.assert_allclose(gram.eta, dense.eta, atol=1e-8)


def test_kernels_vm_and_native_agree(synth):
    prep, _ = synth
    Q = joint_features(prep.free_model, prep.Q[:100])
    P = np.ascontiguousarray(prep.P[:100])
    vm = GramKernels(prep.kin, chunk=64, compile=False, golub_pereyra=True)
    nat = GramKernels(prep.kin, chunk=64, compile=True, golub_pereyra=True)
    r, t = prep.free_model.split(prep.eta0)
    for a, b in zip(vm.pass_a(r, Q, P), nat.pass_a(r, Q, P)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    for a, b in zip(vm.pass_b(r, t, Q, P), nat.pass_b(r, t, Q, P)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    # and the sums equal the dense matrices' products
    RB, cB = prep.kin.rc_batch(r, prep.Q[:100])
    np.testing.assert_allclose(vm.pass_a(r, Q, P)[0], RB.T @ RB, rtol=1e-12, atol=1e-9)
    D = prep.kin.drc_batch(r, t, prep.Q[:100])
    np.testing.assert_allclose(vm.pass_b(r, t, Q, P)[0], D.T @ D, rtol=1e-11, atol=1e-6)


@pytest.mark.skipif(compiler() is None, reason="no C compiler")
def test_native_function_matches_casadi():
    pu = cc.puma560()
    kin = cc.Kinematics(pu.model)
    f = kin.position_jacobian
    nf = native(f)
    assert isinstance(nf, NativeFunction)
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = rng.uniform(-3, 3, 6)
        eta = pu.model.eta_nominal + rng.normal(0, 0.01, 27)
        p1, J1 = nf(q, eta)
        p2, J2 = f(q, eta)
        np.testing.assert_allclose(p1.ravel(), p2.full().ravel(), rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(J1, J2.full(), rtol=1e-14, atol=1e-12)
    with pytest.raises(ValueError, match="entries"):
        nf(np.zeros(5), eta)
    g = compiled(f)
    np.testing.assert_allclose(g(q, eta)[1].full(), J2.full(), atol=1e-12)


def test_compile_disabled_falls_back(monkeypatch):
    import casadical.compile as cmp

    monkeypatch.setenv("CASADICAL_NO_COMPILE", "1")
    kin = cc.Kinematics(cc.puma560().model)
    assert compiled(kin.fk) is kin.fk
    assert "disabled" in cmp.LAST_FALLBACK
    assert native(kin.fk) is None


@pytest.mark.parametrize("method", ["two-step", "varpro"])
def test_one_library_serves_every_pose_count(synth, method, monkeypatch):
    """Fused (≤ 64 poses), small-chunk and padded passes agree with dense QR; other pose counts of the
    same fused capacity or past it build nothing (one library per capacity and one for the passes)."""
    import casadical.compile as cmp

    prep, _ = synth

    def sub(M):
        return prep.__class__(**{**prep.__dict__, "Q": prep.Q[:M], "P": prep.P[:M], "y": prep.P[:M].ravel()})

    for M in (13, 24, 64, 65, 300, 1031):
        gram = solve_prepared(sub(M), method, backend="gram", workers=1)
        dense = solve_prepared(sub(M), method, backend="dense")
        assert gram.success and dense.success, (M, gram.message)
        assert gram.extra["fused"] == (M <= 64)
        assert abs(gram.cost / dense.cost - 1) < 1e-9, M
        np.testing.assert_allclose(gram.eta, dense.eta, atol=1e-6)
    cmp.join_background()  # cold fused capacities were compiled in the background
    monkeypatch.setattr(GramKernels, "_build", lambda *a: pytest.fail("built the kernels again"))
    for M in (14, 23, 63, 66, 301, 1030):
        assert solve_prepared(sub(M), method, backend="gram", workers=1).success


@pytest.mark.skipif(compiler() is None, reason="no C compiler")
def test_warm_kernel_cache_builds_no_symbolic_functions(synth, monkeypatch):
    """A second process with the same model loads the Gram kernels without building them (casadical.compile)."""
    import casadical.compile as cmp

    prep, _ = synth
    Q = joint_features(prep.free_model, prep.Q[:100])
    P = np.ascontiguousarray(prep.P[:100])
    r, t = prep.free_model.split(prep.eta0)
    k1 = GramKernels(prep.kin, chunk=64)
    assert k1.native
    b1 = k1.pass_b(r, t, Q, P)  # the pass kernels are built on first use
    assert k1._calls.is_native("B64")
    monkeypatch.setattr(cmp, "_LOADED", {})  # a new process
    monkeypatch.setattr(GramKernels, "_build", lambda *a: pytest.fail("built the kernels on a warm cache"))
    k2 = GramKernels(prep.kin, chunk=64)
    assert k2.native
    for a, b in zip(b1, k2.pass_b(r, t, Q, P)):
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=0, atol=0)
    # another known constant is another kernel (compiled in as a constant)
    m2 = prep.free_model.with_known(prep.free_model.names[-1:])
    from casadical.solvers.streaming import _kernel_key

    assert _kernel_key(m2, 64) != _kernel_key(prep.free_model, 64)


@pytest.mark.parametrize("name", ["puma560", "rpprr", "arm7", "gmf_sr110"])
def test_geometric_rotation_derivatives_equal_ad(name):
    """The kernels' ∂(R t + c)/∂r and Golub–Pereyra term Σ(∂R/∂r)ᵀe (from the rotation axes, no AD)
    equal CasADi AD of the factorisation, at random r, t and joints (prismatic joints in rpprr)."""
    from casadical.model import load_model
    from casadical.solvers.varpro import _rtw_function

    model = load_model(cc.problems.problems_dir() / name / "model.txt")
    kin = cc.Kinematics(model)
    fm = model
    rng = np.random.default_rng(3)
    M = 11
    Q = rng.uniform(-2.5, 2.5, (M, fm.n_joints))
    r, t = rng.normal(0, 0.3, fm.n_rot), rng.normal(0, 300, fm.n_trans)
    P = kin.positions(fm.join(r, t), Q) + rng.normal(0, 1.0, (M, 3))
    k = GramKernels(kin, chunk=8, compile=False, golub_pereyra=True)
    DD, RD, De, Re, ee, G = k.pass_b(r, t, joint_features(fm, Q), np.ascontiguousarray(P))
    RB, cB = kin.rc_batch(r, Q)
    D = kin.drc_batch(r, t, Q)
    e = P.ravel() - RB @ t - cB
    scale = lambda A: 1e-12 * max(1.0, float(np.abs(A).max()))  # noqa: E731
    for got, want in [(DD, D.T @ D), (RD, RB.T @ D), (De, D.T @ e), (Re, RB.T @ e), (ee, e @ e)]:
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=scale(want))
    Gad = _rtw_function(kin).map(M)(r, Q.T, e.reshape(M, 3).T).full()
    Gad = Gad.reshape(fm.n_trans, M, fm.n_rot).sum(axis=1)
    np.testing.assert_allclose(G, Gad, rtol=1e-11, atol=scale(Gad))

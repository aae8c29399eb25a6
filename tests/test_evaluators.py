"""The evaluators (casadical/evaluators): one interface, dense and Gram implementations that agree,
pose weights as an argument of the Gram kernels, and no import of casadical.solvers."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import casadical as cc
from casadical.compile import compiler
from casadical.evaluators import gram_supported, make_evaluator
from casadical.evaluators.gram import GramEvaluator, _fused_inputs, kernels_for
from casadical.evaluators.weighted import pose_weights
from casadical.solvers import Options, prepare
from casadical.solvers.varpro import evaluator

PKG = Path(cc.__file__).parent / "evaluators"
#: the compiled-library tests (a fresh machine has gcc; CasADi's VM alone has no library to compare)
needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler")


def _runtime_imports(tree: ast.AST):
    """Absolute module names a file imports outside ``if TYPE_CHECKING:`` blocks (level-2 imports resolved)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING":
            skip.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = {0: "", 1: "casadical.evaluators", 2: "casadical"}[node.level]
            yield ".".join(p for p in (base, node.module or "") if p)


@pytest.mark.parametrize("path", sorted(PKG.glob("*.py")), ids=lambda p: p.name)
def test_evaluators_never_import_solvers(path):
    mods = list(_runtime_imports(ast.parse(path.read_text())))
    assert not [m for m in mods if m.startswith("casadical.solvers")], mods


@pytest.fixture(scope="module")
def puma():
    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    return prep, prep.eta0[prep.free_model.rot_index] + 1e-3


@pytest.mark.parametrize("gp", [False, True])
def test_dense_and_gram_evaluate_the_same_normal_equations(puma, gp):
    prep, r = puma
    dense, gram = evaluator(prep, False, golub_pereyra=gp), evaluator(prep, True, golub_pereyra=gp)
    assert (dense.kind, gram.kind) == ("dense", "gram") and gram.fused  # 24 poses: one fused call
    (A1, b1, c1, t1, d1), (A2, b2, c2, t2, d2) = dense.evaluate(r), gram.evaluate(r)
    assert d1 is None and d2 is not None
    np.testing.assert_allclose(A2, A1, rtol=1e-7, atol=1e-9 * np.abs(A1).max())
    np.testing.assert_allclose(b2, b1, rtol=1e-7, atol=1e-9 * np.abs(b1).max())
    np.testing.assert_allclose([c2], [c1], rtol=1e-9)
    np.testing.assert_allclose(t2, t1, rtol=1e-9, atol=1e-9)
    # the points' steps: each backend solves its own way (SVD / damped normal equations) to a Gauss–Newton
    # step of the same model decrease (near the PUMA's singular nominal start the steps differ in a flat direction)
    p1, p2 = dense.start(r), gram.start(r)
    g1, g2 = p1.gauss_newton()[0], p2.gauss_newton()[0]
    np.testing.assert_allclose(p1.predicted(g2), p1.predicted(g1), rtol=1e-6)
    assert p1.predicted(g1) < 0.5 * p1.cost
    lam, dvec = 1e-3, p1.col_sq()
    np.testing.assert_allclose(p2.damped(lam, dvec), p1.damped(lam, dvec), rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(p2.predicted(p1.damped(lam, dvec)), p1.predicted(p1.damped(lam, dvec)), rtol=1e-8)
    dense.close()
    gram.close()


def test_pose_weights_are_an_argument_of_the_shared_kernels(puma):
    """Weighted evaluation = unweighted with the rows scaled by √w; the same (cached) kernel object serves both."""
    prep, r = puma
    w = np.random.default_rng(0).uniform(0.5, 2.0, prep.M)
    k = kernels_for(prep.kin)
    Q, P = np.ascontiguousarray(prep.Q), np.ascontiguousarray(prep.P)
    RR1 = k.pass_a(r, Q, P, w=np.ones(prep.M))[0]
    RR0, _, yy0 = k.pass_a(r, Q, P)
    np.testing.assert_array_equal(RR1, RR0)
    RR2, _, yy2 = k.pass_a(r, Q, P, w=2.0 * np.ones(prep.M))
    np.testing.assert_allclose(RR2, 2 * RR0, rtol=1e-14, atol=1e-14 * np.abs(RR0).max())  # √2 on the factors
    np.testing.assert_allclose(yy2, 2 * yy0, rtol=1e-14)
    ev = GramEvaluator(prep, weights=w)
    assert ev.k is k and not ev.fused  # the weighted passes reuse the compiled kernels
    # against the dense evaluator on the same weights given as one σ per pose
    sig = 1.0 / np.sqrt(w)
    data = cc.puma560().data
    data.sigma_pos = np.repeat(sig[:, None], 3, axis=1)
    pw = prepare(prep.model, data, Options())
    np.testing.assert_allclose(pose_weights(pw), w, rtol=1e-14)
    assert gram_supported(pw)
    A1, b1, c1, t1, _ = evaluator(pw, False).evaluate(r)
    A2, b2, c2, t2, _ = ev.evaluate(r)
    np.testing.assert_allclose(b2, b1, rtol=1e-7, atol=1e-9 * np.abs(b1).max())
    np.testing.assert_allclose(A2, A1, rtol=1e-7, atol=1e-9 * np.abs(A1).max())
    np.testing.assert_allclose([c2], [c1], rtol=1e-9)
    np.testing.assert_allclose(t2, t1, rtol=1e-9, atol=1e-9)
    ev.close()


def test_make_evaluator_choices(puma):
    prep, _ = puma
    assert make_evaluator(prep).kind == "gram"
    with pytest.raises(ValueError, match="backend"):
        make_evaluator(prep, "sparse")
    with pytest.raises(ValueError, match="stacked rows"):
        make_evaluator(prep, "dense")


def test_old_import_paths_are_aliases():
    import casadical.evaluators.gram as g
    import casadical.evaluators.weighted as wt
    from casadical.solvers import common, streaming, streaming_weighted

    assert streaming.gram_at is g.gram_at and streaming.GramKernels is g.GramKernels
    assert streaming.kernels_for is g.kernels_for and streaming.joint_features is g.joint_features
    assert streaming_weighted.pose_weights is wt.pose_weights
    assert streaming_weighted.weighted_gram is wt.weighted_gram
    from casadical.evaluators import linalg

    assert common.min_norm_lstsq is linalg.min_norm_lstsq and common.project_out is linalg.project_out


@needs_cc
def test_gram_blocks_hand_written_c_matches_numpy_and_the_vm(tmp_path, monkeypatch):
    """The C loop compiled in place of CasADi's body (generated C against Python): every block of S Sᵀ,
    symmetric and not, equals numpy's and the virtual machine's to rounding; the body is the one compiled."""
    from casadical import compile as cmp
    from casadical.evaluators.gram_blocks import gram_blocks

    monkeypatch.setenv("CASADICAL_CACHE", str(tmp_path))
    n, F = 9, 5
    blocks = ((0, 4, 0, 4), (4, 9, 0, 4), (2, 7, 5, 9))
    f = gram_blocks(n, F, blocks)
    src = cmp._generate([f], "probe")
    assert src.count("ga[b] += (s0*x0[") == len(blocks) and "casadi_mtimes(" not in src
    assert f"{f.name()}_pose:(" not in src  # the per-pose scalar code the loop replaces is not compiled
    g = cmp.compiled_library([f], "gram_blocks_probe", flags=("-O3",))[f.name()]
    assert hasattr(g, "_casadical_so")
    S = np.random.default_rng(3).normal(size=(n, 3 * F))
    S[2, 3] = -0.0  # the first pose's products are assigned, not added to 0 (a −0 stays −0)
    S[2, 0] = S[2, 1] = S[2, 2] = 0.0
    for (a0, a1, b0, b1), v, c in zip(blocks, f(S), g(S)):
        ref = S[b0:b1] @ S[a0:a1].T
        np.testing.assert_allclose(np.array(c), ref, rtol=1e-13, atol=1e-13)
        # the same operations as the SX Function the VM evaluates: bit for bit
        assert np.array(c).tobytes() == np.array(v).tobytes()
    with pytest.raises(ValueError, match="another body"):
        cmp.register_c_body(f.name(), "  return 1;\n")
    with pytest.raises(ValueError, match="outside"):
        gram_blocks(n, F, ((0, 10, 0, 4),))


def _gmf_prep():
    g = cc.gmf_theoretical(M=21, seed=2, noise_mm=0.2)  # prismatic joints; 21 poses: padded to 24
    prep = prepare(g.model, g.data, Options())
    return prep, prep.eta0[prep.free_model.rot_index] + 1e-3


@needs_cc
@pytest.mark.parametrize("robot", ["puma", "gmf"])
@pytest.mark.parametrize("gp", [False, True])
def test_fused_kernel_native_and_vm_agree(puma, gp, robot):
    """The fused iteration's library (C Gram loops, Cholesky solves) against the same Function on CasADi's
    virtual machine, which serves a cold cache while the library compiles: the same bits (else a result
    would depend on the state of the kernel cache). Also for the GMF's prismatic joints and padding poses."""
    prep, r = puma if robot == "puma" else _gmf_prep()
    from casadical.compile import join_background

    k = kernels_for(prep.kin, 4096, gp)
    k.fused(prep.M)
    join_background()  # a cold cache compiles in the background
    nat = k.fused(prep.M)
    key = f"F{-(-prep.M // 8) * 8}"
    assert k._calls.is_native(key)
    vm = k._calls._functions([key])[0]
    X, P, W = (a.T for a in _fused_inputs(prep, k))  # (F, k) C-ordered: the kernel's k × F inputs
    for a, b in zip(nat(r, X, P, W), vm(r, X, P, W)):
        assert a.tobytes() == np.array(b).tobytes()


@pytest.mark.parametrize("gp", [False, True])
def test_fused_scalars_agree_with_numpy(puma, gp):
    """The fused kernel's scalars (evaluators.gram._aux): the optimality from (−Jᵀρ)ᵀΔr as numpy's, and
    the Cholesky proof of the relative singular values as LAPACK's (problem._relative_sv_below) — also for
    a JᵀJ that is singular (three poses, 9 rows for 12 rotations: not proved there)."""
    import dataclasses

    from casadical.conditioning import positive_definite
    from casadical.evaluators.linalg import optimality_gram
    from casadical.identifiability import NEAR_RTOL

    prep, r = puma
    few = dataclasses.replace(prep, Q=prep.Q[:3].copy(), P=prep.P[:3].copy(), caches={})  # 9 rows, 12 rotations
    proofs = []
    for pr in (prep, few):
        ev = GramEvaluator(pr, golub_pereyra=gp)
        assert ev.fused
        p = ev.point(r)
        dr, opt, _ = p.gauss_newton()
        assert opt == pytest.approx(optimality_gram(p.JtJ, p.Jtr, dr, 2 * p.cost), rel=1e-9, abs=1e-12)
        n, d = p.JtJ.shape[0], p.JtJ.diagonal()
        lapack = positive_definite(p.JtJ - n * NEAR_RTOL**2 * np.diag(d))
        assert p.proven_near() == lapack
        proofs.append(lapack)
        ev.close()
    assert proofs == [True, False]


@needs_cc
def test_small_linear_algebra_c_loops_are_their_scalar_functions(tmp_path, monkeypatch):
    """evaluators/sx_linalg: each C loop compiled in place of CasADi's code gives the bits of the SX Function
    the VM evaluates, and the numbers of numpy/LAPACK to rounding (Cholesky, U⁻ᵀB, G⁻¹B, the projection)."""
    import casadi as ca

    from casadical import compile as cmp
    from casadical.evaluators import sx_linalg as sl

    monkeypatch.setenv("CASADICAL_CACHE", str(tmp_path))
    rng = np.random.default_rng(5)
    NT, NR = 6, 4
    A = rng.normal(size=(30, NT))
    G = A.T @ A
    U = np.linalg.cholesky(G).T
    B = rng.normal(size=(NT, 3))
    K = rng.normal(size=(40, NR + 1 + NT))
    K1, K2 = K[:, : NR + 1].T @ K[:, : NR + 1], K[:, : NR + 1].T @ K[:, NR + 1 :]
    K3, mask = rng.normal(size=(NR, NT)), (rng.random((NT, NR)) > 0.4).astype(float)
    Z = np.linalg.solve(U.T, K2.T)
    Y = np.linalg.solve(U.T, K3.T * mask)
    cases = [
        (sl.cholesky(NT), (G,), [U]),
        (sl.forward_function(NT, 3), (U, B), [np.linalg.solve(U.T, B)]),
        (sl.chol_solve(NT, 3), (U, B), [np.linalg.solve(G, B)]),
        (
            sl.projection(NT, NR, False),
            (U, K1, K2),
            [K1[:NR, :NR] - Z[:, :NR].T @ Z[:, :NR], K1[:NR, NR] - Z[:, :NR].T @ Z[:, NR]],
        ),
        (
            sl.projection(NT, NR, True),
            (U, K1, K2, K3, mask),
            [K1[:NR, :NR] - Z[:, :NR].T @ Z[:, :NR] + Y.T @ Y, K1[:NR, NR] - Z[:, :NR].T @ Z[:, NR]],
        ),
    ]
    funcs = [f for f, _, _ in cases]
    src = cmp._generate(funcs, "probe")
    assert all(f"/* {f.name()}:(" in src for f in funcs) and src.count("casadi_int i, j, k, c, a, b;") == len(funcs)
    lib = cmp.compiled_library(funcs, "sx_linalg_probe", flags=("-O3",))
    for f, args, refs in cases:
        nat, vm = lib[f.name()].call([ca.DM(a) for a in args]), f.call([ca.DM(a) for a in args])
        for a, b, ref in zip(nat, vm, refs):
            assert np.array(a).tobytes() == np.array(b).tobytes(), f.name()
            np.testing.assert_allclose(np.array(a).reshape(np.shape(ref)), ref, rtol=1e-10, atol=1e-10)

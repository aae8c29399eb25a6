"""The small-solve fast paths agree with what they replace: fit statistics' J, range basis and singular
values; the finiteness test; the near-singularity shortcut of the statistical stop."""

from __future__ import annotations

import numpy as np
import pytest

import casadical as cc
from casadical.compile import join_background
from casadical.evaluators.gram import positions_jacobian
from casadical.evaluators.linalg import all_finite
from casadical.fit_quality import GRAM_RTOL, _positions, _range_basis
from casadical.identifiability import NEAR_RTOL
from casadical.problem import _relative_sv_below, min_relative_sv
from casadical.solvers import Options, prepare, solve_prepared


@pytest.fixture(scope="module")
def puma():
    pu = cc.puma560()
    prep = prepare(pu.model, pu.data, Options())
    res = solve_prepared(prep, "two-step", backend="gram")
    join_background()
    return prep, res


def test_position_jacobian_buffer_and_kernel_match_jacobian_batch(puma):
    prep, res = puma
    eta = res.eta[prep.free]
    p0, J0 = prep.kin.jacobian_call(eta, prep.Q)  # Function.__call__ of the sparse map: the reference
    pb, Jb = prep.kin.jacobian_batch(eta, prep.Q)  # the buffer call of the densified one
    np.testing.assert_array_equal(Jb, J0)
    np.testing.assert_array_equal(pb, p0)
    got = positions_jacobian(prep, eta)  # the compiled kernel beside the fused iteration's
    assert got is not None
    p, J = got
    np.testing.assert_allclose(J, J0, rtol=0, atol=1e-12 * np.abs(J0).max())
    kin_full = cc.Kinematics(prep.model)
    np.testing.assert_allclose(p, _positions(kin_full, res.eta, np.ascontiguousarray(prep.Q)), rtol=0, atol=1e-9)


def test_range_basis_matches_the_svd():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(72, 27))
    U, s = _range_basis(A)
    U0, s0, _ = np.linalg.svd(A, full_matrices=False)
    assert s is None and s0[-1] > GRAM_RTOL * s0[0]  # proved well conditioned
    np.testing.assert_allclose(U @ U.T, U0 @ U0.T, atol=1e-13)  # the same hat matrix
    assert GRAM_RTOL > NEAR_RTOL  # so no nearly unidentifiable direction either
    # rank-deficient or nearly so (relative σ below GRAM_RTOL): the SVD itself
    B = A.copy()
    B[:, -1] = B[:, 0] + 0.1 * GRAM_RTOL * B[:, 1]
    U, s = _range_basis(B)
    U0, s0, _ = np.linalg.svd(B, full_matrices=False)
    assert s is not None
    np.testing.assert_array_equal(s, s0)
    np.testing.assert_array_equal(U, U0)


def test_all_finite_is_isfinite_all():
    for a in (
        np.ones(3),
        np.array([1.0, np.nan]),
        np.array([np.inf, -np.inf]),
        np.array([1e308, 1e308]),  # a finite array whose sum overflows
        np.ones((2, 2)),
        np.zeros(0),
        np.array([1, 2], np.float32),
    ):
        assert all_finite(a) == bool(np.isfinite(a).all())


def test_relative_sv_below_decides_as_min_relative_sv():
    rng = np.random.default_rng(1)
    for k in range(300):
        J = rng.normal(size=(40, 12)) * rng.uniform(1e-3, 1e3, 12)
        if k % 3 == 0:  # nearly dependent columns
            J[:, -1] = 2 * J[:, 0] + J[:, 1] * rng.uniform(0, 1e-4) * (k % 2)
        A = J.T @ J
        a, b = _relative_sv_below(A, 1e-5), min_relative_sv(A)
        assert (a < 1e-5) == (b < 1e-5)
        assert a == 1.0 or a == b


def _old_robust_scale(r, floor):
    """robust_scale as it was (np.median, np.sum, np.sqrt): the fast one must give the same bits."""
    from casadical.analysis import OUTLIER_THRESHOLD, TRUNCATED_MEAN

    def mad(e):
        e = np.asarray(e, float).ravel()
        return float(1.4826 * np.median(np.abs(e - np.median(e))))

    s = max(mad(r), floor)
    sq = np.sum(r * r, axis=1)
    for _ in range(2):
        keep = sq <= (OUTLIER_THRESHOLD * s) ** 2
        if not keep.any():
            break
        s = max(float(np.sqrt(np.sum(sq[keep]) / (3 * keep.sum() * TRUNCATED_MEAN))), floor)
    return s


def test_median_and_mad_sigma_are_numpys_bit_for_bit():
    from casadical.analysis import _median, mad_sigma, robust_scale

    rng = np.random.default_rng(2)
    with np.errstate(invalid="ignore"):  # inf − inf
        _check_medians(rng, _median, mad_sigma)
    for k in range(200):
        r = rng.normal(size=(24, 3)) * rng.uniform(0.01, 10)
        r[rng.integers(24, size=k % 4)] *= 30  # outliers
        assert robust_scale(r, 1e-6) == _old_robust_scale(r, 1e-6)


def _check_medians(rng, _median, mad_sigma):
    for n in [*range(1, 30), 72, 73, 1000]:
        for k in range(20):
            x = rng.normal(size=n) * 10 ** rng.uniform(-6, 6)
            if k % 5 == 0:
                x = np.round(x)  # ties
            if k % 7 == 0:
                x[rng.integers(n)] = np.nan
            if k % 11 == 0:
                x[rng.integers(n)] = np.inf
            for got in (_median(x.copy()), _median(x.copy(), overwrite=True)):
                ref = float(np.median(x))
                assert (np.isnan(ref) and np.isnan(got)) or got == ref
            ref = float(1.4826 * np.median(np.abs(x - np.median(x))))
            got = mad_sigma(x)
            assert (np.isnan(ref) and np.isnan(got)) or got == ref


def _hard_bases(rng, M: int, N: int) -> np.ndarray:
    """A 3M × N U whose pose blocks H_ii = U_iU_iᵀ have random, nearly repeated, equal, ≈ 1 and = 1 eigenvalues."""
    blocks = []
    for k in range(M):
        P = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        lam = rng.uniform(0, 1, 3)
        if k % 4 == 0:
            lam[1] = lam[0] + 10 ** rng.uniform(-15, -6)
        if k % 4 == 1:
            lam[2] = 1 - 10 ** rng.uniform(-12, -6)
        if k % 4 == 2:
            lam[:] = lam[0]
        if k % 8 == 3:
            lam[0] = 1.0
        W = np.linalg.qr(rng.normal(size=(N, 3)))[0]
        blocks.append((W @ np.diag(np.sqrt(np.clip(lam, 0, 1))) @ P.T).T)
    return np.vstack(blocks)


def test_studentize_kernel_matches_eigh():
    """The generated Jacobi studentization (on CasADi's virtual machine here) against pose_leverage + studentize:
    per pose with w = U_iᵀ (H_ii = U_iU_iᵀ, also for the hard blocks, which are no orthonormal
    basis together), and the whole kernel (its own G = UᵀU and proof) on an orthonormal U."""
    from casadical.analysis import pose_leverage, studentize
    from casadical.evaluators.hat import pose_function, studentize_function

    rng = np.random.default_rng(3)
    M, N = 48, 27
    whole = studentize_function(N, M)
    per_pose = pose_function(N).map("studentize_probe", "serial", M, [], [])
    Uo = np.linalg.qr(rng.normal(size=(3 * M, N)))[0]
    r_whole, proof = (np.array(v) for v in whole(Uo.T, np.zeros((3, M))))
    assert np.isfinite(proof[0, 0]) and proof[1, 0] > 0 and not r_whole.any()  # G = I: proved; e = 0: r = 0
    for U, f in ((Uo, lambda U, e: whole(U, e)[0]), (Uo, lambda U, e: per_pose(U, e))) + (
        (_hard_bases(rng, M, N), lambda U, e: per_pose(U, e)),
    ):
        e = rng.normal(size=(M, 3))
        r0 = studentize(e, pose_leverage(U, M, (U, np.ones(N))))
        r = np.array(f(U.T, e.T)).T
        # r_i's conditioning is that of (I - H_ii)^(-1/2): 1/√λ for the smallest eigenvalue λ of I - H_ii
        lam = np.linalg.eigvalsh(np.eye(3)[None] - np.einsum("mik,mjk->mij", *(2 * [U.reshape(M, 3, N)])))
        cond = 1 / np.maximum(lam[:, 0], 1e-8)
        err = np.abs(r - r0).max(axis=1) / np.maximum(np.abs(r0).max(axis=1), 1.0)
        assert np.all(err <= 1e-13 * np.maximum(cond, 1.0)), err.max()


def test_compiled_studentized_residuals_in_fit_statistics(puma):
    """The compiled call the PUMA's fit statistics use: the r of pose_leverage + studentize, the same flags."""
    from casadical.analysis import flag_outliers, pose_leverage, studentize
    from casadical.evaluators.gram import studentized_residuals
    from casadical.fit_quality import _FreeJacobian

    prep, res = puma
    jac = _FreeJacobian(prep, res)
    pos = jac.positions()
    assert pos is not None
    ep = prep.P - pos
    _, U, s = jac.scaled_svd()
    assert s is None  # proved well conditioned: the fast path
    r = studentized_residuals(prep, U, ep)
    assert r is not None  # compiled beside the fused iteration
    H = pose_leverage(jac(None), prep.M, (U, np.ones(U.shape[1])))
    r0 = studentize(ep, H)
    np.testing.assert_allclose(r, r0, rtol=0, atol=1e-13 * np.abs(r0).max())
    # what the fit statistics pass: the column-normalised J itself (its G factorised in the kernel, cond(A)² ε)
    ra = jac.studentized(ep)
    assert ra is not None and jac.proved
    np.testing.assert_allclose(ra, r0, rtol=0, atol=1e-10 * np.abs(r0).max())
    assert jac.singular_values()[1] is None
    B = jac.scaled()[1].copy()  # a relative singular value below GRAM_RTOL: not proved, no r (numpy's SVD then)
    B[:, -1] = B[:, 0] + 0.1 * GRAM_RTOL * B[:, 1]
    assert studentized_residuals(prep, B, ep) is None
    for scale in (1.0, 5.0, 40.0):  # a gross error in one pose
        e = ep.copy()
        e[3] *= scale
        f0, i0 = flag_outliers(e, leverage=H)
        f1, i1 = flag_outliers(e, studentized=studentized_residuals(prep, U, e))
        assert np.array_equal(f0, f1)
        np.testing.assert_allclose(i1["ratio"], i0["ratio"], rtol=1e-12)
    # padding: a pose count that is not a multiple of the kernel's unit
    sub = 20
    Us = np.linalg.qr(jac(None)[: 3 * sub])[0]
    prep_sub = type("P", (), {"M": sub, "kin": prep.kin})()
    rs = studentized_residuals(prep_sub, Us, ep[:sub])
    assert rs is not None
    r0 = studentize(ep[:sub], pose_leverage(Us, sub, (Us, np.ones(Us.shape[1]))))
    np.testing.assert_allclose(rs, r0, rtol=0, atol=1e-13 * np.abs(r0).max())


def test_range_basis_gufuncs_are_numpys_qr_and_cholesky():
    """numpy's private gufuncs (when present) give np.linalg.qr's Q and decide as np.linalg.cholesky."""
    from casadical import fit_quality

    if fit_quality._QR is None:
        pytest.skip("numpy without its private linalg gufuncs")
    rng = np.random.default_rng(4)
    for k in range(20):
        A = rng.normal(size=(72, 27)) * rng.uniform(1e-3, 1e3, 27)
        A /= np.linalg.norm(A, axis=0)
        if k % 4 == 0:  # nearly dependent columns: not proved, the SVD
            A[:, -1] = A[:, 0] + 10 ** rng.uniform(-8, -3) * A[:, 1]
        U, s = _range_basis(A)
        G = A.T @ A
        G.flat[::28] -= GRAM_RTOL**2 * np.trace(G)
        try:
            proved = bool(np.isfinite(np.trace(np.linalg.cholesky(G))))
        except np.linalg.LinAlgError:
            proved = False
        assert (s is None) == proved
        if proved:
            np.testing.assert_array_equal(U, np.linalg.qr(A)[0])
    J = rng.normal(size=(72, 27))
    assert np.array_equal(np.sqrt((J * J).sum(axis=0)), np.linalg.norm(J, axis=0))

"""The small-solve fast paths agree with what they replace: fit statistics' J, range basis and singular
values; the finiteness test; the near-singularity shortcut of the statistical stop."""

from __future__ import annotations

import numpy as np
import pytest

import casadical as cc
from casadical.compile import join_background
from casadical.evaluators.gram import positions_jacobian
from casadical.evaluators.linalg import all_finite
from casadical.fit_quality import GRAM_RTOL, _position_jacobian, _positions, _range_basis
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
    J0 = prep.kin.jacobian_batch(eta, prep.Q)[1]
    np.testing.assert_array_equal(_position_jacobian(prep.kin, eta, prep.Q), J0)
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

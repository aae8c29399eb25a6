"""Gram backend for weighted position rows (solvers/streaming_weighted.py) against the dense backend,
on a PUMA-geometry robot with known parameters."""

from __future__ import annotations

import numpy as np
import pytest

import casadical as cc
from casadical.solvers import Options, prepare, solve_prepared
from casadical.solvers.rows import gram_fallback_note
from casadical.solvers.streaming import two_step_gram, varpro_gram
from casadical.solvers.streaming_weighted import pose_weights
from casadical.solvers.two_step import solve_two_step
from casadical.solvers.varpro import solve_varpro


def _problem(M: int, noise: bool, seed: int = 4):
    """Known truth (nominal + fixed perturbation), per-pose σ in [0.02, 0.2] mm, noise of that σ per pose."""
    m = cc.puma560().model
    rng = np.random.default_rng(seed)
    pert = rng.normal(0, 1, m.n_params) * np.where(np.isin(np.arange(m.n_params), m.rot_index), 0.004, 0.8)
    eta = m.eta_nominal + pert
    meas = cc.simulate_measurements(m.with_parameters(eta), M, seed=seed, joint_range_deg=(-150, 150))
    sig = rng.uniform(0.02, 0.2, M)
    if noise:
        meas.p = meas.p + rng.normal(0, 1, (M, 3)) * sig[:, None]
    meas.R = None
    meas.sigma_pos = np.repeat(sig[:, None], 3, axis=1)
    return m, meas, eta


@pytest.fixture(scope="module")
def noisy():
    m, meas, eta = _problem(3000, noise=True)
    return m, meas, eta, prepare(m, meas, Options())


def test_pose_weights_map_isotropic_sigma_only(noisy):
    m, meas, _, prep = noisy
    w = pose_weights(prep)
    np.testing.assert_allclose(w, 1.0 / meas.sigma_pos[:, 0] ** 2, rtol=1e-15)
    assert pose_weights(prepare(m, cc.Measurements(meas.q, meas.p), Options())) is None  # unweighted: plain kernels
    aniso = meas.subset(np.arange(meas.M))
    aniso.sigma_pos = aniso.sigma_pos * np.array([1.0, 1.0, 1.5])
    p2 = prepare(m, aniso, Options())
    assert pose_weights(p2) is None and "dense" in gram_fallback_note(p2)


@pytest.mark.parametrize("method", ["two-step", "varpro"])
def test_weighted_gram_equals_dense(noisy, method):
    """Same weighted optimum as the dense backend (~1e-10), statistically consistent with the truth."""
    m, meas, eta_true, prep = noisy
    tight = Options(gtol=1e-12)  # both run to the floor: differences are rounding, not stopping
    dense = solve_prepared(prep, method, tight, backend="dense")
    gram = (
        two_step_gram(prep, tight, warm_start=None)
        if method == "two-step"
        else varpro_gram(prep, tight, warm_start=None)
    )
    assert dense.success and gram.success, (dense.message, gram.message)
    assert gram.options["backend"] == "gram"
    L = prep.extra["length_scale"]
    scale = np.where(np.isin(np.arange(m.n_params), m.rot_index), 1.0, L)  # rad, mm → one scale
    assert np.max(np.abs(gram.eta - dense.eta) / scale) < 1e-10
    assert abs(gram.cost / dense.cost - 1) < 1e-10
    # the weighted cost is ½χ² with 3M − N degrees of freedom: about 1.5 per pose
    dof = 3 * meas.M - int(prep.free.sum())
    assert abs(2 * gram.cost / dof - 1) < 5 * np.sqrt(2 / dof)
    # estimates within a few standard errors of the truth (dense weighted uncertainty)
    u = dense.uncertainty
    free = np.isfinite(u.std_error) & (u.std_error > 0)
    z = np.abs(gram.eta - eta_true)[free] / u.std_error[free]
    assert np.max(z) < 5.0


def test_weighted_gram_exact_data_recovers_truth():
    m, meas, eta_true = _problem(400, noise=False, seed=7)
    prep = prepare(m, meas, Options())
    res = two_step_gram(prep, Options(), warm_start=None)
    assert res.success
    free = prep.free
    err = np.abs(res.eta - eta_true)[free]
    L = prep.extra["length_scale"]
    assert np.max(err / np.where(np.isin(np.flatnonzero(free), m.rot_index), 1.0, L)) < 1e-8


def test_robust_weights_and_dispatch(noisy):
    """IRLS factors multiply the σ weights; backend='gram' now solves weighted rows with the gram kernels."""
    import dataclasses

    m, meas, _, prep = noisy
    rng = np.random.default_rng(1)
    rob = dataclasses.replace(prep, rows=dataclasses.replace(prep.rows, robust=rng.uniform(0.3, 1.0, prep.M)))
    np.testing.assert_allclose(pose_weights(rob), rob.rows.robust**2 / meas.sigma_pos[:, 0] ** 2, rtol=1e-15)
    tight = Options(gtol=1e-12)
    dense = solve_two_step(rob, tight, backend="dense")
    gram = solve_two_step(rob, tight, backend="gram", warm_start=None)
    assert gram.options["backend"] == "gram" and not any("dense backend" in w for w in gram.warnings)
    assert np.max(np.abs(gram.eta - dense.eta)) < 1e-9
    vp = solve_varpro(rob, tight, backend="gram", warm_start=None)
    assert vp.options["backend"] == "gram" and np.max(np.abs(vp.eta - dense.eta)) < 1e-9


@pytest.mark.parametrize("robust", [False, True])
def test_weighted_gram_uncertainty_and_conditioning_equal_dense(noisy, monkeypatch, robust):
    """Above DENSE_POSES, standard errors, correlations and condition numbers of a pose-weighted fit
    come from the weighted normal matrices: the same as from the weighted rows (dense SVD)."""
    import casadical.solvers.common as common
    import casadical.uncertainty as unc
    from casadical.solvers.common import conditioning_at, result_uncertainty

    m, meas, _, prep = noisy
    res = solve_prepared(prep, "two-step", loss="huber" if robust else "linear")
    assert res.success and (res.extra.get("robust", {}).get("weights") is not None) == robust
    ef = res.eta[prep.free]
    u_dense, c_dense = result_uncertainty(prep, res), conditioning_at(prep, ef)
    monkeypatch.setattr(common, "DENSE_POSES", 100)
    monkeypatch.setattr(unc, "DENSE_POSES", 100)
    prep.extra.pop("gram_at_weighted", None)
    u_gram, c_gram = result_uncertainty(prep, res), conditioning_at(prep, ef)
    assert "gram_at_weighted" in prep.extra  # the Gram path ran
    free = prep.free
    np.testing.assert_allclose(u_gram.std_error[free], u_dense.std_error[free], rtol=1e-8)
    np.testing.assert_allclose(
        u_gram.correlation[np.ix_(free, free)], u_dense.correlation[np.ix_(free, free)], atol=1e-8
    )
    assert abs(u_gram.sigma2 / u_dense.sigma2 - 1) < 1e-10 and u_gram.rank == u_dense.rank
    assert set(c_gram) == set(c_dense)
    for k in c_dense:
        assert abs(c_gram[k] / c_dense[k] - 1) < 1e-6, k

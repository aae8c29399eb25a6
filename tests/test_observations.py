"""Observations as objects (issue 26): the problem layer's stacked rows, one sign convention."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import casadical as cc
from casadical.observations import (
    OBSERVATIONS,
    Observation,
    PoseObservation,
    PositionObservation,
    stacked_drc,
    stacked_separable,
)
from casadical.problem import DENSE_POSES, Options, Prepared, prepare
from casadical.solvers import common, rows
from casadical.synthetic import simulate_measurements

MODEL = cc.problems.problems_dir() / "puma560" / "model_orientation.txt"


@pytest.fixture(scope="module")
def problems():
    model = cc.load_model(MODEL)
    rng = np.random.default_rng(3)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += rng.normal(0, np.radians(0.1), model.n_rot)
    eta[model.trans_index] += rng.normal(0, 0.5, model.n_trans)
    meas = simulate_measurements(model, 12, seed=4, noise_mm=0.05, noise_rot_deg=0.01, eta=eta)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = prepare(model, meas, Options(), orientation="none")
        joint = prepare(model, meas, Options(), orientation="joint", sigma_pos=0.05, sigma_rot=0.01)
    return plain, joint


def _fd(f, x, h=1e-6):
    return np.column_stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(x.size)])


def test_registry_and_old_names():
    assert OBSERVATIONS["position"] is PositionObservation and OBSERVATIONS["pose"] is PoseObservation
    assert all(issubclass(c, Observation) and c.kind == k for k, c in OBSERVATIONS.items())
    # the problem layer moved out of solvers/common: the old names are the same objects
    assert common.Prepared is Prepared and common.prepare is prepare and common.DENSE_POSES == DENSE_POSES
    from casadical import uncertainty

    assert uncertainty.DENSE_POSES == DENSE_POSES


def test_plain_positions_are_one_observation(problems):
    plain, _ = problems
    (obs,) = plain.observations
    assert obs.kind == "position" and plain.n_rows == 3 * plain.M == obs.n_rows
    assert list(plain.row_labels[:6]) == ["x", "y", "z", "x", "y", "z"]
    np.testing.assert_array_equal(plain.row_pose, np.repeat(np.arange(plain.M), 3))
    assert plain.row_weights is None


def test_jacobian_is_of_the_residual_measured_minus_predicted(problems):
    plain, _ = problems
    eta = plain.eta0 + 1e-3
    e, J = plain.jacobian(eta)
    p, Jp = plain.kin.jacobian_batch(eta, plain.Q)
    np.testing.assert_array_equal(e, plain.y - p)
    np.testing.assert_array_equal(J, -Jp)
    np.testing.assert_array_equal(plain.residual(eta), e)
    assert plain.cost(eta) == 0.5 * float(e @ e)


def test_joint_rows_stack_position_then_orientation(problems):
    _, joint = problems
    (obs,) = joint.observations
    M = joint.M
    assert obs.kind == "pose" and joint.n_rows == 6 * M
    assert list(joint.row_labels[3 * M : 3 * M + 3]) == ["rx", "ry", "rz"]
    np.testing.assert_array_equal(joint.row_pose, np.tile(np.repeat(np.arange(M), 3), 2))
    np.testing.assert_allclose(joint.row_weights, np.r_[np.full(3 * M, 1 / 0.05), np.full(3 * M, 1 / np.radians(0.01))])
    eta = joint.eta0 + 1e-3
    e, J = joint.jacobian(eta)
    e_old, J_old = rows.residual_jacobian(joint, eta)
    np.testing.assert_array_equal(e, e_old)
    np.testing.assert_array_equal(J, J_old)
    np.testing.assert_allclose(J, _fd(joint.residual, eta), rtol=1e-5, atol=1e-3 * np.abs(J).max())


def test_separable_pieces_reproduce_the_residual(problems):
    _, joint = problems
    fm = joint.free_model
    r, _ = fm.split(joint.eta0 + 1e-3)
    sp = stacked_separable(joint.observations, joint.kin, r, joint.Q)
    assert sp["rho"].size == joint.n_rows
    # ρ is the residual at (r, t(r)), and D = ∂(prediction)/∂r = −∂e/∂r at fixed t
    np.testing.assert_allclose(sp["rho"], joint.residual(fm.join(r, sp["t"])), atol=1e-9)
    D = stacked_drc(joint.observations, joint.kin, r, sp, joint.Q)
    De = _fd(lambda x: joint.residual(fm.join(x, sp["t"])), r)
    np.testing.assert_allclose(D, -De, rtol=1e-5, atol=1e-4 * np.abs(D).max())


def test_decisions_are_fields_and_extra_is_an_alias(problems):
    plain, joint = problems
    assert plain.extra["orientation"] == plain.orientation == "none"
    assert joint.extra["joint_orientation_params"] == joint.joint_orientation_params
    assert "joint_orientation_params" not in plain.extra and plain.extra.get("underdetermined") is None
    plain.extra["some_cache"] = 1
    assert plain.caches["some_cache"] == 1 and "some_cache" in plain.extra
    del plain.extra["some_cache"]
    assert "some_cache" not in plain.caches

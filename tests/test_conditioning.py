"""Optimal (SDP) column scaling, simple scaling rules and the two-step matrices."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares, minimize

from casadical.conditioning import (
    best_characteristic_length,
    characteristic_length_scaling,
    characteristic_lengths,
    column_norm_scaling,
    condition_numbers,
    conditioning_report,
    optimal_scaling,
    pseudo_jacobian,
    scaling_summary,
    thesis_scaling,
)
from casadical.kinematics import Kinematics
from casadical.problems import gmf_theoretical, puma560


def _solve(model, meas):
    """Own least-squares fit (independent of casadical.solvers): eta at the solution."""
    kin = Kinematics(model)
    Q = meas.q_internal(model)
    pm = meas.p.ravel()
    res = least_squares(
        lambda e: kin.jacobian_batch(e, Q)[0] - pm,
        model.eta_nominal,
        jac=lambda e: kin.jacobian_batch(e, Q)[1],
        x_scale="jac",
        method="lm",
        xtol=1e-14,
        ftol=1e-14,
        gtol=1e-14,
    )
    return kin, Q, res.x


@pytest.fixture(scope="module")
def solved():
    out = {}
    for name, pb in (("gmf", gmf_theoretical()), ("puma", puma560())):
        kin, Q, eta = _solve(pb.model, pb.data)
        out[name] = (pb, kin, Q, eta)
    return out


def _brute_force_cond(J: np.ndarray, starts: int = 12, seed: int = 0) -> float:
    """min over D of cond(J D) by Nelder–Mead on log D (D_0 = 1) from several starts."""
    rng = np.random.default_rng(seed)
    n = J.shape[1]
    d0 = np.log(column_norm_scaling(J))

    def f(x):
        logd = d0 + np.concatenate([[0.0], x])
        return np.log(condition_numbers(J * np.exp(logd))["sigma"])

    best = np.inf
    for k in range(starts):
        x0 = np.zeros(n - 1) if k == 0 else rng.normal(0, 1.5, n - 1)
        r = minimize(f, x0, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 20000})
        best = min(best, float(np.exp(r.fun)))
    return best


@pytest.mark.parametrize("shape,seed", [((3, 2), 0), ((3, 2), 1), ((4, 3), 2), ((4, 3), 3), ((5, 3), 4)])
def test_sdp_matches_brute_force(shape, seed):
    rng = np.random.default_rng(seed)
    J = rng.normal(size=shape) * np.logspace(-2, 2, shape[1])  # badly scaled columns
    D, info = optimal_scaling(J)
    assert not info["singular"] and info["solver"] in ("CLARABEL", "SCS")
    c_sdp = info["cond_opt"]
    assert c_sdp == pytest.approx(condition_numbers(J * D)["sigma"], rel=1e-12)
    c_bf = _brute_force_cond(J)
    assert c_bf >= c_sdp * (1 - 1e-6)  # the SDP optimum is global
    assert c_sdp == pytest.approx(c_bf, rel=1e-3)


def test_sdp_not_worse_on_random_matrices():
    rng = np.random.default_rng(11)
    for _ in range(8):
        m, n = rng.integers(6, 20), rng.integers(2, 6)
        J = rng.normal(size=(m, n)) * np.exp(rng.normal(0, 3, n))
        D, info = optimal_scaling(J)
        c_opt = info["cond_opt"]
        assert c_opt <= condition_numbers(J)["sigma"] * (1 + 1e-9)
        assert c_opt <= condition_numbers(J * column_norm_scaling(J))["sigma"] * (1 + 1e-9)
        # van der Sluis: column normalisation is within √n of the optimum
        assert info["cond_colnorm"] <= np.sqrt(n) * c_opt * (1 + 1e-6)
        assert np.exp(np.mean(np.log(D))) == pytest.approx(1.0)


@pytest.mark.parametrize("robot", ["gmf", "puma"])
def test_sdp_not_worse_than_rules_on_robots(solved, robot):
    pb, kin, Q, eta = solved[robot]
    p, J = kin.jacobian_batch(eta, Q)
    D, info = optimal_scaling(J)
    assert not info["singular"]
    c = info["cond_opt"]
    assert c <= condition_numbers(J * thesis_scaling(pb.model, eta))["sigma"]
    assert c <= condition_numbers(J * column_norm_scaling(J))["sigma"]
    L, cL = best_characteristic_length(J, pb.model)
    assert c <= cL
    for L in characteristic_lengths(pb.model, eta, p.reshape(-1, 3)).values():
        assert c <= condition_numbers(J * characteristic_length_scaling(pb.model, L))["sigma"]
    s = scaling_summary(D, pb.model)
    assert s["L_equivalent_mm"] > 1.0  # translations need a length scale of many mm


def test_singular_jacobian_is_reported_not_failed(solved):
    pb, kin, Q, _ = solved["puma"]
    _, J0 = kin.jacobian_batch(pb.model.eta_nominal, Q)  # tool point on joint six's axis: singular
    D, info = optimal_scaling(J0)
    assert info["singular"] and info["cond_opt"] == np.inf
    assert "singular" in info["message"]
    np.testing.assert_allclose(D, column_norm_scaling(J0))
    # zero column and too few rows
    J = np.random.default_rng(0).normal(size=(6, 3))
    J[:, 1] = 0
    assert optimal_scaling(J)[1]["singular"]
    assert optimal_scaling(np.ones((2, 3)))[1]["singular"]


def test_scs_fallback_solver_works():
    J = np.random.default_rng(5).normal(size=(8, 3)) * [1.0, 100.0, 0.01]
    _, a = optimal_scaling(J, solver="CLARABEL")
    _, b = optimal_scaling(J, solver="SCS")
    assert b["solver"] == "SCS"
    assert b["cond_opt"] == pytest.approx(a["cond_opt"], rel=1e-3)
    with pytest.raises(ValueError, match="not installed"):
        optimal_scaling(J, solver="NO_SUCH_SOLVER")


def test_pseudo_jacobian_is_the_variable_projection_derivative(solved):
    """On noise-free data J_p (eq. 4.8) is the exact derivative of P_B(r) = R_B t*(r) + c_B."""
    pb, kin, Q, eta = solved["gmf"]
    model = pb.model
    pm = pb.data.p.ravel()
    r, t = model.split(eta)
    Jp, RB, cB = pseudo_jacobian(kin, r, t, Q)
    assert np.abs(RB.T @ Jp).max() < 1e-8 * np.abs(Jp).max()  # projected out of range(R_B)

    def PB(rr):
        R, c = kin.rc_batch(rr, Q)
        tt = np.linalg.lstsq(R, pm - c, rcond=None)[0]
        return R @ tt + c

    h = 1e-6
    fd = np.column_stack([(PB(r + h * e) - PB(r - h * e)) / (2 * h) for e in np.eye(len(r))])
    np.testing.assert_allclose(Jp, fd, atol=1e-5 * np.abs(Jp).max())


def test_conditioning_report_keys(solved):
    pb, kin, Q, eta = solved["gmf"]
    rep = conditioning_report(kin, pb.model, eta, Q)
    for k in ("J", "J_thesis", "J_colnorm", "J_optimal", "Jp", "Jp_colnorm", "RB"):
        assert rep[f"cond_{k}_eig"] == pytest.approx(rep[f"cond_{k}"] ** 2)
    assert rep["cond_J_optimal"] <= rep["cond_J_colnorm"] <= rep["cond_J"]
    assert rep["cond_RB"] < rep["cond_J"]

"""Parameter covariance, standard errors and correlations; Monte Carlo check."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from casadical.kinematics import Kinematics
from casadical.problems import gmf_theoretical
from casadical.uncertainty import parameter_uncertainty, std_error_file_units, write_correlations_csv


def test_linear_model_covariance_is_exact():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(50, 4)) * [1.0, 100.0, 0.01, 3.0]
    e = rng.normal(size=50)
    u = parameter_uncertainty(A, e, list("abcd"))
    s2 = e @ e / 46
    assert u.dof == 46 and u.sigma2 == pytest.approx(s2)
    np.testing.assert_allclose(u.covariance, s2 * np.linalg.inv(A.T @ A), rtol=1e-9)
    np.testing.assert_allclose(np.diag(u.correlation), 1.0)
    np.testing.assert_allclose(u.correlation, u.correlation.T)
    assert u.rank == 4 and not u.warnings


def test_fixed_parameters_get_nan_and_flags(tmp_path):
    rng = np.random.default_rng(1)
    A = rng.normal(size=(30, 3))
    A = np.column_stack([A, A[:, 0] + 0.05 * rng.normal(size=30)])  # d ≈ a: strongly correlated
    e = rng.normal(size=30)
    u = parameter_uncertainty(A, e, list("abcd"), free=["a", "b", "d"])
    assert np.isnan(u.std_error[2]) and np.isnan(u.covariance[2]).all() and np.isnan(u.correlation[:, 2]).all()
    assert u.dof == 27
    assert u.flagged and u.flagged[0][:2] == ("a", "d") and abs(u.flagged[0][2]) > 0.9
    mask = parameter_uncertainty(A, e, list("abcd"), free=[True, True, False, True])
    np.testing.assert_allclose(mask.std_error, u.std_error, equal_nan=True)
    path = tmp_path / "corr.csv"
    write_correlations_csv(u, path)
    rows = list(csv.DictReader(path.read_text().splitlines()))
    assert len(rows) == 3 and set(rows[0]) == {"name_a", "name_b", "correlation_1", "abs_gt_threshold", "threshold_1"}
    assert rows[0]["abs_gt_threshold"] == "1" and {rows[0]["name_a"], rows[0]["name_b"]} == {"a", "d"}
    with pytest.raises(KeyError):
        parameter_uncertainty(A, e, list("abcd"), free=["zz"])
    with pytest.raises(ValueError):
        parameter_uncertainty(A, e[:5], list("abcd"))


def test_rank_deficient_gives_infinite_std_error():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(20, 2))
    A = np.column_stack([A, A[:, 0]])
    u = parameter_uncertainty(A, rng.normal(size=20), list("abc"))
    assert u.rank == 2 and u.warnings
    assert np.isinf(u.std_error[0]) and np.isinf(u.std_error[2]) and np.isfinite(u.std_error[1])


def test_monte_carlo_std_errors_match_spread():
    """Predicted std errors vs the spread of estimates over 200 noisy re-measurements.

    GMF SR-110 true model, 40 fixed poses, gaussian noise 0.05 mm on x, y, z, 200 draws
    (seed 123); each draw is solved by Gauss–Newton from the true parameters. Criterion:
    ratio predicted/empirical std per parameter — median within 0.9–1.1, at least 90 % of
    the parameters within 0.8–1.2 and all within 0.6–1.5 (the sampling error of a standard
    deviation from 200 draws is about 5 %).
    """
    pb = gmf_theoretical(M=40, seed=3)
    model, eta_t = pb.true_model, pb.eta_true
    kin = Kinematics(model)
    Q = pb.data.q_internal(model)
    p0, _ = kin.jacobian_batch(eta_t, Q)
    rng = np.random.default_rng(123)
    est, pred = [], []
    for _ in range(200):
        pm = p0 + rng.normal(0.0, 0.05, p0.shape)
        eta = eta_t.copy()
        for _ in range(5):
            p, J = kin.jacobian_batch(eta, Q)
            d = np.linalg.lstsq(J, pm - p, rcond=None)[0]
            eta = eta + d
            if np.abs(d).max() < 1e-13:
                break
        p, J = kin.jacobian_batch(eta, Q)
        u = parameter_uncertainty(J, pm - p, model.names)
        est.append(eta)
        pred.append(u.std_error)
    ratio = np.median(pred, axis=0) / np.std(est, axis=0, ddof=1)
    assert 0.9 <= np.median(ratio) <= 1.1
    assert np.mean((ratio >= 0.8) & (ratio <= 1.2)) >= 0.9
    assert ratio.min() >= 0.6 and ratio.max() <= 1.5
    assert u.sigma == pytest.approx(0.05, rel=0.25)
    # file units: rotations in degrees
    se_file = std_error_file_units(u, model)
    np.testing.assert_allclose(se_file[model.rot_index], np.degrees(u.std_error[model.rot_index]))
    np.testing.assert_allclose(se_file[model.trans_index], u.std_error[model.trans_index])
    df = u.table(model)
    assert {"unit", "std_error_file_units", "std_error_internal"} <= set(df.columns)

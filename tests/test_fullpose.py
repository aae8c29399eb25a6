"""Full-pose, weighted and robust identification (issue 14)."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

import casadical as cc
from casadical.result import Status
from casadical.rotations import geodesic_angle, so3_log
from casadical.solvers import METHODS, Options, calibrate, prepare
from casadical.solvers.robust import OUTLIER_THRESHOLD, flag_outliers, loss_rho
from casadical.synthetic import simulate_measurements

MODEL = cc.problems.problems_dir() / "puma560" / "model_orientation.txt"


def _truth(model, seed=1):
    rng = np.random.default_rng(seed)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += rng.normal(0, np.radians(0.1), model.n_rot)
    eta[model.trans_index] += rng.normal(0, 0.5, model.n_trans)
    return eta


@pytest.fixture(scope="module")
def arm():
    model = cc.load_model(MODEL)
    return model, _truth(model)


def _quiet(fn, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*a, **k)


def test_geodesic_angle_of_a_tiny_rotation_is_exact():
    theta_deg = 1e-4
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = Rotation.from_rotvec(np.radians(theta_deg) * axis).as_matrix()
    base = Rotation.from_euler("xyz", [10, -40, 75], degrees=True).as_matrix()
    got = np.degrees(geodesic_angle(base, base @ R))
    assert abs(got - theta_deg) < 1e-9
    np.testing.assert_allclose(so3_log(base, base @ R), np.radians(theta_deg) * axis, rtol=1e-7, atol=1e-20)
    # the arccos formula it replaces is off by far more at this angle
    c = (np.trace(base.T @ base @ R) - 1) / 2
    assert abs(np.degrees(np.arccos(min(c, 1.0))) - theta_deg) > 1e-9
    # large angles too
    R2 = Rotation.from_rotvec([0.0, 2.5, 0.0]).as_matrix()
    assert abs(geodesic_angle(np.eye(3), R2) - 2.5) < 1e-13


def test_rotation_log_jacobian_matches_finite_differences(arm):
    model, eta = arm
    kin = cc.Kinematics(model)
    rng = np.random.default_rng(3)
    Q = model.joints_to_internal(rng.uniform(-90, 90, (4, model.n_joints)))
    Rm = kin.fk_batch(eta, Q)[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.01, (4, 3))).as_matrix()
    x = eta + rng.normal(0, 1e-3, eta.size)
    phi, J = kin.rot_log_batch(x, Q, Rm)
    np.testing.assert_allclose(phi, so3_log(kin.fk_batch(x, Q)[:, :3, :3], Rm).ravel(), atol=1e-14)
    h = 1e-6
    fd = np.column_stack(
        [
            (kin.rot_log_batch(x + h * e, Q, Rm)[0] - kin.rot_log_batch(x - h * e, Q, Rm)[0]) / (2 * h)
            for e in np.eye(x.size)
        ]
    )
    assert np.abs(fd - J).max() < 1e-8
    assert np.any(np.abs(J[:, model.rot_index]) > 1e-3)
    # at R_m = R_pred (θ = 0) values and derivatives stay finite
    phi0, J0 = kin.rot_log_batch(x, Q, kin.fk_batch(x, Q)[:, :3, :3])
    assert np.all(np.isfinite(J0)) and np.abs(phi0).max() < 1e-14


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_full_pose_recovers_truth(arm, method):
    model, eta = arm
    data = simulate_measurements(model, 30, seed=2, eta=eta)
    res = _quiet(calibrate, model, data, method, sigma_pos=0.02, sigma_rot=0.005)
    assert res.success, res.message
    assert res.extra["orientation"] == "joint"
    err = model.eta_to_file_units(res.eta) - model.eta_to_file_units(eta)
    assert np.abs(err).max() < 1e-8, (method, np.abs(err).max())
    for n in model.tool_rotation_names:  # the 100° tool-frame offset and its perturbation
        assert abs(res.parameter(n) - eta[model.names.index(n)]) < 1e-10


def test_noisy_full_pose_all_methods_same_weighted_optimum(arm):
    model, eta = arm
    data = simulate_measurements(model, 60, seed=4, eta=eta, noise_mm=0.02, noise_rot_deg=0.005, noise="gaussian")
    prep = _quiet(prepare, model, data, Options(), sigma_pos=0.02, sigma_rot=0.005)
    from casadical.solvers import solve_prepared

    res = {m: _quiet(solve_prepared, prep, m) for m in METHODS}
    ref = res["varpro"]
    for m, r in res.items():
        assert r.success, (m, r.message)
        assert abs(r.cost / ref.cost - 1) < 1e-8, (m, r.cost, ref.cost)
        assert np.abs(r.eta - ref.eta).max() < 1e-6, m
    # statistically consistent: χ²/dof near 1 with the true σ (dof ≈ 330)
    assert 0.75 < ref.extra["chi2_per_dof"] < 1.3
    # joint weighted beats position-only on the parameters
    pos = _quiet(calibrate, model, data, "two-step", orientation="none")
    sep = _quiet(calibrate, model, data, "two-step", orientation="separate", sigma_pos=0.02, sigma_rot=0.005)
    rot = model.rot_index[:-3]  # joint rotations (the tool ones are not seen by positions)
    e_joint = np.abs(ref.eta - eta)[rot].max()
    assert e_joint < np.abs(pos.eta - eta)[rot].max()
    assert np.abs(sep.eta - eta)[rot].max() == pytest.approx(np.abs(pos.eta - eta)[rot].max(), rel=1e-6)


def test_separate_orientation_step_uses_the_rotation_sigmas(arm):
    model, eta = arm
    good = simulate_measurements(model, 20, seed=21, eta=eta, noise_mm=0.02, noise_rot_deg=0.002, noise="gaussian")
    poor = simulate_measurements(model, 20, seed=22, eta=eta, noise_mm=0.02, noise_rot_deg=0.5, noise="gaussian")
    data = cc.Measurements(
        np.vstack([good.q, poor.q]), np.vstack([good.p, poor.p]), np.vstack([good.R, poor.R]), None, "mixed"
    )
    tool = [model.names.index(n) for n in model.tool_rotation_names]
    data.sigma_pos = np.full((40, 3), 0.02)
    data.sigma_rot = np.vstack([np.full((20, 3), 0.002), np.full((20, 3), 0.5)])  # deg, per pose
    w = _quiet(calibrate, model, data, "two-step", orientation="separate")
    assert w.success and w.extra["orientation_step"]["weighted"]
    data.sigma_rot = np.full((40, 3), 0.1)  # the same σ everywhere: the unweighted step's solution
    flat = _quiet(calibrate, model, data, "two-step", orientation="separate")
    data.sigma_pos = data.sigma_rot = None
    plain = _quiet(calibrate, model, data, "two-step", orientation="separate", sigma_pos=0.02)
    assert np.abs(flat.eta - plain.eta)[tool].max() < 1e-12
    # the weighted step is stationary for the weighted rotational cost over the tool rotations; the flat one not
    data.sigma_pos = np.full((40, 3), 0.02)
    data.sigma_rot = np.vstack([np.full((20, 3), 0.002), np.full((20, 3), 0.5)])
    prep = _quiet(prepare, model, data, Options(), orientation="separate")
    wts = 1.0 / np.radians(data.sigma_rot).ravel()

    def grad(res):
        sub = model.with_parameters(res.eta).with_known([n for n in model.names if n not in model.tool_rotation_names])
        e, J = cc.Kinematics(sub).pose_errors(sub.eta_nominal, prep.Q, prep.Tm)
        rows = np.arange(e.size).reshape(-1, 6)[:, 3:].ravel()
        g = (wts[:, None] * J[rows]).T @ (wts * e[rows])
        return np.linalg.norm(g) / (np.linalg.norm(wts[:, None] * J[rows]) * np.linalg.norm(wts * e[rows]))

    assert grad(w) < 1e-9 < 1e-4 < grad(flat), (grad(w), grad(flat))


def test_weights_are_row_scaling_and_columns_load(tmp_path, arm):
    model, eta = arm
    data = simulate_measurements(model, 25, seed=6, eta=eta, noise_mm=0.02, noise_rot_deg=0.005, noise="gaussian")
    data.sigma_pos = np.full((25, 3), 0.02)
    data.sigma_pos[:5] = 0.2  # five poses ten times noisier
    data.sigma_rot = np.full((25, 3), 0.005)
    path = tmp_path / "d.csv"
    cc.write_measurements(data, path)
    back = cc.load_measurements(path, model)
    np.testing.assert_allclose(back.sigma_pos, data.sigma_pos)
    a = _quiet(calibrate, model, back, "two-step")
    assert "columns" in " ".join(a.warnings)
    b = _quiet(calibrate, model, back, "standard")
    assert abs(a.cost / b.cost - 1) < 1e-9
    flat = _quiet(calibrate, model, back, "two-step", sigma_pos=0.02, sigma_rot=0.005)  # flags win over columns
    assert abs(flat.cost / a.cost - 1) > 1e-3
    bad = path.read_text().replace("sigma_x_mm", "sigma_pos_mm", 1)
    path.write_text(bad)
    with pytest.raises(cc.DataError, match="not both"):
        cc.load_measurements(path, model)


def test_bad_sigma_cells_are_named_and_cut_short(arm, tmp_path):
    """A non-numeric or non-positive σ cell names its row and column; a huge cell is not echoed whole."""
    model, eta = arm
    data = simulate_measurements(model, 5, seed=3, eta=eta)
    df = pd.DataFrame(
        {
            **{f"q{j + 1}": data.q[:, j] for j in range(model.n_joints)},
            "x": data.p[:, 0],
            "y": data.p[:, 1],
            "z": data.p[:, 2],
            "sigma_pos_mm": ["0.02"] * 5,
        }
    )
    for cell, what in (
        ("x" * 5000, "is not a number"),
        ("-1", "must be finite and > 0"),
        ("9" * 5000, "must be finite and > 0"),
    ):
        df.loc[2, "sigma_pos_mm"] = cell
        path = tmp_path / "d.csv"
        df.to_csv(path, index=False)
        with pytest.raises(cc.DataError, match=what) as err:
            cc.load_measurements(path, model)
        assert "column 'sigma_pos_mm'" in str(err.value) and len(str(err.value)) < 400


def test_joint_without_sigma_estimates_the_ratio(arm):
    model, eta = arm
    data = simulate_measurements(model, 60, seed=8, eta=eta, noise_mm=0.02, noise_rot_deg=0.005, noise="gaussian")
    res = _quiet(calibrate, model, data, "two-step")
    note = [w for w in res.warnings if "estimated" in w]
    assert note and np.isnan(res.extra["chi2_per_dof"])
    with pytest.raises(ValueError, match="both"):
        calibrate(model, data, "two-step", sigma_pos=0.02)


def _gross(data, frac, seed):
    rng = np.random.default_rng(seed)
    M = data.M
    idx = np.sort(rng.choice(M, max(1, int(round(frac * M))), replace=False))
    d = rng.normal(size=(idx.size, 3))
    d *= (rng.uniform(5, 20, idx.size) / np.linalg.norm(d, axis=1))[:, None]
    bad = cc.Measurements(data.q, data.p.copy(), data.R, None, "gross")
    bad.p[idx] += d
    return bad, idx


def test_robust_losses_with_five_percent_gross_errors():
    model = cc.load_model(cc.problems.problems_dir() / "puma560" / "model.txt")
    eta = _truth(model, 5)
    clean = simulate_measurements(model, 80, seed=11, eta=eta, noise_mm=0.02, noise="gaussian")
    val = simulate_measurements(model, 200, seed=12, eta=eta)
    bad, idx = _gross(clean, 0.05, 13)
    kin = cc.Kinematics(model)

    def val_err(res):
        return float(np.mean(np.linalg.norm(val.p - kin.positions(res.eta, val.q_internal(model)), axis=1)))

    ref = val_err(_quiet(calibrate, model, clean, "two-step"))
    lin = _quiet(calibrate, model, bad, "two-step")
    assert val_err(lin) > 3 * ref  # the gross errors do spoil a plain fit
    for loss in ("huber", "cauchy"):
        for method in ("two-step", "varpro"):
            res = _quiet(calibrate, model, bad, method, loss=loss, sigma_pos=0.02)
            assert res.success, res.message
            assert val_err(res) < 1.2 * ref, (loss, method, val_err(res), ref)
            assert list(np.flatnonzero(res.extra["outliers"])) == list(idx), (loss, method)
    # without σ the MAD scale finds them too; rejection refits without them
    res = _quiet(calibrate, model, bad, "two-step", loss="soft-l1", reject_outliers=True)
    assert res.extra["rejected_poses"] == [int(p) for p in bad.pose[idx]]
    assert val_err(res) < 1.2 * ref


def _scipy_robust_case():
    """robust_study.py seed 6, 5 %: trf's trust region collapsed after 3 iterations, 470× off, 'converged'."""
    model = cc.load_model(cc.problems.problems_dir() / "puma560" / "model.txt")
    rng = np.random.default_rng(2006)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += rng.normal(0, np.radians(0.1), model.n_rot)
    eta[model.trans_index] += rng.normal(0, 0.5, model.n_trans)
    clean = simulate_measurements(model, 100, seed=6, eta=eta, noise_mm=0.02, noise="gaussian")
    clean.R = None
    bad, _ = _gross_study(clean, 0.05, 3006)
    val = simulate_measurements(model, 200, seed=20_006, eta=eta)
    return model, bad, val


def _gross_study(meas, frac, seed):  # scripts/robust_study.py's injection
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(meas.M, int(round(frac * meas.M)), replace=False))
    d = rng.normal(size=(idx.size, 3))
    d *= (rng.uniform(5.0, 20.0, idx.size) / np.linalg.norm(d, axis=1))[:, None]
    bad = cc.Measurements(meas.q, meas.p.copy(), None, None, "gross")
    bad.p[idx] += d
    return bad, idx


def test_scipy_robust_success_is_a_stationary_point_of_its_cost(monkeypatch):
    from scipy.optimize import approx_fprime

    from casadical.solvers import scipy_lm
    from casadical.solvers.rows import residual_jacobian

    model, bad, val = _scipy_robust_case()
    kin = cc.Kinematics(model)

    def val_err(r):
        return float(np.mean(np.linalg.norm(val.p - kin.positions(r.eta, val.q_internal(model)), axis=1)))

    ref = _quiet(calibrate, model, bad, "two-step", loss="huber", sigma_pos=0.02)
    res = _quiet(calibrate, model, bad, "scipy-lm", loss="huber", sigma_pos=0.02)
    assert res.success and res.extra["trf_restarts"] >= 1, res.message
    assert res.history[-1]["optimality"] <= 1e-8
    assert val_err(res) < 1.5 * val_err(ref), (val_err(res), val_err(ref))  # was 470× before the restarts
    # the measure is the gradient of scipy's cost: check it against finite differences away from the optimum
    prep = prepare(model, bad, Options(), sigma_pos=0.02)
    x = prep.eta0 + 1e-3

    def cost(v):
        e = residual_jacobian(prep, v)[0]
        return 0.5 * float(np.sum(loss_rho(e**2, "huber")[0]))

    e, J = residual_jacobian(prep, x)
    w = np.sqrt(loss_rho(e**2, "huber")[1])
    g = J.T @ (w**2 * e)  # J = ∂e/∂η: the cost gradient is Jᵀ(ρ'·e)
    fd = approx_fprime(x, cost, 1e-7)
    assert np.allclose(g, fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(g)))
    assert scipy_lm.robust_optimality(-e, -J, "huber", 1.0) > 1e-3
    # without restarts the collapsed trust region is caught by the test, never reported as a success
    monkeypatch.setattr(scipy_lm, "ROBUST_RESTARTS", 0)
    res = _quiet(calibrate, model, bad, "scipy-lm", loss="huber", sigma_pos=0.02)
    assert not res.success and res.status == Status.STALLED, res.status
    assert "first-order optimality of the huber cost" in res.message


def test_scipy_robust_polish_reaches_the_first_order_test_from_trfs_end_point():
    """trf under Huber has a rounding floor near √eps (scipy's Triggs scaling clips ρ'+2zρ'' = 0 to eps);
    the √ρ'-weighted Gauss–Newton steps finish below gtol without raising scipy's cost, on any CPU."""
    from scipy.optimize import least_squares

    from casadical.solvers import scipy_lm
    from casadical.solvers.robust import DEFAULT_F_SCALE
    from casadical.solvers.rows import residual_jacobian

    model, bad, _ = _scipy_robust_case()
    prep = prepare(model, bad, Options(), sigma_pos=0.02)
    fun = lambda x: -residual_jacobian(prep, x)[0]  # noqa: E731
    jac = lambda x: -residual_jacobian(prep, x)[1]  # noqa: E731
    kw = dict(
        jac=jac, method="trf", xtol=1e-10, ftol=1e-12, gtol=1e-8, x_scale="jac", loss="huber", f_scale=DEFAULT_F_SCALE
    )
    sol = least_squares(fun, prep.eta0, max_nfev=100, **kw)
    sol = least_squares(fun, sol.x, max_nfev=100, **kw)  # past the collapsed trust region
    before = scipy_lm.robust_optimality(sol.fun, jac(sol.x), "huber", DEFAULT_F_SCALE)
    assert before <= 1e-4, before  # near a minimum: where the polish applies
    cost0 = scipy_lm._robust_cost(sol.fun, "huber", DEFAULT_F_SCALE)
    steps, _ = scipy_lm._polish(sol, fun, jac, "huber", DEFAULT_F_SCALE, 1e-8, 1e-4)
    after = scipy_lm.robust_optimality(sol.fun, jac(sol.x), "huber", DEFAULT_F_SCALE)
    assert after <= 1e-8 and (steps > 0) == (before > 1e-8), (before, after, steps)
    assert scipy_lm._robust_cost(sol.fun, "huber", DEFAULT_F_SCALE) <= cost0 * (1 + 1e-13)  # up to rounding
    assert np.allclose(sol.fun, fun(sol.x))


def test_loss_and_flag_helpers():
    z = np.array([0.0, 0.5, 4.0])
    r, d = loss_rho(z, "huber")
    np.testing.assert_allclose(r, [0, 0.5, 3.0])
    np.testing.assert_allclose(d, [1, 1, 0.5])
    assert abs(OUTLIER_THRESHOLD - 4.03) < 0.01
    ep = np.zeros((10, 3))
    ep[3] = [0.0, 0.0, 0.5]
    flags, info = flag_outliers(ep + 1e-3 * np.arange(30).reshape(10, 3) % 0.003, None, np.full((10, 3), 0.01))
    assert list(np.flatnonzero(flags)) == [3]
    with pytest.raises(ValueError, match="loss"):
        calibrate(cc.gmf_theoretical(M=10, seed=0).model, cc.gmf_theoretical(M=10, seed=0).data, loss="l2")


def test_gram_backend_falls_back_to_dense_with_a_note(arm):
    model, eta = arm
    data = simulate_measurements(model, 20, seed=9, eta=eta)
    res = _quiet(calibrate, model, data, "two-step", backend="gram", sigma_pos=0.02, sigma_rot=0.005)
    assert res.success and any("dense backend" in w for w in res.warnings)


def test_cli_full_pose_outputs(tmp_path, arm, cli_env=None):
    model, eta = arm
    cal = simulate_measurements(model, 30, seed=21, eta=eta, noise_mm=0.02, noise_rot_deg=0.005, noise="gaussian")
    val = simulate_measurements(model, 20, seed=22, eta=eta)
    cc.write_measurements(cal, tmp_path / "cal.csv")
    cc.write_measurements(val, tmp_path / "val.csv")
    import os

    env = dict(os.environ, PYTHONPATH=str(cc.problems.problems_dir().parent))
    for orient in ("joint", "separate"):
        out = tmp_path / orient
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "casadical",
                "calibrate",
                str(MODEL),
                str(tmp_path / "cal.csv"),
                "--validate",
                str(tmp_path / "val.csv"),
                "--method",
                "all",
                "--orientation",
                orient,
                "--sigma-pos",
                "0.02",
                "--sigma-rot",
                "0.005",
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            env=env,
        )
        assert p.returncode == 0, p.stderr
        s = pd.read_csv(out / "summary.csv")
        for c in (
            "cal_rot_mean_deg",
            "cal_rot_max_deg",
            "val_rot_mean_deg",
            "val_rot_max_deg",
            "chi2_per_dof",
            "n_outliers",
        ):
            assert c in s and s[c].notna().all(), c
        assert np.isfinite(s["cond_J"]).all()
        r = pd.read_csv(out / "residuals.csv")
        assert r["outlier"].dtype == bool and "rot_error_deg" in r
        par = pd.read_csv(out / "parameters.csv")
        se = [c for c in par if c.startswith("std_error")]
        tool = par[par["name"].isin(model.tool_rotation_names)]
        assert np.isfinite(tool[se].to_numpy()).all() and (tool[se].to_numpy() > 0).all()


def test_identifiability_and_design_use_orientation_rows(arm):
    from casadical.design import design_poses
    from casadical.identifiability import identifiability_report
    from casadical.solvers.rows import StackedKinematics

    model, eta = arm
    data = simulate_measurements(model, 24, seed=31, eta=eta)
    Q = data.q_internal(model)
    kin = cc.Kinematics(model)
    pos = identifiability_report(kin, model, Q, eta)
    assert pos.structural.rank == model.n_params - 3  # positions cannot see the tool rotations
    sk = StackedKinematics(kin, 0.02, np.radians(0.005))
    full = identifiability_report(sk, model, Q, eta)
    assert full.structural.rank == model.n_params
    assert np.all(full.sv_J > 0) and np.all(full.sv_Jp > 0)  # finite condition numbers
    # 6 rows per pose: 5 poses can determine 30 parameters
    res = design_poses(sk, model, Q, 6)
    assert len(res.indices) == 6 and np.isfinite(res.logdet)
    with pytest.raises(ValueError, match="equations"):
        design_poses(kin, model, Q, 6)


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_sigma_columns_through_the_fast_reader(tmp_path, arm, fmt):
    pytest.importorskip("pyarrow")
    from casadical.tabular import FAST_MIN_BYTES, read_fast

    model, eta = arm
    M = 6000 if fmt == "csv" else 50  # CSV: above the fast reader's size threshold
    data = simulate_measurements(model, M, seed=41, eta=eta)
    df = pd.DataFrame(
        {
            **{f"q{j + 1}": data.q[:, j] for j in range(model.n_joints)},
            "x": data.p[:, 0],
            "y": data.p[:, 1],
            "z": data.p[:, 2],
            "sigma_pos_mm": np.linspace(0.01, 0.05, M),
            "sigma_rx_deg": 0.1,
            "sigma_ry_deg": 0.2,
            "sigma_rz_deg": 0.3,
        }
    )
    path = tmp_path / f"d.{fmt}"
    df.to_csv(path, index=False) if fmt == "csv" else df.to_parquet(path, index=False)
    if fmt == "csv":
        assert path.stat().st_size > FAST_MIN_BYTES
    m = read_fast(path, model)
    assert m is not None
    np.testing.assert_allclose(m.sigma_pos[:, 2], np.linspace(0.01, 0.05, M))
    np.testing.assert_allclose(m.sigma_rot[0], [0.1, 0.2, 0.3])

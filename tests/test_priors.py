"""Priors toward nominal (casadical.observations.priors): a MAP estimate in the separable system.

- the MAP estimate equals scipy's least squares on the stacked system (data rows in σ units + prior rows);
- every solver (two-step, varpro, standard, scipy-lm) finds it;
- the nearly singular iCub arm of example-robot-data (its URDF rounds π to 3.1416, π/2 to 1.5708), measured
  by Pinocchio: on the model import-urdf writes every solver fails; the full chain (every joint origin's 6
  parameters) with --prior-rot 0.5 --prior-trans 2 converges at the noise floor on fresh poses;
- flag parsing, the unit rule and bad input.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from casadical.kinematics import Kinematics
from casadical.observations.priors import PriorSetup, base_names, parse_prior_list, prior_dominated, prior_sigmas
from casadical.problem import Options, prepare
from casadical.problems import puma560
from casadical.solvers import calibrate

ROOT = Path(__file__).resolve().parents[1]
METHODS = ["two-step", "varpro", "standard", "scipy-lm"]
SIGMA = 0.05  # mm: the PUMA data's noise level is about that


@pytest.fixture(scope="module")
def puma():
    return puma560()


def _map_by_scipy(model, meas, sig):
    """The MAP estimate as scipy's least squares on the stacked rows: W(y − f(η)) and (μ − η)/σ."""
    from scipy.optimize import least_squares

    kin, Q = Kinematics(model), meas.q_internal(model)
    idx = [model.names.index(n) for n in sig]
    mu = model.eta_nominal[idx]
    s = np.array([np.radians(sig[n]) if model.parameters[model.names.index(n)].kind == "R" else sig[n] for n in sig])

    def f(eta):
        return np.concatenate([(meas.p.ravel() - kin.positions(eta, Q).ravel()) / SIGMA, (mu - eta[idx]) / s])

    return least_squares(f, model.eta_nominal, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)


@pytest.fixture(scope="module")
def puma_map(puma):
    sig = prior_sigmas(puma.model, rot_deg=0.05, trans_mm=0.2)
    return sig, _map_by_scipy(puma.model, puma.data, sig).x


@pytest.mark.parametrize("method", METHODS)
def test_every_solver_finds_the_map_estimate(puma, puma_map, method):
    sig, ref = puma_map
    res = calibrate(puma.model, puma.data, method, sigma_pos=SIGMA, setups=[PriorSetup(sig)])
    assert res.success, res.message
    np.testing.assert_allclose(res.eta, ref, atol=2e-5)  # rad and mm: solver tolerance, far below the std. errors
    assert res.n_residuals == 3 * puma.data.M + len(sig) and res.dof == res.n_residuals - res.n_free
    assert res.extra["priors"] == sig


def test_standard_errors_include_the_prior_rows(puma):
    """σ̂²(JᵀJ)⁻¹ of the stacked system scipy solved (its own Jacobian, data and prior rows): dof counts the priors."""
    sig = prior_sigmas(puma.model, {"j6.rx": 0.01}, rot_deg=0.05, trans_mm=0.2)
    ls = _map_by_scipy(puma.model, puma.data, sig)
    m, n = ls.fun.size, puma.model.n_params
    cov = (ls.fun @ ls.fun / (m - n)) * np.linalg.inv(ls.jac.T @ ls.jac)
    ref = puma.model.eta_to_file_units(np.sqrt(np.diag(cov)))
    res = calibrate(puma.model, puma.data, "varpro", sigma_pos=SIGMA, setups=[PriorSetup(sig)])
    se = np.array([res.std_errors[k] for k in puma.model.names])
    np.testing.assert_allclose(se, ref, rtol=1e-4)
    assert res.uncertainty.dof == m - n == 3 * puma.data.M + len(sig) - n


def test_prior_rows_are_in_the_separable_system(puma):
    """The rows (μ − η)/σ: translations carry t-coefficients, rotations are rows without t; pose −1."""
    m = puma.model
    sig = {"j2.rx": 0.1, "j3.tx": 0.5}
    prep = prepare(m, puma.data, Options(), sigma_pos=SIGMA, setups=[PriorSetup(sig)])
    labels, pose = prep.row_labels, prep.row_pose
    assert list(labels[-2:]) == ["prior:j3.tx", "prior:j2.rx"] and list(pose[-2:]) == [-1, -1]
    eta = prep.eta0 + 0.01
    e, J = prep.jacobian(eta)
    i, k = m.names.index("j2.rx"), m.names.index("j3.tx")
    assert e[-1] == pytest.approx(-0.01 / np.radians(0.1)) and J[-1, i] == pytest.approx(-1 / np.radians(0.1))
    assert e[-2] == pytest.approx(-0.01 / 0.5) and J[-2, k] == pytest.approx(-2.0)
    trans, rot = prep.observations[1:]
    assert trans.uses_translations and not rot.uses_translations


def test_fixed_parameters_get_no_prior_row(puma):
    prep = prepare(
        puma.model, puma.data, Options(), fixed=["j3.tx"], sigma_pos=SIGMA, setups=[PriorSetup({"j3.tx": 1.0})]
    )
    assert "prior:j3.tx" not in set(prep.row_labels) and prep.n_rows == 3 * puma.data.M


def test_prior_dominated_marks_the_weak_direction(puma):
    """A tight prior on a parameter the data barely see dominates it; report and CSVs say so."""
    from casadical.report import fit_report, parameters_table

    sig = prior_sigmas(puma.model, {"j6.rx": 0.01, "j2.tx": 100.0})
    res = calibrate(puma.model, puma.data, "two-step", sigma_pos=SIGMA, setups=[PriorSetup(sig)])
    dom = prior_dominated(sig, res.std_errors)
    assert dom == ["j6.rx"]
    post = res.std_errors["j6.rx"] / np.sqrt(res.uncertainty.sigma2)  # the posterior σ with σ as given
    assert 0.01 / np.sqrt(2) < post <= 0.01  # never above the prior's
    txt = fit_report(res)
    assert "prior σ 0.01 PRIOR-DOMINATED" in txt and "priors (MAP)" in txt
    df = parameters_table(puma.model, [res]).set_index("name")
    assert df.loc["j6.rx", "prior_dominated"] == 1 and df.loc["j2.tx", "prior_sigma"] == 100.0
    assert np.isnan(df.loc["j1.rx", "prior_sigma"])


# ------------------------------------------------------------------------------------------ flags, bad input


def test_sources_and_precedence(puma):
    m = puma.model
    assert base_names(m) == ["j1.rx", "j1.ry", "j1.tx", "j1.ty"]  # a v1 file: the elements before joint 1
    sig = prior_sigmas(m, {"j3.tx": 7.0}, rot_deg=0.5, trans_mm=2.0)
    assert not set(base_names(m)) & set(sig)
    assert sig["j3.tx"] == 7.0 and sig["j3.ty"] == 2.0 and sig["j2.rx"] == 0.5
    assert parse_prior_list("j2.rx=0.5, tool.tz=2") == {"j2.rx": 0.5, "tool.tz": 2.0}
    for bad in ("j2.rx", "j2.rx=0", "j2.rx=-1", "j2.rx=abc", "=2", ","):
        with pytest.raises(ValueError, match="--prior"):
            parse_prior_list(bad)
    with pytest.raises(ValueError, match="j9.rx"):
        prior_sigmas(m, {"j9.rx": 1.0})
    with pytest.raises(ValueError, match="--prior-rot"):
        prior_sigmas(m, rot_deg=-1.0)


def test_model_file_priors_and_flags_win(tmp_path):
    from casadical.model import load_model

    f = tmp_path / "m.txt"
    f.write_text(
        "! casadical model 2\na a a a a a\nblock base\nt,c,i,x\n1.0\nblock j1\nr,a,k,z\n0\nt,c,i,x\n100  sigma=3\n"
        "r,c,i,y\n0  sigma=0.2\nr,a,k,z\n0\nblock tool\nt,c,i,x\n10\nt,c,i,z\n5\n"
    )
    m = load_model(f)
    tx, ry = (n for n in m.priors)  # the j block's translation and rotation
    assert m.priors == {tx: 3.0, ry: 0.2}
    assert base_names(m) == ["base.tx"]
    assert prior_sigmas(m) == {tx: 3.0, ry: 0.2}
    assert prior_sigmas(m, {tx: 1.0}, trans_mm=2.0) == {tx: 1.0, ry: 0.2, "tool.tx": 2.0, "tool.tz": 2.0}
    assert prior_sigmas(m, use_file=False) == {}
    assert prior_sigmas(m, {"j1.tx": 1.0}, use_file=False) == {"base.tx": 1.0}  # the old (v1) name of base.tx


def _cli(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "casadical", *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )


def test_cli_calibrate_with_priors(tmp_path):
    data = "problems/puma560/calibration.csv"
    p = _cli(
        "calibrate",
        "puma560",
        data,
        "--prior-rot",
        "0.5",
        "--prior-trans",
        "2",
        "--no-figures",
        "--out",
        str(tmp_path / "a"),
    )
    assert p.returncode != 0 and "--sigma-pos" in p.stderr  # the unit rule: priors need the measurement σ
    p = _cli(
        "calibrate",
        "puma560",
        data,
        "--prior",
        "j9.tx=1",
        "--sigma-pos",
        "0.05",
        "--no-figures",
        "--out",
        str(tmp_path / "b"),
    )
    assert p.returncode != 0 and "j9.tx" in p.stderr
    p = _cli("calibrate", "puma560", data, "--prior", "j2.tx", "--out", str(tmp_path / "c"))
    assert p.returncode == 2 and "NAME=SIGMA" in p.stderr
    out = tmp_path / "ok"
    p = _cli("calibrate", "puma560", data, "--prior-rot", "0.5", "--prior-trans", "2", "--prior", "j6.rx=0.01",
             "--sigma-pos", "0.05", "--no-figures", "--out", str(out))  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "PRIOR-DOMINATED" in p.stdout
    s = pd.read_csv(out / "summary.csv").iloc[0]
    assert s["n_priors"] == 23 and s["n_rows"] == 72 + 23 and s["n_prior_dominated"] >= 1
    par = pd.read_csv(out / "parameters.csv").set_index("name")
    assert par.loc["j6.rx", "prior_sigma"] == 0.01 and par.loc["j6.rx", "prior_dominated"] == 1
    assert "prior" not in (out / "model.txt").read_text().split("!")[0]  # the calibrated model: robot only
    p = _cli("identifiability", "puma560", data, "--prior-rot", "0.5", "--prior-trans", "2", "--sigma-pos", "0.05")
    assert p.returncode == 0, p.stderr
    assert "posterior rank 27 of 27 (full)" in p.stdout
    p = _cli("identifiability", "puma560", data, "--prior-rot", "0.5")
    assert p.returncode != 0 and "--sigma-pos" in p.stderr


# ------------------------------------------------------------------------------------- iCub against Pinocchio


def _sweep_module():
    spec = importlib.util.spec_from_file_location("_casadical_script_robot_sweep", ROOT / "scripts" / "robot_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def icub(tmp_path_factory):
    """The iCub right arm (example-robot-data), perturbed ±2 mm / ±0.3° per joint origin as in
    scripts/robot_sweep.py; 80 calibration poses with 0.01 mm noise and 300 fresh noiseless ones by Pinocchio."""
    pytest.importorskip("pinocchio", reason="pin (Pinocchio, test extra) not installed")
    from casadical.data import load_measurements
    from casadical.urdf import _build_chain, check_tools, find_chain, import_urdf, read_urdf

    rs = _sweep_module()
    robot = next(r for r in rs.ROBOTS if r.name == "icub-right-arm")
    src = rs.robots_dir() / robot.urdf
    assert b'rpy="3.1416' in src.read_bytes() or b"1.5708" in src.read_bytes()  # the rounded angles
    work = tmp_path_factory.mktemp("icub")
    rng = np.random.default_rng(0)
    rs.perturb(src, work / "true.urdf", robot, rng)
    chain = find_chain(read_urdf(src), robot.base, robot.tip)
    joints = [j.name for j in chain if j.type != "fixed"]
    true = rs.PinFK(work / "true.urdf", joints)
    lim = true.limits()
    T = rs.origin_matrix(rs.MEAS_XYZ_MM, np.radians(rs.MEAS_RPY_DEG))

    def measured(Q):
        return true.points(Q, robot.base, robot.tip, robot.tool) @ T[:3, :3].T + T[:3, 3]

    Qc, Qf = rng.uniform(lim[:, 0], lim[:, 1], (80, 7)), rng.uniform(lim[:, 0], lim[:, 1], (300, 7))
    rs._csv(work / "cal.csv", Qc, [True] * 7, measured(Qc) + rng.normal(0.0, 0.01, (80, 3)))
    imported = import_urdf(src, robot.base, robot.tip, robot.tool).model  # what import-urdf writes (reduced)
    full, _, _ = _build_chain(chain, check_tools(robot.tool), "full", False).build((False,) * 3 + (True,) * 3, str(src))
    return {
        "imported": imported,
        "full": full,
        "meas": load_measurements(work / "cal.csv", full),
        "Qf": Qf,
        "Pf": measured(Qf),
        "cal": work / "cal.csv",
    }


def _fresh_mm(model, eta, icub) -> float:
    n = model.chain_only().n_params
    P = Kinematics(model.chain_only()).positions(eta[:n], icub["Qf"]).reshape(-1, 3)
    return float(np.linalg.norm(P - icub["Pf"], axis=1).mean())


def test_icub_every_solver_fails_on_the_imported_model(icub):
    """The import's 31 parameters (reduced at the rounded nominal) have 4 near-null directions (σ/σmax ~ 1e-7):
    no solver reaches the noise floor (iteration limits, divergence, or 0.44 mm on fresh poses)."""
    m = icub["imported"]
    for method in METHODS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = calibrate(m, icub["meas"], method, sigma_pos=0.01)
        assert not res.success or _fresh_mm(m, res.eta, icub) > 0.1, method
        assert _fresh_mm(m, res.eta, icub) > 0.1, method


@pytest.mark.parametrize("method", METHODS)
def test_icub_with_priors_reaches_the_noise_floor(icub, method):
    m = icub["full"]
    sig = prior_sigmas(m, rot_deg=0.5, trans_mm=2.0)
    assert len(sig) == m.n_params - 6  # every parameter but the base block's
    res = calibrate(m, icub["meas"], method, sigma_pos=0.01, setups=[PriorSetup(sig)])
    assert res.success, res.message
    assert res.n_free == m.n_params  # the priors make the stacked rows full rank: nothing fixed
    assert _fresh_mm(m, res.eta, icub) < 0.01  # 0.01 mm noise per axis: the noise floor (≈ 0.006 mm)
    assert 0.5 < res.extra["chi2_per_dof"] < 1.5


def test_icub_through_the_cli_with_model_file_priors(icub, tmp_path):
    """The full chain as a model file whose identified elements carry sigma= (0.5 deg, 2 mm; none on the base
    block), calibrated by the command a user runs: the same MAP fit, at the noise floor on fresh poses."""
    from dataclasses import replace

    from casadical.model import RobotModel, format_v2, load_model

    m = icub["full"]
    base = set(base_names(m))
    els = tuple(
        replace(e, prior=(0.5 if e.kind == "R" else 2.0))
        if (e.is_identified and not e.is_active and e.name not in base)
        else e
        for e in m.elements
    )
    (tmp_path / "full.txt").write_text(format_v2(RobotModel(m.flags, els, m.source)))
    assert len(load_model(tmp_path / "full.txt").priors) == m.n_params - 6
    out = tmp_path / "cal"
    p = _cli("calibrate", str(tmp_path / "full.txt"), str(icub["cal"]), "--sigma-pos", "0.01", "--no-figures",
             "--out", str(out))  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    cal = load_model(out / "model.txt")
    assert cal.n_params == m.n_params
    assert _fresh_mm(cal, cal.eta_nominal, icub) < 0.01
    s = pd.read_csv(out / "summary.csv").iloc[0]
    assert s["n_priors"] == m.n_params - 6 and s["n_rows"] == 240 + m.n_params - 6


def test_ipopt_refuses_priors_clearly(puma):
    with pytest.raises(ValueError, match="ipopt takes tool positions and poses only, not measurement setups"):
        calibrate(puma.model, puma.data, "ipopt", sigma_pos=SIGMA, setups=[PriorSetup({"j2.rx": 0.1})])


def test_icub_from_the_command_line_with_keep_redundant(icub, tmp_path):
    """The whole iCub path as a user runs it: import-urdf --keep-redundant keeps the full chain, and
    calibrate --prior-rot 0.5 --prior-trans 2 reaches the noise floor on fresh poses."""
    from casadical.model import load_model

    rs = _sweep_module()
    robot = next(r for r in rs.ROBOTS if r.name == "icub-right-arm")
    src = rs.robots_dir() / robot.urdf
    tool = ",".join(repr(v) for v in robot.tool)
    p = _cli("import-urdf", str(src), "--base", robot.base, "--tip", robot.tip, f"--tool={tool}",
             "--keep-redundant", "--out", str(tmp_path / "model.txt"))  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    m = load_model(tmp_path / "model.txt")
    assert m.names == icub["full"].names  # nothing reduced
    assert "--keep-redundant" in (tmp_path / "model.txt").read_text()
    assert "all kept (--keep-redundant)" in p.stdout  # the rank is reported, not "every parameter identifiable"
    p = _cli("calibrate", str(tmp_path / "model.txt"), str(icub["cal"]), "--sigma-pos", "0.01", "--prior-rot", "0.5",
             "--prior-trans", "2", "--method", "varpro", "--no-figures", "--out", str(tmp_path / "cal"))  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    cal = load_model(tmp_path / "cal" / "model.txt")
    assert _fresh_mm(cal, cal.eta_nominal, icub) < 0.01

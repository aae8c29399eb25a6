"""``casadical calibrate`` end to end, its error handling, and calibrate → export-c."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import casadical as cc
from casadical.cli import main

PUMA = cc.problems.problems_dir() / "puma560"
GMF = cc.problems.problems_dir() / "gmf_sr110"


@pytest.fixture(scope="module")
def puma_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("puma_all")
    rc = main(
        [
            "calibrate",
            str(PUMA / "model.txt"),
            str(PUMA / "calibration.csv"),
            "--validate",
            str(PUMA / "validation.csv"),
            "--method",
            "all",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    return out


def test_all_methods_agree_on_validation(puma_all):
    s = pd.read_csv(puma_all / "summary.csv")
    assert list(s["method"]) == list(cc.METHODS)
    assert s["success"].all()
    for col in ("val_mean_mm", "val_max_mm", "cal_rms_mm"):
        assert np.ptp(s[col]) < 1e-4, col
    # calibration improves the nominal model (13-35 mm) to below a millimetre on average
    assert (s["val_mean_mm"] < 1.0).all()
    for col in (
        "method",
        "scaling",
        "success",
        "status",
        "iterations",
        "cost_mm2",
        "cal_mean_mm",
        "cal_rms_mm",
        "cal_max_mm",
        "val_mean_mm",
        "val_rms_mm",
        "val_max_mm",
        "cond_J",
        "cond_J_scaled",
        "cond_Jp",
        "cond_RB",
        "time_s",
    ):
        assert col in s.columns, col


def test_parameters_and_residuals_tables(puma_all):
    p = pd.read_csv(puma_all / "parameters.csv", keep_default_na=False)
    assert list(p.columns) == [
        "method",
        "variant",
        "name",
        "kind",
        "axis",
        "unit",
        "status",
        "nominal",
        "estimate",
        "change",
        "std_error",
    ]
    assert list(dict.fromkeys(p["method"])) == list(cc.METHODS)
    assert len(p) == 27 * len(cc.METHODS)
    two, ipopt = (p[p.method == m].reset_index() for m in ("two-step", "ipopt"))
    np.testing.assert_allclose(two["estimate"], ipopt["estimate"], atol=1e-4)
    np.testing.assert_allclose(two["change"], two["estimate"] - two["nominal"], atol=1e-6)
    assert set(p["status"]) == {"identified"}
    r = pd.read_csv(puma_all / "residuals.csv")
    assert {"method", "set", "pose", "dx_mm", "dy_mm", "dz_mm", "error_mm"} <= set(r.columns)
    assert set(r["set"]) == {"calibration", "validation"}
    assert len(r) == len(cc.METHODS) * (24 + 23)
    np.testing.assert_allclose(np.hypot(np.hypot(r["dx_mm"], r["dy_mm"]), r["dz_mm"]), r["error_mm"], rtol=1e-9)


def test_single_method_has_std_errors(tmp_path, capsys):
    rc = main(["calibrate", str(PUMA / "model.txt"), str(PUMA / "calibration.csv"), "--out", str(tmp_path)])
    assert rc == 0
    p = pd.read_csv(tmp_path / "parameters.csv")
    assert {"estimate", "change", "std_error"} <= set(p.columns)
    assert np.isfinite(p["std_error"]).all() and (p["std_error"] > 0).all()
    assert (tmp_path / "correlations.csv").exists()
    out = capsys.readouterr().out
    assert re.search(r"\[\[Fit: two-step\]\] converged \((cost|step|gradient) tolerance\)", out)


def test_data_for_another_robot(tmp_path, capsys):
    rc = main(
        [
            "calibrate",
            str(cc.problems.problems_dir() / "arm7" / "model.txt"),
            str(PUMA / "calibration.csv"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err
    assert "6 joint columns" in err and "7 joints" in err
    assert not (tmp_path / "o").exists()


def test_validation_with_other_joint_count(tmp_path, capsys):
    bad = tmp_path / "val7.csv"
    df = pd.read_csv(PUMA / "validation.csv")
    df.insert(7, "q7", 0.0)
    df.to_csv(bad, index=False)
    rc = main(
        [
            "calibrate",
            str(PUMA / "model.txt"),
            str(PUMA / "calibration.csv"),
            "--validate",
            str(bad),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 1
    assert "val7.csv" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_diverging_start_writes_nothing(tmp_path, capsys):
    """A start 120°/5 m off: undamped two-step fails; nothing is left in DIR."""
    true = cc.load_model(GMF / "nominal.txt")
    data = cc.simulate_measurements(true, 30, seed=3)
    cc.write_measurements(data, tmp_path / "d.csv")
    rng = np.random.default_rng(3)  # a start 120° / 5 m off from which undamped Gauss–Newton fails
    eta = true.eta_nominal.copy()
    eta[true.rot_index] += rng.choice([-1, 1], true.n_rot) * np.radians(120)
    eta[true.trans_index] += rng.choice([-1, 1], true.n_trans) * 5000.0
    cc.write_model(true.with_parameters(eta), tmp_path / "start.txt")
    out = tmp_path / "o"
    rc = main(
        [
            "calibrate",
            str(tmp_path / "start.txt"),
            str(tmp_path / "d.csv"),
            "--max-iter",
            "50",
            "--out",
            str(out),
            "--method",
            "two-step:fallback=false",
        ]
    )
    assert rc == 3
    err = capsys.readouterr().err
    assert "did not converge" in err and "nothing written" in err
    assert not out.exists()


def test_bad_model_file(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("n,n,n,a,a,a\nr,c,q,x\n0\n")
    assert main(["calibrate", str(bad), str(PUMA / "calibration.csv"), "--out", str(tmp_path / "o")]) == 1
    assert "bad.txt:2" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not found")
def test_calibrate_then_export_c_reproduces_predictions(puma_all, tmp_path):
    """Done-when of the C export: calibrated PUMA code compiles warning-free and predicts to 1e-9 mm."""
    import casadi as ca

    out = tmp_path / "c"
    assert (
        main(
            [
                "export-c",
                str(PUMA / "model.txt"),
                "--params",
                str(puma_all / "parameters.csv"),
                "--method",
                "two-step",
                "--out",
                str(out),
                "--prefix",
                "puma",
            ]
        )
        == 0
    )
    so = out / "libpuma.so"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-O2",
            "-fPIC",
            "-shared",
            "-o",
            str(so),
            str(out / "puma.c"),
            "-lm",
        ],
        check=True,
        capture_output=True,
    )
    fk = ca.external("puma_fk", str(so))
    model = cc.load_model(PUMA / "model.txt")
    p = pd.read_csv(puma_all / "parameters.csv")
    eta = model.eta_from_file_units(p[p.method == "two-step"]["estimate"].to_numpy())
    kin = cc.Kinematics(model)
    val = cc.load_measurements(PUMA / "validation.csv", model)
    Q = val.q_internal(model)
    pred = kin.positions(eta, Q)
    for i in range(len(Q)):
        T = fk(Q[i]).full()
        assert np.abs(T[:3, 3] - pred[i]).max() < 1e-9


def test_calibrate_takes_a_builtin_problem_name(tmp_path, capsys):
    out = tmp_path / "by_name"
    assert main(["calibrate", "puma560", str(PUMA / "calibration.csv"), "--out", str(out), "--no-figures"]) == 0
    s = pd.read_csv(out / "summary.csv")
    assert bool(s["success"].iloc[0]) and s["cal_rms_mm"].iloc[0] < 1.0
    assert "calibrated by casadical calibrate" in (out / "model.txt").read_text()
    assert main(["calibrate", "puma56", str(PUMA / "calibration.csv"), "--out", str(tmp_path / "x")]) == 1
    assert "not a built-in problem (built-in: " in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_calibrate_help_names_only_options_that_exist(capsys):
    from casadical.cli import build_parser

    p = build_parser().get_default("_subparsers").choices["calibrate"]
    text = p.format_help()
    known = {s for a in p._actions for s in a.option_strings}
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z-]+", text))
    assert named <= known, named - known  # --otol was named and did not exist
    assert "--otol" not in text and "0.0001 (fixed)" in " ".join(text.split())


def _ur5() -> Path | None:
    from conftest import erd_robots

    root = erd_robots()
    return root / "ur_description/urdf/ur5_robot.urdf" if root else None


@pytest.mark.skipif(_ur5() is None, reason="example-robot-data (test extra) not installed")
def test_calibrate_reads_urdf_joint_names_as_columns(tmp_path, capsys):
    from casadical.data import joint_names, write_measurements
    from casadical.model import load_model
    from casadical.synthetic import simulate_measurements

    model = tmp_path / "ur5.txt"
    assert (
        main(
            [
                "import-urdf",
                str(_ur5()),
                "--base",
                "base_link",
                "--tip",
                "tool0",
                "--tool",
                "20,-10,118",
                "--out",
                str(model),
            ]
        )
        == 0
    )
    m = load_model(model)
    names = joint_names(m)
    assert names == [
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    ]
    eta = m.eta_nominal + np.random.default_rng(0).normal(0, 1e-3, m.n_params)
    meas = simulate_measurements(m, 40, seed=5, noise_mm=0.01, eta=eta)
    write_measurements(meas, tmp_path / "q.csv")
    df = pd.read_csv(tmp_path / "q.csv").rename(columns={f"q{k + 1}": n for k, n in enumerate(names)})
    df.to_csv(tmp_path / "named.csv", index=False)
    for data, out in (("q.csv", "by_q"), ("named.csv", "by_name")):
        assert (
            main(["calibrate", str(model), str(tmp_path / data), "--out", str(tmp_path / out), "--no-figures", "-q"])
            == 0
        )
    a, b = (pd.read_csv(tmp_path / o / "parameters.csv") for o in ("by_q", "by_name"))
    np.testing.assert_allclose(a["estimate"], b["estimate"], rtol=1e-9, atol=1e-9)
    assert pd.read_csv(tmp_path / "by_name" / "summary.csv")["cal_rms_mm"].iloc[0] < 0.02
    # the calibrated model keeps the names: it reads the same file
    assert joint_names(load_model(tmp_path / "by_name" / "model.txt")) == names
    df.drop(columns=["elbow_joint"]).to_csv(tmp_path / "short.csv", index=False)
    assert main(["calibrate", str(model), str(tmp_path / "short.csv"), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "name them q1..q6 or by the model's joint names (shoulder_pan_joint," in err
    assert "missing elbow_joint" in err

"""Several targets per pose (casadical.observations.targets) against Pinocchio truth, and the data forms.

Truth: a perturbed example-robot-data Panda (every moving joint's origin moved ±2 mm and turned ±0.3°,
placed in a measurement frame offset by a few mm and tenths of a degree: scripts/robot_sweep.py),
three SMRs about 100 mm apart on the flange (panda_link8) measured by Pinocchio, positions only, with
N(0, 0.01 mm) noise per axis. The calibrated model must give the tool's orientation (the rotation of the
SMR triad, i.e. of the flange) on fresh poses to ≤ 0.005° and the SMR positions to ≤ 0.02 mm mean.
"""

from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from casadical.data import DataError, load_measurements
from casadical.measurements import Measurements

REPO = Path(__file__).resolve().parents[1]
SMRS = ((60.0, 0.0, 80.0), (-30.0, 52.0, 80.0), (-30.0, -52.0, 80.0))  # sides 104 mm
M_CAL, M_FRESH, NOISE_MM = 80, 200, 0.01


def _sweep():
    spec = importlib.util.spec_from_file_location("robot_sweep", REPO / "scripts" / "robot_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("robot_sweep", mod)  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def panda(tmp_path_factory):
    """(model with 3 tool blocks, calibration Measurements, fresh Q internal, fresh true points (M, 3, 3))."""
    pytest.importorskip("pinocchio", reason="pin (Pinocchio, test extra) not installed")
    from casadical.modelbuild import origin_matrix
    from casadical.urdf import find_chain, import_urdf, read_urdf

    rs = _sweep()
    robot = next(r for r in rs.ROBOTS if r.name == "panda")
    work = tmp_path_factory.mktemp("panda")
    src = rs.robots_dir() / robot.urdf
    rng = np.random.default_rng(0)
    rs.perturb(src, work / "true.urdf", robot, rng)
    joints = [j.name for j in find_chain(read_urdf(src), robot.base, robot.tip) if j.type != "fixed"]
    true = rs.PinFK(work / "true.urdf", joints)
    lim = true.limits()
    T = origin_matrix(rs.MEAS_XYZ_MM, np.radians(rs.MEAS_RPY_DEG))

    def measured(Q):
        return np.stack([true.points(Q, robot.base, robot.tip, s) @ T[:3, :3].T + T[:3, 3] for s in SMRS], axis=1)

    Qc = rng.uniform(lim[:, 0], lim[:, 1], (M_CAL, len(joints)))
    Qf = rng.uniform(lim[:, 0], lim[:, 1], (M_FRESH, len(joints)))
    Pc = measured(Qc) + rng.normal(0.0, NOISE_MM, (M_CAL, 3, 3))
    model = import_urdf(src, robot.base, robot.tip, list(SMRS)).model
    meas = Measurements(np.degrees(Qc), None, source="<panda 3 SMRs>", targets=Pc)
    return model, meas, Qf, measured(Qf), {"rs": rs, "src": src, "joints": joints, "robot": robot}


def _predicted(model, eta, Q) -> np.ndarray:
    """(M, K, 3) points of every tool block by the model at ``eta``."""
    from casadical.problem import _kinematics

    tools = model.tool_groups
    return np.stack(
        [_kinematics(model, frozenset(t for t in tools if t != g)).positions(eta, Q) for g in tools], axis=1
    )


def _triad_angle_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per pose, the angle (deg) of the best rotation taking triad A (K, 3) onto triad B (Kabsch)."""
    out = np.empty(len(A))
    for m, (a, b) in enumerate(zip(A, B)):
        U, _, Vt = np.linalg.svd((a - a.mean(0)).T @ (b - b.mean(0)))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        out[m] = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    return out


@pytest.mark.parametrize("method", ["two-step", "varpro", "standard", "scipy-lm"])
def test_three_smrs_recover_the_tool_orientation(panda, method):
    from casadical.solvers import calibrate

    model, meas, Qf, Pf, _ = panda
    res = calibrate(model, meas, method)
    assert res.success, res.message
    assert res.n_residuals == 9 * M_CAL  # the rows of all three targets
    P = _predicted(model, res.eta, Qf)
    err = np.linalg.norm(P - Pf, axis=2)
    ang = _triad_angle_deg(P, Pf)
    print(
        f"{method}: fresh error mean {err.mean():.4f} mm, max {err.max():.4f}; orientation mean {ang.mean():.5f}°, max {ang.max():.5f}°"
    )
    assert err.mean() <= 0.02
    assert ang.max() <= 0.005
    nominal = _predicted(model, model.eta_nominal, Qf)
    assert np.linalg.norm(nominal - Pf, axis=2).mean() > 1.0  # the perturbation is seen before calibration


def test_methods_agree_and_match_one_target_fits(panda):
    """All solvers give the same fit; two-step and varpro project the 9 tool translations out."""
    from casadical.solvers import calibrate

    model, meas, _, _, _ = panda
    a, b = calibrate(model, meas, "two-step"), calibrate(model, meas, "varpro")
    np.testing.assert_allclose(b.eta, a.eta, atol=1e-6)
    assert {"tool1.tx", "tool2.ty", "tool3.tz"} <= set(a.names)


def test_target_count_must_match_the_tool_blocks(panda):
    from casadical.solvers import calibrate

    model, meas, _, _, _ = panda
    two = Measurements(meas.q, None, source="two.csv", targets=meas.targets[:, :2])
    with pytest.raises(DataError, match=r"two.csv: the data has 2 targets .* 3 tool blocks .*x1,y1,z1 \.\. x3"):
        calibrate(model, two, "two-step")
    four = Measurements(meas.q, None, source="four.csv", targets=np.concatenate([meas.targets] * 2, axis=1)[:, :4])
    with pytest.raises(DataError, match=r"four.csv: the data has 4 targets .* 3 tool blocks .*--tool X,Y,Z once"):
        calibrate(model, four, "two-step")
    one = Measurements(meas.q, meas.targets[:, 0], source="one.csv")
    with pytest.raises(DataError, match=r"one.csv: the data has 1 target .* x1,y1,z1 \.\. x3,y3,z3"):
        calibrate(model, one, "two-step")


def test_missing_targets_are_left_out(panda):
    """A target missing in some poses (NaN cells) drops only its rows."""
    from casadical.solvers import calibrate

    model, meas, Qf, Pf, _ = panda
    t = meas.targets.copy()
    t[::4, 1] = np.nan
    t[1::4, 0] = np.nan
    res = calibrate(model, Measurements(meas.q, None, source="holes", targets=t), "varpro")
    assert res.success and res.n_residuals == 3 * int(np.isfinite(t[:, :, 0]).sum())
    assert np.linalg.norm(_predicted(model, res.eta, Qf) - Pf, axis=2).mean() <= 0.03


def test_export_urdf_has_one_calibrated_tool_frame_per_target(panda, tmp_path):
    """export-urdf writes calibrated_tool_1..3; Pinocchio on the exported URDF finds the SMRs."""
    from casadical.solvers import calibrate
    from casadical.urdf import export_urdf

    model, meas, Qf, Pf, info = panda
    res = calibrate(model, meas, "varpro")
    path = tmp_path / "calibrated.urdf"
    path.write_text(export_urdf(info["src"], model, res.eta, info["robot"].base, info["robot"].tip))
    text = path.read_text()
    assert "calibrated_tool_3_joint" in text and 'name="calibrated_tool"' not in text
    fk = info["rs"].PinFK(path, info["joints"])
    P = np.stack([fk.points(Qf, "measurement_frame", f"calibrated_tool_{k}", (0.0, 0.0, 0.0)) for k in (1, 2, 3)], 1)
    assert np.linalg.norm(P - Pf, axis=2).mean() <= 0.02


# ------------------------------------------------------------------------------------------- data forms


def _write(tmp_path, name, text) -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text).lstrip())
    return p


def test_wide_and_long_forms_agree(tmp_path):
    wide = _write(
        tmp_path,
        "wide.csv",
        """
        pose,q1,q2,x,y,z,x2,y2,z2
        1,0,0,1,2,3,4,5,6
        2,10,0,1.5,2,3,,,
        3,10,5,,,,4,5.5,6
        """,
    )
    long = _write(
        tmp_path,
        "long.csv",
        """
        pose,target,q1,q2,x,y,z
        1,1,0,0,1,2,3
        1,2,0,0,4,5,6
        2,1,10,0,1.5,2,3
        3,2,10,5,4,5.5,6
        """,
    )
    a, b = load_measurements(wide), load_measurements(long)
    for m in (a, b):
        assert m.p is None and m.n_targets == 2 and m.target_labels == [1, 2]
        np.testing.assert_array_equal(m.pose, [1, 2, 3])
    np.testing.assert_array_equal(a.targets, b.targets)
    np.testing.assert_array_equal(a.q, b.q)
    assert np.isnan(a.targets[1, 1]).all() and np.isnan(a.targets[2, 0]).all()
    t2 = a.target(1)
    np.testing.assert_array_equal(t2.pose, [1, 3])
    np.testing.assert_array_equal(t2.p, [[4, 5, 6], [4, 5.5, 6]])
    x1 = _write(tmp_path, "x1.csv", "q1,q2,x1,y1,z1,x2,y2,z2\n0,0,1,2,3,4,5,6\n")
    assert load_measurements(x1).n_targets == 2


def test_one_target_in_the_wide_form_is_the_plain_path(tmp_path):
    m = load_measurements(_write(tmp_path, "w1.csv", "q1,q2,x1,y1,z1\n0,0,1,2,3\n5,0,1,2,4\n"))
    assert m.targets is None and m.n_targets == 1
    np.testing.assert_array_equal(m.p, [[1, 2, 3], [1, 2, 4]])


def test_long_form_with_named_targets_keeps_their_order(tmp_path):
    m = load_measurements(
        _write(tmp_path, "named.csv", "pose,target,q1,x,y,z\n1,tip,0,1,2,3\n1,rear,0,4,5,6\n2,rear,9,4,5,7\n")
    )
    assert m.target_labels == ["tip", "rear"]
    assert np.isnan(m.targets[1, 0]).all()


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("partial.csv", "q1,x1,y1,z1,x2,y2,z2\n0,1,2,3,4,,6\n", r"partial.csv: row 2, column 'y2': empty cell"),
        ("gap.csv", "q1,x1,y1,z1,x3,y3,z3\n0,1,2,3,4,5,6\n", r"gap.csv: row 1: target 2: missing column"),
        (
            "triple.csv",
            "q1,x1,y1,z1,x2,y2\n0,1,2,3,4,5\n",
            r"triple.csv: row 1: target 2: missing column\(s\) \['z2'\]",
        ),
        ("both.csv", "q1,x,y,z,x1,y1,z1\n0,1,2,3,4,5,6\n", r"both.csv: row 1: both x,y,z and x1,y1,z1"),
        ("none.csv", "q1,x1,y1,z1,x2,y2,z2\n0,1,2,3,4,5,6\n1,,,,,,\n", r"none.csv: row 3: no target measured"),
        ("text.csv", "q1,x1,y1,z1,x2,y2,z2\n0,1,2,3,4,abc,6\n", r"text.csv: row 2, column 'y2': 'abc' is not a number"),
        ("nopose.csv", "target,q1,x,y,z\n1,0,1,2,3\n", r"nopose.csv: row 1: a 'target' column needs a 'pose' column"),
        (
            "twice.csv",
            "pose,target,q1,x,y,z\n1,1,0,1,2,3\n1,1,0,1,2,3\n",
            r"twice.csv: row 3, column 'target': target 1 of pose 1 is given twice \(also row 2\)",
        ),
        (
            "moved.csv",
            "pose,target,q1,x,y,z\n1,1,0,1,2,3\n1,2,0.5,1,2,3\n",
            r"moved.csv: row 3, column 'q1': pose 1 has other joint values than in row 2",
        ),
        ("longempty.csv", "pose,target,q1,x,y,z\n1,1,0,1,2,3\n1,2,0,1,,3\n", r"longempty.csv: row 3, column 'y'"),
        (
            "rot.csv",
            "q1,x1,y1,z1,x2,y2,z2," + ",".join(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)) + "\n"
            "0,1,2,3,4,5,6,1,0,0,0,1,0,0,0,1\n",
            r"rot.csv: row 1: rotations r11..r33 with several targets are not supported",
        ),
    ],
)
def test_bad_target_files_name_file_row_and_column(tmp_path, name, text, match):
    with pytest.raises(DataError, match=match):
        load_measurements(_write(tmp_path, name, text))


def test_example_file_calibrates_end_to_end(tmp_path):
    """docs/setups/targets.md's example: the CLI on problems/setups/ (outputs per target)."""
    import pandas as pd

    from casadical.cli import main

    data = REPO / "problems" / "setups"
    out = tmp_path / "out"
    rc = main(
        [
            "calibrate",
            str(data / "targets_model.txt"),
            str(data / "targets_wide.csv"),
            "--validate",
            str(data / "targets_long.csv"),
            "--method",
            "two-step",
            "varpro",
            "--out",
            str(out),
            "-q",
        ]
    )
    assert rc == 0
    r = pd.read_csv(out / "residuals.csv")
    assert set(r["target"]) == {1, 2, 3} and set(r["set"]) == {"calibration", "validation"}
    assert r["error_mm"].mean() < 0.05
    assert "targets per pose" in (out / "report.md").read_text()
    summary = pd.read_csv(out / "summary.csv")
    assert (summary["n_poses"] == 30).all() and (summary["n_rows"] == 3 * (30 + 24 + 30)).all()
    params = pd.read_csv(out / "parameters.csv")
    assert {"tool1.tx", "tool3.tz"} <= set(params["name"])
    assert "block tool3" in (out / "model_two-step.txt").read_text()


@pytest.fixture(scope="module")
def example():
    from casadical import load_model

    data = REPO / "problems" / "setups"
    model = load_model(data / "targets_model.txt")
    return model, load_measurements(data / "targets_wide.csv", model)


@pytest.mark.parametrize("method", ["two-step", "varpro", "standard", "scipy-lm"])
def test_sigma_weights_every_target(example, method):
    """One σ for all rows: the same estimate, the cost in σ units over every target's rows (dense rows,
    never the Gram kernels, which know the main rows only)."""
    from casadical.solvers import calibrate

    model, meas = example
    a, b = calibrate(model, meas, method), calibrate(model, meas, method, sigma_pos=0.01)
    assert a.success and b.success
    np.testing.assert_allclose(b.eta, a.eta, atol=1e-6)
    assert b.cost == pytest.approx(a.cost / 0.01**2, rel=1e-6)


def test_ipopt_and_robust_losses_refuse_targets_clearly(example):
    from casadical.solvers import calibrate

    model, meas = example
    with pytest.raises(ValueError, match="ipopt takes tool positions and poses only, not measurement setups"):
        calibrate(model, meas, "ipopt")
    with pytest.raises(ValueError, match=r"robust losses \(--loss\) are not available with measurement setups"):
        calibrate(model, meas, "two-step", loss="huber")


def test_only_one_point_files_take_the_fast_reader(tmp_path):
    from casadical.data import _several_targets

    assert not _several_targets(_write(tmp_path, "plain.csv", "pose,q1,x,y,z\n1,0,1,2,3\n"))
    assert _several_targets(_write(tmp_path, "wide.csv", "pose,q1,x,y,z,x2,y2,z2\n1,0,1,2,3,4,5,6\n"))
    assert _several_targets(_write(tmp_path, "long.csv", "pose,target,q1,x,y,z\n1,1,0,1,2,3\n"))


def test_fk_gives_each_targets_table(example, tmp_path):
    import pandas as pd

    from casadical.cli import main

    data = REPO / "problems" / "setups"
    out = tmp_path / "cal"
    assert (
        main(
            [
                "calibrate",
                str(data / "targets_model.txt"),
                str(data / "targets_wide.csv"),
                "--out",
                str(out),
                "-q",
                "--no-figures",
            ]
        )
        == 0
    )
    assert main(["fk", str(out / "model.txt"), str(data / "targets_long.csv"), "--out", str(tmp_path / "fk.csv")]) == 0
    fk = pd.read_csv(tmp_path / "fk.csv")
    assert list(fk["target"].unique()) == [1, 2, 3] and len(fk) == 36
    assert fk["error_mm"].mean() < 0.05  # validation poses: noise 0.01 mm per axis


def test_identifiability_and_design_see_every_target(tmp_path, capsys):
    from casadical.cli import main

    data = REPO / "problems" / "setups"
    model, wide = str(data / "targets_model.txt"), str(data / "targets_wide.csv")
    assert main(["identifiability", model, wide]) == 0
    out = capsys.readouterr().out
    assert "30 poses, 270 position equations, 37 parameters" in out and "37 of 37" in out
    assert main(["design", model, wide, "-k", "12", "--out", str(tmp_path / "d.csv")]) == 0
    assert "chose 12 of 30 candidate poses" in capsys.readouterr().out


def test_write_measurements_round_trips_the_wide_form(example, tmp_path):
    from casadical.data import write_measurements

    _, meas = example
    write_measurements(meas, tmp_path / "again.csv")
    again = load_measurements(tmp_path / "again.csv")
    np.testing.assert_allclose(again.targets, meas.targets, equal_nan=True)
    np.testing.assert_array_equal(again.pose, meas.pose)
    sub = meas.subset(np.arange(5))
    assert sub.targets.shape == (5, 3, 3) and sub.target_labels == [1, 2, 3]


def test_compensate_takes_one_tool_block(tmp_path, capsys):
    """compensate of a model with one tool block per target: --tool-block K chooses the tool point."""
    import pandas as pd

    from casadical.cli import main

    data = REPO / "problems" / "setups"
    model = str(data / "targets_model.txt")
    cal = tmp_path / "cal"
    assert main(["calibrate", model, str(data / "targets_wide.csv"), "--out", str(cal), "-q", "--no-figures"]) == 0
    assert main(["fk", str(cal / "model.txt"), str(data / "targets_long.csv"), "--out", str(tmp_path / "fk.csv")]) == 0
    fk = pd.read_csv(tmp_path / "fk.csv")
    fk = fk[fk["target"] == 2]
    pd.DataFrame({"pose": fk["pose"], "x": fk["x_pred_mm"], "y": fk["y_pred_mm"], "z": fk["z_pred_mm"]}).to_csv(
        tmp_path / "targets.csv", index=False
    )
    args = ["compensate", str(cal / "model.txt"), str(tmp_path / "targets.csv"), "--nominal", model, "--no-figures"]
    assert main([*args, "--out", str(tmp_path / "c0")]) == 1
    assert "choose the tool point of the targets with --tool-block K (1..3)" in capsys.readouterr().err
    assert main([*args, "--tool-block", "2", "--out", str(tmp_path / "c2")]) == 0
    out = pd.read_csv(tmp_path / "c2" / "compensated.csv")
    assert (out["status"] == "ok").all() and out["error_after_mm"].max() < 1e-6
    assert out["sigma_pred_mm"].notna().all()  # the covariance of tool 2's chain

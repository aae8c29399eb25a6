"""``casadical info`` and ``casadical fk``."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from casadical.cli import main
from casadical.cli.basic import fk_table, info_table
from casadical.data import load_measurements
from casadical.kinematics import Kinematics

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
PUMA_MODEL = PROBLEMS / "puma560" / "model.txt"
PUMA_CAL = PROBLEMS / "puma560" / "calibration.csv"


@pytest.mark.parametrize("robot", ["puma560", "gmf_sr110"])
def test_info_thesis_robots(capsys, robot):
    path = PROBLEMS / robot / "model.txt"
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"model: {path}" in out
    assert "identified parameters: 27 (N_R = 12 rotational, N_T = 15 translational)" in out
    assert "joints: 6 (6 revolute, 0 prismatic)" in out
    assert "= 27: 27 parameters usable with position measurements, which matches it" in out
    assert "from this data" not in out  # info has no data
    assert "orientation no" in out
    for name in ("j1.rx", "j4.ty", "tool.tz", "q6"):
        assert re.search(rf"^\s*{re.escape(name)}\s", out, re.M), name


def test_info_arm7(capsys):
    assert main(["info", str(PROBLEMS / "arm7" / "model.txt")]) == 0
    out = capsys.readouterr().out
    assert "identified parameters: 31 (N_R = 14 rotational, N_T = 17 translational)" in out
    assert "joints: 7 (7 revolute, 0 prismatic)" in out


def test_info_tool_rotation_note(tmp_path, capsys):
    path = tmp_path / "m.txt"
    path.write_text("n,n,n,a,a,a\nr,a,k,z\n0\nt,c,i,x\n100\nr,c,i,x\n0\n")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "identified parameters: 2 (N_R = 1 rotational, N_T = 1 translational)" in out
    assert "note: tool rotations ['tool.rx'] cannot be identified from positions" in out


def test_info_table_columns(puma_model):
    df = info_table(puma_model)
    assert list(df.columns) == ["name", "group", "role", "kind", "axis", "unit", "nominal", "line", "meaning"]
    row = df.set_index("name").loc["j5.ty"]
    assert (row["role"], row["unit"], row["nominal"]) == ("identified", "mm", -433.0)
    assert (df["role"] == "identified").sum() == 27
    assert (df["role"] == "joint").sum() == 6


def test_fk_writes_csv_and_mean_error(tmp_path, capsys, puma_model):
    out_csv = tmp_path / "fk.csv"
    assert main(["fk", str(PUMA_MODEL), str(PUMA_CAL), "--out", str(out_csv)]) == 0
    cap = capsys.readouterr()
    df = pd.read_csv(out_csv)
    for col in (
        "pose",
        "q1_deg",
        "q6_deg",
        "x_pred_mm",
        "y_pred_mm",
        "z_pred_mm",
        "dx_mm",
        "dy_mm",
        "dz_mm",
        "error_mm",
    ):
        assert col in df.columns, col
    assert len(df) == 24
    assert df["pose"].tolist() == list(range(1, 25))
    # the table agrees with the library
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meas = load_measurements(PUMA_CAL, puma_model)
    P = Kinematics(puma_model).positions(puma_model.eta_nominal, meas.q_internal(puma_model))
    np.testing.assert_allclose(df[["x_pred_mm", "y_pred_mm", "z_pred_mm"]].to_numpy(), P, atol=1e-5)
    np.testing.assert_allclose(df["error_mm"].to_numpy(), np.linalg.norm(meas.p - P, axis=1), atol=1e-5)
    assert df["error_mm"].between(10, 40).all()
    # the mean error is printed
    m = re.search(
        r"position error over 24 poses: mean ([0-9.]+) mm, rms ([0-9.]+) mm, max ([0-9.]+) mm \(pose (\d+)\)", cap.out
    )
    assert m, cap.out[-400:]
    assert float(m.group(1)) == pytest.approx(df["error_mm"].mean(), abs=1e-4)
    assert float(m.group(3)) == pytest.approx(df["error_mm"].max(), abs=1e-4)
    assert int(m.group(4)) == int(df["pose"][df["error_mm"].idxmax()])
    assert f"wrote {out_csv}" in cap.out
    # the model does not use orientation data (first line n,n,n): its rotations draw no warning
    assert "non-orthonormal" not in cap.err


def test_fk_without_positions(tmp_path, capsys):
    data = tmp_path / "cand.csv"
    data.write_text("q1,q2,q3,q4,q5,q6\n0,0,0,0,0,0\n10,20,30,40,50,60\n")
    assert main(["fk", str(PUMA_MODEL), str(data)]) == 0
    out = capsys.readouterr().out
    assert "x_pred_mm" in out and "error_mm" not in out and "position error" not in out


def test_fk_table_matches_positions(puma_model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meas = load_measurements(PUMA_CAL, puma_model).subset([0, 1])
    eta = puma_model.eta_nominal.copy()
    eta[puma_model.names.index("tool.tz")] += 10.0
    df = fk_table(puma_model, meas, eta)
    P = Kinematics(puma_model).positions(eta, meas.q_internal(puma_model))
    np.testing.assert_allclose(df[["x_pred_mm", "y_pred_mm", "z_pred_mm"]].to_numpy(), P, atol=1e-9)


def test_bad_model_gives_exit_code_1(tmp_path, capsys):
    bad = tmp_path / "bad_model.txt"
    bad.write_text("n,n,n,a,a,a\nr,c,i,w\n0\nr,a,k,z\n0\n")
    assert main(["info", str(bad)]) == 1
    cap = capsys.readouterr()
    assert f"{bad}:2: unknown axis" in cap.err
    assert cap.err.startswith("casadical info: error:")
    assert main(["fk", str(bad), str(PUMA_CAL)]) == 1
    assert f"casadical fk: error: {bad}:2:" in capsys.readouterr().err


def test_missing_model_gives_exit_code_1(tmp_path, capsys):
    missing = tmp_path / "missing.txt"
    assert main(["info", str(missing)]) == 1
    assert f"{missing}: model file not found" in capsys.readouterr().err


def test_bad_data_gives_exit_code_1(tmp_path, capsys):
    data = tmp_path / "five.csv"
    data.write_text("q1,q2,q3,q4,q5,x,y,z\n0,0,0,0,0,1,2,3\n")
    assert main(["fk", str(PUMA_MODEL), str(data)]) == 1
    err = capsys.readouterr().err
    assert f"{data}: row 1: the file has 5 joint columns" in err


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "info" in capsys.readouterr().out


@pytest.mark.parametrize("labels", ["int", "text"])
def test_fk_in_chunks_equals_one_table(tmp_path, capsys, monkeypatch, puma_model, labels):
    """fk computes, prints and writes in chunks: the same text and CSV as one whole-table pass
    (pandas to_string / to_csv of fk_table), here with chunks of 97 poses, integer or text pose
    labels of varying width and columns of both signs."""
    import casadical.cli.basic as basic
    from casadical import simulate_measurements
    from casadical.data import write_measurements

    meas = simulate_measurements(puma_model, 1000, seed=2, noise_mm=0.05, noise="gaussian")
    if labels == "text":
        meas.pose = np.array([f"p{i:0{1 + i % 4}d}" for i in range(meas.M)])
    data = tmp_path / "d.csv"
    write_measurements(meas, data)
    out_csv = tmp_path / "fk.csv"
    monkeypatch.setattr(basic, "FK_CHUNK", 97)
    assert main(["fk", str(PUMA_MODEL), str(data), "--out", str(out_csv)]) == 0
    got = capsys.readouterr().out
    loaded = load_measurements(data, puma_model, require_positions=False)
    df = fk_table(puma_model, loaded)
    cols = ["pose"] + [c for c in df.columns if c.endswith("_pred_mm") or c.startswith("d") or c == "error_mm"]
    table = df[cols].to_string(index=False, float_format=lambda v: f"{v:.4f}")
    assert table in got
    assert got.split(table)[0] == f"wrote {out_csv}\n"
    ref = tmp_path / "ref.csv"
    df.to_csv(ref, index=False, float_format="%.6f")
    assert out_csv.read_bytes() == ref.read_bytes()
    # fk_table itself does not depend on the chunk size
    monkeypatch.setattr(basic, "FK_CHUNK", 1 << 16)
    pd.testing.assert_frame_equal(fk_table(puma_model, loaded), df)


@pytest.mark.parametrize("args, rc", [(["info", "puma560"], 0), (["info", "no/such/model.txt"], 1)])
def test_console_main_fast_exit_keeps_output_atexit_and_status(args, rc):
    """The command's entry point ends with os._exit after main: output flushed, atexit handlers run, same status."""
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    code = (
        "import atexit, sys; atexit.register(lambda: print('atexit ran')); "
        "sys.argv = ['casadical'] + sys.argv[1:]; from casadical.cli import console_main; console_main()"
    )
    env = dict(os.environ, PYTHONPATH=str(repo))
    p = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=120)
    direct = subprocess.run(
        [sys.executable, "-m", "casadical", *args], env=env, capture_output=True, text=True, timeout=120, cwd=repo
    )
    assert p.returncode == direct.returncode == rc, p.stderr
    assert p.stdout.endswith("atexit ran\n")
    assert p.stdout[: -len("atexit ran\n")] == direct.stdout and p.stderr == direct.stderr


def _model_commands():
    """Every subcommand with a positional MODEL argument."""
    from casadical.cli import build_parser

    sub = build_parser().get_default("_subparsers")
    return {
        name: p
        for name, p in sub.choices.items()
        if any(a.dest == "model" and not a.option_strings for a in p._actions)
    }


def test_every_model_argument_takes_a_builtin_name():
    from casadical.cli import model_argument

    cmds = _model_commands()
    # the commands of the README that read a model all share the one resolver
    assert {"info", "fk", "calibrate", "export-c", "identifiability", "design", "export-urdf"} <= set(cmds)
    for name, p in cmds.items():
        a = next(a for a in p._actions if a.dest == "model" and not a.option_strings)
        assert a.type is model_argument, name
        assert "built-in" in a.help, name
    assert Path(model_argument("puma560")).samefile(PUMA_MODEL)


def test_fk_and_identifiability_take_puma560_by_name(capsys):
    assert main(["fk", "puma560", str(PUMA_CAL)]) == 0
    by_name = capsys.readouterr().out
    assert main(["fk", str(PUMA_MODEL), str(PUMA_CAL)]) == 0
    by_path = capsys.readouterr().out
    assert by_name.split("\n", 1)[1] == by_path.split("\n", 1)[1]  # the same table, the first line names the file
    assert "position error over 24 poses" in by_name
    assert main(["identifiability", "puma560", str(PUMA_CAL)]) == 0
    assert "rank of the column-normalised J" in capsys.readouterr().out


def test_unknown_model_name_is_an_error_listing_the_builtins(capsys):
    assert main(["fk", "puma56", str(PUMA_CAL)]) == 1  # as a missing file
    err = capsys.readouterr().err
    assert err.startswith("casadical fk: error: puma56: no such model file, and not a built-in problem")
    assert "puma560" in err and "gmf_sr110" in err and len(err.splitlines()) == 1
    assert main(["--json", "identifiability", "puma56", str(PUMA_CAL)]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit_code"] == 1 and doc["command"] == "identifiability" and "not a built-in" in doc["error"]


def test_an_existing_file_wins_over_a_builtin_name(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    Path("puma560").write_text((PROBLEMS / "arm7" / "model.txt").read_text())
    assert main(["info", "puma560"]) == 0
    assert "joints: 7" in capsys.readouterr().out


def test_design_writes_its_default_file_as_the_help_says(tmp_path, monkeypatch, capsys):
    from casadical.cli import build_parser
    from casadical.cli.analysis import DESIGN_OUT

    assert DESIGN_OUT == "casadical_out/design/poses.csv"
    sub = build_parser().get_default("_subparsers")
    assert DESIGN_OUT in " ".join(sub.choices["design"].format_help().split())
    top = " ".join(build_parser().format_help().split())
    assert "design to casadical_out/design/poses.csv" in top
    monkeypatch.chdir(tmp_path)
    assert main(["design", "puma560", str(PROBLEMS / "puma560" / "validation.csv"), "-k", "99"]) == 1
    assert not (tmp_path / "casadical_out").exists()  # a failed design leaves no folder behind
    assert main(["design", "puma560", str(PROBLEMS / "puma560" / "validation.csv"), "-k", "12"]) == 0
    assert f"wrote {DESIGN_OUT}" in capsys.readouterr().out
    rows = (tmp_path / DESIGN_OUT).read_text().splitlines()
    assert len(rows) == 13 and rows[0] == (PROBLEMS / "puma560" / "validation.csv").read_text().splitlines()[0]


from test_model import V2_EXAMPLE  # noqa: E402  (one example of each v2 extension, shared)


def test_info_shows_the_v2_extensions_and_what_names_mean(tmp_path, capsys):
    from casadical.model import parse_model

    path = tmp_path / "v2.txt"
    path.write_text(V2_EXAMPLE)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "base block: 2 elements (base.tx, base.rz)" in out
    assert "tool blocks: tool1, tool2 (several tool points: the solvers use one so far" in out
    assert "joint limits: q1 [-170, 170] deg; q2 [0, inf] mm" in out
    assert "priors (σ, file units): base.tx 2, j2.tx 0.5" in out
    assert "old names still accepted (--fixed, parameters.csv): j1.tx = base.tx, j1.rz = base.rz" in out
    assert "identified translation along x in tool block 2" in out
    df = info_table(parse_model(V2_EXAMPLE, "<v2>"))
    assert list(df.columns)[-4:] == ["lower", "upper", "sigma", "meaning"]
    assert df.set_index("name").loc["q2", "upper"] == np.inf
    assert main(["info", str(PUMA_MODEL)]) == 0
    assert "known rotation about y before joint 4" in capsys.readouterr().out  # j4.kry explained

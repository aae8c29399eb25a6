"""DH tables in and out, checked against an independent DH implementation written here."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from casadical.dh import DHError, export_dh, import_dh, read_dh_table
from casadical.kinematics import Kinematics
from casadical.model import load_model

REPO = Path(__file__).resolve().parents[1]

# PUMA 560, standard DH (Corke, "A simple and systematic approach to assigning Denavit-Hartenberg
# parameters", IEEE T-RO 2007, and the Robotics Toolbox's mdl_puma560): a, alpha, d, theta offset
PUMA_STANDARD = """a_mm,alpha_deg,d_mm,theta_offset_deg,type
0,90,0,0,revolute
431.8,0,0,0,revolute
20.32,-90,150.05,0,revolute
0,90,431.8,0,revolute
0,-90,0,0,revolute
0,0,0,0,revolute
"""
# PUMA 560, modified DH (Craig, Introduction to Robotics, 3rd ed., table 3.4): alpha_{i-1}, a_{i-1}, d_i, theta_i
PUMA_MODIFIED = """a_mm,alpha_deg,d_mm,theta_offset_deg,type
0,0,0,0,revolute
0,-90,0,0,revolute
431.8,0,149.09,0,revolute
20.32,-90,433.07,0,revolute
0,90,0,0,revolute
0,-90,0,0,revolute
"""


def ref_standard(table: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Textbook standard DH: A_i = [[cθ, −sθcα, sθsα, a cθ], [sθ, cθcα, −cθsα, a sθ], [0, sα, cα, d], [0, 0, 0, 1]]."""
    T = np.eye(4)
    for (a, alpha, d, th0), qi in zip(table, q):
        th, al = th0 + qi, alpha
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1.0]]
        )
    return T


def ref_modified(table: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Craig's modified DH: [[cθ, −sθ, 0, a], [sθcα, cθcα, −sα, −sα d], [sθsα, cθsα, cα, cα d], [0, 0, 0, 1]]."""
    T = np.eye(4)
    for (a, alpha, d, th0), qi in zip(table, q):
        th = th0 + qi
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(alpha), math.sin(alpha)
        T = T @ np.array(
            [[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1.0]]
        )
    return T


def _table(text: str) -> np.ndarray:
    df = pd.read_csv(__import__("io").StringIO(text))
    return np.column_stack([df.a_mm, np.radians(df.alpha_deg), df.d_mm, np.radians(df.theta_offset_deg)])


@pytest.fixture
def puma_tables(tmp_path):
    s, m = tmp_path / "puma_std.csv", tmp_path / "puma_mod.csv"
    s.write_text(PUMA_STANDARD)
    m.write_text(PUMA_MODIFIED)
    return s, m


@pytest.mark.parametrize("conv", ["standard", "modified"])
@pytest.mark.parametrize("identify", ["dh", "joint-offsets"])
def test_puma560_table_fk_matches_independent_dh(puma_tables, conv, identify):
    path = puma_tables[0] if conv == "standard" else puma_tables[1]
    ref = ref_standard if conv == "standard" else ref_modified
    im = import_dh(path, conv, (0.0, 0.0, 56.25), identify, "pose")
    m = im.model
    Q = np.random.default_rng(0).uniform(-math.pi, math.pi, (500, 6))
    T = Kinematics(m).fk_batch(m.eta_nominal, Q)
    tab = _table(PUMA_STANDARD if conv == "standard" else PUMA_MODIFIED)
    tool = np.eye(4)
    tool[2, 3] = 56.25
    R = np.array([ref(tab, q) @ tool for q in Q])
    err = np.abs(T - R).max()
    print(f"PUMA 560 {conv} DH: max FK difference to the textbook formula {err:.3g} mm")
    assert err < 1e-9


def test_identified_counts_and_hayati_beta(puma_tables):
    im = import_dh(puma_tables[0], "standard", (10, 0, 56.25), "dh", "position")
    assert im.model.n_params == 4 * 6 + 3  # thesis count with positions (tool point off the last axis)
    assert import_dh(puma_tables[0], "standard", (0, 0, 56.25), "dh", "position").model.n_params == 4 * 6 + 1
    assert any("Hayati beta (axes 2 and 3 parallel)" in n for n in im.notes)
    im = import_dh(puma_tables[0], "standard", (0, 0, 56.25), "dh", "pose")
    assert im.model.n_params == 4 * 6 + 6
    im = import_dh(puma_tables[1], "modified", (0, 0, 56.25), "dh", "pose")
    assert im.model.n_params == 4 * 6 + 6


@pytest.mark.parametrize("conv", ["standard", "modified"])
def test_export_dh_round_trip(puma_tables, conv, tmp_path):
    src = puma_tables[0] if conv == "standard" else puma_tables[1]
    im = import_dh(src, conv, (10.0, -5.0, 56.25), "dh", "pose")
    m = im.model
    table, frames = export_dh(m, None, conv, 6)
    t, f = tmp_path / "t.csv", tmp_path / "t_frames.csv"
    table.to_csv(t, index=False, float_format="%.17g")
    frames.to_csv(f, index=False, float_format="%.17g")
    back = import_dh(t, conv, None, "dh", "pose", frames=f).model
    Q = np.random.default_rng(1).uniform(-math.pi, math.pi, (200, 6))
    a = Kinematics(m).fk_batch(m.eta_nominal, Q)
    b = Kinematics(back).fk_batch(back.eta_nominal, Q)
    assert np.abs(a - b).max() < 1e-9
    # a model from another source (the thesis's PUMA, B.1 format, no base block) exports too
    puma = load_model(REPO / "problems" / "puma560" / "model.txt")
    tab, fr = export_dh(puma, None, conv, 0)
    assert len(tab) == 6 and list(fr.frame) == ["base", "tool"]


def test_nearly_parallel_axes_are_an_error_naming_the_joint(puma_tables):
    im = import_dh(puma_tables[0], "standard", (0, 0, 56.25), "dh", "position")
    m = im.model
    eta = m.eta_nominal.copy()
    beta = [i for i, e in enumerate(m.parameters) if e.axis == "Y" and e.kind == "R" and e.group == "j3"]
    assert beta, m.names
    eta[beta[0]] = math.radians(0.01)  # calibrated tilt between the parallel axes 2 and 3
    with pytest.raises(
        DHError,
        match=r"joint 3 \(q3\) cannot be written as DH: its axis is 0.01° from parallel "
        r"to the axis of joint 2",
    ):
        export_dh(m, eta, "standard", 6)


def test_bad_tables(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("a_mm,alpha_deg,d_mm,type\n0,90,0,revolute\n")
    with pytest.raises(DHError, match=r"bad.csv:1: missing column\(s\) \['theta_offset_deg'\]"):
        read_dh_table(p)
    p.write_text("a_mm,alpha_deg,d_mm,theta_offset_deg,type\n0,90,0,0,revolute\n0,x,0,0,revolute\n")
    with pytest.raises(DHError, match=r"bad.csv:3, column alpha_deg: 'x' is not a number"):
        read_dh_table(p)
    p.write_text("a_mm,alpha_deg,d_mm,theta_offset_deg,type\n0,90,0,0,spherical\n")
    with pytest.raises(DHError, match=r"bad.csv:2, column type: 'spherical': use revolute or prismatic"):
        read_dh_table(p)


def test_cli_import_calibrate_export_dh(puma_tables, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def cli(*a):
        return subprocess.run(
            [sys.executable, "-m", "casadical", *map(str, a)], capture_output=True, text=True, env=env
        )

    model_txt = tmp_path / "puma_dh.txt"
    r = cli(
        "import-dh",
        puma_tables[0],
        "--convention",
        "standard",
        "--tool",
        "0,0,56.25",
        "--identify",
        "joint-offsets",
        "--out",
        model_txt,
    )
    assert r.returncode == 0, r.stderr
    assert "fixed at their values" in r.stdout
    out = tmp_path / "table.csv"
    r = cli("export-dh", model_txt, "--convention", "modified", "--out", out)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "table_frames.csv").exists()
    assert list(pd.read_csv(out).columns) == ["a_mm", "alpha_deg", "d_mm", "theta_offset_deg", "type"]


# ---------------------------------------------------------------------------
# model file v2 (issue 22) and the command-line edges of issue 24


def _cli(*a):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "casadical", *map(str, a)], capture_output=True, text=True, env=env)


def test_limit_columns_base_block_and_round_trip(tmp_path):
    t = tmp_path / "t.csv"
    t.write_text(
        "a_mm,alpha_deg,d_mm,theta_offset_deg,type,lower,upper\n0,90,300,0,revolute,-170,170\n"
        "400,0,0,0,revolute,,135\n0,0,50,0,prismatic,0,200\n"
    )
    m = import_dh(t, "standard", (0, 0, 80)).model
    assert [e.name for e in m.base_elements] == ["base.tx", "base.ty", "base.tz", "base.rz", "base.ry", "base.rx"]
    np.testing.assert_array_equal(m.joint_limits_file_units, [[-170, 170], [-np.inf, 135], [0, 200]])
    np.testing.assert_allclose(m.joint_limits[:, 0], [math.radians(-170), -np.inf, 0])
    table, _ = export_dh(m, None, "standard", 6)
    assert table["lower"].tolist()[0] == -170 and np.isnan(table["lower"].tolist()[1])
    table.to_csv(tmp_path / "back.csv", index=False, float_format="%.17g")
    np.testing.assert_array_equal(
        import_dh(tmp_path / "back.csv", "standard").model.joint_limits_file_units, m.joint_limits_file_units
    )


@pytest.mark.parametrize("conv", ["standard", "modified"])
def test_frames_with_tool_replaces_the_tool_and_never_adds_a_second(puma_tables, conv, tmp_path):
    """Issue 24: import-dh --frames F --tool P gave the frames' tool plus P (100 mm off). Now the tool point
    P is where the re-imported model's tool is, in the last DH frame, and without --tool the round trip is exact."""
    src = puma_tables[0] if conv == "standard" else puma_tables[1]
    m = import_dh(src, conv, (10.0, -5.0, 56.25)).model
    out = tmp_path / "t.csv"
    r = _cli("export-dh", _write_model(m, tmp_path), "--convention", conv, "--out", out)
    assert r.returncode == 0, r.stderr
    frames = tmp_path / "t_frames.csv"
    Q = np.random.default_rng(2).uniform(-math.pi, math.pi, (50, 6))
    same = import_dh(out, conv, None, frames=frames).model
    np.testing.assert_allclose(
        Kinematics(same).positions(same.eta_nominal, Q), Kinematics(m).positions(m.eta_nominal, Q), atol=1e-9
    )
    tool = pd.read_csv(frames).set_index("frame").loc["tool", ["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    moved = import_dh(out, conv, tool + [0, 0, 100], frames=frames).model
    d = Kinematics(moved).fk_batch(moved.eta_nominal, Q)[:, :3, 3] - Kinematics(m).fk_batch(m.eta_nominal, Q)[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 100.0, atol=1e-9)  # moved by the change, not added
    assert len(moved.tool_groups) == 1
    r = _cli(
        "import-dh",
        out,
        "--convention",
        conv,
        "--frames",
        frames,
        "--tool",
        "-30,45,110",
        "--tool",
        "0,0,10",
        "--out",
        tmp_path / "two.txt",
    )
    assert r.returncode == 0, r.stderr
    two = load_model(tmp_path / "two.txt")
    assert two.tool_groups == ["tool1", "tool2"] and {"tool1.tx", "tool2.tz"} <= set(two.names)
    assert {e.name: e.value for e in two.elements}["tool1.tx"] == -30.0


def _write_model(m, tmp_path):
    from casadical.model import write_model

    p = tmp_path / "m.txt"
    write_model(m, p)
    return p


def test_export_dh_creates_the_output_folder_and_dh_plausibility(tmp_path):
    out = tmp_path / "new" / "deeper" / "t.csv"
    r = _cli("export-dh", REPO / "problems" / "puma560" / "model.txt", "--convention", "standard", "--out", out)
    assert r.returncode == 0, r.stderr
    assert out.is_file() and (out.parent / "t_frames.csv").is_file()
    bad = REPO / "tests" / "bad_inputs" / "files"
    with pytest.raises(DHError, match=r"dh_a_1e300.csv:2, column a_mm: 1e\+300 is not plausible"):
        read_dh_table(bad / "dh_a_1e300.csv")
    with pytest.raises(DHError, match=r"dh_alpha_1e6.csv:2, column alpha_deg: 1e\+06 is not plausible"):
        read_dh_table(bad / "dh_alpha_1e6.csv")


@pytest.mark.parametrize("conv", ["standard", "modified"])
def test_position_only_round_trip_keeps_the_last_frames_orientation(puma_tables, conv, tmp_path):
    """Issue 23 C: the frames file's tool rotation was dropped by a position-only re-import, so the last
    frame came back rotated; it is now a known rotation, and the whole 4×4 FK comes back."""
    src = puma_tables[0] if conv == "standard" else puma_tables[1]
    m = import_dh(src, conv, (10.0, -5.0, 56.25), "dh", "position").model
    table, frames = export_dh(m, None, conv, 6)
    t, f = tmp_path / "t.csv", tmp_path / "t_frames.csv"
    table.to_csv(t, index=False, float_format="%.17g")
    frames.to_csv(f, index=False, float_format="%.17g")
    assert np.abs(frames.loc[1, ["roll_deg", "pitch_deg", "yaw_deg"]].to_numpy(float)).max() > 1.0  # a real test
    back = import_dh(t, conv, None, "dh", "position", frames=f).model
    Q = np.random.default_rng(3).uniform(-math.pi, math.pi, (100, 6))
    np.testing.assert_allclose(
        Kinematics(back).fk_batch(back.eta_nominal, Q), Kinematics(m).fk_batch(m.eta_nominal, Q), atol=1e-9
    )
    assert back.n_params == m.n_params  # the kept rotation is known, not a parameter

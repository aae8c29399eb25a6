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
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d],
                          [0, 0, 0, 1.0]])
    return T


def ref_modified(table: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Craig's modified DH: [[cθ, −sθ, 0, a], [sθcα, cθcα, −sα, −sα d], [sθsα, cθsα, cα, cα d], [0, 0, 0, 1]]."""
    T = np.eye(4)
    for (a, alpha, d, th0), qi in zip(table, q):
        th = th0 + qi
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d],
                          [0, 0, 0, 1.0]])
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
    with pytest.raises(DHError, match=r"joint 3 \(q3\) cannot be written as DH: its axis is 0.01° from parallel "
                                      r"to the axis of joint 2"):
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
        return subprocess.run([sys.executable, "-m", "casadical", *map(str, a)], capture_output=True, text=True,
                              env=env)

    model_txt = tmp_path / "puma_dh.txt"
    r = cli("import-dh", puma_tables[0], "--convention", "standard", "--tool", "0,0,56.25", "--identify",
            "joint-offsets", "--out", model_txt)
    assert r.returncode == 0, r.stderr
    assert "fixed at their values" in r.stdout
    out = tmp_path / "table.csv"
    r = cli("export-dh", model_txt, "--convention", "modified", "--out", out)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "table_frames.csv").exists()
    assert list(pd.read_csv(out).columns) == ["a_mm", "alpha_deg", "d_mm", "theta_offset_deg", "type"]

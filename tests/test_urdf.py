"""URDF import/export against Pinocchio (an independent FK) on example-robot-data's UR5 and Panda.

Pinocchio (``pin``) and ``example-robot-data`` are in the ``test`` extra; the
tests that need them are skipped (with the reason) where they are missing.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import erd_robots

from casadical.data import Measurements, write_measurements
from casadical.kinematics import Kinematics
from casadical.model import load_model
from casadical.urdf import URDFError, export_urdf, find_chain, import_urdf, read_urdf

REPO = Path(__file__).resolve().parents[1]


ROBOTS = erd_robots()
needs_erd = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data (test extra) not installed")
UR5 = (ROBOTS / "ur_description/urdf/ur5_robot.urdf") if ROBOTS else None
PANDA = (ROBOTS / "panda_description/urdf/panda.urdf") if ROBOTS else None


def _pin():
    return pytest.importorskip("pinocchio", reason="pin (Pinocchio, test extra) not installed")


def pin_fk(
    urdf: Path, joints: list[str], Q: np.ndarray, frame_from: str, frame_to: str, tool_mm=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """Poses (M, 4, 4), mm, of ``frame_to`` (with the tool point) in ``frame_from`` by Pinocchio.

    ``Q`` in internal units (rad, mm); Pinocchio takes metres for prismatic joints.
    """
    pin = _pin()
    types = {j.name: j.type for j in read_urdf(urdf).joints.values()}
    pm = pin.buildModelFromUrdf(str(urdf))
    d = pm.createData()
    fa, fb = pm.getFrameId(frame_from), pm.getFrameId(frame_to)
    out = np.zeros((len(Q), 4, 4))
    for n, qrow in enumerate(Q):
        q = pin.neutral(pm)
        for name, v in zip(joints, qrow):
            jm = pm.joints[pm.getJointId(name)]
            if jm.nq == 2:  # continuous joint: (cos, sin)
                q[jm.idx_q], q[jm.idx_q + 1] = math.cos(v), math.sin(v)
            else:
                q[jm.idx_q] = v / 1000.0 if types[name] == "prismatic" else v
        pin.framesForwardKinematics(pm, d, q)
        X = d.oMf[fa].inverse() * d.oMf[fb]
        out[n, :3, :3] = X.rotation
        out[n, :3, 3] = X.rotation @ (np.asarray(tool_mm) / 1000.0) * 1000.0 + X.translation * 1000.0
        out[n, 3, 3] = 1.0
    return out


def moving_joints(urdf: Path, base: str, tip: str) -> list[str]:
    return [j.name for j in find_chain(read_urdf(urdf), base, tip) if j.type != "fixed"]


def random_q(n: int, M: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-math.pi, math.pi, (M, n))


def fk_mismatch(
    urdf: Path, base: str, tip: str, tool, identify: str, measure: str = "position", M: int = 1000
) -> float:
    """max |p_casadical − p_pinocchio| (mm) and rotation entries ×1000 mm, on M random configurations."""
    im = import_urdf(urdf, base, tip, tool, identify, measure)
    m = im.model
    Q = random_q(m.n_joints, M, 1)
    T = Kinematics(m).fk_batch(m.eta_nominal, Q)
    P = pin_fk(urdf, moving_joints(urdf, base, tip), Q, base, tip, tool)
    return float(max(np.abs(T[:, :3, 3] - P[:, :3, 3]).max(), 1000.0 * np.abs(T[:, :3, :3] - P[:, :3, :3]).max()))


# ---------------------------------------------------------------------------
# FK agreement


@needs_erd
@pytest.mark.parametrize(
    "robot,base,tip,tool",
    [("ur5", "base_link", "tool0", (10.0, 20.0, 30.0)), ("panda", "panda_link0", "panda_hand_tcp", (0.0, 0.0, 0.0))],
)
def test_fk_agrees_with_pinocchio_1000_configurations(robot, base, tip, tool):
    urdf = UR5 if robot == "ur5" else PANDA
    err = fk_mismatch(urdf, base, tip, tool, "full", "pose", M=1000)
    print(f"{robot}: max FK difference to Pinocchio over 1000 configurations {err:.3g} mm")
    assert err < 1e-9


@needs_erd
@pytest.mark.parametrize("identify", ["joint-offsets", "dh"])
def test_fk_agrees_for_every_identify_mode(identify):
    assert fk_mismatch(UR5, "base_link", "tool0", (5.0, 0.0, 50.0), identify, M=100) < 1e-9
    assert fk_mismatch(PANDA, "panda_link0", "panda_hand_tcp", (0.0, 0.0, 0.0), identify, M=100) < 1e-9


@needs_erd
def test_prismatic_finger_chain_agrees():
    assert fk_mismatch(PANDA, "panda_link0", "panda_leftfinger", (0.0, 0.0, 20.0), "full", M=100) < 1e-9


@needs_erd
def test_identified_counts_match_the_thesis_count():
    # 4R + 2P + 6 with poses, + 3 with positions (the tool point off the last axis)
    assert import_urdf(UR5, "base_link", "tool0", (10, 20, 30)).model.n_params == 4 * 6 + 3
    assert import_urdf(UR5, "base_link", "tool0", (10, 20, 30), measure="pose").model.n_params == 4 * 6 + 6
    assert import_urdf(PANDA, "panda_link0", "panda_hand_tcp", (30, 0, 0), "dh").model.n_params == 4 * 7 + 3
    im = import_urdf(UR5, "base_link", "tool0", (10, 20, 30), "joint-offsets")
    # the base absorbs the first offset; the tool point absorbs the last (positions only)
    assert len(im.reduction.fixed) == 2 and im.model.n_params == 6 + 4 + 3


# ---------------------------------------------------------------------------
# a synthetic URDF: arbitrary and negative axes, continuous and prismatic joints, fixed joints, comments

SYNTH = """<?xml version="1.0"?>
<!-- a comment before the root element -->
<robot name="synth">
  <!-- links -->
  <link name="world"/>
  <link name="base"><inertial><mass value="1.0"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <link name="l1"/>
  <link name="l1b"/>
  <link name="l2"><visual><origin xyz="0 0 0.1" rpy="0 0 0"/><geometry><mesh filename="package://x/l2.stl"/></geometry></visual></link>
  <link name="l3"/>
  <link name="l4"/>
  <link name="tip"/>
  <joint name="world_fixed" type="fixed"><parent link="world"/><child link="base"/><origin xyz="0.1 0 0.02" rpy="0 0 0.3"/></joint>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.3" rpy="0.1 -0.2 0.3"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="f1" type="fixed"><parent link="l1"/><child link="l1b"/><origin xyz="0.05 0.01 0" rpy="0 1.5707963267948966 0"/></joint>
  <joint name="j2" type="continuous">
    <parent link="l1b"/><child link="l2"/>
    <origin xyz="0.02 0.4 -0.01" rpy="0.3 0.2 -0.1"/>
    <axis xyz="0.6 0 0.8"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="l3"/>
    <origin xyz="0.1 0 0.2"/>
    <axis xyz="1 1 1"/>
    <limit lower="0" upper="0.3" effort="1" velocity="1"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="l3"/><child link="l4"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="ftip" type="fixed"><parent link="l4"/><child link="tip"/><origin xyz="0 0 0.12" rpy="0 0 0.7"/></joint>
</robot>
<!-- a comment after it -->
"""


@pytest.fixture
def synth(tmp_path) -> Path:
    p = tmp_path / "synth.urdf"
    p.write_text(SYNTH)
    return p


@pytest.mark.parametrize("identify", ["full", "joint-offsets", "dh"])
def test_synthetic_urdf_agrees_with_pinocchio(synth, identify):
    _pin()
    assert fk_mismatch(synth, "world", "tip", (10.0, -5.0, 30.0), identify, "pose", M=200) < 1e-9


def _check_diff_only_origins(template: str, out: str) -> None:
    """Every template line is kept except lines holding a changed <origin>; the rest are added lines."""
    a, b = template.splitlines(), out.splitlines()
    import difflib

    for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(None, a, b, autojunk=False).get_opcodes():
        if tag in ("replace", "delete"):
            for ln in a[i1:i2]:
                assert "<origin" in ln, f"template line changed: {ln!r}"
            if tag == "replace":
                for ln in b[j1:j2]:
                    assert (
                        "<origin" in ln
                        or "calibrated_" in ln
                        or "measurement_frame" in ln
                        or re.fullmatch(r"\s*(</joint>|<link name=\"\w+\"/>|<parent .*|<child .*)", ln)
                    ), ln


@pytest.mark.parametrize("measure", ["position", "pose"])
def test_export_changes_only_origins_and_keeps_comments(synth, tmp_path, measure):
    _pin()
    im = import_urdf(synth, "base", "tip", (0, 0, 50), "full", measure)
    m = im.model
    rng = np.random.default_rng(3)
    eta = m.eta_nominal.copy()
    eta[m.trans_index] += rng.uniform(-2, 2, m.n_trans)
    eta[m.rot_index] += np.radians(rng.uniform(-0.3, 0.3, m.n_rot))
    text = export_urdf(synth, m, eta, "base", "tip")
    out = tmp_path / "out.urdf"
    out.write_text(text)
    _check_diff_only_origins(SYNTH, text)
    for keep in (
        "<!-- a comment before the root element -->",
        "<!-- a comment after it -->",
        "<!-- links -->",
        "package://x/l2.stl",
        'ixx="1"',
        '<limit lower="0" upper="0.3"',
    ):
        assert keep in text
    # FK of the exported URDF from its new root equals the calibrated model's
    Q = random_q(m.n_joints, 50, 4)
    T = Kinematics(m).fk_batch(eta, Q)
    P = pin_fk(out, moving_joints(synth, "base", "tip"), Q, "measurement_frame", "calibrated_tool")
    assert np.abs(T[:, :3, 3] - P[:, :3, 3]).max() < 1e-9
    assert np.abs(T[:, :3, :3] - P[:, :3, :3]).max() < 1e-12
    # --no-base: from the template's root, the base transform left out
    text_nb = export_urdf(synth, m, eta, "base", "tip", include_base=False)
    assert "measurement_frame" not in text_nb and "calibrated_tool_joint" in text_nb


# ---------------------------------------------------------------------------
# round trip and end to end through the command line


def _cli(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(
        [sys.executable, "-m", "casadical", *map(str, args)], capture_output=True, text=True, env=env, cwd=cwd
    )
    return r


@needs_erd
def test_round_trip_nominal_export_has_the_same_fk(tmp_path):
    _pin()
    model_txt, out = tmp_path / "ur5.txt", tmp_path / "ur5_rt.urdf"
    r = _cli("import-urdf", UR5, "--base", "base_link", "--tip", "tool0", "--tool", "0,0,100", "--out", model_txt)
    assert r.returncode == 0, r.stderr
    assert "were fixed" in r.stdout and "j1.ktx (shoulder_pan_joint origin x)" in r.stdout
    r = _cli("export-urdf", model_txt, "--template", UR5, "--out", out)
    assert r.returncode == 0, r.stderr
    _check_diff_only_origins(UR5.read_text(), out.read_text())
    joints = moving_joints(UR5, "base_link", "tool0")
    Q = random_q(6, 200, 5)
    P0 = pin_fk(UR5, joints, Q, "base_link", "tool0", (0, 0, 100))
    P1 = pin_fk(out, joints, Q, "measurement_frame", "calibrated_tool")
    assert np.abs(P0 - P1).max() < 1e-9


def _perturbed_urdf(src: Path, dst: Path, joints: list[str], seed: int) -> None:
    """Every moving joint's origin moved by U(±2 mm) and turned by U(±0.3°) about x, y, z."""
    rng = np.random.default_rng(seed)
    robot = read_urdf(src)
    from casadical.modelbuild import matrix_to_rpy, origin_matrix, rpy_matrix

    text = src.read_bytes()
    patches = []
    for name in joints:
        j = robot.joints[name]
        T = origin_matrix(j.xyz * 1000 + rng.uniform(-2, 2, 3), j.rpy)
        T = T @ rpy_matrix(np.radians(rng.uniform(-0.3, 0.3, 3)))
        org = j.node.find("origin")
        end = text.index(b">", org.start) + 1
        new = (
            f'<origin xyz="{" ".join(repr(float(v)) for v in T[:3, 3] / 1000)}" '
            f'rpy="{" ".join(repr(float(v)) for v in matrix_to_rpy(T))}"/>'
        ).encode()
        patches.append((org.start, end, new))
    out = bytearray()
    pos = 0
    for s, e, rep in sorted(patches):
        out += text[pos:s] + rep
        pos = e
    dst.write_bytes(bytes(out + text[pos:]))


@needs_erd
def test_end_to_end_perturbed_ur5_calibrated_urdf_matches_to_noise(tmp_path):
    """Perturb UR5 origins (±2 mm, ±0.3°), measure with Pinocchio + 0.01 mm noise, import the unperturbed
    URDF, calibrate, export; on fresh poses the exported URDF matches the perturbed robot to the noise level."""
    _pin()
    from casadical.modelbuild import origin_matrix

    joints = moving_joints(UR5, "base_link", "tool0")
    true_urdf = tmp_path / "ur5_true.urdf"
    _perturbed_urdf(UR5, true_urdf, joints, seed=11)
    tool = np.array([20.0, -10.0, 120.0])
    base_true = origin_matrix([3.0, -2.0, 1.5], np.radians([0.4, -0.2, 0.5]))  # instrument frame → base_link
    rng = np.random.default_rng(12)
    noise = 0.01

    def measure(Q):
        T = pin_fk(true_urdf, joints, Q, "base_link", "tool0", tool)
        T = np.einsum("ij,mjk->mik", base_true, T)
        return T

    Q = rng.uniform(-math.pi, math.pi, (80, 6))
    T = measure(Q)
    p = T[:, :3, 3] + rng.normal(0, noise, (80, 3))
    data = tmp_path / "cal.csv"
    write_measurements(Measurements(np.degrees(Q), p, None), data)

    model_txt = tmp_path / "ur5.txt"
    r = _cli("import-urdf", UR5, "--base", "base_link", "--tip", "tool0", "--tool", "20,-10,118", "--out", model_txt)
    assert r.returncode == 0, r.stderr
    r = _cli("calibrate", model_txt, data, "--out", tmp_path / "cal")
    assert r.returncode == 0, r.stdout + r.stderr
    cal_model = tmp_path / "cal" / "model.txt"
    assert cal_model.exists()
    out = tmp_path / "ur5_cal.urdf"
    r = _cli("export-urdf", model_txt, "--params", tmp_path / "cal" / "parameters.csv", "--template", UR5, "--out", out)
    assert r.returncode == 0, r.stderr
    # DIR/model.txt (17 digits) exports the same robot as parameters.csv (10 digits) up to that rounding
    out2 = tmp_path / "ur5_cal2.urdf"
    assert _cli("export-urdf", cal_model, "--template", UR5, "--out", out2).returncode == 0

    Qf = np.random.default_rng(13).uniform(-math.pi, math.pi, (500, 6))
    truth = measure(Qf)[:, :3, 3]
    got = pin_fk(out, joints, Qf, "measurement_frame", "calibrated_tool")[:, :3, 3]
    got2 = pin_fk(out2, joints, Qf, "measurement_frame", "calibrated_tool")[:, :3, 3]
    assert np.abs(got - got2).max() < 1e-5
    nominal = pin_fk(UR5, joints, Qf, "base_link", "tool0", tool)[:, :3, 3]
    err = np.linalg.norm(got - truth, axis=1)
    err0 = np.linalg.norm(nominal - truth, axis=1)
    print(
        f"end to end: fresh-pose error nominal {err0.mean():.3f} mm mean, calibrated URDF "
        f"{err.mean():.4f} mm mean / {err.max():.4f} mm max (noise σ = {noise} mm per coordinate)"
    )
    assert err0.mean() > 1.0
    # at the noise level: the estimate's own error, ~σ·sqrt(N/M) per coordinate, well below 3σ·√3
    assert err.mean() < 3 * noise and err.max() < 10 * noise


# ---------------------------------------------------------------------------
# bad input


def _write(tmp_path, body: str) -> Path:
    p = tmp_path / "bad.urdf"
    p.write_text(f'<?xml version="1.0"?>\n<robot name="bad">\n{body}\n</robot>\n')
    return p


J = '<joint name="{n}" type="{t}"><parent link="{p}"/><child link="{c}"/><axis xyz="0 0 1"/>{x}</joint>'


def test_unknown_link_is_named(synth):
    with pytest.raises(URDFError, match=r"--tip 'tpi' is not a link.*did you mean 'tip'"):
        import_urdf(synth, "base", "tpi")
    with pytest.raises(URDFError, match=r"--base 'nope' is not a link"):
        import_urdf(synth, "nope", "tip")


def test_joint_to_missing_link(tmp_path):
    p = _write(tmp_path, '<link name="a"/>' + J.format(n="j", t="revolute", p="a", c="b", x=""))
    with pytest.raises(URDFError, match=r"bad.urdf:3: joint 'j': child link 'b' is not a <link>"):
        read_urdf(p)


def test_cycle_is_named(tmp_path):
    body = (
        '<link name="a"/><link name="b"/>\n'
        + J.format(n="ab", t="revolute", p="a", c="b", x="")
        + "\n"
        + J.format(n="ba", t="revolute", p="b", c="a", x="")
    )
    with pytest.raises(URDFError, match=r"form a cycle"):
        read_urdf(_write(tmp_path, body))


@needs_erd
def test_mimic_joint_is_named():
    with pytest.raises(URDFError, match=r"joint 'panda_finger_joint2' is a mimic joint"):
        import_urdf(PANDA, "panda_link0", "panda_rightfinger")


def test_floating_and_planar_joints_are_named(tmp_path):
    for t in ("floating", "planar"):
        body = '<link name="a"/><link name="b"/>\n' + J.format(n="jf", t=t, p="a", c="b", x="")
        with pytest.raises(URDFError, match=rf"joint 'jf' has type '{t}'"):
            import_urdf(_write(tmp_path, body), "a", "b")


def test_tip_not_below_base(synth):
    with pytest.raises(URDFError, match=r"tip 'l1' is not below base 'l3'.*choose a base among"):
        import_urdf(synth, "l3", "l1")


def test_xacro_or_broken_xml(tmp_path):
    p = tmp_path / "x.urdf"
    p.write_text('<robot name="x"><xacro:macro name="m"></robot>')
    with pytest.raises(URDFError, match=r"x.urdf:1: not well-formed XML.*xacro"):
        read_urdf(p)


def test_cli_errors_are_one_line(synth, tmp_path):
    r = _cli("import-urdf", synth, "--base", "base", "--tip", "nowhere", "--out", tmp_path / "m.txt")
    assert r.returncode != 0 and "is not a link" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m.txt").exists()
    r = _cli("import-urdf", synth, "--base", "base", "--tip", "tip", "--tool", "1,2", "--out", tmp_path / "m.txt")
    assert r.returncode != 0 and "--tool '1,2'" in r.stderr


def test_export_with_another_template_is_refused(synth, tmp_path):
    im = import_urdf(synth, "base", "tip")
    other = _write(
        tmp_path, '<link name="base"/><link name="tip"/>\n' + J.format(n="only", t="revolute", p="base", c="tip", x="")
    )
    with pytest.raises(URDFError, match=r"the model has 4 joints but the template's chain"):
        export_urdf(other, im.model, im.model.eta_nominal, "base", "tip")


# ---------------------------------------------------------------------------
# calibrate writes the calibrated model, which the other commands take


def test_calibrate_writes_model_txt_that_other_commands_accept(tmp_path):
    puma = REPO / "problems" / "puma560"
    r = _cli("calibrate", puma / "model.txt", puma / "calibration.csv", "--out", tmp_path / "one")
    assert r.returncode == 0, r.stderr
    cal = tmp_path / "one" / "model.txt"
    text = cal.read_text()
    assert text.startswith("! casadical model 2\n") and "Puma Model" in text.splitlines()[1]
    assert "calibrated by casadical calibrate --method two-step" in text
    src, new = load_model(puma / "model.txt"), load_model(cal)
    assert [e.name for e in new.elements] == [e.name for e in src.elements]  # i flags kept
    from casadical.codegen import read_parameters_csv

    eta_csv = read_parameters_csv(tmp_path / "one" / "parameters.csv", src)
    assert np.allclose(new.eta_nominal, eta_csv, rtol=1e-9, atol=1e-9)  # csv holds 10 digits
    # 17 significant digits: the values are the solver's to the last bit
    vals = [ln for ln in text.splitlines() if re.fullmatch(r"-?\d+\.\d+(e-?\d+)?", ln.strip())]
    assert any(len(re.sub(r"[-.]|e.*", "", v).lstrip("0")) >= 15 for v in vals)
    for args in (
        ("fk", cal, puma / "validation.csv"),
        ("identifiability", cal, puma / "validation.csv"),
        ("design", cal, puma / "validation.csv", "-k", "10", "--out", tmp_path / "d.csv"),
        ("export-c", cal, "--out", tmp_path / "c"),
    ):
        r = _cli(*args)
        assert r.returncode == 0, (args, r.stderr)
    # several methods: one file each
    r = _cli("calibrate", puma / "model.txt", puma / "calibration.csv", "--method", "all", "--out", tmp_path / "all")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "all").glob("model*.txt"))
    assert names == sorted(f"model_{m}.txt" for m in ("two-step", "standard", "varpro", "ipopt", "scipy-lm"))


def test_export_urdf_picks_a_method_from_a_multi_method_parameters_csv(synth, tmp_path):
    from casadical.synthetic import simulate_measurements

    model_txt = tmp_path / "synth.txt"
    assert (
        _cli(
            "import-urdf", synth, "--base", "world", "--tip", "tip", "--tool", "30,0,40", "--out", model_txt
        ).returncode
        == 0
    )
    m = load_model(model_txt)
    eta = m.eta_nominal.copy()
    eta[m.trans_index] += np.random.default_rng(7).uniform(-1, 1, m.n_trans)
    data = tmp_path / "cal.csv"
    write_measurements(simulate_measurements(m, 40, seed=8, eta=eta), data)
    r = _cli("calibrate", model_txt, data, "--method", "all", "--out", tmp_path / "cal")
    assert r.returncode == 0, r.stdout + r.stderr
    params = tmp_path / "cal" / "parameters.csv"
    for method in ("varpro", "scipy-lm"):
        out = tmp_path / f"{method}.urdf"
        r = _cli("export-urdf", model_txt, "--params", params, "--method", method, "--template", synth, "--out", out)
        assert r.returncode == 0, r.stderr
        got = import_urdf(out, "measurement_frame", "calibrated_tool", (0, 0, 0), "joint-offsets").model
        Q = random_q(m.n_joints, 20, 9)
        P = Kinematics(got).positions(got.eta_nominal, Q)
        assert np.abs(P - Kinematics(m).positions(eta, Q)).max() < 1e-5  # parameters.csv holds 10 digits
    r = _cli(
        "export-urdf",
        model_txt,
        "--params",
        params,
        "--method",
        "nope",
        "--template",
        synth,
        "--out",
        tmp_path / "x.urdf",
    )
    assert r.returncode != 0 and "nope" in r.stderr and not (tmp_path / "x.urdf").exists()


# ---------------------------------------------------------------------------
# model file v2 (issue 22) and hostile names (issue 23 A.4, A.5, A.10)

BAD = REPO / "tests" / "bad_inputs" / "files"


@needs_erd
@pytest.mark.parametrize("robot,tip,n", [("ur5", "tool0", 6), ("panda", "panda_link8", 7)])
def test_import_writes_limits_and_a_base_block(robot, tip, n, tmp_path):
    """The URDF's <limit> of every moving joint, in degrees, and the base transform as base.* (Pinocchio's
    reading of the same URDF is the truth for the limits)."""
    pin = _pin()
    urdf = UR5 if robot == "ur5" else PANDA
    base = "base_link" if robot == "ur5" else "panda_link0"
    out = tmp_path / "m.txt"
    r = _cli("import-urdf", urdf, "--base", base, "--tip", tip, "--out", out)
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert text.startswith("! casadical model 2\n") and "\nblock base\n" in text
    m = load_model(out)
    assert [e.name for e in m.base_elements] == ["base.tx", "base.ty", "base.tz", "base.rz", "base.ry", "base.rx"]
    assert all(e.group == "base" for e in m.base_elements)
    assert m.joint_limits is not None and m.joint_limits.shape == (n, 2)
    pm = pin.buildModelFromUrdf(str(urdf))
    joints = moving_joints(urdf, base, tip)
    lo = [pm.lowerPositionLimit[pm.joints[pm.getJointId(j)].idx_q] for j in joints]
    hi = [pm.upperPositionLimit[pm.joints[pm.getJointId(j)].idx_q] for j in joints]
    np.testing.assert_allclose(m.joint_limits, np.column_stack([lo, hi]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m.joint_limits_file_units, np.degrees(m.joint_limits), rtol=1e-12)
    r = _cli("info", out)
    assert r.returncode == 0 and "joint limits: q1 [" in r.stdout and "base block: 6 elements" in r.stdout


def test_joint_name_with_newlines_cannot_inject_elements(tmp_path):
    src = BAD / "urdf_joint_name_injection.urdf"
    clean = tmp_path / "clean.urdf"
    clean.write_text(src.read_text().replace("J&#10;0&#10;t,c,k,x&#10;777&#10;r,a,k,z&#10;0", "j1"))
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    for s, o in ((src, a), (clean, b)):
        r = _cli("import-urdf", s, "--base", "base", "--tip", "tip", "--out", o)
        assert r.returncode == 0, r.stderr
    ma, mb = load_model(a), load_model(b)
    assert [(e.kind, e.mode, e.status, e.axis, e.value) for e in ma.elements] == [
        (e.kind, e.mode, e.status, e.axis, e.value) for e in mb.elements
    ]
    assert "777" not in "".join(
        ln for ln in a.read_text().splitlines() if not ln.lstrip().startswith(("!", "t,", "r,"))
    )
    from casadical.modelbuild import source_notes

    _, notes = source_notes(ma, a.read_text())
    name = "J\n0\nt,c,k,x\n777\nr,a,k,z\n0"
    assert f"{name} (revolute)" in notes and f"{name} origin x" in notes  # read back identically
    # a plain newline gave a model nothing could load
    r = _cli("import-urdf", BAD / "urdf_joint_name_newline.urdf", "--base", "base", "--tip", "tip", "--out", a)
    assert r.returncode == 0 and load_model(a).n_joints == 2


def test_link_names_with_spaces_survive_the_urdf_header(tmp_path):
    urdf = BAD / "urdf_link_names_spaces.urdf"
    m_txt, out = tmp_path / "m.txt", tmp_path / "out.urdf"
    r = _cli("import-urdf", urdf, "--base", "robot base", "--tip", "tool flange", "--tool", "5,0,0", "--out", m_txt)
    assert r.returncode == 0, r.stderr
    assert "urdf: base=robot%20base tip=tool%20flange" in m_txt.read_text()
    r = _cli("export-urdf", m_txt, "--template", urdf, "--out", out)
    assert r.returncode == 0, r.stderr
    assert '<child link="robot base"/>' in out.read_text() and '<parent link="tool flange"/>' in out.read_text()


@pytest.mark.parametrize(
    "case,pattern",
    [
        ("urdf_origin_1e6_m.urdf", r":9: joint 'j1' origin: xyz='1e6 0 0' m is not a plausible origin"),
        ("urdf_origin_1e300_m.urdf", r":9: joint 'j1' origin: xyz='0 1e300 0' m is not a plausible origin"),
        ("urdf_rpy_1e20.urdf", r":9: joint 'j1' origin: rpy='1e20 0 0' rad is not a plausible rotation"),
    ],
)
def test_import_applies_the_model_parsers_plausibility_limits(case, pattern):
    with pytest.raises(URDFError, match=re.escape(pattern)):
        import_urdf(BAD / case, "base", "tip")
    with pytest.raises(URDFError, match="not a plausible tool point"):
        import_urdf(BAD / "urdf_ok.urdf", "base", "tip", (1e300, 0, 0))


def test_several_tool_points_load_print_round_trip_and_are_refused_by_the_solvers(tmp_path):
    m_txt = tmp_path / "m.txt"
    r = _cli(
        "import-urdf",
        BAD / "urdf_ok.urdf",
        "--base",
        "base",
        "--tip",
        "tip",
        "--tool",
        "-30,45,110",
        "--tool",
        "-5,0,20",
        "--out",
        m_txt,
    )
    assert r.returncode == 0, r.stderr
    m = load_model(m_txt)
    assert m.tool_groups == ["tool1", "tool2"]
    by = {e.name: e.value for e in m.elements}
    assert (by["tool1.tx"], by["tool1.ty"], by["tool1.tz"]) == (-30.0, 45.0, 110.0)
    assert (by["tool2.tx"], by["tool2.tz"]) == (-5.0, 20.0)
    # each tool block is its own chain after the last joint: FK of each equals a one-tool import's
    one = import_urdf(BAD / "urdf_ok.urdf", "base", "tip", (-5, 0, 20)).model
    sub, _ = m.single_tool("tool2")
    Q = random_q(2, 20, 3)
    np.testing.assert_allclose(
        Kinematics(sub).positions(sub.eta_nominal, Q), Kinematics(one).positions(one.eta_nominal, Q), atol=1e-9
    )
    r = _cli("info", m_txt)
    assert r.returncode == 0 and "tool blocks: tool1, tool2" in r.stdout
    r = _cli("upgrade-model", m_txt, "--out", tmp_path / "again.txt")
    assert r.returncode == 0 and load_model(tmp_path / "again.txt").names == m.names
    # several targets (issue 27): export-urdf writes one calibrated_tool_k frame per tool block
    r = _cli("export-urdf", m_txt, "--template", BAD / "urdf_ok.urdf", "--out", tmp_path / "x.urdf")
    assert r.returncode == 0 and "calibrated_tool_1_joint, calibrated_tool_2_joint" in r.stdout, r.stderr
    assert 'link name="calibrated_tool_2"' in (tmp_path / "x.urdf").read_text()


def test_negative_tool_coordinate_and_joint_offsets_note(tmp_path):
    r = _cli(
        "import-urdf",
        BAD / "urdf_ok.urdf",
        "--base",
        "base",
        "--tip",
        "tip",
        "--tool",
        "-30,45,110",
        "--identify",
        "joint-offsets",
        "--out",
        tmp_path / "m.txt",
    )
    assert r.returncode == 0, r.stderr
    assert load_model(tmp_path / "m.txt").elements[-1].value == 110.0
    assert "special point" not in r.stdout and "as asked: --identify joint-offsets" in r.stdout


def test_old_names_are_aliases_in_fixed_and_parameters_csv(tmp_path):
    """An import writes base.* (v2); --fixed and parameters.csv readers take the old j1.* names too."""
    import pandas as pd

    from casadical.codegen import read_parameters_csv

    m_txt = tmp_path / "m.txt"
    r = _cli("import-urdf", BAD / "urdf_ok.urdf", "--base", "base", "--tip", "tip", "--tool", "20,0,30", "--out", m_txt)
    assert r.returncode == 0, r.stderr
    m = load_model(m_txt)
    assert m.aliases["j1.rz"] == "base.rz"
    rng = np.random.default_rng(4)
    Q = rng.uniform(-1.4, 1.4, (40, 2))
    truth = m.eta_nominal + rng.normal(0, 1e-3, m.n_params) * np.where(
        np.isin(np.arange(m.n_params), m.rot_index), 1.0, 1000.0
    )
    p = Kinematics(m).positions(truth, Q) + rng.normal(0, 1e-3, (40, 3))
    data = tmp_path / "d.csv"
    write_measurements(Measurements(np.degrees(Q), p, None), data)
    r = _cli("calibrate", m_txt, data, "--fixed", "j1.rz", "--out", tmp_path / "cal")
    assert r.returncode in (0, 3), r.stdout + r.stderr
    par = pd.read_csv(tmp_path / "cal" / "parameters.csv")
    assert par.set_index("name").loc["base.rz", "status"] == "fixed-user"  # --fixed j1.rz is base.rz
    eta = read_parameters_csv(tmp_path / "cal" / "parameters.csv", m)
    # the same file in the old naming reads to the same eta
    old = {v: k for k, v in m.aliases.items()}
    par["name"] = [old.get(n, n) for n in par.name]
    par.to_csv(tmp_path / "old.csv", index=False)
    np.testing.assert_array_equal(read_parameters_csv(tmp_path / "old.csv", m), eta)


def test_upgrade_model_turns_an_imports_base_into_the_base_block(tmp_path):
    """A v1 import (header base-block=6, names j1.*) becomes v2 with base.*; the kinematics are unchanged."""
    im = import_urdf(BAD / "urdf_ok.urdf", "base", "tip", (20, 0, 30))
    lines = [f"! {h}" for h in im.header] + ["n,n,n,a,a,a"]  # what import-urdf wrote before version 2
    for e in im.model.elements:
        lines += [f"{e.kind},{e.mode},{e.status},{e.axis}", repr(e.value)]
    v1 = tmp_path / "v1.txt"
    v1.write_text("\n".join(lines) + "\n")
    old = load_model(v1)
    assert old.names[0] == "j1.tx" and not old.base_elements
    r = _cli("upgrade-model", v1, "--out", tmp_path / "up" / "v2.txt")
    assert r.returncode == 0, r.stderr
    assert "renamed (the old names are still accepted" in r.stdout and "j1.tx -> base.tx" in r.stdout
    new = load_model(tmp_path / "up" / "v2.txt")
    assert [e.name for e in new.base_elements][:3] == ["base.tx", "base.ty", "base.tz"]
    Q = random_q(2, 30, 1)
    np.testing.assert_array_equal(
        Kinematics(new).positions(new.eta_nominal, Q), Kinematics(old).positions(old.eta_nominal, Q)
    )
    assert new.resolve_names(old.names) == new.names


def test_rpy_nearest_the_templates():
    """Issue 23 C: a calibrated origin near gimbal lock was written -2.69 1.5588 -2.69 for a nominal 0 1.5708 0."""
    from casadical.modelbuild import matrix_to_rpy, rpy_matrix, rpy_near

    R = rpy_matrix((-2.69, 1.5588, -2.69))
    ref = np.array([0.0, 1.5708, 0.0])
    out = rpy_near(R, ref)
    np.testing.assert_allclose(rpy_matrix(out), R, atol=1e-12)
    assert np.abs(out - ref).max() < 0.5 and np.linalg.norm(out - ref) < np.linalg.norm(matrix_to_rpy(R) - ref)
    # exact gimbal lock: only roll − yaw is defined; the point of that line nearest the template
    R = rpy_matrix((0.3, math.pi / 2, 0.0))
    out = rpy_near(R, (0.5, 1.5, 0.4))
    np.testing.assert_allclose(rpy_matrix(out), R, atol=1e-12)
    np.testing.assert_allclose(out, [0.6, math.pi / 2, 0.3], atol=1e-12)
    out = rpy_near(rpy_matrix((0.3, -math.pi / 2, 0.0)), (0.5, -1.5, 0.4))  # −90°: only roll + yaw is defined
    np.testing.assert_allclose(out, [0.2, -math.pi / 2, 0.1], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(200):
        R = rpy_matrix(rng.uniform(-math.pi, math.pi, 3))
        ref = rng.uniform(-4, 4, 3)
        out = rpy_near(R, ref)
        np.testing.assert_allclose(rpy_matrix(out), R, atol=1e-12)
        a = matrix_to_rpy(R)
        a = ref + (a - ref + math.pi) % (2 * math.pi) - math.pi
        assert np.linalg.norm(out - ref) <= np.linalg.norm(a - ref) + 1e-12


@needs_erd
def test_xarm7_import_count_is_what_calibrate_can_identify():
    """Issue 23 C: the import said 33 identified, then calibrate fixed two more as unidentifiable at any
    poses (π/2 rounded to 1.5708 in the URDF defeated the Gram–Schmidt test). Now the import's count is
    the rank, and calibrate finds nothing more to fix."""
    from casadical.modelbuild import _candidate_jacobian
    from casadical.solvers.common import model_unidentifiable

    im = import_urdf(ROBOTS / "xarm_description/urdf/xarm7.urdf", "link_base", "link7", (0, 0, 100))
    m = im.model
    J = _candidate_jacobian(m, False, 80, 7)
    s = np.linalg.svd(J / np.linalg.norm(J, axis=0), compute_uv=False)
    assert m.n_params == int((s > 1e-8 * s[0]).sum()) == im.reduction.rank
    Q = np.random.default_rng(4).uniform(-2, 2, (80, 7))
    assert model_unidentifiable(m, Q, set()) == []


def _export_below_root(tmp_path, urdf: Path, base: str, tip: str, seed: int, extra=()):
    """Import base→tip, perturb every identified value (a 'calibration'), export; (model, eta, out, stdout)."""
    from casadical.modelbuild import calibrated_model_text

    m_txt, cal_txt, out = tmp_path / "m.txt", tmp_path / "cal.txt", tmp_path / "out.urdf"
    r = _cli("import-urdf", urdf, "--base", base, "--tip", tip, "--tool", "10,-20,60", "--out", m_txt)
    assert r.returncode == 0, r.stderr
    m = load_model(m_txt)
    rng = np.random.default_rng(seed)
    eta = m.eta_nominal + np.where(
        np.isin(np.arange(m.n_params), m.rot_index), rng.normal(0, 0.01, m.n_params), rng.normal(0, 3.0, m.n_params)
    )
    cal_txt.write_text(calibrated_model_text(m, eta, m_txt.read_text(), "perturbed"))
    r = _cli("export-urdf", cal_txt, "--template", urdf, "--out", out, *extra)
    assert r.returncode == 0, r.stderr
    return load_model(cal_txt), out, r.stdout


@pytest.mark.parametrize("extra", [(), ("--no-base",)])
def test_export_below_the_root_keeps_the_base_placement(tmp_path, extra):
    """Issue 23 C: with --base not the URDF root the export refused (and --no-base dropped the identified
    placement, which also carries the first joint's origin error). Now the placement goes to OUT_base.csv, and
    it composed with Pinocchio's FK from --base of the exported URDF reproduces the calibrated model."""
    import pandas as pd

    from casadical.modelbuild import rpy_matrix, trans

    _pin()
    urdf = BAD / "urdf_ok.urdf"  # root 'base', moving joint j1 above 'l1'
    m, out, stdout = _export_below_root(tmp_path, urdf, "l1", "tip", 1, extra)
    assert "out_base.csv: the calibrated placement of l1" in stdout
    fr = pd.read_csv(tmp_path / "out_base.csv").iloc[0]
    B = trans(fr[["x_mm", "y_mm", "z_mm"]].to_numpy(float)) @ rpy_matrix(
        np.radians(fr[["roll_deg", "pitch_deg", "yaw_deg"]].to_numpy(float))
    )
    Q = random_q(1, 50, 2)
    P = np.einsum("ij,mjk->mik", B, pin_fk(out, ["j2"], Q, "l1", "calibrated_tool"))
    T = Kinematics(m).fk_batch(m.eta_nominal, Q)
    assert np.abs(P - T).max() < 1e-6


@needs_erd
@pytest.mark.parametrize(
    "urdf,base,tip",
    [
        ("talos_data/robots/talos_full_v2.urdf", "torso_2_link", "arm_left_7_link"),
        ("tiago_pro_description/robots/tiago_pro.urdf", "torso_lift_link", "arm_left_7_link"),
        ("icub_description/robots/icub_reduced.urdf", "chest", "r_hand"),
        ("romeo_description/urdf/romeo.urdf", "torso", "l_wrist"),
        ("centauro_description/urdf/centauro.urdf", "torso_2", "arm1_6"),
    ],
)
def test_export_humanoid_and_mobile_arms_below_the_root(tmp_path, urdf, base, tip):
    import pandas as pd

    from casadical.modelbuild import rpy_matrix, trans

    _pin()
    urdf = ROBOTS / urdf
    m, out, stdout = _export_below_root(tmp_path, urdf, base, tip, 3)
    assert "below the moving joints" in stdout
    fr = pd.read_csv(tmp_path / "out_base.csv").iloc[0]
    B = trans(fr[["x_mm", "y_mm", "z_mm"]].to_numpy(float)) @ rpy_matrix(
        np.radians(fr[["roll_deg", "pitch_deg", "yaw_deg"]].to_numpy(float))
    )
    joints = moving_joints(urdf, base, tip)
    Q = random_q(len(joints), 40, 4)
    P = np.einsum("ij,mjk->mik", B, pin_fk(out, joints, Q, base, "calibrated_tool"))
    assert np.abs(P - Kinematics(m).fk_batch(m.eta_nominal, Q)).max() < 1e-6

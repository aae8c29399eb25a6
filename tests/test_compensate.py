"""Compensation against a truth casadical did not make: Pinocchio on perturbed UR5 and Panda URDFs
(example-robot-data), measured with 0.01 mm noise, calibrated by casadical, then driven to the commanded
joints. Plus the solver's own definition (KKT, branch, statuses) and the CLI's output set."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from test_urdf import PANDA, UR5, _perturbed_urdf, _pin, moving_joints, needs_erd, pin_fk

from casadical.compensation import Compensator, columns, compensate, kabsch, read_covariance_csv
from casadical.data import Measurements
from casadical.model import load_model
from casadical.modelbuild import origin_matrix
from casadical.solvers import calibrate
from casadical.urdf import import_urdf

NOISE = 0.01  # mm
TOOL = {"ur5": (20.0, -10.0, 120.0), "panda": (0.0, 0.0, 50.0)}
FRAMES = {"ur5": ("base_link", "tool0"), "panda": ("panda_link0", "panda_link8")}
URDF = {"ur5": UR5, "panda": PANDA}


class Truth:
    """A perturbed copy of a URDF robot placed in a measurement frame; FK by Pinocchio (mm)."""

    def __init__(self, robot: str, tmp_path, seed: int, base=((3.0, -2.0, 1.5), (0.4, -0.2, 0.5))):
        self.robot = robot
        self.base, self.tip = FRAMES[robot]
        self.joints = moving_joints(URDF[robot], self.base, self.tip)
        self.urdf = tmp_path / f"{robot}_true_{seed}.urdf"
        _perturbed_urdf(URDF[robot], self.urdf, self.joints, seed=seed)
        self.T_base = origin_matrix(base[0], np.radians(base[1]))

    def fk(self, Q) -> np.ndarray:
        T = pin_fk(self.urdf, self.joints, Q, self.base, self.tip, TOOL[self.robot])
        return np.einsum("ij,mjk->mik", self.T_base, T)


def nominal(robot: str):
    return import_urdf(URDF[robot], *FRAMES[robot], TOOL[robot], "full", "position").model


def calibrated(truth: Truth, nom, rng, M: int = 80):
    """(calibrated model, (names, Σ internal)) from M noisy measurements of the truth (one noise draw)."""
    Q = rng.uniform(-math.pi, math.pi, (M, nom.n_joints))
    p = truth.fk(Q)[:, :3, 3] + rng.normal(0.0, NOISE, (M, 3))
    res = calibrate(nom, Measurements(np.degrees(Q), p, None))
    assert res.success, res.message
    return nom.with_parameters(res.eta), (list(res.names), np.asarray(res.uncertainty.covariance)), Q


def reachable(truth: Truth, n: int, M: int, seed: int, limits=None):
    """Cartesian targets the truth reaches at random joints, and seeds 0.05 rad away (approximate configs).

    With ``limits`` (the model file's joint limits, rad) the joints stay 0.1 rad inside them, so that the
    calibrated solution near a target is within the limits too (the Panda's limits come from its URDF).
    """
    rng = np.random.default_rng(seed)
    lo, hi = np.full(n, -2.5), np.full(n, 2.5)
    if limits is not None:
        lo, hi = np.maximum(lo, limits[:, 0] + 0.1), np.minimum(hi, limits[:, 1] - 0.1)
    Q = rng.uniform(lo, hi, (M, n))
    return truth.fk(Q)[:, :3, 3], Q + rng.normal(0.0, 0.05, Q.shape)


# ---------------------------------------------------------------------------
# against Pinocchio


@needs_erd
@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_commanded_joints_reach_cartesian_targets_on_the_truth(robot, tmp_path):
    _pin()
    truth = Truth(robot, tmp_path, seed=11)
    nom = nominal(robot)
    cal, cov, Qcal = calibrated(truth, nom, np.random.default_rng(12))
    p, seeds = reachable(truth, nom.n_joints, 60, 13, nom.joint_limits)
    res = compensate(cal, nom, targets=p, q=seeds, covariance=cov, poses=Qcal)
    v = res.values
    assert list(v.columns) == columns(nom.n_joints)
    ok = res.ok
    assert ok.mean() > 0.9, v["message"][~ok].tolist()[:3]
    after = np.linalg.norm(truth.fk(res.q_cmd[ok])[:, :3, 3] - p[ok], axis=1)
    before_ok = np.isfinite(res.q_nominal).all(1)
    before = np.linalg.norm(truth.fk(res.q_nominal[before_ok])[:, :3, 3] - p[before_ok], axis=1)
    print(
        f"{robot}: truth error of Cartesian targets uncompensated {before.mean():.3f} mm mean "
        f"({before.max():.3f} max), compensated {after.mean():.4f} mm mean ({after.max():.4f} max); "
        f"sigma_pred median {np.nanmedian(v['sigma_pred_mm']):.4f} mm"
    )
    assert after.mean() <= 0.03
    assert before.mean() > 1.0  # several mm uncompensated: the test can fail
    assert v["error_after_mm"][ok].max() <= 1e-6
    # the solution is the one closest to the seed: no joint moved by more than the calibration needs
    assert np.abs(res.q_cmd[ok] - seeds[ok]).max() < 0.5


@needs_erd
def test_program_transfer_between_two_perturbed_ur5(tmp_path):
    _pin()
    nom = nominal("ur5")
    A = Truth("ur5", tmp_path, seed=21)
    B = Truth("ur5", tmp_path, seed=22, base=((-4.0, 1.0, 2.0), (-0.3, 0.6, 0.1)))
    cal_a, _, Qa = calibrated(A, nom, np.random.default_rng(23))
    cal_b, cov_b, Qb = calibrated(B, nom, np.random.default_rng(24))
    q_taught = np.random.default_rng(25).uniform(-2.5, 2.5, (50, 6))
    res = compensate(cal_b, nom, q=q_taught, source=cal_a, covariance=cov_b, poses=Qb)
    ok = res.ok
    assert res.kind == "transfer" and ok.mean() > 0.9
    spot = A.fk(q_taught)[:, :3, 3]  # where the taught point is, in A's cell
    after = np.linalg.norm(B.fk(res.q_cmd[ok])[:, :3, 3] - spot[ok], axis=1)
    replay = np.linalg.norm(B.fk(q_taught)[:, :3, 3] - spot, axis=1)
    print(
        f"transfer A → B: replaying the taught joints misses by {replay.mean():.3f} mm mean, transferred "
        f"{after.mean():.4f} mm mean ({after.max():.4f} max)"
    )
    assert after.mean() <= 0.03 and replay.mean() > 1.0


@needs_erd
def test_sigma_pred_is_honest_over_20_noise_seeds(tmp_path):
    """Median over targets of RMS-over-seeds(truth error) / sigma_pred in [1/1.3, 1.3]."""
    _pin()
    truth = Truth("ur5", tmp_path, seed=31)
    nom = nominal("ur5")
    p, seeds = reachable(truth, 6, 30, 32)
    err2, sig = [], []
    for s in range(20):
        cal, cov, Qcal = calibrated(truth, nom, np.random.default_rng(100 + s), M=60)
        res = compensate(cal, nom, targets=p, q=seeds, covariance=cov, poses=Qcal)
        e = np.full(len(p), np.nan)
        ok = res.ok
        e[ok] = np.linalg.norm(truth.fk(res.q_cmd[ok])[:, :3, 3] - p[ok], axis=1)
        err2.append(e**2)
        sig.append(res.values["sigma_pred_mm"].to_numpy())
    rms = np.sqrt(np.nanmean(err2, axis=0))
    ratio = np.nanmedian(rms / np.nanmean(sig, axis=0))
    print(f"sigma_pred honesty: median RMS(truth error)/sigma_pred = {ratio:.3f} over 20 seeds, 30 targets")
    assert 1 / 1.3 <= ratio <= 1.3


# ---------------------------------------------------------------------------
# the solver's definition, on the PUMA


def _perturbed_pair(path):
    """(a perturbed copy, the model): 1 mm and 0.1° normal errors on every parameter (seeded)."""
    nom = load_model(path)
    rng = np.random.default_rng(0)
    eta = nom.eta_nominal.copy()
    eta[nom.trans_index] += rng.normal(0, 1.0, nom.n_trans)
    eta[nom.rot_index] += rng.normal(0, math.radians(0.1), nom.n_rot)
    return nom.with_parameters(eta), nom


@pytest.fixture(scope="module")
def puma_pair(problems_path):
    return _perturbed_pair(problems_path / "puma560" / "model_orientation.txt")


def _with_limits(model, lim):
    """A copy of ``model`` whose ``joint_limits`` (model file v2's attribute) is ``lim``, however v2 defines it."""
    import copy

    class Limited(type(model)):
        joint_limits = None  # shadows a read-only property of the base class

    m = copy.copy(model)
    m.__class__ = Limited
    m.joint_limits = lim
    return m


def test_kabsch_recovers_a_rigid_transform():
    rng = np.random.default_rng(1)
    T = origin_matrix([10.0, -5.0, 3.0], np.radians([20.0, -10.0, 35.0]))
    A = rng.normal(0, 300, (50, 3))
    B = A @ T[:3, :3].T + T[:3, 3]
    assert np.abs(kabsch(A, B) - T).max() < 1e-10


def test_registration_does_not_depend_on_where_the_base_offset_is_written(puma_pair):
    """A base offset folded into the first joint's origin or into a separate block: the same T_reg."""
    cal, nom = puma_pair
    Q = np.random.default_rng(2).uniform(-1, 1, (200, 6))
    c1 = Compensator(cal, nom, poses=Q)
    # the nominal moved by a rigid transform: T_reg absorbs exactly that motion
    from casadical.model import Element, RobotModel

    shift = [Element("T", "C", "K", "X", 40.0), Element("R", "C", "K", "Z", 7.0)]
    nom2 = RobotModel(nom.flags, tuple(shift + list(nom.elements)), nom.source)
    c2 = Compensator(cal, nom2, poses=Q)
    S = origin_matrix([40.0, 0, 0], [0, 0, 0]) @ origin_matrix([0, 0, 0], [0, 0, math.radians(7.0)])
    assert np.abs(c2.T_reg @ S - c1.T_reg).max() < 1e-8
    r1, r2 = c1.run(q=Q[:20], pose=True), c2.run(q=Q[:20], pose=True)
    assert np.nanmax(np.abs(r1.q_cmd - r2.q_cmd)) < 1e-9


def test_joint_targets_meet_the_kkt_conditions(puma_pair):
    """Position-only targets on a 6-joint arm (3-dim solution set): q − q₀ ⟂ the solution manifold."""
    cal, nom = puma_pair
    Q = np.random.default_rng(3).uniform(-1.2, 1.2, (40, 6))
    c = Compensator(cal, nom, poses=Q)
    r = c.run(q=Q, pose=False)
    ok = r.ok
    assert ok.all()
    from casadical.compensation import _Solver

    s = _Solver(c.cal, False)
    x = np.zeros((ok.sum(), 24))
    x[:, :6] = r.q_cmd[ok]
    T = np.einsum("ij,mjk->mik", c.T_reg, c.fk("nom", Q[ok]))
    x[:, 12:15] = T[:, :3, 3]
    J = s.step(x, c.cal.eta_nominal)[5].reshape(-1, 6, 3).transpose(0, 2, 1)
    d = r.q_cmd[ok] - Q[ok]
    # project d onto the null space of J: zero at the KKT point
    for Ji, di in zip(J, d):
        P = np.eye(6) - np.linalg.pinv(Ji) @ Ji
        assert np.linalg.norm(P @ di) <= 1e-9 * max(np.linalg.norm(di), 1e-3)
    assert (np.linalg.norm(d, axis=1) > 1e-4).all()  # the calibration did need a correction


def test_statuses_unreachable_singular_and_joint_limit(puma_pair):
    cal, nom = puma_pair
    c = Compensator(cal, nom)
    q0 = np.array([[0.3, -0.5, 0.4, 0.2, 0.7, 0.1]] * 3)
    T = c.fk("cal", q0)
    T[1, :3, 3] *= 5.0  # far outside the workspace
    r = c.run(targets=T, q=q0)
    assert r.values["status"].tolist()[:2] == ["ok", "unreachable"]
    assert "residual" in r.values["message"][1]
    assert np.isnan(r.values["q1"][1])
    # a wrist-singular seed and target (q5 = 0): singular
    qs = np.array([[0.3, -0.5, 0.4, 0.2, 0.0, 0.1]])
    Ts = np.einsum("ij,mjk->mik", c.T_reg, c.fk("nom", qs))
    assert c.run(targets=Ts, q=qs).values["status"][0] == "singular"
    # joint limits through the model v2 attribute
    lim = np.tile([-np.inf, np.inf], (6, 1))
    lim[0] = [-0.1, 0.1]
    cal_l = _with_limits(cal, lim)
    r = Compensator(cal_l, nom).run(targets=T[:1], q=q0[:1])
    assert r.values["status"][0] == "joint-limit" and "q1" in r.values["message"][0]


# ---------------------------------------------------------------------------
# CLI


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "casadical", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def test_cli_joint_targets_output_set_and_covariance(tmp_path, problems_path):
    pz = problems_path / "puma560"
    r = _cli("calibrate", pz / "model.txt", pz / "calibration.csv", "--out", tmp_path / "cal", "--no-figures")
    assert r.returncode == 0, r.stderr
    cov = tmp_path / "cal" / "covariance.csv"
    model = load_model(tmp_path / "cal" / "model.txt")
    names, C = read_covariance_csv(cov, model)
    assert len(names) == model.n_params and np.allclose(C, C.T) and (np.diag(C) > 0).all()
    q = np.random.default_rng(4).uniform(-80, 80, (12, 6))
    tg = tmp_path / "joints.csv"
    tg.write_text(
        "pose,"
        + ",".join(f"q{j + 1}" for j in range(6))
        + "\n"
        + "".join(f"t{i}," + ",".join(f"{v:.6f}" for v in row) + "\n" for i, row in enumerate(q))
    )
    out = tmp_path / "comp"
    r = _cli(
        "compensate",
        tmp_path / "cal" / "model.txt",
        tg,
        "--nominal",
        pz / "model.txt",
        "--out",
        out,
        "--poses",
        pz / "calibration.csv",
    )
    assert r.returncode == 0, r.stderr
    import pandas as pd

    v = pd.read_csv(out / "compensated.csv")
    assert list(v.columns) == columns(6)
    assert (v["status"] == "ok").all() and v["sigma_pred_mm"].notna().all()
    assert v["error_after_mm"].max() < 1e-6 and v["error_before_mm"].mean() > 1.0
    md = (out / "report.md").read_text()
    assert "T_reg" in md and (out / "figures" / "compensation.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "body,needle",
    [
        ("pose,x,y\n1,1,2\n", "x, y, z"),
        ("pose,x,y,z\n1,1,2,abc\n", "row 2, column 'z'"),
        ("pose,q1,q2\n1,0,0\n", "q1..q6"),
        ("pose,x,y,z,r11\n1,1,2,3,1\n", "r11..r33"),
        ("", "empty"),
    ],
)
def test_cli_bad_targets_one_line_error(tmp_path, problems_path, body, needle):
    tg = tmp_path / "t.csv"
    tg.write_text(body)
    m = problems_path / "puma560" / "model.txt"
    r = _cli("compensate", m, tg, "--nominal", m, "--out", tmp_path / "o")
    assert r.returncode != 0 and needle in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------
# generated C


def _c_solutions(so, prefix: str, Q: np.ndarray):
    import ctypes

    f = getattr(ctypes.CDLL(str(so)), f"{prefix}_compensate")
    P = ctypes.POINTER(ctypes.c_double)
    f.argtypes = [P, P, ctypes.POINTER(ctypes.c_int)]
    out = np.zeros_like(Q)
    st = np.zeros(len(Q), np.int32)
    for i in range(len(Q)):
        qi = np.ascontiguousarray(Q[i])
        f(
            qi.ctypes.data_as(P),
            out[i : i + 1].ctypes.data_as(P),
            st[i : i + 1].ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
        )
    return out, st


@pytest.mark.parametrize("orientation", [True, False])
def test_generated_c_gives_the_python_solution_on_10000_configurations(tmp_path, puma_pair, problems_path, orientation):
    """Built with -std=c99 -Wall -Wextra -Werror -pedantic; the same q to 1e-10 rad and the same statuses."""
    from casadical.codegen import build_c
    from casadical.compensation_c import STATUS_CODES
    from casadical.compile import compiler
    from casadical.model import write_model

    if compiler() is None:
        pytest.skip("no C compiler")
    cal, nom = puma_pair
    if not orientation:  # position only: 3 equations, 6 joints (the minimum-norm branch of the solver)
        cal, nom = _perturbed_pair(problems_path / "puma560" / "model.txt")
    write_model(cal, tmp_path / "cal.txt")
    write_model(nom, tmp_path / "nom.txt")
    r = _cli(
        "export-c",
        tmp_path / "cal.txt",
        "--compensate",
        "--nominal",
        tmp_path / "nom.txt",
        "--out",
        tmp_path / "c",
        "--prefix",
        "pz",
    )
    assert r.returncode == 0, r.stderr
    so = build_c([tmp_path / "c" / "pz_compensate.c"], tmp_path / "c" / "libpz.so", shared=True)
    Q = np.random.default_rng(5).uniform(-math.pi, math.pi, (10_000, 6))
    q_c, st = _c_solutions(so, "pz", Q)
    # the same registration as the export (its default poses), the same kind of target
    res = Compensator(load_model(tmp_path / "cal.txt"), load_model(tmp_path / "nom.txt")).run(q=Q)
    assert res.pose_targets == orientation
    st_py = np.array([STATUS_CODES[s] for s in res.values["status"]])
    assert (st == st_py).all()
    ok = st == 0
    assert ok.mean() > 0.95
    assert np.abs(q_c[ok] - res.q_cmd[ok]).max() <= 1e-10
    assert np.abs(q_c[ok] - Q[ok]).max() > 1e-4  # the filter does change the joints


def test_large_targets_file_fast_reader_agrees_and_bad_cells_are_still_named(tmp_path, monkeypatch):
    import casadical.cli.compensate as cli

    q = np.random.default_rng(6).uniform(-90, 90, (200, 6))
    f = tmp_path / "t.csv"
    f.write_text(
        "pose,q1,q2,q3,q4,q5,q6\n" + "".join(f"p{i}," + ",".join(f"{v:.6f}" for v in r) + "\n" for i, r in enumerate(q))
    )
    slow = cli.read_targets(f, 6)
    monkeypatch.setattr(cli, "FAST_BYTES", 0)
    fast = cli.read_targets(f, 6)
    assert list(fast["labels"]) == slow["labels"] and np.array_equal(fast["q"], slow["q"]) and fast["p"] is None
    f.write_text(f.read_text().replace("p7,", "p7,x", 1))
    with pytest.raises(cli.TargetError, match="row 9, column 'q1'"):
        cli.read_targets(f, 6)


def test_native_compensator_cartesian_targets_agree_with_python(puma_pair):
    from casadical.compensation_c import NativeCompensator
    from casadical.compile import compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    cal, nom = puma_pair
    c = Compensator(cal, nom)
    Q = np.random.default_rng(8).uniform(-1.5, 1.5, (300, 6))
    T = c.fk("cal", Q + 0.02)  # reachable poses near the seeds
    r = c.solver("cal", True).solve(Q, T)  # from these seeds (run() would seed with the nominal IK)
    nc = NativeCompensator(c)
    got = [nc.solve(qi, Ti) for qi, Ti in zip(Q, T)]
    assert [g[1] for g in got] == r.status.tolist()
    ok = r.status == "ok"
    assert ok.mean() > 0.95
    assert np.abs(np.array([g[0] for g in got])[ok] - r.q[ok]).max() <= 1e-10
    assert [g[2] for g in got] == r.iterations.tolist()


def test_cli_params_folder_source_transfer_and_tcp(tmp_path, problems_path):
    """--params DIR equals the calibrated model.txt; --source transfers; --tcp moves the matched point."""
    import pandas as pd

    pz = problems_path / "puma560"
    r = _cli("calibrate", pz / "model.txt", pz / "calibration.csv", "--out", tmp_path / "cal", "--no-figures")
    assert r.returncode == 0, r.stderr
    q = np.random.default_rng(9).uniform(-60, 60, (8, 6))
    tg = tmp_path / "j.csv"
    tg.write_text(
        "pose,"
        + ",".join(f"q{j + 1}" for j in range(6))
        + "\n"
        + "".join(f"{i}," + ",".join(f"{v:.6f}" for v in row) + "\n" for i, row in enumerate(q))
    )
    common = ["--nominal", pz / "model.txt", "--poses", pz / "calibration.csv", "--no-figures"]
    a = _cli("compensate", tmp_path / "cal" / "model.txt", tg, "--out", tmp_path / "a", *common)
    b = _cli("compensate", pz / "model.txt", tg, "--params", tmp_path / "cal", "--out", tmp_path / "b", *common)
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    va, vb = pd.read_csv(tmp_path / "a" / "compensated.csv"), pd.read_csv(tmp_path / "b" / "compensated.csv")
    qa, qb = va[[f"q{j}" for j in range(1, 7)]].to_numpy(), vb[[f"q{j}" for j in range(1, 7)]].to_numpy()
    assert np.abs(qa - qb).max() < 1e-6 and vb["sigma_pred_mm"].notna().all()  # 10-digit parameters.csv
    # transfer from the calibrated robot to itself: the taught joints come back
    t = _cli(
        "compensate",
        tmp_path / "cal" / "model.txt",
        tg,
        "--source",
        tmp_path / "cal" / "model.txt",
        "--out",
        tmp_path / "t",
        *common,
    )
    assert t.returncode == 0, t.stderr
    vt = pd.read_csv(tmp_path / "t" / "compensated.csv")
    assert np.abs(vt[[f"q{j}" for j in range(1, 7)]].to_numpy() - np.round(q, 6)).max() < 1e-7
    assert vt["error_before_mm"].max() < 1e-9
    # a production tool 100 mm out: other joints than for the calibrated tool point
    c = _cli("compensate", tmp_path / "cal" / "model.txt", tg, "--tcp", "0,0,100", "--out", tmp_path / "c", *common)
    assert c.returncode == 0, c.stderr
    vc = pd.read_csv(tmp_path / "c" / "compensated.csv")
    assert (vc["status"] == "ok").all()
    assert np.abs(vc[[f"q{j}" for j in range(1, 7)]].to_numpy() - qa).max() > 1e-3


def test_tcp_target_is_met_by_the_tcp_of_the_calibrated_chain(puma_pair):
    from casadical.compensation import tcp_model
    from casadical.kinematics import Kinematics

    cal, nom = puma_pair
    tcp = (10.0, -20.0, 150.0, 5.0, -3.0, 30.0)
    Q = np.random.default_rng(10).uniform(-1.2, 1.2, (20, 6))
    r = compensate(cal, nom, q=Q, tcp=tcp)
    ok = r.ok
    assert ok.mean() > 0.9
    ct = tcp_model(cal, tcp)
    T = Kinematics(ct).fk_batch(ct.eta_nominal, r.q_cmd[ok])
    nt = tcp_model(nom, tcp)
    Tn = np.einsum("ij,mjk->mik", r.T_reg, Kinematics(nt).fk_batch(nt.eta_nominal, Q[ok]))
    assert np.abs(T - Tn).max() < 1e-8  # pose matched (the model has orientation): position and rotation

"""Sockets, known distances and planes (casadical.observations.contacts) against Pinocchio truth.

A perturbed example-robot-data UR5 (every joint origin moved by up to ±2 mm / ±0.3°, scripts/robot_sweep.py's
perturbation) puts its tool tip into two sockets 50 mm apart, 35 configurations each found by a Newton solve
on the TRUE robot (Pinocchio), with the tip 0.01 mm off the socket's centre per axis (the socket's play):
joint readings only. The calibrated chain must reproduce the distances between fresh poses (the relative
accuracy: the base transform stays unknown) to ≤ 0.05 mm mean; the scale error is compared with its
Cramér–Rao standard deviation. A plane-contact set is recovered within its identifiable subspace.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from casadical.contact_data import has_contact_columns, load_contacts
from casadical.data import DataError
from casadical.kinematics import Kinematics
from casadical.measurements import Measurements
from casadical.observations.contacts import ContactGroup, Distance, FixedPointSetup, PlaneSetup
from casadical.problem import Options, prepare
from casadical.solvers import calibrate

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "problems" / "setups"
NOISE_MM, M_SOCKET, DISTANCE_MM, REALISATIONS = 0.01, 40, 50.0, 4
TOOL_MM = np.array([20.0, -10.0, 120.0])


def _sweep_module():
    spec = importlib.util.spec_from_file_location("robot_sweep", REPO / "scripts" / "robot_sweep.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["robot_sweep"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


class TrueUR5:
    """The perturbed UR5 (Pinocchio), its nominal casadical model and contact configurations by Newton."""

    def __init__(self, tmp: Path, seed: int = 1):
        pytest.importorskip("pinocchio", reason="pin (Pinocchio, test extra) not installed")
        from casadical.urdf import find_chain, import_urdf, read_urdf

        rs = _sweep_module()
        self.robot = rs.ROBOTS[1]
        assert self.robot.name == "ur5"
        src = rs.robots_dir() / self.robot.urdf
        self.rng = np.random.default_rng(seed)
        rs.perturb(src, tmp / "true.urdf", self.robot, self.rng)
        joints = [j.name for j in find_chain(read_urdf(src), self.robot.base, self.robot.tip) if j.type != "fixed"]
        self.pin = rs.PinFK(tmp / "true.urdf", joints)
        self.limits = self.pin.limits()
        self.model = import_urdf(src, self.robot.base, self.robot.tip, tool_mm=tuple(TOOL_MM)).model
        self.q_centre = np.array([0.3, -1.2, 1.5, -1.0, -1.4, 0.2])

    def points(self, Q: np.ndarray) -> np.ndarray:
        """True tool points (M, 3) mm in the robot's base frame."""
        return self.pin.points(np.atleast_2d(Q), self.robot.base, self.robot.tip, TOOL_MM)

    def solve(self, residual, q0: np.ndarray) -> np.ndarray | None:
        """Newton with minimum-norm steps (finite-difference Jacobian) for residual(p(q)) = 0."""
        q = q0.copy()
        for _ in range(30):
            p = self.points(q)[0]
            e = np.atleast_1d(residual(p))
            if np.linalg.norm(e) < 1e-10:
                return q
            h = 1e-7
            P = self.points(q + h * np.eye(len(q)))
            J = np.array([(np.atleast_1d(residual(pk)) - e) / h for pk in P]).T
            q = q - np.linalg.pinv(J) @ e
        return None

    def contact(self, residual_of_noise, n: int, spread: float = 1.2) -> np.ndarray:
        """``n`` configurations (rad) from random starts around q_centre, each with fresh noise."""
        out: list[np.ndarray] = []
        while len(out) < n:
            q = self.solve(residual_of_noise(), self.q_centre + self.rng.uniform(-spread, spread, 6))
            if q is not None and np.all(np.abs(q) < 2 * np.pi):
                out.append(q)
        return np.array(out)

    def fresh(self, n: int, spread: float | None = None) -> np.ndarray:
        """Fresh configurations: in the calibration's region (q_centre ± spread), or over the joint ranges."""
        if spread is not None:
            return self.q_centre + self.rng.uniform(-spread, spread, (n, 6))
        return self.rng.uniform(self.limits[:, 0], self.limits[:, 1], (n, 6))


@pytest.fixture(scope="module")
def ur5(tmp_path_factory):
    t = TrueUR5(tmp_path_factory.mktemp("ur5"))
    sA = t.points(t.q_centre)[0]
    sB = sA + DISTANCE_MM * np.array([0.6, 0.8, 0.0])

    def socket(s):
        def residual():
            tip = s + t.rng.normal(0, NOISE_MM, 3)  # a fresh offset of the tip in the socket per configuration
            return lambda p: p - tip

        return residual

    # independent realisations (configurations and noise): the accuracy is a mean over them, each within its
    # Cramér–Rao bound (one realisation's scale error is ±σ_D/D: up to 0.06 mm over 600 mm at 2σ)
    t.sets = [(t.contact(socket(sA), M_SOCKET), t.contact(socket(sB), M_SOCKET)) for _ in range(REALISATIONS)]
    t.QA, t.QB = t.sets[0]
    t.Qf = t.fresh(200, 1.2)  # the task's region: where the sockets were touched
    t.Pf = t.points(t.Qf)
    t.Qw = t.fresh(200)  # the whole workspace (the scale error grows with the distances)
    t.Pw = t.points(t.Qw)
    return t


def _sockets(t, distances):
    sig = np.full(M_SOCKET, NOISE_MM)
    groups = [ContactGroup("A", np.degrees(t.QA), sig), ContactGroup("B", np.degrees(t.QB), sig)]
    return FixedPointSetup(groups, distances)


def _no_main(model) -> Measurements:
    return Measurements(np.zeros((0, model.n_joints)), None, source="sockets")


def _fit(t, distances, method="two-step"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fixed-parameter warnings: checked in their own test
        return calibrate(t.model, _no_main(t.model), method, setups=[_sockets(t, distances)])


def _pair_errors(t, res, whole=False):
    """(distance errors of all pairs of fresh poses, true distances, the calibrated chain's points)."""
    Qf, Pf = (t.Qw, t.Pw) if whole else (t.Qf, t.Pf)
    robot = res.analysis.prep.model.chain_only()
    P = Kinematics(robot).positions(np.asarray(res.eta)[: robot.n_params], Qf)
    i, j = np.triu_indices(len(P), 1)
    d_true = np.linalg.norm(Pf[i] - Pf[j], axis=1)
    return np.linalg.norm(P[i] - P[j], axis=1) - d_true, d_true, P


def _cramer_rao(t, res, whole=False):
    """Cramér–Rao σ of the fresh pair distances (mean |error| = √(2/π)·σ per pair) and of the scale."""
    Qf = t.Qw if whole else t.Qf
    prep = res.analysis.prep
    eta = np.asarray(res.eta)[prep.free]
    _, J = prep.jacobian(eta)  # rows in σ units: (JᵀJ)⁻¹ is the covariance
    C = np.linalg.inv(J.T @ J)
    p, Jp = prep.kin.jacobian_batch(eta, Qf)
    P, Jp = p.reshape(-1, 3), Jp.reshape(len(Qf), 3, -1)
    i, j = np.triu_indices(len(P), 1)
    d = P[i] - P[j]
    dist = np.linalg.norm(d, axis=1)
    G = np.einsum("ka,kan->kn", d / dist[:, None], Jp[i] - Jp[j])
    sig_pair = np.sqrt(np.einsum("kn,nm,km->k", G, C, G))
    g_scale = (dist @ G) / (dist @ dist)
    return float(np.sqrt(2 / np.pi) * sig_pair.mean()), float(np.sqrt(g_scale @ C @ g_scale))


def test_two_sockets_50mm_apart_relative_accuracy_and_cramer_rao(ur5):
    print(f"\nUR5, 2 sockets {DISTANCE_MM:g} mm apart, {M_SOCKET} poses each, σ {NOISE_MM} mm, joint readings only:")
    means = []
    for k, (QA, QB) in enumerate(ur5.sets):
        ur5.QA, ur5.QB = QA, QB
        res = _fit(ur5, [Distance("A", "B", DISTANCE_MM)])
        assert res.success, res.message
        for whole in (False, True):
            err, d_true, _ = _pair_errors(ur5, res, whole)
            scale = float(np.sum((err + d_true) * d_true) / np.sum(d_true**2) - 1)
            cr_mean, cr_scale = _cramer_rao(ur5, res, whole)
            print(
                f"  set {k + 1}, fresh poses {'over the joint ranges' if whole else 'in the task region'}: pair "
                f"distance error mean {np.abs(err).mean():.4f} mm (Cramér–Rao {cr_mean:.4f}), scale error "
                f"{scale:+.2e} (Cramér–Rao σ {cr_scale:.2e}), mean distance {d_true.mean():.0f} mm"
            )
            assert abs(scale) < 4 * cr_scale  # the scale error is the Cramér–Rao bound's
            assert np.abs(err).mean() < 4 * cr_mean
            if not whole:
                means.append(np.abs(err).mean())
        prep = res.analysis.prep
        assert any("base transform cannot be determined" in m for m in prep.messages)
        assert not any("scale" in m for m in prep.messages)
    ur5.QA, ur5.QB = ur5.sets[0]
    print(f"  mean over the {len(means)} sets: {np.mean(means):.4f} mm")
    assert np.mean(means) <= 0.05


@pytest.mark.parametrize("method", ["two-step", "varpro", "standard", "scipy-lm"])
def test_every_solver_loop_fits_sockets(ur5, method):
    res = _fit(ur5, [Distance("A", "B", DISTANCE_MM)], method)
    assert res.success, res.message
    ref = _fit(ur5, [Distance("A", "B", DISTANCE_MM)])
    assert res.cost == pytest.approx(ref.cost, rel=1e-6)
    err, _, _ = _pair_errors(ur5, res)
    err_ref, _, _ = _pair_errors(ur5, ref)
    assert np.abs(err - err_ref).max() < 1e-4  # the same calibrated chain as two-step's (its test: accuracy)
    names = res.analysis.prep.model.names
    assert "setup.point.A.tx" in names and sum(n.startswith("setup.distance.A-B.r") for n in names) == 2


def test_without_a_distance_scale_and_base_are_named(ur5):
    setup = _sockets(ur5, [])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prep = prepare(ur5.model, _no_main(ur5.model), Options(), setups=[setup])
    msg = next(m for m in prep.messages if "cannot be determined" in m)
    assert "the base transform and the scale cannot be determined" in msg and "--distance" in msg
    gauge = [n for n in prep.fixed if n in msg]
    assert len(gauge) == 7  # 3 translations, 3 rotations of the base, 1 length for the scale
    assert {"base.tx", "base.ty", "base.tz", "base.rz", "base.ry", "base.rx"} <= set(gauge)
    res = _fit(ur5, [])
    assert res.success  # the fit does not collapse to zero lengths (all points in the one socket)
    err, d_true, _ = _pair_errors(ur5, res)
    scale = float(np.sum((err + d_true) * d_true) / np.sum(d_true**2) - 1)
    assert 1e-5 < abs(scale) < 0.02  # one length at its nominal value sets the scale: wrong by its error


def test_distance_with_sigma_is_a_linear_parameter_with_a_prior_row(ur5):
    res = _fit(ur5, [Distance("A", "B", DISTANCE_MM, 0.005)], "varpro")
    assert res.success, res.message
    prep = res.analysis.prep
    k = prep.free_model.names.index("setup.distance.A-B.tx")
    assert k in prep.free_model.trans_index  # linear: projected out with the translations
    assert prep.row_pose[-1] == -1 and prep.row_labels[-1] == "distance"
    se = res.std_errors["setup.distance.A-B.tx"]
    assert 0 < se < 0.005
    assert abs(res.eta[prep.model.names.index("setup.distance.A-B.tx")] - DISTANCE_MM) < 4 * se


def test_plane_contact_recovered_within_its_identifiable_subspace(ur5):
    """One plane: the offsets from the plane of fresh touching poses (what the rows can see) are recovered; the
    directions no plane row sees are fixed and named."""
    n_true = np.array([0.0, 0.0, 1.0])
    d_true = float(n_true @ ur5.points(ur5.q_centre)[0]) - 50.0

    def touch():
        off = ur5.rng.normal(0, NOISE_MM)
        return lambda p: n_true @ p - d_true - off

    Q = ur5.contact(touch, 80, spread=1.5)
    Qfresh = ur5.contact(lambda: lambda p: n_true @ p - d_true, 40, spread=1.5)
    setup = PlaneSetup([ContactGroup("table", np.degrees(Q), np.full(len(Q), NOISE_MM))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(ur5.model, _no_main(ur5.model), "two-step", setups=[setup])
    assert res.success, res.message
    prep = res.analysis.prep
    msgs = " ".join(prep.messages)
    assert "the base transform and the scale cannot be determined" in msgs
    assert {"base.tx", "base.ty", "base.tz"} <= set(prep.fixed)  # named and fixed, with the chain's others
    unseen = [n for n in prep.fixed if n in msgs]
    assert len(unseen) >= 7
    # the identifiable quantity: the distance from the plane of fresh touching poses
    model = prep.model
    th, ph, d = (res.eta[k] for k, n in enumerate(model.names) if n.startswith("setup.plane.table."))
    # the names say the parametrisation: n = R_y(ry)·R_x(rx)·ẑ (the normal's nearest axis z is not named)
    assert [n for n in model.names if n.startswith("setup.plane.")] == [
        f"setup.plane.table.{a}" for a in ("ry", "rx", "tx")
    ]
    Ry, Rx = (Rotation.from_euler(a, v).as_matrix() for a, v in (("y", th), ("x", ph)))
    np.testing.assert_allclose(setup.normal("table", th, ph), Ry @ Rx @ [0.0, 0.0, 1.0], atol=1e-12)
    n = setup.normal("table", th, ph)
    robot = model.chain_only()
    P = Kinematics(robot).positions(np.asarray(res.eta)[: robot.n_params], Qfresh)
    off = P @ n - d
    print(f"\nUR5 plane, 80 touches: fresh touching poses' offset from the plane mean |.| {np.abs(off).mean():.4f} mm")
    assert np.abs(off).mean() < 5 * NOISE_MM
    assert res.rank == prep.free_model.n_params


def test_plane_and_distance_jacobians_match_finite_differences(puma_model):
    rng = np.random.default_rng(0)
    qa, qb, qp = (rng.uniform(-90, 90, (8, 6)) for _ in range(3))
    sig = np.full(8, 0.02)
    setups = [
        FixedPointSetup([ContactGroup("A", qa, sig), ContactGroup("B", qb)], [Distance("A", "B", 50.0, 0.5)]),
        PlaneSetup([ContactGroup("P", qp)]),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prep = prepare(puma_model, _no_main(puma_model), Options(fix_unidentifiable=False), setups=setups)
    fm = prep.free_model
    eta = prep.eta0 + rng.normal(0, 0.01, fm.n_params)
    r, t = fm.split(eta)
    h = 1e-6
    for o in prep.observations:
        e, J = o.jacobian(prep.kin, eta, prep.Q)
        Jfd = np.column_stack(
            [
                (o.residual(prep.kin, eta + h * v, prep.Q) - o.residual(prep.kin, eta - h * v, prep.Q)) / (2 * h)
                for v in np.eye(len(eta))
            ]
        )
        np.testing.assert_allclose(J, Jfd, atol=1e-5 * max(1.0, np.abs(J).max()))
        s = o.separable(prep.kin, r, prep.Q)
        w = 1.0 if s["w"] is None else s["w"]
        np.testing.assert_allclose(w * (s["y"] - s["R"] @ t - s["c"]), e, atol=1e-9 * max(1.0, np.abs(e).max()))

        def pred(rr):
            sp = o.separable(prep.kin, rr, prep.Q)
            return w * (sp["R"] @ t + sp["c"])

        D = o.drc(prep.kin, r, t, prep.Q)
        Dfd = np.column_stack([(pred(r + h * v) - pred(r - h * v)) / (2 * h) for v in np.eye(len(r))])
        np.testing.assert_allclose(D, Dfd, atol=1e-5 * max(1.0, np.abs(D).max()))


# ------------------------------------------------------------------------------------------- data and CLI


def _cli(*args, cwd=REPO):
    return subprocess.run(
        [sys.executable, "-m", "casadical", *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def test_cli_sockets_with_a_distance_writes_the_setup(tmp_path):
    out = tmp_path / "cal"
    proc = _cli("calibrate", "puma560", DATA / "sockets.csv", "--distance", "A,B,50", "--out", out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    params = pd.read_csv(out / "parameters.csv").set_index("name")
    assert params.loc["setup.point.A.tx", "unit"] == "mm"
    assert params.loc["setup.distance.A-B.ry", "unit"] == "deg"  # u = R_y(ry)·R_x(rx)·ẑ: B − A is near +z
    truth = pd.read_csv(DATA / "truth.csv").set_index("name")["value"]
    A = params.loc[["setup.point.A.tx", "setup.point.A.ty", "setup.point.A.tz"], "estimate"].to_numpy(float)
    assert np.all(np.isfinite(A))
    assert "setup" not in (out / "model.txt").read_text()
    report = (out / "report.md").read_text()
    assert "the base transform cannot be determined" in report
    res = pd.read_csv(out / "residuals.csv")
    assert res["pose"].astype(str).str.startswith("A:").sum() == 30
    assert res["error_mm"].mean() < 0.05
    assert len(truth)


def test_cli_mixed_tracker_and_socket_rows(tmp_path):
    out = tmp_path / "mixed"
    proc = _cli("calibrate", "puma560", DATA / "mixed.csv", "--out", out, "--no-figures")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "cannot be determined" not in proc.stdout  # the tracker rows see the base and the scale
    res = pd.read_csv(out / "residuals.csv")
    poses = res["pose"].astype(str)
    assert poses.str.startswith("B:").sum() == 30 and (~poses.str.contains(":")).sum() == 20
    summary = pd.read_csv(out / "summary.csv").iloc[0]
    assert summary["status"].startswith("converged")
    truth = pd.read_csv(DATA / "truth.csv").set_index("name")["value"]
    params = pd.read_csv(out / "parameters.csv").set_index("name")
    for lab in "AB":
        est = params.loc[[f"setup.point.{lab}.t{a}" for a in "xyz"], "estimate"].to_numpy(float)
        assert np.abs(est - truth[[f"socket.{lab}.{a}" for a in "xyz"]].to_numpy()).max() < 0.05


def test_plane_file_reads_and_fits(tmp_path):
    out = tmp_path / "plane"
    proc = _cli("calibrate", "puma560", DATA / "plane.csv", "--out", out, "--no-figures")
    assert proc.returncode == 0, proc.stderr[-2000:]
    params = pd.read_csv(out / "parameters.csv").set_index("name")
    assert {"setup.plane.table.ry", "setup.plane.table.rx", "setup.plane.table.tx"} <= set(params.index)
    assert "the base transform and the scale cannot be determined" in proc.stdout
    # the report says what the rows are: one per touch of the plane (not "x, y, z per pose")
    n = len(pd.read_csv(DATA / "plane.csv"))
    assert re.search(rf"residual rows +{n} \(plane: {n} × 1 row\)", proc.stdout)


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "d.csv"
    p.write_text(text)
    return p


HEAD = "pose,q1,q2,q3,q4,q5,q6,x,y,z,point,plane,sigma_pos_mm\n"
Q6 = "1,2,3,4,5,6"


@pytest.mark.parametrize(
    ("body", "match"),
    [
        (f"1,{Q6},1,2,3,A,,0.01\n", r"row 2, column 'x': a point row has no measured value"),
        (f"1,{Q6},,,,A,T,0.01\n", r"row 2, columns 'point' and 'plane'"),
        ("1,1,2,x3,4,5,6,,,,A,,0.01\n", r"row 2, column 'q3'"),
        (f"1,{Q6},,,,A,,0.01\n2,{Q6},,,,A,,-1\n", r"row 3, column 'sigma_pos_mm'.*> 0"),
        (f"1,{Q6},,,,A,,0.01\n2,{Q6},,,,,,0.01\n", r"row 3, column 'x'"),
    ],
)
def test_bad_contact_rows_name_file_row_and_column(tmp_path, puma_model, body, match):
    p = _write(tmp_path, HEAD + body)
    with pytest.raises(DataError, match=match) as exc:
        load_contacts(p, puma_model)
    assert str(p) in str(exc.value)


def test_contact_columns_are_detected(tmp_path):
    assert has_contact_columns(DATA / "sockets.csv") and has_contact_columns(DATA / "plane.csv")
    assert not has_contact_columns(REPO / "problems" / "puma560" / "calibration.csv")
    d = load_contacts(DATA / "mixed.csv")
    assert d.M == 20 and [g.label for g in d.contacts.points] == ["A", "B"]
    assert d.contacts.points[0].sigma is not None and d.sigma_pos is not None


@pytest.mark.parametrize(
    ("flag", "match"),
    [("A,C,50", "no poses with point label 'C'"), ("A,B,-5", "finite and > 0"), ("A,B", "expected A,B,MM")],
)
def test_bad_distance_flags(tmp_path, flag, match):
    proc = _cli("calibrate", "puma560", DATA / "sockets.csv", "--distance", flag, "--out", tmp_path / "x")
    assert proc.returncode != 0
    assert match in proc.stderr, proc.stderr[-1500:]


def test_distances_must_form_a_tree():
    g = [ContactGroup(k, np.zeros((3, 6))) for k in "ABC"]
    with pytest.raises(ValueError, match="tree"):
        FixedPointSetup(g, [Distance("A", "B", 50), Distance("B", "C", 50), Distance("C", "A", 50)])
    with pytest.raises(ValueError, match="tree"):
        FixedPointSetup(g, [Distance("A", "B", 50), Distance("C", "B", 50)])

"""Observability indices, unidentifiable directions, singular start vs structural rank, CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from casadical.cli import main as cli_main
from casadical.identifiability import (
    identifiability_report,
    observability_indices,
    structural_rank,
    unidentifiable_directions,
)
from casadical.kinematics import Kinematics
from casadical.model import parse_model
from casadical.problems import gmf_theoretical, puma560


def test_observability_indices_on_a_diagonal_matrix():
    s = np.array([8.0, 4.0, 2.0, 0.5])
    m = 4
    J = np.vstack([np.diag(s), np.zeros((2, 4))])  # 6 × 4, singular values s
    sv = np.linalg.svd(J, compute_uv=False)
    ind = observability_indices(sv, m)
    assert ind["O1"] == pytest.approx((8 * 4 * 2 * 0.5) ** 0.25 / 2.0)
    assert ind["O2"] == pytest.approx(0.5 / 8)
    assert ind["O3"] == pytest.approx(0.5)
    assert ind["O4"] == pytest.approx(0.25 / 8)
    assert ind["O5"] == pytest.approx(1 / (1 / 8 + 1 / 4 + 1 / 2 + 2))
    assert observability_indices([3.0, 0.0], 2) == {k: 0.0 for k in ("O1", "O2", "O3", "O4", "O5")}
    with pytest.raises(ValueError):
        observability_indices([1.0], 0)


def test_directions_of_a_known_null_space():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(10, 3))
    J = np.column_stack([A, A[:, 0] * 2.0 - A[:, 1] * 0.5])  # col3 = 2 col0 − 0.5 col1
    dirs = unidentifiable_directions(J, ["a", "b", "c", "d"])
    assert len(dirs) == 1
    v = dirs[0].vector
    assert np.linalg.norm(J @ v) < 1e-10 * np.linalg.norm(v)
    names = [n for n, _ in dirs[0].terms]
    assert set(names) == {"a", "b", "d"}
    assert unidentifiable_directions(A, ["a", "b", "c"]) == []


@pytest.fixture(scope="module")
def puma():
    pb = puma560()
    return pb, Kinematics(pb.model), pb.data.q_internal(pb.model)


def test_puma_nominal_is_a_singular_start_not_structural(puma):
    pb, kin, Q = puma
    st = structural_rank(kin, pb.model, Q)
    assert st.rank_at_eta == pb.model.n_params - 2
    assert st.ranks_random == [pb.model.n_params] * 3
    assert st.structurally_identifiable and st.singular_at_eta
    assert "singular start" in st.verdict
    assert len(st.directions_at_eta) == 2 and st.directions_structural == []
    named = {n for d in st.directions_at_eta for n, _ in d.terms}
    assert named <= {"j6.rx", "j6.ry", "j6.tx", "j6.ty"}
    _, J0 = kin.jacobian_batch(pb.model.eta_nominal, Q)
    for d in st.directions_at_eta:  # δη along each leaves every position unchanged (first order)
        assert np.linalg.norm(J0 @ d.vector) < 1e-9 * np.linalg.norm(J0, 2) * np.linalg.norm(d.vector)


def _redundant_puma_text() -> str:
    """PUMA model with an extra identified translation along joint 3's axis (t,c,i,z before its r,a,k,z)."""
    from casadical.problems import problems_dir

    lines = (problems_dir() / "puma560" / "model.txt").read_text().splitlines()
    joints = [i for i, ln in enumerate(lines) if ln.strip().lower().startswith("r,a,k,z")]
    k = joints[2]
    return "\n".join(lines[:k] + ["t,c,i,z", "0"] + lines[k:]) + "\n"


def test_redundant_model_direction_is_named(puma):
    pb, _, Q = puma
    m = parse_model(_redundant_puma_text(), "puma_redundant")
    assert "j3.tz" in m.names
    kin = Kinematics(m)
    st = structural_rank(kin, m, Q)
    assert not st.structurally_identifiable
    assert st.rank == m.n_params - 1
    assert "structurally unidentifiable" in st.verdict
    (d,) = st.directions_structural
    coef = dict(d.terms)
    # translation along joint 3's axis is the next group's y translation (the axis after its x rotations)
    assert set(coef) >= {"j3.tz", "j4.ty"}
    assert abs(abs(coef["j3.tz"] / coef["j4.ty"]) - 1.0) < 0.05
    assert "j3.tz" in d.text and "j4.ty" in d.text


def test_identifiable_model_and_report_table():
    pb = gmf_theoretical(M=15)
    kin = Kinematics(pb.true_model)
    Q = pb.data.q_internal(pb.true_model)
    rep = identifiability_report(kin, pb.true_model, Q)
    st = rep.structural
    assert st.structurally_identifiable and not st.singular_at_eta and "identifiable" in st.verdict
    assert rep.M == 15 and rep.sv_J.size == 27 and rep.sv_Jp.size == 12
    assert rep.indices["J_scaled"]["O2"] == pytest.approx(rep.sv_J_scaled[-1] / rep.sv_J_scaled[0])
    df = rep.table()
    assert list(df.columns) == ["matrix", "quantity", "value", "unit", "definition"]
    assert df["unit"].notna().all()
    assert {"O1", "O2", "O3", "O4", "O5", "sigma_1", "structural_rank"} <= set(df.quantity)


def test_cli_identifiability(tmp_path, problems_path, capsys):
    out = tmp_path / "ident.csv"
    rc = cli_main(
        [
            "identifiability",
            str(problems_path / "puma560" / "model.txt"),
            str(problems_path / "puma560" / "calibration.csv"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "singular start" in text and "j6." in text and "O5" in text
    df = pd.read_csv(out)
    assert (df.quantity == "null_direction_2").any()
    rc = cli_main(
        [
            "identifiability",
            str(problems_path / "puma560" / "model.txt"),
            str(problems_path / "puma560" / "calibration.csv"),
            "--at",
            "random",
        ]
    )
    assert rc == 0
    assert "identifiable: J has full rank" in capsys.readouterr().out


def test_cli_identifiability_bad_input(tmp_path, problems_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("q1,q2\n1,2\n")
    rc = cli_main(["identifiability", str(problems_path / "puma560" / "model.txt"), str(bad)])
    assert rc == 1
    assert "joint columns" in capsys.readouterr().err


def test_pivot_columns_match_scipy_qr():
    """The hand-written column pivoting (no scipy import at CLI start) picks LAPACK geqp3's pivots."""
    import scipy.linalg

    from casadical.identifiability import _pivot_columns

    rng = np.random.default_rng(3)
    for k, N in [(1, 5), (2, 27), (3, 27), (6, 40), (4, 4)]:
        for _ in range(20):
            A = rng.normal(size=(k, N)) * rng.uniform(0.01, 10, N)
            ref = scipy.linalg.qr(A, pivoting=True)[2][:k]
            np.testing.assert_array_equal(_pivot_columns(A, k), ref)
    # an orthonormal null basis with a dominant entry per direction, as unidentifiable_directions sees
    V = np.linalg.qr(rng.normal(size=(27, 2)) + 5 * np.eye(27, 2))[0]
    np.testing.assert_array_equal(_pivot_columns(V.T, 2), scipy.linalg.qr(V.T, pivoting=True)[2][:2])


# ------------------------------------------------ nearly unidentifiable directions (issue 23 B, the iCub arm)


def _icub(tmp_path):
    """The iCub right arm imported from example-robot-data (π rounded to 3.1416 in its URDF), a truth ±1 mm /
    ±0.2° from nominal, 200 calibration poses with N(0, 0.017 mm) noise and 500 exact validation poses."""
    import warnings

    from conftest import erd_urdf

    import casadical as cc
    from casadical.data import write_measurements
    from casadical.synthetic import simulate_measurements

    urdf = erd_urdf("icub_description/robots/icub_reduced.urdf")
    model_path = tmp_path / "icub.txt"
    assert (
        cli_main(
            [
                "-q",
                "import-urdf",
                str(urdf),
                "--base",
                "chest",
                "--tip",
                "r_hand",
                "--identify",
                "full",
                "--tool",
                "30,20,10",
                "--out",
                str(model_path),
            ]
        )
        == 0
    )
    m = cc.load_model(model_path)
    rng = np.random.default_rng(1)
    eta = m.eta_nominal.copy()
    for i, p in enumerate(m.parameters):
        eta[i] += rng.uniform(-1, 1) if p.unit == "mm" else np.radians(rng.uniform(-0.2, 0.2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = simulate_measurements(m, 200, seed=2, noise_mm=0.017, noise="gaussian", eta=eta)
        val = simulate_measurements(m, 500, seed=7, eta=eta)
    write_measurements(cal, tmp_path / "cal.csv")
    return m, model_path, cal, val, eta


def test_icub_nearly_unidentifiable_named_by_identifiability(tmp_path, capsys):
    """'full rank 31' is true but misleading: four directions at 1e-7..1e-6 are named, with the remedy."""
    m, model_path, cal, _, _ = _icub(tmp_path)
    capsys.readouterr()
    assert (
        cli_main(["identifiability", str(model_path), str(tmp_path / "cal.csv"), "--out", str(tmp_path / "id.csv")])
        == 0
    )
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("warning: "))
    assert "4 nearly unidentifiable direction(s)" in line and "--fixed " in line and "j6.rx" in line
    table = pd.read_csv(tmp_path / "id.csv")
    near = table[table["quantity"].str.startswith("near_direction_")]
    assert len(near) == 4 and (near["value"] < 1e-5).all() and (near["value"] > 1e-8).all()
    # the thesis PUMA: its weakest direction is 2e-3, no warning
    capsys.readouterr()
    puma = Path(__file__).resolve().parents[1] / "problems" / "puma560"
    assert cli_main(["identifiability", str(puma / "model.txt"), str(puma / "calibration.csv")]) == 0
    assert "nearly unidentifiable" not in capsys.readouterr().out


@pytest.mark.parametrize("method", ["two-step", "varpro"])
def test_icub_fit_report_names_them_and_the_advice_holds(tmp_path, method):
    """The fit warns with the parameters and --fixed; following the advice converges in a few iterations,
    leaves no nearly unidentifiable direction and predicts fresh poses as well (within 2 %)."""
    import re
    import warnings

    from casadical.solvers import calibrate
    from casadical.solvers.common import _kinematics

    m, _, cal, val, _ = _icub(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(m, cal, method)
    assert res.success and len(res.extra["near_directions"]) == 4
    text = next(w for w in res.warnings if "nearly unidentifiable" in w)
    fixed = re.search(r"--fixed (\S+)", text).group(1).split(",")
    assert len(fixed) == 4 and set(fixed) <= set(m.names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res2 = calibrate(m, cal, method, fixed=fixed)
    assert res2.success and res2.iterations <= 6 and res2.extra["near_directions"] == []
    kin = _kinematics(m)

    def err(r):
        return float(np.sqrt(np.mean(np.sum((val.p - kin.positions(r.eta, val.q_internal(m))) ** 2, axis=1))))

    assert err(res2) < 1.02 * err(res) and err(res) < 0.01  # mm, against the truth

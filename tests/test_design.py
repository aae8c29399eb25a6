"""D-optimal pose selection and ``casadical design``."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from casadical.cli import main as cli_main
from casadical.data import write_measurements
from casadical.design import (
    design_poses,
    design_scaling,
    exchange_polish,
    information_logdet,
    pose_jacobians,
    round_design,
)
from casadical.kinematics import Kinematics
from casadical.problems import gmf_theoretical, puma560
from casadical.synthetic import simulate_measurements


@pytest.fixture(scope="module")
def gmf_design():
    pb = gmf_theoretical()
    kin = Kinematics(pb.model)
    cand = simulate_measurements(pb.true_model, 60, seed=7, kin=kin)
    Q = cand.q_internal(pb.model)
    res = design_poses(kin, pb.model, Q, 12, polish=True)
    return pb, kin, Q, res


def test_designed_beats_random(gmf_design):
    pb, kin, Q, res = gmf_design
    Js = pose_jacobians(kin, res.eta, Q)
    D = design_scaling(Js, 12)
    assert res.indices.size == 12 and np.unique(res.indices).size == 12
    assert res.logdet == pytest.approx(information_logdet(Js, res.indices, D))
    rng = np.random.default_rng(0)
    rand = [information_logdet(Js, rng.choice(len(Q), 12, replace=False), D) for _ in range(50)]
    assert res.logdet > max(rand)
    assert res.logdet >= res.logdet_rounded - 1e-9  # the polish never loses
    assert res.logdet <= res.logdet_relaxation + 1e-3  # the relaxation bounds every design
    assert 0.5 < res.efficiency <= 1.0
    assert res.weights.sum() == pytest.approx(12, rel=1e-4)
    assert res.at == "given" and not res.messages


def test_exchange_reaches_a_local_optimum(gmf_design):
    pb, kin, Q, res = gmf_design
    As = pose_jacobians(kin, res.eta, Q) * design_scaling(pose_jacobians(kin, res.eta, Q), 12)
    idx, swaps = exchange_polish(As, res.indices)
    assert swaps == 0 and np.array_equal(idx, res.indices)
    worst = round_design(-res.weights, 12)  # the 12 smallest weights
    idx2, swaps2 = exchange_polish(As, worst)
    assert swaps2 > 0 and information_logdet(As, idx2) > information_logdet(As, worst)


def test_bad_k_and_singular_point():
    pb = puma560()
    kin = Kinematics(pb.model)
    Q = pb.data.q_internal(pb.model)
    with pytest.raises(ValueError, match="3K"):
        design_poses(kin, pb.model, Q, 8)
    with pytest.raises(ValueError, match="only 24"):
        design_poses(kin, pb.model, Q, 30)
    res = design_poses(kin, pb.model, Q, 10, polish=False)  # nominal PUMA: J singular → random point
    assert res.at == "random" and "singular" in res.messages[0]
    assert np.isfinite(res.logdet)


def test_cli_design_writes_k_rows(tmp_path, problems_path, capsys):
    pb = gmf_theoretical()
    cand = simulate_measurements(pb.true_model, 40, seed=3)
    cand.p = None  # a candidate set: joint values only
    cand.R = None
    path = tmp_path / "cand.csv"
    write_measurements(cand, path)
    out = tmp_path / "chosen.csv"
    model = problems_path / "gmf_sr110" / "model.txt"
    rc = cli_main(["design", str(model), str(path), "-k", "11", "--polish", "--out", str(out)])
    assert rc == 0
    assert "D-efficiency" in capsys.readouterr().out
    rows = list(csv.reader(out.open()))
    src = list(csv.reader(path.open()))
    assert rows[0] == src[0] and len(rows) == 12
    assert all(r in src[1:] for r in rows[1:])
    rc = cli_main(["design", str(model), str(path), "-k", "5"])
    assert rc == 1 and "3K" in capsys.readouterr().err


def test_design_keeps_candidates_inside_the_joint_limits(gmf_design):
    """Model file v2 limits: a candidate outside them is never chosen; the note says how many were left out."""
    from dataclasses import replace

    from casadical.model import RobotModel

    pb, _, Q, _ = gmf_design
    lim_deg = 45.0
    els = [
        replace(e, lower=-lim_deg, upper=lim_deg) if (e.is_active and e.name == "q2") else e for e in pb.model.elements
    ]
    model = RobotModel(pb.model.flags, tuple(els), "limited")
    inside = np.abs(np.degrees(Q[:, 1])) <= lim_deg
    assert 12 <= inside.sum() < len(Q)
    res = design_poses(Kinematics(model), model, Q, 12, polish=True)
    assert inside[res.indices].all() and res.indices.size == 12
    assert any(f"{(~inside).sum()} of the {len(Q)} candidate poses are outside" in m for m in res.messages)
    assert res.weights[~inside].max() == 0.0
    few = Q[np.flatnonzero(inside)[:3].tolist() + np.flatnonzero(~inside).tolist()]
    with pytest.raises(ValueError, match="only 3 of the .* inside the model's joint limits, fewer than K = 12"):
        design_poses(Kinematics(model), model, few, 12)

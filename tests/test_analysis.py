"""The analysis layer (casadical/analysis.py): a result holds values, one rank definition, formatting apart."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings

import numpy as np
import pytest

import casadical as cc
from casadical.analysis import FitAnalysis, PoseResiduals, fit_rank, residuals
from casadical.identifiability import identifiability_report
from casadical.report import residual_frame, residual_table, summary_table
from casadical.solvers import calibrate
from casadical.solvers.rows import DEFAULT_ANALYSIS_SIGMA, StackedKinematics
from casadical.synthetic import simulate_measurements

ORIENT = cc.problems.problems_dir() / "puma560" / "model_orientation.txt"


def _quiet(fn, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*a, **k)


@pytest.fixture(scope="module")
def full_pose():
    model = cc.load_model(ORIENT)
    rng = np.random.default_rng(1)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += rng.normal(0, np.radians(0.1), model.n_rot)
    eta[model.trans_index] += rng.normal(0, 0.5, model.n_trans)
    meas = simulate_measurements(model, 40, seed=2, noise_mm=0.05, noise="gaussian", eta=eta, noise_rot_deg=0.01)
    return model, meas


def _summary(res, model, meas):
    return summary_table([res], residual_table([res], model, cc.Kinematics(model), {"calibration": meas}))


@pytest.mark.parametrize("orientation", ["joint", "separate"])
def test_full_pose_rank_is_full_and_shared(full_pose, orientation):
    """summary.csv, the fit report and `casadical identifiability` (orientation rows) agree: full rank 30.

    The position-only Jacobian gave 27 of 30 here: it cannot see the three tool rotations.
    """
    model, meas = full_pose
    res = _quiet(calibrate, model, meas, "two-step", orientation=orientation)
    assert res.success
    s = _summary(res, model, meas)
    assert int(s["rank"].iloc[0]) == int(s["n_free"].iloc[0]) == model.n_params == 30
    assert re.search(r"rank of J at the solution +30 of 30 free \(full\)", res.report())
    sk = StackedKinematics(cc.Kinematics(model), *DEFAULT_ANALYSIS_SIGMA)
    rep = identifiability_report(sk, model, meas.q_internal(model), res.eta)
    assert rep.structural.rank_at_eta == res.rank


def test_position_only_rank_unchanged(full_pose):
    model, meas = full_pose
    res = _quiet(calibrate, model, meas, "two-step", orientation="none")
    assert res.rank == res.n_free == 27
    pos = model.with_known(model.tool_rotation_names)  # what positions can identify
    keep = np.isin(model.names, pos.names)
    rep = identifiability_report(cc.Kinematics(pos), pos, meas.q_internal(model), res.eta[keep])
    assert rep.structural.rank_at_eta == res.rank


@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_real_arms_full_pose_rank(robot):
    """The issue's cases: summary.csv said 27 of 30 (UR5) and 31 of 34 (Panda) on full-pose data."""
    from conftest import erd_urdf

    from casadical.urdf import import_urdf

    rel, base, tip = {
        "ur5": ("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0"),
        "panda": ("panda_description/urdf/panda.urdf", "panda_link0", "panda_link8"),
    }[robot]
    m = import_urdf(erd_urdf(rel), base, tip, tool_mm=(20, -10, 118), measure="pose").model
    eta = m.eta_nominal + np.random.default_rng(0).normal(0, 1e-3, m.n_params)
    meas = simulate_measurements(m, 60, seed=5, noise_mm=0.01, eta=eta, noise_rot_deg=0.005, noise="gaussian")
    res = _quiet(calibrate, m, meas, "two-step", orientation="joint")
    s = _summary(res, m, meas)
    assert res.success and int(s["rank"].iloc[0]) == int(s["n_free"].iloc[0]) == {"ur5": 30, "panda": 34}[robot]


def test_analysis_is_lazy_and_overridable(puma_model):
    pb = cc.puma560()
    res = calibrate(pb.model, pb.data, "two-step")
    a = res.analysis
    assert isinstance(a, FitAnalysis) and a.result is res
    assert not any(a.computed(k) for k in ("rank", "conditioning", "uncertainty"))
    assert res.rank == 27 and a.computed("rank") and not a.computed("uncertainty")
    from casadical.analysis import conditioning_at

    c = conditioning_at(a.prep, res.eta[a.prep.free])
    assert res.conditioning == pytest.approx(c, rel=1e-12)
    assert fit_rank(a.prep, res) == 27
    res.rank, res.conditioning, res.uncertainty = 5, {"cond_J": 1.0}, None
    assert (res.rank, res.conditioning, res.uncertainty) == (5, {"cond_J": 1.0}, None)
    bare = cc.CalibrationResult("x", False, "failed", "", np.zeros(1), np.zeros(1), ["a"], 0.0)
    assert (bare.rank, bare.conditioning, bare.uncertainty, bare.analysis) == (0, {}, None, None)


def test_residual_table_is_residual_frame_of_the_analysis(puma_model):
    pb = cc.puma560()
    res = calibrate(pb.model, pb.data, "two-step")
    kin, sets = cc.Kinematics(pb.model), {"calibration": pb.data, "validation": None}
    computed = residuals([res], pb.model, kin, sets, include_start=True)
    assert [(r.method, r.set) for r in computed] == [("start", "calibration"), ("two-step", "calibration")]
    old = residual_table([res], pb.model, kin, sets, include_start=True)
    new = residual_frame(computed)
    assert old.equals(new)
    # the frame formats what it is given, flags included: no kinematics, no outlier test
    fake = PoseResiduals(
        "m", "", "calibration", np.arange(2), np.array([[3.0, 4.0, 0.0], [0, 0, 0]]), None, np.array([True, False])
    )
    df = residual_frame([fake])
    assert list(df["error_mm"]) == [5.0, 0.0] and list(df["outlier"]) == [True, False]
    assert "rot_error_deg" not in df


def test_analysis_layer_imports_no_solver():
    """Importing the analysis layer and the result type loads no solver module (and result.py nothing else)."""
    code = (
        "import sys, casadical.result, casadical.analysis, casadical.conditioning, casadical.identifiability,"
        " casadical.uncertainty, casadical.design, casadical.assess, casadical.report\n"
        "print(sorted(m for m in sys.modules if m.startswith('casadical.solvers')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    code = "import sys, casadical.result\nprint(sorted(m for m in sys.modules if m.startswith('casadical')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['casadical', 'casadical.result']"


def test_one_pose_threshold():
    import casadical.uncertainty as unc
    from casadical.solvers import common

    assert unc.DENSE_POSES == common.DENSE_POSES == 20_000


@pytest.mark.parametrize("orientation", ["joint", "none"])
def test_rank_on_a_pose_subset_above_rank_poses(full_pose, orientation):
    """More poses than RANK_POSES: the rank is decided on the fixed pose subset (analysis._pose_subset builds a
    smaller prepared problem); it must come out full, as on all poses (a TypeError from Prepared once)."""
    from casadical.limits import RANK_POSES

    model, _ = full_pose
    rng = np.random.default_rng(3)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += rng.normal(0, np.radians(0.1), model.n_rot)
    meas = simulate_measurements(
        model, RANK_POSES + 300, seed=4, noise_mm=0.05, noise="gaussian", eta=eta, noise_rot_deg=0.01
    )
    res = _quiet(calibrate, model, meas, "two-step", orientation=orientation, sigma_pos=0.05, sigma_rot=0.01)
    assert res.success, res.message
    assert res.analysis.prep.extra.get("rank_index") is not None  # the subset path was taken
    assert res.rank == res.n_free + (len(res.analysis.prep.orientation_params) if orientation != "none" else 0)


def test_fit_statistics_residuals_reused_only_for_their_own_set(monkeypatch):
    """From REUSE_POSES poses on the residual table takes the fit statistics' position residuals: the same
    bits as computing them again, and never those of another set of the same size."""
    import casadical.fit_quality as fq
    from casadical.pipeline import calibration_tables

    pu = cc.puma560()
    truth = pu.model.with_parameters(pu.model.eta_nominal + 1e-3)
    cal = simulate_measurements(truth, 12_000, seed=3, noise_mm=0.01, noise="gaussian")
    other = simulate_measurements(truth, 12_000, seed=4, noise_mm=0.01, noise="gaussian")

    import casadical.analysis as an

    calls = []
    real = an.position_errors
    monkeypatch.setattr(
        an, "position_errors", lambda kin, model, eta, meas: calls.append(meas) or real(kin, model, eta, meas)
    )

    def frame(reuse: bool):
        monkeypatch.setattr(fq, "REUSE_POSES", 10_000 if reuse else 10**9)
        calls.clear()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results, tables, _ = calibration_tables(pu.model, cal, None, ["two-step"])
        assert "_position_errors" not in results[0].extra  # taken (and dropped) by the residual table
        assert sum(m is cal for m in calls) == (0 if reuse else 1)
        return results[0], tables["residuals"]

    res, reused = frame(True)
    _, computed = frame(False)
    cols = ["dx_mm", "dy_mm", "dz_mm", "error_mm"]
    assert np.array_equal(reused[cols].to_numpy(), computed[cols].to_numpy())
    # residuals of another set of the same size at the same η: recomputed, not taken
    kin = cc.Kinematics(pu.model)
    wrong = res.extra.setdefault(
        "_position_errors", other.p - kin.positions(res.eta, pu.model.joints_to_internal(other.q))
    )
    (mine,) = residuals([res], pu.model, kin, {"calibration": cal})
    assert not np.array_equal(mine.position, wrong)
    assert np.array_equal(mine.position, computed[cols[:3]].to_numpy())

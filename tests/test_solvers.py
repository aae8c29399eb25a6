"""Every solver on every test problem (one parametrised suite, like scipy's mixins)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import casadical as cc
from casadical.model import parse_model
from casadical.solvers import METHODS, Options, calibrate, prepare, solve_prepared
from casadical.solvers.common import project_out, separable_pieces
from casadical.solvers.varpro import golub_pereyra_jacobian, kaufman_jacobian
from casadical.synthetic import simulate_measurements

# every solver configuration that must reach the optimum on the test problems
CONFIGS = [
    ("two-step", {}),
    ("standard", {}),
    ("standard", {"scaling": "thesis"}),
    ("standard", {"scaling": "column-norm"}),
    ("standard", {"linear_solver": "normal"}),
    ("varpro", {}),
    ("varpro", {"jacobian": "kaufman"}),
    ("ipopt", {}),
    ("ipopt", {"hessian": "gauss-newton"}),
    ("scipy-lm", {}),
]
IDS = [m + "".join(f"-{v}" for v in o.values()) for m, o in CONFIGS]


@pytest.fixture(scope="module")
def gmf_clean():
    return cc.gmf_theoretical(M=30, seed=1)


@pytest.fixture(scope="module")
def gmf_noisy():
    return cc.gmf_theoretical(M=40, seed=2, noise_mm=0.2)


@pytest.fixture(scope="module")
def puma():
    return cc.puma560()


@pytest.fixture(scope="module")
def references(gmf_noisy, puma):
    """Reference optima by the damped varpro solver with tight tolerances."""
    return {
        "gmf": calibrate(gmf_noisy.model, gmf_noisy.data, "varpro"),
        "puma": calibrate(puma.model, puma.data, "varpro"),
    }


@pytest.mark.parametrize("method,opts", CONFIGS, ids=IDS)
class TestEverySolver:
    def test_gmf_noise_free_recovers_truth(self, gmf_clean, method, opts):
        res = calibrate(gmf_clean.model, gmf_clean.data, method, **opts)
        assert res.success, res.message
        err = np.abs(res.eta - gmf_clean.eta_true)
        assert err.max() < 1e-8, dict(zip(res.names, err))
        assert res.cost < 1e-12

    def test_gmf_noisy_same_optimum(self, gmf_noisy, references, method, opts):
        ref = references["gmf"]
        res = calibrate(gmf_noisy.model, gmf_noisy.data, method, **opts)
        assert res.success, res.message
        assert abs(res.cost - ref.cost) <= 1e-9 * ref.cost
        assert np.max(np.abs(res.eta - ref.eta)) < 1e-6

    def test_puma_same_cost(self, puma, references, method, opts):
        ref = references["puma"]
        res = calibrate(puma.model, puma.data, method, **opts)
        assert res.success, res.message
        assert abs(res.cost - ref.cost) <= 1e-8 * ref.cost
        # the calibrated model is far better than the nominal one (13-35 mm)
        assert np.sqrt(2 * res.cost / puma.data.M) < 1.0

    def test_result_fields(self, gmf_clean, method, opts):
        res = calibrate(gmf_clean.model, gmf_clean.data, method, **opts)
        assert res.method == method
        assert res.iterations > 0 and res.time_s > 0 and res.nfev > 0
        assert res.history and "cost" in res.history[0]
        for k in ("cond_J", "cond_Jp", "cond_RB", "cond_J_eig", "cond_Jp_eig", "cond_RB_eig"):
            assert np.isfinite(res.conditioning[k]), k
        assert np.isclose(res.conditioning["cond_J_eig"], res.conditioning["cond_J"] ** 2, rtol=1e-6)
        assert len(res.eta) == len(res.names) == gmf_clean.model.n_params


def test_conditioning_ordering(puma, references):
    c = references["puma"].conditioning
    assert c["cond_RB"] < c["cond_Jp"] < c["cond_J"]
    assert 1 <= c["cond_RB"] < 20


def test_two_step_pseudo_jacobian_is_kaufman(gmf_noisy):
    """J_p of eq. 4.7–4.9, built literally, equals (minus) Kaufman's projected Jacobian."""
    m = gmf_noisy.model
    prep = prepare(m, gmf_noisy.data, Options())
    kin, Q, y = prep.kin, prep.Q, prep.y
    r, _ = m.split(m.eta_nominal)
    sp = separable_pieces(kin, m, r, Q, y)
    RB, t = sp["RB"], sp["t"]
    Dm = kin.drc_batch(r, t, Q)  # ∂R_B/∂r t + ∂c_B/∂r
    dt_dr = np.linalg.lstsq(RB, -Dm, rcond=None)[0]  # eq. 4.9
    Jp_literal = Dm + RB @ dt_dr  # eq. 4.8
    JK, _ = kaufman_jacobian(kin, r, Q, y)
    np.testing.assert_allclose(Jp_literal, -JK, rtol=1e-9, atol=1e-9 * np.abs(JK).max())
    np.testing.assert_allclose(project_out(Dm, sp["Q"]), Jp_literal, atol=1e-9 * np.abs(JK).max())


def test_golub_pereyra_matches_finite_differences(gmf_noisy):
    """The full GP Jacobian is the exact derivative of the projected residual."""
    m = gmf_noisy.model
    prep = prepare(m, gmf_noisy.data, Options())
    kin, Q, y = prep.kin, prep.Q, prep.y
    r, _ = m.split(m.eta_nominal)
    J, _ = golub_pereyra_jacobian(kin, r, Q, y)
    h = 1e-6
    fd = np.empty_like(J)
    for j in range(len(r)):
        e = np.zeros_like(r)
        e[j] = h
        fd[:, j] = (separable_pieces(kin, m, r + e, Q, y)["rho"] - separable_pieces(kin, m, r - e, Q, y)["rho"]) / (
            2 * h
        )
    np.testing.assert_allclose(J, fd, atol=1e-6 * np.abs(fd).max())
    JK, _ = kaufman_jacobian(kin, r, Q, y)
    assert np.abs(J - JK).max() > 1e-6 * np.abs(J).max()  # the extra GP term is not negligible here


def _redundant_puma_text() -> str:
    """PUMA model with an extra identified translation along joint 3's axis (redundant)."""
    text = (cc.problems.problems_dir() / "puma560" / "model.txt").read_text().splitlines()
    i = next(k for k, l in enumerate(text) if l.strip() == "! joint three")
    return "\n".join(text[: i + 1] + ["t,c,i,z", "5.0"] + text[i + 1 :]) + "\n"


@pytest.mark.parametrize("method", METHODS)
def test_redundant_model_calibrates(method, puma):
    m = parse_model(_redundant_puma_text(), "redundant_puma.txt")
    assert m.n_params == 28
    with pytest.warns(UserWarning, match="unidentifiable"):
        res = calibrate(m, puma.data, method)
    assert res.success, res.message
    assert len(res.fixed) == 1
    assert any("unidentifiable" in w for w in res.warnings)
    ref = calibrate(puma.model, puma.data, "varpro")
    assert abs(res.cost - ref.cost) <= 1e-7 * ref.cost


def test_singular_start_is_not_unidentifiable(puma):
    prep = prepare(puma.model, puma.data, Options())
    assert prep.singular_start
    assert prep.fixed == []
    assert any("singular start" in s for s in prep.messages)


@pytest.mark.parametrize("method", ["two-step", "standard"])
def test_diverging_start_reported(method):
    """A start far away: undamped Gauss–Newton must say it did not converge, not crash."""
    true = cc.load_model(cc.problems.problems_dir() / "gmf_sr110" / "nominal.txt")
    data = simulate_measurements(true, 30, seed=3)
    rng = np.random.default_rng(3)  # a start 120° / 5 m off from which undamped Gauss–Newton fails
    eta = true.eta_nominal.copy()
    eta[true.rot_index] += rng.choice([-1, 1], true.n_rot) * np.radians(120)
    eta[true.trans_index] += rng.choice([-1, 1], true.n_trans) * 5000.0
    start = true.with_parameters(eta)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(start, data, method, max_iter=50, **({"fallback": False} if method == "two-step" else {}))
    assert not res.success
    assert res.status.startswith(("diverged", "not converged"))
    assert res.message
    # the damped method gets there from the same start
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ok = calibrate(start, data, "varpro", max_iter=200)
    assert ok.success and ok.cost < 1e-12


def test_nonfinite_data_never_raises_in_solver():
    """Blow-up detection: a tiny blowup threshold forces the diverged status."""
    pr = cc.gmf_theoretical(M=20, seed=4)
    res = calibrate(pr.model, pr.data, "two-step", blowup=1e-30)
    assert not res.success
    assert res.status.startswith("diverged")


def test_tool_orientation_identified_with_orientation_data():
    """With a,a,a flags and r11..r33, the tool rotations are found in a separate step (sec. 4.3)."""
    text = (cc.problems.problems_dir() / "gmf_sr110" / "nominal.txt").read_text()
    text = text.replace("n,n,n,a,a,a", "a,a,a,a,a,a")
    # tool rotations after the tool translations (eq. 2.3): positions do not depend on them
    text = text.replace("! the end", "r,c,i,x\n0\nr,c,i,y\n0\nr,c,i,z\n0\n! the end")
    true = parse_model(text, "gmf_orient.txt")
    assert true.tool_rotation_names[-3:] == ["tool.rx", "tool.ry", "tool.rz"]
    names = true.tool_rotation_names[-3:]
    eta = true.eta_nominal.copy()
    for n, v in zip(names, (0.01, -0.02, 0.015)):
        eta[true.names.index(n)] = v
    data = simulate_measurements(true, 30, seed=5, eta=eta)
    start = true  # tool rotations start at 0
    for method in ("two-step", "standard"):
        res = calibrate(start, data, method)
        assert res.success, res.message
        for n, v in zip(names, (0.01, -0.02, 0.015)):
            assert abs(res.parameter(n) - v) < 1e-8, (method, n)
    # without orientation data they stay at nominal, with a message
    pos_only = cc.Measurements(data.q, data.p, None, None, "pos-only")
    res = calibrate(start, pos_only, "two-step")
    assert res.success
    assert all(res.parameter(n) == 0.0 for n in names)
    assert any("cannot be identified from positions" in w for w in res.warnings)


def test_float32_standard_converges_to_single_precision_level(puma):
    """float32 normal equations (residuals still in double) on the PUMA: Gauss–Newton's
    self-correction reaches the optimum to the float32 stopping level (xtol = ftol = 1e-6)."""
    ref = calibrate(puma.model, puma.data, "varpro")
    res = calibrate(puma.model, puma.data, "standard", linear_solver="normal", precision="float32", max_iter=50)
    assert res.success, res.message
    assert res.options["precision"] == "float32"
    assert abs(res.cost / ref.cost - 1) < 1e-6
    assert any(h.get("solve", "").startswith("normal") for h in res.history[1:])


def test_unknown_method_and_options():
    pr = cc.gmf_theoretical(M=10, seed=0)
    with pytest.raises(ValueError, match="unknown method"):
        calibrate(pr.model, pr.data, "newton")
    with pytest.raises(ValueError, match="scaling"):
        calibrate(pr.model, pr.data, "standard", scaling="weird")
    with pytest.raises(cc.DataError, match="joint"):
        other = cc.load_model(cc.problems.problems_dir() / "arm7" / "model.txt")
        calibrate(other, pr.data, "two-step")


def test_solve_prepared_reuse(gmf_clean):
    prep = prepare(gmf_clean.model, gmf_clean.data, Options())
    a = solve_prepared(prep, "two-step")
    b = solve_prepared(prep, "two-step")
    np.testing.assert_array_equal(a.eta, b.eta)


@pytest.mark.parametrize("backend", ["gram", "dense"])
def test_two_step_with_a_fixed_parameter_converges_like_varpro(backend):
    """The README's example (PUMA, tool.tz fixed, max_iter 50): the undamped step overshoots at iteration 5
    (without the fallback: iteration limit, nothing written); the damped Golub–Pereyra continuation converges,
    to varpro's optimum within 0.05 standard errors."""
    m = cc.load_model(cc.problems.problems_dir() / "puma560" / "model.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = cc.load_measurements(cc.problems.problems_dir() / "puma560" / "calibration.csv", m)
        plain = calibrate(m, d, "two-step", fixed=["tool.tz"], max_iter=50, backend=backend, fallback=False)
        res = calibrate(m, d, "two-step", fixed=["tool.tz"], max_iter=50, backend=backend)
        ref = calibrate(m, d, "varpro", fixed=["tool.tz"], max_iter=200, gtol=1e-10)
    assert not plain.success and plain.status.startswith("not converged")
    assert res.success and res.method == "two-step" and res.extra["fallback"]["iteration"] == 5
    assert "raised the cost" in res.message and res.iterations <= 50
    assert res.cost == pytest.approx(ref.cost, rel=1e-4)
    se = np.array([ref.std_errors[n] for n in m.names if n != "tool.tz"])
    diff = (m.eta_to_file_units(res.eta) - m.eta_to_file_units(ref.eta))[[n != "tool.tz" for n in m.names]]
    assert np.max(np.abs(diff) / se) < 0.05


def test_thesis_runs_never_fall_back():
    """The fallback changes nothing where the thesis's method works: PUMA and GMF, the same iterations."""
    m = cc.load_model(cc.problems.problems_dir() / "puma560" / "model.txt")
    g = cc.gmf_theoretical(M=30, seed=0, noise_mm=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = cc.load_measurements(cc.problems.problems_dir() / "puma560" / "calibration.csv", m)
        for model, data in ((m, d), (g.model, g.data)):
            a = calibrate(model, data, "two-step")
            b = calibrate(model, data, "two-step", fallback=False)
            assert a.success and "fallback" not in a.extra
            assert a.iterations == b.iterations and a.cost == pytest.approx(b.cost, rel=1e-12)


def _icub_problem():
    """iCub right arm (its URDF rounds π to 3.1416: consecutive axes 7e-6 rad from parallel), full
    identification, a truth ±1 mm / ±0.2° from nominal, 200 poses, N(0, 0.017 mm) noise."""
    from conftest import erd_urdf

    from casadical.urdf import import_urdf

    urdf = erd_urdf("icub_description/robots/icub_reduced.urdf")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = import_urdf(urdf, "chest", "r_hand", (30.0, 20.0, 10.0), "full", "position").model
    rng = np.random.default_rng(1)
    eta = m.eta_nominal.copy()
    for i, p in enumerate(m.parameters):
        eta[i] += rng.uniform(-1, 1) if p.unit == "mm" else np.radians(rng.uniform(-0.2, 0.2))
    return m, simulate_measurements(m, 200, seed=2, noise_mm=0.017, noise="gaussian", eta=eta), eta


@pytest.mark.parametrize("method", ["two-step", "varpro"])
def test_nearly_unidentifiable_icub_converges(method):
    """Both hit the iteration limit before (two-step crawling at 0.0228 mm RMS); now they converge, to a cost
    no higher than the truth's (the least-squares optimum is below it) and equal to each other's."""
    m, data, eta_true = _icub_problem()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(m, data, method)
        prep = prepare(m, data, Options())
    assert res.success, res.message
    assert "nearly unidentifiable" in res.message or "fallback" in res.extra
    assert res.cost <= prep.cost(eta_true[prep.free]) * 1.0001
    assert np.sqrt(2 * res.cost / (3 * data.M)) < 0.0162  # mm per coordinate: the noise floor (0.017·√(569/600))


def test_tool_point_just_off_the_last_axis_two_step_converges():
    """PUMA truth with the tool point 1e-3 mm off j6's axis (2000 poses, σ 0.05 mm): the thesis's two-step
    crawls to its iteration limit (30 000 poses: the same); with the fallback it converges to varpro's cost."""
    m = cc.load_model(cc.problems.problems_dir() / "puma560" / "model.txt")
    eta = m.eta_nominal.copy()
    rng = np.random.default_rng(4)
    for i, p in enumerate(m.parameters):
        eta[i] += rng.uniform(-0.5, 0.5) if p.unit == "mm" else np.radians(rng.uniform(-0.05, 0.05))
    eta[m.names.index("tool.tx")], eta[m.names.index("tool.ty")] = 1e-3, 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = simulate_measurements(m, 2000, seed=5, noise_mm=0.05, noise="gaussian", eta=eta)
        plain = calibrate(m, d, "two-step", fallback=False)
        res = calibrate(m, d, "two-step")
        ref = calibrate(m, d, "varpro")
    assert not plain.success and plain.iterations == 100
    assert res.success and ref.success and res.iterations < 40
    assert res.cost == pytest.approx(ref.cost, rel=1e-7)
    assert res.extra["near_directions"] and all("j6." in t for t in res.extra["near_directions"])


def test_fallback_rescues_two_step_on_small_clean_puma_sets():
    """30 clean Gaussian PUMA poses (nominal truth, tool on j6's axis), 20 seeds: the thesis's two-step alone
    hits its iteration limit on some; with the fallback every one converges to varpro's cost."""
    m = cc.load_model(cc.problems.problems_dir() / "puma560" / "model.txt")
    plain_fail = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for seed in range(100, 120):
            d = simulate_measurements(m, 30, seed=seed, noise_mm=0.05, noise="gaussian")
            plain_fail += not calibrate(m, d, "two-step", fallback=False).success
            res, ref = calibrate(m, d, "two-step"), calibrate(m, d, "varpro")
            assert res.success and ref.success
            assert res.cost == pytest.approx(ref.cost, rel=1e-6)
    assert plain_fail >= 2  # seeds 100, 103 (over seeds 100..249: 22 of 150 alone, 1 with the fallback, varpro 2)

"""A calibration that cannot be trusted is never reported as a success (issue 11, parts A, B, C, G)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import casadical as cc
from casadical.assess import quality_warnings, unit_hints
from casadical.cli import main
from casadical.data import Measurements
from casadical.identifiability import NULL_RTOL, identifiability_report
from casadical.model import parse_model
from casadical.solvers import METHODS, Options, calibrate, prepare
from casadical.solvers.common import RANK_RTOL, _kinematics
from casadical.synthetic import simulate_measurements as simulate

REPO = Path(__file__).resolve().parents[1]
PUMA = REPO / "problems" / "puma560"


@pytest.fixture(scope="module")
def puma():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = cc.load_model(PUMA / "model.txt")
        return m, cc.load_measurements(PUMA / "calibration.csv", m), cc.load_measurements(PUMA / "validation.csv", m)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("poses", [[0], list(range(3)), list(range(8)), [0] * 30], ids=["1", "3", "8", "30-identical"])
def test_underdetermined_never_succeeds(puma, method, poses):
    model, cal, _ = puma
    res = calibrate(model, cal.subset(poses), method)
    assert not res.success
    assert res.status.startswith("underdetermined:")
    assert "more pose(s)" in res.message and "or fix" in res.message
    assert res.iterations == 0 and np.array_equal(res.eta, model.eta_nominal)


def test_identical_poses_fix_nothing_and_report_rank(puma):
    model, cal, _ = puma
    prep = prepare(model, cal.subset([0] * 30), Options())
    assert prep.fixed == []  # the model itself is identifiable: nothing is fixed automatically
    detail, msg = prep.extra["underdetermined"]
    assert detail == "the 30 poses give rank 3 for 27 free parameters"
    assert "Measure at least 8 more pose(s)" in msg


def test_redundant_model_fixes_one_distinct_parameter_from_the_model_alone(puma):
    """Structural fixing looks at random in-range configurations, not at the user's poses."""
    model, cal, _ = puma
    text = (PUMA / "model.txt").read_text().splitlines()
    i = next(k for k, ln in enumerate(text) if ln.strip() == "! joint three")
    red = parse_model("\n".join(text[: i + 1] + ["t,c,i,z", "5.0"] + text[i + 1 :]) + "\n", "redundant.txt")
    for data in (cal, cal.subset([0] * 30)):
        with pytest.warns(UserWarning, match="unidentifiable for this model"):
            prep = prepare(red, data, Options())
        assert len(prep.fixed) == len(set(prep.fixed)) == 1
    assert "underdetermined" in prep.extra  # identical poses: still underdetermined after the fix


def test_rank_columns_and_shared_definition(puma):
    """rank/n_free/dof/redundancy, with the rank of `casadical identifiability` at the solution."""
    model, cal, _ = puma
    res = calibrate(model, cal, "two-step")
    assert res.success
    assert (res.n_free, res.dof) == (27, 3 * 24 - 27)
    assert res.redundancy == pytest.approx(72 / 27)
    assert RANK_RTOL == NULL_RTOL
    rep = identifiability_report(_kinematics(model), model, cal.q_internal(model), res.eta)
    assert res.rank == rep.structural.rank_at_eta == 27


def test_quality_warnings_on_the_thesis_puma(puma, tmp_path):
    """9 of 27 parameters are not significant, e.g. j6.rx (standard error 6.8° for a change of 0.75°)."""
    model, cal, val = puma
    out = tmp_path / "o"
    assert (
        main(
            [
                "calibrate",
                str(PUMA / "model.txt"),
                str(PUMA / "calibration.csv"),
                "--validate",
                str(PUMA / "validation.csv"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    s = pd.read_csv(out / "summary.csv")
    for col in ("rank", "n_free", "dof", "redundancy", "warnings"):
        assert col in s.columns
    w = s.loc[0, "warnings"]
    assert "9 of 27 parameters not significant" in w and "e.g. j6.rx changed 0.748 deg" in w
    assert "6.84 deg" in w
    res = calibrate(model, cal, "two-step")
    res.redundancy = 1.5
    ws = quality_warnings(res, model, None, np.array([0.1, 0.1]), np.array([0.5, 0.7]))
    assert any(x.startswith("redundancy 1.50 < 2") for x in ws)
    assert any("validation mean 0.6 mm > 3× the calibration RMS 0.1 mm" in x for x in ws)


def test_unit_hints(puma):
    model, cal, _ = puma
    assert unit_hints(model, cal) == []
    metres = Measurements(cal.q, cal.p / 1000.0, source="m.csv")
    assert "look like metres" in unit_hints(model, metres)[0]
    inches = Measurements(cal.q, cal.p / 25.4, source="in.csv")
    assert "look like inches" in unit_hints(model, inches)[0]
    rad = Measurements(np.radians(cal.q), cal.p, source="rad.csv")
    assert "look like radians" in unit_hints(model, rad)[0]


@pytest.mark.parametrize("method", ["two-step", "scipy-lm", "standard"])
def test_huge_start_never_fakes_convergence(puma, method):
    """1e15 mm / 1e15° starts (past the parser through the API): success only at a real minimum."""
    model, cal, _ = puma
    for kind, value in (("trans", 1e15), ("rot", np.radians(1e15))):
        eta = model.eta_nominal.copy()
        idx = model.trans_index[1] if kind == "trans" else model.rot_index[0]
        eta[idx] = value
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = calibrate(model.with_parameters(eta), cal, method, max_iter=30)
        if res.success:  # the solver's own cost ½Σ‖e‖²: an RMS far below the start's 1e15
            assert np.sqrt(2 * res.cost / cal.M) < 1.0, (kind, res.status, res.message)


def test_options_validated():
    for bad in (
        {"max_iter": 0},
        {"max_iter": 2.5},
        {"xtol": float("nan")},
        {"gtol": -1.0},
        {"ftol": 2.0},
        {"blowup": float("inf")},
    ):
        with pytest.raises(ValueError):
            Options(**bad)


def test_api_type_errors(puma):
    model, cal, _ = puma
    with pytest.raises(TypeError, match="meas must be casadical.Measurements, got DataFrame"):
        calibrate(model, pd.read_csv(PUMA / "calibration.csv"))
    with pytest.raises(TypeError, match="model must be a RobotModel"):
        calibrate(str(PUMA / "model.txt"), cal)
    with pytest.raises(ValueError, match=r"pass p.T"):
        Measurements(cal.q, cal.p.T)
    q = cal.q.copy()
    q[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"q\[3, 2\] is nan"):
        Measurements(q, cal.p)
    with pytest.raises(TypeError, match="numeric"):
        Measurements([["a", "b"]], None)


def test_method_all_one_failure_never_stops_the_others(tmp_path, monkeypatch):
    """--method all: a method that raises is a failed row; exit 1 and nothing written without --allow-failure."""
    from casadical import solvers

    def boom(prep, opts, **kw):
        raise np.linalg.LinAlgError("simulated breakdown")

    monkeypatch.setitem(solvers._SOLVE, "varpro", boom)
    args = ["calibrate", str(PUMA / "model.txt"), str(PUMA / "calibration.csv"), "--method", "all"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 1
    assert not (tmp_path / "a").exists()
    assert main(args + ["--out", str(tmp_path / "b"), "--allow-failure"]) == 0
    s = pd.read_csv(tmp_path / "b" / "summary.csv")
    assert list(s.method) == list(METHODS)
    assert s.set_index("method").loc["varpro", "status"].startswith("failed")
    assert s.drop(index=s.index[s.method == "varpro"]).success.all()


def test_model_without_rotational_parameters_all_methods(tmp_path):
    """varpro (and every method) on a model whose identified parameters are all translations."""
    text = "n,n,n,a,a,a\nr,a,k,z\n0\nt,c,i,x\n300\nt,c,i,y\n20\nr,a,k,y\n0\nt,c,i,x\n200\nt,c,i,z\n15\n"
    m = parse_model(text, "tonly.txt")
    data = cc.synthetic.simulate_measurements(m, 15, seed=2, noise_mm=0.01)
    for method in METHODS:
        res = calibrate(m, data, method)
        assert res.success, (method, res.message)


_ITERATIONS = r"""
import json, warnings
warnings.simplefilter("ignore")
import casadical as cc
from casadical.solvers import METHODS, calibrate
p = cc.problems.problems_dir()
m = cc.load_model(p / "puma560" / "model.txt")
d = cc.load_measurements(p / "puma560" / "calibration.csv", m)
g = cc.gmf_theoretical(M=40, seed=2, noise_mm=0.2)
out = {}
for name, (model, data) in {"puma": (m, d), "gmf": (g.model, g.data)}.items():
    for meth in METHODS:
        r = calibrate(model, data, meth)
        out[f"{name}/{meth}"] = [r.status, r.iterations, r.nfev]
print(json.dumps(out, sort_keys=True))
"""


def test_same_iterations_with_one_and_two_blas_threads():
    """Stopping thresholds are far above rounding: 1 or 2 BLAS threads give the same iterations and status."""
    runs = []
    for n in ("1", "2"):
        env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS=n, OMP_NUM_THREADS=n, MKL_NUM_THREADS=n)
        p = subprocess.run([sys.executable, "-c", _ITERATIONS], env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    assert runs[0] == runs[1]
    assert all(v[0].startswith("converged") for v in runs[0].values()), runs[0]


def _children(pid: int) -> set[int]:
    """Descendant process ids of ``pid`` (from /proc)."""
    parent_of = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent_of[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parent_of.items() if p in frontier} - out
        out |= frontier
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return ""


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_compare_workers_end_with_their_parent(tmp_path):
    """SIGTERM during `compare`: exit 143, the worker processes are gone, nothing half-written."""
    import signal
    import time

    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "casadical",
            "compare",
            "--quick",
            "--jobs",
            "2",
            "--no-progress",
            "--no-plots",
            "--out",
            str(tmp_path / "cmp"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    workers: set[int] = set()
    t0 = time.time()
    while time.time() - t0 < 120 and p.poll() is None:
        workers = {c for c in _children(p.pid) if "loky" in _cmdline(c)}
        if len(workers) >= 2:
            break
        time.sleep(0.2)
    if p.poll() is not None or len(workers) < 2:
        p.kill()
        pytest.skip("the comparison finished before its workers could be observed")
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "Traceback" not in err
    deadline = time.time() + 20
    while time.time() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
        time.sleep(0.2)
    alive = [w for w in workers if _cmdline(w)]  # a reaped or zombie process has no command line
    assert not alive, alive
    assert not (tmp_path / "cmp" / "solver_comparison.csv").exists()


def test_ipopt_idling_at_its_iteration_limit_is_judged_by_the_shared_test():
    """σ = 1e-4 mm makes the weighted cost ~10⁸: Ipopt's tol 1e-12 is below its rounding level."""
    from casadical.result import Status

    pu = cc.puma560()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ip = calibrate(pu.model, pu.data, "ipopt", sigma_pos=1e-4)
        ref = calibrate(pu.model, pu.data, "two-step", sigma_pos=1e-4)
        short = calibrate(pu.model, pu.data, "ipopt", sigma_pos=1e-4, max_iter=5)
    assert ip.extra["return_status"] == "Maximum_Iterations_Exceeded"
    assert ip.success and ip.status == Status.CONVERGED_GRAD and "and first-order optimality" in ip.message
    assert abs(ip.cost / ref.cost - 1) < 1e-10 and np.max(np.abs(ip.eta - ref.eta)) < 1e-4  # the same minimum
    assert not short.success and short.status == Status.MAX_ITER  # stopped far from the minimum: not upgraded


def test_irls_with_ipopt_reuses_one_solver_and_converges():
    from casadical.solvers import ipopt

    pu = cc.puma560()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = calibrate(pu.model, pu.data, "two-step", loss="huber", sigma_pos=0.05)
        ipopt._SOLVERS.clear()
        res = calibrate(pu.model, pu.data, "ipopt", loss="huber", sigma_pos=0.05)
    assert res.success, res.message
    assert len(ipopt._SOLVERS) == 2 and res.extra["robust"]["rounds"] > 2  # linear fit + rounds: weights are p
    assert abs(res.cost / ref.cost - 1) < 1e-8


# ------------------------------------------------------------------ issue 23 B: fits that succeed or fail wrongly


def test_not_significant_advice_never_says_fix(puma):
    """Fixing the 9 not-significant PUMA parameters makes validation worse (0.670 → 1.321 mm): the warning
    states the fact and never advises fixing them."""
    model, cal, val = puma
    res = calibrate(model, cal, "two-step")
    se = np.array([res.std_errors[n] for n in model.names])
    change = model.eta_to_file_units(res.eta) - model.eta_to_file_units(res.eta0)
    bad = [n for i, n in enumerate(model.names) if abs(change[i]) < se[i]]
    ws = quality_warnings(res, model, se)
    text = next(w for w in ws if "not significant" in w)
    assert "consider fixing" not in text and "no reason to fix" in text
    kin = _kinematics(model)

    def val_mean(r):
        return float(np.mean(np.linalg.norm(val.p - kin.positions(r.eta, val.q_internal(model)), axis=1)))

    fixed = calibrate(model, cal, "two-step", fixed=bad)
    assert len(bad) == 9 and val_mean(fixed) > 1.5 * val_mean(res)  # the numbers the warning quotes
    assert val_mean(res) == pytest.approx(0.67, abs=0.01) and val_mean(fixed) == pytest.approx(1.32, abs=0.01)


@pytest.mark.parametrize("method", ["two-step", "varpro"])
def test_robust_loss_report_counts_from_the_user_start(puma, method):
    """Under IRLS the result's start is the user's model (changes ≠ 0) and iterations count every round."""
    model, cal, _ = puma
    res = calibrate(model, cal, method, loss="huber")
    assert res.success
    assert np.allclose(res.eta0, model.eta_nominal)
    assert np.max(np.abs(res.eta - res.eta0)) > 1.0  # mm: the PUMA's calibration moves j1.ty by 3.7 mm
    lin = calibrate(model, cal, method)
    assert res.iterations >= lin.iterations and len(res.history) >= res.iterations
    se = np.array([res.std_errors[n] for n in model.names])
    ws = quality_warnings(res, model, se)
    assert not any("27 of 27" in w for w in ws)


def _bogus_cases(puma):
    """Data a PUMA calibration cannot be right on (issue 23 A.3)."""
    model, cal, _ = puma
    g = cc.gmf_theoretical(M=30, seed=0, noise_mm=0.2)
    rng = np.random.default_rng(0)
    z = np.column_stack([cal.p[:, :2], np.full(cal.M, 1e-320)])
    return {
        "gmf-data": Measurements(g.data.q, g.data.p),
        "unrelated-q": Measurements(rng.uniform(-150, 150, cal.q.shape), cal.p),
        "misaligned": Measurements(cal.q, np.roll(cal.p, 1, axis=0)),
        "zero-xyz": Measurements(cal.q, np.zeros_like(cal.p)),
        "z-1e-320": Measurements(cal.q, z),
    }


@pytest.mark.parametrize("method", ["two-step", "varpro", "ipopt", "scipy-lm"])
@pytest.mark.parametrize("case", ["gmf-data", "unrelated-q", "misaligned", "zero-xyz", "z-1e-320"])
def test_fit_that_cannot_be_right_warns(puma, method, case):
    """Converged or not, a fit of another robot's (or broken) data is never a silent success."""
    model = puma[0]
    data = _bogus_cases(puma)[case]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(model, data, method, use_orientation=False)
    ws = quality_warnings(res, model)
    assert not res.success or any("may not belong to this model" in w for w in ws), (res.status, ws)
    if res.success:
        assert any("may not belong to this model" in w for w in res.warnings)


@pytest.mark.parametrize("method", ["two-step", "varpro", "ipopt", "scipy-lm"])
def test_legitimate_fits_do_not_warn(puma, method):
    """Thesis PUMA, GMF (0.2 mm noise) and a noisy synthetic PUMA: no fit-plausibility, gross-error or χ² warning."""
    model, cal, _ = puma
    g = cc.gmf_theoretical(M=30, seed=0, noise_mm=0.2)
    syn = simulate(model, 50, seed=3, noise_mm=0.2, noise="gaussian")
    for m, d in ((model, cal), (g.model, g.data), (model, syn)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = calibrate(m, d, method, use_orientation=False)
        if res.success:
            assert res.extra["fit_warnings"] == [], res.extra["fit_warnings"]


def test_gross_error_names_the_pose_and_the_flag(puma, tmp_path, capsys):
    """One PUMA pose with q2 = 150°: the linear fit warns, names pose 6 and --loss huber --reject-outliers;
    the robust refit recovers the clean fit and does not warn."""
    model, cal, _ = puma
    df = pd.read_csv(PUMA / "calibration.csv")
    df.loc[5, "q2"] = 150.0
    path = tmp_path / "gross.csv"
    df.to_csv(path, index=False)
    out = tmp_path / "o"
    main(["calibrate", str(PUMA / "model.txt"), str(path), "--out", str(out), "--allow-failure"])
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if x.startswith("warning: pose(s) "))
    assert "pose(s) 6:" in line and "--loss huber --reject-outliers" in line
    assert "may not belong" in pd.read_csv(out / "summary.csv").loc[0, "warnings"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = cc.load_measurements(path, model)
        rob = calibrate(model, d, "two-step", loss="huber", reject_outliers=True)
    assert rob.success and rob.extra["rejected_poses"] == [6]
    assert np.sqrt(2 * rob.cost / (d.M - 1)) < 0.5 and not any("far beyond the rest" in w for w in rob.warnings)


def test_chi2_per_dof_warning_with_sigma_given(puma):
    """σ given 3× too small: χ²/dof ≈ 9 > 2 warns; the right σ does not."""
    model, cal, _ = puma
    syn = simulate(model, 60, seed=5, noise_mm=0.1, noise="gaussian")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        small = calibrate(model, syn, "two-step", sigma_pos=0.033)
        right = calibrate(model, syn, "two-step", sigma_pos=0.1)
    assert any(w.startswith("χ²/dof") for w in small.extra["fit_warnings"])
    assert not any(w.startswith("χ²/dof") for w in right.extra["fit_warnings"])


def test_fleet_summary_carries_the_plausibility_warning(puma, tmp_path):
    """calibrate-many: the robot whose data is another robot's gets the warning in fleet_summary.csv."""
    from casadical import fleet as F

    model, cal, _ = puma
    bad = _bogus_cases(puma)["zero-xyz"]
    df = pd.DataFrame(bad.q, columns=[f"q{i + 1}" for i in range(6)])
    df[["x", "y", "z"]] = bad.p
    df.to_csv(tmp_path / "bad.csv", index=False)
    (tmp_path / "fleet.csv").write_text(
        f"robot_id,model,calibration\ngood,{PUMA / 'model.txt'},"
        f"{PUMA / 'calibration.csv'}\nbad,{PUMA / 'model.txt'},{tmp_path / 'bad.csv'}\n"
    )
    F.run_fleet(tmp_path / "fleet.csv", tmp_path / "o", jobs=1, progress=False)
    rows = pd.read_csv(tmp_path / "o" / "fleet_summary.csv").set_index("robot_id")
    assert bool(rows.loc["bad", "success"]) and "may not belong" in str(rows.loc["bad", "warnings"])
    assert "may not belong" not in str(rows.loc["good", "warnings"])


def test_truncated_mean_constant():
    """The truncated-RMS consistency factor is F_χ²₅(q)/F_χ²₃(q), q = χ²₃(0.999)."""
    stats = pytest.importorskip("scipy.stats")
    from casadical.solvers.robust import OUTLIER_THRESHOLD, TRUNCATED_MEAN

    q = OUTLIER_THRESHOLD**2
    assert TRUNCATED_MEAN == pytest.approx(stats.chi2.cdf(q, 5) / stats.chi2.cdf(q, 3), rel=1e-12)


def test_outlier_false_alarms_on_clean_gaussian_data():
    """Least-squares residuals of clean Gaussian data, e = (I − H)ε with the PUMA's J at 24, 30 and 100 random
    poses, pooled over 1.2·10⁵ poses: the studentized flags raise 0.1 % false alarms (≤ 0.15 %), σ known or
    not; the raw 1.4826·MAD of e raised 0.42 % at 24 poses."""
    from casadical.solvers.robust import OUTLIER_THRESHOLD, flag_outliers, pose_leverage
    from casadical.solvers.rows import mad_sigma
    from casadical.synthetic import random_joint_angles

    model = cc.load_model(PUMA / "model.txt")
    kin = _kinematics(model)
    rng = np.random.default_rng(0)
    n = flagged = known = raw = 0
    raw24 = n24 = 0
    for M in (24, 30, 100):
        _, J = kin.jacobian_batch(model.eta_nominal, np.radians(random_joint_angles(model, M, rng)))
        U, s, _ = np.linalg.svd(J, full_matrices=False)
        U = U[:, s > 1e-9 * s[0]]
        H = pose_leverage(J, M)
        for _ in range(40_000 // M + 1):
            eps = rng.standard_normal(3 * M) * 0.05
            e = (eps - U @ (U.T @ eps)).reshape(M, 3)
            flagged += int(flag_outliers(e, leverage=H)[0].sum())
            known += int(flag_outliers(e, sp=np.full((M, 3), 0.05), leverage=H)[0].sum())
            r = int((np.linalg.norm(e, axis=1) / mad_sigma(e) > OUTLIER_THRESHOLD).sum())
            raw += r
            if M == 24:
                raw24, n24 = raw24 + r, n24 + M
            n += M
    assert n >= 100_000
    assert 0.0005 < flagged / n <= 0.0015 and 0.0005 < known / n <= 0.0015
    assert raw24 / n24 > 0.003  # the old estimate, for the record


def test_outlier_flags_of_real_fits_on_clean_data():
    """End to end (fit_statistics, leverages of the fitted J): 150 two-step fits of 30 clean Gaussian PUMA poses."""
    model = cc.load_model(PUMA / "model.txt")
    n = flagged = ok = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for seed in range(150):
            d = simulate(model, 30, seed=100 + seed, noise_mm=0.05, noise="gaussian")
            res = calibrate(model, d, "two-step")
            ok += res.success  # seed 87 hits the iteration limit (varpro too), 0.00002 % above the optimum
            n, flagged = n + d.M, flagged + int(res.extra["n_outliers"])
    assert ok >= 148
    assert flagged <= 0.0035 * n  # 8 of 4500 (4.5 expected at 0.1 %); the raw 1.4826·MAD flagged 17


def test_wild_start_two_step_never_a_silent_success():
    """From a start 120°/5 m off, the damped fallback may settle in a false minimum: then it warns."""
    true = cc.load_model(REPO / "problems" / "gmf_sr110" / "nominal.txt")
    data = simulate(true, 30, seed=3)
    rng = np.random.default_rng(3)
    eta = true.eta_nominal.copy()
    eta[true.rot_index] += rng.choice([-1, 1], true.n_rot) * np.radians(120)
    eta[true.trans_index] += rng.choice([-1, 1], true.n_trans) * 5000.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(true.with_parameters(eta), data, "two-step", max_iter=50)
    assert not res.success or res.cost < 1e-10 or any("false minimum" in w for w in res.warnings)


def test_ipopt_solver_cache_keys_on_the_joint_values(puma):
    """Same positions, other joint values: the cached Ipopt solver must not be reused (it was, so a later fit
    of the real data came out 497 mm off)."""
    model, cal, _ = puma
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        calibrate(model, _bogus_cases(puma)["unrelated-q"], "ipopt", use_orientation=False)
        res = calibrate(model, cal, "ipopt", use_orientation=False)
    assert res.success and np.sqrt(2 * res.cost / cal.M) < 0.32

"""The reproduction of the thesis's sec. 5 (casadical.studies.reproduce, casadical.units, ``casadical reproduce``)."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from casadical.data import Measurements
from casadical.kinematics import Kinematics
from casadical.model import parse_model
from casadical.problems import gmf_theoretical, puma560
from casadical.solvers import Options, calibrate, prepare
from casadical.solvers.common import conditioning_at
from casadical.units import UNIT_FACTORS, rescale_eta, rescale_lengths, unit_factor

REPO = Path(__file__).resolve().parents[1]

#: documented columns of every table written by ``casadical reproduce``
COLUMNS = {
    "gmf_noise_free.csv": [
        "method",
        "solver",
        "converged",
        "status",
        "iterations",
        "cost_mm2",
        "rms_residual_mm",
        "max_rot_param_err_deg",
        "max_trans_param_err_mm",
        "max_pos_diff_exact_mm",
        "mean_pos_diff_exact_mm",
        "max_pos_diff_two_step_mm",
    ],
    "gmf_noisy.csv": [
        "method",
        "converged",
        "iterations",
        "cost_mm2",
        "max_pos_diff_exact_mm",
        "mean_pos_diff_exact_mm",
        "max_pos_diff_two_step_mm",
    ],
    "puma_validation_errors.csv": ["pose", "method", "dx_mm", "dy_mm", "dz_mm", "error_mm"],
    "puma_summary.csv": ["method", "converged", "iterations", "cost_mm2", "val_mean_mm", "val_max_mm"],
    "puma_stopping.csv": ["method", "iterations", "cost_mm2", "val_mean_mm", "val_max_mm"],
    "conditioning.csv": [
        "robot",
        "matrix",
        "evaluated_at",
        "thesis_value",
        "cond_sigma",
        "cond_eig",
        "best_convention",
        "ours_over_thesis",
        "numerically_singular",
        "note",
    ],
    "conditioning_sensitivity.csv": [
        "M_poses",
        "joint_range_deg",
        "seed",
        "evaluated_at",
        "J_sigma",
        "J_eig",
        "J_thesis_sigma",
        "J_p_sigma",
        "J_p_eig",
        "R_B_sigma",
        "R_B_eig",
    ],
    "precision_study.csv": [
        "robot",
        "noise",
        "unit",
        "implementation",
        "precision",
        "linear_solver",
        "scaling",
        "status",
        "converged",
        "at_minimum",
        "iterations",
        "cost_mm2",
        "param_err_rot_deg",
        "param_err_trans_mm",
        "cond_J_sigma",
        "cond_Jp_sigma",
        "cond_RB_sigma",
    ],
    "claims.csv": ["claim_id", "section", "claim", "thesis", "ours", "verdict", "why"],
    "parameter_count.csv": ["kind", "robot", "revolute", "prismatic", "formula_N", "structural_rank", "agree"],
    "multistart_study.csv": [
        "robot",
        "init_rot_err_deg",
        "init_trans_err_mm",
        "method",
        "variant",
        "reached_global",
        "success",
        "outcome",
        "minimum",
        "cost_mm2",
    ],
    "multistart_minima.csv": ["robot", "minimum", "global", "cost_mm2", "runs", "methods"],
    "pose_count_study.csv": ["robot", "poses", "val_mean_mm", "val_max_mm", "converged"],
    "pose_count_summary.csv": ["robot", "poses", "val_mean_mm", "val_median_mm"],
    "tool_orientation_study.csv": ["noise_pos_mm", "noise_rot_deg", "method", "converged", "tool_rot_err_deg"],
}
#: the committed output of ``casadical reproduce --quick`` (CSV and Markdown; figures and timings are not compared)
QUICK_REFERENCE = REPO / "tests" / "data" / "reproduce_quick"
REFRESH = "python3 -m casadical reproduce --quick --out tests/data/reproduce_quick"
METHODS = [
    "standard",
    "standard-thesis-scaled",
    "two-step",
    "varpro-golub-pereyra",
    "varpro-kaufman",
    "ipopt",
    "scipy-lm",
]


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory) -> Path:
    """Run ``scripts/reproduce_thesis.py --quick`` once into a temporary folder."""
    out = tmp_path_factory.mktemp("reproduce")
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "reproduce_thesis.py"), "--quick", "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def _csv(out: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(out / name)


# --- end to end --------------------------------------------------------------


def test_quick_run_writes_every_file(quick_out):
    for name in list(COLUMNS) + ["REPORT.md", "figure2_puma_validation.png"]:
        assert (quick_out / name).is_file(), name
        assert (quick_out / name).stat().st_size > 0, name
    assert (quick_out / "figure2_puma_validation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("name", sorted(COLUMNS))
def test_tables_have_documented_columns(quick_out, name):
    df = _csv(quick_out, name)
    missing = [c for c in COLUMNS[name] if c not in df.columns]
    assert not missing, f"{name} lacks {missing}"
    assert len(df) > 0


def test_condition_number_ordering_on_both_robots(quick_out):
    cond = _csv(quick_out, "conditioning.csv")
    for robot in ("gmf_sr110", "puma560"):
        sol = cond[(cond.robot == robot) & cond.evaluated_at.str.startswith("solution")]
        for where, g in sol.groupby("evaluated_at"):
            c = g.set_index("matrix")["cond_sigma"]
            assert c["R_B"] < c["J_p"] < c["J"], (robot, where, c.to_dict())
            e = g.set_index("matrix")["cond_eig"]
            np.testing.assert_allclose(e, c**2, rtol=1e-8)  # CSVs hold 10 digits


def test_puma_start_is_singular_and_matches_thesis_jp(quick_out):
    cond = _csv(quick_out, "conditioning.csv")
    start = cond[(cond.robot == "puma560") & cond.evaluated_at.str.startswith("start")].set_index("matrix")
    assert bool(start.loc["J", "numerically_singular"])
    assert abs(start.loc["J_p", "cond_sigma"] / 1606 - 1) < 0.01
    assert abs(start.loc["R_B", "cond_sigma"] / 8 - 1) < 0.01


def test_puma_methods_agree_on_validation(quick_out):
    val = _csv(quick_out, "puma_validation_errors.csv")
    means = val.groupby("method")["error_mm"].mean()
    cal = means[METHODS]
    assert cal.max() - cal.min() < 0.02
    assert 0.5 < cal.mean() < 1.0  # the lead's 0.670 mm
    assert means["nominal"] > 10  # ~28 mm uncalibrated
    assert val.groupby("method").size().nunique() == 1  # every method on every pose
    e = np.hypot(np.hypot(val.dx_mm, val.dy_mm), val.dz_mm)
    np.testing.assert_allclose(val.error_mm, e, rtol=1e-9)
    summ = _csv(quick_out, "puma_summary.csv").set_index("method")
    assert summ.loc[METHODS, "converged"].all()


def test_gmf_noise_free_recovers_truth(quick_out):
    nf = _csv(quick_out, "gmf_noise_free.csv")
    conv = nf[nf.converged]
    assert set(METHODS) <= set(conv.method)  # every method converges here
    assert (conv.max_rot_param_err_deg < 1e-8).all()
    assert (conv.max_trans_param_err_mm < 1e-8).all()
    assert (conv.max_pos_diff_exact_mm < 1e-8).all()


def test_gmf_noisy_methods_agree(quick_out):
    ny = _csv(quick_out, "gmf_noisy.csv")
    assert ny.converged.all()
    assert (ny.max_pos_diff_two_step_mm < 1e-6).all()
    assert (ny.max_pos_diff_exact_mm > 1e-3).all()  # the noise does move the model


def test_precision_study_cells(quick_out):
    ps = _csv(quick_out, "precision_study.csv")
    lib = ps[ps.implementation == "casadical"]
    assert (lib.converged & lib.at_minimum).all()
    naive_puma_qr = ps[(ps.implementation == "naive") & (ps.robot == "puma560") & (ps.linear_solver == "qr")]
    assert not naive_puma_qr.converged.any()  # the singular start breaks an unguarded QR solve
    assert {"mm", "inch"} <= set(ps.unit)
    # costs are reported in mm² whatever the unit: the same minimum in every unit
    ok = ps[ps.converged & ps.at_minimum & (ps.precision == "float64")]
    for _, g in ok.groupby(["robot", "noise"]):
        assert g.cost_mm2.max() - g.cost_mm2.min() <= 1e-6 * g.cost_mm2.max() + 1e-9


def test_report_has_figure_and_no_placeholders(quick_out):
    text = (quick_out / "REPORT.md").read_text()
    assert "](figure2_puma_validation.png)" in text
    assert not re.search(r"\{[^}]*\}", text), "unformatted placeholder"
    for bad in ("nan", "None", "NaN", "inf "):
        assert not re.search(rf"\b{re.escape(bad.strip())}\b", text), bad
    for section in (
        "## The thesis's claims",
        "## 5.1",
        "## 5.2",
        "## Condition numbers",
        "## Does the standard method need scaling?",
        "## The new method in modern terms",
    ):
        assert section in text
    assert text.count("| **agree** |") >= 5 and "**disagree**" in text
    assert "## Run" not in text and " s, total" not in text  # timings live in reproduce_timings.csv
    assert (quick_out / "reproduce_timings.csv").is_file()


# --- regeneration under the reproducibility contract (casadical/studies/check.py) -----------------------------


def _reference_files() -> list[str]:
    return sorted(
        p.name for p in QUICK_REFERENCE.iterdir() if p.suffix in (".csv", ".md") and not p.name.endswith("_timings.csv")
    )


def test_quick_reproduction_matches_committed_reference(quick_out):
    """`reproduce --quick` regenerates the committed reference within the contract (not byte for byte)."""
    from casadical.studies.check import compare_dirs, render_result

    names = _reference_files()
    assert "REPORT.md" in names and "claims.csv" in names
    written = sorted(
        p.name for p in quick_out.iterdir() if p.suffix in (".csv", ".md") and not p.name.endswith("_timings.csv")
    )
    assert written == names, (
        f"files differ from tests/data/reproduce_quick; if intended, refresh it with `{REFRESH}` and commit it"
    )
    res = compare_dirs(QUICK_REFERENCE, quick_out)
    assert sorted(res.files) == names
    assert res.ok, (
        f"`casadical reproduce --quick` no longer regenerates the reference within the contract. If "
        f"your change is meant to alter the reproduction (solver iterations, stopping tests, ...), "
        f"refresh it in the same merge with:\n    {REFRESH}\n" + render_result(res)[-6000:]
    )


def test_environment_is_recorded(quick_out):
    import json
    from importlib import metadata

    env = json.loads((quick_out / "environment.json").read_text())
    for pkg in ("casadi", "numpy", "scipy", "cvxpy", "clarabel", "pandas"):
        assert env["packages"][pkg] == metadata.version(pkg), pkg
    assert env["cpu"] and env["blas"] and all(b["architecture"] for b in env["blas"])
    assert all(b["num_threads"] == 1 for b in env["blas"])  # reproduce forces one BLAS thread


def _write(folder: Path, name: str, text: str) -> None:
    folder.mkdir(exist_ok=True)
    (folder / name).write_text(text)


def test_checker_tolerances_by_column(tmp_path):
    from casadical.studies.check import compare_dirs

    a, b = tmp_path / "a", tmp_path / "b"
    head = "method,iterations,cost_mm2,val_mean_mm,cond_sigma\n"
    _write(a, "t.csv", head + "x,4,9.5e-25,0.2857213706,12906.08259\n")
    _write(b, "t.csv", head + "x,4,6.4e-25,0.2857213707,12906.08260\n")  # rounding-level cost, 10th digit
    assert compare_dirs(a, b).ok
    _write(b, "t.csv", head + "x,4,2e-18,0.2857213706,12906.08259\n")  # a cost above the rounding level
    res = compare_dirs(a, b)
    assert [(d.file, d.row, d.column) for d in res.differences] == [("t.csv", "2", "cost_mm2")]
    _write(b, "t.csv", head + "x,5,9.5e-25,0.2857213706,12906.08259\n")  # an iteration more: exact
    assert [d.column for d in compare_dirs(a, b).differences] == ["iterations"]
    _write(b, "t.csv", head + "x,4,9.5e-25,0.2858,12906.08259\n")  # a fitted value moved
    assert [d.column for d in compare_dirs(a, b).differences] == ["val_mean_mm"]


def test_checker_monte_carlo_rows_and_verdicts(tmp_path):
    from casadical.studies.check import FLIP_ROWS, compare_dirs

    a, b = tmp_path / "a", tmp_path / "b"
    head = "robot,init_rot_err_deg,init_trans_err_mm,start,seed,label,reached_global,cost_mm2\n"
    rows = [f"gmf,45,1000,{k},{k},two-step,True,0.00385\n" for k in range(10)]
    _write(a, "multistart_study.csv", head + "".join(rows))
    allowed = int(FLIP_ROWS["multistart_study.csv"][0] * 10)
    flipped = [r.replace("True,0.00385", "False,552049.3") if k < allowed else r for k, r in enumerate(rows)]
    _write(b, "multistart_study.csv", head + "".join(flipped))
    res = compare_dirs(a, b)
    assert res.ok and res.flips["multistart_study.csv"] == (allowed, allowed, 10)
    flipped = [r.replace("True,0.00385", "False,552049.3") for r in rows]
    _write(b, "multistart_study.csv", head + "".join(flipped))
    assert not compare_dirs(a, b).ok
    ch = "claim_id,section,claim,thesis,ours,verdict,why\n"
    _write(a, "claims.csv", ch + 'c,1,x,y,"two-step in 65 % (n = 40, 49–78 %) of runs",agree,16 of 16 reach it\n')
    _write(b, "claims.csv", ch + 'c,1,x,y,"two-step in 57 % (n = 40, 42–71 %) of runs",agree,14 of 16 reach it\n')
    assert compare_dirs(a, b, ["claims.csv"]).ok  # inside the committed share's Wilson interval
    from casadical.studies.check import compare_prose

    # outside it, but two independent samples of one chaotic share: the difference's 99.9 % interval holds 0
    assert compare_prose("in 65 % (n = 40, 50–78 %) of runs", "in 30 % (n = 40, 18–45 %) of runs") is None
    _write(b, "claims.csv", ch + 'c,1,x,y,"two-step in 10 % (n = 40, 4–23 %) of runs",agree,16 of 16 reach it\n')
    assert [d.column for d in compare_dirs(a, b, ["claims.csv"]).differences] == ["ours"]
    _write(b, "claims.csv", ch + 'c,1,x,y,"two-step in 65 % (n = 40, 49–78 %) of runs",partly,16 of 16 reach it\n')
    assert [d.column for d in compare_dirs(a, b, ["claims.csv"]).differences] == ["verdict"]


def test_checker_prose(tmp_path):
    from casadical.studies.check import compare_prose

    assert compare_prose("cost < 10^-18 mm² after 4 iterations", "cost < 10^-18 mm² after 4 iterations") is None
    assert compare_prose("cond 1.278·10^4 (σ)", "cond 1.279·10^4 (σ)") is None  # one unit of the last digit
    assert compare_prose("cond 1.278·10^4 (σ)", "cond 1.281·10^4 (σ)") is not None
    assert compare_prose("cond 1.278·10^4 (σ)", "cond 1.278·10^4 (sigma)") is not None  # text exact
    assert compare_prose("9.5·10^-25 mm²", "6.4·10^-25 mm²") is not None  # digits at rounding level: not allowed


def test_wilson_interval_matches_the_formula():
    from scipy.stats import binomtest

    from casadical.studies.stats import diff_interval, share_text, wilson

    for k, n in ((26, 40), (0, 10), (10, 10), (3, 7), (57, 120)):  # against scipy's own Wilson interval
        ci = binomtest(k, n).proportion_ci(method="wilson")
        assert np.allclose(wilson(k, n), (ci.low, ci.high), atol=1e-12), (k, n)
    assert share_text(26, 40) == "65 % (n = 40, 50–78 %)"
    d = diff_interval(30, 40, 10, 40)  # a clear difference: interval above 0
    assert d[0] > 0 and d[1] < 1
    assert diff_interval(20, 40, 19, 40)[0] < 0 < diff_interval(20, 40, 19, 40)[1]


def test_regenerate_and_check_fails_on_a_changed_reference(tmp_path, quick_out, capsys):
    """What `reproduce --check` prints: the contract, then a table naming file, row and column; exit code 1."""
    import shutil

    from casadical.studies.check import regenerate_and_check

    ref = tmp_path / "ref"
    shutil.copytree(QUICK_REFERENCE, ref)
    p = ref / "puma_summary.csv"
    df = pd.read_csv(p)
    df.loc[0, "val_mean_mm"] *= 1.01
    df.to_csv(p, index=False, float_format="%.10g", lineterminator="\n")
    regen = lambda tmp: shutil.copytree(quick_out, tmp, dirs_exist_ok=True)  # noqa: E731  (the fixture's run)
    assert regenerate_and_check(regen, ref, refresh="REFRESH-CMD") == 1
    out = capsys.readouterr().out
    assert "Reproducibility contract" in out and "rounding-mm2" in out and "FAIL: 1 difference" in out
    line = next(x for x in out.splitlines() if x.startswith("puma_summary.csv"))
    assert "val_mean_mm" in line and "double-mm" in line and "REFRESH-CMD" in out
    assert regenerate_and_check(regen, QUICK_REFERENCE) == 0
    assert "PASS" in capsys.readouterr().out


def test_reproduce_check_cli_refuses_a_missing_reference(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "casadical", "reproduce", "--check", "--quick", "--against", str(tmp_path / "nowhere")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "no such folder" in proc.stderr and "Traceback" not in proc.stderr


def test_claims_are_data(quick_out):
    from casadical.studies.claims import CLAIM_COLUMNS, VERDICTS
    from casadical.studies.reproduce import REVISIONS

    cl = pd.read_csv(quick_out / "claims.csv")
    assert tuple(cl.columns) == CLAIM_COLUMNS
    assert cl.claim_id.is_unique and set(cl.verdict) <= set(VERDICTS)
    assert not cl.why.str.contains("\n").any()
    assert set(REVISIONS) <= set(cl.claim_id)  # every revised verdict is still a claim
    v = cl.set_index("claim_id").verdict
    for cid in ("gmf-cond-J", "gmf-cond-J_thesis", "gmf-cond-J_p", "gmf-cond-R_B"):
        assert v[cid] == "not reproducible: set-up unknown", cid
    assert v["jp-close-magnitude"] == "disagree" and v["mm-to-inch"] == "not reproduced"
    assert v["param-count"] == "agree"
    report = (quick_out / "REPORT.md").read_text()
    for cid in cl.claim_id:
        assert f"| {cid} |" in report, cid


@pytest.mark.parametrize(
    "script", ["parameter_count.py", "multistart_study.py", "pose_count_study.py", "tool_orientation_study.py"]
)
def test_study_scripts_write_the_reproduction_tables(quick_out, tmp_path, script):
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / script), "--quick", "--out", str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    from casadical.studies.check import compare_dirs, render_result

    files = sorted(tmp_path.glob("*.csv"))
    assert files
    res = compare_dirs(quick_out, tmp_path)  # the same computation in another process: within the contract
    assert res.ok and sorted(res.files) == [f.name for f in files], render_result(res)


def test_parameter_count_formula_on_generic_chains():
    from casadical.identifiability import structural_rank
    from casadical.studies.param_count import complete_model
    from casadical.synthetic import random_joint_angles

    m = complete_model("RPR", seed=5)
    Q = m.joints_to_internal(random_joint_angles(m, 40, np.random.default_rng(0)))
    assert structural_rank(Kinematics(m), m, Q).rank == 4 * 2 + 2 * 1 + 3 < m.n_params


def test_cli_registers_reproduce():
    from casadical.cli import build_parser

    args = build_parser().parse_args(["reproduce", "--out", "x", "--quick"])
    assert args.out == "x" and args.quick and callable(args.func)


# --- units ---------------------------------------------------------------------


def test_unit_factors():
    assert unit_factor("mm") == 1.0
    assert unit_factor("inch") == pytest.approx(1 / 25.4)
    assert unit_factor("m") == 1e-3
    with pytest.raises(KeyError, match="known"):
        unit_factor("furlong")
    assert set(UNIT_FACTORS) == {"mm", "m", "inch"}


def test_rescale_round_trip_is_exact():
    p = puma560()
    f = 1 / 25.4
    m_in, d_in = rescale_lengths(p.model, p.data, f)
    m_back, d_back = rescale_lengths(m_in, d_in, 1 / f)
    kin = Kinematics(p.model)
    Q = p.validation.q_internal(p.model)
    T0 = kin.fk_batch(p.model.eta_nominal, Q)
    T_in = kin.fk_batch(m_in.eta_nominal, Q)
    T_back = kin.fk_batch(m_back.eta_nominal, Q)
    scale = np.abs(T0[:, :3, 3]).max()
    assert np.abs(T_back - T0).max() <= 1e-12 * scale
    np.testing.assert_allclose(T_in[:, :3, :3], T0[:, :3, :3], rtol=0, atol=1e-15)  # rotations untouched
    assert np.abs(T_in[:, :3, 3] - f * T0[:, :3, 3]).max() <= 1e-12 * scale * f
    assert np.abs(d_back.p - p.data.p).max() <= 1e-12 * np.abs(p.data.p).max()
    np.testing.assert_array_equal(d_in.q, p.data.q)  # revolute joints untouched
    np.testing.assert_array_equal(d_in.R, p.data.R)
    # inputs not modified
    assert p.model.eta_nominal[p.model.trans_index].max() > 100
    np.testing.assert_allclose(rescale_eta(p.model, p.model.eta_nominal, f), m_in.eta_nominal, rtol=1e-15)


def test_rescale_prismatic_joint_values():
    text = """n,n,n,a,a,a
r,c,i,x
0.5
t,c,i,x
100
r,a,k,z
0
t,a,k,z
0
t,c,i,y
20
"""
    model = parse_model(text, "<rp>")
    meas = Measurements(np.array([[10.0, 50.0], [-20.0, 80.0]]), np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]))
    m2, d2 = rescale_lengths(model, meas, 0.1)
    np.testing.assert_allclose(d2.q[:, 0], meas.q[:, 0])
    np.testing.assert_allclose(d2.q[:, 1], 0.1 * meas.q[:, 1])
    np.testing.assert_allclose(d2.p, 0.1 * meas.p)
    kin = Kinematics(model)
    P1 = kin.positions(model.eta_nominal, meas.q_internal(model))
    P2 = kin.positions(m2.eta_nominal, d2.q_internal(m2))
    np.testing.assert_allclose(P2, 0.1 * P1, rtol=1e-13)
    with pytest.raises(ValueError):
        rescale_lengths(model, meas, 0.0)


def test_condition_numbers_unit_invariance():
    """cond(J_p) and cond(R_B) are invariant to the length unit, cond(J) is not."""
    g = gmf_theoretical(20, seed=3)
    f = 1 / 25.4
    out = {}
    for unit, fac in (("mm", 1.0), ("inch", f)):
        m, d = rescale_lengths(g.model, g.data, fac)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prep = prepare(m, d, Options())
        eta = rescale_eta(g.model, g.eta_true, fac)[prep.free]
        out[unit] = conditioning_at(prep, eta)
    for k in ("cond_Jp", "cond_RB", "cond_J_thesis", "cond_J_colnorm"):
        assert out["inch"][k] == pytest.approx(out["mm"][k], rel=1e-9), k
    assert out["mm"]["cond_J"] / out["inch"]["cond_J"] > 5


def test_rescaled_calibration_same_solution():
    p = puma560()
    f = 1e-3
    m_m, d_m = rescale_lengths(p.model, p.data, f)
    r_mm = calibrate(p.model, p.data, "two-step")
    r_m = calibrate(m_m, d_m, "two-step")
    assert r_m.cost / f**2 == pytest.approx(r_mm.cost, rel=1e-8)
    np.testing.assert_allclose(rescale_eta(p.model, r_m.eta, 1 / f), r_mm.eta, rtol=0, atol=1e-7)

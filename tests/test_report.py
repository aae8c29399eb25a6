"""What a calibration engineer sees: fit report, result API, output formats, CLI flags, config, global flags."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import casadical as cc
from casadical.cli import build_parser, main
from casadical.codegen import ParameterFileError, parameter_methods, read_parameters_csv
from casadical.solvers import calibrate, parse_method_spec

PUMA = cc.problems.problems_dir() / "puma560"
GMF = cc.problems.problems_dir() / "gmf_sr110"
REPO = Path(__file__).resolve().parents[1]
MODEL, CAL, VAL = str(PUMA / "model.txt"), str(PUMA / "calibration.csv"), str(PUMA / "validation.csv")


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-m", "casadical", *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def two_methods(tmp_path_factory):
    out = tmp_path_factory.mktemp("two")
    assert (
        main(
            [
                "calibrate",
                MODEL,
                CAL,
                "--validate",
                VAL,
                "--method",
                "two-step",
                "standard:scaling=thesis",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def puma_result():
    model = cc.load_model(PUMA / "model.txt")
    return model, calibrate(model, cc.load_measurements(CAL, model), "two-step")


# ---------------------------------------------------------------------------------------------- method vocabulary


def test_method_spec_parsing():
    s = parse_method_spec("standard:scaling=thesis,precision=float32")
    assert (s.method, s.variant, s.label) == (
        "standard",
        "scaling=thesis,precision=float32",
        "standard:scaling=thesis,precision=float32",
    )
    assert s.solver_options == {"scaling": "thesis", "precision": "float32"}
    assert parse_method_spec("varpro:jacobian=kaufman,lam0=1e-2").options == {"jacobian": "kaufman", "lam0": 0.01}
    assert parse_method_spec("two-step:max-iter=5").common_options == {"max_iter": 5}
    assert parse_method_spec("ipopt").label == "ipopt"
    for bad, msg in [
        ("newton", "unknown method 'newton'.*two-step, standard"),
        ("standard:scalin=x", "unknown option 'scalin' for standard.*scaling"),
        ("standard:scaling=bad", "bad value 'bad' for scaling.*thesis"),
        ("varpro:kaufman", "'kaufman' is not key=value"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_method_spec(bad)


# ---------------------------------------------------------------------------------------------- result API


def test_params_in_file_units_parameter_in_radians(puma_result):
    model, res = puma_result
    assert res.success
    rx = res.params["j2.rx"]
    assert rx == pytest.approx(np.degrees(res.parameter("j2.rx")), rel=1e-12)
    assert res.params["j1.tx"] == res.parameter("j1.tx")  # mm either way
    np.testing.assert_allclose(list(res.params.values()), model.eta_to_file_units(res.eta), rtol=1e-14)
    assert "radians" in type(res).parameter.__doc__


def test_uncertainty_lazy_and_consistent(puma_result):
    """std_errors/covariance/correlations agree with parameter_uncertainty on the Jacobian at the solution."""
    model, res = puma_result
    fresh = calibrate(model, cc.load_measurements(CAL, model), "two-step")
    from casadical.analysis import FitAnalysis

    assert isinstance(fresh.analysis, FitAnalysis) and not fresh.analysis.computed("uncertainty")  # not yet
    se = fresh.std_errors
    assert fresh.analysis.computed("uncertainty") and fresh.uncertainty is fresh.analysis.uncertainty
    kin = cc.Kinematics(model)
    meas = cc.load_measurements(CAL, model)
    p, J = kin.jacobian_batch(fresh.eta, meas.q_internal(model))
    u = cc.parameter_uncertainty(J, meas.p.ravel() - p, model.names)
    np.testing.assert_allclose([se[n] for n in model.names], model.eta_to_file_units(u.std_error), rtol=1e-6)
    cov = fresh.covariance
    d = np.array([180 / np.pi if e.kind == "R" else 1.0 for e in model.parameters])
    np.testing.assert_allclose(cov.to_numpy(), u.covariance * np.outer(d, d), rtol=1e-6)
    np.testing.assert_allclose(fresh.correlations.to_numpy(), u.correlation, atol=1e-8)
    np.testing.assert_allclose(np.diag(fresh.correlations), 1.0)


def test_std_errors_match_noise_on_synthetic_robot():
    """Known truth with Gaussian noise σ: σ̂ ≈ σ and the true parameters lie within a few standard errors."""
    true = cc.load_model(GMF / "nominal.txt")
    sigma = 0.05
    data = cc.simulate_measurements(true, 300, seed=11, noise_mm=sigma, noise="gaussian")
    res = calibrate(true, data, "two-step")
    u = res.uncertainty
    assert u.sigma == pytest.approx(sigma, rel=0.1)
    z = (res.eta - true.eta_nominal)[u.free] / u.std_error[u.free]
    assert np.all(np.abs(z) < 5) and 0.3 < np.sqrt(np.mean(z**2)) < 2.0


def test_fit_report_text_and_markdown(puma_result):
    model, res = puma_result
    text = res.report()
    assert str(res) == text
    assert re.match(r"\[\[Fit: two-step\]\] converged \((cost|step|gradient) tolerance\); \d+ iterations", text)
    for part in (
        "[[Fit statistics]]",
        "poses",
        "24",
        "residual rows",
        "72",
        "degrees of freedom",
        "45",
        "redundancy",
        "cost ½‖e‖²",
        "RMS residual",
        "cond (σmax/σmin)",
        "[[Parameters]]",
        "± std. error",
        "[[Correlations]] (|ρ| > 0.9)",
        "measured − predicted",
    ):
        assert part in text, part
    assert re.search(r"rank of J at the solution +27 of 27 free \(full\)", text)
    assert "converged — converged" not in text and "converged (converged" not in text
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("j2.rx"))
    assert f"{res.params['j2.rx']:.6g}" in line and "deg" in line
    md = res._repr_markdown_()
    assert "| name | estimate | ± std. error | unit | change | status |" in md
    assert "| j1.tx |" in md.replace("|  ", "| ")
    # known σ gives χ²/dof
    assert "χ²/dof" in res.report(sigma_mm=0.2) and "χ²/dof" not in text
    assert "tool rotation RMS" not in text
    assert re.search(r"\n    extra row +42\n", res.report(extra_stats=[("extra row", "42")]))


# ---------------------------------------------------------------------------------------------- output formats


def test_parameters_csv_long_and_reader(two_methods, tmp_path):
    p = pd.read_csv(two_methods / "parameters.csv", keep_default_na=False)
    assert list(p.columns) == [
        "method",
        "variant",
        "name",
        "kind",
        "axis",
        "unit",
        "status",
        "nominal",
        "estimate",
        "change",
        "std_error",
    ]
    assert list(dict.fromkeys(zip(p.method, p.variant))) == [("two-step", ""), ("standard", "scaling=thesis")]
    assert parameter_methods(two_methods) == ["two-step", "standard:scaling=thesis"]
    model = cc.load_model(MODEL)
    with pytest.raises(ParameterFileError, match=r"several methods \(two-step, standard:scaling=thesis\).*--method"):
        read_parameters_csv(two_methods, model)
    eta = read_parameters_csv(two_methods, model, "standard:scaling=thesis")
    assert np.allclose(eta, read_parameters_csv(two_methods, model, "standard"))  # a unique base name suffices
    values = read_parameters_csv(two_methods / "parameters.csv", method="two-step")
    assert list(values) == model.names and values["j1.tx"] == pytest.approx(-381.51, abs=0.01)
    with pytest.raises(ParameterFileError, match="no rows for method 'ipopt'.*two-step, standard:scaling=thesis"):
        read_parameters_csv(two_methods, model, "ipopt")
    one = tmp_path / "parameters.csv"
    p[p.method == "two-step"].to_csv(one, index=False)
    np.testing.assert_allclose(read_parameters_csv(one, model), read_parameters_csv(two_methods, model, "two-step"))


def test_export_c_method_choice(two_methods, tmp_path, capsys):
    assert main(["export-c", MODEL, "--params", str(two_methods), "--out", str(tmp_path / "a")]) == 1
    assert "several methods (two-step, standard:scaling=thesis)" in capsys.readouterr().err
    assert (
        main(["export-c", MODEL, "--params", str(two_methods), "--method", "two-step", "--out", str(tmp_path / "b")])
        == 0
    )
    assert "method two-step" in (tmp_path / "b" / "puma560.h").read_text()


def test_summary_cost_is_mm2_also_for_weighted_fits():
    from casadical.report import residual_table, summary_table
    from casadical.solvers.common import _kinematics

    pu = cc.puma560()
    kin = _kinematics(pu.model)
    plain = calibrate(pu.model, pu.data, "two-step")
    weighted = calibrate(pu.model, pu.data, "two-step", sigma_pos=0.1)  # ½‖e/σ‖²: 100× the mm² cost
    res = [plain, weighted]
    weighted.variant = "sigma"
    s = summary_table(res, residual_table(res, pu.model, kin, {"calibration": pu.data}))
    assert np.isclose(s.cost_mm2[0], plain.cost) and np.isnan(s.cost_weighted[0])
    assert np.isclose(s.cost_mm2[1], plain.cost, rtol=1e-9)  # the same optimum, in mm²
    assert np.isclose(s.cost_weighted[1], weighted.cost) and np.isclose(weighted.cost, 100 * plain.cost, rtol=1e-9)
    assert np.allclose(s.sigma_hat_mm[0], s.sigma_hat_mm[1])


def test_correlations_csv_every_method(two_methods):
    c = pd.read_csv(two_methods / "correlations.csv", keep_default_na=False)
    assert list(c.columns) == [
        "method",
        "variant",
        "name_a",
        "name_b",
        "correlation_1",
        "abs_gt_threshold",
        "threshold_1",
    ]
    assert set(zip(c.method, c.variant)) == {("two-step", ""), ("standard", "scaling=thesis")}
    assert (c.groupby("method").size() == 27 * 26 // 2).all()
    assert ((c.correlation_1.abs() > 0.9) == (c.abs_gt_threshold == 1)).all()


def test_summary_residuals_and_report_md(two_methods):
    s = pd.read_csv(two_methods / "summary.csv", keep_default_na=False)
    assert list(s.method) == ["two-step", "standard"] and list(s.variant) == ["", "scaling=thesis"]
    assert {"n_poses", "n_rows", "n_free", "n_fixed", "dof", "redundancy", "sigma_hat_mm"} <= set(s.columns)
    assert (s.n_poses == 24).all() and (s.dof == 45).all()
    assert np.allclose(s.redundancy, 72 / 27)  # rows per free parameter, as `Result.redundancy`
    r = pd.read_csv(two_methods / "residuals.csv")
    assert list(r[r.set == "calibration"].pose[:24]) == list(range(1, 25))
    md = (two_methods / "report.md").read_text()
    figs = re.findall(r"!\[[^\]]*\]\((figures/[^)]+)\)", md)
    on_disk = sorted(p.relative_to(two_methods).as_posix() for p in (two_methods / "figures").iterdir())
    assert sorted(figs) == on_disk and len(figs) == 5
    for f in on_disk:
        assert (two_methods / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "measured − predicted" in md and "### two-step" in md and "### standard:scaling=thesis" in md
    assert md.count("singular start") == 1  # the note is printed once, not per method


def test_figures_aggregate_above_1e4_poses(tmp_path):
    """10⁵ poses: per-pose plots become quantile curves, histograms a fixed subsample; drawing stays quick."""
    from casadical import report_figures as rf

    n = 100_000
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))

    def frame(method, scale):
        return pd.DataFrame(
            {
                "method": method,
                "variant": "",
                "set": "calibration",
                "pose": np.arange(1, n + 1),
                "dx_mm": scale * d[:, 0],
                "dy_mm": scale * d[:, 1],
                "dz_mm": scale * d[:, 2],
                "error_mm": scale * np.linalg.norm(d, axis=1),
            }
        )

    tables = {
        "residuals": frame("two-step", 0.1),
        "_start": frame("start", 10.0),
        "parameters": pd.DataFrame(columns=["status"]),
    }
    import time

    t0 = time.perf_counter()
    names = rf.write_figures(tmp_path, [], tables)
    assert names == ["position_error.png", "residuals_per_axis.png"]
    assert time.perf_counter() - t0 < 30


# ---------------------------------------------------------------------------------------------- CLI flags


def test_fixed_flag(tmp_path, capsys):
    assert main(["calibrate", MODEL, CAL, "--fixed", "j1.rx,tool.tx", "--out", str(tmp_path)]) == 0
    p = pd.read_csv(tmp_path / "parameters.csv")
    fixed = p[p.name.isin(["j1.rx", "tool.tx"])]
    assert (fixed.status == "fixed-user").all() and (fixed.estimate == fixed.nominal).all()
    assert fixed.std_error.isna().all()
    assert (p[~p.name.isin(["j1.rx", "tool.tx"])].status == "identified").all()
    out = capsys.readouterr().out
    assert re.search(r"fixed parameters +2 \(2 by the user, 0 unidentifiable\)", out)
    assert main(["calibrate", MODEL, CAL, "--fixed", "j9.rx", "--out", str(tmp_path / "x")]) == 1
    assert "j9.rx" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flag, value, key",
    [
        ("--xtol", "1e-3", "xtol"),
        ("--ftol", "1e-2", "ftol"),
        ("--gtol", "1e-1", "gtol"),
        ("--max-iter", "2", "max_iter"),
    ],
)
def test_tolerance_flags_reach_the_solver(flag, value, key, tmp_path, monkeypatch):
    """Each stopping flag arrives in Options; loose tolerances stop earlier than the defaults."""
    import casadical.pipeline as cal  # where calibrate solves (casadical.pipeline)

    seen = {}
    real = cal.solve_prepared

    def spy(prep, method, opts, **kw):
        seen["opts"] = opts
        return real(prep, method, opts, **kw)

    monkeypatch.setattr(cal, "solve_prepared", spy)
    method = "scipy-lm" if key == "gtol" else "varpro" if key == "ftol" else "two-step"
    rc = main(
        [
            "calibrate",
            MODEL,
            CAL,
            "--method",
            method,
            flag,
            value,
            "--allow-failure",
            "--no-figures",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    assert getattr(seen["opts"], key) == type(getattr(seen["opts"], key))(float(value))
    it = pd.read_csv(tmp_path / "summary.csv")["iterations"].iloc[0]
    assert main(["calibrate", MODEL, CAL, "--method", method, "--no-figures", "--out", str(tmp_path / "d")]) == 0
    assert it < pd.read_csv(tmp_path / "d" / "summary.csv")["iterations"].iloc[0]


@pytest.mark.parametrize(
    "args, method, option, value",
    [
        (["--jacobian", "kaufman"], "varpro", "jacobian", "kaufman"),
        (["--hessian", "gauss-newton"], "ipopt", "hessian", "gauss-newton"),
        (["--backend", "gram"], "two-step", "backend", "gram"),
        (["--backend", "dense"], "two-step", "backend", "dense"),
        (["--scaling", "thesis"], "standard", "scaling", "thesis"),
    ],
)
def test_method_option_flags(args, method, option, value, tmp_path, monkeypatch):
    import casadical.pipeline as cal  # where calibrate solves (casadical.pipeline)

    results = []
    real = cal.solve_prepared
    monkeypatch.setattr(cal, "solve_prepared", lambda *a, **kw: results.append(real(*a, **kw)) or results[-1])
    assert main(["calibrate", MODEL, CAL, "--method", method, *args, "--no-figures", "--out", str(tmp_path)]) == 0
    assert results[0].options[option] == value and results[0].success


def test_variant_overrides_flag(tmp_path, monkeypatch):
    import casadical.pipeline as cal  # where calibrate solves (casadical.pipeline)

    results = []
    real = cal.solve_prepared
    monkeypatch.setattr(cal, "solve_prepared", lambda *a, **kw: results.append(real(*a, **kw)) or results[-1])
    assert (
        main(
            [
                "calibrate",
                MODEL,
                CAL,
                "--method",
                "varpro",
                "varpro:jacobian=kaufman",
                "--jacobian",
                "golub-pereyra",
                "--no-figures",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert [r.options["jacobian"] for r in results] == ["golub-pereyra", "kaufman"]
    assert [r.label for r in results] == ["varpro", "varpro:jacobian=kaufman"]


def test_bad_method_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate", MODEL, CAL, "--method", "standard:scaling=wrong"])
    assert e.value.code == 2
    assert "bad value 'wrong' for scaling" in capsys.readouterr().err


def test_out_default_and_quiet(tmp_path):
    r = _cli("calibrate", MODEL, CAL, "-q", "--no-figures", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "casadical_out" / "calibrate" / "parameters.csv").exists()
    assert r.stdout.startswith("wrote casadical_out/calibrate/") and "[[Fit" not in r.stdout
    assert "calibrating with" not in r.stderr


def test_verbose_prints_history(tmp_path, capsys):
    assert main(["-v", "calibrate", MODEL, CAL, "--no-figures", "--out", str(tmp_path)]) == 0
    assert re.search(r"iteration 1, cost \d", capsys.readouterr().out)


def test_json_and_global_flags_after_command(tmp_path):
    r = _cli(
        "calibrate", MODEL, CAL, "--validate", VAL, "--method", "two-step", "varpro", "--json", "--out", str(tmp_path)
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)  # stdout holds the JSON only
    assert doc["casadical"] == cc.__version__ and [m["method"] for m in doc["methods"]] == ["two-step", "varpro"]
    summary = pd.read_csv(tmp_path / "summary.csv")
    for m in doc["methods"]:
        assert set(summary.columns) <= set(m)  # the same per-method fields as summary.csv
        for k in ("success", "status", "iterations", "cost_mm2", "cal_rms_mm", "val_mean_mm"):
            assert k in m
        assert len(m["parameters"]) == 27
        assert set(m["parameters"][0]) >= {"name", "unit", "nominal", "estimate", "std_error"}
    assert "[[Fit: two-step]]" in r.stderr
    before = _cli("--json", "info", MODEL)
    assert before.returncode == 0 and json.loads(before.stdout)["command"] == "info"
    assert "thesis count" in before.stderr


def test_json_on_an_error_is_still_one_document(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("pose,q1,q2\n1,0,0\n")
    for args, code in (
        (["calibrate", MODEL, str(tmp_path / "missing.csv")], 1),
        (["calibrate", MODEL, str(bad), "--out", str(tmp_path / "o")], 1),
        (["calibrate", MODEL, CAL, "--config", str(tmp_path / "missing.toml")], 2),
    ):
        r = _cli(*args, "--json")
        assert r.returncode == code, (args, r.stderr)
        doc = json.loads(r.stdout)  # stdout holds the JSON only, also when the command stopped on an error
        assert doc["success"] is False and doc["exit_code"] == code and doc["command"] == "calibrate"
        assert doc["error"] and doc["error"] in r.stderr, (doc, r.stderr)
    assert not (tmp_path / "o").exists()


def test_version_before_and_after(capsys):
    for argv in (["--version"], ["calibrate", "--version"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
        assert capsys.readouterr().out.strip() == f"casadical {cc.__version__}"


def test_every_argument_has_help_and_default():
    ap = build_parser()
    sub = ap.get_default("_subparsers")
    for name, p in sub.choices.items():
        text = p.format_help()
        for a in p._actions:
            assert a.help, f"{name} {a.dest} has no help"
            if (
                a.option_strings
                and not a.required
                and a.default is not __import__("argparse").SUPPRESS
                and a.dest not in ("help", "version")
            ):
                assert "default" in p.formatter_class("x")._get_help_string(a).lower(), (name, a.dest)
        if name in ("calibrate", "export-c", "reproduce"):
            assert "casadical_out/<command>" in text and "results/" in text, name
    assert "casadical_out/<command>" in ap.format_help()


# ---------------------------------------------------------------------------------------------- config file


def test_config_file(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        f'method = ["varpro"]\njacobian = "kaufman"\nmax_iter = 3\nfixed = ["j1.rx"]\n'
        f'validate = "{VAL}"\nallow_failure = true\nno_figures = true\nout = "{tmp_path / "o"}"\n'
    )
    assert main(["calibrate", MODEL, CAL, "--config", str(cfg)]) == 0
    s = pd.read_csv(tmp_path / "o" / "summary.csv")
    assert s.method[0] == "varpro" and s.iterations[0] <= 3 and np.isfinite(s.val_mean_mm[0])
    p = pd.read_csv(tmp_path / "o" / "parameters.csv")
    assert p.loc[p.name == "j1.rx", "status"].item() == "fixed-user"
    # the command line overrides the file
    assert main(["calibrate", MODEL, CAL, "--config", str(cfg), "--max-iter", "100", "--out", str(tmp_path / "p")]) == 0
    s2 = pd.read_csv(tmp_path / "p" / "summary.csv")
    assert s2.success[0] and s2.iterations[0] > 3
    capsys.readouterr()


@pytest.mark.parametrize(
    "text, message",
    [
        ("max_itr = 3\n", r"run\.toml: unknown key 'max_itr'.*max_iter"),
        ("max_iter = 'many'\n", r"run\.toml: key 'max_iter': bad value 'many'"),
        ("scaling = 'lots'\n", r"run\.toml: key 'scaling': 'lots' is not one of none, thesis"),
        ("allow_failure = 1\n", r"run\.toml: key 'allow_failure': expected true or false"),
        ("max_iter = \n", r"run\.toml: not valid TOML"),
    ],
)
def test_config_errors(tmp_path, capsys, text, message):
    cfg = tmp_path / "run.toml"
    cfg.write_text(text)
    assert main(["calibrate", MODEL, CAL, "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


def test_config_works_for_flags_of_other_commands(tmp_path, capsys):
    """Keys map from the parser generically: identifiability's --seed/--at work without special code."""
    cfg = tmp_path / "run.toml"
    cfg.write_text("at = 'random'\nseed = 3\n")
    assert main(["identifiability", MODEL, CAL, "--config", str(cfg)]) == 0
    assert "random point near them (seed 3)" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- messages


def test_singular_start_note_once_and_right(tmp_path, capsys):
    assert main(["calibrate", MODEL, CAL, "--method", "all", "--no-figures", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("singular start") == 1
    note = next(ln for ln in out.splitlines() if "singular start" in ln)
    assert "rank-deficient at the start point" in note and "full rank" in note
    assert "identifiable there" not in note
    assert len(re.findall(r"rank of J at the solution +27 of 27 free \(full\)", out)) == 5


def test_fk_does_not_warn_about_unused_rotations(capsys):
    assert not cc.load_model(MODEL).has_orientation
    assert main(["fk", MODEL, CAL]) == 0
    cap = capsys.readouterr()
    assert "non-orthonormal" not in cap.err and "measured − predicted" in cap.out


def test_pose_labels_kept(tmp_path, capsys):
    df = pd.read_csv(CAL)
    df.insert(0, "pose", [f"P{i:02d}" for i in range(1, len(df) + 1)]) if "pose" not in df else df.__setitem__(
        "pose", [f"P{i:02d}" for i in range(1, len(df) + 1)]
    )
    f = tmp_path / "labelled.csv"
    df.to_csv(f, index=False)
    meas = cc.load_measurements(f, cc.load_model(MODEL))
    assert list(meas.pose[:2]) == ["P01", "P02"]
    assert main(["calibrate", MODEL, str(f), "--no-figures", "--out", str(tmp_path / "o")]) == 0
    r = pd.read_csv(tmp_path / "o" / "residuals.csv")
    assert r.pose.iloc[0] == "P01"
    no_pose = tmp_path / "nopose.csv"
    df.drop(columns="pose").to_csv(no_pose, index=False)
    assert list(cc.load_measurements(no_pose).pose[:3]) == [1, 2, 3]


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not found")
def test_readme_c_example_compiles(tmp_path):
    """The guide's C call example (which uses M_PI) compiles with the printed -std=c99 flags and runs."""
    from casadical.codegen import CFLAGS, export_c

    readme = (REPO / "docs" / "guide" / "python-and-c.md").read_text()
    m = re.search(r"```c\n(.*?)```", readme, re.S)
    assert m, "docs/guide/python-and-c.md has a ```c example"
    src = m.group(1)
    assert "M_PI" in src
    model = cc.load_model(MODEL)
    export_c(model, None, tmp_path, "puma560")
    (tmp_path / "main.c").write_text(src)
    subprocess.run(
        ["gcc", *CFLAGS, "-o", str(tmp_path / "main"), str(tmp_path / "main.c"), str(tmp_path / "puma560.c"), "-lm"],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    run = subprocess.run([str(tmp_path / "main")], capture_output=True, text=True, check=True)
    xyz = np.array(run.stdout.split()[-3:], float)
    kin = cc.Kinematics(model)
    q = np.radians([[10, 20, 30, 40, 50, 60]])
    np.testing.assert_allclose(xyz, kin.positions(model.eta_nominal, q)[0], atol=1e-9)


def test_design_names_poses_by_label(tmp_path, capsys):
    df = pd.read_csv(VAL)
    labels = [f"V{i:02d}" for i in range(1, len(df) + 1)]
    if "pose" in df:
        df["pose"] = labels
    else:
        df.insert(0, "pose", labels)
    f = tmp_path / "cand.csv"
    df.to_csv(f, index=False)
    assert main(["design", MODEL, str(f), "-k", "12", "--out", str(tmp_path / "chosen.csv")]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("chosen poses: "))
    chosen = line[len("chosen poses: ") :].split(", ")
    assert len(chosen) == 12 and set(chosen) <= set(labels)
    assert sorted(pd.read_csv(tmp_path / "chosen.csv")["pose"]) == sorted(chosen)


# ------------------------------------------------------------------------------------------------ figures
# what an engineer reads off each figure: labels, titles and the number of drawn lines and marks, not pixels


@pytest.fixture(scope="module")
def puma_runs():
    """PUMA 560 calibrated by all five methods (results and tables, in-process)."""
    import warnings

    from casadical.cli.calibrate import calibration_tables

    pu = cc.puma560()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results, tables, _ = calibration_tables(pu.model, pu.data, pu.validation, list(cc.METHODS))
    return pu, results, tables


def _drawn(monkeypatch, kind, data):
    """The matplotlib Figure that :func:`figure_draw.draw` makes (its saving skipped)."""
    from casadical import figure_draw as fd

    figs = []
    monkeypatch.setattr(fd, "_save", lambda fig, path: figs.append(fig))
    fd.draw(kind, data, None)
    return figs[0]


def _jobs(results, tables):
    from casadical import report_figures as rf

    return {name: (kind, data) for name, kind, data in rf.figure_jobs(results, tables)}


def test_pose_axis_keeps_the_labels_above_40_poses(monkeypatch):
    from casadical import report_figures as rf

    n = 173
    rng = np.random.default_rng(1)
    poses = np.arange(1001, 1001 + n)

    def frame(method, scale):
        d = scale * rng.normal(size=(n, 3))
        return pd.DataFrame(
            {
                "method": method,
                "variant": "",
                "set": "calibration",
                "pose": poses,
                "dx_mm": d[:, 0],
                "dy_mm": d[:, 1],
                "dz_mm": d[:, 2],
                "error_mm": np.linalg.norm(d, axis=1),
            }
        )

    data = rf._position_error_data(frame("two-step", 0.1), frame("start", 10.0))
    ax = _drawn(monkeypatch, "position_error", data).axes[0]
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks[0] == "1001" and set(ticks) <= {str(p) for p in poses}  # labels, never a 0-based index
    assert len(ticks) <= rf.MAX_TICKS and len(ticks) == len(range(0, n, -(-n // rf.MAX_TICKS)))
    assert ax.get_xlabel() == "pose label (file order)"
    assert [len(ln.get_xdata()) for ln in ax.get_lines()] == [n, n]
    small = rf._position_error_data(frame("two-step", 0.1).head(24), frame("start", 10.0).head(24))
    ax = _drawn(monkeypatch, "position_error", small).axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == [str(p) for p in poses[:24]]  # every pose's label
    named = frame("two-step", 0.1).head(5).assign(pose=[f"cell3-2024-05-{k:03d}" for k in range(5)])
    ax = _drawn(monkeypatch, "position_error", rf._position_error_data(named, named.assign(method="start"))).axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["…" + f"cell3-2024-05-{k:03d}"[-15:] for k in range(5)]


def test_agreeing_methods_are_drawn_once_and_said_to_agree(puma_runs, monkeypatch):
    from casadical import report_figures as rf

    pu, results, tables = puma_runs
    groups = rf.agreement_groups(results, tables)
    assert [[m for m, _ in g] for g in groups] == [list(cc.METHODS)]
    jobs = _jobs(results, tables)
    assert [n for n in jobs if n.startswith("correlations_")] == ["correlations_two-step.png"]  # one map, not 5
    fig = _drawn(monkeypatch, *jobs["position_error.png"])
    for ax in fig.axes:
        assert len(ax.get_lines()) == 2  # before, and the five agreeing methods once
        legend = [t.get_text().replace("\n", " ") for t in ax.get_legend().get_texts()]
        assert legend == ["before (start model)", "after: two-step = standard = varpro = ipopt = scipy-lm"]
    assert "all 5 methods agree (per-pose residuals within 0.1 µm" in fig._suptitle.get_text().replace("\n", " ")
    hist = _drawn(monkeypatch, *jobs["residuals_per_axis.png"])
    assert all(len(ax.patches) == 1 for ax in hist.axes)  # one step histogram per axis
    changes = _drawn(monkeypatch, *jobs["parameter_changes.png"])
    assert [len(ax.containers) for ax in changes.axes] == [1, 1]  # one bar set per panel
    # a method 1 µm off is a curve of its own
    moved = dict(tables, residuals=tables["residuals"].copy())
    r = moved["residuals"]
    r.loc[r.method == "varpro", "dx_mm"] += 1e-3
    assert [[m for m, _ in g] for g in rf.agreement_groups(results, moved)] == [
        ["two-step", "standard", "ipopt", "scipy-lm"],
        ["varpro"],
    ]
    fig = _drawn(monkeypatch, *_jobs(results, moved)["position_error.png"])
    assert len(fig.axes[0].get_lines()) == 3
    assert "these methods agree: two-step = standard = ipopt = scipy-lm" in fig._suptitle.get_text().replace("\n", " ")


def test_report_md_says_the_methods_agree(puma_runs):
    import argparse

    from casadical import report_figures as rf

    pu, results, tables = puma_runs
    names = list(_jobs(results, tables))
    md = rf.report_markdown(pu.model, results, tables, argparse.Namespace(data=CAL, validate=VAL), names)
    assert "All 5 methods agree (per-pose residuals within 0.1 µm" in md
    assert "Correlation matrix of the free parameters, two-step = standard = varpro = ipopt = scipy-lm." in md


def test_parameter_changes_are_not_squashed_by_the_wrist(puma_runs, monkeypatch):
    pu, results, tables = puma_runs
    kind, data = _jobs(
        results[:1], {**tables, "residuals": tables["residuals"][tables["residuals"].method == "two-step"]}
    )["parameter_changes.png"]
    fig = _drawn(monkeypatch, kind, data)
    p = tables["parameters"][tables["parameters"].method == "two-step"]
    for ax, k, unit in zip(fig.axes, ("rotation", "translation"), ("deg", "mm")):
        d = p[p.kind == k]
        lim = ax.get_xlim()[1]
        assert lim >= d.change.abs().max() and lim < (2 * d.std_error).max() / 2  # scaled by the changes
        assert [t.get_text() for t in ax.get_yticklabels()] == list(d.name)
        assert len(ax.containers[0].patches) == len(d)
        clipped = d[(d.change.abs() + 2 * d.std_error) > lim]
        notes = [t.get_text() for t in ax.texts]
        assert sorted(notes) == sorted(f"±2σ = {2 * s:.3g} {unit}" for s in clipped.std_error)
        assert {"j6.ry", "j6.tx"} & set(clipped.name)
        hollow = [b.get_facecolor()[3] == 0 for b in ax.containers[0].patches]
        assert hollow == list(d.change.abs() <= 2 * d.std_error)  # hollow: within 2σ of zero
        assert ax.get_xlabel().startswith(f"{k} change = estimate − nominal ({unit}); whiskers ±2σ")


def test_rotation_error_figure_for_pose_fits_only(monkeypatch):
    import warnings

    from casadical.cli.calibrate import calibration_tables
    from casadical.data import load_measurements
    from casadical.model import load_model

    m = load_model(PUMA / "model_orientation.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal, val = (load_measurements(PUMA / f, m) for f in ("calibration.csv", "validation.csv"))
        results, tables, _ = calibration_tables(m, cal, val, ["two-step"], fit={"sigma_pos": 0.1, "sigma_rot": 0.05})
    jobs = _jobs(results, tables)
    assert "rotation_error.png" in jobs
    fig = _drawn(monkeypatch, *jobs["rotation_error.png"])
    assert [ax.get_title() for ax in fig.axes] == [
        "rotation error per pose, calibration set",
        "rotation error per pose, validation set",
    ]
    for ax, n in zip(fig.axes, (24, 23)):
        assert ax.get_ylabel() == "angle of R_predᵀR_meas (deg)"
        assert [len(ln.get_xdata()) for ln in ax.get_lines()] == [n, n]
        after = ax.get_lines()[1].get_ydata()
        r = tables["residuals"]
        np.testing.assert_allclose(after, r[r.set == ("calibration" if n == 24 else "validation")].rot_error_deg)
    pu = cc.puma560()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res2, tab2, _ = calibration_tables(pu.model, pu.data, None, ["two-step"])
    assert "rotation_error.png" not in _jobs(res2, tab2)  # a position fit has no rotation errors to show


def test_residuals_against_joint_values(puma_runs, monkeypatch):
    pu, results, tables = puma_runs
    kind, data = _jobs(results, tables)["residuals_vs_joints.png"]
    fig = _drawn(monkeypatch, kind, data)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_xlabel() for ax in axes] == [f"q{k} (deg)" for k in range(1, 7)]
    r = tables["residuals"]
    two = r[r.method == "two-step"]
    for j, ax in enumerate(axes):
        lines = ax.get_lines()[:6]  # dx, dy, dz of the calibration set, then of the validation set
        assert [len(ln.get_xdata()) for ln in lines] == [24] * 3 + [23] * 3
        np.testing.assert_allclose(lines[0].get_xdata(), pu.data.q[:, j])
        np.testing.assert_allclose(lines[4].get_ydata(), two[two.set == "validation"].dy_mm)
    assert "a trend or a periodic pattern is an error the geometric model lacks" in fig._suptitle.get_text().replace(
        "\n", " "
    )
    assert [t.get_text() for t in fig.legends[0].get_texts()][:3] == [
        "dx, calibration",
        "dy, calibration",
        "dz, calibration",
    ]


def test_joint_axes_carry_the_urdf_names(tmp_path):
    from casadical.cli.calibrate import joint_values
    from casadical.model import load_model

    named = load_model(REPO / "tests" / "bad_inputs" / "files" / "model_named_joints.txt")
    assert joint_values(named, {})["labels"] == ["q1 shoulder (deg)", "q2 elbow (deg)"]


def test_changes_without_standard_errors_are_hatched_not_called_significant(monkeypatch):
    from casadical import report_figures as rf

    p = pd.DataFrame(
        {
            "method": ["a", "a", "b", "b"],
            "variant": "",
            "name": ["j1.rx", "j1.tx"] * 2,
            "kind": ["rotation", "translation"] * 2,
            "status": "identified",
            "change": [0.5, 2.0, 0.5, 2.0],
            "std_error": [0.1, 0.1, np.nan, np.nan],
        }
    )
    fig = _drawn(monkeypatch, "parameter_changes", rf._parameter_changes_data(p))
    for ax in fig.axes:
        a, b = ax.containers
        assert [x.get_hatch() for x in a.patches] == [None] and a.patches[0].get_facecolor()[3] > 0
        assert [x.get_hatch() for x in b.patches] == ["////"] and b.patches[0].get_facecolor()[3] == 0


def _frame_by_concatenation(residuals):
    """residual_frame as it was written before it filled one block (the reference of the test below)."""
    d = np.concatenate([r.position for r in residuals])
    df = pd.DataFrame(
        {
            "method": pd.Categorical(np.concatenate([[r.method] * len(r.pose) for r in residuals])),
            "variant": pd.Categorical(np.concatenate([[r.variant] * len(r.pose) for r in residuals])),
            "set": pd.Categorical(np.concatenate([[r.set] * len(r.pose) for r in residuals])),
            "pose": np.concatenate([r.pose for r in residuals]).astype(np.int32),
            "dx_mm": d[:, 0],
            "dy_mm": d[:, 1],
            "dz_mm": d[:, 2],
            "error_mm": np.linalg.norm(d, axis=1),
        }
    )
    rot = np.concatenate(
        [
            np.degrees(np.linalg.norm(r.rotation, axis=1)) if r.rotation is not None else np.full(len(r.pose), np.nan)
            for r in residuals
        ]
    )
    has_rot = any(r.rotation is not None for r in residuals)
    if has_rot and residuals[0].rotation is not None:
        df["rot_error_deg"] = rot
    df["outlier"] = np.concatenate([r.outlier for r in residuals])
    if has_rot and "rot_error_deg" not in df:
        df["rot_error_deg"] = rot
    return df


@pytest.mark.parametrize("n", [30, 12_000])  # the one-constructor path and the block path (> 10⁴ rows)
@pytest.mark.parametrize("rot", ["none", "first", "second"])
def test_residual_frame_matches_the_concatenated_frame(n, rot):
    from casadical.analysis import PoseResiduals
    from casadical.report import residual_frame

    rng = np.random.default_rng(n)
    runs = [
        PoseResiduals(
            m,
            v,
            s,
            np.arange(1, n + 1),
            rng.normal(size=(n, 3)),
            rng.normal(size=(n, 3)) * 1e-3 if rot == ("first" if s == "calibration" else "second") else None,
            rng.random(n) > 0.9,
        )
        for m, v in (("start", ""), ("levmar", "x"))
        for s in ("calibration", "validation")
    ]
    got, ref = residual_frame(runs), _frame_by_concatenation(runs)
    pd.testing.assert_frame_equal(got, ref, check_categorical=False, check_exact=True)
    assert got.to_csv(index=False, float_format="%.10g") == ref.to_csv(index=False, float_format="%.10g")
    slim = residual_frame(runs, errors_only=True)  # tables['_start']: no components, no flags
    want = [c for c in ref.columns if c not in ("dx_mm", "dy_mm", "dz_mm", "outlier")]
    pd.testing.assert_frame_equal(slim, ref[want], check_categorical=False, check_exact=True)

"""``casadical export-c``: generated C code compiles strictly and matches the CasADi Functions."""

from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
import pytest

from casadical.cli import main
from casadical.codegen import (
    CFLAGS,
    FUNCTIONS,
    ParameterFileError,
    build_c,
    check_prefix,
    codegen_functions,
    default_prefix,
    estimate_column,
    export_c,
    mark_unused_parameters,
    read_parameters_csv,
    sanitize_identifier,
)
from casadical.kinematics import Kinematics
from casadical.model import RobotModel, load_model, parse_model

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
ROBOTS = ("puma560", "gmf_sr110", "arm7")
TOL = 1e-12

needs_gcc = pytest.mark.skipif(
    shutil.which("gcc") is None, reason="gcc not found on PATH: cannot compile the generated C code"
)

PRISMATIC_MODEL = """! a 4-joint robot with a prismatic third joint (SCARA-like)
n,n,n,a,a,a
r,c,i,x
0.5
r,c,i,y
-0.3
t,c,i,x
10
t,c,i,y
-5
r,a,k,z
0
t,c,k,x
300
r,c,i,x
0.2
r,c,i,y
0.1
t,c,i,y
1
r,a,k,z
0
t,c,i,x
250
t,c,i,y
2
t,a,k,z
0
r,c,k,x
180
r,c,i,x
-0.4
t,c,i,x
0.5
r,a,k,z
0
t,c,i,z
80
"""


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _random_q(model: RobotModel, rng: np.random.Generator) -> np.ndarray:
    return np.array(
        [rng.uniform(-math.pi, math.pi) if e.kind == "R" else rng.uniform(-200.0, 200.0) for e in model.joints]
    )


def _perturbed_eta(model: RobotModel, rng: np.random.Generator) -> np.ndarray:
    """Nominal eta plus ~1° / ~1 mm noise, so baked-in values differ from the model file."""
    noise = np.where(
        [e.kind == "R" for e in model.parameters],
        rng.normal(0.0, math.radians(1.0), model.n_params),
        rng.normal(0.0, 1.0, model.n_params),
    )
    return model.eta_nominal + noise


def _close(a, b, tol: float = TOL) -> None:
    a, b = ca.DM(a).full(), ca.DM(b).full()  # numpy vectors become columns like CasADi's
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol)


def _export_and_build(model: RobotModel, eta, out: Path, prefix: str):
    paths = export_c(model, eta, out, prefix, params_source="test")
    so = build_c([paths["c"]], out / f"lib{prefix}.so", shared=True)
    return paths, so


def _check_all(model: RobotModel, eta: np.ndarray, prefix: str, so: Path, n_samples: int = 4) -> None:
    """Every exported function: C (via casadi.external) == its Python Function == Kinematics, to 1e-12."""
    kin = Kinematics(model)
    funcs = codegen_functions(model, eta, prefix, kin)
    ext = {k: ca.external(f"{prefix}_{k}", str(so)) for k in FUNCTIONS}
    rng = _rng(1)
    for _ in range(n_samples):
        q = _random_q(model, rng)
        e = _perturbed_eta(model, rng)
        r, t = model.split(e)
        pm = rng.normal(0.0, 500.0, 3)
        inputs = {
            "fk": [q],
            "fk_eta": [q, e],
            "position_residual": [e, q, pm],
            "jacobian": [e, q],
            "rc": [r, q],
            "drc": [r, t, q],
        }
        _, J = kin.position_jacobian(q, e)
        R, c = kin.rc(r, q)
        reference = {
            "fk": [kin.fk(q, eta)],
            "fk_eta": [kin.fk(q, e)],
            "position_residual": [pm - kin.position(q, e).full().ravel()],
            "jacobian": [J],
            "rc": [R, c],
            "drc": [kin.drc(r, t, q)],
        }
        for k in FUNCTIONS:
            assert ext[k].n_in() == len(inputs[k]) and ext[k].n_out() == len(reference[k]), k
            got = ext[k].call(inputs[k])
            py = funcs[k].call(inputs[k])
            for g, p, ref in zip(got, py, reference[k]):
                assert g.sparsity().is_dense(), f"{prefix}_{k}: output should be dense"
                _close(g, p)
                _close(g, ref)


# ---------------------------------------------------------------------------
# compile + compare for the thesis robots and the 7-joint arm


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Exported and compiled (strict flags) shared libraries, one per robot, with perturbed baked-in eta."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found on PATH: cannot compile the generated C code")
    out = {}
    for i, name in enumerate(ROBOTS):
        model = load_model(PROBLEMS / name / "model.txt")
        eta = _perturbed_eta(model, _rng(10 + i))
        d = tmp_path_factory.mktemp(name)
        paths, so = _export_and_build(model, eta, d, name)
        out[name] = (model, eta, paths, so)
    return out


@needs_gcc
@pytest.mark.parametrize("robot", ROBOTS)
def test_generated_c_matches_casadi(built, robot):
    model, eta, _, so = built[robot]
    _check_all(model, eta, robot, so)


@needs_gcc
@pytest.mark.parametrize("robot", ROBOTS)
def test_generated_files_are_self_contained_and_documented(built, robot):
    model, eta, paths, _ = built[robot]
    c_src = paths["c"].read_text()
    h_src = paths["h"].read_text()
    includes = {line.split()[1] for line in c_src.splitlines() if line.startswith("#include")}
    assert includes == {"<math.h>"}
    assert "pragma" not in c_src and "pragma" not in h_src  # no warnings switched off in the code
    assert " ".join(CFLAGS) in h_src and "-lm" in h_src
    for k in FUNCTIONS:
        assert f"int {robot}_{k}(const casadi_real** arg" in h_src
    assert "RADIANS" in h_src and "p_measured - p_model" in h_src and "column-major" in h_src
    for name in model.names:
        assert name in h_src
    assert f"#define {robot}_N_ETA {model.n_params}" in h_src


def test_cflags_are_strict():
    for flag in ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"):
        assert flag in CFLAGS


# ---------------------------------------------------------------------------
# example program vs `casadical fk`


@needs_gcc
def test_example_program_matches_cli_fk(tmp_path):
    model_path = PROBLEMS / "puma560" / "model.txt"
    data = PROBLEMS / "puma560" / "calibration.csv"
    out = tmp_path / "c"
    assert main(["export-c", str(model_path), "--out", str(out)]) == 0
    prefix = "puma560"
    exe = build_c([out / f"{prefix}_example.c", out / f"{prefix}.c"], out / f"{prefix}_example")
    run = subprocess.run([str(exe), str(data)], capture_output=True, text=True, check=True)
    (tmp_path / "example.csv").write_text(run.stdout)
    got = pd.read_csv(tmp_path / "example.csv")
    assert main(["fk", str(model_path), str(data), "--out", str(tmp_path / "fk.csv")]) == 0
    ref = pd.read_csv(tmp_path / "fk.csv")
    assert list(got["pose"]) == list(ref["pose"])
    for c in "xyz":
        np.testing.assert_allclose(got[f"{c}_mm"], ref[f"{c}_pred_mm"], atol=2e-6, rtol=0)
    # rotation against the Python kinematics (casadical fk prints positions only)
    model = load_model(model_path)
    meas = pd.read_csv(data)
    Q = model.joints_to_internal(meas[[f"q{j + 1}" for j in range(model.n_joints)]].to_numpy())
    T = Kinematics(model).fk_batch(model.eta_nominal, Q)
    R = got[[f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]].to_numpy().reshape(-1, 3, 3)
    np.testing.assert_allclose(R, T[:, :3, :3], atol=1e-11)
    np.testing.assert_allclose(got[["x_mm", "y_mm", "z_mm"]].to_numpy(), T[:, :3, 3], atol=1e-8)


@needs_gcc
def test_example_program_errors(tmp_path):
    out = tmp_path / "c"
    export_c(load_model(PROBLEMS / "puma560" / "model.txt"), None, out, "p")
    exe = build_c([out / "p_example.c", out / "p.c"], out / "p_example")
    bad = tmp_path / "bad.csv"
    bad.write_text("q1,q2,q3,q4,q5\n1,2,3,4,5\n")
    r = subprocess.run([str(exe), str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "missing joint column q6" in r.stderr
    bad.write_text("q1,q2,q3,q4,q5,q6\n1,2,x,4,5,6\n")
    r = subprocess.run([str(exe), str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "row 2, column q3" in r.stderr
    r = subprocess.run([str(exe), str(tmp_path / "nope.csv")], capture_output=True, text=True)
    assert r.returncode == 1 and "cannot open" in r.stderr


# ---------------------------------------------------------------------------
# prismatic joint


@needs_gcc
def test_prismatic_joint_model(tmp_path):
    d = tmp_path / "scara"
    d.mkdir()
    (d / "model.txt").write_text(PRISMATIC_MODEL)
    model = load_model(d / "model.txt")
    assert [e.kind for e in model.joints] == ["R", "R", "T", "R"]
    assert default_prefix(d / "model.txt") == "scara"
    eta = _perturbed_eta(model, _rng(3))
    out = tmp_path / "c"
    paths, so = _export_and_build(model, eta, out, "scara")
    _check_all(model, eta, "scara", so)
    # the example converts degrees for the revolute joints only
    exe = build_c([paths["example"], paths["c"]], out / "scara_example")
    csv = tmp_path / "q.csv"
    Qf = np.array([[10.0, -20.0, 55.5, 30.0], [-100.0, 45.0, -12.25, 170.0]])
    pd.DataFrame({"label": ["a", "b"], "Q1": Qf[:, 0], "q2": Qf[:, 1], "q3": Qf[:, 2], "q4": Qf[:, 3]}).to_csv(
        csv, index=False
    )
    run = subprocess.run([str(exe), str(csv)], capture_output=True, text=True, check=True)
    (tmp_path / "o.csv").write_text(run.stdout)
    got = pd.read_csv(tmp_path / "o.csv")
    assert list(got["pose"]) == [1, 2]
    T = Kinematics(model).fk_batch(eta, model.joints_to_internal(Qf))
    np.testing.assert_allclose(got[["x_mm", "y_mm", "z_mm"]].to_numpy(), T[:, :3, 3], atol=1e-8)


# ---------------------------------------------------------------------------
# parameters.csv


def _params_frame(model: RobotModel, values_file_units: dict[str, np.ndarray]) -> pd.DataFrame:
    df = pd.DataFrame(
        {
            "name": model.names,
            "kind": ["rotation" if e.kind == "R" else "translation" for e in model.parameters],
            "axis": [e.axis.lower() for e in model.parameters],
            "unit": [e.unit for e in model.parameters],
            "nominal": [e.value for e in model.parameters],
        }
    )
    for col, v in values_file_units.items():
        df[col] = v
    df["change"] = df[next(iter(values_file_units))] - df["nominal"]
    return df


@needs_gcc
def test_params_are_baked_in(tmp_path):
    model_path = PROBLEMS / "puma560" / "model.txt"
    model = load_model(model_path)
    eta = _perturbed_eta(model, _rng(5))
    file_vals = model.eta_to_file_units(eta)
    csv = tmp_path / "calib" / "parameters.csv"
    csv.parent.mkdir()
    _params_frame(model, {"estimate": file_vals}).assign(std_error=0.01).to_csv(csv, index=False, float_format="%.17g")
    out = tmp_path / "c"
    assert main(["export-c", str(model_path), "--params", str(csv), "--out", str(out), "--prefix", "cal"]) == 0
    np.testing.assert_allclose(read_parameters_csv(csv, model), eta, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(read_parameters_csv(csv.parent, model), eta, rtol=1e-15, atol=1e-15)
    so = build_c([out / "cal.c"], out / "libcal.so", shared=True)
    fk = ca.external("cal_fk", str(so))
    kin = Kinematics(model)
    rng = _rng(6)
    for _ in range(5):
        q = _random_q(model, rng)
        _close(fk(q), kin.fk(q, eta))
    assert str(csv) in (out / "cal.h").read_text()


@needs_gcc
def test_params_method_column(tmp_path):
    model_path = PROBLEMS / "gmf_sr110" / "model.txt"
    model = load_model(model_path)
    e1, e2 = _perturbed_eta(model, _rng(7)), _perturbed_eta(model, _rng(8))
    csv = tmp_path / "parameters.csv"
    _params_frame(
        model, {"estimate_two-step": model.eta_to_file_units(e1), "estimate_standard": model.eta_to_file_units(e2)}
    ).to_csv(csv, index=False, float_format="%.17g")
    with pytest.raises(ParameterFileError, match=r"several methods \(two-step, standard\).*--method"):
        read_parameters_csv(csv, model)  # wide (older) format: several methods need --method
    np.testing.assert_allclose(read_parameters_csv(csv, model, "two-step"), e1, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(read_parameters_csv(csv, model, "standard"), e2, rtol=1e-15, atol=1e-15)
    out = tmp_path / "c"
    assert main(["export-c", str(model_path), "--params", str(csv), "--method", "standard", "--out", str(out)]) == 0
    so = build_c([out / "gmf_sr110.c"], out / "libg.so", shared=True)
    q = _random_q(model, _rng(9))
    _close(ca.external("gmf_sr110_fk", str(so))(q), Kinematics(model).fk(q, e2))


def test_estimate_column_choice():
    assert estimate_column(["name", "estimate", "estimate_x"], None) == "estimate"
    with pytest.raises(ParameterFileError, match=r"several methods \(standard, two-step\)"):
        estimate_column(["name", "estimate_standard", "estimate_two-step"], None)
    assert estimate_column(["name", "estimate_vp"], None) == "estimate_vp"
    assert estimate_column(["name", "Estimate_VP"], "vp") == "Estimate_VP"
    assert estimate_column(["name", "estimate_vp"], "estimate_vp") == "estimate_vp"
    with pytest.raises(ParameterFileError, match=r"f\.csv.*--method.*estimate_a, estimate_b"):
        estimate_column(["name", "estimate_a", "estimate_b"], None, "f.csv")
    with pytest.raises(ParameterFileError, match=r"f\.csv: no estimate column for method 'c'.*estimate_a"):
        estimate_column(["name", "estimate_a", "estimate_b"], "c", "f.csv")
    with pytest.raises(ParameterFileError, match="no estimate column"):
        estimate_column(["name", "nominal"], None, "f.csv")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda df: df.drop(index=3), r"missing parameter\(s\) \['j1.ty'\]"),
        (lambda df: pd.concat([df, df.iloc[[0]].assign(name="j9.rx")]), r"not identified parameters.*'j9.rx'"),
        (lambda df: pd.concat([df, df.iloc[[2]]]), r"'j1.tx' appears twice \(rows 4 and 29\)"),
        (
            lambda df: df.assign(estimate=df["estimate"].astype(object).where(df.index != 5, "abc")),
            r"row 7, column 'estimate': 'abc' is not a number",
        ),
        (lambda df: df.assign(estimate=df["estimate"].where(df.index != 1, np.nan)), r"row 3.*not (a number|finite)"),
        (lambda df: df.assign(unit=df["unit"].where(df.index != 0, "rad")), r"row 2, column 'unit': j1.rx is in 'rad'"),
        (lambda df: df.rename(columns={"estimate": "value"}), r"no estimate column"),
        (lambda df: df.drop(columns="name"), r"missing column 'name'"),
    ],
)
def test_bad_parameters_csv(tmp_path, puma_model, edit, message):
    csv = tmp_path / "parameters.csv"
    edit(_params_frame(puma_model, {"estimate": puma_model.eta_to_file_units(puma_model.eta_nominal)})).to_csv(
        csv, index=False
    )
    with pytest.raises(ParameterFileError, match=message) as info:
        read_parameters_csv(csv, puma_model)
    assert str(csv) in str(info.value)


def test_bad_parameters_cli(tmp_path, capsys):
    model_path = str(PROBLEMS / "puma560" / "model.txt")
    assert main(["export-c", model_path, "--params", str(tmp_path / "missing.csv"), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "export-c: error:" in err and "missing.csv" in err and "not found" in err
    (tmp_path / "empty.csv").write_text("")
    assert main(["export-c", model_path, "--params", str(tmp_path / "empty.csv"), "--out", str(tmp_path)]) == 1
    assert "empty" in capsys.readouterr().err
    assert main(["export-c", model_path, "--method", "two-step", "--out", str(tmp_path)]) == 1
    assert "--params" in capsys.readouterr().err
    assert main(["export-c", model_path, "--out", str(tmp_path), "--prefix", "bad-name"]) == 1
    assert "not a usable C identifier" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# small pieces


def test_prefix_names():
    assert default_prefix(PROBLEMS / "puma560" / "model.txt") == "puma560"
    assert default_prefix(PROBLEMS / "gmf_sr110" / "model.txt") == "gmf_sr110"
    assert sanitize_identifier("7-dof arm (v2)") == "robot_7_dof_arm_v2"
    assert sanitize_identifier("__x__y__") == "x_y"
    assert sanitize_identifier("") == "robot"
    for good in ("puma560", "a_b", "arm7"):
        assert check_prefix(good) == good
    for bad in ("7a", "a__b", "a_", "_a", "a-b", ""):
        with pytest.raises(ValueError):
            check_prefix(bad)
        assert ca.Function.check_name(sanitize_identifier(bad))


def test_mark_unused_parameters():
    src = (
        "static int f(const double** arg, double* w, int mem) {\n  return arg[0][0] > 0;\n}\n\n"
        "void g_release(int mem) {\n}\n\nint h(void) { return 1; }\n"
        "int k(int i) { switch (i) { case 0: return 1; default: return 0; } }\n"
    )
    out = mark_unused_parameters(src)
    assert "{\n  (void)w; (void)mem;\n  return arg[0][0] > 0;\n}" in out
    assert "void g_release(int mem) {\n  (void)mem;\n}" in out
    assert "int h(void) { return 1; }" in out
    assert "(void)i" not in out


def test_model_without_rotational_parameters(tmp_path):
    """N_R = 0: rc/drc have empty inputs/outputs and still generate."""
    model = parse_model("n,n,n,a,a,a\nt,c,i,x\n100\nr,a,k,z\n0\nt,c,i,x\n50\nt,c,i,z\n10\n", "<t>")
    assert model.n_rot == 0
    funcs = codegen_functions(model, None, "tonly")
    assert funcs["drc"].size_out(0) == (3, 0)
    paths = export_c(model, None, tmp_path, "tonly")
    if shutil.which("gcc") is not None:
        so = build_c([paths["c"]], tmp_path / "libtonly.so", shared=True)
        _check_all(model, model.eta_nominal, "tonly", so, n_samples=2)


def test_build_c_honours_cc(tmp_path, monkeypatch):
    """build_c compiles with the compiler the kernels use: $CC when set (issue 28)."""
    import stat

    real = shutil.which("gcc") or shutil.which("cc")
    if real is None:
        pytest.skip("no C compiler")
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "mycc"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec {real} "$@"\n')
    wrapper.chmod(wrapper.stat().st_mode | stat.S_IXUSR)
    src = tmp_path / "one.c"
    src.write_text("int one(void) { return 1; }\n")
    monkeypatch.setenv("CC", str(wrapper))
    so = build_c([src], tmp_path / "libone.so", shared=True)
    assert so.exists() and "libone.so" in log.read_text()

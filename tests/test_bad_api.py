"""Hostile arguments at the Python API's entry points (issue 23 A.10): clear ValueErrors, never CasADi's.

The command line refuses these through argparse and the option parsers; the API took them and either
raised raw CasADi errors ("Degenerate map operation", "mismatching shape") or ran with a meaningless
value (f_scale=-1 converged). Sibling of the CLI corpus tests/bad_inputs/.
"""

from __future__ import annotations

import numpy as np
import pytest

import casadical as cc
from casadical.fleet import FleetError, parse_options, redact
from casadical.solvers import Options, prepare, solve_prepared
from casadical.solvers.spec import parse_method_spec


@pytest.fixture(scope="module")
def puma():
    return cc.puma560()


@pytest.mark.parametrize(
    "method, kw, match",
    [
        ("two-step", {"chunk": 0}, "bad value 0 for chunk: expected a whole number with value ≥ 1"),
        ("varpro", {"chunk": -1}, "bad value -1 for chunk"),
        ("two-step", {"chunk": 2.5}, "bad value 2.5 for chunk"),
        ("two-step", {"workers": 0}, "bad value 0 for workers"),
        ("varpro", {"lam0": -1.0}, "bad value -1.0 for lam0: expected a finite number > 0"),
        ("varpro", {"lam0": float("nan")}, "bad value nan for lam0"),
        ("scipy-lm", {"x_scale": 0}, "bad value 0 for x_scale"),
        ("ipopt", {"print_level": 99}, "bad value 99 for print_level"),
        (
            "varpro",
            {"jacobian": "kaufmann"},
            "bad value 'kaufmann' for jacobian: expected one of golub-pereyra, kaufman",
        ),
        ("two-step", {"bogus": 1}, "unknown option 'bogus' for method two-step"),
        (
            "two-step",
            {"loss": "huber", "f_scale": -1.0},
            r"f_scale \(the robust loss's residual scale\): expected a finite",
        ),
        ("two-step", {"loss": "huber", "f_scale": 0.0}, "f_scale"),
        ("scipy-lm", {"loss": "huber", "f_scale": float("nan")}, "f_scale"),
        ("two-step", {"sigma_pos": 0.0}, r"sigma_pos \(mm\)"),
        ("two-step", {"sigma_rot": float("inf")}, r"sigma_rot \(deg\)"),
        ("two-step", {"loss": "l1"}, "loss must be one of"),
    ],
)
def test_calibrate_refuses_meaningless_options(puma, method, kw, match):
    with pytest.raises(ValueError, match=match):
        cc.calibrate(puma.model, puma.data, method, **kw)


def test_solve_prepared_refuses_them_too(puma):
    prep = prepare(puma.model, puma.data, Options())
    with pytest.raises(ValueError, match="bad value 0 for chunk"):
        solve_prepared(prep, "two-step", chunk=0)
    with pytest.raises(ValueError, match="f_scale"):
        solve_prepared(prep, "two-step", loss="huber", f_scale=-1)
    with pytest.raises(TypeError, match="opts must be casadical.Options"):
        solve_prepared(prep, "two-step", opts={"max_iter": 5})
    res = solve_prepared(prep, "two-step", chunk=1024, loss="huber", f_scale=2.0)  # valid values still run
    assert res.success


def test_valid_spellings_still_accepted(puma):
    assert parse_method_spec("two-step:chunk=64,workers=none").options == {"chunk": 64, "workers": None}
    assert parse_method_spec("scipy-lm:x_scale=jac").options == {"x_scale": "jac"}
    with pytest.raises(ValueError, match="bad value '0' for chunk"):
        parse_method_spec("two-step:chunk=0")
    res = cc.calibrate(puma.model, puma.data, "scipy-lm", x_scale=1.0, loss="huber", f_scale=np.float64(3.0))
    assert res.success


def test_zero_poses_and_wrong_shapes_name_the_problem(puma):
    m = puma.model
    kin = cc.Kinematics(m)
    with pytest.raises(ValueError, match=r"Q must have shape \(M, 6\) with M ≥ 1"):
        kin.positions(m.eta_nominal, np.zeros((0, 6)))
    with pytest.raises(ValueError, match=r"Q must have shape \(M, 6\)"):
        kin.fk_batch(m.eta_nominal, np.zeros((4, 5)))
    with pytest.raises(ValueError, match=f"eta must have {m.n_params} values"):
        kin.jacobian_batch(np.zeros(3), np.zeros((4, 6)))
    with pytest.raises(ValueError, match="M ≥ 1"):
        cc.simulate_measurements(m, 0)
    with pytest.raises(ValueError, match="no poses"):
        cc.calibrate(m, puma.data.subset(np.array([], int)))
    np.testing.assert_allclose(
        kin.positions(m.eta_nominal.reshape(-1, 1), puma.data.q_internal(m)[:3]),
        kin.positions(m.eta_nominal, puma.data.q_internal(m)[:3]),
    )


def test_export_c_checks_eta(puma, tmp_path):
    m = puma.model
    for eta, match in (
        (np.zeros(3), r"eta must have shape \(27,\)"),
        (np.full(m.n_params, np.nan), "not finite"),
        (np.full(m.n_params, 1e300), "not a plausible estimate"),
    ):
        with pytest.raises(ValueError, match=match):
            cc.export_c(m, eta, tmp_path / "ec", "fk")
    assert not (tmp_path / "ec").exists()


@pytest.mark.parametrize(
    "cell, match",
    [
        ("f_scale=0", "f_scale"),
        ("f_scale=-1", "f_scale"),
        ("f_scale=nan", "f_scale"),
        ("chunk=0", "chunk"),
        ("max_iter=0", "max_iter"),
        ("loss=l2", "loss must be one of"),
        ("orientation=both", "orientation must be"),
        ("reject_outliers=maybe", "reject_outliers must be true or false"),
        ("sigma_pos=-2", "sigma_pos"),
    ],
)
def test_fleet_options_cell_values_checked(cell, match):
    with pytest.raises(FleetError, match=f"m.csv, line 2, column options: .*{match}"):
        parse_options(cell, "two-step", "m.csv, line 2, column options")
    assert parse_options("f_scale=2;loss=huber;chunk=512;workers=none", "two-step") == {
        "f_scale": 2,
        "loss": "huber",
        "chunk": 512,
        "workers": None,
    }


def test_redact_withholds_input_excerpts():
    passwd = "/etc/passwd: row 1: missing joint columns q1..qn (header is 'root:x:0:0:root:/root:/bin/bash')"
    assert "root" not in redact(passwd) and "<31 characters withheld>" in redact(passwd)
    kept = "d.csv: row 4, column 'x': 'n,a' is not a number; e.g. 'n,n,n,a,a,a'"
    assert redact(kept) == kept  # short plain excerpts (column names, numbers) stay
    assert "\n" not in redact("a\nb 'x\ny'") and len(redact("z" * 2000)) < 520

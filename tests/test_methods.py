"""The method registry (casadical.methods): one table read by the CLI, the spec parser, the solvers and fleets.

Adding a method is one module plus one entry: a toy method registered at run time shows up everywhere.
"""

from __future__ import annotations

import inspect
import subprocess
import sys

import pytest

from casadical import methods
from casadical.methods import MethodEntry, OptionSpec


def solve_toy(prep, opts, gain: float = 1.0, backend: str = "dense"):
    """A toy method: two-step (dense) with a ``gain`` option that it records (a wrapper, as a new method could be)."""
    from casadical.solvers.two_step import solve_two_step

    res = solve_two_step(prep, opts, backend=backend)
    res.method = "toy"
    res.extra["toy_gain"] = gain
    return res


TOY = MethodEntry(
    "toy",
    f"{__name__}:solve_toy",
    {
        "gain": OptionSpec(float, 1.0, "a number the toy records", methods.positive),
        "backend": OptionSpec(methods.choice("dense", "gram"), "dense", "two-step's backend"),
    },
    "two-step under another name (test_methods)",
)


@pytest.fixture
def toy():
    methods.register(TOY)
    try:
        yield TOY
    finally:
        methods.unregister("toy")


def _choices(parser, command: str, dest: str):
    sub = parser._defaults["_subparsers"].choices[command]
    return next(a for a in sub._actions if a.dest == dest)


def test_a_registered_method_is_seen_everywhere_and_gone_after(toy):
    from casadical import fleet, solvers
    from casadical.cli import build_parser
    from casadical.solvers.spec import METHOD_NAMES, METHOD_OPTIONS, check_method_options, parse_method_spec

    # solvers and the vocabulary
    assert "toy" in solvers.METHODS and solvers.METHODS[-1] == "toy" and "toy" in METHOD_NAMES
    assert solvers._SOLVE["toy"] is solve_toy and set(METHOD_OPTIONS["toy"]) == {"gain", "backend"}
    spec = parse_method_spec("toy:gain=2.5,max-iter=7")
    assert (spec.method, spec.options, spec.variant) == ("toy", {"gain": 2.5, "max_iter": 7}, "gain=2.5,max_iter=7")
    with pytest.raises(ValueError, match="bad value '-1' for gain"):
        parse_method_spec("toy:gain=-1")
    with pytest.raises(ValueError, match="unknown option 'chunk' for method toy"):
        check_method_options("toy", {"chunk": 4})
    # the CLI: calibrate's --method help and epilog, calibrate-many's --method choices
    ap = build_parser()
    assert "toy" in _choices(ap, "calibrate", "method").help
    assert "toy: two-step under another name" in ap._defaults["_subparsers"].choices["calibrate"].epilog
    assert "toy" in _choices(ap, "calibrate-many", "method").choices
    from casadical.cli.calibrate import method_specs

    assert [s.label for s in method_specs(["all"])][-1] == "toy"
    # fleets: the options a manifest cell accepts
    assert {"gain", "backend", "max_iter", "loss"} <= fleet._accepted_options("toy")
    assert fleet.parse_options("gain=3;max-iter=20", "toy") == {"gain": 3, "max_iter": 20}
    with pytest.raises(fleet.FleetError, match="'chunk' is not an option of method toy"):
        fleet.parse_options("chunk=4", "toy")

    methods.unregister("toy")
    try:
        assert "toy" not in solvers.METHODS and "toy" not in METHOD_OPTIONS and "toy" not in fleet_methods()
        with pytest.raises(ValueError, match="unknown method 'toy'"):
            parse_method_spec("toy")
        assert "toy" not in _choices(build_parser(), "calibrate-many", "method").choices
    finally:
        methods.register(TOY)  # the fixture removes it again


def fleet_methods():
    return methods.method_names()


def test_a_registered_method_calibrates_from_the_api_and_the_shell(toy, puma_model, problems_path, tmp_path):
    import pandas as pd

    from casadical import calibrate, load_measurements
    from casadical.cli import main

    model = puma_model
    pu = problems_path / "puma560"
    cal = load_measurements(pu / "calibration.csv", model)
    res = calibrate(model, cal, "toy", gain=2.0)
    ref = calibrate(model, cal, "two-step", backend="dense")
    assert res.success and res.extra["toy_gain"] == 2.0 and res.cost == pytest.approx(ref.cost, rel=1e-9)
    assert (
        main(
            [
                "calibrate",
                "puma560",
                str(pu / "calibration.csv"),
                "--method",
                "toy:gain=2",
                "two-step",
                "--no-figures",
                "-q",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    summary = pd.read_csv(tmp_path / "summary.csv", keep_default_na=False)
    assert list(summary["method"]) == ["toy", "two-step"] and list(summary["variant"]) == ["gain=2", ""]


def test_registry_entries_match_their_solve_functions():
    """Every option of an entry is a parameter of its solve function, with the same default."""
    for entry in methods.METHODS.values():
        params = inspect.signature(entry.load()).parameters
        for key, opt in entry.options.items():
            assert key in params, (entry.name, key)
            assert params[key].default == opt.default, (entry.name, key)
            assert opt.doc, (entry.name, key)
        assert entry.summary


def test_register_refuses_bad_names_and_duplicates():
    with pytest.raises(ValueError, match="registered already"):
        methods.register(MethodEntry("two-step", "x:y"))
    for bad in ("all", "a:b", "a,b", ""):
        with pytest.raises(ValueError, match="cannot name a method"):
            methods.register(MethodEntry(bad, "x:y"))
    with pytest.raises(ValueError, match="unknown method 'nosuch'"):
        methods.unregister("nosuch")
    assert methods.method_names() == ("two-step", "standard", "varpro", "ipopt", "scipy-lm")


def test_the_registry_imports_no_numerical_library():
    code = (
        "import sys, casadical.methods as m; m.get('varpro').options['jacobian'].convert('kaufman'); "
        "print(' '.join(k for k in ('numpy', 'casadi', 'pandas', 'scipy') if k in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == ""


def test_old_views_keep_their_shape():
    from casadical import METHODS
    from casadical.solvers.spec import METHOD_NAMES, METHOD_OPTIONS
    from casadical.solvers.standard import LINEAR_SOLVERS, PRECISIONS, SCALINGS

    assert METHODS == ("two-step", "standard", "varpro", "ipopt", "scipy-lm") == tuple(METHOD_NAMES)
    assert list(METHODS) == list(METHOD_OPTIONS) and METHODS[0] == "two-step" and len(METHODS) == 5
    assert METHOD_OPTIONS["varpro"]["jacobian"]("kaufman") == "kaufman"
    assert SCALINGS == ("none", "thesis", "column-norm", "optimal") and LINEAR_SOLVERS == ("qr", "normal")
    assert PRECISIONS == ("float64", "float32")

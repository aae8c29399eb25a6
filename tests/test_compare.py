"""The solver comparison harness (casadical.studies.compare, casadical compare, scripts/compare_solvers.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from casadical.model import load_model
from casadical.problems import problems_dir
from casadical.studies import compare as C

METHODS = ("two-step", "varpro-kaufman", "scipy-lm")


def tiny_design(methods=METHODS, robot="gmf") -> C.Design:
    """1 robot, 2 error levels, 1 condition, 1 replicate."""
    return C.Design(
        "tiny",
        (robot,),
        C._levels("joint", ((1.0, 10.0), (15.0, 100.0))),
        conditions=((0.02, 30),),
        centre=(0.02, 30),
        replicates=1,
        methods=tuple(methods),
        max_iter=100,
    )


@pytest.fixture(scope="module")
def tiny_df() -> pd.DataFrame:
    return C.run_study(tiny_design(), jobs=1, progress=False)


def test_tiny_study_runs_and_writes_documented_columns(tiny_df, tmp_path):
    df = tiny_df
    assert len(df) == 2 * len(METHODS)
    assert list(df.columns) == list(C.COLUMNS + C.TIMING_COLUMNS)
    assert set(df.label) == set(METHODS)
    assert set(df.method) == {"two-step", "varpro", "scipy-lm"}  # calibrate's names
    assert set(df.variant.fillna("")) == {"", "jacobian=kaufman"}  # solvers/spec.py canonical text
    assert set(df.outcome) <= {"global optimum", "other converged point", "not converged", "error"}
    assert (df.minimum[df.reached_global] == 0).all() and (df.minimum[df.outcome == "not converged"] == -1).all()
    assert (df.status != "error").all(), df.error.tolist()
    # at 1°/10 mm every method reaches the optimum of this easy problem
    assert df[df.level == 0].reached_global.all()
    files = C.write_outputs(df, tmp_path, tiny_design())
    names = {f.name for f in files}
    assert {
        "solver_comparison.csv",
        "convergence_basin.png",
        "solver_times.png",
        "solver_comparison.md",
        "solver_comparison_timings.csv",
        "solver_comparison_timings.md",
    } <= names
    back = pd.read_csv(tmp_path / "solver_comparison.csv")
    assert list(back.columns) == list(C.COLUMNS)
    assert "time_ms" not in back.columns  # timings are machine-dependent: a file of their own
    assert "time_ms" in pd.read_csv(tmp_path / "solver_comparison_timings.csv").columns
    for col in ("cost_mm2", "max_rot_err_deg", "max_trans_err_mm", "init_rot_err_deg", "init_trans_err_mm", "noise_mm"):
        assert col in back.columns  # units in the names
    md = (tmp_path / "solver_comparison.md").read_text()
    assert "Reached the global optimum" in md and "Distinct minima" in md and " ms" not in md
    assert "Median solve time" in (tmp_path / "solver_comparison_timings.md").read_text()
    for v in ("two-step", "varpro:jacobian=kaufman", "scipy-lm"):
        assert v in md
    # re-rendering from the files written gives the same report (exact regeneration of the Markdown)
    back_df = C.load_results(tmp_path)
    assert C.summary_markdown(back_df, tiny_design()).rstrip("\n") + "\n" == md
    assert np.isfinite(back_df.time_ms).all()


def test_seeds_reproduce_identical_results(tiny_df):
    again = C.run_study(tiny_design(), jobs=1, progress=False)
    np.testing.assert_array_equal(tiny_df.seed, again.seed)
    np.testing.assert_array_equal(tiny_df.cost_mm2.to_numpy(), again.cost_mm2.to_numpy())
    np.testing.assert_array_equal(tiny_df.iterations.to_numpy(), again.iterations.to_numpy())
    # one start alone (--only-seed) gives the same rows
    seed = int(tiny_df.seed.iloc[-1])
    alone = C.run_study(tiny_design(), jobs=1, progress=False, only_seed=seed)
    ref = tiny_df[tiny_df.seed == seed].reset_index(drop=True)
    assert len(alone) == len(METHODS)
    np.testing.assert_array_equal(alone.cost_mm2.to_numpy(), ref.cost_mm2.to_numpy())
    with pytest.raises(ValueError, match="not a run"):
        C.run_study(tiny_design(), jobs=1, progress=False, only_seed=12345)


def test_seed_depends_on_every_factor():
    base = C.stable_seed("start", "gmf", "joint", 1.0, 10.0, 0.02, 30, 0)
    assert base == C.stable_seed("start", "gmf", "joint", 1.0, 10.0, 0.02, 30, 0)
    others = {
        C.stable_seed("start", "puma", "joint", 1.0, 10.0, 0.02, 30, 0),
        C.stable_seed("start", "gmf", "joint", 5.0, 10.0, 0.02, 30, 0),
        C.stable_seed("start", "gmf", "joint", 1.0, 10.0, 0.2, 30, 0),
        C.stable_seed("start", "gmf", "joint", 1.0, 10.0, 0.02, 100, 0),
        C.stable_seed("start", "gmf", "joint", 1.0, 10.0, 0.02, 30, 1),
    }
    assert base not in others and len(others) == 5


def _task(robot, rot, trans, methods, seeds=(1,), noise=0.02, M=30):
    starts = [(C.Level("joint", i, rot, trans), s) for i, s in enumerate(seeds)]
    return C.DatasetTask(robot, noise, M, 0, C.stable_seed("data", robot, noise, M, 0), starts, tuple(methods))


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_start_from_true_parameters_reaches_global(noise):
    rows = C.run_dataset(_task("puma", 0.0, 0.0, ("standard-none", "two-step", "scipy-lm"), noise=noise))
    assert [r["error"] for r in rows] == ["", "", ""]
    assert all(r["reached_global"] for r in rows), [(r["method"], r["cost_mm2"], r["ref_cost_mm2"]) for r in rows]


def test_terrible_start_for_undamped_standard_is_recorded_not_raised():
    rows = C.run_dataset(_task("puma", 45.0, 1000.0, ("standard-none",), seeds=(11, 12, 13)))
    assert len(rows) == 3
    assert all(r["error"] == "" and r["status"] != "error" for r in rows)
    # the start is hopeless for undamped Gauss–Newton: not every run may claim the optimum
    assert not all(r["success"] and r["reached_global"] for r in rows)
    bad = [r for r in rows if not r["reached_global"]]
    assert bad and all(r["cost_mm2"] > 1e3 * r["ref_cost_mm2"] or not np.isfinite(r["cost_mm2"]) for r in bad)


def test_exception_in_a_run_is_recorded(monkeypatch):
    monkeypatch.setitem(C.METHOD_SPECS, "broken", ("standard", {"scaling": "no-such-scaling"}))
    rows = C.run_dataset(_task("gmf", 1.0, 10.0, ("broken", "two-step")))
    assert rows[0]["status"] == "error" and "no-such-scaling" in rows[0]["error"]
    assert rows[0]["reached_global"] is False and rows[0]["success"] is False
    assert rows[1]["status"] != "error" and rows[1]["reached_global"]


def test_reached_global_rule():
    assert C.reached_global(1.0, 1.0, 30)
    assert C.reached_global(1.0 + 0.9e-6, 1.0, 30)
    assert not C.reached_global(1.0 + 1e-5, 1.0, 30)
    # noise-free data: absolute floor 1e-12·M mm²
    assert C.reached_global(2e-11, 0.0, 30)
    assert not C.reached_global(1e-9, 0.0, 30)
    assert not C.reached_global(float("nan"), 0.0, 30)


def test_start_parameters_have_the_requested_size():
    model = C.true_model("arm7")
    eta = model.eta_nominal
    e0 = C.start_parameters(model, eta, 5.0, 100.0, seed=3)
    np.testing.assert_allclose(np.degrees(np.abs(e0 - eta)[model.rot_index]), 5.0)
    np.testing.assert_allclose(np.abs(e0 - eta)[model.trans_index], 100.0)
    np.testing.assert_array_equal(e0, C.start_parameters(model, eta, 5.0, 100.0, seed=3))
    # the synthetic true robots are fixed perturbations of their nominal models
    nominal = load_model(problems_dir() / "arm7" / "model.txt")
    d = model.eta_nominal - nominal.eta_nominal
    assert 0 < np.degrees(np.abs(d[model.rot_index])).max() < 3
    assert 0 < np.abs(d[model.trans_index]).max() < 10


def test_parallel_matches_sequential():
    design = dataclasses.replace(tiny_design(("two-step",)), conditions=((0.0, 30), (0.02, 30)))
    assert len(C.build_tasks(design)) == 2
    seq = C.run_study(design, jobs=1, progress=False)
    par = C.run_study(design, jobs=2, progress=False)
    assert list(par.label) == list(seq.label) and list(par.noise_mm) == list(seq.noise_mm)
    np.testing.assert_array_equal(par.cost_mm2.to_numpy(), seq.cost_mm2.to_numpy())


def test_cli_compare_only_seed(capsys, tiny_df):
    from casadical.cli import build_parser, main

    args = build_parser().parse_args(["compare", "--quick", "--jobs", "1"])
    assert args.quick and args.jobs == 1 and args.func is not None
    seed = int(C.build_tasks(C.quick_design(("two-step",), ("gmf",)))[0].starts[0][1])
    rc = main(
        [
            "compare",
            "--quick",
            "--jobs",
            "1",
            "--robots",
            "gmf",
            "--methods",
            "two-step",
            "--only-seed",
            str(seed),
            "--no-progress",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "two-step" in out and "gmf" in out


def test_cli_compare_fails_when_runs_raise(monkeypatch, tmp_path, capsys):
    from casadical.cli import main

    def broken(prep, label, opts):
        raise RuntimeError("model file not found")

    monkeypatch.setattr(C, "_solve", broken)
    rc = main(
        [
            "compare",
            "--quick",
            "--jobs",
            "1",
            "--robots",
            "gmf",
            "--methods",
            "two-step",
            "--no-progress",
            "--no-plots",
            "--out",
            str(tmp_path),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "runs raised an exception" in err and "model file not found" in err
    assert (tmp_path / "solver_comparison.csv").is_file()  # the rows are kept for inspection


def test_method_vocabulary_round_trip():
    for label in C.METHOD_SPECS:
        method, variant = C.method_variant(label)
        text = f"{method}:{variant}" if variant else method
        assert C.parse_variant(text)[0] == method
        assert C.label_of(text) == label and C.label_of(label) == label
    assert C.method_variant("standard-none") == ("standard", "scaling=none")
    assert C.parse_variant("standard:scaling=thesis,precision=float32") == (
        "standard",
        {"scaling": "thesis", "precision": "float32"},
    )
    with pytest.raises(ValueError, match="key=value"):
        C.parse_variant("standard:scaling")
    with pytest.raises(ValueError, match="unknown method"):
        C.label_of("standard:scaling=optimal")
    from casadical.cli import build_parser

    args = build_parser().parse_args(["compare", "--quick", "--methods", "standard:scaling=thesis", "two-step"])
    assert args.methods == ["standard-thesis", "two-step"]


def test_checkpoint_gets_every_finished_run(monkeypatch):
    """run_study hands the rows finished so far to its checkpoint, ending with all of them."""
    monkeypatch.setattr(C, "CHECKPOINT_EVERY_S", 0.0)
    design = dataclasses.replace(tiny_design(("two-step",)), conditions=((0.0, 30), (0.02, 30)))
    seen: list[int] = []
    df = C.run_study(design, jobs=1, progress=False, checkpoint=lambda rows: seen.append(len(rows)))
    assert len(seen) == len(C.build_tasks(design)) == 2
    assert seen == sorted(seen) and seen[-1] == len(df)


def test_interrupted_compare_keeps_the_finished_runs(monkeypatch, tmp_path, capsys):
    """Ctrl-C after two data sets: exit 130, the finished runs are in the partial table, no full set."""
    from casadical.cli import main
    from casadical.cli.compare import PARTIAL

    monkeypatch.setattr(C, "CHECKPOINT_EVERY_S", 0.0)
    real, calls = C.run_dataset, []

    def interrupted(task):
        calls.append(task)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(C, "run_dataset", interrupted)
    rc = main(
        [
            "compare",
            "--quick",
            "--jobs",
            "1",
            "--robots",
            "gmf",
            "puma",
            "arm7",
            "--methods",
            "two-step",
            "--no-progress",
            "--no-plots",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 130
    assert not (tmp_path / "solver_comparison.csv").exists()
    kept = pd.read_csv(tmp_path / PARTIAL)
    n_first_two = sum(t.n_runs for t in calls[:2])
    assert len(kept) == n_first_two > 0 and set(C.COLUMNS) <= set(kept.columns)
    assert kept.status.notna().all()
    # a complete rerun writes the full set and removes the partial table
    monkeypatch.setattr(C, "run_dataset", real)
    assert (
        main(
            [
                "compare",
                "--quick",
                "--jobs",
                "1",
                "--robots",
                "gmf",
                "--methods",
                "two-step",
                "--no-progress",
                "--no-plots",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert (tmp_path / "solver_comparison.csv").is_file() and not (tmp_path / PARTIAL).exists()

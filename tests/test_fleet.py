"""``casadical calibrate-many``: manifest checks, one row per robot, resume by hash, local vs Dask."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pandas as pd
import pytest

from casadical import fleet as F
from casadical.cli import main
from casadical.cli.basic import fk_table
from casadical.data import load_measurements
from casadical.model import load_model

BAD = 7  # the robot with a non-numeric cell in its calibration file


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    return F.write_synthetic_fleet(tmp_path_factory.mktemp("fleet"), 20, n_poses=30, bad=(BAD,))


@pytest.fixture(scope="module")
def local(manifest, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    return out, F.run_fleet(manifest, out, jobs=1, progress=False, figures=True)


def _stable(df):
    return df.drop(columns=["time_s", "run"]).reset_index(drop=True)


def test_twenty_robots_nineteen_converge_one_says_why(local):
    out, df = local
    assert list(df.columns) == list(F.SUMMARY_COLUMNS) and len(df) == 20
    assert df.success.sum() == 19 and (df.iterations[df.success] > 0).all()
    assert (df.cal_rms_mm[df.success] < 0.05).all() and (df.val_max_mm[df.success] < 0.2).all()
    bad = df.iloc[BAD]
    assert not bad.success and bad.status == "error"
    assert "robot0007/cal.csv" in bad.message and "not a number" in bad.message
    on_disk = pd.read_csv(out / "fleet_summary.csv", keep_default_na=False, na_values=[""])
    assert list(on_disk.robot_id) == list(df.robot_id) and on_disk.success.sum() == 19


def test_robot_folders_are_laid_out_like_calibrate(local, manifest):
    out, df = local
    good = out / "robot0000"
    for name in ("parameters.csv", "residuals.csv", "summary.csv", "correlations.csv", "model.txt", "fleet.json"):
        assert (good / name).is_file(), name
    calibrated = load_model(good / "model.txt")  # the calibrated robot: its fk gives the reported rms
    e = fk_table(calibrated, load_measurements(manifest.parent / "robot0000" / "cal.csv", calibrated))
    assert np.sqrt(np.mean(e.error_mm**2)) == pytest.approx(df.cal_rms_mm[0], rel=1e-6)
    rec = json.loads((good / "fleet.json").read_text())
    assert len(rec["hash"]) == 64 and rec["row"]["success"] is True
    # report.md and its figures, as calibrate writes them for the same robot (the README says they match)
    one = out.parent / "calibrate_robot0000"
    assert (
        main(
            [
                "calibrate",
                str(manifest.parent / "nominal.txt"),
                str(manifest.parent / "robot0000" / "cal.csv"),
                "--validate",
                str(manifest.parent / "robot0000" / "val.csv"),
                "--out",
                str(one),
                "-q",
            ]
        )
        == 0
    )
    figs = sorted(p.name for p in (good / "figures").iterdir())
    assert figs == sorted(p.name for p in (one / "figures").iterdir()) and len(figs) >= 4
    assert all((good / "figures" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in figs)
    md = (good / "report.md").read_text()
    assert md.startswith("# casadical calibration report: robot0000")
    assert all(f"(figures/{f})" in md for f in figs) and "## Fit reports" in md
    assert {"report.md", *(f"figures/{f}" for f in figs)} <= set(rec["files"])
    assert sorted(p.name for p in (out / f"robot{BAD:04d}").iterdir() if not p.name.startswith(".")) == ["fleet.json"]


def test_resume_skips_up_to_date_robots_and_redoes_changed_ones(local, manifest, tmp_path):
    out, df = local
    again = F.run_fleet(manifest, out, jobs=1, progress=False, figures=True)
    assert (again.run == "resumed").all()
    pd.testing.assert_frame_equal(_stable(again), _stable(df), check_dtype=False)
    cal = manifest.parent / "robot0003" / "cal.csv"
    keep = cal.read_text()
    try:
        cal.write_text(keep + "\n")  # same data, other bytes: the hash changes
        third = F.run_fleet(manifest, out, jobs=1, progress=False, figures=True)
        assert list(third.robot_id[third.run == "new"]) == ["robot0003"]
    finally:
        cal.write_text(keep)
    forced = F.run_fleet(manifest, out, jobs=1, progress=False, force=True, figures=True)
    assert (forced.run == "new").all()


def test_figures_switch_is_part_of_the_hash(manifest, tmp_path):
    """A fleet done without figures is redone (not resumed) when the figures are asked for, and back."""
    sub = manifest.parent / "two.csv"
    sub.write_text("\n".join(manifest.read_text().splitlines()[:3]) + "\n")
    plain = F.run_fleet(sub, tmp_path / "o", jobs=1, progress=False)  # the fleet default: no figures
    assert (plain.run == "new").all() and not (tmp_path / "o" / "robot0000" / "report.md").exists()
    assert (F.run_fleet(sub, tmp_path / "o", jobs=1, progress=False).run == "resumed").all()
    drawn = F.run_fleet(sub, tmp_path / "o", jobs=1, progress=False, figures=True)
    assert (drawn.run == "new").all() and (tmp_path / "o" / "robot0000" / "report.md").is_file()
    assert (F.run_fleet(sub, tmp_path / "o", jobs=1, progress=False).run == "new").all()


@pytest.mark.parametrize("flag", [[], ["--no-figures"]])
def test_cli_exit_code_zero_with_a_failed_robot(manifest, tmp_path, capsys, flag):
    assert (
        main(["calibrate-many", str(manifest), "--out", str(tmp_path / "o"), "--jobs", "2", "--no-progress", *flag])
        == 0
    )
    cap = capsys.readouterr()
    assert "19 calibrated, 1 failed" in cap.out and "robot0007" in cap.err
    # --no-figures (calibrate-many's default): the tables only
    assert (tmp_path / "o" / "robot0000" / "summary.csv").is_file()
    assert not (tmp_path / "o" / "robot0000" / "report.md").exists()
    assert not (tmp_path / "o" / "robot0000" / "figures").exists()


def test_underdetermined_robot_row_has_empty_errors(manifest, tmp_path):
    few = tmp_path / "few.csv"  # 6 poses, 18 position equations for 27 parameters
    few.write_text("\n".join((manifest.parent / "robot0001" / "cal.csv").read_text().splitlines()[:7]) + "\n")
    m = tmp_path / "m.csv"
    m.write_text(
        f"robot_id,model,calibration,validation\nshort,{manifest.parent / 'nominal.txt'},{few},"
        f"{manifest.parent / 'robot0001' / 'val.csv'}\n"
    )
    df = F.run_fleet(m, tmp_path / "o", jobs=1, progress=False)
    assert not df.success[0] and df.status[0].startswith("underdetermined")
    assert df[["cal_rms_mm", "val_mean_mm", "val_max_mm"]].isna().all(axis=None)
    line = (tmp_path / "o" / "fleet_summary.csv").read_text().splitlines()[1].split(",")
    cols = list(F.SUMMARY_COLUMNS)
    assert [line[cols.index(c)] for c in ("cal_rms_mm", "val_mean_mm", "val_max_mm")] == ["", "", ""]


def test_same_table_on_a_dask_cluster(local, manifest, tmp_path, dask_cluster):
    _, df = local
    dist = F.run_fleet(manifest, tmp_path / "dist", scheduler=dask_cluster.scheduler_address, progress=False)
    pd.testing.assert_frame_equal(_stable(dist), _stable(df))


def test_manifest_options_and_method_per_row(manifest, tmp_path):
    text = manifest.read_text().splitlines()
    rows = [
        text[0] + ",method,options",
        text[1] + ",varpro,jacobian=kaufman;max-iter=50",
        text[2] + ",,max_iter=1",
        text[3] + ",standard,scaling=thesis;loss=huber;f-scale=0.1",
    ]
    m = manifest.parent / "options.csv"
    m.write_text("\n".join(rows) + "\n")
    df = F.run_fleet(m, tmp_path / "o", jobs=1, progress=False)
    assert list(df.method) == ["varpro", "two-step", "standard"]
    assert df.success[0] and not df.success[1] and df.iterations[1] <= 1 and df.message[1]
    assert df.success[2], df.message[2]


@pytest.mark.parametrize(
    "body, match",
    [
        ("robot_id,model,calibration\n../x,m.txt,c.csv\n", r"line 2, column robot_id: '\.\./x' is not a safe"),
        ("robot_id,model,calibration\na/b,m.txt,c.csv\n", r"line 2, column robot_id"),
        ("robot_id,model,calibration\nr1,m.txt,c.csv\nr1,m.txt,c.csv\n", r"line 3.*'r1' repeats line 2"),
        ("robot_id,model\nr1,m.txt\n", r"missing column\(s\) calibration"),
        ("robot_id,model,calibration,method\nr1,m.txt,c.csv,newton\n", r"line 2, column method: unknown method"),
        ("robot_id,model,calibration,options\nr1,m.txt,c.csv,max_iter\n", r"column options: 'max_iter' is not key"),
        ("robot_id,model,calibration,options\nr1,m.txt,c.csv,tolerance=3\n", r"'tolerance' is not an option"),
        ("robot_id,model,calibration,colour\nr1,m.txt,c.csv,red\n", r"unknown column\(s\) colour"),
        ("robot_id,model,calibration\nr1,,c.csv\n", r"line 2, column model: empty"),
    ],
)
def test_bad_manifest_is_refused_with_line_and_column(tmp_path, body, match, capsys):
    m = tmp_path / "manifest.csv"
    m.write_text(body)
    with pytest.raises(F.FleetError, match=match):
        F.read_manifest(m)
    assert main(["calibrate-many", str(m), "--out", str(tmp_path / "o")]) == 1
    assert "manifest.csv" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_manifest_model_may_be_a_builtin_name(manifest, tmp_path):
    from casadical.problems import builtin_problems

    e = F.read_manifest(manifest)[0]
    m = tmp_path / "named.csv"
    m.write_text(f"robot_id,model,calibration\nr1,puma560,{e.calibration}\nr2,nothere.txt,{e.calibration}\n")
    a, b = F.read_manifest(m)
    assert a.model == builtin_problems()["puma560"] and b.model == tmp_path / "nothere.txt"


def test_relative_and_absolute_paths(manifest, tmp_path):
    entries = F.read_manifest(manifest)
    assert entries[0].model == manifest.parent / "nominal.txt" and entries[0].validation.name == "val.csv"
    m = tmp_path / "abs.csv"
    m.write_text(f"robot_id,model,calibration,validation\nr1,{entries[0].model},{entries[0].calibration},\n")
    (e,) = F.read_manifest(m)
    assert e.model == entries[0].model and e.validation is None


def test_one_output_set_for_the_fleet(local, manifest, tmp_path):
    """The fleet's files are one set: OUT's manifest lists every robot's files, no robot folder has its own;
    a rerun of part of the fleet leaves the other robots' files alone, and a robot that now fails loses
    its older tables."""
    import shutil

    out, _ = local
    files = json.loads((out / ".casadical-outputs").read_text())["files"]
    assert "fleet_summary.csv" in files and "robot0000/parameters.csv" in files and "robot0000/fleet.json" in files
    assert not (out / "robot0000" / ".casadical-outputs").exists()
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    sub = manifest.parent / "first_two.csv"
    lines = manifest.read_text().splitlines()
    sub.write_text("\n".join(lines[:3]) + "\n")
    F.run_fleet(sub, copy, jobs=1, progress=False, force=True)  # without figures: robot0000's figures go
    assert (copy / "robot0005" / "figures").is_dir() and (copy / "robot0005" / "parameters.csv").is_file()
    assert not list((copy / "robot0000").glob("figures/*.png")) and (copy / "robot0000" / "parameters.csv").is_file()
    bad = manifest.parent / "bad_first.csv"
    bad.write_text(f"{lines[0]}\nrobot0001,nominal.txt,robot{BAD:04d}/cal.csv,robot0001/val.csv\n")
    df = F.run_fleet(bad, copy, jobs=1, progress=False)
    assert not df.success[0] and not (copy / "robot0001" / "parameters.csv").exists()
    assert (copy / "robot0002" / "parameters.csv").is_file()


def test_older_layout_with_a_manifest_per_robot_is_adopted(manifest, tmp_path):
    """A fleet folder of an older casadical (one set per robot, each with its own manifest) is rerun in
    place: the robot's files are casadical's, replaced and, when stale, removed."""
    sub = manifest.parent / "one.csv"
    sub.write_text("\n".join(manifest.read_text().splitlines()[:2]) + "\n")
    out = tmp_path / "o"
    F.run_fleet(sub, out, jobs=1, progress=False)
    robot = out / "robot0000"
    names = sorted(p.name for p in robot.iterdir())
    (robot / ".casadical-outputs").write_text(
        json.dumps({"format": "casadical-outputs 1", "files": {n: "calibrate" for n in names + ["old.csv"]}})
    )
    (robot / "old.csv").write_text("a table an older casadical wrote\n")
    man = json.loads((out / ".casadical-outputs").read_text())
    man["files"] = {k: v for k, v in man["files"].items() if "/" not in k}
    (out / ".casadical-outputs").write_text(json.dumps(man))
    df = F.run_fleet(sub, out, jobs=1, progress=False, force=True)
    assert df.success.all() and (robot / "parameters.csv").is_file() and not (robot / "old.csv").exists()


def test_batches_share_the_model_and_render_the_files(manifest):
    entries = F.read_manifest(manifest)[:3]
    models: dict = {}
    todo = [(e, "", F._load(e, False, models)) for e in entries]
    assert len(models) == 1 and todo[0][2].model is todo[2][2].model  # nominal.txt parsed once
    batches, shared = F._batches(todo, jobs=2, scheduler="tcp://x")
    assert [len(b) for b in batches] == [1, 1, 1] and list(shared) == ["m0"]
    assert all(t.model is None and t.model_key == "m0" for b in batches for t in b)
    (outcome,) = F.calibrate_batch(batches[0], shared)
    assert outcome.tables is None and outcome.row["success"]
    assert sorted(outcome.files) == ["correlations.csv", "model.txt", "parameters.csv", "residuals.csv", "summary.csv"]
    direct = F.calibrate_robot(todo[0][2])
    for name in ("parameters", "residuals", "summary", "correlations"):  # tabular.frame_csv: pandas' bytes
        ref = direct.tables[name].to_csv(index=False, float_format="%.10g").encode()
        if name == "summary":  # its time_s and compile_s are of another run
            ref, got = (
                pd.read_csv(io.BytesIO(b)).drop(columns=["time_s"]) for b in (ref, outcome.files["summary.csv"])
            )
            pd.testing.assert_frame_equal(got, ref)
        else:
            assert outcome.files[f"{name}.csv"] == ref, name
    # the start model's residuals are drawn only: a robot without figures does not compute them
    assert direct.tables["_start"].empty and not direct.tables["residuals"].empty
    drawn = F.calibrate_robot(dataclasses.replace(todo[0][2], figures=True))
    assert set(drawn.tables["_start"]["method"]) == {"start"}


def test_frame_csv_writes_the_bytes_of_to_csv():
    from casadical.tabular import frame_csv

    df = pd.DataFrame(
        {
            "a": [1.5, np.nan, -0.0, np.inf, 1e-300, 123456789012.0],
            "b": ["x", "y,z", 'q"t', "", None, "l\nm"],
            "c": pd.Categorical(["u", "v", None, "u", "v", "u"]),
            "d": np.arange(6),
            "e": [True, False] * 3,
            "f": np.arange(6, dtype=np.int32),
            "g": [" s", "s ", "a;b", "é", "x\ry", "—"],
            "h": pd.Series([None, "a", np.nan, "b", "c", "d"], dtype=object),
        }
    )
    frames = [
        df,
        df.iloc[:0],
        pd.DataFrame(columns=["a", "b"]),
        pd.DataFrame({"a": [1, 2], "b": [object(), 2]}),  # a mixed object column: pandas writes it
        pd.DataFrame({"x": [1.0]}),
        pd.DataFrame({"a": [1.0], "b": pd.array([1, None], "Int64")[:1]}),
        pd.DataFrame({"a": [1.0], "b": pd.Categorical([1.5])}),
    ]
    for f in frames:
        for fmt in ("%.10g", "%.6g"):
            assert frame_csv(f, fmt) == f.to_csv(index=False, float_format=fmt)

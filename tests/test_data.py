"""Measurement CSVs: the thesis data (appendix C), good and malformed files."""

from __future__ import annotations

import importlib.util
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from casadical.data import ORTHO_REJECT, ORTHO_WARN, DataError, Measurements, load_measurements, write_measurements
from casadical.kinematics import Kinematics
from casadical.model import load_model, parse_model

ROOT = Path(__file__).resolve().parents[1]
PUMA = ROOT / "problems" / "puma560"
ROT_COLS = [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]


def _extract_script():
    """``scripts/extract_thesis_data.py`` as a module."""
    spec = importlib.util.spec_from_file_location(
        "_casadical_extract_thesis_data", ROOT / "scripts" / "extract_thesis_data.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _thesis_tables() -> dict:
    """Appendix C parsed from the thesis text, or skip if the text is absent."""
    mod = _extract_script()
    path = Path(mod.DEFAULT_THESIS)
    if not path.exists():
        pytest.skip(f"thesis text not available at {path}")
    return mod.parse_appendix_c(path.read_text())


def _load_quiet(path, model=None, **kw) -> Measurements:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return load_measurements(path, model, **kw)


def _write(tmp_path: Path, text: str, name: str = "data.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _nominal_errors(model, q_deg: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distances (mm) between the nominal model's tool positions and ``p``."""
    kin = Kinematics(model)
    P = kin.positions(model.eta_nominal, model.joints_to_internal(q_deg))
    return np.linalg.norm(P - p, axis=1)


# ---------------------------------------------------------------------------
# 9. the thesis CSVs


@pytest.mark.parametrize("name,M", [("calibration", 24), ("validation", 23)])
def test_thesis_csvs_load_with_warning(puma_model, name, M):
    path = PUMA / f"{name}.csv"
    with pytest.warns(
        UserWarning, match=re.escape(str(path)) + r": \d+ measured rotation\(s\) slightly non-orthonormal"
    ):
        load_measurements(path)  # without a model the rotations are checked
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the PUMA model does not use orientation data (n,n,n): no warning
        meas = load_measurements(path, puma_model)
    assert meas.M == M and meas.n_joints == 6
    assert meas.p.shape == (M, 3) and meas.R.shape == (M, 3, 3) and meas.has_orientation
    assert meas.pose.tolist() == list(range(1, M + 1))
    assert meas.source == str(path)
    dev = np.abs(np.einsum("mji,mjk->mik", meas.R, meas.R) - np.eye(3)).max(axis=(1, 2))
    assert ORTHO_WARN < dev.max() < 0.005
    T = meas.T
    assert T.shape == (M, 4, 4)
    np.testing.assert_array_equal(T[:, :3, 3], meas.p)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (M, 1)))


def test_first_calibration_pose_values(puma_model):
    meas = _load_quiet(PUMA / "calibration.csv", puma_model)
    np.testing.assert_allclose(meas.q[0], [-107.287, -156.176, 62.221, -77.624, 18.737, 52.420])
    np.testing.assert_allclose(meas.p[0], [-21.382482, 483.236524, 39.633195])
    np.testing.assert_allclose(meas.R[0, 0], [-0.820850, -0.568000, -0.036220])
    np.testing.assert_allclose(meas.p[1], [-28.131008, 61.052227, 59.185454])  # right half of block 1
    np.testing.assert_allclose(meas.p[2], [-44.056300, 51.367258, 379.161040])  # left half of block 2
    np.testing.assert_allclose(meas.q_internal(puma_model)[0], np.radians(meas.q[0]))


@pytest.mark.parametrize("name", ["calibration", "validation"])
def test_csvs_match_thesis_text(puma_model, name):
    """The CSVs are what scripts/extract_thesis_data.py makes from appendix C."""
    df = _thesis_tables()[name]
    meas = _load_quiet(PUMA / f"{name}.csv", puma_model)
    np.testing.assert_allclose(meas.q, df[[f"q{j}" for j in range(1, 7)]].to_numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(meas.p, df[["x", "y", "z"]].to_numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(meas.R.reshape(-1, 9), df[ROT_COLS].to_numpy(), rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------
# 10. appendix C ordering: the nominal PUMA misses by 10–40 mm, other orderings by hundreds


@pytest.mark.parametrize("name", ["calibration", "validation"])
def test_nominal_puma_errors_between_10_and_40_mm(puma_model, name):
    meas = _load_quiet(PUMA / f"{name}.csv", puma_model)
    e = _nominal_errors(puma_model, meas.q, meas.p)
    assert e.size == meas.M
    assert 10.0 < e.min() and e.max() < 40.0, (e.min(), e.max())


def test_other_pairings_of_appendix_c_miss_by_hundreds_of_mm(puma_model):
    df = _thesis_tables()["calibration"]
    q = df[[f"q{j}" for j in range(1, 7)]].to_numpy()
    X = df[["x", "y", "z"]].to_numpy()
    e = _nominal_errors(puma_model, q, X)
    assert 10.0 < e.min() and e.max() < 40.0
    # right pose of each block paired with the left joint row and vice versa
    swapped = X.copy()
    swapped[0::2], swapped[1::2] = X[1::2], X[0::2]
    assert _nominal_errors(puma_model, q, swapped).min() > 300.0
    # all left poses first, then all right poses
    left_then_right = X[np.r_[0:24:2, 1:24:2]]
    assert np.median(_nominal_errors(puma_model, q, left_then_right)) > 200.0


# ---------------------------------------------------------------------------
# 9. good files

GOOD = "pose,q1,q2,comment,x,y,z\n7,10,-20,first,1,2,3\n8, 30 ,40.5,,4e2,-5,6\n"


def test_good_file_without_rotations_extra_columns_ignored(tmp_path):
    path = _write(tmp_path, GOOD)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        meas = load_measurements(path)
    np.testing.assert_array_equal(meas.q, [[10, -20], [30, 40.5]])
    np.testing.assert_array_equal(meas.p, [[1, 2, 3], [400, -5, 6]])
    assert meas.R is None and not meas.has_orientation
    assert meas.pose.tolist() == [7, 8]
    np.testing.assert_array_equal(meas.T[:, :3, :3], np.tile(np.eye(3), (2, 1, 1)))


def test_good_file_header_case_order_blank_lines_bom(tmp_path):
    path = tmp_path / "data.csv"
    path.write_bytes(b"\xef\xbb\xbf X , Z,Q1,y\n\n1,3,0.5,2\n \n")
    meas = load_measurements(path)
    np.testing.assert_array_equal(meas.q, [[0.5]])
    np.testing.assert_array_equal(meas.p, [[1, 2, 3]])  # x=1, z=3, y=2
    assert meas.pose.tolist() == [1]


def test_orthonormal_rotations_load_without_warning(tmp_path):
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    text = "q1,x,y,z," + ",".join(ROT_COLS) + "\n" + "1,2,3,4," + _rot_row(R) + "\n"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        meas = load_measurements(_write(tmp_path, text))
    np.testing.assert_allclose(meas.R[0], R, rtol=0, atol=1e-15)
    np.testing.assert_allclose(meas.T[0, :3, :3], R, rtol=0, atol=1e-15)


def test_slightly_non_orthonormal_rotation_warns_with_row(tmp_path):
    R = np.eye(3)
    R[0, 0] = 1.002
    rows = ["q1,x,y,z," + ",".join(ROT_COLS)]
    rows.append("1,2,3,4," + _rot_row(np.eye(3)))
    rows.append("1,2,3,4," + _rot_row(R))
    path = _write(tmp_path, "\n".join(rows) + "\n")
    with pytest.warns(UserWarning, match=re.escape(str(path)) + r": 1 measured rotation\(s\).*worst row 3"):
        meas = load_measurements(path)
    assert meas.R[1, 0, 0] == 1.002  # loaded as given


def test_candidate_set_without_positions(tmp_path):
    path = _write(tmp_path, "q1,q2\n1,2\n3,4\n")
    meas = load_measurements(path, require_positions=False)
    assert meas.p is None and meas.M == 2
    with pytest.raises(DataError, match=re.escape(str(path)) + r": row 1: missing column\(s\) \['x', 'y', 'z'\]"):
        load_measurements(path)


def test_joint_count_checked_against_model(tmp_path, puma_model):
    meas = load_measurements(_write(tmp_path, GOOD))
    with pytest.raises(DataError, match=r"2 joint columns .* has 6 joints"):
        meas.q_internal(puma_model)


def test_write_then_load_round_trip(tmp_path, puma_model):
    meas = _load_quiet(PUMA / "calibration.csv", puma_model)
    out = tmp_path / "copy.csv"
    write_measurements(meas.subset([0, 3, 5]), out)
    back = _load_quiet(out, puma_model)
    assert back.pose.tolist() == [1, 4, 6]
    np.testing.assert_allclose(back.q, meas.q[[0, 3, 5]], rtol=1e-10)
    np.testing.assert_allclose(back.p, meas.p[[0, 3, 5]], rtol=1e-10)
    np.testing.assert_allclose(back.R, meas.R[[0, 3, 5]], rtol=1e-10)


# ---------------------------------------------------------------------------
# 9. malformed files: the message names file, row and column


def _rot_row(R) -> str:
    return ",".join(repr(float(v)) for v in np.ravel(R))


_BAD_ROTATION = np.diag([1.0, 1.2, 1.0])
BAD_CSVS = [
    # (id, text, use the PUMA model?, message regex after the file name)
    ("missing z", "q1,x,y\n1,2,3\n", False, r": row 1: missing column\(s\) \['z'\]"),
    ("missing joints", "pose,x,y,z\n1,2,3,4\n", False, r": row 1: missing joint columns q1\.\.qn"),
    (
        "joint gap",
        "q1,q3,x,y,z\n1,2,3,4,5\n",
        False,
        r": row 1: joint columns must be q1\.\.qn without gaps; found \['q3'\]",
    ),
    (
        "joint count vs model",
        "q1,q2,q3,q4,q5,x,y,z\n1,2,3,4,5,6,7,8\n",
        True,
        r": row 1: the file has 5 joint columns \(q1\.\.q5\) but the model .*model\.txt has 6 joints",
    ),
    (
        "too many joints vs model",
        ",".join(f"q{k}" for k in range(1, 8)) + ",x,y,z\n" + ",".join(["0"] * 10) + "\n",
        True,
        r": row 1: the file has 7 joint columns",
    ),
    ("non-numeric", "q1,x,y,z\n1,2,3,4\n1,2,abc,4\n", False, r": row 3, column 'y': 'abc' is not a number"),
    ("empty cell", "q1,x,y,z\n1,2,3,4\n1,,3,4\n", False, r": row 3, column 'x': '' is not a number"),
    ("nan", "q1,x,y,z\nnan,2,3,4\n", False, r": row 2, column 'q1': 'nan' is not finite \(NaN/inf\)"),
    ("NaN", "q1,x,y,z\n1,2,3,NaN\n", False, r": row 2, column 'z': 'NaN' is not finite"),
    ("inf", "q1,x,y,z\n1,2,3,4\n1,inf,3,4\n", False, r": row 3, column 'x': 'inf' is not finite"),
    ("-inf", "q1,x,y,z\n1,2,-inf,4\n", False, r": row 2, column 'y': '-inf' is not finite"),
    ("duplicate header", "q1,x,y,z,x\n1,2,3,4,5\n", False, r": row 1: duplicate column header 'x' \(columns 2 and 5\)"),
    (
        "duplicate header case",
        "Q1,q1,x,y,z\n1,2,3,4,5\n",
        False,
        r": row 1: duplicate column header 'q1' \(columns 1 and 2\)",
    ),
    ("empty file", "", False, r": the file is empty"),
    ("blank lines only", "\n  \n,,\n", False, r": the file is empty"),
    ("header only", "q1,x,y,z\n", False, r": the file has a header but no data rows"),
    ("short row", "q1,x,y,z\n1,2,3\n", False, r": row 2: has 3 cells, the header has 4"),
    (
        "rotation incomplete",
        "q1,x,y,z,r11,r12\n1,2,3,4,1,0\n",
        False,
        r": row 1: rotation columns incomplete: missing \['r13'",
    ),
    (
        "rotation far from orthonormal",
        "q1,x,y,z,"
        + ",".join(ROT_COLS)
        + "\n1,2,3,4,"
        + _rot_row(np.eye(3))
        + "\n1,2,3,4,"
        + _rot_row(_BAD_ROTATION)
        + "\n",
        False,
        r": row 3 \(pose 2\), columns r11\.\.r33: the rotation is far from orthonormal \(max \|RᵀR − I\| = 0\.44",
    ),
    (
        "rotation transposed rows",
        "q1,x,y,z," + ",".join(ROT_COLS) + "\n1,2,3,4," + _rot_row([[0, 1, 0], [0, 1, 0], [0, 0, 1]]) + "\n",
        False,
        r": row 2 \(pose 1\), columns r11\.\.r33: the rotation is far from orthonormal",
    ),
    # rows are counted in the file, blank lines included
    ("row after blank line", "q1,x,y,z\n1,2,3,4\n\n1,2,abc,4\n", False, r": row 4, column 'y': 'abc' is not a number"),
    ("header after blank line", "\nq1,x,y\n1,2,3\n", False, r": row 2: missing column\(s\) \['z'\]"),
]


@pytest.mark.parametrize("text,use_model,pattern", [b[1:] for b in BAD_CSVS], ids=[b[0] for b in BAD_CSVS])
def test_bad_csv(tmp_path, puma_model, text, use_model, pattern):
    path = _write(tmp_path, text, "bad.csv")
    with pytest.raises(DataError, match="^" + re.escape(str(path)) + pattern):
        load_measurements(path, puma_model if use_model else None)


def test_missing_csv(tmp_path):
    path = tmp_path / "none.csv"
    with pytest.raises(DataError, match=re.escape(str(path)) + ": measurement file not found"):
        load_measurements(path)


def test_reject_threshold_is_between_thesis_data_and_garbage():
    assert 0.005 < ORTHO_REJECT < 0.44
    assert ORTHO_WARN < 0.005


def test_data_error_is_value_error():
    assert issubclass(DataError, ValueError)


def test_measurements_subset_and_prismatic_units():
    m = parse_model("n,n,n,a,a,a\nr,a,k,z\n0\nt,a,k,x\n0\nt,c,i,x\n1\n")
    meas = Measurements(np.array([[90.0, 100.0], [180.0, 5.0]]), np.zeros((2, 3)))
    np.testing.assert_allclose(meas.q_internal(m), [[np.pi / 2, 100.0], [np.pi, 5.0]])
    sub = meas.subset([1])
    assert sub.M == 1 and sub.pose.tolist() == [2]


# ---------------------------------------------------------------------------
# 10. joint columns named by the model's joints (the URDF names import-urdf records)

NAMED = Path(__file__).parent / "bad_inputs" / "files" / "model_named_joints.txt"


def _named_csv(path, meas, names, upper=False):
    import pandas as pd

    write_measurements(meas, path)
    df = pd.read_csv(path)
    df = df.rename(columns={f"q{k + 1}": n.upper() if upper else n for k, n in enumerate(names)})
    df.to_csv(path, index=False)


def test_joint_names_come_from_the_import_urdf_comments():
    from casadical.data import joint_names

    m = load_model(NAMED)
    assert joint_names(m) == ["shoulder", "elbow"]


def test_model_without_joint_names_has_none(puma_model, tmp_path):
    from casadical.data import joint_names

    assert joint_names(puma_model) is None
    # a joint named like a data column, or two joints with one name, names nothing
    for a, b in (
        ("x", "elbow"),
        ("elbow", "Elbow"),
        ("joint 1", "elbow"),
    ):  # "joint 1 (revolute)", import-dh's note, names none
        f = tmp_path / f"m_{a}_{b}.txt"
        f.write_text(NAMED.read_text().replace("q1: shoulder", f"q1: {a}").replace("q2: elbow", f"q2: {b}"))
        assert joint_names(load_model(f)) is None, (a, b)


@pytest.mark.parametrize("reader", ["careful", "pyarrow", "parquet"])
def test_joint_name_columns_load_like_q_columns(tmp_path, monkeypatch, reader):
    from casadical.synthetic import simulate_measurements

    m = load_model(NAMED)
    meas = simulate_measurements(m, 30, seed=2, noise_mm=0.01)
    path = tmp_path / "named.csv"
    _named_csv(path, meas, ["shoulder", "elbow"], upper=True)  # header case is free, as for q1..qn
    if reader != "careful":
        pytest.importorskip("pyarrow")
        import casadical.tabular as tab

        monkeypatch.setattr(tab, "FAST_MIN_BYTES", 0)
    if reader == "parquet":
        import pandas as pd

        pd.read_csv(path).to_parquet(tmp_path / "named.parquet")
        path = tmp_path / "named.parquet"
    back = load_measurements(path, m)
    np.testing.assert_allclose(back.q, meas.q, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(back.p, meas.p, rtol=1e-9)


def test_missing_joint_columns_name_both_forms(tmp_path, puma_model):
    m = load_model(NAMED)
    f = tmp_path / "half.csv"
    f.write_text("pose,shoulder,x,y,z\n1,0,500,0,0\n")
    with pytest.raises(
        DataError,
        match=r"row 1: missing joint columns: name them q1\.\.q2 or by the model's "
        r"joint names \(shoulder, elbow\); missing elbow",
    ):
        load_measurements(f, m)
    g = tmp_path / "named_for_puma.csv"
    g.write_text("pose,shoulder,elbow,x,y,z\n1,0,0,500,0,0\n")
    with pytest.raises(
        DataError,
        match=r"missing joint columns q1\.\.q6 \(a model that names its joints, "
        r"'r,a,k,z ! q1: NAME'",
    ):
        load_measurements(g, puma_model)

"""Large-data paths: pyarrow/Parquet loading, Gram-based uncertainty and conditioning,
chunked positions, and calibrate's --residuals/--format options."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import casadical as cc
import casadical.tabular as tab
from casadical.cli import main
from casadical.data import DataError, load_measurements, write_measurements
from casadical.solvers import Options, common, prepare, solve_prepared
from casadical.solvers.streaming import gram_at, gram_conditioning
from casadical.uncertainty import parameter_uncertainty, uncertainty_from_gram

PUMA = cc.problems.problems_dir() / "puma560"


@pytest.fixture(scope="module")
def synth():
    m = cc.puma560().model
    rng = np.random.default_rng(3)
    eta = m.eta_nominal + rng.normal(0, 1, m.n_params) * np.where(
        np.isin(np.arange(m.n_params), m.rot_index), 0.005, 1.0
    )
    data = cc.simulate_measurements(
        m.with_parameters(eta), 2500, seed=3, noise_mm=0.05, noise="gaussian", joint_range_deg=(-150, 150)
    )
    prep = prepare(m, data, Options())
    res = solve_prepared(prep, "two-step")
    assert res.success
    return m, data, prep, res


def test_gram_uncertainty_equals_svd(synth):
    _, _, prep, res = synth
    ef = res.eta[prep.free]
    e, J = prep.jacobian(ef)
    u1 = parameter_uncertainty(J, e, prep.free_model.names)
    g = gram_at(prep, ef, workers=1)
    np.testing.assert_allclose(g["G"], J.T @ J, rtol=1e-9, atol=1e-6)
    assert abs(g["sse"] / float(e @ e) - 1) < 1e-10
    u2 = uncertainty_from_gram(g["G"], g["sse"], e.size, prep.free_model.names)
    np.testing.assert_allclose(u2.std_error, u1.std_error, rtol=1e-8)
    np.testing.assert_allclose(u2.correlation, u1.correlation, atol=1e-8)
    assert u2.rank == u1.rank == len(ef)


def test_gram_uncertainty_rank_deficient():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(300, 4))
    J[:, 3] = J[:, 0] - 2 * J[:, 1]  # a null direction through parameters 0, 1, 3
    e = rng.normal(size=300)
    u = uncertainty_from_gram(J.T @ J, float(e @ e), 300, list("abcd"))
    assert u.rank == 3 and u.warnings
    assert np.isinf(u.std_error[[0, 1, 3]]).all() and np.isfinite(u.std_error[2])


def test_gram_conditioning_equals_dense(synth):
    _, _, prep, res = synth
    ef = res.eta[prep.free]
    dense = common.conditioning_at(prep, ef)
    gram = gram_conditioning(prep, ef)
    assert set(dense) == set(gram)
    for k in dense:
        assert abs(gram[k] / dense[k] - 1) < 1e-6, k


def test_chunked_positions_equal_map(synth):
    m, data, prep, _ = synth
    Q = data.q_internal(m)
    kin = cc.Kinematics(m)
    ref = kin.mapped("position", len(Q))(Q.T, m.eta_nominal).full().T
    np.testing.assert_allclose(kin.positions(m.eta_nominal, Q), ref, rtol=1e-13, atol=1e-9)


def test_fast_reader_equals_careful_reader(synth, tmp_path, monkeypatch):
    m, data, _, _ = synth
    path = tmp_path / "big.csv"
    write_measurements(data, path)
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 0)
    fast = tab.read_fast(path, m)
    assert fast is not None
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 1 << 40)
    slow = load_measurements(path, m)
    np.testing.assert_array_equal(fast.q, slow.q)
    np.testing.assert_array_equal(fast.p, slow.p)
    np.testing.assert_array_equal(fast.pose, slow.pose)
    # a bad cell: the fast path steps aside and the careful reader names row and column
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 0)
    lines = path.read_text().splitlines()
    cells = lines[7].split(",")
    cells[3] = "abc"
    lines[7] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    assert tab.read_fast(path, m) is None
    with pytest.raises(DataError, match=r"row 8, column 'q3'"):
        load_measurements(path, m)


def test_parquet_input(synth, tmp_path):
    m, data, _, _ = synth
    df = pd.DataFrame(
        {
            "pose": data.pose,
            **{f"q{j + 1}": data.q[:, j] for j in range(6)},
            "x": data.p[:, 0],
            "y": data.p[:, 1],
            "z": data.p[:, 2],
        }
    )
    df.to_parquet(tmp_path / "d.parquet")
    got = load_measurements(tmp_path / "d.parquet", m)
    np.testing.assert_array_equal(got.q, data.q)
    np.testing.assert_array_equal(got.p, data.p)
    df.loc[5, "y"] = np.nan
    df.to_parquet(tmp_path / "bad.parquet")
    with pytest.raises(DataError, match=r"bad.parquet: row 6, column 'y'"):
        load_measurements(tmp_path / "bad.parquet", m)
    df.drop(columns=["q6"]).to_parquet(tmp_path / "short.parquet")
    with pytest.raises(DataError, match="short.parquet"):
        load_measurements(tmp_path / "short.parquet", m)


def test_fast_readers_reject_implausible_values_as_the_careful_one(synth, tmp_path, monkeypatch):
    m, data, _, _ = synth
    df = pd.DataFrame(
        {
            "pose": data.pose,
            **{f"q{j + 1}": data.q[:, j] for j in range(6)},
            "x": data.p[:, 0],
            "y": data.p[:, 1],
            "z": data.p[:, 2],
        }
    )
    df.loc[9, "z"] = 3e12  # mm: not a measurement (units or a corrupted cell)
    df.to_parquet(tmp_path / "huge.parquet")
    with pytest.raises(DataError, match=r"huge.parquet: row 10, column 'z': 3e\+12 is not a plausible value"):
        load_measurements(tmp_path / "huge.parquet", m)
    df.to_csv(tmp_path / "huge.csv", index=False)
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 0)
    assert tab.read_fast(tmp_path / "huge.csv", m) is None  # the careful reader names the file line
    with pytest.raises(DataError, match=r"row 11, column 'z': .* is not a plausible value"):
        load_measurements(tmp_path / "huge.csv", m)


@pytest.mark.parametrize("resid,fmt", [("summary", "csv"), ("none", "parquet"), ("all", "parquet")])
def test_calibrate_residuals_and_format(tmp_path, resid, fmt):
    out = tmp_path / "o"
    rc = main(
        [
            "calibrate",
            str(PUMA / "model.txt"),
            str(PUMA / "calibration.csv"),
            "--validate",
            str(PUMA / "validation.csv"),
            "--out",
            str(out),
            "--residuals",
            resid,
            "--format",
            fmt,
        ]
    )
    assert rc == 0
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    ext = "." + fmt
    assert {"parameters" + ext, "summary" + ext, "correlations" + ext} <= names
    read = pd.read_parquet if fmt == "parquet" else pd.read_csv
    if resid == "summary":
        s = read(out / ("residuals_summary" + ext))
        assert list(s["set"]) == ["calibration", "validation"] and list(s["poses"]) == [24, 23]
        assert "residuals" + ext not in names
        summ = read(out / ("summary" + ext))
        assert abs(s["mean_mm"][1] - summ["val_mean_mm"][0]) < 1e-9
    elif resid == "none":
        assert not any(n.startswith("residuals") for n in names)
    else:
        assert len(read(out / ("residuals" + ext))) == 47


def test_identifiability_from_gram_equals_svd(synth, monkeypatch):
    import casadical.identifiability as ident

    m, data, _, _ = synth
    kin = cc.Kinematics(m)
    Q = data.q_internal(m)
    eta = ident.random_near_nominal(m, m.eta_nominal, 0)
    dense = ident.identifiability_report(kin, m, Q, eta)
    monkeypatch.setattr(ident, "GRAM_POSES", 1000)
    monkeypatch.setattr(ident, "RANK_SUBSET", 800)
    gram = ident.identifiability_report(kin, m, Q, eta)
    for k in ("sv_J", "sv_J_scaled", "sv_Jp"):
        np.testing.assert_allclose(getattr(gram, k), getattr(dense, k), rtol=1e-8)
    assert gram.structural.rank == dense.structural.rank == m.n_params


def test_design_shortlist_keeps_the_informative_candidates(synth, monkeypatch, tmp_path):
    import casadical.design as des

    m, data, _, _ = synth
    kin = cc.Kinematics(m)
    Q = data.q_internal(m)[:150]
    full = des.design_poses(kin, m, Q, 12, polish=True)
    monkeypatch.setattr(des, "SHORTLIST_ABOVE", 50)
    monkeypatch.setattr(des, "SHORTLIST_MAX", 60)
    short = des.design_poses(kin, m, Q, 12, polish=True)
    assert "shortlisted the 60" in short.messages[0]
    assert len(set(short.indices)) == 12 and short.weights.shape == (150,)
    np.testing.assert_array_equal(short.eta, full.eta)
    # on the full set's scaling, the shortlist's design is nearly as informative (D-efficiency ≥ 0.9)
    Js = des.pose_jacobians(kin, full.eta, Q)
    D = des.design_scaling(Js, 12)
    ld_s, ld_f = des.information_logdet(Js, short.indices, D), des.information_logdet(Js, full.indices, D)
    assert np.exp((ld_s - ld_f) / m.n_params) > 0.9
    # the CLI writes the chosen rows, streamed from the candidate file
    cand = tmp_path / "cand.csv"
    write_measurements(data.subset(np.arange(150)), cand)
    out = tmp_path / "chosen.csv"
    assert main(["design", str(PUMA / "model.txt"), str(cand), "-k", "12", "--out", str(out)]) == 0
    chosen = pd.read_csv(out)
    allc = pd.read_csv(cand)
    assert len(chosen) == 12 and set(chosen["pose"]) <= set(allc["pose"])


def test_outlier_threshold_constant():
    from scipy.stats import chi2

    from casadical.solvers.robust import OUTLIER_THRESHOLD

    assert OUTLIER_THRESHOLD == pytest.approx(float(np.sqrt(chi2.ppf(0.999, 3))), rel=1e-15)


def test_solver_keeps_normal_matrices_at_its_solution(synth):
    """The gram solvers' last passes serve the standard errors: same numbers as a fresh gram_at."""
    _, _, prep, _ = synth
    prep.extra.pop("gram_at", None)
    res = solve_prepared(prep, "two-step", workers=1)
    ef = res.eta[prep.free]
    key, kept = prep.extra["gram_at"]
    assert key == ef.tobytes()
    prep.extra.pop("gram_at")
    fresh = gram_at(prep, ef, workers=1)
    for k in ("G", "sse", "JtJp", "RR"):
        np.testing.assert_allclose(kept[k], fresh[k], rtol=1e-13, atol=0)


@pytest.mark.parametrize("sigma", ["one", "axes"])
def test_fast_reader_rotations_sigmas_many_chunks(tmp_path, monkeypatch, sigma):
    """Rotations, σ columns (one for all axes or per axis) and a table of several Arrow chunks:
    the column-by-column fill gives exactly the careful reader's arrays."""
    m = cc.puma560().model
    data = cc.simulate_measurements(m, 12000, seed=5, noise_mm=0.05, noise="gaussian")
    assert data.R is not None
    rng = np.random.default_rng(5)
    data.sigma_pos = (
        np.repeat(rng.uniform(0.01, 0.1, (data.M, 1)), 3, axis=1)
        if sigma == "one"
        else rng.uniform(0.01, 0.1, (data.M, 3))
    )
    data.sigma_rot = rng.uniform(0.01, 0.1, (data.M, 3))
    path = tmp_path / "rot.csv"
    write_measurements(data, path)
    if sigma == "one":  # the single-column form: sigma_pos_mm instead of sigma_x/y/z_mm
        df = pd.read_csv(path).drop(columns=["sigma_y_mm", "sigma_z_mm"]).rename(columns={"sigma_x_mm": "sigma_pos_mm"})
        df.to_csv(path, index=False, float_format="%.10g")
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 0)
    import pyarrow.csv as pcsv

    assert pcsv.read_csv(path).column(0).num_chunks > 1  # the fill crosses chunk boundaries
    fast = tab.read_fast(path, m)
    assert fast is not None
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 1 << 40)
    slow = load_measurements(path, m)
    for name in ("q", "p", "R", "pose", "sigma_pos", "sigma_rot"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    assert fast.q.flags.c_contiguous and fast.p.flags.c_contiguous and fast.R.shape == (data.M, 3, 3)


def test_prepare_holds_the_positions_once(synth):
    """prepare keeps views of the measured positions (no copies): P and y share meas.p's memory."""
    m, data, prep, _ = synth
    assert np.shares_memory(prep.P, data.p) and np.shares_memory(prep.y, data.p)
    np.testing.assert_array_equal(prep.y, data.p.ravel())


def test_design_parquet_candidates_streamed(synth, tmp_path, capsys):
    """design on a Parquet candidate file: the chosen rows, read batch by batch, are the file's rows
    (integer pose labels stay integers) and the same poses as from the CSV of the same candidates."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    m, data, _, _ = synth
    sub = data.subset(np.arange(300))
    df = pd.DataFrame({"pose": sub.pose, **{f"q{j + 1}": sub.q[:, j] for j in range(6)}})
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), tmp_path / "c.parquet", row_group_size=64)
    df.to_csv(tmp_path / "c.csv", index=False, float_format="%.17g")
    outs = {}
    for ext in ("parquet", "csv"):
        out = tmp_path / f"chosen_{ext}.csv"
        assert main(["design", str(PUMA / "model.txt"), str(tmp_path / f"c.{ext}"), "-k", "12", "--out", str(out)]) == 0
        outs[ext] = pd.read_csv(out)
    capsys.readouterr()
    got = outs["parquet"]
    assert got["pose"].dtype.kind == "i" and len(got) == 12
    pd.testing.assert_frame_equal(got.reset_index(drop=True), outs["csv"].reset_index(drop=True))
    ref = df.set_index("pose").loc[got["pose"]].reset_index()
    np.testing.assert_array_equal(got.to_numpy(), ref.to_numpy())


def test_fast_reader_takes_a_byte_order_mark(synth, tmp_path, monkeypatch):
    """A spreadsheet export's UTF-8 byte-order mark does not send a large file to the careful reader."""
    m, data, _, _ = synth
    path = tmp_path / "bom.csv"
    write_measurements(data, path)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 0)
    fast = tab.read_fast(path, m)
    assert fast is not None
    monkeypatch.setattr(tab, "FAST_MIN_BYTES", 1 << 40)
    slow = load_measurements(path, m)
    for name in ("q", "p", "pose"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)

"""Model files (appendix B.1 format): parser, writer, names, the thesis models."""

from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from casadical.model import Element, ModelError, RobotModel, format_model, load_model, parse_model, write_model
from casadical.problems import gmf_nominal_rule

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
MODEL_FILES = {
    "puma560": PROBLEMS / "puma560" / "model.txt",
    "gmf_sr110": PROBLEMS / "gmf_sr110" / "model.txt",
    "arm7": PROBLEMS / "arm7" / "model.txt",
}
THESIS_NAMES = [f"j{j}.{p}" for j in range(1, 7) for p in ("rx", "ry", "tx", "ty")] + ["tool.tx", "tool.ty", "tool.tz"]


def _signature(model: RobotModel) -> tuple:
    """Everything of a model that must survive a round trip (not the source lines).

    Parameters
    ----------
    model : RobotModel

    Returns
    -------
    tuple
        Flags and, per element, kind, mode, status, axis, value, name and group.
    """
    return model.flags, tuple((e.kind, e.mode, e.status, e.axis, e.value, e.name, e.group) for e in model.elements)


def _load_script(name: str):
    """Import ``scripts/<name>.py`` as a module (the scripts folder is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_casadical_script_{name}", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _by_name(model: RobotModel) -> dict[str, Element]:
    return {e.name: e for e in model.elements}


# ---------------------------------------------------------------------------
# 1. the two thesis models


@pytest.mark.parametrize("robot", ["puma560", "gmf_sr110"])
def test_thesis_model_structure(robot):
    m = load_model(MODEL_FILES[robot])
    assert m.flags == (False, False, False, True, True, True)
    assert not m.has_orientation
    assert m.n_joints == 6 and m.n_revolute == 6 and m.n_prismatic == 0
    assert m.n_params == 27
    assert m.n_rot == 12
    assert m.n_trans == 15
    assert m.thesis_count == 27  # eq. 2.2 with 3 instead of 6 (no orientation data)
    assert m.names == THESIS_NAMES
    assert [e.name for e in m.joints] == [f"q{k}" for k in range(1, 7)]
    assert all(e.kind == "R" and e.axis == "Z" and e.status == "K" for e in m.joints)
    # r and t partition eta
    assert sorted(np.concatenate([m.rot_index, m.trans_index]).tolist()) == list(range(27))
    assert all(m.parameters[i].kind == "R" for i in m.rot_index)
    assert all(m.parameters[i].kind == "T" for i in m.trans_index)
    assert m.tool_rotation_names == []


def test_puma_nominal_values(puma_model):
    v = {e.name: e.value for e in puma_model.elements}
    assert v["j1.tx"] == -380.0
    assert v["j1.ty"] == -850.0
    assert v["j2.tx"] == 358.0
    assert v["j2.ty"] == 0.0
    assert v["j3.ty"] == 432.0
    assert v["j4.tx"] == -20.0
    assert v["j4.ty"] == 150.0
    assert v["j5.ty"] == -433.0
    assert v["tool.tz"] == 56.0
    assert v["j1.krx"] == -90.0
    assert v["j2.kry"] == -90.0 and v["j2.krx"] == -90.0
    assert v["j4.krx"] == 90.0 and v["j4.kry"] == 90.0
    assert v["j5.krx"] == -90.0 and v["j6.krx"] == 90.0
    # every identified rotation starts at 0
    r, t = puma_model.split(puma_model.eta_nominal)
    assert np.all(r == 0.0)
    assert t.tolist() == [-380, -850, 358, 0, 0, 432, -20, 150, 0, -433, 0, 0, 0, 0, 56]


def test_gmf_nominal_values(gmf_model):
    by = _by_name(gmf_model)
    v = {k: e.value for k, e in by.items()}
    assert v["j4.tx"] == 897.0
    assert v["j3.ty"] == 751.0
    assert v["j4.ty"] == 3.0
    assert v["j5.ty"] == -107.0
    assert v["j6.ty"] == -128.0
    assert (v["tool.tx"], v["tool.ty"], v["tool.tz"]) == (3.0, -210.0, -210.0)
    assert v["j1.rx"] == 1.0 and v["j1.ry"] == -1.0
    assert v["j6.krz"] == 90.0 and v["j6.krx"] == -90.0
    assert {"tool.krx", "tool.kry", "tool.krz"} <= set(by)
    # rotations are stored in degrees and used in radians
    r, _ = gmf_model.split(gmf_model.eta_nominal)
    assert r[0] == pytest.approx(math.radians(1.0), abs=0, rel=1e-15)
    # joint four's r,a,k,z (whose value line the thesis text lost) is present, with value 0,
    # and is followed by joint five's orthogonal rotation (nothing shifted)
    els = list(gmf_model.elements)
    k = next(i for i, e in enumerate(els) if e.name == "q4")
    q4 = els[k]
    assert (q4.kind, q4.mode, q4.status, q4.axis, q4.value) == ("R", "A", "K", "Z", 0.0)
    assert els[k - 1].name == "j4.ty" and els[k + 1].name == "j5.krx" and els[k + 1].value == 90.0
    text = MODEL_FILES["gmf_sr110"].read_text().splitlines()
    assert text[q4.line - 1].split("!")[0].strip().lower() == "r,a,k,z"
    assert float(text[q4.line].split("!")[0]) == 0.0


def _thesis_text() -> str:
    mod = _load_script("extract_thesis_data")
    path = Path(mod.DEFAULT_THESIS)
    if not path.exists():
        pytest.skip(f"thesis text not available at {path}")
    return path.read_text()


def _appendix_columns(text: str, heading: str, figure: str) -> list[str]:
    """The lines of a four-column appendix B listing read column by column.

    Parameters
    ----------
    text : str
        The thesis text.
    heading : str
        The line that starts the listing (e.g. ``B.3 PUMA Robot Input File``).
    figure : str
        Start of the line that ends it (e.g. ``Figure 4.``).
    """
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.strip() == heading)
    j = next(k for k, line in enumerate(lines) if k > i and line.strip().startswith(figure))
    rows = [line.split("\t") for line in lines[i + 1 : j] if line.strip()]
    ncol = max(len(r) for r in rows)
    return [r[c].strip() for c in range(ncol) for r in rows if c < len(r) and r[c].strip()]


def test_puma_model_is_appendix_b3_read_by_columns(puma_model):
    cells = _appendix_columns(_thesis_text(), "B.3 PUMA Robot Input File", "Figure 4.")
    from_thesis = parse_model("\n".join(cells), "<B.3>")
    assert _signature(from_thesis) == _signature(puma_model)


def test_gmf_model_is_appendix_b2_read_by_columns(gmf_model):
    cells = _appendix_columns(_thesis_text(), "B.2 GMF Robot Input File", "Figure 3.")
    assert cells[1] == "for GMF"  # second title line, not commented in the thesis
    cells[1] = "! for GMF"
    # as printed, joint four's joint line has no value line
    with pytest.raises(ModelError, match=r"<B\.2>:\d+: expected the numeric value of 'r,a,k,z'.*value line seems"):
        parse_model("\n".join(cells), "<B.2>")
    k = cells.index("! joint five")
    assert cells[k - 1] == "r,a,k,z"
    restored = cells[:k] + ["0"] + cells[k:]
    assert _signature(parse_model("\n".join(restored), "<B.2>")) == _signature(gmf_model)


# ---------------------------------------------------------------------------
# 2. malformed files

GOOD_TAIL = "r,c,i,x\n0\nr,a,k,z\n0\n"

BAD_FILES = [
    # (id, text, line of the error, message regex)
    ("unknown type", "n,n,n,a,a,a\nq,c,i,x\n0\nr,a,k,z\n0\n", 2, r"unknown T-matrix type 'Q'.*R \(rotation\) or T"),
    (
        "unknown C/A",
        "n,n,n,a,a,a\nr,x,i,x\n0\nr,a,k,z\n0\n",
        2,
        r"unknown flag 'X' in second field.*C \(constant\) or A",
    ),
    (
        "unknown I/K",
        "n,n,n,a,a,a\nr,c,q,x\n0\nr,a,k,z\n0\n",
        2,
        r"unknown flag 'Q' in third field.*I \(identify\) or K",
    ),
    ("unknown axis", "n,n,n,a,a,a\nr,c,i,w\n0\nr,a,k,z\n0\n", 2, r"unknown axis 'W'.*X, Y or Z"),
    (
        "value not a number",
        "n,n,n,a,a,a\nr,c,i,x\nzero\nr,a,k,z\n0\n",
        3,
        r"expected the numeric value of 'r,c,i,x' \(line 2\), got 'zero'",
    ),
    (
        "value line missing",
        "n,n,n,a,a,a\nr,c,i,x\nr,a,k,z\n0\n",
        3,
        r"got 'r,a,k,z' \(a value line seems to be missing",
    ),
    ("value not finite", "n,n,n,a,a,a\nr,c,i,x\nnan\nr,a,k,z\n0\n", 3, r"value 'nan' is not finite"),
    ("missing value at end", "n,n,n,a,a,a\nr,c,i,x\n0\nr,a,k,z\n", 4, r"T matrix 'r,a,k,z' has no value line"),
    ("active joint identified", "n,n,n,a,a,a\nr,c,i,x\n0\nr,a,i,z\n0\n", 4, r"active joint cannot be identified"),
    ("no joints", "n,n,n,a,a,a\nr,c,i,x\n0\nt,c,i,y\n5\n", 5, r"the model has no joints"),
    ("only flags", "n,n,n,a,a,a\n", 1, r"the model has no joints"),
    ("five flags", "n,n,n,a,a\n" + GOOD_TAIL, 1, r"first line must hold six a/n flags"),
    ("first line a T matrix", GOOD_TAIL, 1, r"first line must hold six a/n flags"),
    ("bad flag letter", "n,n,n,a,a,x\n" + GOOD_TAIL, 1, r"first line must hold six a/n flags"),
    ("no translation data", "n,n,n,a,a,n\n" + GOOD_TAIL, 1, r"translation measurements must be available"),
    ("partial orientation", "a,n,n,a,a,a\n" + GOOD_TAIL, 1, r"orientation flags must be all 'a' or all 'n'"),
    (
        "not 4 fields",
        "n,n,n,a,a,a\nr,c,i\n0\nr,a,k,z\n0\n",
        2,
        r"expected a T-matrix description 'type,C\|A,I\|K,axis'",
    ),
    ("empty file", "", 1, r"the file is empty"),
    ("blank file", "\n   \n", 2, r"the file is empty"),
    ("comments only", "! a title\n! nothing else\n", 2, r"the file is empty"),
    # line numbers count comments and blank lines
    (
        "error after comments",
        "! title\n\nn,n,n,a,a,a   ! flags\n! joint one\n\nr,c,i,x\n0\nR,C,I,V\n0\nr,a,k,z\n0\n",
        8,
        r"unknown axis 'V'",
    ),
    ("flags after comments", "! title\n\n a,a,a \n" + GOOD_TAIL, 3, r"first line must hold six a/n flags"),
]


@pytest.mark.parametrize("text,line,pattern", [b[1:] for b in BAD_FILES], ids=[b[0] for b in BAD_FILES])
def test_bad_model_file(tmp_path, text, line, pattern):
    path = tmp_path / "bad_model.txt"
    path.write_text(text)
    with pytest.raises(ModelError, match=re.escape(f"{path}:{line}:") + ".*" + pattern):
        load_model(path)
    # parse_model names the source it is given the same way
    with pytest.raises(ModelError, match=re.escape(f"<here>:{line}:")):
        parse_model(text, "<here>")


def test_missing_model_file(tmp_path):
    path = tmp_path / "nope.txt"
    with pytest.raises(ModelError, match=re.escape(str(path)) + ".*not found"):
        load_model(path)


def test_model_error_is_value_error():
    assert issubclass(ModelError, ValueError)


# ---------------------------------------------------------------------------
# 3. round trip, free format


@pytest.mark.parametrize("robot", sorted(MODEL_FILES))
def test_round_trip_problem_models(tmp_path, robot):
    m1 = load_model(MODEL_FILES[robot])
    text = format_model(m1, title=f"{robot}\nround trip")
    assert text.startswith(f"! casadical model 2\n! {robot}\n! round trip\n")
    m2 = parse_model(text, "<formatted>")
    assert _signature(m2) == _signature(m1)
    assert m2.names == m1.names
    np.testing.assert_array_equal(m2.eta_nominal, m1.eta_nominal)
    # formatting is a fixed point
    assert format_model(m2, title=f"{robot}\nround trip") == text
    # through a file
    out = tmp_path / "model.txt"
    write_model(m1, out)
    m3 = load_model(out)
    assert _signature(m3) == _signature(m1)
    assert m3.source == str(out)


def test_round_trip_changed_values(puma_model):
    rng = np.random.default_rng(3)
    eta = puma_model.eta_nominal + rng.normal(0, 1e-3, puma_model.n_params) * np.where(
        np.isin(np.arange(27), puma_model.rot_index), 1.0, 1000.0
    )
    m = puma_model.with_parameters(eta)
    m2 = parse_model(format_model(m))
    # file units are degrees: exact in the file, radians within rounding of the conversion
    assert [e.value for e in m2.parameters] == [e.value for e in m.parameters]
    np.testing.assert_allclose(m2.eta_nominal, eta, rtol=1e-14, atol=1e-15)


CANONICAL = """n,n,n,a,a,a
r,c,i,x
0.0
r,c,k,x
-90
t,c,i,y
12.5
r,a,k,z
0
t,a,k,x
0
t,c,k,z
-3
t,c,i,z
56
"""

MESSY = """! a title line
   ! an indented comment

  N , n,N ,A,a , a   ! flags with spaces
  R , c, I ,x  ! comment
\t0.0\t! zero
r,C,k,X
  -9e1
T,c,I,y   !
+12.50
r , a , k , z!joint
0
\tT,A,K,X
0.
t,c,k,z
-3.000
! the tool
t,c,i,Z
5.6E1
! the end
"""


def test_free_format_comments_case_whitespace():
    a = parse_model(CANONICAL, "<canonical>")
    b = parse_model(MESSY, "<messy>")
    assert _signature(a) == _signature(b)
    assert b.names == ["j1.rx", "j1.ty", "tool.tz"]
    assert [e.name for e in b.elements] == ["j1.rx", "j1.krx", "j1.ty", "q1", "q2", "tool.ktz", "tool.tz"]
    assert b.n_prismatic == 1 and b.n_revolute == 1
    assert b.elements[3].line == 11  # line of the type line in the messy file


@pytest.mark.parametrize(
    "flags", ["n,n,n,a,a,a.", "n n n a a a", "n\tn\tn\ta\ta\ta", "N,n,n,A,a,a", "  n ,\tn , n , a , a , a  "]
)
def test_flag_line_separators(flags):
    m = parse_model(flags + "\n" + GOOD_TAIL)
    assert m.flags == (False, False, False, True, True, True)


def test_orientation_flags():
    m = parse_model("a,a,a,a,a,a\nr,a,k,z\n0\nr,c,i,x\n0\nt,c,i,z\n1\n")
    assert m.has_orientation
    assert m.tool_rotation_names == ["tool.rx"]
    assert m.thesis_count == 4 + 6


# ---------------------------------------------------------------------------
# names and eta helpers


def test_names_and_groups():
    text = (
        "n,n,n,a,a,a\n"
        "t,c,i,x\n1\nt,c,i,x\n2\nr,c,k,x\n90\nr,a,k,z\n0\n"  # joint 1 group: repeated tx gets a suffix
        "r,c,i,y\n0.5\nt,a,k,z\n0\n"  # prismatic joint 2
        "t,c,i,x\n3\nr,c,i,z\n1\nt,c,k,y\n4\n"
    )  # tool
    m = parse_model(text)
    assert [e.name for e in m.elements] == [
        "j1.tx",
        "j1.tx_2",
        "j1.krx",
        "q1",
        "j2.ry",
        "q2",
        "tool.tx",
        "tool.rz",
        "tool.kty",
    ]
    assert [e.group for e in m.elements] == ["j1"] * 4 + ["j2"] * 2 + ["tool"] * 3
    assert [e.role for e in m.elements] == [
        "identified",
        "identified",
        "known",
        "joint",
        "identified",
        "joint",
        "identified",
        "identified",
        "known",
    ]
    assert m.names == ["j1.tx", "j1.tx_2", "j2.ry", "tool.tx", "tool.rz"]
    assert m.rot_index.tolist() == [2, 4] and m.trans_index.tolist() == [0, 1, 3]
    assert m.thesis_count == 4 * 1 + 2 * 1 + 3
    assert m.tool_rotation_names == ["tool.rz"]


def test_split_join_units(gmf_model):
    m = gmf_model
    eta = m.eta_nominal
    r, t = m.split(eta)
    assert r.shape == (12,) and t.shape == (15,)
    np.testing.assert_array_equal(m.join(r, t), eta)
    file_units = m.eta_to_file_units(eta)
    assert file_units.tolist() == [e.value for e in m.parameters]
    np.testing.assert_allclose(m.eta_from_file_units(file_units), eta, rtol=1e-15)
    q = m.joints_to_internal(np.array([[90.0, 0, -180, 45, 0, 360]]))
    np.testing.assert_allclose(q, np.radians([[90.0, 0, -180, 45, 0, 360]]))


def test_joints_to_internal_prismatic():
    m = parse_model("n,n,n,a,a,a\nr,a,k,z\n0\nt,a,k,z\n0\nt,c,i,x\n1\n")
    np.testing.assert_allclose(m.joints_to_internal([[180.0, 250.0]]), [[math.pi, 250.0]])


def test_with_known_and_with_parameters(puma_model):
    m = puma_model.with_known(["j1.rx", "tool.tz"])
    assert m.n_params == 25 and "j1.rx" not in m.names and "j1.krx_2" in [e.name for e in m.elements]
    with pytest.raises(KeyError):
        puma_model.with_known(["nope"])
    with pytest.raises(ValueError, match="27 parameters"):
        puma_model.with_parameters(np.zeros(3))


# ---------------------------------------------------------------------------
# 4. random chains (hypothesis)

_values = st.one_of(
    st.integers(-2000, 2000).map(float),
    st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False),
    st.floats(-1e-3, 1e-3, allow_nan=False, allow_infinity=False),
)
_constant = st.tuples(st.sampled_from("RT"), st.just("C"), st.sampled_from("IK"), st.sampled_from("XYZ"), _values)
_joint = st.tuples(
    st.sampled_from("RRT"), st.just("A"), st.just("K"), st.sampled_from("XYZ"), st.sampled_from([0.0, 0.0, 10.0, -2.5])
)


@st.composite
def _chains(draw):
    """A random chain (list of (kind, mode, status, axis, value)) with at least one joint."""
    body = draw(st.lists(st.one_of(_constant, _joint), max_size=24))
    pos = draw(st.integers(0, len(body)))
    return body[:pos] + [draw(_joint)] + body[pos:]


@st.composite
def _model_texts(draw):
    """A random chain and a free-format model file for it (random case, spacing, comments)."""
    chain = draw(_chains())
    flags = draw(st.sampled_from(["n,n,n,a,a,a", "a,a,a,a,a,a"]))
    spaces = st.sampled_from(["", " ", "  ", "\t"])
    comment = st.sampled_from(["", " ! note", "!x", "\t! R,C,I,X"])
    lines = [draw(st.sampled_from(["", "! title"]))]
    lines.append(flags if draw(st.booleans()) else flags.upper())
    for kind, mode, status, axis, value in chain:
        fields = [kind, mode, status, axis]
        fields = [f.lower() if draw(st.booleans()) else f for f in fields]
        sep = draw(spaces) + "," + draw(spaces)
        lines.append(draw(spaces) + sep.join(fields) + draw(spaces) + draw(comment))
        if draw(st.booleans()):
            lines.append(draw(st.sampled_from(["", "!", "! joint"])))
        lines.append(draw(spaces) + repr(value) + draw(comment))
    return chain, flags, "\n".join(lines) + "\n"


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_model_texts())
def test_random_chains_parse_write_parse(case):
    chain, flags, text = case
    m = parse_model(text, "<random>")
    assert m.flags == tuple(f == "a" for f in flags.split(","))
    assert [(e.kind, e.mode, e.status, e.axis, e.value) for e in m.elements] == chain
    assert m.n_joints == sum(1 for c in chain if c[1] == "A")
    assert m.n_params == sum(1 for c in chain if c[1] == "C" and c[2] == "I")
    assert len(set(m.names)) == m.n_params  # names are unique
    m2 = parse_model(format_model(m, title="random"), "<written>")
    assert _signature(m2) == _signature(m)
    np.testing.assert_array_equal(m2.eta_nominal, m.eta_nominal)


# ---------------------------------------------------------------------------
# 12. the GMF nominal model


def test_gmf_nominal_follows_rule(gmf_model):
    nominal = load_model(PROBLEMS / "gmf_sr110" / "nominal.txt")
    assert len(nominal.elements) == len(gmf_model.elements)
    for e, n in zip(gmf_model.elements, nominal.elements):
        assert (n.kind, n.mode, n.status, n.axis, n.name) == (e.kind, e.mode, e.status, e.axis, e.name)
        if e.is_identified and not e.is_active:
            assert n.value == gmf_nominal_rule(e.value, e.kind), e.name
        else:
            assert n.value == e.value, e.name
    v = {e.name: e.value for e in nominal.parameters}
    assert {k: x for k, x in v.items() if x != 0} == {
        "j3.ty": 750.0,
        "j4.tx": 900.0,
        "j5.ty": -110.0,
        "j6.ty": -130.0,
        "tool.ty": -210.0,
        "tool.tz": -210.0,
    }


def test_gmf_nominal_rule_values():
    assert gmf_nominal_rule(2.0, "R") == 0.0
    assert gmf_nominal_rule(-45.0, "R") == 0.0
    assert gmf_nominal_rule(5.0, "T") == 0.0
    assert gmf_nominal_rule(-3.0, "T") == 0.0
    assert gmf_nominal_rule(751.0, "T") == 750.0
    assert gmf_nominal_rule(897.0, "T") == 900.0
    assert gmf_nominal_rule(-107.0, "T") == -110.0
    assert gmf_nominal_rule(-128.0, "T") == -130.0


def test_gmf_nominal_regenerates_identically(tmp_path, monkeypatch):
    (tmp_path / "gmf_sr110").mkdir()
    (tmp_path / "gmf_sr110" / "model.txt").write_text(MODEL_FILES["gmf_sr110"].read_text())
    monkeypatch.setenv("CASADICAL_PROBLEMS", str(tmp_path))
    _load_script("make_gmf_nominal").main()
    assert (tmp_path / "gmf_sr110" / "nominal.txt").read_text() == (PROBLEMS / "gmf_sr110" / "nominal.txt").read_text()


# ---------------------------------------------------------------------------
# 6. model file v2 (issue 22): blocks, joint limits, priors, escaped names

from casadical.model import escape_text, format_v2, unescape_text  # noqa: E402
from casadical.modelbuild import source_notes  # noqa: E402

_finite_lim = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
_note = st.text(st.characters(blacklist_categories=("Cs",)), max_size=30)


@st.composite
def _v2_models(draw):
    """(model, notes): a base block, joints with limits, priors, one to three tool blocks, arbitrary notes."""
    els = []
    for _ in range(draw(st.integers(0, 3))):
        kind, _, status, axis, value = draw(_constant)
        prior = draw(st.one_of(st.none(), st.floats(1e-6, 1e3))) if status == "I" else None
        els.append(Element(kind, "C", status, axis, value, group="base", prior=prior))
    for _ in range(draw(st.integers(1, 4))):
        for _ in range(draw(st.integers(0, 3))):
            kind, _, status, axis, value = draw(_constant)
            prior = draw(st.one_of(st.none(), st.floats(1e-6, 1e3))) if status == "I" else None
            els.append(Element(kind, "C", status, axis, value, prior=prior))
        kind = draw(st.sampled_from("RT"))
        lo, hi = sorted(draw(st.lists(_finite_lim, min_size=2, max_size=2, unique=True)))
        lo = draw(st.sampled_from([lo, -math.inf]))
        hi = draw(st.sampled_from([hi, math.inf]))
        lim = draw(st.sampled_from([(None, None), (lo, hi)]))
        els.append(Element(kind, "A", "K", draw(st.sampled_from("XYZ")), 0.0, lower=lim[0], upper=lim[1]))
    n_tools = draw(st.integers(1, 3))
    for t in range(1, n_tools + 1):
        for _ in range(draw(st.integers(1, 3))):
            kind, _, status, axis, value = draw(_constant)
            prior = draw(st.one_of(st.none(), st.floats(1e-6, 1e3))) if status == "I" else None
            els.append(Element(kind, "C", status, axis, value, group=f"tool{t}" if n_tools > 1 else "", prior=prior))
    model = RobotModel(draw(st.sampled_from([(False,) * 3 + (True,) * 3, (True,) * 6])), tuple(els), "<v2>")
    notes = [draw(_note) for _ in els]
    return model, notes


def _signature_v2(model: RobotModel) -> tuple:
    return _signature(model) + (tuple((e.lower, e.upper, e.prior) for e in model.elements),)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_v2_models(), st.lists(_note, max_size=3))
def test_v2_round_trip_limits_blocks_priors_notes(case, header):
    model, notes = case
    text = format_v2(model, notes, header)
    assert text.startswith("! casadical model 2\n")
    back = parse_model(text, "<v2>")
    assert _signature_v2(back) == _signature_v2(model)
    assert back.tool_groups == model.tool_groups
    assert back.priors == model.priors
    lim, lim2 = model.joint_limits_file_units, back.joint_limits_file_units
    assert (lim is None) == (lim2 is None)
    if lim is not None:
        np.testing.assert_array_equal(lim, lim2)
    # every name and header line comes back identically, and each took one line
    h2, n2 = source_notes(back, text)
    assert n2 == notes and h2 == header
    assert (
        len(text.splitlines())
        == 1
        + len(header)
        + 1
        + 2 * len(model.elements)
        + len({(e.group, k) for k, e in enumerate(model.elements) if k == 0 or model.elements[k - 1].group != e.group})
        + 1
    )
    assert format_v2(back, n2, h2) == text  # a fixed point


@given(st.text(st.characters(blacklist_categories=("Cs",))), st.booleans())
def test_escape_text_one_printable_line(text, spaces):
    e = escape_text(text, spaces)
    assert e.isprintable() and len(e.splitlines()) <= 1 and (not spaces or " " not in e)
    assert unescape_text(e) == text


def test_write_model_v2_17_digits(tmp_path):
    v = 0.1 + 0.2  # 0.30000000000000004: 17 digits are needed
    m = RobotModel((False,) * 3 + (True,) * 3, (Element("T", "C", "I", "X", v), Element("R", "A", "K", "Z")))
    write_model(m, tmp_path / "m.txt")
    text = (tmp_path / "m.txt").read_text()
    assert text.splitlines()[0] == "! casadical model 2" and "0.30000000000000004" in text
    assert load_model(tmp_path / "m.txt").elements[0].value == v


V2_EXAMPLE = """! casadical model 2
! an example of each extension
n,n,n,a,a,a
block base
t,c,i,x    ! base.tx
0    sigma=2
r,c,i,z    ! base.rz
0
block j1
t,c,i,z    ! j1.tz
300
r,a,k,z    ! q1
0    limits=-170,170
t,c,i,x    ! j2.tx
400    sigma=0.5
t,a,k,z    ! q2
0    limits=0,inf
block tool1
t,c,i,z
100
block tool2
t,c,i,x
50
"""


def test_v2_example_contract():
    m = parse_model(V2_EXAMPLE, "<ex>")
    assert m.names == ["base.tx", "base.rz", "j1.tz", "j2.tx", "tool1.tz", "tool2.tx"]
    assert [e.group for e in m.parameters] == ["base", "base", "j1", "j2", "tool1", "tool2"]
    assert m.tool_groups == ["tool1", "tool2"]
    assert m.priors == {"base.tx": 2.0, "j2.tx": 0.5}
    np.testing.assert_array_equal(m.joint_limits_file_units, [[-170, 170], [0, np.inf]])
    np.testing.assert_allclose(m.joint_limits, [[-math.radians(170), math.radians(170)], [0, np.inf]])
    assert m.joint_limits.shape == (2, 2)
    # v1 names of the base block are aliases; j1.tz keeps its name
    assert m.aliases == {"j1.tx": "base.tx", "j1.rz": "base.rz"}
    assert m.canonical_name("j1.tx") == "base.tx" and m.canonical_name("base.tx") == "base.tx"
    # several tool blocks: the kinematics refuse with the reason
    from casadical.kinematics import Kinematics

    with pytest.raises(ModelError, match="2 tool blocks.*one tool point so far"):
        Kinematics(m)
    sub, cols = m.single_tool("tool2")
    assert sub.names == ["base.tx", "base.rz", "j1.tz", "j2.tx", "tool.tx"] and cols == [0, 1, 2, 3, 5]
    # no limits, no priors: None and {}
    puma = load_model(MODEL_FILES["puma560"])
    assert puma.joint_limits is None and puma.joint_limits_file_units is None and puma.priors == {}
    assert puma.aliases == {} and puma.tool_groups == ["tool"]


def test_resolve_names_v1_v2():
    text = V2_EXAMPLE.replace("t,c,i,z    ! j1.tz\n300", "t,c,i,x\n300")  # j1.tx after the base: a name of both namings
    m = parse_model(text, "<ex>")
    assert m.names[:3] == ["base.tx", "base.rz", "j1.tx"]
    assert m.aliases == {"j1.tx": "base.tx", "j1.rz": "base.rz", "j1.tx_2": "j1.tx"}
    assert m.resolve_names(["j1.tx", "j2.tx"]) == ["j1.tx", "j2.tx"]  # all current names: kept
    assert m.resolve_names(["j1.tx", "j1.rz", "j1.tx_2"]) == ["base.tx", "base.rz", "j1.tx"]  # a v1 set
    assert m.resolve_names(["j1.rz", "j2.tx"]) == ["base.rz", "j2.tx"]  # mixed, unambiguous
    with pytest.raises(ModelError, match=r"\['j1.tx'\] mean one parameter in this model and another"):
        m.resolve_names(["j1.tx", "j1.rz", "j2.tx"])
    assert m.resolve_names(["nope"]) == ["nope"]


V2_BAD = [
    ("v3", "! casadical model 3\nn,n,n,a,a,a\nr,a,k,z\n0\n", 1, "version '3'"),
    ("block in v1", "n,n,n,a,a,a\nblock base\nt,c,i,x\n0\nr,a,k,z\n0\n", 2, "need the version line"),
    ("unknown block", "! casadical model 2\nn,n,n,a,a,a\nblock arm\nr,a,k,z\n0\n", 3, "unknown block 'arm'"),
    (
        "base not first",
        "! casadical model 2\nn,n,n,a,a,a\nt,c,i,x\n0\nblock base\nt,c,i,x\n0\nr,a,k,z\n0\n",
        5,
        "must come before the first T matrix",
    ),
    ("base empty", "! casadical model 2\nn,n,n,a,a,a\nblock base\nr,a,k,z\n0\n", 3, "base block is empty"),
    ("wrong joint block", "! casadical model 2\nn,n,n,a,a,a\nblock j2\nr,a,k,z\n0\n", 3, "next joint is joint 1"),
    (
        "tool before last joint",
        "! casadical model 2\nn,n,n,a,a,a\nblock tool1\nt,c,i,x\n0\nr,a,k,z\n0\n",
        3,
        "before the last joint",
    ),
    (
        "tool blocks out of order",
        "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\n0\nblock tool2\nt,c,i,x\n0\nblock tool1\nt,c,i,x\n0\n",
        6,
        "tool1, tool2, … in order",
    ),
    (
        "element before tool1",
        "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\n0\nt,c,i,x\n0\nblock tool1\nt,c,i,x\n0\nblock tool2\nt,c,i,x\n0\n",
        5,
        "start it with a line 'block tool1'",
    ),
    (
        "limits on constant",
        "! casadical model 2\nn,n,n,a,a,a\nt,c,i,x\n0 limits=-1,1\nr,a,k,z\n0\n",
        4,
        "limits= belongs on a joint",
    ),
    ("limits reversed", "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\n0 limits=10,-10\n", 4, "lower limit must be below"),
    ("limits one value", "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\n0 limits=10\n", 4, "give LOWER,UPPER"),
    ("limits nan", "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\n0 limits=nan,1\n", 4, "joint limit 'nan' is not finite"),
    ("limits implausible", "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\n0 limits=-1e9,1\n", 4, "not a plausible"),
    (
        "sigma on known",
        "! casadical model 2\nn,n,n,a,a,a\nt,c,k,x\n0 sigma=1\nr,a,k,z\n0\n",
        4,
        "belongs on an identified element",
    ),
    ("sigma zero", "! casadical model 2\nn,n,n,a,a,a\nt,c,i,x\n0 sigma=0\nr,a,k,z\n0\n", 4, "must be > 0"),
    (
        "unknown annotation",
        "! casadical model 2\nn,n,n,a,a,a\nt,c,i,x\n0 prior=1\nr,a,k,z\n0\n",
        4,
        "unknown annotation 'prior=1'",
    ),
    ("annotation in v1", "n,n,n,a,a,a\nt,c,i,x\n0 sigma=1\nr,a,k,z\n0\n", 3, "expected the numeric value"),
    ("block eats value", "! casadical model 2\nn,n,n,a,a,a\nr,a,k,z\nblock tool\n", 3, "has no value line"),
]


@pytest.mark.parametrize("text,line,pattern", [b[1:] for b in V2_BAD], ids=[b[0] for b in V2_BAD])
def test_bad_v2_model_file(text, line, pattern):
    with pytest.raises(ModelError, match=re.escape(f"<v2>:{line}:") + ".*" + re.escape(pattern)):
        parse_model(text, "<v2>")


def test_generated_names_explain_themselves():
    m = load_model(MODEL_FILES["puma560"])
    e = {x.name: x for x in m.elements}
    assert e["j4.kry"].describe() == "known rotation about y before joint 4"
    assert e["q2"].describe() == "joint 2 (revolute, rotation about z)"
    m2 = parse_model("n,n,n,a,a,a\nr,c,k,y\n1\nr,c,k,y\n2\nr,a,k,z\n0\n", "<x>")
    assert m2.elements[1].name == "j1.kry_2"
    assert m2.elements[1].describe() == "2nd known rotation about y before joint 1"


def test_limit_warning_names_the_poses(tmp_path):
    from casadical.data import load_measurements

    model = tmp_path / "m.txt"
    model.write_text(
        "! casadical model 2\nn,n,n,a,a,a\nt,c,i,x\n100\nr,a,k,z\n0 limits=-90,90\n"
        "t,c,i,x\n50\nt,a,k,z\n0 limits=-inf,10\nt,c,i,x\n0\n"
    )
    data = tmp_path / "d.csv"
    data.write_text("pose,q1,q2,x,y,z\n1,0,0,150,0,0\n7,95,0,0,150,0\n9,0,11,150,0,11\n4,-90,10,0,-150,10\n")
    m = load_model(model)
    with pytest.warns(
        UserWarning,
        match=r"outside the joint limits .* at pose\(s\) 7, 9 \(q1 in \[-90, 90\] deg; "
        r"q2 in \[-inf, 10\] mm\)",
    ):
        load_measurements(data, m)
    data.write_text("pose,q1,q2,x,y,z\n1,0,0,150,0,0\n4,-90,10,0,-150,10\n")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_measurements(data, m)

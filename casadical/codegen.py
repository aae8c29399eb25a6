"""Export self-contained C code for a (calibrated) robot with CasADi's CodeGenerator.

:func:`export_c` writes ``NAME.c`` and ``NAME.h`` (depending only on libm)
with the functions

* ``NAME_fk(q) → T``: the forward solution with the parameters baked in;
* ``NAME_fk_eta(q, eta) → T``: the same with all identified parameters as input;
* ``NAME_position_residual(eta, q, p_measured) → e = p_measured − p(q, eta)``;
* ``NAME_jacobian(eta, q) → ∂p/∂eta`` (3×N);
* ``NAME_rc(r, q) → (R, c)`` and ``NAME_drc(r, t, q) → ∂(R t + c)/∂r``: the
  separable pieces ``p = R(r, q)·t + c(r, q)`` of eq. 4.1–4.2;

and ``NAME_example.c``, a command-line program that reads joint angles from a
CSV and prints the calibrated poses.

All functions use CasADi's C calling convention
``int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)``
and work in internal units (rad, mm); matrices are dense and column-major.

CasADi 3.8 has no code-generation option that silences ``-Wunused-parameter``
(its functions always take ``iw``, ``w`` and ``mem``), so the generated source
is post-processed to mark parameters a function does not use with
``(void)name;``. The code then compiles with :data:`CFLAGS`
(``-std=c99 -Wall -Wextra -Werror -pedantic -O2``).
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import re
import shlex
import subprocess
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from .kinematics import Kinematics
from .model import RobotModel, cell_float, read_text_file

__all__ = [
    "CFLAGS",
    "FUNCTIONS",
    "ParameterFileError",
    "sanitize_identifier",
    "default_prefix",
    "check_prefix",
    "estimate_column",
    "read_parameters_csv",
    "parameter_methods",
    "codegen_functions",
    "export_c",
    "build_commands",
    "compile_command",
    "build_c",
    "mark_unused_parameters",
    "c_comment_text",
]

#: longest accepted prefix (C identifiers stay well under compilers' and linkers' limits)
MAX_PREFIX = 64

#: warning and language flags the generated code is guaranteed to compile with
CFLAGS: tuple[str, ...] = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")

#: suffixes of the exported functions, in the order they appear in the files
FUNCTIONS: tuple[str, ...] = ("fk", "fk_eta", "position_residual", "jacobian", "rc", "drc")

_C_KEYWORDS = frozenset(
    """auto break case char const continue default do double else enum extern float for goto
if inline int long register restrict return short signed sizeof static struct switch typedef union unsigned
void volatile while _Bool _Complex _Imaginary""".split()
)


class ParameterFileError(ValueError):
    """A parameters.csv file does not fit the model; the message names the file and the fix."""


# ---------------------------------------------------------------------------
# names


def sanitize_identifier(text: str) -> str:
    """Turn ``text`` into a C identifier CasADi accepts as a function-name prefix.

    Non-alphanumeric characters become ``_``, runs of ``_`` collapse, leading
    and trailing ``_`` are dropped and a name not starting with a letter gets
    ``robot_`` in front (``"7dof arm" → "robot_7dof_arm"``).

    Parameters
    ----------
    text : str

    Returns
    -------
    str
    """
    s = re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")
    s = re.sub(r"_+", "_", s)
    if not s:
        return "robot"
    if not s[0].isalpha():
        s = "robot_" + s
    return s


def default_prefix(model_path: str | os.PathLike) -> str:
    """Default prefix: the model file's parent folder name, sanitised (``problems/puma560/model.txt → puma560``)."""
    parent = Path(model_path).resolve().parent.name
    return sanitize_identifier(parent)


def check_prefix(prefix: str) -> str:
    """Validate a user-given prefix; return it unchanged.

    Raises
    ------
    ValueError
        If it is not a C identifier CasADi accepts (letters, digits and single
        underscores, starting with a letter, not ending with ``_``).
    """
    if not isinstance(prefix, str) or len(prefix) > MAX_PREFIX:
        raise ValueError(
            f"--prefix is too long ({len(str(prefix))} characters; at most {MAX_PREFIX}): "
            "use a short C identifier such as 'puma560'"
        )
    if (
        not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", prefix or "")
        or "__" in prefix
        or prefix.endswith("_")
        or not ca.Function.check_name(prefix)
    ):
        raise ValueError(
            f"--prefix {prefix[:40]!r} is not a usable C identifier: use letters, digits and single "
            f"underscores, starting with a letter and not ending with '_' "
            f"(e.g. {sanitize_identifier(prefix or 'robot')!r})"
        )
    return prefix


# ---------------------------------------------------------------------------
# parameters.csv


def estimate_column(header: Sequence[str], method: str | None, source: str = "<parameters>") -> str:
    """Pick the estimate column of a parameters.csv header.

    Parameters
    ----------
    header : sequence of str
        Column names (compared case-insensitively, surrounding blanks ignored).
    method : str or None
        ``two-step`` selects ``estimate_two-step`` (``estimate_two-step`` and
        ``estimate`` are accepted verbatim too). ``None``: ``estimate`` if
        present, else the only ``estimate_*`` column (several: an error listing them).
    source : str
        File name for messages.

    Returns
    -------
    str
        The column name as spelled in ``header``.

    Raises
    ------
    ParameterFileError
        Naming the file and the available estimate columns.
    """
    cols = {h.strip().lower(): h for h in header}
    available = [h for k, h in cols.items() if k == "estimate" or k.startswith("estimate_")]
    methods = [h.strip()[len("estimate_") :] for h in available if h.strip().lower().startswith("estimate_")]
    avail_txt = (
        f"available estimate columns: {', '.join(available)}"
        if available
        else f"it has no estimate column (columns: {', '.join(h.strip() for h in header)})"
    )
    if method is not None:
        m = method.strip().lower()
        for key in (m, f"estimate_{m}"):
            if key in cols and (key == "estimate" or key.startswith("estimate_")):
                return cols[key]
        hint = f"; use --method {' or --method '.join(methods)}" if methods else ""
        raise ParameterFileError(
            f"{source}: no estimate column for method {method!r} (looked for 'estimate_{m}'); {avail_txt}{hint}"
        )
    if "estimate" in cols:
        return cols["estimate"]
    if len(available) == 1:
        return available[0]
    if available:
        raise ParameterFileError(
            f"{source}: holds several methods ({', '.join(methods)}); choose one with --method; {avail_txt}"
        )
    raise ParameterFileError(
        f"{source}: {avail_txt}; expected 'estimate' or 'estimate_<method>' as written by 'casadical calibrate'"
    )


def _read_rows(path: str | os.PathLike) -> tuple[str, list[list[str]]]:
    """(file name, non-blank CSV rows) of a parameters.csv or of the one in a folder."""
    path = Path(path)
    if path.is_dir():
        path = path / "parameters.csv"
    src = str(path)
    if not path.exists():
        raise ParameterFileError(
            f"{src}: parameters file not found (write one with 'casadical calibrate' or omit --params)"
        )
    from .outputs import MAX_TEXT_BYTES

    text = read_text_file(path, "parameters file", ParameterFileError, MAX_TEXT_BYTES)
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if not rows:
        raise ParameterFileError(
            f"{src}: the file is empty; expected a header row "
            "'method,variant,name,kind,axis,unit,status,nominal,estimate,change,std_error' "
            "and one row per method and parameter"
        )
    return src, rows


def _method_labels(rows: list[list[str]], index: dict[str, int]) -> list[str]:
    """Per data row, ``method`` or ``method:variant`` of a long parameters.csv."""
    jm, jv = index["method"], index.get("variant")
    out = []
    for r in rows[1:]:
        m = r[jm].strip() if jm < len(r) else ""
        v = r[jv].strip() if jv is not None and jv < len(r) else ""
        out.append(f"{m}:{v}" if v else m)
    return out


def parameter_methods(path: str | os.PathLike) -> list[str]:
    """The methods (``method`` or ``method:variant``) a parameters.csv holds, in file order."""
    src, rows = _read_rows(path)
    index = {h.strip().lower(): j for j, h in enumerate(rows[0])}
    if "method" in index:
        return list(dict.fromkeys(_method_labels(rows, index)))
    return [
        h.strip()[len("estimate_") :] if h.strip().lower().startswith("estimate_") else "estimate"
        for h in rows[0]
        if h.strip().lower() == "estimate" or h.strip().lower().startswith("estimate_")
    ]


def _select_method(src: str, rows: list[list[str]], index: dict[str, int], method: str | None) -> list[list[str]]:
    """The header and the rows of one method of a long parameters.csv."""
    labels = _method_labels(rows, index)
    avail = list(dict.fromkeys(labels))
    if method is None:
        if len(avail) == 1:
            return [rows[0]] + rows[1:]
        raise ParameterFileError(
            f"{src}: holds several methods ({', '.join(avail)}); choose one with --method (e.g. --method {avail[0]})"
        )
    want = method.strip()
    if want not in avail:
        same_base = [a for a in avail if a.split(":")[0] == want]
        if len(same_base) != 1:
            raise ParameterFileError(
                f"{src}: no rows for method {method!r}; the file holds "
                f"{', '.join(avail)}; use --method with one of them"
            )
        want = same_base[0]
    return [rows[0]] + [r for r, lab in zip(rows[1:], labels) if lab == want]


def _check_plausible(v: float, kind: str, where: str, error: type[Exception]) -> None:
    """The model parser's plausibility limit (|value| ≤ 1e6 mm, 1e4 deg) for an identified value in file units."""
    from .model import MAX_ABS_VALUE

    limit = MAX_ABS_VALUE[kind]
    if abs(v) > limit:
        unit = "deg" if kind == "R" else "mm"
        raise error(
            f"{where}: {v:g} {unit} is not a plausible estimate (|value| > {limit:g} {unit}, "
            "in degrees and millimetres); use the estimates of a converged calibration"
        )


def check_eta(model: RobotModel, eta) -> np.ndarray:
    """``eta`` (internal units) as a float array of the model's length, finite and plausible; else ValueError."""
    try:
        a = np.asarray(eta, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"eta must be {model.n_params} numbers (rad, mm), got {type(eta).__name__}") from None
    if a.ndim != 1 or a.size != model.n_params:
        raise ValueError(
            f"eta must have shape ({model.n_params},) for {model.source} "
            f"(one value per identified parameter, rad and mm), got shape {a.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"eta[{bad[0]}] ({model.names[bad[0]]}) is not finite: {a[bad[0]]}")
    for name, e, v in zip(model.names, model.parameters, model.eta_to_file_units(a)):
        _check_plausible(float(v), e.kind, f"eta ({name})", ValueError)
    return a


def read_parameters_csv(
    path: str | os.PathLike, model: RobotModel | None = None, method: str | None = None
) -> np.ndarray | dict[str, float]:
    """Read identified parameters from a ``parameters.csv`` written by ``casadical calibrate``.

    Parameters
    ----------
    path : path-like
        The CSV (or a folder holding ``parameters.csv``). Long format: columns
        ``method, variant, name, kind, axis, unit, status, nominal, estimate,
        change, std_error``, one row per method and parameter, values in file
        units (deg for rotations, mm for translations). The older wide format
        (one ``estimate_<method>`` column per method) is read too.
    model : RobotModel, optional
        Its :attr:`~RobotModel.names` must be exactly the file's names.
    method : str, optional
        ``method`` or ``method:variant`` to read. Not needed when the file
        holds one method; with several and none given the error lists them.

    Returns
    -------
    ndarray (N,) or dict
        With ``model``: eta in internal units (rad, mm), in model order.
        Without: parameter name → estimate in file units (deg, mm), file order.

    Raises
    ------
    ParameterFileError
        For a missing/empty file, missing columns, an unknown or ambiguous
        method, duplicate, missing or extra names, units that contradict the
        model and non-numeric or non-finite values; the message names the
        file, row and column.
    """
    src, rows = _read_rows(path)
    header = [h.strip() for h in rows[0]]
    index = {h.lower(): j for j, h in enumerate(header)}
    if "name" not in index:
        raise ParameterFileError(f"{src}: row 1: missing column 'name' (header is {header})")
    line = list(range(1, len(rows) + 1))
    if "method" in index:
        chosen = _select_method(src, rows, index, method)
        keep = set(map(id, chosen))
        line = [1] + [i for i, r in enumerate(rows[1:], start=2) if id(r) in keep]
        rows = chosen
        if "estimate" not in index:
            raise ParameterFileError(f"{src}: row 1: missing column 'estimate' (header is {header})")
        col = header[index["estimate"]]
    else:
        col = estimate_column(header, method, src)
    jv, jn = index[col.strip().lower()], index["name"]
    ju = index.get("unit")
    expected_unit = {e.name: e.unit for e in model.parameters} if model is not None else {}
    kind_of = {e.name: e.kind for e in model.parameters} if model is not None else {}
    values: dict[str, float] = {}
    nominal: dict[str, tuple[int, float]] = {}
    jnom = index.get("nominal")
    first_row: dict[str, int] = {}
    for i, row in zip(line[1:], rows[1:]):
        if len(row) <= max(jv, jn):
            raise ParameterFileError(f"{src}: row {i}: has {len(row)} cells, the header has {len(header)}")
        name = row[jn].strip()
        if name in first_row:
            raise ParameterFileError(
                f"{src}: row {i}: parameter {name!r} appears twice (rows {first_row[name]} and {i}); keep one"
            )
        first_row[name] = i
        if ju is not None and ju < len(row) and name in expected_unit:
            unit = row[ju].strip().lower()
            if unit and unit != expected_unit[name]:
                raise ParameterFileError(
                    f"{src}: row {i}, column 'unit': {name} is in {row[ju].strip()!r} but "
                    f"the model expects {expected_unit[name]!r} (deg for rotations, "
                    "mm for translations); convert the values"
                )
        where = f"{src}: row {i}, column {col!r}"
        values[name] = v = cell_float(row[jv].strip(), where, ParameterFileError)
        if name in kind_of:
            _check_plausible(v, kind_of[name], where, ParameterFileError)
        if jnom is not None and jnom < len(row):
            with contextlib.suppress(ValueError):
                nominal[name] = (i, float(row[jnom]))
    if model is None:
        return values
    ren = dict(zip(values, model.resolve_names(list(values))))  # old (v1) names are aliases
    values, nominal = {ren[k]: v for k, v in values.items()}, {ren[k]: v for k, v in nominal.items()}
    _check_names(src, model, values)
    _check_nominal(src, model, nominal, values)
    return model.eta_from_file_units([values[n] for n in model.names])


def _check_names(src: str, model: RobotModel, values: dict[str, float]) -> None:
    """The file's names must be exactly the model's identified parameters."""
    known = set(model.names)
    missing = [n for n in model.names if n not in values]
    extra = [n for n in values if n not in known]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing parameter(s) {missing}")
        if extra:
            parts.append(f"name(s) not identified parameters of the model {extra}")
        raise ParameterFileError(
            f"{src}: does not match the model {model.source}: {'; '.join(parts)}. "
            "The names must be exactly the model's identified parameters "
            "(see 'casadical info MODEL'); use the parameters.csv calibrated with this model"
        )


def _check_nominal(src: str, model: RobotModel, nominal: dict, values: dict) -> None:
    """The file's ``nominal`` column must be this model's values (or the model is the calibrated one).

    A parameters.csv calibrated on another robot of the same structure would
    otherwise bake that robot's geometry into the C code silently.
    """
    if not nominal:
        return
    file_vals = dict(zip(model.names, model.eta_to_file_units(model.eta_nominal)))

    def close(a: float, b: float) -> bool:
        return abs(a - b) <= 1e-6 * max(1.0, abs(a), abs(b))

    bad = [
        (n, row, v, file_vals[n])
        for n, (row, v) in nominal.items()
        if n in file_vals and not close(v, file_vals[n]) and not close(values[n], file_vals[n])
    ]
    if bad:
        shown = "; ".join(f"{n} (row {row}): {v:g} in the file, {m:g} in the model" for n, row, v, m in bad[:4])
        raise ParameterFileError(
            f"{src}: column 'nominal' does not match the model {model.source} for "
            f"{len(bad)} parameter(s): {shown}{' ...' if len(bad) > 4 else ''}. The file "
            "was calibrated from another model (another robot?); use the parameters.csv "
            "calibrated with this model"
        )


# ---------------------------------------------------------------------------
# CasADi Functions


def codegen_functions(
    model: RobotModel, eta: Sequence[float] | None, prefix: str, kin: Kinematics | None = None
) -> dict[str, ca.Function]:
    """The Functions :func:`export_c` generates, named ``<prefix>_<suffix>``.

    Parameters
    ----------
    model : RobotModel
    eta : array-like (N,) or None
        Parameters baked into ``<prefix>_fk`` (internal units); nominal if None.
    prefix : str
        C identifier prefix.
    kin : Kinematics, optional
        Reused if given.
    inputs : sequence of path-like
        Input files; an ``out_dir`` containing one is refused.

    The three files are written as one set (:class:`casadical.outputs.OutputSet`):
    an error leaves an earlier export untouched.

    Returns
    -------
    dict
        Suffix (see :data:`FUNCTIONS`) → :class:`casadi.Function` with dense outputs:
        ``fk(q) → T``, ``fk_eta(q, eta) → T``,
        ``position_residual(eta, q, p_measured) → e = p_measured − p``,
        ``jacobian(eta, q) → J = ∂p/∂eta``, ``rc(r, q) → (R, c)``,
        ``drc(r, t, q) → dp_dr``.
    """
    kin = kin or Kinematics(model)
    eta_num = model.eta_nominal if eta is None else np.asarray(eta, dtype=float).ravel()
    if eta_num.size != model.n_params:
        raise ValueError(f"eta has {eta_num.size} entries, the model {model.source} has {model.n_params} parameters")
    n, N, NR, NT = model.n_joints, model.n_params, model.n_rot, model.n_trans
    q = ca.SX.sym("q", n)
    e = ca.SX.sym("eta", N)
    r = ca.SX.sym("r", NR)
    t = ca.SX.sym("t", NT)
    pm = ca.SX.sym("p_measured", 3)
    d = ca.densify
    R, c = kin.rc(r, q)
    _, J = kin.position_jacobian(q, e)
    specs = {
        "fk": ([q], [d(kin.fk(q, ca.DM(eta_num)))], ["q"], ["T"]),
        "fk_eta": ([q, e], [d(kin.fk(q, e))], ["q", "eta"], ["T"]),
        "position_residual": ([e, q, pm], [d(pm - kin.position(q, e))], ["eta", "q", "p_measured"], ["e"]),
        "jacobian": ([e, q], [d(J)], ["eta", "q"], ["J"]),
        "rc": ([r, q], [d(R), d(c)], ["r", "q"], ["R", "c"]),
        "drc": ([r, t, q], [d(kin.drc(r, t, q))], ["r", "t", "q"], ["dp_dr"]),
    }
    return {k: ca.Function(f"{prefix}_{k}", *specs[k]) for k in FUNCTIONS}


# ---------------------------------------------------------------------------
# C post-processing

_FUNC_DEF = re.compile(r"^(?![#\s])[A-Za-z_][\w \t\*]*?\b([A-Za-z_]\w*)\s*\(([^()]*)\)\s*\{", re.M)


def _skip_to_matching_brace(src: str, start: int) -> int:
    """Index just past the ``}`` matching the ``{`` at ``start`` (skips comments and literals)."""
    depth, i, n = 0, start, len(src)
    while i < n:
        ch = src[i]
        if src.startswith("/*", i):
            i = src.index("*/", i + 2) + 2
            continue
        if src.startswith("//", i):
            i = src.find("\n", i)
            i = n if i < 0 else i
            continue
        if ch in "\"'":
            j = i + 1
            while src[j] != ch:
                j += 2 if src[j] == "\\" else 1
            i = j + 1
            continue
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                return i + 1
        i += 1
    raise ValueError("unbalanced braces in generated C code")


def mark_unused_parameters(src: str) -> str:
    """Insert ``(void)p;`` for every parameter ``p`` a function body does not use.

    Makes CasADi's generated code compile with ``-Wextra -Werror``
    (``-Wunused-parameter``) without weakening the flags.
    """
    out = []
    pos = 0
    for m in _FUNC_DEF.finditer(src):
        if m.start() < pos or m.group(1) in _C_KEYWORDS:
            continue
        brace = m.end() - 1
        end = _skip_to_matching_brace(src, brace)
        body = src[brace + 1 : end - 1]
        params = []
        for p in m.group(2).split(","):
            p = p.strip()
            if not p or p == "void":
                continue
            name = re.findall(r"[A-Za-z_]\w*", p)[-1]
            params.append(name)
        unused = [p for p in params if not re.search(rf"\b{re.escape(p)}\b", body)]
        out.append(src[pos : brace + 1])
        if unused:
            sep = " " if "\n" not in body else "\n  "
            out.append(sep + " ".join(f"(void){p};" for p in unused))
        out.append(body + "}")
        pos = end
    out.append(src[pos:])
    return "".join(out)


# ---------------------------------------------------------------------------
# compile helpers


def compile_command(
    sources: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    shared: bool = False,
    extra: Sequence[str] = (),
    cc: str = "gcc",
) -> list[str]:
    """The gcc command line used for generated code (:data:`CFLAGS`, ``-lm`` last).

    Parameters
    ----------
    sources : sequence of path-like
    output : path-like
    shared : bool
        Build a shared library (``-fPIC -shared``) instead of a program.
    extra : sequence of str
        Further flags placed before the sources (e.g. ``-D_POSIX_C_SOURCE=199309L``).
    cc : str
        Compiler executable.

    Returns
    -------
    list of str
    """
    cmd = [cc, *CFLAGS]
    if shared:
        cmd += ["-fPIC", "-shared"]
    cmd += list(extra)
    cmd += ["-o", str(output), *(str(s) for s in sources), "-lm"]
    return cmd


def build_c(
    sources: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    shared: bool = False,
    extra: Sequence[str] = (),
    cc: str | None = None,
    cwd: str | os.PathLike | None = None,
) -> Path:
    """Run :func:`compile_command`; return the output path.

    ``cc`` defaults to the compiler the kernels use (:func:`casadical.compile.compiler`:
    ``$CC``, else ``gcc``, ``cc`` or ``clang``).

    Raises
    ------
    RuntimeError
        With the command and the compiler's messages if it fails.
    FileNotFoundError
        If the compiler is not installed.
    """
    if cc is None:
        from .compile import compiler

        cc = compiler() or "gcc"  # none found: gcc's FileNotFoundError names what is missing
    cmd = compile_command(sources, output, shared, extra, cc)
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if res.returncode != 0:
        raise RuntimeError(f"compilation failed ({shlex.join(cmd)}):\n{res.stderr}{res.stdout}")
    out = Path(output)
    return out if out.is_absolute() or cwd is None else Path(cwd) / out


# ---------------------------------------------------------------------------
# export


def build_commands(prefix: str) -> dict[str, str]:
    """Shell commands that build the exported files, to run in the output folder.

    Returns
    -------
    dict
        ``'shared'``: ``libNAME.so`` from ``NAME.c``; ``'example'``: the
        ``NAME_example`` program from ``NAME_example.c`` and ``NAME.c``.
    """
    return {
        "shared": shlex.join(compile_command([f"{prefix}.c"], f"lib{prefix}.so", shared=True)),
        "example": shlex.join(compile_command([f"{prefix}_example.c", f"{prefix}.c"], f"{prefix}_example")),
    }


def _fmt(v: float) -> str:
    return repr(float(v))


def _header_comment(
    model: RobotModel,
    eta: np.ndarray,
    prefix: str,
    params_source: str,
    commands: dict[str, str],
    model_source: str | None = None,
) -> str:
    n, N, NR, NT = model.n_joints, model.n_params, model.n_rot, model.n_trans
    joints = ", ".join(
        f"q{j + 1} ({'revolute, rad' if e.kind == 'R' else 'prismatic, mm'})" for j, e in enumerate(model.joints)
    )
    P = prefix
    lines = [
        f"{P}.h: calibrated kinematics of {model_source or c_comment_text(model.source)}",
        "",
        "Generated by casadical export-c (CasADi CodeGenerator); the code depends only on libm.",
        f"Parameters baked into {P}_fk: {params_source}",
        "",
        "Build:",
        f"  shared library:  {commands['shared']}",
        f"  example program: {commands['example']}",
        "",
        "UNITS: every input and output is in internal units: angles in radians, lengths in",
        "millimetres (joint angles in RADIANS, not degrees; prismatic joints in mm).",
        "STORAGE: all arguments are dense; matrices are column-major, M[i + rows*j] = M(i, j);",
        "T is the 4x4 homogeneous tool pose: T[0..2 + 4*j] is column j of the rotation,",
        "T[12], T[13], T[14] the position x, y, z in mm.",
        "",
        f"Joints (n = {n}): {joints}.",
        f"eta (N = {N}): the identified parameters in chain order, the order of parameters.csv",
        f"and of 'casadical info'; r = the N_R = {NR} rotations (rad), t = the N_T = {NT} translations (mm):",
        "",
        "  eta  name          kind  slot   value baked into _fk (internal)   (file units)",
    ]
    r_slot = {int(i): k for k, i in enumerate(model.rot_index)}
    t_slot = {int(i): k for k, i in enumerate(model.trans_index)}
    for i, e in enumerate(model.parameters):
        slot = f"r[{r_slot[i]}]" if e.kind == "R" else f"t[{t_slot[i]}]"
        unit = "rad" if e.kind == "R" else "mm"
        file_v = math.degrees(eta[i]) if e.kind == "R" else eta[i]
        lines.append(
            f"  {i:3d}  {c_comment_text(e.name, 40):<12}  {'rot' if e.kind == 'R' else 'tr':<4}  {slot:<5}  "
            f"{_fmt(eta[i]):>24} {unit:<3}   ({file_v:.9g} {e.unit})"
        )
    lines += [
        "",
        "Functions (CasADi calling convention, return 0 on success):",
        "  int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);",
        "with arg[k] pointing at input k, res[k] at output k (NULL: not computed), work arrays of",
        "f_SZ_IW and f_SZ_W elements (see the macros below; pass mem = 0).",
        "",
        f"  {P}_fk(q[{n}]) -> T[4x4]                    calibrated forward solution (eta baked in)",
        f"  {P}_fk_eta(q[{n}], eta[{N}]) -> T[4x4]          forward solution for any eta",
        f"  {P}_position_residual(eta[{N}], q[{n}], p_measured[3]) -> e[3]",
        "        e = p_measured - p_model(q, eta)   (measured minus model, mm)",
        f"  {P}_jacobian(eta[{N}], q[{n}]) -> J[3x{N}]        J = d p_model / d eta",
        "        (so d e / d eta = -J)",
        f"  {P}_rc(r[{NR}], q[{n}]) -> R[3x{NT}], c[3]          p_model = R t + c  (eq. 4.1-4.2)",
        f"  {P}_drc(r[{NR}], t[{NT}], q[{n}]) -> dp_dr[3x{NR}]    d (R t + c) / d r",
        "",
        "Example:",
        f"  double q[{n}] = {{0}}, T[16];",
        f"  const casadi_real* arg[{P}_fk_SZ_ARG]; casadi_real* res[{P}_fk_SZ_RES];",
        f"  casadi_int iw[{P}_fk_SZ_IW + 1]; casadi_real w[{P}_fk_SZ_W + 1];",
        "  arg[0] = q; res[0] = T;",
        f"  if ({P}_fk(arg, res, iw, w, 0) != 0) return 1;",
        "  then the tool position is T[12], T[13], T[14] (mm) and the rotation R(i,j) = T[i + 4*j].",
    ]
    return "/*\n" + "\n".join((" * " + s).rstrip() for s in lines) + "\n */\n"


_EXAMPLE_C = r"""/*
 * @P@_example.c: calibrated forward solutions of @SOURCE@
 * for the joint values in a CSV file, using @P@_fk from @P@.c.
 *
 * Build:  @BUILD@
 * Usage:  ./@P@_example joints.csv      (or '-' to read standard input)
 *
 * Input:  a CSV with a header row holding the columns q1..q@N@ (any case, any order;
 *         other columns are ignored, a 'pose' column labels the rows).
 *         Joint values in DEGREES for revolute joints, mm for prismatic joints:
 *         @JOINTS@
 *         Plain comma-separated values, no quoted fields.
 * Output: CSV on standard output, one line per pose:
 *         pose,x_mm,y_mm,z_mm,r11,r12,r13,r21,r22,r23,r31,r32,r33
 *         (tool position in mm and the row-major tool rotation).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <ctype.h>
#include <math.h>

#include "@P@.h"

#define N_JOINTS @N@
#define MAX_LINE 65536
#define MAX_FIELDS 4096

static const int joint_is_revolute[N_JOINTS] = {@REVOLUTE@};
static const double DEG_TO_RAD = 3.14159265358979323846 / 180.0;

/* strip blanks (and the CR of CRLF files) at both ends, in place */
static char *trim(char *s) {
  char *end;
  while (*s && isspace((unsigned char)*s)) s++;
  end = s + strlen(s);
  while (end > s && isspace((unsigned char)end[-1])) *--end = '\0';
  return s;
}

/* case-insensitive string equality */
static int same_name(const char *a, const char *b) {
  while (*a && *b) {
    if (tolower((unsigned char)*a) != tolower((unsigned char)*b)) return 0;
    a++;
    b++;
  }
  return *a == *b;
}

/* split a line at commas in place; returns the number of fields */
static int split(char *line, char **fields, int max_fields) {
  int n = 0;
  char *p = line;
  for (;;) {
    char *comma = strchr(p, ',');
    if (n == max_fields) return -1;
    if (comma) *comma = '\0';
    fields[n++] = trim(p);
    if (!comma) break;
    p = comma + 1;
  }
  return n;
}

static int blank(const char *s) {
  while (*s) {
    if (!isspace((unsigned char)*s)) return 0;
    s++;
  }
  return 1;
}

int main(int argc, char **argv) {
  static char line[MAX_LINE];
  static char *fields[MAX_FIELDS];
  int qcol[N_JOINTS], pose_col = -1, n_header, nf, j, lineno = 0, n_poses = 0;
  double q[N_JOINTS], T[16];
  const casadi_real *arg[@P@_fk_SZ_ARG];
  casadi_real *res[@P@_fk_SZ_RES];
  casadi_int iw[@P@_fk_SZ_IW + 1];
  casadi_real w[@P@_fk_SZ_W + 1];
  FILE *in;
  const char *path;

  if (argc != 2) {
    fprintf(stderr, "usage: %s JOINTS.csv   (columns q1..q%d in deg/mm; '-' reads stdin)\n",
            argv[0], N_JOINTS);
    return 2;
  }
  path = argv[1];
  in = strcmp(path, "-") == 0 ? stdin : fopen(path, "r");
  if (!in) {
    fprintf(stderr, "%s: cannot open the file\n", path);
    return 1;
  }

  /* header row: locate q1..qn and pose */
  do {
    if (!fgets(line, sizeof line, in)) {
      fprintf(stderr, "%s: empty file; expected a header row with q1..q%d\n", path, N_JOINTS);
      return 1;
    }
    lineno++;
  } while (blank(line));
  n_header = split(line, fields, MAX_FIELDS);
  if (n_header < 0) {
    fprintf(stderr, "%s: row 1: more than %d columns\n", path, MAX_FIELDS);
    return 1;
  }
  for (j = 0; j < N_JOINTS; j++) {
    char want[32];
    int k;
    sprintf(want, "q%d", j + 1);
    qcol[j] = -1;
    for (k = 0; k < n_header; k++) {
      if (same_name(fields[k], want)) qcol[j] = k;
    }
    if (qcol[j] < 0) {
      fprintf(stderr, "%s: row 1: missing joint column %s (the robot has %d joints q1..q%d)\n",
              path, want, N_JOINTS, N_JOINTS);
      return 1;
    }
  }
  for (j = 0; j < n_header; j++) {
    if (same_name(fields[j], "pose")) pose_col = j;
  }

  arg[0] = q;
  res[0] = T;
  printf("pose,x_mm,y_mm,z_mm,r11,r12,r13,r21,r22,r23,r31,r32,r33\n");
  while (fgets(line, sizeof line, in)) {
    int r, c;
    lineno++;
    if (strchr(line, '\n') == NULL && !feof(in)) {
      fprintf(stderr, "%s: row %d: longer than %d characters\n", path, lineno, MAX_LINE - 2);
      return 1;
    }
    if (blank(line)) continue;
    nf = split(line, fields, MAX_FIELDS);
    if (nf < n_header) {
      fprintf(stderr, "%s: row %d: has %d cells, the header has %d\n", path, lineno, nf, n_header);
      return 1;
    }
    for (j = 0; j < N_JOINTS; j++) {
      char *end;
      const char *cell = fields[qcol[j]];
      double v = strtod(cell, &end);
      if (end == cell || *end != '\0' || v != v || v - v != 0.0) {
        fprintf(stderr, "%s: row %d, column q%d: '%s' is not a finite number\n", path, lineno, j + 1, cell);
        return 1;
      }
      q[j] = joint_is_revolute[j] ? v * DEG_TO_RAD : v;
    }
    if (@P@_fk(arg, res, iw, w, 0) != 0) {
      fprintf(stderr, "%s: row %d: @P@_fk failed\n", path, lineno);
      return 1;
    }
    n_poses++;
    if (pose_col >= 0) {
      printf("%s", fields[pose_col]);
    } else {
      printf("%d", n_poses);
    }
    printf(",%.9f,%.9f,%.9f", T[12], T[13], T[14]);
    for (r = 0; r < 3; r++) {
      for (c = 0; c < 3; c++) printf(",%.12f", T[r + 4 * c]);
    }
    printf("\n");
  }
  if (in != stdin) fclose(in);
  return 0;
}
"""


def _example_source(model: RobotModel, prefix: str, build: str) -> str:
    joints = ", ".join(f"q{j + 1} {'deg' if e.kind == 'R' else 'mm'}" for j, e in enumerate(model.joints))
    rev = ", ".join("1" if e.kind == "R" else "0" for e in model.joints)
    src = _EXAMPLE_C
    for key, val in (
        ("@P@", prefix),
        ("@SOURCE@", c_comment_text(model.source)),
        ("@BUILD@", build),
        ("@N@", str(model.n_joints)),
        ("@JOINTS@", joints),
        ("@REVOLUTE@", rev),
    ):
        src = src.replace(key, val)
    return src


def export_c(
    model: RobotModel,
    eta: Sequence[float] | None,
    out_dir: str | os.PathLike,
    prefix: str,
    params_source: str | None = None,
    kin: Kinematics | None = None,
    inputs: Sequence[str | os.PathLike] = (),
) -> dict[str, Path]:
    """Generate ``NAME.c``, ``NAME.h`` and ``NAME_example.c`` in ``out_dir``.

    Parameters
    ----------
    model : RobotModel
    eta : array-like (N,) or None
        Identified parameters in internal units (rad, mm) baked into
        ``NAME_fk``; the model's nominal values if None.
    out_dir : path-like
        Created if needed.
    prefix : str
        ``NAME``: file names and the prefix of every C symbol.
    params_source : str, optional
        Where ``eta`` came from, for the header comment.
    kin : Kinematics, optional
        Reused if given.

    Returns
    -------
    dict
        ``{'c': path, 'h': path, 'example': path}``. The compile commands
        (to run inside ``out_dir``) are :func:`build_commands`.
    """
    from .outputs import OutputSet

    check_prefix(prefix)
    eta_num = model.eta_nominal if eta is None else check_eta(model, eta)
    funcs = codegen_functions(model, eta_num, prefix, kin)
    cg = ca.CodeGenerator(
        prefix,
        {
            "with_header": True,
            "casadi_real": "double",
            "casadi_int": "long long int",
            "with_export": True,
            "verbose": True,
        },
    )
    for k in FUNCTIONS:
        cg.add(funcs[k])
    commands = build_commands(prefix)
    # user-controlled text (file names, the params source) only ever enters comments, escaped
    source = c_comment_text(params_source or "the nominal values of the model file")
    model_src = c_comment_text(model.source)
    doc = _header_comment(model, eta_num, prefix, source, commands, model_src)
    names = {"c": f"{prefix}.c", "h": f"{prefix}.h", "example": f"{prefix}_example.c"}
    with OutputSet(out_dir, command="export-c", inputs=inputs) as o:
        c_path, h_path, ex_path = (o.path(names[k]) for k in ("c", "h", "example"))
        cg.generate(str(o.tmp) + os.sep)
        c_src = mark_unused_parameters(c_path.read_text())
        c_path.write_text(
            f"/* {prefix}.c: generated by casadical export-c for {model_src};\n"
            f" * see {prefix}.h for the functions, units and build commands. */\n" + c_src
        )
        h_path.write_text(_header_source(model, prefix, doc, h_path.read_text()))
        ex_path.write_text(_example_source(model, prefix, commands["example"]))
    out = Path(out_dir)
    return {k: out / v for k, v in names.items()}


def _header_source(model: RobotModel, prefix: str, doc: str, h_src: str) -> str:
    guard = f"{prefix.upper()}_H_INCLUDED"
    sizes = (
        f"/* sizes */\n#define {prefix}_N_JOINTS {model.n_joints}\n#define {prefix}_N_ETA {model.n_params}\n"
        f"#define {prefix}_N_R {model.n_rot}\n#define {prefix}_N_T {model.n_trans}\n\n"
    )
    marker = '#ifdef __cplusplus\nextern "C" {\n#endif\n'
    if marker in h_src:
        h_src = h_src.replace(marker, marker + "\n" + sizes, 1)
    else:  # pragma: no cover - CasADi layout changed
        h_src = sizes + h_src
    # strict -std=c99 <math.h> has no M_PI; callers converting degrees need it
    pi = "#ifndef M_PI\n#define M_PI 3.14159265358979323846 /* not defined by <math.h> under -std=c99 */\n#endif\n\n"
    return doc + f"#ifndef {guard}\n#define {guard}\n\n" + pi + h_src + f"\n#endif /* {guard} */\n"


#: characters user-controlled text may keep inside a generated C comment (no '*', '\\', quotes, newlines)
_COMMENT_UNSAFE = re.compile(r"[^A-Za-z0-9 ._,:;=+()\[\]#@%~/-]")


def c_comment_text(text: str, limit: int = 160) -> str:
    """User-controlled ``text`` made safe for a ``/* ... */`` comment of generated C.

    Every character outside a small safe set (ASCII letters, digits, space
    and ``._,:;=+()[]#@%~/-``) becomes ``?``. Without ``*`` neither ``*/`` nor
    ``/*`` can form, and without newlines or backslashes nothing can leave
    the comment line. Text longer than ``limit`` is cut.
    """
    t = _COMMENT_UNSAFE.sub("?", str(text))
    return t if len(t) <= limit else t[: limit - 5] + "[...]"

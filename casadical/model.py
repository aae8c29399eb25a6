"""Robot models as chains of elementary T matrices (Ives 1995, appendices A and B.1).

A model file holds, after optional comments, a line of six ``a``/``n`` flags
(availability of orientation x, y, z and of translation x, y, z measurements)
followed by two lines per T matrix::

    R, C, I, X      ! type (R|T), Constant|Active, Identify|Known, axis
    0.0             ! value: degrees for rotations, millimetres for translations

``!`` starts a comment (whole line or trailing); case and whitespace are free.

Internally every rotation is in radians and every length in millimetres.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = ["Element", "RobotModel", "ModelError", "parse_model", "load_model", "write_model", "format_model",
           "MAX_ABS_VALUE", "read_text_file", "echo", "cell_float"]

_KINDS = {"R": "rotation", "T": "translation"}
_MODES = {"C": "constant", "A": "active"}
_STATUS = {"I": "identify", "K": "known"}
_AXES = ("X", "Y", "Z")
#: largest plausible |value| in a model file: 1 km translations, 10⁴ degrees (a value beyond is a typo or a
#: unit mix-up, and would defeat the solvers' stopping tests)
MAX_ABS_VALUE = {"T": 1e6, "R": 1e4}


class ModelError(ValueError):
    """A model file (or model definition) is malformed.

    The message names the file and line and says how to fix it.
    """


@dataclass(frozen=True)
class Element:
    """One elementary T matrix of the chain.

    Attributes
    ----------
    kind : {'R', 'T'}
        Rotation about or translation along ``axis``.
    mode : {'C', 'A'}
        Constant, or active (a joint variable).
    status : {'I', 'K'}
        Identified (a parameter of eta) or known.
    axis : {'X', 'Y', 'Z'}
    value : float
        Value in file units: degrees for rotations, mm for translations.
        For an active element it is the joint offset written in the file
        (the thesis always writes 0) and is ignored by the kinematics.
    name : str
        Stable name: ``j3.rx``, ``tool.tz``, ``q2`` for joints.
    group : str
        ``j1`` .. ``jn`` or ``tool``.
    line : int
        Line of the type line in the source file (0 if built in code).
    """

    kind: str
    mode: str
    status: str
    axis: str
    value: float = 0.0
    name: str = ""
    group: str = ""
    line: int = 0

    @property
    def is_active(self) -> bool:
        return self.mode == "A"

    @property
    def is_identified(self) -> bool:
        return self.status == "I"

    @property
    def is_rotation(self) -> bool:
        return self.kind == "R"

    @property
    def unit(self) -> str:
        """Unit of :attr:`value` in files and CSVs (``deg`` or ``mm``)."""
        return "deg" if self.kind == "R" else "mm"

    @property
    def internal_value(self) -> float:
        """Value in internal units (rad or mm)."""
        return math.radians(self.value) if self.kind == "R" else float(self.value)

    @property
    def axis_index(self) -> int:
        return _AXES.index(self.axis)

    @property
    def role(self) -> str:
        """``joint``, ``identified`` or ``known``."""
        if self.is_active:
            return "joint"
        return "identified" if self.is_identified else "known"


@dataclass
class RobotModel:
    """A serial robot as an ordered chain of :class:`Element` s.

    Parameters
    ----------
    flags : sequence of 6 bool
        Measurement availability (orientation x, y, z; position x, y, z).
    elements : sequence of Element
        The chain from base to tool. Names are (re)assigned from the
        structure when the model is built.
    source : str
        File the model came from, for messages.
    """

    flags: tuple[bool, ...]
    elements: tuple[Element, ...]
    source: str = "<model>"
    _names_done: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        self.flags = tuple(bool(f) for f in self.flags)
        if len(self.flags) != 6:
            raise ModelError(f"{self.source}: expected 6 measurement flags, got {len(self.flags)}")
        self.elements = tuple(_assign_names(self.elements, self.source))

    # --- structure -------------------------------------------------------
    @property
    def joints(self) -> list[Element]:
        """Active elements (joints) in chain order."""
        return [e for e in self.elements if e.is_active]

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def n_revolute(self) -> int:
        return sum(1 for e in self.joints if e.kind == "R")

    @property
    def n_prismatic(self) -> int:
        return sum(1 for e in self.joints if e.kind == "T")

    @property
    def parameters(self) -> list[Element]:
        """Identified constant elements (the parameters eta) in chain order."""
        return [e for e in self.elements if e.is_identified and not e.is_active]

    @property
    def names(self) -> list[str]:
        """Names of eta in chain order (the order of every eta vector)."""
        return [e.name for e in self.parameters]

    @property
    def n_params(self) -> int:
        return len(self.parameters)

    @property
    def rot_index(self) -> np.ndarray:
        """Positions in eta of the rotational parameters r."""
        return np.array([i for i, e in enumerate(self.parameters) if e.kind == "R"], dtype=int)

    @property
    def trans_index(self) -> np.ndarray:
        """Positions in eta of the translational parameters t."""
        return np.array([i for i, e in enumerate(self.parameters) if e.kind == "T"], dtype=int)

    @property
    def n_rot(self) -> int:
        return len(self.rot_index)

    @property
    def n_trans(self) -> int:
        return len(self.trans_index)

    @property
    def has_orientation(self) -> bool:
        """True if the first line says orientation measurements are available."""
        return all(self.flags[:3])

    @property
    def thesis_count(self) -> int:
        """Maximum number of identifiable parameters, eq. 2.2 / 2.11."""
        return 4 * self.n_revolute + 2 * self.n_prismatic + (6 if self.has_orientation else 3)

    @property
    def tool_rotation_names(self) -> list[str]:
        """Identified rotations after the last joint (need orientation data)."""
        return [e.name for e in self.parameters if e.group == "tool" and e.kind == "R"]

    # --- values ----------------------------------------------------------
    @property
    def eta_nominal(self) -> np.ndarray:
        """eta in internal units (rad, mm) as written in the model."""
        return np.array([e.internal_value for e in self.parameters], dtype=float)

    def split(self, eta: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Split eta into (r, t)."""
        eta = np.asarray(eta, dtype=float).ravel()
        return eta[self.rot_index], eta[self.trans_index]

    def join(self, r: Sequence[float], t: Sequence[float]) -> np.ndarray:
        """Assemble eta from (r, t)."""
        eta = np.empty(self.n_params)
        eta[self.rot_index] = np.asarray(r, dtype=float).ravel()
        eta[self.trans_index] = np.asarray(t, dtype=float).ravel()
        return eta

    def eta_to_file_units(self, eta: Sequence[float]) -> np.ndarray:
        """rad → deg for the rotational entries of eta."""
        out = np.array(eta, dtype=float).ravel().copy()
        out[self.rot_index] = np.degrees(out[self.rot_index])
        return out

    def eta_from_file_units(self, values: Sequence[float]) -> np.ndarray:
        """deg → rad for the rotational entries."""
        out = np.array(values, dtype=float).ravel().copy()
        out[self.rot_index] = np.radians(out[self.rot_index])
        return out

    def joints_to_internal(self, q: np.ndarray) -> np.ndarray:
        """Joint values from file units (deg / mm) to internal (rad / mm).

        ``q`` has shape (M, n_joints) or (n_joints,).
        """
        q = np.array(q, dtype=float)
        for j, e in enumerate(self.joints):  # in place, column by column: no temporaries of q's size
            if e.kind == "R":
                np.radians(q[..., j], out=q[..., j])
        return q

    def with_parameters(self, eta: Sequence[float], source: str | None = None) -> "RobotModel":
        """A copy of the model with identified values replaced by ``eta`` (internal units)."""
        eta = np.asarray(eta, dtype=float).ravel()
        if eta.size != self.n_params:
            raise ValueError(f"eta has {eta.size} entries, model has {self.n_params} parameters")
        vals = iter(self.eta_to_file_units(eta))
        new = [replace(e, value=float(next(vals))) if (e.is_identified and not e.is_active) else e
               for e in self.elements]
        return RobotModel(self.flags, tuple(new), source or self.source)

    def with_known(self, names: Iterable[str]) -> "RobotModel":
        """A copy where the named identified parameters become known (fixed)."""
        names = set(names)
        unknown = names - set(self.names)
        if unknown:
            raise KeyError(f"not parameters of the model: {sorted(unknown)}")
        new = [replace(e, status="K") if e.name in names else e for e in self.elements]
        return RobotModel(self.flags, tuple(new), self.source)

    def parameter_table(self) -> list[dict]:
        """Rows describing every constant element (identified and known) and joint."""
        rows = []
        for e in self.elements:
            rows.append({
                "name": e.name, "group": e.group, "role": e.role,
                "kind": "rotation" if e.kind == "R" else "translation",
                "axis": e.axis.lower(), "unit": e.unit if not e.is_active else ("deg" if e.kind == "R" else "mm"),
                "value": e.value, "line": e.line,
            })
        return rows


# ---------------------------------------------------------------------------
# naming

def _assign_names(elements: Iterable[Element], source: str) -> list[Element]:
    elements = list(elements)
    n_active = sum(1 for e in elements if e.is_active)
    out: list[Element] = []
    joint = 1
    used: dict[str, int] = {}
    for e in elements:
        if e.is_active:
            name = f"q{joint}"
            group = f"j{joint}"
            joint += 1
        else:
            group = f"j{joint}" if joint <= n_active else "tool"
            base = f"{group}.{'r' if e.kind == 'R' else 't'}{e.axis.lower()}"
            if not e.is_identified:
                base = f"{group}.k{'r' if e.kind == 'R' else 't'}{e.axis.lower()}"
            count = used.get(base, 0) + 1
            used[base] = count
            name = base if count == 1 else f"{base}_{count}"
        out.append(replace(e, name=name, group=group))
    return out


# ---------------------------------------------------------------------------
# parsing

def _strip(line: str) -> str:
    return line.split("!", 1)[0].strip()


def parse_model(text: str, source: str = "<string>") -> RobotModel:
    """Parse a model in the appendix B.1 format.

    Parameters
    ----------
    text : str
        File contents.
    source : str
        Name used in error messages.

    Raises
    ------
    ModelError
        With file, line and the fix, for every malformed input.
    """
    text = text[1:] if text.startswith("\ufeff") else text  # byte-order mark of some editors
    lines = [(i + 1, _strip(raw)) for i, raw in enumerate(text.splitlines())]
    content = [(n, s) for n, s in lines if s]
    if not content:
        raise ModelError(f"{source}:{len(lines) or 1}: the file is empty (no flag line and no T matrices). "
                         "Start with a line of six a/n flags such as 'n,n,n,a,a,a'.")
    n0, first = content[0]
    toks = [t for t in re.split(r"[,\s]+", first.rstrip(".")) if t]
    if len(toks) != 6 or any(t.lower() not in ("a", "n") for t in toks):
        raise ModelError(f"{source}:{n0}: the first line must hold six a/n flags "
                         f"(orientation x,y,z then translation x,y,z), e.g. 'n,n,n,a,a,a'; got {echo(first)}")
    flags = tuple(t.lower() == "a" for t in toks)
    if not all(flags[3:]):
        raise ModelError(f"{source}:{n0}: translation measurements must be available "
                         f"(the last three flags must be 'a'); got {echo(first)}")
    if any(flags[:3]) and not all(flags[:3]):
        raise ModelError(f"{source}:{n0}: orientation flags must be all 'a' or all 'n' "
                         f"(partial orientation data is not supported); got {echo(first)}")

    body = content[1:]
    elements: list[Element] = []
    i = 0
    while i < len(body):
        ln, spec = body[i]
        parts = [p.strip().upper() for p in spec.split(",")]
        if len(parts) != 4:
            raise ModelError(f"{source}:{ln}: expected a T-matrix description 'type,C|A,I|K,axis' "
                             f"(e.g. 'r,c,i,x'), got {echo(spec)}")
        kind, mode, status, axis = parts
        if kind not in _KINDS:
            raise ModelError(f"{source}:{ln}: unknown T-matrix type {echo(parts[0])}: use R (rotation) or T (translation)")
        if mode not in _MODES:
            raise ModelError(f"{source}:{ln}: unknown flag {echo(parts[1])} in second field: use C (constant) or A (active joint)")
        if status not in _STATUS:
            raise ModelError(f"{source}:{ln}: unknown flag {echo(parts[2])} in third field: use I (identify) or K (known)")
        if axis not in _AXES:
            raise ModelError(f"{source}:{ln}: unknown axis {echo(parts[3])}: use X, Y or Z")
        if mode == "A" and status == "I":
            raise ModelError(f"{source}:{ln}: an active joint cannot be identified ({echo(spec)}); "
                             "joint values are measured: write it as K, e.g. 'r,a,k,z'")
        if i + 1 >= len(body):
            raise ModelError(f"{source}:{ln}: the T matrix {echo(spec)} has no value line after it; "
                             "add its value (degrees or mm) on the next line")
        vln, vtxt = body[i + 1]
        try:
            value = float(vtxt)
        except ValueError:
            hint = " (a value line seems to be missing before it)" if vtxt.count(",") == 3 else ""
            raise ModelError(f"{source}:{vln}: expected the numeric value of {echo(spec)} (line {ln}), "
                             f"got {echo(vtxt)}{hint}") from None
        if not math.isfinite(value):
            raise ModelError(f"{source}:{vln}: value {echo(vtxt)} is not finite")
        limit = MAX_ABS_VALUE[kind]
        if abs(value) > limit:
            unit = "degrees" if kind == "R" else "mm"
            raise ModelError(f"{source}:{vln}: {value:g} {unit} is not a plausible {_KINDS[kind]} "
                             f"(|value| > {limit:g} {unit}); model files are in degrees and millimetres")
        elements.append(Element(kind, mode, status, axis, value, line=ln))
        i += 2
    if not any(e.is_active for e in elements):
        raise ModelError(f"{source}:{content[-1][0]}: the model has no joints (end of file reached); "
                         "mark each joint's T matrix as active, e.g. 'r,a,k,z'")
    return RobotModel(flags, tuple(elements), source)


def read_text_file(path: str | os.PathLike, what: str, error=ValueError, max_bytes: int | None = None) -> str:
    """The UTF-8 text of a regular file (a byte-order mark is dropped); ``error`` names the file otherwise.

    Directories, FIFOs, devices and files over ``max_bytes`` (default
    :data:`casadical.outputs.MAX_DATA_BYTES`) are refused before reading
    (:func:`casadical.outputs.read_input_bytes`); undecodable bytes are
    reported with their line.
    """
    from .outputs import MAX_DATA_BYTES, read_input_bytes

    p = Path(path)
    try:
        data = read_input_bytes(p, what, MAX_DATA_BYTES if max_bytes is None else max_bytes)
    except FileNotFoundError:
        raise error(f"{p}: {what} not found") from None
    except ValueError as exc:
        raise error(str(exc)) from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise error(f"{p}:{line}: the {what} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
                    f"{exc.start}); save it as UTF-8 (plain text)") from None


def echo(text: str, limit: int = 80) -> str:
    """``repr`` of user text for a message, cut to about ``limit`` characters."""
    t = str(text)
    return repr(t) if len(t) <= limit else repr(t[:limit]) + f"... ({len(t)} characters)"


def cell_float(cell: str, where: str, error: type[Exception], finite: bool = True) -> float:
    """One table cell as a float, or ``error`` naming ``where`` (file, row/line, column) and the cell.

    With ``finite`` NaN and ±inf are refused too. The one cell parser of the
    measurement, parameters.csv and DH readers.
    """
    try:
        v = float(cell)
    except ValueError:
        raise error(f"{where}: {echo(cell)} is not a number") from None
    if finite and not math.isfinite(v):
        raise error(f"{where}: {echo(cell)} is not finite")
    return v


def load_model(path: str | os.PathLike) -> RobotModel:
    """Read a model file (appendix B.1 format, UTF-8; a byte-order mark is accepted)."""
    from .outputs import MAX_TEXT_BYTES

    return parse_model(read_text_file(path, "model file", ModelError, MAX_TEXT_BYTES), str(path))


def format_model(model: RobotModel, title: str | None = None) -> str:
    """Write a model in the appendix B.1 format (parse → format → parse is exact)."""
    out = []
    if title:
        out.extend(f"! {t}" for t in title.splitlines())
    out.append(",".join("a" if f else "n" for f in model.flags))
    group = None
    for e in model.elements:
        if e.group != group:
            group = e.group
            out.append("! tool" if group == "tool" else f"! joint {group[1:]}")
        out.append(f"{e.kind.lower()},{e.mode.lower()},{e.status.lower()},{e.axis.lower()}"
                   f"    ! {e.name}")
        out.append(repr(float(e.value)) if not float(e.value).is_integer() else f"{e.value:.1f}")
    out.append("! the end")
    return "\n".join(out) + "\n"


def write_model(model: RobotModel, path: str | os.PathLike, title: str | None = None) -> None:
    """Write ``model`` to ``path`` in the appendix B.1 format."""
    Path(path).write_text(format_model(model, title))

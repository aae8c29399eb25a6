"""Robot models as chains of elementary T matrices (Ives 1995, appendices A and B.1).

A model file holds, after optional comments, a line of six ``a``/``n`` flags
(availability of orientation x, y, z and of translation x, y, z measurements)
followed by two lines per T matrix::

    R, C, I, X      ! type (R|T), Constant|Active, Identify|Known, axis
    0.0             ! value: degrees for rotations, millimetres for translations

``!`` starts a comment (whole line or trailing); case and whitespace are free.

Version 2 (first line ``! casadical model 2``) extends this: ``block NAME``
lines (``base``, ``j1`` .. ``jn``, ``tool`` or ``tool1``, ``tool2`` ..) name
the blocks of the chain, and a value line may carry annotations after the
number: ``limits=LO,HI`` on a joint (deg or mm, ``inf`` for no limit) and
``sigma=S`` (a prior standard deviation, deg or mm) on an identified element.
The grammar is in the README, section "Model file".

Internally every rotation is in radians and every length in millimetres.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = [
    "Element",
    "RobotModel",
    "ModelError",
    "parse_model",
    "load_model",
    "write_model",
    "format_model",
    "MAX_ABS_VALUE",
    "read_text_file",
    "echo",
    "cell_float",
    "escape_text",
    "unescape_text",
    "VERSION_LINE",
    "format_v2",
    "SETUP_GROUP",
]

_KINDS = {"R": "rotation", "T": "translation"}
_MODES = {"C": "constant", "A": "active"}
_STATUS = {"I": "identify", "K": "known"}
_AXES = ("X", "Y", "Z")
#: largest plausible |value| in a model file: 1 km translations, 10⁴ degrees (a value beyond is a typo or a
#: unit mix-up, and would defeat the solvers' stopping tests)
MAX_ABS_VALUE = {"T": 1e6, "R": 1e4}
#: group prefix of the parameters a measurement setup brings (casadical.kinematics.SETUP_GROUP)
SETUP_GROUP = "setup."
#: first line of a version-2 model file
VERSION_LINE = "! casadical model 2"
_VERSION_RE = re.compile(r"^\s*!\s*casadical\s+model\s+(\S+)\s*$", re.IGNORECASE)
_TOOL_RE = re.compile(r"^tool([1-9][0-9]*)?$")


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
    lower, upper : float or None
        Joint limits of an active element in file units (deg / mm; ±inf for a
        side without a limit); None when the file gives none.
    prior : float or None
        Prior standard deviation of an identified element in file units.
    """

    kind: str
    mode: str
    status: str
    axis: str
    value: float = 0.0
    name: str = ""
    group: str = ""
    line: int = 0
    lower: float | None = None
    upper: float | None = None
    prior: float | None = None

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

    @property
    def has_limits(self) -> bool:
        return self.lower is not None or self.upper is not None

    def describe(self) -> str:
        """What the generated name means, e.g. ``2nd known rotation about y before joint 4``."""
        what = ("rotation about " if self.kind == "R" else "translation along ") + self.axis.lower()
        if self.is_active:
            return f"joint {self.name[1:]} ({'revolute' if self.kind == 'R' else 'prismatic'}, {what})"
        m = re.search(r"_(\d+)$", self.name)
        k = int(m.group(1)) if m else 1
        nth = f"{k}{'th' if 10 <= k % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(k % 10, 'th')} " if k > 1 else ""
        where = {
            "base": "in the base block (measurement frame → robot base)",
            "tool": "after the last joint (tool)",
        }.get(self.group)
        if where is None:
            where = (
                f"in tool block {self.group[4:]}" if self.group.startswith("tool") else f"before joint {self.group[1:]}"
            )
        return f"{nth}{'identified' if self.is_identified else 'known'} {what} {where}"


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
    def _layout(self) -> tuple:
        """(elements, parameters, joints, rot_index, trans_index), computed once per elements tuple (the
        tuple is never changed in place, only replaced): the properties below are read ~80 times per
        fleet robot, 1 ms of its ~10 ms when each rebuilt its list."""
        els = self.elements
        hit = self.__dict__.get("_layout_cache")
        if hit is None or hit[0] is not els:
            params = tuple(e for e in els if e.is_identified and not e.is_active)
            rot = np.array([i for i, e in enumerate(params) if e.kind == "R"], dtype=int)
            trans = np.array([i for i, e in enumerate(params) if e.kind == "T"], dtype=int)
            hit = (els, params, tuple(e for e in els if e.is_active), rot, trans)
            self.__dict__["_layout_cache"] = hit
        return hit

    @property
    def joints(self) -> list[Element]:
        """Active elements (joints) in chain order."""
        return list(self._layout()[2])

    @property
    def n_joints(self) -> int:
        return len(self._layout()[2])

    @property
    def n_revolute(self) -> int:
        return sum(1 for e in self._layout()[2] if e.kind == "R")

    @property
    def n_prismatic(self) -> int:
        return sum(1 for e in self._layout()[2] if e.kind == "T")

    @property
    def parameters(self) -> list[Element]:
        """Identified constant elements (the parameters eta) in chain order."""
        return list(self._layout()[1])

    @property
    def names(self) -> list[str]:
        """Names of eta in chain order (the order of every eta vector)."""
        return [e.name for e in self._layout()[1]]

    @property
    def n_params(self) -> int:
        return len(self._layout()[1])

    @property
    def rot_index(self) -> np.ndarray:
        """Positions in eta of the rotational parameters r."""
        return self._layout()[3].copy()

    @property
    def trans_index(self) -> np.ndarray:
        """Positions in eta of the translational parameters t."""
        return self._layout()[4].copy()

    @property
    def n_rot(self) -> int:
        return len(self._layout()[3])

    @property
    def n_trans(self) -> int:
        return len(self._layout()[4])

    @property
    def has_orientation(self) -> bool:
        """True if the first line says orientation measurements are available."""
        return all(self.flags[:3])

    @property
    def thesis_count(self) -> int:
        """Maximum number of identifiable parameters, eq. 2.2 / 2.11 (each further tool block adds 6 or 3)."""
        per_tool = 6 if self.has_orientation else 3
        return 4 * self.n_revolute + 2 * self.n_prismatic + per_tool * max(1, len(self.tool_groups))

    @property
    def tool_rotation_names(self) -> list[str]:
        """Identified rotations after the last joint (need orientation data)."""
        return [e.name for e in self.parameters if e.group.startswith("tool") and e.kind == "R"]

    # --- version-2 blocks, limits and priors -----------------------------
    @property
    def tool_groups(self) -> list[str]:
        """Names of the tool blocks in chain order: ``['tool']``, ``['tool1', 'tool2', …]`` or ``[]``."""
        return list(dict.fromkeys(e.group for e in self.elements if e.group.startswith("tool")))

    @property
    def base_elements(self) -> list[Element]:
        """The elements of the ``base`` block (empty for version-1 files)."""
        return [e for e in self.elements if e.group == "base"]

    @property
    def joint_limits_file_units(self) -> np.ndarray | None:
        """(n_joints, 2) lower and upper joint limits in deg / mm (±inf: no limit), or None without limits."""
        joints = self.joints
        if not any(e.has_limits for e in joints):
            return None
        return np.array(
            [[-math.inf if e.lower is None else e.lower, math.inf if e.upper is None else e.upper] for e in joints],
            dtype=float,
        )

    @property
    def joint_limits(self) -> np.ndarray | None:
        """:attr:`joint_limits_file_units` in internal units (rad / mm), or None."""
        lim = self.joint_limits_file_units
        if lim is None:
            return None
        for j, e in enumerate(self.joints):
            if e.kind == "R":
                lim[j] = np.radians(lim[j])
        return lim

    @property
    def priors(self) -> dict[str, float]:
        """Prior σ of the identified elements that have one (name → σ in deg / mm)."""
        return {e.name: float(e.prior) for e in self.parameters if e.prior is not None}

    @property
    def aliases(self) -> dict[str, str]:
        """Old (version-1) name → name, for the parameters whose name the v2 blocks changed.

        In a v1 file everything before the first joint is ``j1.*``; a v2 base
        block names those elements ``base.*`` (and the later ``j1`` elements
        lose their ``_2`` suffixes). Readers of names accept the old ones.
        """
        els = self.elements
        first = next((i for i, e in enumerate(els) if e.is_active), len(els))
        old = _v1_names(els, self.source)
        return {o: e.name for i, (o, e) in enumerate(zip(old, els)) if i < first and o != e.name and e.is_identified}

    def canonical_name(self, name: str) -> str:
        """``name`` if it is a parameter of the model, else the parameter it is the old name of, else ``name``."""
        if name in self.names:
            return name
        return self.aliases.get(name, name)

    def resolve_names(self, names: Sequence[str]) -> list[str]:
        """Names as the model's parameter names, accepting the old (v1) names of :attr:`aliases`.

        When every name is a parameter name they are kept; when every name is
        an old name the whole set is read in the old naming (a v1
        parameters.csv, where ``j1.tx`` meant today's ``base.tx``); a mix is
        resolved name by name, and a name that means one parameter today and
        another in the old naming is then an error. Unknown names are kept
        for the caller to report.
        """
        names = [str(n) for n in names]
        current, alias = set(self.names), self.aliases
        if all(n in current for n in names) or not alias:
            return names
        if all(n in alias for n in names):
            return [alias[n] for n in names]
        both = [n for n in names if n in current and n in alias and alias[n] != n]
        if both:
            raise ModelError(
                f"{self.source}: parameter name(s) {both} mean one parameter in this model and "
                f"another in the old naming (e.g. {both[0]} was {alias[both[0]]}); give every name "
                "in this model's naming (see 'casadical info MODEL')"
            )
        return [n if n in current else alias.get(n, n) for n in names]

    def limit_violations(self, q_file: np.ndarray) -> list[tuple[int, int]]:
        """(row, joint) of the joint values (file units, (M, n)) outside the joint limits; [] without limits."""
        lim = self.joint_limits_file_units
        if lim is None:
            return []
        q = np.asarray(q_file, float).reshape(-1, self.n_joints)
        bad = (q < lim[:, 0]) | (q > lim[:, 1])
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(bad))]

    def warn_outside_limits(self, q_file: np.ndarray, poses: Sequence | np.ndarray, source: str) -> list[int]:
        """A ``warning:`` naming the poses whose joint values (file units) are outside the joint limits.

        Returns the rows concerned ([] without limits or when all are inside).
        """
        bad = self.limit_violations(q_file)
        if not bad:
            return []
        rows = sorted({i for i, _ in bad})
        joints = sorted({j for _, j in bad})
        lim = self.joint_limits_file_units
        assert lim is not None  # violations imply limits
        shown = ", ".join(str(poses[i]) for i in rows[:10]) + (f" … ({len(rows)} poses)" if len(rows) > 10 else "")
        ranges = "; ".join(f"q{j + 1} in [{lim[j, 0]:g}, {lim[j, 1]:g}] {self.joints[j].unit}" for j in joints[:6])
        warnings.warn(
            f"{source}: joint values outside the joint limits of {self.source} at pose(s) {shown} "
            f"({ranges}); check the joint columns (units: deg / mm) or the model's limits",
            stacklevel=3,
        )
        return rows

    # --- setup parameters (off the chain: sockets, planes, distances) -------------------
    @property
    def setup_elements(self) -> list[Element]:
        """Elements a measurement setup added (groups ``setup.*``): in η, not in the kinematic chain."""
        return [e for e in self.elements if e.group.startswith(SETUP_GROUP)]

    def with_setup(self, elements: Sequence[Element]) -> RobotModel:
        """A copy with a setup's parameters appended (each element's ``group`` must start with ``setup.``)."""
        bad = [e.group for e in elements if not e.group.startswith(SETUP_GROUP)]
        if bad:
            raise ValueError(f"setup elements need a group 'setup.…', got {bad}")
        return RobotModel(self.flags, tuple(self.elements) + tuple(elements), self.source)

    def chain_only(self) -> RobotModel:
        """The robot without the setup's parameters (what model files, URDF and DH exports hold)."""
        if not self.setup_elements:
            return self
        return RobotModel(
            self.flags, tuple(e for e in self.elements if not e.group.startswith(SETUP_GROUP)), self.source
        )

    def require_single_tool(self, what: str) -> None:
        """Refuse a model with several tool blocks where ``what`` uses one tool point so far."""
        tools = self.tool_groups
        if len(tools) > 1:
            raise ModelError(
                f"{self.source}: the model has {len(tools)} tool blocks ({', '.join(tools)}), but "
                f"{what} take one tool point so far: keep one tool block (README, 'Model file'), "
                "e.g. one model file per tool point"
            )

    def single_tool(self, group: str) -> tuple[RobotModel, list[int]]:
        """The chain with tool block ``group`` only, and the positions in this model's eta of its parameters."""
        keep = [i for i, e in enumerate(self.elements) if not e.group.startswith("tool") or e.group == group]
        pos = {id(e): k for k, e in enumerate(self.parameters)}
        els = [self.elements[i] for i in keep]
        sub = RobotModel(
            self.flags, tuple(replace(e, group="" if e.group == group else e.group) for e in els), self.source
        )
        return sub, [pos[id(e)] for e in els if e.is_identified and not e.is_active]

    # --- values ----------------------------------------------------------
    @property
    def eta_nominal(self) -> np.ndarray:
        """eta in internal units (rad, mm) as written in the model."""
        return np.array([e.internal_value for e in self.parameters], dtype=float)

    def split(self, eta: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Split eta into (r, t)."""
        v = np.asarray(eta, dtype=float).ravel()
        return v[self.rot_index], v[self.trans_index]

    def join(self, r: npt.ArrayLike, t: npt.ArrayLike) -> np.ndarray:
        """Assemble eta from (r, t)."""
        eta = np.empty(self.n_params)
        eta[self.rot_index] = np.asarray(r, dtype=float).ravel()
        eta[self.trans_index] = np.asarray(t, dtype=float).ravel()
        return eta

    def eta_to_file_units(self, eta: npt.ArrayLike) -> np.ndarray:
        """rad → deg for the rotational entries of eta."""
        out = np.array(eta, dtype=float).ravel().copy()
        out[self.rot_index] = np.degrees(out[self.rot_index])
        return out

    def eta_from_file_units(self, values: npt.ArrayLike) -> np.ndarray:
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

    def with_parameters(self, eta: npt.ArrayLike, source: str | None = None) -> RobotModel:
        """A copy of the model with identified values replaced by ``eta`` (internal units)."""
        v = np.asarray(eta, dtype=float).ravel()
        if v.size != self.n_params:
            raise ValueError(f"eta has {v.size} entries, model has {self.n_params} parameters")
        vals = iter(self.eta_to_file_units(v))
        new = [
            replace(e, value=float(next(vals))) if (e.is_identified and not e.is_active) else e for e in self.elements
        ]
        return RobotModel(self.flags, tuple(new), source or self.source)

    def with_known(self, names: Iterable[str]) -> RobotModel:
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
            rows.append(
                {
                    "name": e.name,
                    "group": e.group,
                    "role": e.role,
                    "kind": "rotation" if e.kind == "R" else "translation",
                    "axis": e.axis.lower(),
                    "unit": e.unit if not e.is_active else ("deg" if e.kind == "R" else "mm"),
                    "value": e.value,
                    "line": e.line,
                }
            )
        return rows


# ---------------------------------------------------------------------------
# naming


def _at(source: str, e: Element) -> str:
    """``file:line`` of an element, or the source alone for a model built in code."""
    return f"{source}:{e.line}" if e.line else source


def _block_groups(elements: list[Element], source: str) -> list[str]:
    """The group of each element: ``base`` and ``toolK`` as given (the v2 blocks), the rest from the structure.

    A ``base`` element must precede every joint and every non-base element;
    ``toolK`` elements follow the last joint, in blocks numbered 1, 2, …;
    a single numbered tool block is the ``tool`` block.
    """
    active = [i for i, e in enumerate(elements) if e.is_active]
    last = active[-1] if active else len(elements)
    groups, joint, seen_other = [], 1, False
    for i, e in enumerate(elements):
        g = e.group
        if g == "base":
            if e.is_active or seen_other:
                raise ModelError(
                    f"{_at(source, e)}: a base-block element must come before every joint and "
                    "every other element (the base block is the start of the chain)"
                )
        else:
            seen_other = True
        if e.is_active:
            groups.append(f"j{joint}")
            joint += 1
        elif g == "base":
            groups.append("base")
        elif g.startswith(SETUP_GROUP):  # a setup's own parameters (sockets, planes): off the chain
            groups.append(g)
        elif i > last:
            groups.append(g if _TOOL_RE.match(g or "") else "tool")
        else:
            groups.append(f"j{joint}")
    tools = [g for g in groups if g.startswith("tool")]
    numbered = [g for g in dict.fromkeys(tools) if g != "tool"]
    if numbered:
        if "tool" in tools:
            e = elements[groups.index("tool")]
            raise ModelError(
                f"{_at(source, e)}: with several tool blocks every element after the last joint "
                "belongs to one of them; start it with a line 'block tool1'"
            )
        want = [f"tool{k}" for k in range(1, len(numbered) + 1)]
        runs = [g for k, g in enumerate(tools) if k == 0 or tools[k - 1] != g]
        if runs != want:
            e = elements[last + 1] if last + 1 < len(elements) else elements[-1]
            raise ModelError(f"{_at(source, e)}: tool blocks must be tool1, tool2, … in order, each once; got {runs}")
        if len(numbered) == 1:
            groups = ["tool" if g == "tool1" else g for g in groups]
    return groups


def _assign_names(elements: Iterable[Element], source: str) -> list[Element]:
    elements = list(elements)
    groups = _block_groups(elements, source)
    out: list[Element] = []
    used: dict[str, int] = {}
    joint = 1
    for e, group in zip(elements, groups):
        if e.is_active:
            name = f"q{joint}"
            joint += 1
        else:
            base = f"{group}.{'r' if e.kind == 'R' else 't'}{e.axis.lower()}"
            if not e.is_identified:
                base = f"{group}.k{'r' if e.kind == 'R' else 't'}{e.axis.lower()}"
            count = used.get(base, 0) + 1
            used[base] = count
            name = base if count == 1 else f"{base}_{count}"
        out.append(replace(e, name=name, group=group))
    return out


def _v1_names(elements: Sequence[Element], source: str) -> list[str]:
    """The names the elements had in a version-1 file (no base and tool blocks)."""
    return [e.name for e in _assign_names([replace(e, group="") for e in elements], source)]


def escape_text(text: str, spaces: bool = False) -> str:
    r"""``text`` as one printable line: ``\\``, ``\n``, ``\r``, ``\t``, ``\xNN``/``\uNNNN`` for the rest.

    Any user-supplied name that reaches a model-file comment goes through
    this, so a name cannot start a new line (and inject elements);
    :func:`unescape_text` gives it back. With ``spaces`` a space is ``\x20``
    too (for the whitespace-separated ``key=value`` header lines); a leading
    or trailing space always is (comment readers strip them).
    """
    out = []
    text = str(text)
    for k, ch in enumerate(text):
        if ch == " " and (k == 0 or k == len(text) - 1):  # readers strip a comment's outer spaces
            out.append("\\x20")
        elif ch == "\\":
            out.append("\\\\")
        elif ch in "\n\r\t":
            out.append({"\n": "\\n", "\r": "\\r", "\t": "\\t"}[ch])
        elif (spaces and ch == " ") or not ch.isprintable():
            o = ord(ch)
            out.append(f"\\x{o:02x}" if o < 0x100 else (f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}"))
        else:
            out.append(ch)
    return "".join(out)


_UNESCAPE = re.compile(r"\\(\\|n|r|t|x[0-9a-fA-F]{2}|u[0-9a-fA-F]{4}|U[0-9a-fA-F]{8})")


def unescape_text(text: str) -> str:
    """Inverse of :func:`escape_text` (an unknown backslash sequence is kept as it is)."""

    def one(m: re.Match) -> str:
        c = m.group(1)
        if c in ("\\", "n", "r", "t"):
            return {"\\": "\\", "n": "\n", "r": "\r", "t": "\t"}[c]
        try:
            return chr(int(c[1:], 16))
        except (ValueError, OverflowError):
            return m.group(0)

    return _UNESCAPE.sub(one, text)


# ---------------------------------------------------------------------------
# parsing


def _strip(line: str) -> str:
    return line.split("!", 1)[0].strip()


def _file_version(text: str, source: str) -> int:
    """1, or the version of a first line ``! casadical model N`` (2 is the only other one)."""
    first = text.split("\n", 1)[0].rstrip("\r")
    m = _VERSION_RE.match(first)
    if not m:
        return 1
    if m.group(1) != "2":
        raise ModelError(
            f"{source}:1: model file version {echo(m.group(1))}: this casadical reads versions 1 "
            f"(no version line) and 2 ({VERSION_LINE!r})"
        )
    return 2


def _type_line(spec: str, ln: int, source: str, version: int) -> tuple[str, str, str, str]:
    parts = [p.strip().upper() for p in spec.split(",")]
    if len(parts) != 4:
        hint = (
            f" ('block' lines need the version line {VERSION_LINE!r} first)"
            if version == 1 and spec.lower().startswith("block")
            else ""
        )
        raise ModelError(
            f"{source}:{ln}: expected a T-matrix description 'type,C|A,I|K,axis' "
            f"(e.g. 'r,c,i,x'), got {echo(spec)}{hint}"
        )
    kind, mode, status, axis = parts
    if kind not in _KINDS:
        raise ModelError(f"{source}:{ln}: unknown T-matrix type {echo(parts[0])}: use R (rotation) or T (translation)")
    if mode not in _MODES:
        raise ModelError(
            f"{source}:{ln}: unknown flag {echo(parts[1])} in second field: use C (constant) or A (active joint)"
        )
    if status not in _STATUS:
        raise ModelError(f"{source}:{ln}: unknown flag {echo(parts[2])} in third field: use I (identify) or K (known)")
    if axis not in _AXES:
        raise ModelError(f"{source}:{ln}: unknown axis {echo(parts[3])}: use X, Y or Z")
    if mode == "A" and status == "I":
        raise ModelError(
            f"{source}:{ln}: an active joint cannot be identified ({echo(spec)}); "
            "joint values are measured: write it as K, e.g. 'r,a,k,z'"
        )
    return kind, mode, status, axis


def _number(txt: str, kind: str, where: str, what: str, allow_inf: bool = False) -> float:
    try:
        value = float(txt)
    except ValueError:
        raise ModelError(f"{where}: {what} {echo(txt)} is not a number") from None
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ModelError(f"{where}: {what} {echo(txt)} is not finite")
    limit = MAX_ABS_VALUE[kind]
    if math.isfinite(value) and abs(value) > limit:
        unit = "degrees" if kind == "R" else "mm"
        raise ModelError(
            f"{where}: {'' if what == 'value' else what + ' '}{value:g} {unit} is not a plausible {_KINDS[kind]} "
            f"(|value| > {limit:g} {unit}); model files are in degrees and millimetres"
        )
    return value


def _annotations(tokens: list[str], kind: str, mode: str, status: str, where: str) -> dict:
    """``limits=LO,HI`` (joints) and ``sigma=S`` (identified elements) of a v2 value line."""
    out: dict = {}
    for tok in tokens:
        key, eq, val = tok.partition("=")
        key = key.lower()
        if not eq or key not in ("limits", "sigma"):
            raise ModelError(
                f"{where}: unknown annotation {echo(tok)} after the value: use limits=LO,HI on a "
                "joint or sigma=S on an identified element (README, 'Model file')"
            )
        if key in out:
            raise ModelError(f"{where}: {key}= is given twice")
        if key == "limits":
            if mode != "A":
                raise ModelError(f"{where}: limits= belongs on a joint's value line (an 'a' T matrix)")
            lo_hi = val.split(",")
            if len(lo_hi) != 2:
                raise ModelError(f"{where}: limits={echo(val)}: give LOWER,UPPER (deg or mm; inf for no limit)")
            lo, hi = (_number(t.strip(), kind, where, "joint limit", allow_inf=True) for t in lo_hi)
            if not lo < hi:
                raise ModelError(f"{where}: limits={echo(val)}: the lower limit must be below the upper")
            out["lower"], out["upper"] = lo, hi
        else:
            if status != "I" or mode == "A":
                raise ModelError(
                    f"{where}: sigma= (a prior) belongs on an identified element's value line (a 'c,i' T matrix)"
                )
            sig = _number(val, kind, where, "prior sigma")
            if not sig > 0:
                raise ModelError(f"{where}: sigma={echo(val)}: a prior standard deviation must be > 0")
            out["prior"] = sig
    return out


def parse_model(text: str, source: str = "<string>") -> RobotModel:
    """Parse a model in the appendix B.1 format (version 1), or version 2 (blocks, limits, priors).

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
    version = _file_version(text, source)
    lines = [(i + 1, _strip(raw)) for i, raw in enumerate(text.splitlines())]
    content = [(n, s) for n, s in lines if s]
    if not content:
        raise ModelError(
            f"{source}:{len(lines) or 1}: the file is empty (no flag line and no T matrices). "
            "Start with a line of six a/n flags such as 'n,n,n,a,a,a'."
        )
    flags = _flag_line(*content[0], source)
    elements, blocks = _body(content[1:], source, version)
    if not any(e.is_active for e in elements):
        raise ModelError(
            f"{source}:{content[-1][0]}: the model has no joints (end of file reached); "
            "mark each joint's T matrix as active, e.g. 'r,a,k,z'"
        )
    return RobotModel(flags, tuple(_apply_blocks(elements, blocks, source)), source)


def _flag_line(n0: int, first: str, source: str) -> tuple[bool, ...]:
    toks = [t for t in re.split(r"[,\s]+", first.rstrip(".")) if t]
    if len(toks) != 6 or any(t.lower() not in ("a", "n") for t in toks):
        raise ModelError(
            f"{source}:{n0}: the first line must hold six a/n flags "
            f"(orientation x,y,z then translation x,y,z), e.g. 'n,n,n,a,a,a'; got {echo(first)}"
        )
    flags = tuple(t.lower() == "a" for t in toks)
    if not all(flags[3:]):
        raise ModelError(
            f"{source}:{n0}: translation measurements must be available "
            f"(the last three flags must be 'a'); got {echo(first)}"
        )
    if any(flags[:3]) and not all(flags[:3]):
        raise ModelError(
            f"{source}:{n0}: orientation flags must be all 'a' or all 'n' "
            f"(partial orientation data is not supported); got {echo(first)}"
        )
    return flags


def _body(body: list[tuple[int, str]], source: str, version: int) -> tuple[list[Element], list[tuple]]:
    """Elements and the v2 ``block`` lines as (element index, name, line)."""
    elements: list[Element] = []
    blocks: list[tuple[int, str, int]] = []
    i = 0
    while i < len(body):
        ln, spec = body[i]
        words = spec.split()
        if version == 2 and words and words[0].lower() == "block":
            if len(words) != 2:
                raise ModelError(
                    f"{source}:{ln}: a block line is 'block NAME' (base, j1 .. jn, tool, tool1, "
                    f"tool2, …); got {echo(spec)}"
                )
            blocks.append((len(elements), words[1].lower(), ln))
            i += 1
            continue
        kind, mode, status, axis = _type_line(spec, ln, source, version)
        if i + 1 >= len(body) or (version == 2 and body[i + 1][1].lower().startswith("block")):
            raise ModelError(
                f"{source}:{ln}: the T matrix {echo(spec)} has no value line after it; "
                "add its value (degrees or mm) on the next line"
            )
        vln, vtxt = body[i + 1]
        tokens = vtxt.split() if version == 2 else [vtxt]
        try:
            float(tokens[0])
        except ValueError:
            hint = " (a value line seems to be missing before it)" if vtxt.count(",") == 3 else ""
            raise ModelError(
                f"{source}:{vln}: expected the numeric value of {echo(spec)} (line {ln}), got {echo(vtxt)}{hint}"
            ) from None
        value = _number(tokens[0], kind, f"{source}:{vln}", "value")
        extra = _annotations(tokens[1:], kind, mode, status, f"{source}:{vln}")
        elements.append(Element(kind, mode, status, axis, value, line=ln, **extra))
        i += 2
    return elements, blocks


def _apply_blocks(elements: list[Element], blocks: list[tuple], source: str) -> list[Element]:
    """Check the ``block`` lines against the chain and mark the base and tool elements."""
    active = [k for k, e in enumerate(elements) if e.is_active]
    starts = [k for k, _, _ in blocks] + [len(elements)]
    out = list(elements)
    seen: set[str] = set()
    for b, (k, name, ln) in enumerate(blocks):
        end = starts[b + 1]
        if name in seen:
            raise ModelError(f"{source}:{ln}: block {name} appears twice")
        seen.add(name)
        joints_before = sum(1 for a in active if a < k)
        if name == "base":
            if k != 0 or b != 0:
                raise ModelError(f"{source}:{ln}: 'block base' must come before the first T matrix")
            stop = min([a for a in active] + [end])
            if stop == 0:
                raise ModelError(
                    f"{source}:{ln}: the base block is empty (a joint follows it); remove the line "
                    "or put the base transform's T matrices after it"
                )
            for m in range(0, stop):
                out[m] = replace(out[m], group="base")
        elif re.fullmatch(r"j[1-9][0-9]*", name):
            if int(name[1:]) != joints_before + 1 or joints_before >= len(active):
                raise ModelError(
                    f"{source}:{ln}: 'block {name}' here, but the next joint is "
                    + (f"joint {joints_before + 1}" if joints_before < len(active) else "none")
                    + f"; joint blocks are j1 .. j{len(active)} in order"
                )
        elif _TOOL_RE.match(name):
            if joints_before != len(active):
                raise ModelError(f"{source}:{ln}: 'block {name}' before the last joint; tool blocks follow it")
            for m in range(k, end):
                out[m] = replace(out[m], group=name)
        else:
            raise ModelError(f"{source}:{ln}: unknown block {echo(name)}: use base, j1 .. jn, tool or tool1, tool2, …")
    return out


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
        raise error(
            f"{p}:{line}: the {what} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
            f"{exc.start}); save it as UTF-8 (plain text)"
        ) from None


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


def _num17(v: float) -> str:
    v = float(v)
    return "inf" if v == math.inf else ("-inf" if v == -math.inf else f"{v:.17g}")


def format_v2(model: RobotModel, notes: Sequence[str] | None = None, header: Sequence[str] = ()) -> str:
    """The model as a version-2 file: values with 17 significant digits, blocks, limits and priors.

    ``header`` lines become leading comments and ``notes`` (one per element)
    trailing comments of the type lines; both are escaped to one printable
    line each (:func:`escape_text`), so parse → format → parse is exact.
    """
    out = [VERSION_LINE]
    out.extend(f"! {escape_text(h)}" for h in header)
    out.append(",".join("a" if f else "n" for f in model.flags))
    group = None
    for k, e in enumerate(model.elements):
        if e.group != group:
            group = e.group
            out.append(f"block {group}")
        note = notes[k] if notes is not None and k < len(notes) else ""
        out.append(
            f"{e.kind.lower()},{e.mode.lower()},{e.status.lower()},{e.axis.lower()}"
            f"    ! {e.name}" + (f": {escape_text(note)}" if note else "")
        )
        value = _num17(e.value)
        if e.is_active and e.has_limits:
            lo = -math.inf if e.lower is None else e.lower
            hi = math.inf if e.upper is None else e.upper
            value += f"    limits={_num17(lo)},{_num17(hi)}"
        if e.is_identified and not e.is_active and e.prior is not None:
            value += f"    sigma={_num17(e.prior)}"
        out.append(value)
    out.append("! the end")
    return "\n".join(out) + "\n"


def format_model(model: RobotModel, title: str | None = None) -> str:
    """The model as a version-2 file (parse → format → parse is exact); ``title`` lines as comments."""
    return format_v2(model, None, title.splitlines() if title else ())


def write_model(model: RobotModel, path: str | os.PathLike, title: str | None = None) -> None:
    """Write ``model`` to ``path`` as a version-2 model file (17 significant digits)."""
    Path(path).write_text(format_model(model, title))

"""The method registry: one table of every calibration method, its solve function and its options.

Everything that lists methods reads this table: the CLI's ``--method`` choices
and help, the ``METHOD:key=value`` vocabulary (:mod:`casadical.solvers.spec`),
:data:`casadical.solvers.METHODS` and the solver dispatch, ``calibrate-many``'s
``options`` cells (:mod:`casadical.fleet`) and the studies. Adding a method is
one module with a ``solve_<name>(prep, opts, **options)`` function and one
:func:`register` call (or one entry below)::

    from casadical.methods import MethodEntry, OptionSpec, register

    register(MethodEntry("my-method", "mypackage.my_method:solve_my_method",
                         {"damping": OptionSpec(float, 1e-3, "initial damping")},
                         "my own Gauss-Newton variant"))

The solve function is named by a ``"module:function"`` string and imported on
first use, so this module imports neither numpy nor CasADi and
``casadical --help`` stays light.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "OptionSpec",
    "MethodEntry",
    "METHODS",
    "method_names",
    "get",
    "register",
    "unregister",
    "choice",
    "boolean",
    "int_or_none",
    "float_or_jac",
    "positive",
    "NamesView",
    "ConvertersView",
    "FIT_OPTIONS",
]


# ------------------------------------------------------------------------------------------- converters


def choice(*values: str) -> Callable[[str], str]:
    """Converter accepting exactly ``values`` (its ``choices`` attribute lists them, for argparse)."""

    def conv(text: str) -> str:
        if text not in values:
            raise ValueError(f"expected one of {', '.join(values)}")
        return text

    conv.__doc__ = "|".join(values)
    conv.choices = values  # type: ignore[attr-defined]
    return conv


def boolean(text: str) -> bool:
    """``true/false``, ``yes/no``, ``on/off``, ``1/0`` → bool."""
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError("expected true or false")


def int_or_none(text: str) -> int | None:
    """A whole number, or ``none`` (empty) for None."""
    return None if text.strip().lower() in ("none", "") else int(text)


def float_or_jac(text: str) -> str | float:
    """``jac`` or a number (scipy's ``x_scale``)."""
    return "jac" if text == "jac" else float(text)


def _whole(v: Any, lo: int, hi: int | None = None, none_ok: bool = False) -> None:
    import numbers

    if v is None and none_ok:
        return
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or int(v) < lo or (hi is not None and int(v) > hi):
        rng = f"{lo} ≤ value ≤ {hi}" if hi is not None else f"value ≥ {lo}"
        raise ValueError(f"expected a whole number with {rng}{' (or None)' if none_ok else ''}, got {v!r}")


def positive(v: Any, none_ok: bool = False, words: tuple[str, ...] = ()) -> None:
    """Check ``v`` is a finite number > 0 (or None with ``none_ok``, or one of ``words``); raises ValueError."""
    import math
    import numbers

    if (v is None and none_ok) or (isinstance(v, str) and v in words):
        return
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)) or not float(v) > 0:
        alt = "".join(f" or {w!r}" for w in words) + (" or None" if none_ok else "")
        raise ValueError(f"expected a finite number > 0{alt}, got {v!r}")


# ---------------------------------------------------------------------------------------------- entries


@dataclass(frozen=True)
class OptionSpec:
    """One method option.

    Attributes
    ----------
    convert : callable
        Text → value (raises ValueError saying what it expects); a :func:`choice`
        converter also lists its ``choices``.
    default : object
        The solve function's default.
    doc : str
        One line, for help texts and the docs.
    check : callable, optional
        Check of a *value* the API receives (raises ValueError), e.g. ``chunk ≥ 1``;
        None: a text value is checked by ``convert``.
    variant : bool
        False for options that do not change the result (``print_level``): left out of
        a study's variant text.
    """

    convert: Callable[[str], Any]
    default: Any = None
    doc: str = ""
    check: Callable[[Any], None] | None = None
    variant: bool = True

    @property
    def choices(self) -> tuple[str, ...] | None:
        """The accepted words of a :func:`choice` option, else None."""
        return getattr(self.convert, "choices", None)


@dataclass(frozen=True)
class MethodEntry:
    """A calibration method: its name, solve function, options and a one-line summary.

    ``solve`` is ``"module:function"``; the function is called as
    ``solve(prep, opts, **options)`` and returns a
    :class:`~casadical.result.CalibrationResult`.
    """

    name: str
    solve: str
    options: dict[str, OptionSpec] = field(default_factory=dict)
    summary: str = ""

    def load(self) -> Callable[..., Any]:
        """The solve function (imported on first call)."""
        module, _, func = self.solve.partition(":")
        return getattr(importlib.import_module(module), func)


_BACKEND = choice("auto", "dense", "gram")
_GRAM = {
    "backend": OptionSpec(_BACKEND, "auto", "dense Jacobians or chunked Gram matrices (auto: gram above 20000 poses)"),
    "chunk": OptionSpec(int, 4096, "poses per Gram chunk", lambda v: _whole(v, 1)),
    "workers": OptionSpec(
        int_or_none, None, "processes of the Gram passes (None: automatic)", lambda v: _whole(v, 1, none_ok=True)
    ),
    "warm_start": OptionSpec(
        int_or_none, 20000, "poses of the dense warm start before the Gram passes", lambda v: _whole(v, 0, none_ok=True)
    ),
}

#: method name → entry, in the order ``--method all`` runs them
METHODS: dict[str, MethodEntry] = {
    e.name: e
    for e in (
        MethodEntry(
            "two-step",
            "casadical.solvers.two_step:solve_two_step",
            {
                **_GRAM,
                "fallback": OptionSpec(boolean, True, "hand over to damped Golub–Pereyra steps when progress stalls"),
            },
            "the thesis's new method: t in closed form, r by Gauss–Newton with J_p (the default)",
        ),
        MethodEntry(
            "standard",
            "casadical.solvers.standard:solve_standard",
            {
                "scaling": OptionSpec(
                    choice("none", "thesis", "column-norm", "optimal"), "none", "column scaling of the standard method"
                ),
                "linear_solver": OptionSpec(choice("qr", "normal"), "qr", "standard method's linear solve"),
                "precision": OptionSpec(
                    choice("float64", "float32"), "float64", "floating-point precision of the standard method"
                ),
            },
            "Gauss–Newton on all parameters (sec. 2.3), with optional column scaling",
        ),
        MethodEntry(
            "varpro",
            "casadical.solvers.varpro:solve_varpro",
            {
                "jacobian": OptionSpec(
                    choice("golub-pereyra", "kaufman"), "golub-pereyra", "varpro's Jacobian of the projected residual"
                ),
                "damping": OptionSpec(choice("lm", "none"), "lm", "Levenberg–Marquardt damping or none (Gauss–Newton)"),
                "lam0": OptionSpec(float, 1e-3, "initial damping relative to max(diag(JᵀJ))", positive),
                **{k: _GRAM[k] for k in ("backend", "chunk", "workers", "warm_start")},
                "statistical": OptionSpec(
                    boolean, False, "statistical stop also without a nearly unidentifiable direction"
                ),
            },
            "variable projection, Golub–Pereyra or Kaufman Jacobian, Levenberg–Marquardt steps",
        ),
        MethodEntry(
            "ipopt",
            "casadical.solvers.ipopt:solve_ipopt",
            {
                "hessian": OptionSpec(choice("exact", "gauss-newton"), "exact", "ipopt's Hessian"),
                "print_level": OptionSpec(
                    int, 0, "IPOPT's print level (0-12)", lambda v: _whole(v, 0, 12), variant=False
                ),
                "expand": OptionSpec(boolean, None, "expand the CasADi graph to SX (None: automatic)"),
            },
            "CasADi nlpsol('ipopt') on the full problem",
        ),
        MethodEntry(
            "scipy-lm",
            "casadical.solvers.scipy_lm:solve_scipy_lm",
            {
                "x_scale": OptionSpec(
                    float_or_jac,
                    "jac",
                    "least_squares' x_scale ('jac': Moré's scaling)",
                    lambda v: positive(v, words=("jac",)),
                )
            },
            "scipy.optimize.least_squares(method='lm') on the full problem",
        ),
    )
}


#: calibrate's fit options (``--orientation``, ``--sigma-pos``, ...), accepted with every method
FIT_OPTIONS: tuple[str, ...] = ("orientation", "sigma_pos", "sigma_rot", "loss", "f_scale", "reject_outliers")


def method_names() -> tuple[str, ...]:
    """The registered method names, in registration order."""
    return tuple(METHODS)


def get(name: str) -> MethodEntry:
    """The entry of ``name``; ValueError naming the registered methods if there is none."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None


def register(entry: MethodEntry, replace: bool = False) -> MethodEntry:
    """Add ``entry`` to the registry (seen at once by the CLI, the spec parser, the solvers and fleets)."""
    if not isinstance(entry, MethodEntry):
        raise TypeError(f"expected a MethodEntry, got {type(entry).__name__}")
    if entry.name in METHODS and not replace:
        raise ValueError(f"method {entry.name!r} is registered already (replace=True replaces it)")
    if not entry.name or entry.name == "all" or any(c in entry.name for c in ":,= "):
        raise ValueError(f"{entry.name!r} cannot name a method (no ':', ',', '=', spaces; not 'all')")
    METHODS[entry.name] = entry
    return entry


def unregister(name: str) -> MethodEntry:
    """Remove method ``name`` from the registry; returns its entry."""
    return METHODS.pop(get(name).name)


class NamesView(Sequence):
    """A live tuple-like view of the registered names (``solvers.METHODS``, ``spec.METHOD_NAMES``)."""

    def __getitem__(self, i):
        return method_names()[i]

    def __len__(self) -> int:
        return len(METHODS)

    def __iter__(self) -> Iterator[str]:
        return iter(method_names())

    def __contains__(self, name: object) -> bool:
        return name in METHODS

    def __eq__(self, other: object) -> bool:
        return tuple(self) == (tuple(other) if isinstance(other, (tuple, list, NamesView)) else other)

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __add__(self, other):
        return tuple(self) + tuple(other)

    def __radd__(self, other):
        return tuple(other) + tuple(self)

    def __repr__(self) -> str:
        return repr(tuple(self))


class ConvertersView(Mapping):
    """A live view method → {option → converter} (``spec.METHOD_OPTIONS``)."""

    def __getitem__(self, name: str) -> dict[str, Callable[[str], Any]]:
        return {k: o.convert for k, o in METHODS[name].options.items()}

    def __iter__(self) -> Iterator[str]:
        return iter(method_names())

    def __len__(self) -> int:
        return len(METHODS)

    def __repr__(self) -> str:
        return repr(dict(self))

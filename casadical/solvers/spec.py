"""One method vocabulary for every command: ``METHOD[:key=value[,key=value...]]``.

``METHOD`` is one of calibrate's names (``two-step``, ``standard``, ``varpro``,
``ipopt``, ``scipy-lm``); the optional variant sets method options, e.g.
``standard:scaling=thesis``, ``varpro:jacobian=kaufman``,
``standard:scaling=column-norm,precision=float32``. Keys may be spelled with
``-`` or ``_``; common stopping options (``max_iter``, ``xtol`` …) are
accepted too. CSVs carry the base name in a ``method`` column and the
canonical variant text (``key=value,...`` in the given order, ``_`` in keys,
empty for the defaults) in a ``variant`` column; :attr:`MethodSpec.label`
joins them again.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable

from .common import Options

__all__ = ["MethodSpec", "parse_method_spec", "METHOD_NAMES", "METHOD_OPTIONS", "check_method_options",
           "check_fit_options"]

#: calibrate's method names, in the order ``--method all`` runs them
METHOD_NAMES: tuple[str, ...] = ("two-step", "standard", "varpro", "ipopt", "scipy-lm")


def _choice(*values: str) -> Callable[[str], str]:
    def conv(text: str) -> str:
        if text not in values:
            raise ValueError(f"expected one of {', '.join(values)}")
        return text
    conv.__doc__ = "|".join(values)
    return conv


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError("expected true or false")


def _int_or_none(text: str) -> int | None:
    return None if text.strip().lower() in ("none", "") else int(text)


def _float_or_jac(text: str) -> str | float:
    return "jac" if text == "jac" else float(text)


_BACKEND = _choice("auto", "dense", "gram")

#: method → option → converter from text (raises ValueError with what it expects)
METHOD_OPTIONS: dict[str, dict[str, Callable[[str], Any]]] = {
    "two-step": {"backend": _BACKEND, "chunk": int, "workers": _int_or_none, "warm_start": _int_or_none,
                 "fallback": _bool},
    "standard": {"scaling": _choice("none", "thesis", "column-norm", "optimal"),
                 "linear_solver": _choice("qr", "normal"), "precision": _choice("float64", "float32"),
                 "use_orientation": _bool},
    "varpro": {"jacobian": _choice("golub-pereyra", "kaufman"), "damping": _choice("lm", "none"),
               "lam0": float, "backend": _BACKEND, "chunk": int, "workers": _int_or_none,
               "warm_start": _int_or_none},
    "ipopt": {"hessian": _choice("exact", "gauss-newton"), "print_level": int, "expand": _bool},
    "scipy-lm": {"x_scale": _float_or_jac},
}

_COMMON: dict[str, Callable[[str], Any]] = {
    f.name: (_bool if f.type in ("bool", bool) else int if f.type in ("int", int) else float)
    for f in dataclasses.fields(Options)
}


def _whole(v: Any, lo: int, hi: int | None = None, none_ok: bool = False) -> None:
    if v is None and none_ok:
        return
    import numpy as np

    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        rng = f"{lo} ≤ value ≤ {hi}" if hi is not None else f"value ≥ {lo}"
        raise ValueError(f"expected a whole number with {rng}{' (or None)' if none_ok else ''}, got {v!r}")


def _positive(v: Any, none_ok: bool = False, words: tuple[str, ...] = ()) -> None:
    import math
    import numbers

    if (v is None and none_ok) or (isinstance(v, str) and v in words):
        return
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)) or not float(v) > 0:
        alt = "".join(f" or {w!r}" for w in words) + (" or None" if none_ok else "")
        raise ValueError(f"expected a finite number > 0{alt}, got {v!r}")


#: option → check of its *value* (what the API receives; text is converted first by METHOD_OPTIONS)
_VALUE_CHECKS: dict[str, Callable[[Any], None]] = {
    "chunk": lambda v: _whole(v, 1),
    "workers": lambda v: _whole(v, 1, none_ok=True),
    "warm_start": lambda v: _whole(v, 0, none_ok=True),
    "lam0": _positive,
    "print_level": lambda v: _whole(v, 0, 12),
    "x_scale": lambda v: _positive(v, words=("jac",)),
}


def check_method_options(method: str, options: dict[str, Any]) -> None:
    """Refuse an unknown method option or a value it cannot mean (``chunk=0``, ``lam0=-1``, ``x_scale=0``…).

    Raises
    ------
    ValueError
        Naming the method, the option and what it accepts, before any CasADi
        Function sees the value (which would fail with e.g. "Degenerate map
        operation").
    """
    allowed = METHOD_OPTIONS.get(method)
    if allowed is None:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHOD_NAMES)}")
    for key, value in options.items():
        if key not in allowed:
            raise ValueError(f"unknown option {key!r} for method {method}; {method} accepts "
                             f"{', '.join(allowed) or 'no method options'} (and the Options fields "
                             f"{', '.join(_COMMON)})")
        check = _VALUE_CHECKS.get(key)
        try:
            if check is not None:
                check(value)
            elif isinstance(value, str):
                allowed[key](value)   # the choices: 'kaufman', 'thesis', ...
        except ValueError as exc:
            raise ValueError(f"method {method}: bad value {value!r} for {key}: {exc}") from None


def check_fit_options(loss: Any = "linear", f_scale: Any = None, sigma_pos: Any = None,
                      sigma_rot: Any = None) -> None:
    """Refuse a robust-loss scale or standard deviation that is not a finite number > 0 (None: not set)."""
    for name, v in (("f_scale", f_scale), ("sigma_pos", sigma_pos), ("sigma_rot", sigma_rot)):
        try:
            _positive(v, none_ok=True)
        except ValueError as exc:
            unit = {"f_scale": " (the robust loss's residual scale)", "sigma_pos": " (mm)",
                    "sigma_rot": " (deg)"}[name]
            raise ValueError(f"{name}{unit}: {exc}") from None


@dataclass(frozen=True)
class MethodSpec:
    """A parsed method name with its variant.

    Attributes
    ----------
    method : str
        Base method, one of :data:`METHOD_NAMES`.
    options : dict
        Method options (converted values), in the order given.
    variant : str
        Canonical ``key=value,...`` text ('' for the defaults).
    """

    method: str
    options: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    variant: str = ""

    @property
    def label(self) -> str:
        """``method`` or ``method:variant`` — how the method is named in output."""
        return f"{self.method}:{self.variant}" if self.variant else self.method

    @property
    def solver_options(self) -> dict[str, Any]:
        """The method-specific options (for ``solve_prepared``)."""
        return {k: v for k, v in self.options.items() if k not in _COMMON}

    @property
    def common_options(self) -> dict[str, Any]:
        """The stopping options of :class:`~casadical.solvers.Options` set by the variant."""
        return {k: v for k, v in self.options.items() if k in _COMMON}

    def __str__(self) -> str:
        return self.label


def parse_method_spec(text: str) -> MethodSpec:
    """Parse ``METHOD[:key=value[,key=value...]]``.

    Parameters
    ----------
    text : str
        E.g. ``two-step``, ``standard:scaling=thesis``, ``varpro:jacobian=kaufman,lam0=1e-2``.

    Returns
    -------
    MethodSpec

    Raises
    ------
    ValueError
        Naming the unknown method, key or bad value and what is accepted.
    """
    if isinstance(text, MethodSpec):
        return text
    raw = str(text).strip()
    name, _, rest = raw.partition(":")
    name = name.strip()
    if name not in METHOD_OPTIONS:
        raise ValueError(f"unknown method {name!r} in {raw!r}; choose one of {', '.join(METHOD_NAMES)} "
                         "(a variant is METHOD:key=value[,key=value], e.g. standard:scaling=thesis)")
    allowed = METHOD_OPTIONS[name]
    opts: dict[str, Any] = {}
    parts: list[str] = []
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().replace("-", "_")
        value = value.strip()
        conv = allowed.get(key) or _COMMON.get(key)
        if not eq or conv is None:
            keys = ", ".join(list(allowed) + list(_COMMON))
            what = f"{item!r} is not key=value" if not eq else f"unknown option {key!r} for {name}"
            raise ValueError(f"method {raw!r}: {what}; {name} accepts {keys}")
        try:
            opts[key] = conv(value)
            if key in _VALUE_CHECKS:
                _VALUE_CHECKS[key](opts[key])
        except ValueError as exc:
            raise ValueError(f"method {raw!r}: bad value {value!r} for {key}: {exc}") from None
        parts.append(f"{key}={value}")
    return MethodSpec(name, opts, ",".join(parts))

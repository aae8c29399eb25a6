"""One method vocabulary for every command: ``METHOD[:key=value[,key=value...]]``.

``METHOD`` is a name of the method registry (:mod:`casadical.methods`: ``two-step``,
``standard``, ``varpro``, ``ipopt``, ``scipy-lm`` and any registered later); the optional variant sets method options, e.g.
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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .. import methods as _registry
from ..methods import boolean as _bool  # noqa: F401 - old names
from ..methods import int_or_none as _int_or_none  # noqa: F401
from ..methods import positive as _positive
from .common import Options

__all__ = [
    "MethodSpec",
    "parse_method_spec",
    "METHOD_NAMES",
    "METHOD_OPTIONS",
    "check_method_options",
    "check_fit_options",
]

#: calibrate's method names, in the order ``--method all`` runs them (a live view of :mod:`casadical.methods`)
METHOD_NAMES = _registry.NamesView()

#: method → option → converter from text (raises ValueError with what it expects); a live view of the registry
METHOD_OPTIONS = _registry.ConvertersView()

_COMMON: dict[str, Callable[[str], Any]] = {
    f.name: (_bool if f.type in ("bool", bool) else int if f.type in ("int", int) else float)
    for f in dataclasses.fields(Options)
}


def _value_check(method: str, key: str) -> Callable[[Any], None] | None:
    """The registry's check of a *value* of ``method``'s option ``key`` (None: none, or a common option)."""
    spec = _registry.METHODS[method].options.get(key)
    return spec.check if spec is not None else None


def check_method_options(method: str, options: dict[str, Any]) -> None:
    """Refuse an unknown method option or a value it cannot mean (``chunk=0``, ``lam0=-1``, ``x_scale=0``…).

    Raises
    ------
    ValueError
        Naming the method, the option and what it accepts, before any CasADi
        Function sees the value (which would fail with e.g. "Degenerate map
        operation").
    """
    if method not in _registry.METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHOD_NAMES)}")
    allowed = METHOD_OPTIONS[method]
    for key, value in options.items():
        if key not in allowed:
            raise ValueError(
                f"unknown option {key!r} for method {method}; {method} accepts "
                f"{', '.join(allowed) or 'no method options'} (and the Options fields "
                f"{', '.join(_COMMON)})"
            )
        check = _value_check(method, key)
        try:
            if check is not None:
                check(value)
            elif isinstance(value, str):
                allowed[key](value)  # the choices: 'kaufman', 'thesis', ...
        except ValueError as exc:
            raise ValueError(f"method {method}: bad value {value!r} for {key}: {exc}") from None


def check_fit_options(loss: Any = "linear", f_scale: Any = None, sigma_pos: Any = None, sigma_rot: Any = None) -> None:
    """Refuse a robust-loss scale or standard deviation that is not a finite number > 0 (None: not set)."""
    for name, v in (("f_scale", f_scale), ("sigma_pos", sigma_pos), ("sigma_rot", sigma_rot)):
        try:
            _positive(v, none_ok=True)
        except ValueError as exc:
            unit = {"f_scale": " (the robust loss's residual scale)", "sigma_pos": " (mm)", "sigma_rot": " (deg)"}[name]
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
    if name not in _registry.METHODS:
        raise ValueError(
            f"unknown method {name!r} in {raw!r}; choose one of {', '.join(METHOD_NAMES)} "
            "(a variant is METHOD:key=value[,key=value], e.g. standard:scaling=thesis)"
        )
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
            check = _value_check(name, key)
            if check is not None:
                check(opts[key])
        except ValueError as exc:
            raise ValueError(f"method {raw!r}: bad value {value!r} for {key}: {exc}") from None
        parts.append(f"{key}={value}")
    return MethodSpec(name, opts, ",".join(parts))

"""Checks for plain values (read from TOML files or off the wire), shared by scenarios,
controller parameters, densities, fault plans and the protocol.

Each checker takes the dotted name of the value for its message and the error class to
raise (any exception built from one message string); messages read
``"<name>: must be ..., got ... (how to fix it)"``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

#: how a checker builds its error: ScenarioError, ParamsError, FaultPlanError, ...
ErrorClass = Callable[[str], Exception]


def is_number(v: Any) -> bool:
    """An int or a float; a bool is not a number here."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def is_int(v: Any) -> bool:
    """An int that is not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def type_name(v: Any) -> str:
    """How an error message names a value's type ("a boolean", "a table", ...)."""
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(v), type(v).__name__)


def number(
    v: Any,
    name: str,
    error: ErrorClass,
    *,
    allow_inf: bool = False,
    inf_hint: str = "give a finite value",
    example: str = "1.0",
    non_finite: ErrorClass | None = None,
) -> float:
    """A number (int or float, never a bool) that is not nan, and finite unless
    ``allow_inf``; ``inf_hint`` says how to fix an inf. ``non_finite`` (default: ``error``)
    builds the error for a nan or inf."""
    if not is_number(v):
        raise error(f"{name}: must be a number, got {type_name(v)} {v!r} (write e.g. {example})")
    x = float(v)
    if math.isnan(x):
        if allow_inf:
            raise (non_finite or error)(f"{name}: must be a number or inf, got nan")
        raise (non_finite or error)(f"{name}: must be finite, got nan (give a finite value)")
    if math.isinf(x) and not allow_inf:
        raise (non_finite or error)(f"{name}: must be finite, got {x} ({inf_hint})")
    return x


def positive(
    v: Any,
    name: str,
    error: ErrorClass,
    *,
    allow_inf: bool = False,
    inf_hint: str = "give a finite value",
) -> float:
    """A number > 0 (see ``number``)."""
    x = number(v, name, error, allow_inf=allow_inf, inf_hint=inf_hint)
    if x <= 0:
        raise error(f"{name}: must be positive, got {x:g} (set a value > 0)")
    return x


def integer(v: Any, name: str, error: ErrorClass, *, example: str = "10") -> int:
    """An int, never a bool or a float."""
    if not is_int(v):
        raise error(f"{name}: must be an integer, got {type_name(v)} {v!r} (write e.g. {example})")
    return int(v)


def boolean(v: Any, name: str, error: ErrorClass) -> bool:
    """True or false, nothing else."""
    if not isinstance(v, bool):
        raise error(f"{name}: must be a boolean, got {type_name(v)} {v!r} (write true or false)")
    return v


def string(v: Any, name: str, error: ErrorClass) -> str:
    """A string."""
    if not isinstance(v, str):
        raise error(f"{name}: must be a string, got {type_name(v)} {v!r} (quote it)")
    return v


def one_line(v: Any, name: str, error: ErrorClass) -> str:
    """A string without line breaks."""
    if "\n" in string(v, name, error) or "\r" in v:
        raise error(f"{name}: must be one line (remove the line breaks)")
    return v


def choice(v: Any, name: str, error: ErrorClass, choices: tuple[str, ...], what: str) -> str:
    """One of ``choices`` (strings); ``what`` names the thing ("controller", "form")."""
    if not isinstance(v, str) or v not in choices:
        raise error(f"{name}: unknown {what} {v!r} (use one of {', '.join(choices)})")
    return v


def pair(v: Any, name: str, error: ErrorClass, *, hint: str = "") -> tuple[float, float]:
    """A point [x, y] of two finite numbers; ``hint`` is added to the type message."""
    if not isinstance(v, list) or len(v) != 2 or not all(is_number(c) for c in v):
        more = f" ({hint})" if hint else ""
        raise error(f"{name}: must be a pair of numbers [x, y], got {v!r}{more}")
    x, y = float(v[0]), float(v[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise error(f"{name}: must be finite, got {v!r} (no nan or inf)")
    return x, y

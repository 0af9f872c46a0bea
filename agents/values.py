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
) -> float:
    """A number (int or float, never a bool) that is not nan, and finite unless
    ``allow_inf``; ``inf_hint`` says how to fix an inf."""
    if not is_number(v):
        raise error(f"{name}: must be a number, got {type_name(v)} {v!r} (write e.g. {example})")
    x = float(v)
    if math.isnan(x):
        raise error(f"{name}: must be a number, got nan (give a finite value)")
    if math.isinf(x) and not allow_inf:
        raise error(f"{name}: must be finite, got {x} ({inf_hint})")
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


def choice(v: Any, name: str, error: ErrorClass, choices: tuple[str, ...], what: str) -> str:
    """One of ``choices`` (strings); ``what`` names the thing ("controller", "form")."""
    if not isinstance(v, str) or v not in choices:
        raise error(f"{name}: unknown {what} {v!r} (use one of {', '.join(choices)})")
    return v


def one_line(v: Any, name: str, error: ErrorClass) -> str:
    """A string without line breaks."""
    if not isinstance(v, str):
        raise error(f"{name}: must be a string, got {type_name(v)} {v!r} (quote it)")
    if "\n" in v or "\r" in v:
        raise error(f"{name}: must be one line (remove the line breaks)")
    return v

"""Type checks for values read from TOML files, shared by scenarios and fault plans."""

from __future__ import annotations

from typing import Any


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

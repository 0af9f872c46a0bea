"""TOML files given as a bundled name or a path: the one loader scenarios and fault
plans share (``sim.world.scenario``, ``faults.plan``)."""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any


def bundled_texts(package: str) -> dict[str, str]:
    """Bundled name (file stem) -> file text, for every ``*.toml`` in the package."""
    return {
        f.name[: -len(".toml")]: f.read_text(encoding="utf-8")
        for f in resources.files(package).iterdir()
        if f.name.endswith(".toml")
    }


def bundled_descriptions(package: str) -> list[tuple[str, str]]:
    """(name, one-line ``description``) of every bundled file, sorted by name."""
    out = []
    for name, text in bundled_texts(package).items():
        try:
            description = tomllib.loads(text).get("description", "")
        except tomllib.TOMLDecodeError:
            description = "(unreadable: TOML syntax error)"
        out.append((name, str(description)))
    return sorted(out)


def load_toml(
    name_or_path: str,
    package: str,
    what: str,
    short: str,
    error: Callable[[str], Exception],
) -> tuple[dict[str, Any], str]:
    """(table, source) of a bundled file by name, or of a ``.toml`` file by path.

    ``what`` names the kind in messages ("scenario", "fault plan"), ``short`` in the
    phrase "a bundled <short>" ("scenario", "plan"); every failure
    (unknown name, unreadable file, TOML syntax) raises ``error(message)``.
    """
    bundled = bundled_texts(package)
    path = Path(name_or_path)
    if name_or_path in bundled:
        text, source = bundled[name_or_path], name_or_path
    elif name_or_path.endswith(".toml") or path.is_file() or len(path.parts) > 1:
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise error(
                f"{what} file {name_or_path!r}: cannot read it ({exc}) "
                f"(give an existing .toml file or a bundled {short} name)"
            ) from None
        source = name_or_path
    else:
        raise error(
            f"{what} {name_or_path!r}: not a bundled {short} nor a .toml file "
            f"(bundled: {', '.join(sorted(bundled))})"
        )
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise error(
            f"{what} file {source!r}: TOML syntax error: {exc} (fix the file's syntax)"
        ) from None

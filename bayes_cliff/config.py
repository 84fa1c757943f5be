"""Named model configurations (``models/NAME.toml``).

A configuration is a TOML file with one table per stage: ``[grid]``, ``[priors]``, ``[fit]``,
``[rollout]``, ``[lstm]``. Each stage module owns the defaults of its own table; this module only
reads the file and merges the user's values over those defaults, refusing unknown keys.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from bayes_cliff.errors import InputError


def load(path: str | Path | None) -> dict[str, dict[str, Any]]:
    """Read a model TOML into ``{section: {key: value}}``; ``None`` gives ``{}``."""
    if path is None:
        return {}
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "model configuration not found")
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise InputError(str(path), f"not valid TOML ({err})") from None
    for name, section in data.items():
        if name in ("name", "description"):
            continue
        if not isinstance(section, dict):
            raise InputError(str(path), f"top-level key {name!r} must be a table like [{name}]")
    return data


def section[T](config: dict[str, dict[str, Any]], name: str, defaults: T, path: str = "<model>") -> T:
    """Return the dataclass ``defaults`` with the values of table ``[name]`` put over it."""
    values = config.get(name, {})
    known = {f.name for f in dataclasses.fields(defaults)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise InputError(path, f"[{name}] has unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    for f in dataclasses.fields(defaults):
        if f.name in values and not _type_ok(values[f.name], f.type):
            raise InputError(path, f"[{name}] {f.name} = {values[f.name]!r} is not of type {_type_name(f)}")
    return dataclasses.replace(defaults, **values)


#: annotation word -> the TOML value types it accepts (an int is a valid float; a bool is not a number)
_ACCEPTS = {"float": (int, float), "int": (int,), "str": (str,), "bool": (bool,)}


def _words(annotation) -> list[str]:
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    return [w.strip() for w in text.split("|")]


def _type_name(f) -> str:
    return " or ".join(w for w in _words(f.type) if w != "None")


def _type_ok(value, annotation) -> bool:
    """Whether a TOML value fits a field annotated ``annotation`` (unknown annotations are not checked)."""
    words = [w for w in _words(annotation) if w != "None"]
    if not words or any(w not in _ACCEPTS for w in words):
        return True
    if isinstance(value, bool):
        return "bool" in words
    return any(isinstance(value, _ACCEPTS[w]) for w in words)

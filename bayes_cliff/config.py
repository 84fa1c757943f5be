"""Named model configurations (``models/NAME.toml``) and the one loader that validates them.

A configuration is a TOML file with ``name``, ``description`` and one table per stage: ``[grid]``, ``[priors]``,
``[fit]``, ``[rollout]``, ``[lstm]``. Each stage owns the dataclass of its table (:data:`TABLES` names them); this
module reads the file, refuses unknown tables and keys and values of the wrong type, and puts the file's values
over the dataclass defaults. The files of the top-level ``models/`` folder ship as package data
(``bayes_cliff.models``): :func:`load` finds them by name (``load("atc-paper")``), and the ``[rollout]`` tables of
those files *are* the prediction presets (:mod:`bayes_cliff.prediction.settings`).

No JAX here: the stage dataclasses are imported only when a table is validated.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bayes_cliff.errors import InputError

#: table -> "module:dataclass" whose fields are the table's keys (imported when a table is validated)
TABLES = {
    "grid": "bayes_cliff.maps.fit:GridSettings",
    "priors": "bayes_cliff.maps.priors:Priors",
    "fit": "bayes_cliff.maps.fit:FitSettings",
    "rollout": "bayes_cliff.prediction.settings:RolloutTable",
    "lstm": "bayes_cliff.prediction.lstm.settings:LSTMSettings",
}
#: top-level keys that are text, not tables
TEXT_KEYS = ("name", "description")


# ------------------------------------------------------------------------------------------------ files
def model_names() -> tuple[str, ...]:
    """Names of the configurations shipped in ``bayes_cliff.models`` (the top-level ``models/`` folder)."""
    return tuple(sorted(p.name[: -len(".toml")] for p in _models_folder().iterdir() if p.name.endswith(".toml")))


def model_path(name: str):
    """The shipped ``models/<name>.toml`` (an importlib.resources Traversable); InputError if there is none."""
    path = _models_folder() / f"{name}.toml"
    if not path.is_file():
        raise InputError(f"{name}.toml", f"no shipped model configuration {name!r}; known: {', '.join(model_names())}")
    return path


@functools.cache
def _models_folder():
    from importlib import resources

    try:
        return resources.files("bayes_cliff.models")
    except ModuleNotFoundError:  # pragma: no cover - a source checkout that is not installed
        return Path(__file__).resolve().parents[1] / "models"


def load(source: str | Path | Mapping | None) -> dict[str, Any]:
    """Read a model TOML into ``{table: {key: value}}`` (plus ``name``/``description``).

    ``source``: a TOML path, the name of a shipped configuration (``"atc-paper"``, when no such file exists), an
    already loaded mapping (returned as a dict) or ``None`` (``{}``). Only the file's shape is checked here;
    :func:`check` validates every table, :func:`table` one.
    """
    if source is None:
        return {}
    if isinstance(source, Mapping):
        return dict(source)
    path = Path(source)
    if not path.is_file():
        if path.suffix or len(path.parts) != 1 or str(source) not in model_names():
            raise InputError(str(path), "model configuration not found")
        return _parse(model_path(str(source)).read_bytes(), f"models/{source}.toml")
    return _parse(path.read_bytes(), str(path))


def _parse(raw: bytes, where: str) -> dict[str, Any]:
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InputError(where, f"not valid TOML ({err})") from None
    for name, section in data.items():
        if name in TEXT_KEYS:
            continue
        if not isinstance(section, dict):
            raise InputError(where, f"top-level key {name!r} must be a table like [{name}]")
    return data


def source_of(source: str | Path | Mapping | None) -> str:
    """How errors name a configuration: the path, ``models/<name>.toml`` or ``<model>`` for a mapping."""
    if source is None or isinstance(source, Mapping):
        return "<model>"
    return str(source) if Path(source).is_file() or str(source) not in model_names() else f"models/{source}.toml"


# ------------------------------------------------------------------------------------------------ validation
def defaults_of(name: str):
    """The default dataclass instance of table ``name`` (:data:`TABLES`)."""
    if name not in TABLES:
        raise KeyError(name)
    module, attr = TABLES[name].split(":")
    return getattr(importlib.import_module(module), attr)()


def check(config: Mapping[str, Any], source: str = "<model>") -> dict[str, Any]:
    """Validate every table of a loaded configuration; returns ``{table: dataclass}`` for the tables it has."""
    unknown = sorted(set(config) - set(TABLES) - set(TEXT_KEYS))
    if unknown:
        raise InputError(source, f"unknown table(s) {', '.join(unknown)}; known: {', '.join(TABLES)}")
    return {name: table(config, name, source=source) for name in TABLES if name in config}


def table(config: Mapping[str, Any], name: str, defaults=None, source: str = "<model>"):
    """Table ``[name]`` validated against its dataclass (default: :data:`TABLES`'s) and put over ``defaults``."""
    return section(config, name, defaults_of(name) if defaults is None else defaults, source)


def section[T](config: Mapping[str, Any], name: str, defaults: T, path: str = "<model>") -> T:
    """Return the dataclass ``defaults`` with the values of table ``[name]`` put over it (lists become tuples
    for tuple fields); InputError naming ``path`` for an unknown key or a value of the wrong type."""
    values = dict(config.get(name, {}))
    known = {f.name for f in dataclasses.fields(defaults)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise InputError(path, f"[{name}] has unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    hints = _hints(type(defaults))
    for f in dataclasses.fields(defaults):
        if f.name not in values:
            continue
        annotation = hints.get(f.name, f.type)
        if not _type_ok(values[f.name], annotation):
            raise InputError(path, f"[{name}] {f.name} = {values[f.name]!r} is not of type {_type_name(annotation)}")
        if isinstance(values[f.name], list):
            values[f.name] = tuple(values[f.name])
    return dataclasses.replace(defaults, **values)


# ------------------------------------------------------------------------------------------------ types
#: type -> the TOML value types it accepts (an int is a valid float; a bool is not a number)
_ACCEPTS = {float: (int, float), int: (int,), str: (str,), bool: (bool,)}


def _hints(cls) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 (an annotation that does not resolve is not checked)
        return {}


def _options(annotation) -> list:
    """The non-None alternatives of ``X | Y | None``."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        return [a for a in typing.get_args(annotation) if a is not type(None)]
    return [annotation]


def _type_name(annotation) -> str:
    return " or ".join(getattr(a, "__name__", str(a)) for a in _options(annotation))


def _type_ok(value, annotation) -> bool:
    """Whether a TOML value fits a field annotated ``annotation`` (annotations it does not know are not checked)."""
    for option in _options(annotation):
        if typing.get_origin(option) is tuple:
            args = [a for a in typing.get_args(option) if a is not Ellipsis]
            if isinstance(value, list) and (not args or all(_type_ok(v, args[0]) for v in value)):
                return True
        elif option in _ACCEPTS:
            if isinstance(value, bool) and option is not bool:
                continue
            if isinstance(value, _ACCEPTS[option]):
                return True
        else:
            return True
    return False

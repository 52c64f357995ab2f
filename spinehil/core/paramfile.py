"""Parameter and protocol files: TOML with units in the keys, validated against a schema.

One home for reading human-facing data files (PyBaMM/pvlib style): a file is
a tree of tables whose keys are ``"name [unit]"``; a schema names every
section and key with its dimension; loading converts to SI and raises
:class:`~spinehil.core.errors.ParameterError` naming the file, section and key for
an unknown or misspelled key (with a suggestion), a missing or wrong unit, a
non-finite or non-numeric value, a missing key or section.

Schema values: a dimension name of :mod:`spinehil.core.units` (a number with a
unit), ``None`` (a dimensionless number, no unit allowed), ``("vec", dim)`` or
``("vec", dim, n)`` (a list of n numbers, default 3), a tuple of strings (one
of them), ``str`` (any string). Section names may hold ``*`` wildcards.
"""

from __future__ import annotations

import copy
import difflib
import fnmatch
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from spinehil.core.errors import ParameterError
from spinehil.core.units import split_key, to_si


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, dict[str, Any]]:
    """TOML tree -> {section path: {key: value}} for the leaf tables."""
    out: dict[str, dict[str, Any]] = {}
    leaves = {k: v for k, v in tree.items() if not isinstance(v, dict)}
    if leaves:
        out[prefix] = leaves
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else k))
    return out


def suggest(name: str, options) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _convert(section: str, key: str, value: Any, spec: Any, where: str) -> Any:
    name, unit = split_key(key)
    label = f"{where}: [{section}] {key!r}"
    if spec is str:
        if not isinstance(value, str):
            raise ParameterError(f"{label} must be a string, got {value!r}")
        return value
    is_vec = isinstance(spec, tuple) and spec[0] == "vec"
    if isinstance(spec, tuple) and not is_vec:
        if value not in spec:
            raise ParameterError(f"{label} = {value!r}: expected one of {', '.join(spec)}")
        return value
    dimension = spec[1] if is_vec else spec
    n = spec[2] if is_vec and len(spec) > 2 else 3
    values = value if is_vec else [value]
    if is_vec and (not isinstance(value, list) or len(value) != n):
        raise ParameterError(f"{label} must be a list of {n} numbers, got {value!r}")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ParameterError(f"{label} must be a number, got {v!r}")
        if not math.isfinite(v):
            raise ParameterError(f"{label} = {v!r} is not finite")
    if dimension is None:
        if unit not in (None, "", "-"):
            raise ParameterError(f"{label} is dimensionless and takes no unit, got [{unit}]")
        si = [float(v) for v in values]
    else:
        if unit is None:
            raise ParameterError(f"{label} has no unit; write it as '{name} [unit]' ({dimension})")
        si = [to_si(float(v), unit, dimension, label) for v in values]
    return np.array(si) if is_vec else si[0]


def _apply_overrides(tree: dict, overrides: Mapping[str, Any], where: str) -> None:
    """Override ``"section.key [unit]" = value`` entries of a raw TOML tree in place."""
    for path, value in overrides.items():
        *sections, key = path.split(".")
        name, _ = split_key(key)
        table = tree
        for s in sections:
            if not isinstance(table.get(s), dict):
                raise ParameterError(f"override {path!r}: no section {s!r} in {where}")
            table = table[s]
        existing = [k for k in table if split_key(k)[0] == name]
        if not existing:
            raise ParameterError(
                f"override {path!r}: no key {name!r} in [{'.'.join(sections)}] of {where}"
                + suggest(name, [split_key(k)[0] for k in table])
            )
        del table[existing[0]]
        table[key] = value


def _schema_for(section: str, schema: Mapping[str, Any]) -> Any:
    if section in schema:
        return schema[section]
    for pattern, spec in schema.items():
        if "*" in pattern and fnmatch.fnmatchcase(section, pattern):
            return spec
    return None


def load_toml(path: str | Path, what: str = "file") -> dict:
    """A TOML file as a dict; ParameterError naming the file if it is missing,
    unreadable or not TOML (one home for the human-facing files' loading)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ParameterError(f"{what} not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path}: not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError(f"{path}: cannot read: {exc}") from None


def read_tables(path: str | Path, schema: Mapping[str, Mapping[str, Any]],
                overrides: Mapping[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """Read a TOML file, apply ``{"section.key [unit]": value}`` overrides (file units),
    validate against ``schema`` and return {section: {key name: SI value}}.

    Concrete schema sections are required; wildcard sections may appear any
    number of times (including none).
    """
    path = Path(path)
    where = str(path)
    tree = load_toml(path)
    if overrides:
        tree = copy.deepcopy(tree)
        _apply_overrides(tree, overrides, where)
    raw = _flatten(tree)
    vals: dict[str, dict[str, Any]] = {}
    for section, table in raw.items():
        spec = _schema_for(section, schema)
        if spec is None:
            raise ParameterError(f"{where}: unknown section [{section}]" + suggest(section, schema))
        got: dict[str, Any] = {}
        for key, value in table.items():
            name, _ = split_key(key)
            if name not in spec:
                raise ParameterError(f"{where}: [{section}] unknown key {key!r}" + suggest(name, spec))
            if name in got:
                raise ParameterError(f"{where}: [{section}] key {name!r} given twice")
            got[name] = _convert(section, key, value, spec[name], where)
        missing = [k for k in spec if k not in got]
        if missing:
            raise ParameterError(f"{where}: [{section}] missing key(s) {', '.join(missing)}")
        vals[section] = got
    for section in schema:
        if "*" not in section and section not in vals:
            raise ParameterError(f"{where}: missing section [{section}]")
    return vals

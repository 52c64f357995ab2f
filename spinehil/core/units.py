"""Unit-bearing keys of human-facing files: ``"name [unit]"`` -> SI.

One home for unit conversion. Human-facing files (parameter sets, protocols,
reports) may use the thesis units (mm, deg, bar, N/mm, Nm/deg); code is SI.
"""

from __future__ import annotations

import math
import re

from spinehil.core.errors import InputError, ParameterError

# unit string -> (dimension, factor to SI)
UNITS: dict[str, tuple[str, float]] = {
    "m": ("length", 1.0),
    "mm": ("length", 1e-3),
    "rad": ("angle", 1.0),
    "deg": ("angle", math.pi / 180.0),
    "kg": ("mass", 1.0),
    "kg m^2": ("inertia", 1.0),
    "kg cm^2": ("inertia", 1e-4),
    "N": ("force", 1.0),
    "kN": ("force", 1e3),
    "Nm": ("moment", 1.0),
    "N/m": ("stiffness", 1.0),
    "N/mm": ("stiffness", 1e3),
    "N/m^2": ("quadratic_stiffness", 1.0),
    "N/mm^2": ("quadratic_stiffness", 1e6),
    "Nm/rad": ("rotational_stiffness", 1.0),
    "Nm/deg": ("rotational_stiffness", 180.0 / math.pi),
    "Ns/m": ("damping", 1.0),
    "Ns/mm": ("damping", 1e3),
    "Nms/rad": ("rotational_damping", 1.0),
    "Nms/deg": ("rotational_damping", 180.0 / math.pi),
    "Pa": ("pressure", 1.0),
    "kPa": ("pressure", 1e3),
    "bar": ("pressure", 1e5),
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "Hz": ("frequency", 1.0),
    "1/s": ("frequency", 1.0),
    "V": ("voltage", 1.0),
    "K": ("temperature", 1.0),
    "m^2": ("area", 1.0),
    "cm^2": ("area", 1e-4),
    "N/bar": ("area", 1e-5),          # force per pressure = effective area
    "m^3": ("volume", 1.0),
    "cm^3": ("volume", 1e-6),
    "l/(s bar)": ("sonic_conductance", 1e-3 / 1e5),   # ISO 6358 C [m^3/(s Pa)]
    "bar/s": ("pressure_rate", 1e5),
}

_KEY = re.compile(r"^\s*(?P<name>[^\[\]]+?)\s*(\[(?P<unit>[^\[\]]*)\])?\s*$")


def split_key(key: str) -> tuple[str, str | None]:
    """Split ``"k_x_plus [N/mm]"`` into ``("k_x_plus", "N/mm")``; no unit -> None."""
    m = _KEY.match(key)
    if m is None:
        raise ParameterError(f"malformed key {key!r}: expected 'name [unit]'")
    unit = m.group("unit")
    return m.group("name"), (unit.strip() if unit is not None else None)


def to_si(value: float, unit: str, dimension: str, where: str) -> float:
    """Convert ``value`` given in ``unit`` to SI, checking it has ``dimension``."""
    if unit not in UNITS:
        raise ParameterError(f"{where}: unknown unit [{unit}]; known: {', '.join(sorted(UNITS))}")
    dim, factor = UNITS[unit]
    if dim != dimension:
        allowed = sorted(u for u, (d, _) in UNITS.items() if d == dimension)
        raise ParameterError(
            f"{where}: unit [{unit}] is a {dim}, expected a {dimension} ({', '.join(allowed)})"
        )
    return value * factor


_NUMBER = re.compile(r"^\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*$")


def parse_finite(text: str, label: str, hint: str = "", bound: float | None = None) -> float:
    """A finite decimal number from text (``12``, ``-1.5e3``; not ``1_000``, ``inf``, ``nan`` or
    hexadecimal), at most ``bound`` in magnitude if given; InputError naming ``label`` otherwise."""
    if text.strip().lstrip("+-").lower() in ("inf", "infinity", "nan"):
        raise InputError(f"{label}: {text!r} is not finite")
    if not _NUMBER.match(text):
        raise InputError(f"{label}: {text!r} is not a number (a decimal number such as 12 or -1.5e3){hint}")
    x = float(text)
    if not math.isfinite(x):
        raise InputError(f"{label}: {text!r} is not finite")
    if bound is not None and abs(x) > bound:
        raise InputError(f"{label}: {text!r} is beyond +-{bound:g}{hint}")
    return x

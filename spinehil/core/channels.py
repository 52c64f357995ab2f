"""Measured-data channels: CSV files whose header names each channel with its unit.

One home for the channel vocabulary of the rig's data files (identification,
recordings, residual analysis). A header looks like

    t [s],u1 [V],p1 [bar],s1 [mm],Q1 [N]

Known channels (i = 1..6 is the actuator):

| channel | quantity | SI unit | also accepted |
|---|---|---|---|
| `t` | time | s | ms |
| `u{i}` | valve voltage | V | mV |
| `p{i}` | muscle pressure (relative) | Pa | bar, kPa |
| `s{i}` | actuator stroke from the operating point | m | mm |
| `Q{i}` | actuator force, push positive | N | kN |
| `x`, `y`, `z` | TCP position | m | mm |
| `phix`, `phiy`, `phiz` | TCP Bryant angles | rad | deg |
| `Fx`, `Fy`, `Fz` | TCP force | N | kN |
| `Mx`, `My`, `Mz` | TCP moment | Nm | |
| `psup` | supply pressure (relative) | Pa | bar, kPa |

Reading converts every column to SI. An unknown channel or unit, a missing
unit, a repeated channel, a non-numeric cell or a non-finite sample is an
error that names the file, the line and the channel.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError, ParameterError
from spinehil.core.files import write_atomic
from spinehil.core.units import UNITS, parse_finite, split_key

# unit conversions beyond spinehil.core.units for channels
_EXTRA_UNITS = {"V": ("voltage", 1.0), "mV": ("voltage", 1e-3)}
_CHANNEL_DIMENSIONS = [
    (re.compile(r"^t$"), "time"),
    (re.compile(r"^u[1-6]$"), "voltage"),
    (re.compile(r"^p[1-6]$"), "pressure"),
    (re.compile(r"^s[1-6]$"), "length"),
    (re.compile(r"^Q[1-6]$"), "force"),
    (re.compile(r"^(x|y|z)$"), "length"),
    (re.compile(r"^phi(x|y|z)$"), "angle"),
    (re.compile(r"^F(x|y|z)$"), "force"),
    (re.compile(r"^M(x|y|z)$"), "moment"),
    (re.compile(r"^psup$"), "pressure"),
]


def channel_dimension(name: str) -> str | None:
    """The physical dimension of a known channel name, else None."""
    for pattern, dim in _CHANNEL_DIMENSIONS:
        if pattern.match(name):
            return dim
    return None


def unit_factor(channel: str, unit: str | None, where: str) -> float:
    """Factor from the file's unit to SI for a channel; errors name channel and unit."""
    dim = channel_dimension(channel)
    if dim is None:
        raise InputError(f"{where}: unknown channel {channel!r}; known: t, u1..u6, p1..p6, s1..s6, "
                         f"Q1..Q6, x, y, z, phix, phiy, phiz, Fx, Fy, Fz, Mx, My, Mz, psup")
    if unit is None or unit == "":
        raise InputError(f"{where}: channel {channel!r} has no unit; write it as '{channel} [unit]'")
    table = {**UNITS, **_EXTRA_UNITS}
    if unit not in table:
        raise InputError(f"{where}: channel {channel!r}: unknown unit [{unit}]")
    udim, factor = table[unit]
    if udim != dim:
        allowed = sorted(u for u, (d, _) in table.items() if d == dim)
        raise InputError(f"{where}: channel {channel!r} is a {dim}; [{unit}] is a {udim} "
                         f"(use one of {', '.join(allowed)})")
    return factor


@dataclass
class Channels:
    """Columns of a data file in SI units, by channel name; ``units`` as in the file."""

    data: dict[str, np.ndarray]
    units: dict[str, str] = field(default_factory=dict)
    source: str = ""

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.data:
            raise InputError(f"{self.source}: channel {name!r} missing (has {', '.join(self.data)})")
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def __len__(self) -> int:
        return len(next(iter(self.data.values()))) if self.data else 0


def parse_header(keys, where: str) -> tuple[list[str], list[float], list[str]]:
    """Header entries ``name [unit]`` -> (names, SI factors, units); errors name the entry."""
    names, factors, units = [], [], []
    for col, key in enumerate(keys):
        try:
            name, unit = split_key(key)
        except ParameterError as exc:
            raise InputError(f"{where}: header column {col + 1} ({key!r}): {exc}") from None
        if name in names:
            raise InputError(f"{where}: channel {name!r} appears twice in the header")
        factors.append(unit_factor(name, unit, where))
        names.append(name)
        units.append(unit)
    return names, factors, units


def read_csv(path: str | Path) -> Channels:
    """Read a channel CSV (header of ``name [unit]``), converting every column to SI."""
    path = Path(path)
    where = str(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except OSError as exc:
        raise InputError(f"{where}: cannot read: {exc}") from None
    except UnicodeDecodeError as exc:
        line = path.read_bytes()[:exc.start].count(b"\n") + 1
        raise InputError(f"{where}: line {line}: not UTF-8 text (byte {exc.object[exc.start]:#04x}); "
                         "a channel CSV is UTF-8 or ASCII") from None
    except csv.Error as exc:
        raise InputError(f"{where}: not a CSV file: {exc}") from None
    if len(rows) < 2:
        raise InputError(f"{where}: needs a header line and at least one data line")
    names, factors, _ = parse_header(rows[0], where)
    values = np.empty((len(rows) - 1, len(names)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(names):
            raise InputError(f"{where}: line {i} has {len(row)} values, the header {len(names)} channels")
        for j, cell in enumerate(row):
            values[i - 2, j] = parse_finite(cell, f"{where}: line {i}, channel {names[j]!r}") * factors[j]
    units = {n: split_key(k)[1] for n, k in zip(names, rows[0])}
    return Channels({n: values[:, j] for j, n in enumerate(names)}, units, where)


# units and resolution a record is written in, per dimension
_CSV_UNITS = {
    "time": ("s", 1.0, "%.5f"),
    "voltage": ("V", 1.0, "%.6f"),
    "pressure": ("bar", 1e-5, "%.7f"),
    "length": ("mm", 1e3, "%.7f"),
    "angle": ("deg", 180.0 / math.pi, "%.7f"),
    "force": ("N", 1.0, "%.5f"),
    "moment": ("Nm", 1.0, "%.7f"),
}


def write_csv(channels: Mapping[str, Iterable[float]], path: str | Path) -> None:
    """Write SI channels as a channel CSV in human units, atomically.

    Header ``t [s],u1 [V],p1 [bar],s1 [mm],Q1 [N]`` (pose in mm and deg,
    forces in N, moments in Nm), columns in the dict's order; readable by
    :func:`spinehil.core.channels.read_csv` (which converts back to SI). Resolution:
    1e-5 s, 1e-6 V, 1e-7 bar, 1e-7 mm, 1e-7 deg, 1e-5 N, 1e-7 Nm. Unknown
    channels, unequal lengths or non-finite samples are an :class:`InputError`.
    """
    names = list(channels)
    if not names:
        raise InputError("write_csv: no channels")
    cols, header, fmts = [], [], []
    for name in names:
        dim = channel_dimension(name)
        if dim is None:
            raise InputError(f"write_csv: unknown channel {name!r}")
        unit, factor, fmt = _CSV_UNITS[dim]
        x = np.asarray(channels[name], dtype=float).ravel()
        if not np.all(np.isfinite(x)):
            raise InputError(f"write_csv: channel {name!r} has non-finite samples")
        cols.append(x * factor)
        header.append(f"{name} [{unit}]")
        fmts.append(fmt)
    if len({len(c) for c in cols}) != 1:
        raise InputError(f"write_csv: channels differ in length ({sorted({len(c) for c in cols})})")
    table = np.column_stack(cols)
    write_atomic(path, lambda tmp: np.savetxt(tmp, table, fmt=fmts, delimiter=",",
                                              header=",".join(header), comments=""))

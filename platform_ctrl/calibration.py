"""Sensor calibration: what a rig's force, pressure and stroke sensors read, and its inverse.

A calibration file (TOML, units in the keys; docs/interfaces.md "Sensor calibration file")
states each channel's characteristic as the sensor's own error::

    measured(t) = gain * true(t - delay) + offset

per channel ``Q1..Qn`` (load cells [N]), ``p1..pn`` (pressure [Pa]), ``s1..sn``
(stroke [m]); a channel not named reads true (gain 1, offset 0, no delay). An optional
``[load_cell]`` table replaces the per-channel force gains by a linear map of all the
load cells, ``Q_measured = matrix Q_true + offsets`` (cross-talk). The controllers apply
the inverse to every sample (:meth:`Corrector.__call__`): the static part exactly, a
delay by first-order prediction (the channel's filtered rate times the delay). A rig
can also be given a calibration's forward map (:class:`MiscalibratedRig`), a sensor error
its controller's models do not know (``spinehil bench close-loop``).

``spinehil residual --report DIR`` writes ``DIR/augmented/calibration.toml`` from the
sensor effects it finds; :func:`find` picks it up from a ``--models DIR``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from platform_ctrl.signals import Measurement
from spinehil.core.errors import InputError, ParameterError
from spinehil.core.files import write_text
from spinehil.core.units import split_key, to_si

FILE_NAME = "calibration.toml"          # its name inside a models folder
# channel prefix -> (Measurement field, row in the arrays, dimension, file unit, SI -> file unit)
QUANTITIES = {"Q": ("Q", 0, "force", "N", 1.0), "p": ("p", 1, "pressure", "bar", 1e-5),
              "s": ("s", 2, "length", "mm", 1e3)}
MIN_FILTER_S = 2e-3                     # [s] shortest time constant of the rate a delay predicts with


@dataclass(frozen=True)
class Calibration:
    """Per channel: measured = gain * true(t - delay) + offset (SI). Rows Q, p, s; columns actuators.

    ``load_cell``: (n, n) matrix or None; where given, the force channels read
    ``load_cell @ Q_true + offset`` (their gains are not used)."""

    gain: np.ndarray                       # (3, n)
    offset: np.ndarray                     # (3, n) [N, Pa, m]
    delay: np.ndarray                      # (3, n) [s]
    load_cell: np.ndarray | None = None    # (n, n)
    source: str = ""
    # the valves' effects the controller compensates, from the augmented actuator models of a
    # models folder (not the calibration file): per actuator a dead band (centre, width) [V]
    # (nan where none) and the valve input's delay [s]
    dead_band: np.ndarray | None = None    # (n, 2)
    input_delay: np.ndarray | None = None  # (n,)

    @property
    def n(self) -> int:
        return self.gain.shape[1]

    @classmethod
    def identity(cls, n: int = 6, source: str = "") -> "Calibration":
        return cls(np.ones((3, n)), np.zeros((3, n)), np.zeros((3, n)), None, source)

    @classmethod
    def from_channels(cls, channels: dict[str, dict], n: int = 6, load_cell=None, source: str = "") -> "Calibration":
        """From ``{"Q1": {"gain": 1.05, "offset": 0.8 [SI], "delay": 0.0 [s]}, ...}``."""
        c = cls.identity(n, source)
        for name, d in channels.items():
            q, i = _channel(name, n, "calibration")
            row = QUANTITIES[q][1]
            c.gain[row, i] = float(d.get("gain", 1.0))
            c.offset[row, i] = float(d.get("offset", 0.0))
            c.delay[row, i] = float(d.get("delay", 0.0))
        lc = None if load_cell is None else np.asarray(load_cell, float)
        out = cls(c.gain, c.offset, c.delay, lc, source)
        out.check("calibration")
        return out

    def check(self, where: str) -> None:
        if not (np.all(np.isfinite(self.gain)) and np.all(np.isfinite(self.offset))
                and np.all(np.isfinite(self.delay))):
            raise ParameterError(f"{where}: gains, offsets and delays must be finite")
        if np.any(self.gain <= 0.0):
            raise ParameterError(f"{where}: a gain must be positive (got {self.gain[self.gain <= 0][0]!r})")
        if np.any(self.delay < 0.0) or np.any(self.delay > 0.1):
            raise ParameterError(f"{where}: a delay must lie in 0-100 ms")
        if self.load_cell is not None:
            if self.load_cell.shape != (self.n, self.n) or not np.all(np.isfinite(self.load_cell)):
                raise ParameterError(f"{where}: [load_cell] matrix must be {self.n} x {self.n} finite numbers")
            if np.linalg.cond(self.load_cell) > 1e6:
                raise ParameterError(f"{where}: [load_cell] matrix is singular (cannot be inverted)")

    def first(self, n: int) -> "Calibration":
        """The calibration of the first n actuators (a test bed carries actuator 1)."""
        if n == self.n:
            return self
        if n > self.n or (self.load_cell is not None and np.any(self.load_cell[:n, n:])):
            raise InputError(f"calibration {self.source}: cannot take {n} of its {self.n} actuators apart")
        lc = None if self.load_cell is None else self.load_cell[:n, :n]
        return Calibration(self.gain[:, :n], self.offset[:, :n], self.delay[:, :n], lc, self.source,
                           None if self.dead_band is None else self.dead_band[:n],
                           None if self.input_delay is None else self.input_delay[:n])

    def valve_command(self, u_V: np.ndarray) -> np.ndarray:
        """The valve command [V] that makes a valve with a dead band (centre c, width w) act as
        ``u_V`` would without one: the inverse dead band, u = c + sign(u_V - c) (|u_V - c| + w/2)
        (the dead band of :func:`spinehil.residual.effects.dead_band` undone); unchanged where
        no dead band was found."""
        u = np.array(u_V, float)
        if self.dead_band is None:
            return u
        c, w = self.dead_band[:, 0], self.dead_band[:, 1]
        on = np.isfinite(c) & np.isfinite(w) & (w > 0)
        d = u - np.where(on, c, 0.0)
        return np.where(on & (d != 0.0), np.where(on, c, 0.0) + np.sign(d) * (np.abs(d) + 0.5 * np.where(on, w, 0.0)), u)

    @property
    def lead_s(self) -> float:
        """The target preview [s] that covers the valve inputs' delays (their largest)."""
        return 0.0 if self.input_delay is None or not len(self.input_delay) else float(np.max(self.input_delay))

    @property
    def is_identity(self) -> bool:
        return (self.load_cell is None and np.all(self.gain == 1.0) and np.all(self.offset == 0.0)
                and np.all(self.delay == 0.0))

    # -- the static maps (no delay)
    def _forward(self, q: str, x: np.ndarray) -> np.ndarray:
        row = QUANTITIES[q][1]
        if q == "Q" and self.load_cell is not None:
            return self.load_cell @ x + self.offset[row]
        return self.gain[row] * x + self.offset[row]

    def _inverse(self, q: str, y: np.ndarray) -> np.ndarray:
        row = QUANTITIES[q][1]
        if q == "Q" and self.load_cell is not None:
            return np.linalg.solve(self.load_cell, y - self.offset[row])
        return (y - self.offset[row]) / self.gain[row]

    def distort(self, meas: Measurement) -> Measurement:
        """What sensors with this characteristic read for the true sample ``meas`` (the
        static part; a rig's delay is :class:`MiscalibratedRig`'s)."""
        self._fits(meas)
        return meas._replace(**{f: self._forward(q, np.asarray(getattr(meas, f), float))
                                for q, (f, *_ ) in QUANTITIES.items()})

    def correct(self, meas: Measurement) -> Measurement:
        """The true sample estimated from the measured one, the static part (gain, offset,
        load-cell map) inverted."""
        self._fits(meas)
        return meas._replace(**{f: self._inverse(q, np.asarray(getattr(meas, f), float))
                                for q, (f, *_ ) in QUANTITIES.items()})

    def corrector(self) -> "Corrector":
        """A stateful corrector of successive samples (also predicts across the delays)."""
        return Corrector(self)

    def _fits(self, meas: Measurement) -> None:
        if len(meas.Q) != self.n:
            raise InputError(f"calibration {self.source or ''}: for {self.n} actuators, the sample has "
                             f"{len(meas.Q)}")

    # -- the file
    @classmethod
    def load(cls, path: str | Path, n: int = 6) -> "Calibration":
        """Read a calibration file; errors name the file, the table and the key."""
        from spinehil.core.paramfile import load_toml
        path = Path(path)
        where = str(path)
        tree = load_toml(path, "calibration file")
        channels: dict[str, dict] = {}
        load_cell = None
        for name, table in tree.items():
            if name == "meta":
                continue
            if not isinstance(table, dict):
                raise ParameterError(f"{where}: {name!r} must be a table ([{name}])")
            if name == "load_cell":
                load_cell = _load_cell(table, n, where)
                continue
            q, _ = _channel(name, n, where)
            dim, unit = QUANTITIES[q][2], QUANTITIES[q][3]
            d: dict = {}
            for key, val in table.items():
                k, u = split_key(key)
                label = f"{where}: [{name}] {key!r}"
                if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val):
                    raise ParameterError(f"{label} must be a finite number")
                if k == "gain":
                    if u is not None:
                        raise ParameterError(f"{label}: a gain has no unit")
                    d["gain"] = float(val)
                elif k == "offset":
                    if u is None:
                        raise ParameterError(f"{label}: give the offset's unit, e.g. \"offset [{unit}]\"")
                    d["offset"] = to_si(float(val), u, dim, label)
                elif k == "delay":
                    if u is None:
                        raise ParameterError(f"{label}: give the delay's unit, e.g. \"delay [ms]\"")
                    d["delay"] = to_si(float(val), u, "time", label)
                else:
                    raise ParameterError(f"{label}: unknown key; expected gain, offset [unit], delay [unit]")
            channels[name] = d
        c = cls.from_channels(channels, n, None, str(path))
        out = cls(c.gain, c.offset, c.delay, load_cell, str(path))
        out.check(where)
        return out

    def save(self, path: str | Path, header: str = "") -> None:
        """Write the calibration file (atomically); only channels that differ from true."""
        lines = [f"# {ln}" for ln in (header or "sensor calibration").splitlines()]
        lines += ["# Each channel: measured = gain * true(t - delay) + offset; a channel not named reads",
                  "# true. The controller applies the inverse to every sample.",
                  "[meta]", 'kind = "sensor calibration"', f"actuators = {self.n}"]
        for q, (_, row, _, unit, fac) in QUANTITIES.items():
            for i in range(self.n):
                g, o, d = self.gain[row, i], self.offset[row, i], self.delay[row, i]
                if q == "Q" and self.load_cell is not None:
                    g = 1.0
                if g == 1.0 and o == 0.0 and d == 0.0:
                    continue
                lines += ["", f"[{q}{i + 1}]"]
                if g != 1.0:
                    lines.append(f"gain = {float(g)!r}")
                if o != 0.0:
                    lines.append(f'"offset [{unit}]" = {float(o * fac)!r}')
                if d != 0.0:
                    lines.append(f'"delay [ms]" = {float(d * 1e3)!r}')
        if self.load_cell is not None:
            lines += ["", "[load_cell]", "# Q_measured = matrix @ Q_true + the Q offsets",
                      "matrix = [" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]"
                                               for r in self.load_cell) + "]"]
        write_text(path, "\n".join(lines) + "\n")


class Corrector:
    """Applies a calibration's inverse to successive samples: the static part, then each
    delayed channel predicted forward by its delay from its rate (low-passed with a time
    constant of the delay, :data:`MIN_FILTER_S` at least)."""

    def __init__(self, cal: Calibration):
        self.cal = cal
        self.delayed = bool(np.any(cal.delay > 0.0))
        self.prev: np.ndarray | None = None
        self.rate = np.zeros_like(cal.gain)
        self.t_prev = math.nan

    def __call__(self, meas: Measurement) -> Measurement:
        m = self.cal.correct(meas)
        if not self.delayed:
            return m
        y = np.stack([np.asarray(m.Q, float), np.asarray(m.p, float), np.asarray(m.s, float)])
        dt = meas.t - self.t_prev if math.isfinite(meas.t) and math.isfinite(self.t_prev) else 1e-3
        if self.prev is not None and dt > 0.0:
            tau = np.maximum(self.cal.delay, MIN_FILTER_S)
            a = dt / (tau + dt)
            self.rate += a * ((y - self.prev) / dt - self.rate)
        self.prev, self.t_prev = y, meas.t
        pred = y + self.cal.delay * self.rate
        return m._replace(Q=pred[0], p=pred[1], s=pred[2])


class MiscalibratedRig:
    """A rig whose sensors read through ``cal``'s forward map (gain, offset, load-cell map,
    delay in whole samples): an error of the rig its controller's models do not know. Every
    other attribute is the wrapped rig's."""

    def __init__(self, rig, cal: Calibration, sample_s: float = 1e-3):
        self._rig, self._cal = rig, cal
        self._lag = np.round(cal.delay / sample_s).astype(int)
        self._hist: list[Measurement] = []

    def __getattr__(self, name):
        return getattr(self._rig, name)

    def _read(self, true: Measurement) -> Measurement:
        out = self._cal.distort(true)
        if not np.any(self._lag):
            return out
        self._hist.append(out)
        depth = int(self._lag.max()) + 1
        del self._hist[:-depth]
        vals = {}
        for q, (f, row, *_ ) in QUANTITIES.items():
            v = np.array(getattr(out, f), float)
            for i, lag in enumerate(self._lag[row]):
                v[i] = getattr(self._hist[max(0, len(self._hist) - 1 - lag)], f)[i]
            vals[f] = v
        return out._replace(**vals)

    def step(self, u_V) -> Measurement:
        self.last = self._read(self._rig.step(u_V))       # the sample as read (a recording's)
        return self.last

    def measure(self) -> Measurement:
        return self._cal.distort(self._rig.measure())


def find(models_dir: str | Path | None) -> Path | None:
    """The calibration file inside a models folder (``DIR/calibration.toml``), or None."""
    if not models_dir:
        return None
    p = Path(models_dir) / FILE_NAME
    return p if p.is_file() else None


def load_for(models_dir: str | Path | None = None, path: str | Path | None = None, n: int = 6) -> Calibration | None:
    """What a controller compensates: the sensor calibration ``path`` if given, else the one
    inside ``models_dir`` (else the sensors read true), with the valves' dead bands and input
    delays of the augmented actuator models in ``models_dir``; None if there is nothing."""
    p = Path(path) if path else find(models_dir)
    cal = Calibration.load(p, n) if p else Calibration.identity(n, "no sensor calibration")
    db, dl = dead_bands(models_dir, n), input_delays(models_dir, n)
    if p is None and not np.isfinite(db).any() and not dl.any():
        return None
    return Calibration(cal.gain, cal.offset, cal.delay, cal.load_cell, cal.source, db, dl)


def _augments(models_dir, n: int):
    """(actuator index, path, [[augment]] table) of the input effects in DIR/actuator_N.toml."""
    from spinehil.core.paramfile import load_toml
    if not models_dir:
        return
    for i in range(n):
        p = Path(models_dir) / f"actuator_{i + 1}.toml"
        if p.is_file():
            for it in load_toml(p).get("augment", []) or []:
                if isinstance(it, dict) and it.get("role") == "input":
                    yield i, p, it


def _hyper(it: dict, name: str, dim: str, where: str) -> float | None:
    for key, val in it.items():
        k, u = split_key(key)
        if k == name and u:
            return to_si(float(val), u, dim, f"{where}: [[augment]] {key!r}")
    return None


def dead_bands(models_dir: str | Path | None, n: int = 6) -> np.ndarray:
    """Per actuator, the valve's dead band (centre, width) [V] the residual analysis added to
    ``DIR/actuator_N.toml`` (an ``[[augment]]`` ``dead_band``, role input); nan where none."""
    out = np.full((n, 2), np.nan)
    for i, p, it in _augments(models_dir, n):
        if it.get("effect") == "dead_band":
            c, w = _hyper(it, "centre", "voltage", str(p)), _hyper(it, "width", "voltage", str(p))
            if c is not None and w is not None:
                out[i] = (c, w)
    return out


def input_delays(models_dir: str | Path | None, n: int = 6) -> np.ndarray:
    """Per actuator, the valve input's transport delay [s] the residual analysis added to
    ``DIR/actuator_N.toml`` (an ``[[augment]]`` ``transport_delay``, role input); 0 where none."""
    out = np.zeros(n)
    for i, p, it in _augments(models_dir, n):
        if it.get("effect") == "transport_delay":
            d = _hyper(it, "delay", "time", str(p))
            if d is not None:
                out[i] = max(out[i], d)
    return out


def _channel(name: str, n: int, where: str) -> tuple[str, int]:
    q, idx = name[:1], name[1:]
    if q not in QUANTITIES or not idx.isdigit() or not 1 <= int(idx) <= n:
        raise ParameterError(f"{where}: unknown channel [{name}]; expected Q1..Q{n}, p1..p{n}, s1..s{n} "
                             f"or load_cell")
    return q, int(idx) - 1


def _load_cell(table: dict, n: int, where: str) -> np.ndarray:
    extra = set(table) - {"matrix"}
    if extra:
        raise ParameterError(f"{where}: [load_cell] unknown key(s) {', '.join(sorted(extra))}; expected matrix")
    M = table.get("matrix")
    try:
        arr = np.array(M, float)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}: [load_cell] matrix must be {n} rows of {n} numbers") from None
    if arr.shape != (n, n):
        raise ParameterError(f"{where}: [load_cell] matrix must be {n} x {n}, got {arr.shape}")
    return arr

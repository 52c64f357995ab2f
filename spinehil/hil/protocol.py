"""Load protocols: the load program of one HIL run, read from a unit-keyed TOML file.

A protocol file (``protocols/*.toml``, schema in ``docs/protocols.md``) names
the run's default mode and load frame, the specimen limits the controller
must enforce, the specimen the simulated rig carries, what the run reports,
and a load program: an optional preload ramped in first, then a list of
segments (ramp, hold, step, ramp_hold, cycle, repeat), then an automatic
unload ramp to zero. :func:`load_protocol` validates all of it before
anything moves and raises :class:`~spinehil.core.errors.ParameterError` naming the
file, the field and what is wrong; the result is a :class:`Protocol` in SI
units whose :meth:`Protocol.target` gives the wrench [N, Nm] at any time.

Semantics (one rule for every segment): the program value starts at zero
(plus the preload once it is ramped in); a ramp, step or ramp_hold moves only
the axes it names, to the values it gives (absolute values of the whole
target, preload included); the other axes keep their value; a ramp_hold
ramps there, holds, and ramps back to where it started. A cycle moves the
axes of its ``[segment.axes.*]`` tables about their value at the cycle's
start: ``v0 + offset + amplitude * wave(2 pi harmonic f tau + phase)``, and
must start without a jump (``offset + amplitude * wave(phase) = 0``); a whole
number of cycles brings it back to its start. Only a ``step`` without ``pt1``
jumps.

Frames: ``segment`` = load on C5 at the K5 origin in K6 axes, signs as thesis
Table 2.1 (+Fx anterior shear, +Fz tension, +My flexion); ``tcp`` = platform
wrench at the TCP in K0 axes (thesis ch. 5).

Checks before anything moves (docs/protocols.md, "Validation"): every load against the declared
specimen limits, which default from the mode where the file leaves an axis out
(:func:`default_limits`); the leg wrench every load needs against the platform's computed wrench
capability (:mod:`platform_ctrl.capability`, this project's signs; a ``segment`` load moved to the
TCP, with either sign, plus the platform's weight); cycle frequency, load rates and the duration
against :data:`MAX_FREQUENCY_HZ`, :data:`MAX_FORCE_RATE_N_PER_S`, :data:`MAX_MOMENT_RATE_NM_PER_S`
and :data:`MAX_DURATION_S`. What the specimen does under the loads (its motion against the motion
limits and the legs' stroke) is :mod:`spinehil.hil.preflight`'s, since it needs the model.
"""

from __future__ import annotations

import bisect
import functools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

import protocols
from spinehil.core.errors import InputError, ParameterError
from spinehil.core.paramfile import suggest
from spinehil.core.units import split_key, to_si


AXES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
AXIS_DIM = {"Fx": "force", "Fy": "force", "Fz": "force", "Mx": "moment", "My": "moment", "Mz": "moment"}
AXIS_UNIT = {a: ("N" if d == "force" else "Nm") for a, d in AXIS_DIM.items()}
MOTION_AXES = ("x", "y", "z", "phix", "phiy", "phiz")
MOTION_DIM = {"x": "length", "y": "length", "z": "length",
              "phix": "angle", "phiy": "angle", "phiz": "angle"}
MOTION_UNIT = {"x": "mm", "y": "mm", "z": "mm", "phix": "deg", "phiy": "deg", "phiz": "deg"}
STIFFNESS_KEYS = {"kx": "stiffness", "ky": "stiffness", "kz": "stiffness",
                  "kphix": "rotational_stiffness", "kphiy": "rotational_stiffness",
                  "kphiz": "rotational_stiffness"}

MODES = ("virtual", "implant", "wrench")
FRAMES = ("segment", "tcp")
SPECIMEN_TYPES = ("shaft", "spring", "c5c6", "elastomeric", "ball_socket")
WAVES = ("sine", "triangle")
SEGMENT_TYPES = ("ramp", "hold", "step", "ramp_hold", "cycle", "repeat")
METRICS = {
    "tracking_rms": "RMS(actual - target) of each wrench axis over the run",
    "max_abs_error": "max |actual - target| of each wrench axis over the run",
    "non_principal_rms": "RMS(actual - target) of the axes the current segment does not move "
                         "(Holsgrove/Costi equivalence test: the off-axis loads)",
    "range_of_motion": "min/max of each displacement axis per phase",
    "settling_time": "per step: time until the measured load stays within the band",
    "overshoot": "per step: peak beyond the final value",
    "steady_state_error": "|actual - target| at the end of each hold or step",
}
DEFAULT_UNLOAD_S = 2.0
# Bounds on every protocol (docs/protocols.md, "Validation"). A cycle faster than 2 Hz is beyond
# what the pneumatic force loop renders (it settles a step in ~0.12 s); a ramp or a cycle may move
# a force at 500 N/s and a moment at 20 Nm/s at most (10x the fastest shipped protocol); a run
# lasts 4 h at most (its recording then takes ~15 GB).
MAX_FREQUENCY_HZ = 2.0
MAX_FORCE_RATE_N_PER_S = 500.0
MAX_MOMENT_RATE_NM_PER_S = 20.0
MAX_DURATION_S = 4 * 3600.0
# Default specimen limits where a protocol does not declare an axis: 1.5 x the platform's design
# ranges of thesis Table 3.1 (the C5-C6 loads and motions the platform was built for).
DEFAULT_LIMIT_FACTOR = 1.5
IMPLANT_FORCE_FACTOR = 3.0
PT1_SETTLE = 5.0            # a PT1 step must last >= 5 time constants (99.3 % of the step)
_TOL = 1e-9


# ------------------------------------------------------------------ public data types

class Phase(NamedTuple):
    name: str
    t_start: float
    t_end: float


@dataclass(frozen=True)
class Limits:
    """Specimen limits the protocol declares; np.inf where an axis is not declared.

    ``wrench``: max |Fx|, |Fy|, |Fz| [N], |Mx|, |My|, |Mz| [Nm];
    ``motion``: max |x|, |y|, |z| [m], |phix|, |phiy|, |phiz| [rad] of the
    specimen (displacement of K5 from its preloaded equilibrium).
    """

    wrench: np.ndarray
    motion: np.ndarray
    defaulted: tuple[str, ...] = ()      # axes the file left out, set by :func:`default_limits`

    def declared(self) -> dict[str, float]:
        """{axis: SI limit} of the declared axes only."""
        out = {a: float(v) for a, v in zip(AXES, self.wrench) if math.isfinite(v)}
        out.update({a: float(v) for a, v in zip(MOTION_AXES, self.motion) if math.isfinite(v)})
        return out

    def violations(self, wrench: Sequence[float] | None = None,
                   motion: Sequence[float] | None = None) -> list[str]:
        """Messages (thesis units) for each axis of ``wrench`` / ``motion`` beyond its limit."""
        out = []
        for vals, names, lim, units in ((wrench, AXES, self.wrench, AXIS_UNIT),
                                        (motion, MOTION_AXES, self.motion, MOTION_UNIT)):
            if vals is None:
                continue
            for a, v, m in zip(names, np.asarray(vals, dtype=float), lim):
                if not abs(v) <= m:       # NaN counts as a violation
                    f = _display_factor(units[a])
                    out.append(f"|{a}| = {abs(v) * f:.4g} {units[a]} beyond the limit {m * f:.4g} {units[a]}")
        return out


@dataclass(frozen=True)
class Specimen:
    """What the simulated rig carries: ``shaft`` (rigid, fixed end effector, thesis 5.3),
    ``spring`` (linear 6x6 ``stiffness`` [N/m, Nm/rad], diagonal), ``c5c6`` (the
    vertebra model, parameter set ``params``), or in implant mode a model implant
    (``elastomeric``, ``ball_socket``: :mod:`vertebra_model.implants`, defaults; ``params``:
    the vertebra parameter set of the tissues the model renders around it, default the
    shipped default set)."""

    type: str
    description: str = ""
    stiffness: np.ndarray | None = None
    params: str | None = None


@dataclass
class _Piece:
    """One primitive of the timeline: value(tau) for tau in [0, t1 - t0]."""

    t0: float
    t1: float
    v0: np.ndarray
    value: Callable[[np.ndarray], np.ndarray]   # tau (n,) -> (n, 6)
    lo: np.ndarray                               # envelope over the piece
    hi: np.ndarray
    phase: str
    axes: tuple[str, ...]                        # axes the piece moves (principal axes)
    source: str                                  # for error messages
    jump: bool = False                           # a step: the value jumps at t0 (no rate bound)
    frequency: float | None = None               # a cycle's frequency [Hz]

    @property
    def v1(self) -> np.ndarray:
        return self.value(np.array([self.t1 - self.t0]))[0]


@dataclass
class Protocol:
    """The load program of one HIL run (SI units). See the module docstring."""

    name: str
    mode: str
    frame: str
    description: str
    limits: Limits
    specimen: Specimen | None
    metrics: list[str]
    preload: np.ndarray
    capability: np.ndarray                       # (6, 2) platform min, max (thesis Table 3.6)
    path: Path | None = None
    _pieces: list[_Piece] = field(default_factory=list, repr=False)

    @property
    def duration(self) -> float:
        return self._pieces[-1].t1 if self._pieces else 0.0

    @property
    def phases(self) -> list[Phase]:
        return [Phase(p.phase, p.t0, p.t1) for p in self._pieces]

    @property
    def envelope(self) -> np.ndarray:
        """(6, 2) min, max of every wrench axis over the whole program."""
        if not self._pieces:
            return np.zeros((6, 2))
        lo = np.min([p.lo for p in self._pieces], axis=0)
        hi = np.max([p.hi for p in self._pieces], axis=0)
        return np.stack([np.minimum(lo, 0.0), np.maximum(hi, 0.0)], axis=1)

    def __post_init__(self):
        self._starts = [p.t0 for p in self._pieces]

    def _index(self, t: float) -> int:
        return max(0, min(bisect.bisect_right(self._starts, t) - 1, len(self._pieces) - 1))

    def target(self, t: float) -> np.ndarray:
        """Target wrench (6,) [N, Nm] at time t >= 0 [s]; zero after the end."""
        t = float(t)
        if not math.isfinite(t) or t < 0.0:
            raise InputError(f"protocol {self.name}: time t = {t!r} s must be finite and >= 0")
        if not self._pieces or t >= self.duration:
            return np.zeros(6)
        p = self._pieces[self._index(t)]
        return p.value(np.array([t - p.t0]))[0]

    def targets(self, t: Sequence[float] | np.ndarray) -> np.ndarray:
        """Vectorised :meth:`target`: (n,) times -> (n, 6)."""
        t = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(t)) or np.any(t < 0.0):
            raise InputError(f"protocol {self.name}: times must be finite and >= 0")
        out = np.zeros((t.size, 6))
        flat = t.ravel()
        for p in self._pieces:
            m = (flat >= p.t0) & (flat < p.t1)
            if np.any(m):
                out[m] = p.value(flat[m] - p.t0)
        return out

    def phase_at(self, t: float) -> int:
        """Index into :attr:`phases` of the phase running at t (the last one after the end)."""
        return self._index(float(t))

    def principal_axes(self, t: float) -> tuple[str, ...]:
        """Axes the segment running at t moves (its holds included; a bare hold segment
        moves none): the principal axes; the rest are non-principal."""
        return self._pieces[self._index(float(t))].axes if self._pieces else ()


# ------------------------------------------------------------------ waves and pieces

def _wave(kind: str, theta: np.ndarray) -> np.ndarray:
    if kind == "sine":
        return np.sin(theta)
    return (2.0 / math.pi) * np.arcsin(np.clip(np.sin(theta), -1.0, 1.0))


def _const_piece(t0, dur, v0, phase, source) -> _Piece:
    v0 = v0.copy()
    return _Piece(t0, t0 + dur, v0, lambda tau: np.tile(v0, (len(tau), 1)), v0.copy(), v0.copy(),
                  phase, (), source)


def _ramp_piece(t0, dur, v0, v1, phase, source) -> _Piece:
    v0, v1 = v0.copy(), v1.copy()
    axes = tuple(a for a, x, y in zip(AXES, v0, v1) if x != y)

    def value(tau):
        s = np.clip(tau / dur, 0.0, 1.0)[:, None]
        return v0 + s * (v1 - v0)
    return _Piece(t0, t0 + dur, v0, value, np.minimum(v0, v1), np.maximum(v0, v1), phase, axes, source)


def _pt1_piece(t0, dur, v0, v1, T, phase, source) -> _Piece:
    v0, v1 = v0.copy(), v1.copy()
    axes = tuple(a for a, x, y in zip(AXES, v0, v1) if x != y)

    def value(tau):
        g = (1.0 - np.exp(-np.maximum(tau, 0.0) / T))[:, None]
        return v0 + g * (v1 - v0)
    return _Piece(t0, t0 + dur, v0, value, np.minimum(v0, v1), np.maximum(v0, v1), phase, axes, source,
                  jump=True)


def _step_piece(t0, dur, v0, v1, phase, source) -> _Piece:
    v1 = v1.copy()
    axes = tuple(a for a, x, y in zip(AXES, v0, v1) if x != y)
    return _Piece(t0, t0 + dur, v1, lambda tau: np.tile(v1, (len(tau), 1)),
                  np.minimum(v0, v1), np.maximum(v0, v1), phase, axes, source, jump=True)


def _cycle_piece(t0, dur, v0, wave, freq, waves, phase, source) -> _Piece:
    """waves: {axis index: (amplitude, offset, phase [rad], harmonic)}."""
    v0 = v0.copy()
    idx = sorted(waves)

    def value(tau):
        out = np.tile(v0, (len(tau), 1))
        for i in idx:
            A, off, ph, h = waves[i]
            out[:, i] += off + A * _wave(wave, 2.0 * math.pi * h * freq * tau + ph)
        return out
    lo, hi = v0.copy(), v0.copy()
    for i in idx:
        A, off, _, _ = waves[i]
        lo[i] = v0[i] + off - abs(A)
        hi[i] = v0[i] + off + abs(A)
    return _Piece(t0, t0 + dur, v0, value, lo, hi, phase, tuple(AXES[i] for i in idx), source,
                  frequency=freq * max(waves[i][3] for i in idx))


# ------------------------------------------------------------------ field readers

class _Reader:
    """Validating readers for one file; every error names the file and field."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, label: str, msg: str):
        raise ParameterError(f"{self.where}: {label}: {msg}")

    def check_keys(self, table: dict, allowed: Sequence[str], label: str, required: Sequence[str] = ()):
        names = {}
        for key in table:
            try:
                name, _ = split_key(key)
            except ParameterError as exc:
                self.fail(label, str(exc))
            if name not in allowed:
                self.fail(label, f"unknown key {key!r}" + suggest(name, allowed)
                          + f"; allowed: {', '.join(allowed)}")
            if name in names:
                self.fail(label, f"key {name!r} given twice ({names[name]!r} and {key!r})")
            names[name] = key
        for r in required:
            if r not in names:
                self.fail(label, f"missing key {r!r}")
        return names

    def number(self, table: dict, key: str, dimension: str | None, label: str) -> float:
        name, unit = split_key(key)
        value = table[key]
        field_ = f"{label} {key!r}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field_, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            self.fail(field_, f"= {value!r} is not finite")
        if dimension is None:
            if unit not in (None, "", "-"):
                self.fail(field_, f"is dimensionless and takes no unit, got [{unit}]")
            return float(value)
        if unit is None:
            self.fail(field_, f"has no unit; write it as '{name} [unit]' ({dimension}, e.g. "
                              f"[{_example_unit(dimension)}])")
        try:
            return to_si(float(value), unit, dimension, field_)
        except ParameterError as exc:
            raise ParameterError(f"{self.where}: {exc}") from None

    def positive(self, table, key, dimension, label) -> float:
        v = self.number(table, key, dimension, label)
        if not v > 0.0:
            self.fail(f"{label} {key!r}", f"= {table[key]!r} must be > 0")
        return v

    def no_unit(self, key, label):
        if split_key(key)[1] is not None:
            self.fail(f"{label} {key!r}", "takes no unit")

    def integer(self, table, key, label, minimum=1) -> int:
        self.no_unit(key, label)
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(f"{label} {key!r}", f"must be a whole number, got {v!r}")
        if v < minimum:
            self.fail(f"{label} {key!r}", f"= {v!r} must be >= {minimum}")
        return v

    def string(self, table, key, label, choices: Sequence[str] | None = None) -> str:
        self.no_unit(key, label)
        v = table[key]
        if not isinstance(v, str):
            self.fail(f"{label} {key!r}", f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(f"{label} {key!r}", f"= {v!r}: expected one of {', '.join(choices)}"
                      + suggest(v, choices))
        return v

    def table(self, parent: dict, key: str, label: str) -> dict:
        self.no_unit(key, label)
        v = parent[key]
        if not isinstance(v, dict):
            self.fail(label, f"{key!r} must be a table, got {v!r}")
        return v

    def wrench(self, table: dict, names: dict[str, str], label: str) -> dict[int, float]:
        """Axis keys of a table -> {axis index: SI value}."""
        return {AXES.index(a): self.number(table, names[a], AXIS_DIM[a], label)
                for a in AXES if a in names}


def _example_unit(dimension: str) -> str:
    from spinehil.core.units import UNITS
    return next(u for u, (d, _) in UNITS.items() if d == dimension)


def _display_factor(unit: str) -> float:
    from spinehil.core.units import UNITS
    return 1.0 / UNITS[unit][1]


# ------------------------------------------------------------------ loading

def platform_capability() -> np.ndarray:
    """(6, 2) guaranteed min, max leg wrench at the TCP [N, Nm] over the target workspace, K0 axes,
    +Fz up (:func:`platform_ctrl.capability.wrench_capability_table`, the computed Table 3.6)."""
    from platform_ctrl.capability import wrench_capability_table
    return wrench_capability_table().copy()


@functools.lru_cache(maxsize=1)
def _platform():
    from platform_ctrl.geometry import load_platform
    return load_platform()


def default_limits(frame: str, mode: str = "virtual") -> tuple[np.ndarray, np.ndarray]:
    """Default specimen limits (wrench [N, Nm], motion [m, rad]) of a protocol in ``frame`` and
    ``mode``: :data:`DEFAULT_LIMIT_FACTOR` x thesis Table 3.1's load and motion ranges. In implant
    mode the target also carries the rendered tissues' tension and facet forces that the implant
    reacts (a 1.8 Nm flexion hold on 49 N asks the legs for 113 N in Fz with the ball and socket),
    so its force limits are :data:`IMPLANT_FORCE_FACTOR` x Table 3.1's. A ``tcp`` protocol's wrench limits are
    the platform's guaranteed capability (the smaller side of each axis)."""
    g = _platform()
    motion = DEFAULT_LIMIT_FACTOR * np.asarray(g.target_pose, float)
    if frame == "segment":
        wrench = DEFAULT_LIMIT_FACTOR * np.asarray(g.target_wrench, float)
        if mode == "implant":
            wrench[:3] = IMPLANT_FORCE_FACTOR * np.asarray(g.target_wrench[:3], float)
    else:
        cap = platform_capability()
        wrench = np.minimum(-cap[:, 0], cap[:, 1])
    return wrench, motion


def _segment_to_legs(w: np.ndarray) -> np.ndarray:
    """(n, 6) loads on C5 at K5 (segment frame) -> the leg wrench at the TCP [N, Nm, K0] that
    carries them and the platform's weight at the neutral pose (K6 parallel to K0, K5 at its
    thesis place relative to the TCP)."""
    from vertebra_model.parameters import load_params
    g = _platform()
    r = load_params().r_K6_K5                                  # K5 from the TCP (K6 origin) [m]
    W = np.asarray(w, float)
    M_tcp = W[:, 3:] + np.cross(np.broadcast_to(r, W[:, :3].shape), W[:, :3])
    out = np.concatenate([W[:, :3], M_tcp], axis=1)
    weight = g.mass * 9.80665
    arm = g.com_P - np.array([0.0, 0.0, g.h_EE])
    out[:, 2] += weight
    out[:, 3:] += np.cross(arm, [0.0, 0.0, weight])
    return out


def available_protocols() -> list[str]:
    """Names of the HIL protocol files shipped in protocols/."""
    return protocols.names()


def resolve_path(path_or_name: str | Path) -> Path:
    p = Path(path_or_name)
    if p.suffix == "" and not p.exists():
        cand = protocols.path(p.name)
        if not cand.exists():
            names = available_protocols()
            raise ParameterError(f"no protocol {str(path_or_name)!r} in {protocols.DIR}"
                                 + suggest(p.name, names) + f"; available: {', '.join(names)}")
        return cand
    return p


TOP_KEYS = ("name", "description", "mode", "frame", "metrics", "limits", "specimen",
            "preload", "segment", "unload")


def load_protocol(path_or_name: str | Path, capability: np.ndarray | None = None) -> Protocol:
    """Read and validate a protocol file (or a name in protocols/); SI units inside.

    ``capability``: (6, 2) min, max platform wrench to check against; default
    thesis Table 3.6 from the platform parameter file.
    """
    path = resolve_path(path_or_name)
    where = str(path)
    try:
        tree = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ParameterError(f"protocol file not found: {where}") from None
    except OSError as exc:
        raise ParameterError(f"{where}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{where}: not valid TOML: {exc}") from None
    cap = platform_capability() if capability is None else np.asarray(capability, dtype=float)
    if cap.shape != (6, 2):
        raise ParameterError(f"capability must be (6, 2) min, max, got shape {cap.shape}")
    return _build(tree, where, cap, path)


def parse_protocol(text: str, where: str = "<string>", capability: np.ndarray | None = None) -> Protocol:
    """Like :func:`load_protocol` from TOML text (tests, generated protocols)."""
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{where}: not valid TOML: {exc}") from None
    cap = platform_capability() if capability is None else np.asarray(capability, dtype=float)
    return _build(tree, where, cap, None)


def _build(tree: dict, where: str, cap: np.ndarray, path: Path | None) -> Protocol:
    r = _Reader(where)
    if "cases" in tree and "segment" not in tree:
        raise ParameterError(f"{where}: a static load-case file ([[cases]], read by "
                             "vertebra_model.validation), not a HIL protocol; see docs/protocols.md")
    names = r.check_keys(tree, TOP_KEYS, "top level", required=("name", "mode", "frame", "segment"))
    name = r.string(tree, names["name"], "top level")
    description = r.string(tree, names["description"], "top level") if "description" in names else ""
    mode = r.string(tree, names["mode"], "top level", MODES)
    frame = r.string(tree, names["frame"], "top level", FRAMES)
    if mode == "virtual" and frame != "segment":
        r.fail("top level 'frame'", f"= {frame!r}: mode 'virtual' applies the load to the virtual "
                                    "C5 (frame 'segment')")
    metrics = []
    if "metrics" in names:
        r.no_unit(names["metrics"], "top level")
        m = tree[names["metrics"]]
        if not isinstance(m, list) or not all(isinstance(x, str) for x in m):
            r.fail("top level 'metrics'", f"must be a list of strings, got {m!r}")
        for x in m:
            if x not in METRICS:
                r.fail("top level 'metrics'", f"unknown metric {x!r}" + suggest(x, METRICS)
                       + f"; known: {', '.join(METRICS)}")
        metrics = list(m)
    limits = _read_limits(r, r.table(tree, names["limits"], "top level") if "limits" in names else {},
                          frame, mode)
    specimen = _read_specimen(r, r.table(tree, names["specimen"], "top level")) if "specimen" in names else None
    if mode == "wrench" and specimen is None:
        r.fail("top level", "mode 'wrench' needs a [specimen] table for the simulated rig")

    pieces: list[_Piece] = []
    t, v = 0.0, np.zeros(6)
    preload = np.zeros(6)
    if "preload" in names:
        label = "[preload]"
        tbl = r.table(tree, names["preload"], label)
        pn = r.check_keys(tbl, AXES + ("ramp", "hold"), label, required=("ramp",))
        vals = r.wrench(tbl, pn, label)
        if not vals:
            r.fail(label, f"names no load; give at least one of {', '.join(AXES)}")
        for i, x in vals.items():
            preload[i] = x
        ramp = r.positive(tbl, pn["ramp"], "time", label)
        pieces.append(_ramp_piece(t, ramp, v, preload, "preload", label))
        t += ramp
        v = preload.copy()
        if "hold" in pn:
            hold = r.positive(tbl, pn["hold"], "time", label)
            pieces.append(_const_piece(t, hold, v, "preload hold", label))
            t += hold
    r.no_unit(names["segment"], "top level")
    segs = tree[names["segment"]]
    if not isinstance(segs, list) or not segs or not all(isinstance(s, dict) for s in segs):
        r.fail("[[segment]]", "must be a non-empty list of tables ([[segment]] entries)")
    for k, seg in enumerate(segs, start=1):
        first = len(pieces)
        t, v = _read_segment(r, seg, f"[[segment]] #{k}", t, v, pieces, prefix="")
        # principal axes: every axis the whole segment moves, also during its holds
        moved = {a for p in pieces[first:] for a in p.axes}
        for p in pieces[first:]:
            p.axes = tuple(a for a in AXES if a in moved)
    bounds = np.array([MAX_FORCE_RATE_N_PER_S] * 3 + [MAX_MOMENT_RATE_NM_PER_S] * 3)
    unload = max(DEFAULT_UNLOAD_S, float(np.max(np.abs(v) / bounds)))   # within the rate bounds
    if "unload" in names:
        label = "[unload]"
        tbl = r.table(tree, names["unload"], label)
        un = r.check_keys(tbl, ("ramp",), label, required=("ramp",))
        unload = r.positive(tbl, un["ramp"], "time", label)
    if np.any(v != 0.0):
        pieces.append(_ramp_piece(t, unload, v, np.zeros(6), "unload", "[unload]"))
    _check_loads(r, pieces, limits, cap, frame)
    _check_rates(r, pieces)
    return Protocol(name=name, mode=mode, frame=frame, description=description, limits=limits,
                    specimen=specimen, metrics=metrics, preload=preload, capability=cap.copy(),
                    path=path, _pieces=pieces)


def _read_limits(r: _Reader, tbl: Any, frame: str, mode: str) -> Limits:
    """The declared limits, every axis left out taking its :func:`default_limits` value."""
    label = "[limits]"
    if not isinstance(tbl, dict):
        r.fail(label, f"must be a table, got {tbl!r}")
    names = r.check_keys(tbl, AXES + MOTION_AXES, label)
    w, m = default_limits(frame, mode)
    for a, key in names.items():
        if a in AXIS_DIM:
            w[AXES.index(a)] = r.positive(tbl, key, AXIS_DIM[a], label)
        else:
            m[MOTION_AXES.index(a)] = r.positive(tbl, key, MOTION_DIM[a], label)
    return Limits(w, m, tuple(a for a in AXES + MOTION_AXES if a not in names))


def _read_specimen(r: _Reader, tbl: Any) -> Specimen:
    label = "[specimen]"
    if not isinstance(tbl, dict):
        r.fail(label, f"must be a table, got {tbl!r}")
    if "type" not in tbl:
        r.fail(label, f"missing key 'type' ({', '.join(SPECIMEN_TYPES)})")
    typ = r.string(tbl, "type", label, SPECIMEN_TYPES)
    allowed = {"shaft": ("type", "description"),
               "spring": ("type", "description") + tuple(STIFFNESS_KEYS),
               "c5c6": ("type", "description", "params"),
               "elastomeric": ("type", "description", "params"),    # implants (vertebra_model.implants,
               "ball_socket": ("type", "description", "params")}[typ]  # default parameters; params: the tissues')
    required = tuple(STIFFNESS_KEYS) if typ == "spring" else ()
    names = r.check_keys(tbl, allowed, f"{label} (type {typ!r})", required=required)
    desc = r.string(tbl, names["description"], label) if "description" in names else ""
    stiffness = None
    if typ == "spring":
        k = [r.positive(tbl, names[n], dim, label) for n, dim in STIFFNESS_KEYS.items()]
        stiffness = np.diag(k)
    params = r.string(tbl, names["params"], label) if "params" in names else None
    return Specimen(typ, desc, stiffness, params)


_SEG_KEYS = {
    "ramp": (("type", "name", "duration") + AXES, ("duration",)),
    "hold": (("type", "name", "duration"), ("duration",)),
    "step": (("type", "name", "duration", "pt1") + AXES, ("duration",)),
    "ramp_hold": (("type", "name", "ramp", "hold", "return") + AXES, ("ramp", "hold")),
    "cycle": (("type", "name", "wave", "frequency", "period", "cycles", "axes"), ("wave", "cycles", "axes")),
    "repeat": (("type", "name", "count", "body"), ("count", "body")),
}


def _read_segment(r: _Reader, seg: dict, label: str, t: float, v: np.ndarray,
                  pieces: list[_Piece], prefix: str, nested: bool = False) -> tuple[float, np.ndarray]:
    if "type" not in seg:
        r.fail(label, f"missing key 'type' ({', '.join(SEGMENT_TYPES)})")
    typ = r.string(seg, "type", label, SEGMENT_TYPES)
    if nested and typ == "repeat":
        r.fail(label, "a repeat body cannot hold another repeat")
    allowed, required = _SEG_KEYS[typ]
    names = r.check_keys(seg, allowed, f"{label} ({typ})", required=required)
    nm = r.string(seg, names["name"], label) if "name" in names else f"{typ} {label.rsplit('#', 1)[-1]}"
    label = f"{label} ({typ} {nm!r})"
    phase = prefix + nm

    if typ in ("ramp", "step", "ramp_hold"):
        vals = r.wrench(seg, names, label)
        if not vals:
            r.fail(label, f"names no load; give at least one of {', '.join(AXES)}")
        v1 = v.copy()
        for i, x in vals.items():
            v1[i] = x
    if typ == "ramp":
        dur = r.positive(seg, names["duration"], "time", label)
        pieces.append(_ramp_piece(t, dur, v, v1, phase, label))
        return t + dur, v1
    if typ == "hold":
        dur = r.positive(seg, names["duration"], "time", label)
        pieces.append(_const_piece(t, dur, v, phase, label))
        return t + dur, v.copy()
    if typ == "step":
        dur = r.positive(seg, names["duration"], "time", label)
        if "pt1" in names:
            T = r.positive(seg, names["pt1"], "time", label)
            if dur < PT1_SETTLE * T:
                r.fail(f"{label} {names['duration']!r}",
                       f"= {dur:g} s is shorter than {PT1_SETTLE:g} x pt1 = {PT1_SETTLE * T:g} s: "
                       f"the PT1 step would be cut off at {100 * (1 - math.exp(-dur / T)):.1f} % of its height")
            p = _pt1_piece(t, dur, v, v1, T, phase, label)
            pieces.append(p)
            return t + dur, p.v1
        pieces.append(_step_piece(t, dur, v, v1, phase, label))
        return t + dur, v1
    if typ == "ramp_hold":
        ramp = r.positive(seg, names["ramp"], "time", label)
        hold = r.positive(seg, names["hold"], "time", label)
        ret = r.positive(seg, names["return"], "time", label) if "return" in names else ramp
        pieces.append(_ramp_piece(t, ramp, v, v1, phase + " ramp", label))
        pieces.append(_const_piece(t + ramp, hold, v1, phase + " hold", label))
        pieces.append(_ramp_piece(t + ramp + hold, ret, v1, v, phase + " return", label))
        return t + ramp + hold + ret, v.copy()
    if typ == "cycle":
        wave = r.string(seg, names["wave"], label, WAVES)
        if ("frequency" in names) == ("period" in names):
            r.fail(label, "give exactly one of 'frequency [Hz]' and 'period [s]'")
        if "frequency" in names:
            freq = r.positive(seg, names["frequency"], "frequency", label)
        else:
            freq = 1.0 / r.positive(seg, names["period"], "time", label)
        n = r.integer(seg, names["cycles"], label)
        axes_tbl = r.table(seg, names["axes"], label)
        r.check_keys(axes_tbl, AXES, f"{label} [segment.axes]")
        if not axes_tbl:
            r.fail(f"{label} [segment.axes]", "moves no axis; add e.g. [segment.axes.My]")
        waves = {}
        for key, sub in axes_tbl.items():
            alab = f"{label} [segment.axes.{key}]"
            r.no_unit(key, f"{label} [segment.axes]")
            a = key
            if not isinstance(sub, dict):
                r.fail(alab, f"must be a table with 'amplitude [{AXIS_UNIT[a]}]', got {sub!r}")
            sn = r.check_keys(sub, ("amplitude", "offset", "phase", "harmonic"), alab, required=("amplitude",))
            A = r.number(sub, sn["amplitude"], AXIS_DIM[a], alab)
            if A == 0.0:
                r.fail(f"{alab} {sn['amplitude']!r}", "= 0: an axis that does not move has no place in a cycle")
            off = r.number(sub, sn["offset"], AXIS_DIM[a], alab) if "offset" in sn else 0.0
            ph = r.number(sub, sn["phase"], "angle", alab) if "phase" in sn else 0.0
            h = r.integer(sub, sn["harmonic"], alab) if "harmonic" in sn else 1
            jump = off + A * float(_wave(wave, np.array([ph]))[0])
            if abs(jump) > 1e-6 * (abs(A) + abs(off)):
                r.fail(alab, f"the cycle would start with a jump of {jump * _display_factor(AXIS_UNIT[a]):.4g} "
                             f"{AXIS_UNIT[a]}: choose offset and phase so that offset + amplitude * "
                             f"{wave}(phase) = 0, or ramp to the centre first")
            waves[AXES.index(a)] = (A, off, ph, h)
        dur = n / freq
        p = _cycle_piece(t, dur, v, wave, freq, waves, phase, label)
        pieces.append(p)
        return t + dur, v.copy()
    # repeat
    count = r.integer(seg, names["count"], label)
    r.no_unit(names["body"], label)
    body = seg[names["body"]]
    if not isinstance(body, list) or not body or not all(isinstance(b, dict) for b in body):
        r.fail(f"{label} 'body'", "must be a non-empty list of tables ([[segment.body]] entries)")
    for c in range(1, count + 1):
        for j, b in enumerate(body, start=1):
            t, v = _read_segment(r, b, f"{label} [[segment.body]] #{j}", t, v, pieces,
                                 prefix=f"{prefix}{nm} {c}/{count}: ", nested=True)
    return t, v


def _samples(p: _Piece, n: int = 64) -> np.ndarray:
    """(n + 1, 6) values of a piece over its span, its ends included."""
    return p.value(np.linspace(0.0, p.t1 - p.t0, n + 1))


def _check_loads(r: _Reader, pieces: list[_Piece], limits: Limits, cap: np.ndarray, frame: str) -> None:
    for p in pieces:
        for i, a in enumerate(AXES):
            u = AXIS_UNIT[a]
            lo, hi = p.lo[i], p.hi[i]
            peak = hi if abs(hi) >= abs(lo) else lo
            if abs(peak) > limits.wrench[i] * (1 + _TOL) + _TOL:
                which = (f"the default limit {limits.wrench[i]:.6g} {u} (no [limits] '{a} [{u}]' declared; "
                         f"docs/protocols.md)" if a in limits.defaulted else
                         f"the declared limit [limits] '{a} [{u}]' = {limits.wrench[i]:.6g} {u}")
                raise ParameterError(f"{r.where}: {p.source}: {a} reaches {peak:.6g} {u}, beyond {which}")
    for p in pieces:
        w = _samples(p)
        legs = np.concatenate([_segment_to_legs(w), _segment_to_legs(-w)]) if frame == "segment" else w
        for i, a in enumerate(AXES):
            u = AXIS_UNIT[a]
            k = int(np.argmax(np.maximum(cap[i, 0] - legs[:, i], legs[:, i] - cap[i, 1])))
            if not cap[i, 0] - _TOL <= legs[k, i] <= cap[i, 1] + _TOL:
                what = "the leg wrench for this load" + (" (moved to the TCP, either sign, with the "
                                                         "platform's weight)" if frame == "segment" else "")
                raise ParameterError(
                    f"{r.where}: {p.source}: {a} of {what} reaches {legs[k, i]:.6g} {u}, beyond the "
                    f"platform's guaranteed wrench {cap[i, 0]:.6g}..{cap[i, 1]:.6g} {u} over its "
                    f"workspace (platform_ctrl/params/wrench_capability.toml)")


def _check_rates(r: _Reader, pieces: list[_Piece]) -> None:
    """Cycle frequency, ramp and cycle load rates, duration within the module's bounds."""
    if pieces and pieces[-1].t1 > MAX_DURATION_S:
        raise ParameterError(f"{r.where}: the protocol lasts {pieces[-1].t1:.6g} s, beyond the "
                             f"{MAX_DURATION_S:.6g} s ({MAX_DURATION_S / 3600:g} h) a run may last")
    for p in pieces:
        if p.t1 <= p.t0:
            continue
        freq = getattr(p, "frequency", None)
        if freq is not None and freq > MAX_FREQUENCY_HZ * (1 + _TOL):
            raise ParameterError(f"{r.where}: {p.source}: the cycle runs at {freq:.6g} Hz, beyond the "
                                 f"{MAX_FREQUENCY_HZ:g} Hz the force loop renders")
        if p.jump:
            continue
        n = max(64, int(math.ceil((p.t1 - p.t0) * 200.0)))
        tau = np.linspace(0.0, p.t1 - p.t0, n + 1)
        rate = np.abs(np.diff(p.value(tau), axis=0)) / np.diff(tau)[:, None]
        for i, a in enumerate(AXES):
            bound = MAX_FORCE_RATE_N_PER_S if AXIS_DIM[a] == "force" else MAX_MOMENT_RATE_NM_PER_S
            if rate[:, i].max() > bound * (1 + 1e-6):
                raise ParameterError(f"{r.where}: {p.source}: {a} changes at {rate[:, i].max():.6g} "
                                     f"{AXIS_UNIT[a]}/s, beyond the {bound:g} {AXIS_UNIT[a]}/s a ramp or "
                                     f"cycle may move it (use a step for a jump)")

"""Measured data for the residual analysis: read, convert to SI, check it can support an answer.

Formats (``load``):

- a channel CSV (:mod:`spinehil.core.channels`: a header of ``name [unit]``);
- a recording of this project (``.mcap``; the run key ``run.key`` beside it,
  or ``key_file``), exported through :func:`spinehil.hil.recorder.export_csv`.
  Without a run key its data are unauthenticated and refused (an InputError
  saying so) unless ``allow_unauthenticated``; then the data's ``source`` (the
  report's ``data``) says ``UNAUTHENTICATED``;
- a MATLAB ``.mat`` file (the thesis's rig recorded with dSPACE/Simulink):
  either one variable per channel plus a string variable ``units`` holding
  the CSV header (``"t [s],u1 [V],..."``), or a matrix ``data`` (samples x
  channels) with a string/cell variable ``header`` of ``name [unit]`` entries.

Channels and units are those of :mod:`spinehil.core.channels` (``[kPa]``, ``[m]``,
``[rad]`` ... are converted); an unknown channel or unit is an error naming it.
Row k of a valve voltage ``u{i}`` holds the command applied during the sample
interval ending at t_k (as the recorder's export and the identification
records write it).

``check`` refuses data that cannot support a confident answer, naming the
problem: too short, a time column that is not strictly increasing (misaligned
or merged records), uneven sampling or gaps, NaN or infinite samples, a
constant input, a channel missing for the chosen model.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinehil.core.channels import Channels, parse_header, read_csv
from spinehil.core.errors import InputError
from spinehil.core.units import split_key

MIN_SAMPLES = 1000          # fewer cannot be split into fitting and held-out blocks
MIN_DURATION_S = 5.0
GAP_FACTOR = 1.5            # a step > 1.5 x the median sampling period is a gap
JITTER = 0.1                # sampling periods must agree within 10 % of the median

MODELS = ("actuator", "platform", "vertebra")
POSE = ("x", "y", "z", "phix", "phiy", "phiz")
WRENCH = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


@dataclass
class Dataset:
    """Checked data in SI units: ``t`` [s] from 0, ``ch`` channel -> samples, ``dt`` [s]."""

    t: np.ndarray
    ch: dict[str, np.ndarray]
    dt: float
    source: str
    actuators: tuple[int, ...] = ()

    def __getitem__(self, name: str) -> np.ndarray:
        return self.ch[name]


UNAUTHENTICATED = "UNAUTHENTICATED: a recording read without its run key"


@dataclass(frozen=True)
class RecordingKey:
    """How to authenticate a recording: its run key file (None: ``run.key`` beside it) and
    whether to accept its data unauthenticated when there is no key (``spinehil residual
    --allow-unauthenticated``). :func:`load` takes it where it takes a key file."""

    key_file: str | Path | None = None
    allow_unauthenticated: bool = False


def load(path: str | Path, key_file: str | Path | RecordingKey | None = None,
         allow_unauthenticated: bool = False) -> Channels:
    """Read DATA (CSV, MCAP recording or MATLAB .mat) into SI channels. ``key_file``,
    ``allow_unauthenticated``: a recording's run key and whether to accept it without one
    (or both as a :class:`RecordingKey`)."""
    if isinstance(key_file, RecordingKey):
        key_file, allow_unauthenticated = key_file.key_file, key_file.allow_unauthenticated or allow_unauthenticated
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        return _load_recording(path, key_file, allow_unauthenticated)
    if suffix == ".mat":
        return _load_mat(path)
    return read_csv(path)


def _load_recording(path: Path, key_file, allow_unauthenticated: bool = False) -> Channels:
    import tempfile

    from spinehil.hil.recorder import export_csv
    from spinehil.hil.transport import read_key
    kf = Path(key_file) if key_file else path.parent / "run.key"
    if key_file and not kf.exists():
        raise InputError(f"{path}: run key file {kf} does not exist")
    key = read_key(kf) if kf.exists() else b""
    if not key and not allow_unauthenticated:
        raise InputError(f"{path}: no run key (no --key-file, no run.key beside it): its messages would be "
                         f"unauthenticated (any publisher on the network could have written them) and the "
                         f"analysis refuses them. Give the run key (--key-file RUN_KEY), or accept unauthenticated "
                         f"data explicitly (--allow-unauthenticated; allow_unauthenticated=True), which the report "
                         f"then says")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "measured.csv"
        summary = export_csv(path, out, key, allow_unauthenticated=allow_unauthenticated)
        ch = read_csv(out)
    ch.source = str(path) if summary["authenticated"] else f"{path} [{UNAUTHENTICATED}]"
    return ch


def _strings(x) -> list[str]:
    """A MATLAB char array / cell array / numpy string array -> list of str."""
    a = np.asarray(x, dtype=object).ravel()
    out = []
    for v in a:
        if isinstance(v, np.ndarray):
            out.extend(_strings(v))
        else:
            out.append(str(v).strip())
    return out


def _load_mat(path: Path) -> Channels:
    from scipy.io import loadmat
    where = str(path)
    try:
        m = loadmat(str(path))
    except Exception as exc:          # scipy raises several types for a bad file
        raise InputError(f"{where}: not a readable MATLAB file ({exc})") from None
    if "data" in m and "header" in m:
        header = _strings(m["header"])
        data = np.asarray(m["data"], dtype=float)
        if data.ndim != 2 or data.shape[1] != len(header):
            raise InputError(f"{where}: 'data' is {data.shape}, the header names {len(header)} channels")
        cols = {h: data[:, j] for j, h in enumerate(header)}
    elif "units" in m:
        header = [h.strip() for h in ",".join(_strings(m["units"])).split(",") if h.strip()]
        cols = {}
        for h in header:
            name = split_key(h)[0]
            if name not in m:
                raise InputError(f"{where}: 'units' names {name!r} but there is no such variable")
            cols[h] = np.asarray(m[name], dtype=float).ravel()
    else:
        raise InputError(f"{where}: expected variables 'data' + 'header', or one variable per "
                         f"channel + 'units' (the CSV header); found {', '.join(k for k in m if not k.startswith('__'))}")
    names, factors, unit_list = parse_header(list(cols), where)
    out, units = {}, {}
    n = None
    for name, f, unit, v in zip(names, factors, unit_list, cols.values()):
        if n is not None and len(v) != n:
            raise InputError(f"{where}: channel {name!r} has {len(v)} samples, the others {n} (misaligned)")
        n = len(v)
        out[name], units[name] = v * f, unit
    return Channels(out, units, where)


def required_channels(model: str, ch: Channels | dict) -> tuple[list[str], tuple[int, ...]]:
    """The channels ``model`` needs that ``ch`` lacks, and the actuators present (actuator data:
    any i with all of u_i, p_i, s_i, Q_i; platform: all six s_i, Q_i and the wrench)."""
    names = set(ch.data if isinstance(ch, Channels) else ch)
    if model not in MODELS:
        raise InputError(f"--model {model!r}: expected one of {', '.join(MODELS)}")
    if model == "actuator":
        acts = tuple(i for i in range(1, 7) if {f"u{i}", f"p{i}", f"s{i}", f"Q{i}"} <= names)
        if acts:
            return [], acts
        partial = sorted({int(n[1]) for n in names if re.match(r"^[upsQ][1-6]$", n)})
        if partial:
            i = partial[0]
            return [c for c in (f"u{i}", f"p{i}", f"s{i}", f"Q{i}") if c not in names], ()
        return ["u1", "p1", "s1", "Q1"], ()
    need = list(POSE + WRENCH) if model == "vertebra" else \
        [f"s{i}" for i in range(1, 7)] + [f"Q{i}" for i in range(1, 7)] + list(WRENCH)
    return [c for c in need if c not in names], tuple(range(1, 7)) if model == "platform" else ()


def check(ch: Channels, model: str) -> Dataset:
    """Refuse data that cannot support an answer (see the module docstring); else a Dataset."""
    where = ch.source or "data"
    if "t" not in ch:
        raise InputError(f"{where}: no time channel 't [s]'")
    missing, acts = required_channels(model, ch)
    if missing:
        raise InputError(f"{where}: the {model} model needs channel(s) {', '.join(missing)}; "
                         f"the data have {', '.join(ch.data)}")
    t = np.asarray(ch["t"], dtype=float)
    n = len(t)
    for name, v in ch.data.items():
        v = np.asarray(v)
        if len(v) != n:
            raise InputError(f"{where}: channel {name!r} has {len(v)} samples, t has {n} (misaligned)")
        bad = ~np.isfinite(v)
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"{where}: channel {name!r} has {int(bad.sum())} NaN/infinite samples "
                             f"(first at sample {k}{f', t = {t[k]:.4f} s' if np.isfinite(t[k]) else ''}); "
                             f"fill or cut them first: the analysis will not guess")
    if n < MIN_SAMPLES:
        raise InputError(f"{where}: too short: {n} samples; the analysis needs at least {MIN_SAMPLES} "
                         f"(a fitting and a held-out block)")
    dts = np.diff(t)
    if np.any(dts <= 0):
        k = int(np.argmax(dts <= 0))
        raise InputError(f"{where}: time is not strictly increasing at sample {k + 1} "
                         f"(t = {t[k]:.6f} then {t[k + 1]:.6f} s): misaligned or merged records")
    dt = float(np.median(dts))
    gaps = np.flatnonzero(dts > GAP_FACTOR * dt)
    if len(gaps):
        k = int(gaps[0])
        raise InputError(f"{where}: {len(gaps)} gap(s) in time, the first {dts[k]:.4f} s long at "
                         f"t = {t[k]:.4f} s (sampling {dt * 1e3:.3f} ms); analyse the pieces separately")
    if np.any(np.abs(dts - dt) > JITTER * dt):
        k = int(np.argmax(np.abs(dts - dt) > JITTER * dt))
        raise InputError(f"{where}: uneven sampling at t = {t[k]:.4f} s ({dts[k] * 1e3:.3f} ms against "
                         f"the median {dt * 1e3:.3f} ms); resample to a fixed rate first")
    if t[-1] - t[0] < MIN_DURATION_S:
        raise InputError(f"{where}: too short: {t[-1] - t[0]:.2f} s; the analysis needs at least "
                         f"{MIN_DURATION_S:g} s")
    if model == "actuator":
        # an actuator whose valve or stroke never moved says nothing: leave it out
        live = tuple(i for i in acts if not any(_constant(ch[c]) for c in (f"u{i}", f"s{i}")))
        if not live:
            i = acts[0]
            c = next(c for c in (f"u{i}", f"s{i}") if _constant(ch[c]))
            raise InputError(f"{where}: input channel {c!r} is constant ({ch[c][0]:g} SI) on every actuator: "
                             f"nothing excites the model, so no effect can be traced")
        acts = live
    for name in _inputs(model, acts):
        if _constant(ch[name]):
            raise InputError(f"{where}: input channel {name!r} is constant ({ch[name][0]:g} SI): "
                             f"nothing excites the model, so no effect can be traced")
    for name in _outputs(model, acts):
        if _constant(ch[name]):
            raise InputError(f"{where}: measured channel {name!r} is constant ({ch[name][0]:g} SI): "
                             f"a dead sensor or a filled gap; no residual can be formed")
    return Dataset(t - t[0], {k: np.asarray(v, float) for k, v in ch.data.items()}, dt, where, acts)


def _constant(v: np.ndarray) -> bool:
    scale = max(float(np.max(np.abs(v))), 1e-12)
    return float(np.ptp(v)) <= 1e-9 * scale + 1e-15


def _outputs(model: str, acts: tuple[int, ...]) -> list[str]:
    if model == "actuator":
        return [c for i in acts for c in (f"p{i}", f"Q{i}")]
    return list(WRENCH)


def _inputs(model: str, acts: tuple[int, ...]) -> list[str]:
    if model == "actuator":
        return [c for i in acts for c in (f"u{i}", f"s{i}")]
    if model == "vertebra":
        return list(POSE[3:])
    return [f"s{i}" for i in acts]

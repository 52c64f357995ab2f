"""Identification of the actuator characteristics on the test bed (thesis 4.3).

Two experiments with the stroke held fixed, and the fits that turn their
records into the controller's :class:`~platform_ctrl.actuator_model.ActuatorModel`:

* p,s,F measurement (4.3.1, Table 4.1), :func:`psf_experiment`: at each stroke
  a pressure step function 0, 0.2, ..., 4.8 bar under a PI pressure controller
  (:class:`PressurePI`). :func:`settled_points` keeps the settled samples and
  averages the force per step; :func:`linear_branch` finds the buckled region
  (below p_offs) from the data. Fits: eq. 4.28 (:func:`fit_force_polynomial`),
  dV/ds per stroke and its 7th-order polynomial, V(s) (4.3.2, :func:`fit_volume`).
* voltage steps (4.3.3, Table 4.3), :func:`voltage_step_experiment`: steps
  3.4 .. 6.4 V from the 2 V reference (pressure rises) and from the 8 V
  reference (falls). Fits: eqs. 4.31-4.33 per stroke and voltage
  (:func:`fit_step_response`), medians over the strokes as lookup tables over
  u (:func:`fit_step_tables`).
* pressure hysteresis (not in the thesis), :func:`hysteresis_experiment`: at a
  few strokes the PI's target pressure ramps up and down between two
  pressures. Fit (:func:`analyse_hysteresis`): the force's Dahl hysteresis in
  the pressure, Q = g(s, p) + a z(p), its width and amplitude, which the
  improved controller compensates (``ActuatorModel.force_hysteresis``).

The analysis reads channels only (``t``, ``u{i}``, ``p{i}``, ``s{i}``,
``Q{i}``; see :mod:`spinehil.core.channels`): simulated records and measured CSV
files go through the same code. Nothing here reads the truth plant's
parameters except :func:`truth_comparison`, which is for the report.

SI units inside: stroke [m], relative pressure [Pa], force [N], voltage [V],
time [s], area [m^2], volume [m^3].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
from numba import njit

from platform_ctrl import data_path
from platform_ctrl.actuator_model import S_SCALE_M, ActuatorModel, ForcePolynomial, _design
from platform_ctrl.control_kernels import _dahl
from platform_ctrl.signals import Measurement
from spinehil.core.channels import read_csv, write_csv
from spinehil.core.errors import InputError
from spinehil.core.progress import bar


# ------------------------------------------------------------------ protocols (Tables 4.1, 4.3)
SAMPLE_TIME_S = 1e-3                       # thesis: 1 ms sampling
PRESSURE_STEP_PA = 0.2e5                   # Table 4.1 increment
PRESSURE_STEPS_PA = np.round(np.arange(25) * PRESSURE_STEP_PA, 6)     # 0 .. 4.8 bar
VOLTAGE_STEPS_V = np.round(3.4 + 0.2 * np.arange(16), 9)             # 3.4 .. 6.4 V (Table 4.3)
U_REF_RISE_V = 2.0                         # reference before a pressure increase (Fig. 4.14)
U_REF_FALL_V = 8.0                         # reference before a pressure decrease (Fig. 4.15)
HYSTERESIS_STROKES_M = (-12e-3, -4e-3, 4e-3, 12e-3)   # the pressure-hysteresis experiment's strokes
HYSTERESIS_P_PA = (1.5e5, 4.2e5)           # its ramps' ends: above the fold at these strokes (<= 1.4 bar)

# ------------------------------------------------------------------ assumptions of the fits
# Thesis 3.6: the coil spring, c = 7 N/mm, pre-stressed to 251 N at s = 0
# (eq. 4.26, F_s = -c (s_p + s)). Used only by the thesis's averaged F_m/p.
SPRING_C_N_PER_M = 7e3
SPRING_SP_M = -251.0 / 7e3
# V0, which the records do not determine (only dV/ds; docs/actuator_notes.md
# "Identification"): at s = +20 mm the muscle is at its nominal length (3.6: 20 mm
# contraction at s = 0), a tube of 20 mm bore x 250 mm; plus 15 cm^3 of hose (1 m,
# 4 mm bore) and fittings.
V_REF_M3 = math.pi * 0.010 ** 2 * 0.250 + 15e-6
S_REF_M = 0.02


def stroke_grid(count: int = 21) -> np.ndarray:
    """``count`` strokes [m] from +20 mm to -20 mm (Tables 4.1/4.3: 21, in -2 mm steps)."""
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise InputError(f"strokes: need a positive whole number of strokes, got {count!r}")
    if count == 1:
        return np.array([0.0])
    return np.round(np.linspace(0.02, -0.02, int(count)), 9)


# ------------------------------------------------------------------ experiments

class PressurePI:
    """PI pressure controller of the p,s,F measurement (Figure 4.7), vectorised.

    u = u_c + K_P e + K_I integral(e) dt [V] with e = p_T - p [Pa], around the
    valve centre u_c = 5 V; the output is clamped to [u_min, u_max] (the 2 V and
    8 V references of 4.3.3) and the integral stops while clamped (no wind-up).
    Defaults K_P = 4 V/bar, K_I = 60 V/(bar s): a 0.2 bar step settles to
    10 mbar in about 0.1 s on the simulated bed (docs/actuator_notes.md).
    """

    def __init__(self, n: int, kp: float = 4e-5, ki: float = 6e-4, u_centre: float = 5.0,
                 u_min: float = 2.0, u_max: float = 8.0, dt: float = SAMPLE_TIME_S):
        self.kp, self.ki, self.uc, self.lo, self.hi, self.dt = kp, ki, u_centre, u_min, u_max, dt
        self.integral = np.zeros(n)          # [V]

    def __call__(self, p_target: float, p: np.ndarray) -> np.ndarray:
        """Valve voltages [V] for the target p_target [Pa] and measured pressures p [Pa]."""
        e = p_target - p
        i_new = self.integral + self.ki * e * self.dt
        u_raw = self.uc + self.kp * e + i_new
        u = np.clip(u_raw, self.lo, self.hi)
        self.integral = np.where(u == u_raw, i_new, self.integral)
        return u


class _Record:
    """Preallocated channel arrays of an n-actuator experiment."""

    def __init__(self, n_samples: int, n: int):
        self.k = 0
        self.t = np.empty(n_samples)
        self.x = {c: np.empty((n_samples, n)) for c in "upsQ"}

    def add(self, u: np.ndarray, meas: Measurement) -> None:
        """Append the command u [V] and the sample it produced."""
        k = self.k
        self.t[k] = meas.t
        self.x["u"][k], self.x["p"][k], self.x["s"][k], self.x["Q"][k] = u, meas.p, meas.s, meas.Q
        self.k += 1

    def channels(self, csv_path: str | Path | None = None) -> dict[str, np.ndarray]:
        """The record as channels t, u{i}, p{i}, s{i}, Q{i} (SI), also written to ``csv_path``
        if given (:func:`spinehil.core.channels.write_csv`)."""
        out = {"t": self.t[:self.k].copy()}
        n = self.x["u"].shape[1]
        for i in range(n):
            for c in "upsQ":
                out[f"{c}{i + 1}"] = self.x[c][:self.k, i].copy()
        if csv_path:
            write_csv(out, csv_path)
        return out


def _bed_size(bed) -> int:
    return int(np.asarray(bed.measure().p).size)


def _check_positive(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise InputError(f"{name}: must be a positive number of seconds, got {value!r}")
    return float(value)


def psf_experiment(make_bed: Callable, strokes_m=None, hold_s: float = 1.0,
                   pressures_Pa=PRESSURE_STEPS_PA, pi: PressurePI | None = None,
                   csv_path: str | Path | None = None,
                   progress: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
    """The p,s,F measurement of Table 4.1 on a test bed; returns the record in SI.

    ``make_bed()`` builds a TestBed-like object (``set_stroke(s [m])``,
    ``step(u [V]) -> sensors``, ``measure()``) with n actuators, all driven at
    once, each by its own PI (:class:`PressurePI`). At every stroke [m]
    (default 21, +20 .. -20 mm) the target pressure steps through
    ``pressures_Pa`` (0, 0.2, ..., 4.8 bar), each held ``hold_s`` [s] (thesis
    25 s; 1 s suffices here, the PI settles in ~0.1-0.3 s). Every stroke starts
    at 0 bar: the thesis inflated to p_offs first below s = 10 mm to spare the
    rubber; the simulated tube is not damaged by folding, so the buckled
    region is measured and rejected afterwards (:func:`linear_branch`).

    Returns channels ``t`` [s], ``u{i}`` [V], ``p{i}`` [Pa], ``s{i}`` [m],
    ``Q{i}`` [N]; with ``csv_path`` also writes them (:func:`spinehil.core.channels.write_csv`).
    """
    strokes = stroke_grid() if strokes_m is None else np.asarray(strokes_m, float)
    steps = round(_check_positive("hold_s", hold_s) / SAMPLE_TIME_S)
    return _pressure_program(make_bed, strokes, np.repeat(np.asarray(pressures_Pa, float), steps), pi,
                             "p,s,F", csv_path, progress)


def _pressure_program(make_bed: Callable, strokes: np.ndarray, targets_Pa: np.ndarray, pi: PressurePI | None,
                      label: str, csv_path, progress) -> dict[str, np.ndarray]:
    """At each stroke [m], the PI's target pressure [Pa] sample by sample (``targets_Pa``, one
    per 1 ms sample), every actuator of the bed at once; the record's channels."""
    bed = make_bed()
    n = _bed_size(bed)
    ctl = pi or PressurePI(n)
    rec = _Record(len(strokes) * len(targets_Pa), n)
    meas = bed.measure()
    for j, s in enumerate(bar(strokes, desc=f"{label} strokes", unit="stroke")):
        bed.set_stroke(s)
        for p_target in targets_Pa:
            u = ctl(p_target, meas.p)
            meas = bed.step(u)
            rec.add(u, meas)
        if progress:
            progress(f"{label}: stroke {s * 1e3:+.1f} mm done ({j + 1}/{len(strokes)})")
    return rec.channels(csv_path)


def voltage_step_experiment(make_bed: Callable, strokes_m=None, hold_s: float = 1.5,
                            reset_s: float = 0.5, voltages_V=VOLTAGE_STEPS_V,
                            u_offs: float | Callable[[float], float] | None = None,
                            csv_path: str | Path | None = None,
                            progress: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
    """The voltage steps of Table 4.3 on a test bed (open loop); returns the record in SI.

    At every stroke [m]: for the 2 V reference (rises, Fig. 4.14) and then the
    8 V reference (falls, Fig. 4.15), each voltage of ``voltages_V`` (3.4 ..
    6.4 V) is preceded by ``reset_s`` [s] at the reference and held ``hold_s``
    [s] (thesis 20 s each; here the slowest response, 2 -> 4.2 V at -20 mm,
    is within 1 % after ~1.05 s). ``u_offs`` [V] (a number or a function of the
    stroke) skips voltages below 3.4 V + U_offs as the thesis did against
    buckling; default none (the 2 V reference folds the tube anyway, see
    docs/actuator_notes.md). All of the bed's actuators get the same voltage.
    Channels as :func:`psf_experiment`.
    """
    strokes = stroke_grid() if strokes_m is None else np.asarray(strokes_m, float)
    n_hold = round(_check_positive("hold_s", hold_s) / SAMPLE_TIME_S)
    n_reset = round(_check_positive("reset_s", reset_s) / SAMPLE_TIME_S)
    offs = u_offs if callable(u_offs) else (lambda s, o=float(u_offs or 0.0): o)
    plan = [(s, [u for u in voltages_V if u >= voltages_V[0] + offs(s) - 1e-9]) for s in strokes]
    bed = make_bed()
    n = _bed_size(bed)
    rec = _Record(sum(2 * len(us) * (n_hold + n_reset) for _, us in plan), n)
    for j, (s, us) in enumerate(bar(plan, desc="voltage-step strokes", unit="stroke")):
        bed.set_stroke(s)
        for ref in (U_REF_RISE_V, U_REF_FALL_V):
            for u_step in us:
                for u, count in ((ref, n_reset), (u_step, n_hold)):
                    uu = np.full(n, u)
                    for _ in range(count):
                        rec.add(uu, bed.step(uu))
        if progress:
            progress(f"voltage steps: stroke {s * 1e3:+.1f} mm done ({j + 1}/{len(plan)})")
    return rec.channels(csv_path)


def hysteresis_experiment(make_bed: Callable, strokes_m=HYSTERESIS_STROKES_M, p_low: float = HYSTERESIS_P_PA[0],
                          p_high: float = HYSTERESIS_P_PA[1], ramp_s: float = 6.0, cycles: int = 2,
                          settle_s: float = 1.0, pi: PressurePI | None = None,
                          csv_path: str | Path | None = None,
                          progress: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
    """Pressure ramps at fixed strokes, for the force's pressure hysteresis; returns the record in SI.

    At every stroke [m] the PI (:class:`PressurePI`) holds ``p_low`` [Pa] for ``settle_s`` [s],
    then its target ramps to ``p_high`` and back, ``cycles`` times, each ramp ``ramp_s`` [s]
    (default 3 bar in 6 s: the PI lags ~2 mbar, docs/actuator_notes.md). The force then runs
    up one branch and down the other of its
    hysteresis loop (:func:`analyse_hysteresis`). Not in the thesis, whose p,s,F steps only
    rise. Channels as :func:`psf_experiment`.
    """
    strokes = np.asarray(strokes_m, float)
    if not 0.0 <= p_low < p_high:
        raise InputError(f"hysteresis experiment: need 0 <= p_low < p_high, got {p_low} and {p_high} Pa")
    if not (isinstance(cycles, int) and cycles >= 1):
        raise InputError(f"hysteresis experiment: cycles must be a positive integer, got {cycles!r}")
    n_ramp = round(_check_positive("ramp_s", ramp_s) / SAMPLE_TIME_S)
    n_settle = round(_check_positive("settle_s", settle_s) / SAMPLE_TIME_S)
    ramp = np.arange(1, n_ramp + 1) / n_ramp
    targets = np.concatenate([np.full(n_settle, p_low)]
                             + [p_low + (p_high - p_low) * x for _ in range(cycles) for x in (ramp, 1.0 - ramp)])
    return _pressure_program(make_bed, strokes, targets, pi, "pressure hysteresis", csv_path, progress)


# ------------------------------------------------------------------ reading a record

MIN_SAMPLES = 50


def actuator_record(data, i: int, channels: str = "tpsQ") -> dict[str, np.ndarray]:
    """Channels of actuator i (1..6) from a record (dict or :class:`~spinehil.core.channels.Channels`),
    checked: present, finite, equally long, time increasing, at least 50 samples."""
    where = getattr(data, "source", "") or "record"
    out = {}
    for c in channels:
        name = "t" if c == "t" else f"{c}{i}"
        if name not in data:
            have = ", ".join(data.data if hasattr(data, "data") else data)
            raise InputError(f"{where}: channel {name!r} missing (has {have})")
        x = np.asarray(data[name], dtype=float).ravel()
        bad = np.nonzero(~np.isfinite(x))[0]
        if len(bad):
            raise InputError(f"{where}: channel {name!r} sample {bad[0]} is not finite ({x[bad[0]]})")
        out[c] = x
    lengths = {len(x) for x in out.values()}
    if len(lengths) != 1:
        raise InputError(f"{where}: channels of actuator {i} differ in length ({sorted(lengths)})")
    if len(out[channels[0]]) < MIN_SAMPLES:
        raise InputError(f"{where}: only {len(out[channels[0]])} samples; an identification "
                         f"record needs at least {MIN_SAMPLES}")
    if "t" in out and np.any(np.diff(out["t"]) <= 0):
        k = int(np.nonzero(np.diff(out["t"]) <= 0)[0][0]) + 1
        raise InputError(f"{where}: time channel 't' does not increase at sample {k}")
    return out


def _segments(x: np.ndarray, jump: float) -> np.ndarray:
    """Segment number of every sample: a new segment where |x_k - x_k-1| > jump."""
    return np.concatenate([[0], np.cumsum(np.abs(np.diff(x)) > jump)])


def _runs(key: np.ndarray, ok: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the maximal runs of samples with ok and a constant key."""
    edge = np.concatenate([[True], (key[1:] != key[:-1]) | (ok[1:] != ok[:-1]), [True]])
    b = np.nonzero(edge)[0]
    return [(int(a), int(c)) for a, c in zip(b[:-1], b[1:]) if ok[a]]


# ------------------------------------------------------------------ p,s,F analysis (4.3.1, 4.3.2)

@dataclass
class SettledPoints:
    """Mean values of the settled samples, one per stroke and pressure step (as Table 4.2)."""

    stroke: np.ndarray       # index of the stroke segment
    s: np.ndarray            # [m]
    p: np.ndarray            # [Pa]
    Q: np.ndarray            # [N]
    u: np.ndarray            # mean valve voltage [V] (NaN where not recorded)
    n: np.ndarray            # samples averaged


def settled_points(t, p, s, Q, u=None, dp: float = PRESSURE_STEP_PA, band: float = 1e3,
                   smooth_s: float = 0.05, min_run_s: float = 0.2,
                   stroke_jump: float = 0.5e-3) -> SettledPoints:
    """Settled force-pressure pairs of a p,s,F record (the thesis's selection, 4.3.1).

    The thesis kept the samples within 1 mbar of the target pressure and took
    the mean force per target. Here the target is the nearest multiple of
    ``dp`` [Pa] (Table 4.1's grid; the record does not carry it) and the test
    is on the pressure smoothed over ``smooth_s`` [s] (the sensor noise,
    3 mbar rms, exceeds 1 mbar): a sample is settled when the smoothed
    pressure lies within ``band`` [Pa] (default 10 mbar, 5 % of a step) of
    the target and it belongs to a run of such samples of at least
    ``min_run_s`` [s] (overshoots cross the band in a few ms). Strokes are
    told apart by jumps of the stroke channel over ``stroke_jump`` [m]. Each
    point is the mean of s, p, Q (and u) over its settled samples.
    """
    t, p, s, Q = (np.asarray(x, float) for x in (t, p, s, Q))
    u = np.full_like(p, np.nan) if u is None else np.asarray(u, float)
    dt = float(np.median(np.diff(t)))
    w = max(1, int(round(smooth_s / dt)))
    p_smooth = np.convolve(p, np.ones(w) / w, mode="same")
    grid = np.round(p_smooth / dp)
    seg = _segments(s, stroke_jump)
    ok = np.abs(p_smooth - grid * dp) < band
    ok[: w // 2] = ok[len(ok) - w // 2:] = False          # the smoothing's edges
    key = seg * 100000 + grid.astype(np.int64)
    min_run = max(1, int(round(min_run_s / dt)))
    keep = np.zeros(len(p), bool)
    for a, b in _runs(key, ok):
        if b - a >= min_run:
            keep[a:b] = True
    if not keep.any():
        raise InputError(f"p,s,F record: no settled pressure step found (none held within "
                         f"{band / 100:.0f} mbar of a multiple of {dp / 1e5:g} bar for {min_run_s:g} s)")
    idx = np.nonzero(keep)[0]
    keys, first, inv = np.unique(key[idx], return_index=True, return_inverse=True)
    cnt = np.bincount(inv)
    mean = lambda x: np.bincount(inv, weights=x[idx]) / cnt
    order = np.argsort(first)                       # in recording order
    a = np.column_stack([seg[idx][first], mean(s), mean(p), mean(Q), mean(u), cnt])[order]
    return SettledPoints(a[:, 0].astype(int), a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5].astype(int))


def linear_branch(p, Q, tol_N: float = 2.0) -> np.ndarray:
    """Which of one stroke's points lie on the linear (unbuckled) branch; mask in the given order.

    The thesis observed Q linear in p at a fixed stroke (4.3.2) and started the
    steps at p_offs, "the lowest pressure which did not lead to a folding of
    the muscle" (4.3.1). Below the fold the force stops following the
    pressure (dQ/dp collapses). Found from the data: going down from the
    highest pressure, each point is compared with the line through the two
    points above it; points are accepted while the difference stays within
    ``tol_N`` [N] + 4 x the rms of these differences over the upper half; the
    first point outside and all below it are the buckled region. (Local lines,
    not one line: the stroke yields with the force on the bed, ~0.25 mm over
    a stroke's steps, which bends Q(p) by a few N.) p_offs is the lowest
    accepted pressure.
    """
    p, Q = np.asarray(p, float), np.asarray(Q, float)
    if len(p) < 3:
        raise InputError(f"a stroke needs at least 3 settled pressure steps, got {len(p)}")
    order = np.argsort(p)
    ps, Qs = p[order], Q[order]
    res = np.zeros(len(p))
    for j in range(len(p) - 3, -1, -1):
        slope = (Qs[j + 2] - Qs[j + 1]) / (ps[j + 2] - ps[j + 1])
        res[j] = Qs[j] - (Qs[j + 1] + slope * (ps[j] - ps[j + 1]))
    upper = res[len(p) // 2: len(p) - 2]
    tol = tol_N + 4.0 * (float(np.sqrt(np.mean(upper ** 2))) if len(upper) else 0.0)
    accepted = np.ones(len(p), bool)
    for j in range(len(p) - 3, -1, -1):
        if abs(res[j]) > tol:
            accepted[: j + 1] = False
            break
    mask = np.empty(len(p), bool)
    mask[order] = accepted
    return mask


@dataclass
class StrokeLine:
    """One stroke's linear branch Q = Q_0 + p dQ/dp and the dV/ds estimates (eqs. 4.27, 4.30)."""

    s: float                 # mean stroke [m]
    p_offs: float            # lowest pressure on the linear branch [Pa]
    p_max: float             # highest measured pressure [Pa]
    slope: float             # dQ/dp [m^2] = dV/ds (eq. 4.27): the slope estimator
    intercept: float         # Q at p = 0 of the line [N] (spring + rubber, not F_s alone)
    dVds_thesis: float       # -mean(F_m / p) with F_m = F_s - Q (eq. 4.23), nominal spring [m^2]
    n_points: int
    n_buckled: int


@dataclass
class PSFResult:
    """What the p,s,F record gives: points, per-stroke lines, eq. 4.28 and dV/ds, V(s)."""

    points: SettledPoints
    on_branch: np.ndarray            # mask over points: used for the fits
    strokes: list[StrokeLine]
    force: ForcePolynomial
    dVds_coef: np.ndarray            # dV/ds = sum c_k (s/S)^k [m^2]
    dVds_order: int
    V0: float                        # [m^3]
    p_range: tuple[float, float]     # [Pa]

    def dVds(self, s) -> np.ndarray:
        """The fitted dV/ds [m^2] at stroke s [m]."""
        return np.polynomial.polynomial.polyval(np.asarray(s, float) / S_SCALE_M, self.dVds_coef)

    def volume(self, s) -> np.ndarray:
        """V(s) = V0 + integral_0^s dV/ds [m^3] (4.3.2)."""
        integ = np.polynomial.polynomial.polyint(self.dVds_coef) * S_SCALE_M
        return self.V0 + np.polynomial.polynomial.polyval(np.asarray(s, float) / S_SCALE_M, integ)


def _count_distinct(x: np.ndarray, tol: float) -> int:
    x = np.sort(np.asarray(x, float))
    return 1 + int(np.sum(np.diff(x) > tol)) if len(x) else 0


def _exponents(degree: int, s_degree: int | None = None) -> list[tuple[int, int]]:
    s_max = degree if s_degree is None else min(degree, s_degree)
    return [(i, j) for i in range(s_max + 1) for j in range(degree + 1) if i + j <= degree]


def fit_force_polynomial(s, p, Q, degree: int = 9) -> ForcePolynomial:
    """Least-squares fit of eq. 4.28, Q = sum a_ij s^i p^j over i + j <= degree.

    s [m], p [Pa], Q [N]; the polynomial is in s / 20 mm and p / 5 bar
    (conditioning). The powers of s are limited to (distinct strokes - 1),
    strokes within 0.5 mm counting as one (a single stroke, as Table 4.2,
    fits the pressure terms only). Errors as the thesis reports them (Figure
    4.11): maximum and RMS residual [N], maximum as % of the largest |Q|.
    """
    s, p, Q = (np.asarray(x, dtype=float).ravel() for x in (s, p, Q))
    if not (len(s) == len(p) == len(Q)):
        raise InputError(f"stroke, pressure and force must have the same length ({len(s)}, {len(p)}, {len(Q)})")
    for name, x in (("stroke", s), ("pressure", p), ("force", Q)):
        if not np.all(np.isfinite(x)):
            raise InputError(f"{name} values must be finite (sample {int(np.nonzero(~np.isfinite(x))[0][0])})")
    exps = _exponents(degree, _count_distinct(s, 0.5e-3) - 1)
    if len(Q) <= len(exps):
        raise InputError(f"{len(Q)} samples cannot determine {len(exps)} coefficients of degree {degree}")
    A = _design(s, p, exps)
    coef, *_ = np.linalg.lstsq(A, Q, rcond=None)
    err = A @ coef - Q
    return ForcePolynomial(degree, exps, coef, float(np.abs(err).max()), float(np.sqrt(np.mean(err ** 2))),
                           float(np.abs(err).max() / np.abs(Q).max() * 100.0))


def fit_volume(s, dVds, order: int = 7, V_ref: float = V_REF_M3, s_ref: float = S_REF_M
               ) -> tuple[np.ndarray, float]:
    """4.3.2: dV/ds(s) as a polynomial of ``order`` (thesis 7th) in s / 20 mm through the
    per-stroke estimates (s [m], dV/ds [m^2]), and V0 = V(0) [m^3] from the assumed
    V(s_ref) = V_ref: V(s) = V0 + integral_0^s dV/ds (the integral of eq. 4.30).

    The order is limited to (strokes - 1). Returns (coefficients [m^2], V0 [m^3]).
    """
    s, d = np.asarray(s, float), np.asarray(dVds, float)
    order = min(order, len(s) - 1)
    coef = np.polynomial.polynomial.polyfit(s / S_SCALE_M, d, order)
    integ = np.polynomial.polynomial.polyint(coef) * S_SCALE_M
    V0 = V_ref - float(np.polynomial.polynomial.polyval(s_ref / S_SCALE_M, integ))
    return coef, V0


def analyse_psf(data, i: int = 1, degree: int = 9, dvds_order: int = 7, **settle) -> PSFResult:
    """Points, buckled region, eq. 4.28 and dV/ds, V(s) of actuator i's p,s,F record.

    ``settle`` goes to :func:`settled_points`. Per stroke (:class:`StrokeLine`)
    two dV/ds estimates: the slope dQ/dp of the linear branch (eq. 4.27:
    Q = F_s + p dV/ds, so the slope is dV/ds whatever the p-independent part
    is) and the thesis's average of F_m/p with F_m = F_s - Q from the nominal
    spring (eq. 4.30; it also carries the rubber's pressure-independent force,
    see docs/actuator_notes.md). The slope estimator feeds the model.
    """
    r = actuator_record(data, i, "tupsQ" if f"u{i}" in data else "tpsQ")
    pts = settled_points(r["t"], r["p"], r["s"], r["Q"], r.get("u"), **settle)
    on = np.zeros(len(pts.p), bool)
    lines = []
    for k in np.unique(pts.stroke):
        idx = np.nonzero(pts.stroke == k)[0]
        if len(idx) < 3:
            continue                                # a stroke change without steps
        m = linear_branch(pts.p[idx], pts.Q[idx])
        if m.sum() < 2:
            continue
        sel = idx[m]
        on[sel] = True
        slope, icpt = np.polyfit(pts.p[sel], pts.Q[sel], 1)
        Fs = -SPRING_C_N_PER_M * (SPRING_SP_M + pts.s[sel])
        lines.append(StrokeLine(float(pts.s[sel].mean()), float(pts.p[sel].min()), float(pts.p[sel].max()),
                                float(slope), float(icpt), float(-np.mean((Fs - pts.Q[sel]) / pts.p[sel])),
                                int(len(idx)), int(len(idx) - m.sum())))
    if not lines:
        raise InputError("p,s,F record: no stroke with at least 3 settled pressure steps")
    force = fit_force_polynomial(pts.s[on], pts.p[on], pts.Q[on], degree)
    s_l = np.array([ln.s for ln in lines])
    coef, V0 = fit_volume(s_l, [ln.slope for ln in lines], dvds_order)
    return PSFResult(pts, on, lines, force, coef, min(dvds_order, len(lines) - 1), V0,
                     (float(pts.p[on].min()), float(pts.p[on].max())))


# ------------------------------------------------------------------ step responses (4.3.3)

@dataclass
class StepResponse:
    """One voltage step at a fixed stroke: time since the step [s] and pressure [Pa]."""

    kind: str                # "rise" (from 2 V, eq. 4.31) or "fall" (from 8 V, eq. 4.33)
    u: float                 # [V]
    s: float                 # [m]
    t: np.ndarray
    p: np.ndarray


def step_responses(t, u, p, s, refs=(U_REF_RISE_V, U_REF_FALL_V), tol_V: float = 1e-3,
                   min_hold_s: float = 0.2) -> list[StepResponse]:
    """The voltage steps of a Table 4.3 record: every run of constant u (within
    ``tol_V`` [V], at least ``min_hold_s`` [s]) that follows such a run at the
    2 V (rise) or 8 V (fall) reference. Time counts from the step (the last
    sample before it is t = 0)."""
    t, u, p, s = (np.asarray(x, float) for x in (t, u, p, s))
    seg = _segments(u, tol_V)
    starts = np.concatenate([[0], np.nonzero(np.diff(seg))[0] + 1, [len(u)]])
    dt = float(np.median(np.diff(t)))
    long = [(a, b) for a, b in zip(starts[:-1], starts[1:]) if (b - a) * dt >= min_hold_s]
    out = []
    for (a0, b0), (a, b) in zip(long[:-1], long[1:]):
        if b0 != a or any(abs(u[a] - r) < tol_V for r in refs):
            continue
        for kind, ref in zip(("rise", "fall"), refs):
            if abs(u[a0] - ref) < tol_V:
                sl = slice(a - 1, b)
                out.append(StepResponse(kind, float(round(u[a], 6)), float(s[a:b].mean()),
                                        t[sl] - t[a - 1], p[sl].copy()))
    if not out:
        raise InputError(f"voltage-step record: no step from the {refs[0]:g} V or {refs[1]:g} V "
                         f"reference found (Table 4.3 protocol: held voltages of {min_hold_s:g} s or more)")
    return out


def fit_step_response(t, p, kind: str) -> tuple[float, float, float, float]:
    """Least squares (eq. 4.32) of one step response: t [s], p [Pa].

    rise, eq. 4.31: p = k1 (1 - exp(-k2 t)) + k3; fall, eq. 4.33:
    p = l1 exp(-l2 t) + l3. Returns (k1 or l1 [Pa], k2 or l2 [1/s], k3 or
    l3 [Pa], rms residual [Pa]).
    """
    from scipy.optimize import curve_fit

    t, p = np.asarray(t, float), np.asarray(p, float) / 1e5          # fit in bar
    if len(t) < 10:
        raise InputError(f"step response: only {len(t)} samples (need at least 10)")
    if kind == "rise":
        f = lambda tt, a1, a2, a3: a1 * (1.0 - np.exp(-a2 * tt)) + a3
        a3 = p[0]
        a1 = p[-1] - p[0]
    elif kind == "fall":
        f = lambda tt, a1, a2, a3: a1 * np.exp(-a2 * tt) + a3
        a3 = p[-1]
        a1 = p[0] - p[-1]
    else:
        raise InputError(f"step response kind must be 'rise' or 'fall', got {kind!r}")
    level = p[0] + 0.632 * (p[-1] - p[0])
    cross = np.nonzero((p - level) * np.sign(p[-1] - p[0]) >= 0)[0]
    a2 = 1.0 / max(t[cross[0]] if len(cross) else t[-1] / 3, 1e-3)
    try:
        (a1, a2, a3), _ = curve_fit(f, t, p, p0=(a1, a2, a3),
                                    bounds=([-np.inf, 1e-3, -np.inf], [np.inf, 1e4, np.inf]), maxfev=5000)
    except RuntimeError as exc:
        raise InputError(f"step response ({kind}): the exponential fit did not converge: {exc}") from None
    rms = float(np.sqrt(np.mean((f(t, a1, a2, a3) - p) ** 2)))
    return a1 * 1e5, a2, a3 * 1e5, rms * 1e5


@dataclass
class StepTables:
    """Eqs. 4.31/4.33 parameters per stroke and voltage and their medians over the strokes."""

    u_grid: np.ndarray           # [V]
    strokes: np.ndarray          # [m]
    k_all: np.ndarray            # (n_strokes, 3, n_u): k1 [Pa], k2 [1/s], k3 [Pa]; NaN: not measured
    l_all: np.ndarray            # (n_strokes, 3, n_u): l1 [Pa], l2 [1/s], l3 [Pa]
    rms_rise: np.ndarray         # (n_strokes, n_u) fit residuals [Pa]
    rms_fall: np.ndarray
    k: np.ndarray = field(init=False)   # (3, n_u) medians over strokes
    l: np.ndarray = field(init=False)

    def __post_init__(self):
        self.k = np.nanmedian(self.k_all, axis=0)
        self.l = np.nanmedian(self.l_all, axis=0)

    def spread(self) -> dict:
        """Stroke sensitivity (Figure 4.21): over the voltages, the median and the maximum of
        the coefficient of variation across strokes [%] of k2 and l2, and the largest
        standard deviation across strokes of the steady pressures k1 + k3 and l3 [Pa]."""
        def cv(x):
            with np.errstate(invalid="ignore", divide="ignore"):
                return np.nanstd(x, axis=0) / np.abs(np.nanmedian(x, axis=0)) * 100.0
        ss_rise = self.k_all[:, 0] + self.k_all[:, 2]
        return {"k2_cv_median_percent": float(np.nanmedian(cv(self.k_all[:, 1]))),
                "k2_cv_max_percent": float(np.nanmax(cv(self.k_all[:, 1]))),
                "l2_cv_median_percent": float(np.nanmedian(cv(self.l_all[:, 1]))),
                "l2_cv_max_percent": float(np.nanmax(cv(self.l_all[:, 1]))),
                "k1_plus_k3_std_max_Pa": float(np.nanmax(np.nanstd(ss_rise, axis=0))),
                "l3_std_max_Pa": float(np.nanmax(np.nanstd(self.l_all[:, 2], axis=0)))}


def fit_step_tables(responses: list[StepResponse], stroke_tol: float = 0.5e-3) -> StepTables:
    """Fit every response (:func:`fit_step_response`) and tabulate by stroke and voltage.

    The grid holds the voltages with both a rise and a fall at one stroke at
    least; the model's tables are the medians over the strokes (the thesis
    found the parameters "quite insensitive to muscle stroke"; see
    :meth:`StepTables.spread` for how true that is here).
    """
    rise = {r.u for r in responses if r.kind == "rise"}
    fall = {r.u for r in responses if r.kind == "fall"}
    u_grid = np.array(sorted(rise & fall))
    if len(u_grid) < 2:
        raise InputError(f"voltage-step record: need rises and falls at 2 voltages at least, "
                         f"got rises at {sorted(rise)} V and falls at {sorted(fall)} V")
    s_all = np.array([r.s for r in responses])
    order = np.sort(s_all)
    centres = [order[0]]
    for x in order[1:]:
        if x - centres[-1] > stroke_tol:
            centres.append(x)
    centres = np.array(centres)[::-1]
    ns, nu = len(centres), len(u_grid)
    k_all, l_all = np.full((ns, 3, nu), np.nan), np.full((ns, 3, nu), np.nan)
    rms = {"rise": np.full((ns, nu), np.nan), "fall": np.full((ns, nu), np.nan)}
    for r in responses:
        if r.u not in u_grid:
            continue
        a = int(np.argmin(np.abs(centres - r.s)))
        b = int(np.searchsorted(u_grid, r.u))
        *par, e = fit_step_response(r.t, r.p, r.kind)
        (k_all if r.kind == "rise" else l_all)[a, :, b] = par
        rms[r.kind][a, b] = e
    return StepTables(u_grid, centres, k_all, l_all, rms["rise"], rms["fall"])


def analyse_steps(data, i: int = 1) -> StepTables:
    """Eqs. 4.31-4.33 tables of actuator i's voltage-step record (dict or Channels)."""
    r = actuator_record(data, i, "tups")
    return fit_step_tables(step_responses(r["t"], r["u"], r["p"], r["s"]))


# ------------------------------------------------------------------ pressure hysteresis

@njit(cache=True)
def dahl_path(x, width):
    """The Dahl state along a path x (z = 0 at its first sample), as the improved controller
    updates it (:func:`platform_ctrl.control_kernels._dahl`: dz/dx = (1 - z sgn dx) / width)."""
    z = np.zeros(len(x))
    for k in range(1, len(x)):
        z[k] = _dahl(z[k - 1], x[k] - x[k - 1], width)
    return z


def _centred_mean(x: np.ndarray, half: int) -> np.ndarray:
    """Moving mean over 2 half + 1 samples, centred (no lag), shorter at the ends."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    k = np.arange(len(x))
    lo, hi = np.maximum(k - half, 0), np.minimum(k + half + 1, len(x))
    return (c[hi] - c[lo]) / (hi - lo)


@dataclass
class HysteresisFit:
    """The force's pressure hysteresis of one actuator (:func:`analyse_hysteresis`)."""

    width_Pa: float            # Dahl width of the pressure [Pa]
    amplitude_N: float         # a in Q = g(s, p) + a z [N]
    amplitude_by_stroke_N: list   # a fitted on each stroke alone, at the same width [N]
    width_range_Pa: tuple      # the widths searched whose rms is within 1 % of the best [Pa]
    rms_without_N: float       # rms of the force residual with no hysteresis term [N]
    rms_with_N: float          # ... with it [N]
    samples: int
    strokes: int


def analyse_hysteresis(data, force: ForcePolynomial, i: int = 1, widths_Pa=None, skip_s: float = 1.5,
                       smooth_s: float = 0.01, stroke_jump_m: float = 1e-3) -> HysteresisFit:
    """Width and amplitude of the force's Dahl hysteresis in the pressure, from a record of
    pressure ramps at fixed strokes (:func:`hysteresis_experiment`, or any record of slow
    pressure cycles at a few strokes).

    Per stroke (a new one where the stroke jumps by more than ``stroke_jump_m`` [m]), the
    first ``skip_s`` [s] dropped (the state's start is unknown), the residual
    Q - g(s, p) of the identified force polynomial ``force`` is regressed on a quadratic in
    p per stroke (what the polynomial misses locally) and a z(p), z the Dahl state of the
    pressure; least squares for each width of ``widths_Pa`` (default 31 from 5 mbar to
    0.5 bar, logarithmic), the width with the smallest residual kept. z is driven by the
    pressure smoothed over +-``smooth_s`` [s] (centred): driven by the raw samples, their
    noise moves z as it moves g(s, p), and the fit takes a wide, large term for the
    sensor noise (the improved controller drives z by its smooth pressure reference).
    """
    r = actuator_record(data, i, "tpsQ")
    widths = np.geomspace(5e2, 5e4, 31) if widths_Pa is None else np.asarray(widths_Pa, float)
    if not (widths.size and np.all(np.isfinite(widths)) and np.all(widths > 0)):
        raise InputError("pressure hysteresis: the widths must be positive numbers of Pa")
    seg = _segments(r["s"], stroke_jump_m)
    half = max(0, round(smooth_s / SAMPLE_TIME_S))
    keep, p_smooth = np.zeros(len(seg), bool), np.empty(len(seg))
    cols = []
    for k in range(int(seg.max()) + 1):
        m = seg == k
        t_k, p_k = r["t"][m], r["p"][m]
        keep[m] = t_k - t_k[0] > skip_s
        p_smooth[m] = _centred_mean(p_k, half)
        x = (r["p"] - p_k.mean()) / 1e5 * m
        cols += [m.astype(float), x, x * x]
    if int(keep.sum()) < MIN_SAMPLES:
        raise InputError(f"pressure hysteresis: only {int(keep.sum())} samples after the first {skip_s:g} s "
                         f"of each stroke; a record of slow pressure cycles needs at least {MIN_SAMPLES}")
    if np.ptp(r["p"][keep]) < 5 * widths.max():      # z would not reach its branches
        raise InputError(f"pressure hysteresis: the pressure spans {np.ptp(r['p'][keep]) / 1e5:.2f} bar, "
                         f"less than five times the widest width searched ({widths.max() / 1e5:g} bar)")
    y = (r["Q"] - force(r["s"], r["p"]))[keep]
    base = np.column_stack(cols)[keep]
    c0 = np.linalg.lstsq(base, y, rcond=None)[0]
    rms0 = float(np.sqrt(np.mean((base @ c0 - y) ** 2)))
    starts = [np.nonzero(seg == k)[0] for k in range(int(seg.max()) + 1)]
    z_of = lambda w: np.concatenate([dahl_path(p_smooth[idx], float(w)) for idx in starts])[keep]
    fits = []
    for w in widths:
        X = np.column_stack([base, z_of(w)])
        c = np.linalg.lstsq(X, y, rcond=None)[0]
        fits.append((float(np.sqrt(np.mean((y - X @ c) ** 2))), float(w), float(c[-1])))
    rms, w, a = min(fits)
    near = [f[1] for f in fits if f[0] <= 1.01 * rms]
    z, stroke_of = z_of(w), seg[keep]
    by_stroke = []
    for k in range(len(starts)):
        m = stroke_of == k
        X = np.column_stack([base[m][:, 3 * k:3 * k + 3], z[m]])
        by_stroke.append(float(np.linalg.lstsq(X, y[m], rcond=None)[0][-1]))
    return HysteresisFit(w, a, by_stroke, (min(near), max(near)), rms0, rms, int(len(y)), len(starts))


# ------------------------------------------------------------------ the model and its report

@dataclass
class Identification:
    """One actuator's identified model with the intermediate results and a report."""

    model: ActuatorModel
    psf: PSFResult
    steps: StepTables
    report: dict
    hysteresis: HysteresisFit | None = None


def build_model(psf: PSFResult, steps: StepTables, name: str, hysteresis: HysteresisFit | None = None) -> ActuatorModel:
    """The :class:`ActuatorModel` of one actuator from its two analyses (and its pressure
    hysteresis, if identified: ``force_hysteresis``)."""
    s = np.array([ln.s for ln in psf.strokes])
    order = np.argsort(s)
    p_offs = np.array([ln.p_offs for ln in psf.strokes])
    model = ActuatorModel(name, psf.force, psf.dVds_coef, psf.V0, steps.u_grid, steps.k, steps.l,
                          psf.p_range, p_min_table=(s[order], p_offs[order]))
    model.fit_report = fit_report(psf, steps)
    if hysteresis is not None:
        model.force_hysteresis = (("pressure", hysteresis.width_Pa, hysteresis.amplitude_N),)
        model.fit_report["pressure_hysteresis"] = hysteresis_report(hysteresis)
    return model


def fit_report(psf: PSFResult, steps: StepTables) -> dict:
    """The fit errors as the thesis reports them, with the unit in each key."""
    f = psf.force
    lines = psf.strokes
    s = np.array([ln.s for ln in lines])
    slope = np.array([ln.slope for ln in lines])
    fit_dv = psf.dVds(s)
    # if the rates scale with 1/V(s) (eq. 4.12: f1 = gamma R T phi / V), k2 V(s) varies less than k2
    k2V = steps.k_all[:, 1] * psf.volume(steps.strokes)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        k2V_cv = float(np.nanmedian(np.nanstd(k2V, axis=0) / np.abs(np.nanmedian(k2V, axis=0)))) * 100.0
    return {
        "force_polynomial": {"degree": f.degree, "terms": len(f.exponents), "points": int(psf.on_branch.sum()),
                             "max_error_N": f.max_error_N, "rms_error_N": f.rms_error_N,
                             "max_error_percent": f.max_error_percent,
                             "max_abs_Q_N": float(np.abs(psf.points.Q[psf.on_branch]).max())},
        "buckling": {"s_mm": (s * 1e3).round(3).tolist(),
                     "p_offs_bar": [round(ln.p_offs / 1e5, 4) for ln in lines],
                     "points_buckled": [ln.n_buckled for ln in lines]},
        "volume": {"dVds_order": psf.dVds_order,
                   "dVds_slope_cm2": (slope * 1e4).round(3).tolist(),
                   "dVds_thesis_Fm_over_p_cm2": [round(ln.dVds_thesis * 1e4, 3) for ln in lines],
                   "dVds_polynomial_max_residual_percent": float(np.max(np.abs(fit_dv - slope) / np.abs(slope)) * 100),
                   "V0_cm3": psf.V0 * 1e6, "V0_assumption": "V(+20 mm) = 78.5 cm^3 tube + 15 cm^3 hose"},
        "valve_steps": {"u_V": steps.u_grid.tolist(), "fits": int(np.isfinite(steps.rms_rise).sum()
                                                                  + np.isfinite(steps.rms_fall).sum()),
                        "rms_rise_median_mbar": float(np.nanmedian(steps.rms_rise) / 100),
                        "rms_rise_max_mbar": float(np.nanmax(steps.rms_rise) / 100),
                        "rms_fall_median_mbar": float(np.nanmedian(steps.rms_fall) / 100),
                        "rms_fall_max_mbar": float(np.nanmax(steps.rms_fall) / 100),
                        **steps.spread(), "k2_times_V_cv_median_percent": k2V_cv},
    }


def identify(psf_data, steps_data, i: int = 1, name: str | None = None, hysteresis_data=None,
             **options) -> Identification:
    """Identify actuator i from a p,s,F record and a voltage-step record (dicts or Channels),
    and, given ``hysteresis_data`` (a record of :func:`hysteresis_experiment`), the force's
    pressure hysteresis (:func:`analyse_hysteresis`, into ``model.force_hysteresis``).

    ``options`` go to :func:`analyse_psf` (degree, dvds_order, settling).
    """
    psf, hy = analyse_force(psf_data, i, hysteresis_data, **options)
    steps = analyse_steps(steps_data, i)
    model = build_model(psf, steps, name or f"actuator {i}", hy)
    return Identification(model, psf, steps, model.fit_report, hy)


def analyse_force(psf_data, i: int = 1, hysteresis_data=None, **options) -> tuple[PSFResult, HysteresisFit | None]:
    """The p,s,F analysis (:func:`analyse_psf`, ``options``) and, given ``hysteresis_data``, the
    pressure hysteresis about its force polynomial (:func:`analyse_hysteresis`). The polynomial
    is the loop's centre, not its rising branch, although the staircase only rises: in each
    1 s hold the PI's hunting (a few mbar) walks the truth's Dahl state back to within
    0.1 of 0 (docs/actuator_notes.md, "Pressure hysteresis")."""
    psf = analyse_psf(psf_data, i, **options)
    return psf, None if hysteresis_data is None else analyse_hysteresis(hysteresis_data, psf.force, i)


def hysteresis_report(hy: HysteresisFit) -> dict:
    """The pressure-hysteresis fit with the unit in each key."""
    return {"width_bar": hy.width_Pa / 1e5, "width_range_bar": [w / 1e5 for w in hy.width_range_Pa],
            "amplitude_N": hy.amplitude_N, "amplitude_by_stroke_N": hy.amplitude_by_stroke_N,
            "rms_without_N": hy.rms_without_N, "rms_with_N": hy.rms_with_N, "samples": hy.samples,
            "strokes": hy.strokes}


def table_4_2() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The thesis's measured force over pressure at s = -8 mm: (s [m], p [Pa], Q [N])."""
    c = read_csv(data_path("table_4_2.csv"))
    return c["s1"], c["p1"], c["Q1"]


# ------------------------------------------------------------------ against the truth (report only)

def truth_muscle(bed, i: int):
    """The truth plant's muscle characteristic of actuator i (1..n) of a TestBed, with its
    spread (:class:`~platform_ctrl.muscle.MuscleParams`): for reports and tests only."""
    from platform_ctrl import muscle as mu

    P = bed.P[i - 1]
    return mu.MuscleParams(tuple(mu.area_k(P, x) for x in mu.S_NODES_M),
                           tuple(mu.threshold_k(P, x) for x in mu.S_NODES_M), P[6], P[7], P[8], P[9])


def truth_comparison(ident: Identification, bed, i: int) -> dict:
    """How the identified model of actuator i compares with the simulated rig's truth.

    Reads the truth plant's parameter row of actuator i (i = 1..n) of ``bed``:
    for reporting, never for the identification. Compares, over the measured
    region (each stroke from its p_offs to its highest pressure): the force
    polynomial with the truth characteristic eq. 4.27 of the cold muscle
    (without braid hysteresis or warm-up drift, which the record contains if
    those effects are on) and of the warm muscle (threshold lowered by the
    drift's full amount; the 21-stroke experiment runs ~4 drift time
    constants, so most of it is warm); dV/ds (both estimators) with -A(s); V(0); and the
    steady pressures k1 + k3 (rises) and l3 (falls) with the truth valve's
    leak balance at the mid supply pressure.
    """
    from platform_ctrl import muscle as mu
    from platform_ctrl import plant as pl
    from platform_ctrl import pneumatics as pn

    P = bed.P[i - 1]
    mp = truth_muscle(bed, i)
    warm_scale = 1.0 + P[pl.I_ALPHA] * (P[pl.I_TW] - P[pl.I_TC]) if P[pl.I_TAU] > 0 else 1.0
    mp_warm = replace(mp, p0_nodes=tuple(x * warm_scale for x in mp.p0_nodes))
    psf, model = ident.psf, ident.model
    lines = psf.strokes

    def force_errors(m):
        e = [model.force(ln.s, p) - mu.actuator_force(m, ln.s, p)
             for ln in lines for p in [np.linspace(ln.p_offs, ln.p_max, 50)]]
        return np.concatenate(e)

    errs, errs_warm = force_errors(mp), force_errors(mp_warm)
    s = np.array([ln.s for ln in lines])
    A = mu.effective_area(mp, s)
    rel = lambda est: float(np.max(np.abs(np.asarray(est) + A) / A) * 100.0)
    s_fine = np.linspace(s.min(), s.max(), 81)

    def steady(u, side):
        x = (u - P[pl.I_UC]) / P[pl.I_US] + side * 0.5 * P[pl.I_PLAY]
        lo, hi = pn.P_ATM, bed.supply.mid
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            flow = pn.valve_mass_flow_k(x, mid, bed.supply.mid, P[pl.I_C], P[pl.I_B], P[pl.I_DZ],
                                        P[pl.I_OV], P[pl.I_LEAK], pn.T_REF)
            lo, hi = (mid, hi) if flow > 0 else (lo, mid)
        return 0.5 * (lo + hi) - pn.P_ATM

    u = model.u_grid
    ss_rise = np.array([steady(x, -1) for x in u])
    ss_fall = np.array([steady(x, +1) for x in u])
    return {
        "force_vs_truth_max_N": float(np.abs(errs).max()),
        "force_vs_truth_rms_N": float(np.sqrt(np.mean(errs ** 2))),
        "force_vs_warm_truth_max_N": float(np.abs(errs_warm).max()),
        "force_vs_warm_truth_rms_N": float(np.sqrt(np.mean(errs_warm ** 2))),
        "dVds_slope_vs_truth_max_percent": rel([ln.slope for ln in lines]),
        "dVds_polynomial_vs_truth_max_percent": float(np.max(np.abs(model.dVds(s_fine) + mu.effective_area(mp, s_fine))
                                                             / mu.effective_area(mp, s_fine)) * 100),
        "dVds_thesis_Fm_over_p_vs_truth_max_percent": rel([ln.dVds_thesis for ln in lines]),
        "V0_identified_cm3": model.V0 * 1e6,
        "V0_truth_cm3": float(mu.volume(mp, 0.0)) * 1e6,
        "volume_vs_truth_max_percent": float(np.max(np.abs(model.volume(s_fine) - mu.volume(mp, s_fine))
                                                    / mu.volume(mp, s_fine)) * 100),
        "steady_rise_vs_truth_max_mbar": float(np.max(np.abs(model.k[0] + model.k[2] - ss_rise)) / 100),
        "steady_fall_vs_truth_max_mbar": float(np.max(np.abs(model.l[2] - ss_fall)) / 100),
        "p_fold_truth_bar": [round(float(mu.fold_pressure(mp, ln.s)) / 1e5, 4) for ln in lines],
        # the truth's braid hysteresis in the pressure (0 N with the effect off), Q = g + a z_p
        "pressure_hysteresis_truth": {"amplitude_N": float(P[pl.I_HP]), "width_bar": float(P[pl.I_DPH]) / 1e5},
    }

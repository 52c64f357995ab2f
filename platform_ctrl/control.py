"""Actuator force control: the thesis's model-based controller (4.4) and an improved one.

Both controllers are vectorised over n actuators (1 on the test bed, 6 on the
platform), each with its own identified :class:`ActuatorModel`, and both sit
behind the same :class:`Guard`, which owns the limits and the safe state.

Inputs each call: the sampled sensors ``{"Q" [N], "p" [Pa], "s" [m],
"saturated"}`` and the target forces F_T [N] (push positive). Output: valve
set-points [V], always finite and within 0-10 V.

Sign convention: more pressure pulls (Q falls), so the correcting voltage is
``-(K_P e + K_I integral e)`` with e = F_T - F; Figure 4.23 adds "the PID
output" without stating its sign, and only this sign gives negative feedback.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from platform_ctrl.actuator_model import ActuatorModel
from platform_ctrl.control_kernels import N_STATE, improved_step, pack
from platform_ctrl.signals import Measurement

log = logging.getLogger("spinehil.control")

# Table 4.4: target force [N] -> K_P [V/N], K_I [V/(N s)], 1/dT [1/s]
TABLE_4_4 = np.array([
    [200, 0.004, 0.02, 2], [150, 0.004, 0.0275, 2], [100, 0.004, 0.0275, 2], [50, 0.004, 0.0325, 2],
    [0, 0.004, 0.06, 2], [-50, 0.004, 0.06, 2], [-100, 0.004, 0.06, 2], [-150, 0.004, 0.035, 2],
    [-200, 0.004, 0.015, 4], [-250, 0.001, 0.015, 4], [-300, 0.001, 0.015, 4], [-350, 0.001, 0.02, 4],
    [-400, 0.0005, 0.04, 6]])


def table_4_4(F_T: float) -> tuple[float, float, float]:
    """(K_P [V/N], K_I [V/(N s)], dT [s]) at target force F_T [N], interpolated as the
    thesis's Simulink lookup tables (clamped at the table ends)."""
    F = TABLE_4_4[::-1, 0]
    kp = float(np.interp(F_T, F, TABLE_4_4[::-1, 1]))
    ki = float(np.interp(F_T, F, TABLE_4_4[::-1, 2]))
    inv_dT = float(np.interp(F_T, F, TABLE_4_4[::-1, 3]))
    return kp, ki, 1.0 / inv_dT


# ------------------------------------------------------------------ limits and safe state

@dataclass
class Limits:
    """What the guard enforces whatever the target (SI)."""

    u_min: float = 0.0                  # valve set-point range [V]
    u_max: float = 10.0
    p_max: float = 6.0e5                # muscle rating (MAS-20, 6 bar) [Pa]
    load_cell: float = 1250.0           # Novatech F256 [N] (3.6)
    stroke: float = 0.019               # |s| 1 mm inside the +-20 mm end stops [m]
    envelope_margin: float = 5.0        # inside eqs. 3.4/3.5 [N]
    # A frozen sensor: a force or pressure reading that stays bit-identical for frozen_samples
    # while the leg's other reading (its pressure, its force) moves by more than frozen_moved_N /
    # frozen_moved_Pa since (a still platform read by 16-bit converters may repeat a reading for
    # many samples; a force moving 2 N under a pressure that reads the same does not happen), or
    # every one of the 18 readings the same for frozen_frame_samples (a stuck acquisition).
    frozen_samples: int = 12
    frozen_moved_N: float = 2.0
    frozen_moved_Pa: float = 2.0e3      # 20 mbar, ~2 N through dQ/dp (Table 4.2)
    frozen_frame_samples: int = 50


def envelope(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leg force limits [N] at stroke s [m]: (pull, eq. 3.5 at full pressure; push, eq. 3.4)."""
    return _envelope_k(np.asarray(s, float))


@njit(cache=True)
def _envelope_k(s):
    r = (0.6455 + s) * 1e3
    return -0.304 * r ** 2 + 361.3 * r - 107095.7, -7.0 * r + 4768.5


@njit(cache=True)
def _all_within(Q, p, s, sat, F_T, last, same, anchor, track_frozen, frozen_n, moved, frame_n,
                p_max, stroke, load_cell, margin):
    """True when every sensor and target is within the guard's limits: the compiled
    fast path of :meth:`Guard.check` (which words the first violation when it is not).
    Counts the identical consecutive samples of each channel in ``same`` (n, 3),
    ``last`` (n, 3) holding the previous sample (NaN before the first) and ``anchor``
    (n, 3) the leg's other reading (pressure for the force, force for the pressure) when
    the channel's run of equal samples began, when ``track_frozen``; ``moved`` (3,): how
    far that other reading must move for a run of ``frozen_n`` to mean a frozen sensor;
    ``frame_n``: a run of every channel that means a stuck acquisition. Units as
    :meth:`Guard.check`."""
    ok = True
    least = 1 << 30
    for i in range(Q.shape[0]):
        for j in range(3):
            v = Q[i] if j == 0 else (p[i] if j == 1 else s[i])
            if not math.isfinite(v) or sat[i, j]:
                ok = False
            if track_frozen:
                other = p[i] if j == 0 else Q[i]
                if v == last[i, j]:
                    same[i, j] += 1
                else:
                    same[i, j] = 0
                    anchor[i, j] = other
                last[i, j] = v
                least = min(least, same[i, j])
                if j < 2 and same[i, j] >= frozen_n and abs(other - anchor[i, j]) > moved[j]:
                    ok = False
        if not math.isfinite(F_T[i]) or p[i] > p_max or abs(s[i]) > stroke or abs(Q[i]) > load_cell:
            ok = False
        pull, push = _envelope_k(s[i])
        if not (pull + margin <= F_T[i] <= push - margin) or abs(F_T[i]) > load_cell:
            ok = False
    if track_frozen and least >= frame_n:
        ok = False
    return ok


class Guard:
    """Checks sensors and targets each sample; on the first violation it latches the
    safe state and logs why.

    Safe state: hold the muscle pressure where it was last good (the mean of the last
    good samples, :data:`GOOD_MEAN_S`), open loop,
    with the identified voltage-pressure map (k1 + k3 of eq. 4.31), so that the
    force stays where it was: the valve's own 5 V centre would drift to its leak
    balance pressure (several bar) and move the leg by hundreds of newtons.
    """

    def __init__(self, models: list[ActuatorModel], limits: Limits = Limits(), expect_noise: bool = True):
        self.models, self.lim, self.expect_noise = models, limits, expect_noise
        n = len(models)
        self.reason: str | None = None
        self.bad_channel: tuple[int, int] | None = None
        self.events: list[tuple[float, str]] = []
        self.p_good = np.zeros(n)       # [Pa] mean of the last good pressures (GOOD_MEAN_S)
        self.Q_good = np.zeros(n)       # [N] and forces
        self._n_good = 0
        self.hold_force = False         # hold the forces too (a specimen in the slot), see _hold
        self._last = np.full((n, 3), np.nan)    # the previous sample (Q, p, s) of each actuator
        self._same = np.zeros((n, 3), np.int64)
        self._anchor = np.zeros((n, 3))
        self.u_hold = np.full(n, 5.0)
        self._u_hist: list[np.ndarray] = []
        self.u_int = np.zeros(n)
        self.dt = 1e-3          # the guard runs every sample

    def check(self, t: float, meas: Measurement, F_T: np.ndarray) -> str | None:
        """The first violated limit as a message, or None."""
        lim = self.lim
        Q, p, s = (np.ascontiguousarray(x, float) for x in (meas.Q, meas.p, meas.s))
        sat = np.ascontiguousarray(meas.saturation())
        F_T = np.ascontiguousarray(F_T, float)
        moved = np.array([lim.frozen_moved_Pa, lim.frozen_moved_N, np.inf])
        if _all_within(Q, p, s, sat, F_T, self._last, self._same, self._anchor, self.expect_noise,
                       lim.frozen_samples, moved, lim.frozen_frame_samples,
                       lim.p_max, lim.stroke, lim.load_cell, lim.envelope_margin):
            return None
        # something is out: name the first violation (the frozen counts are updated)
        y = np.stack([Q, p, s], axis=1)
        names = ("force", "pressure", "position")
        for i, j in zip(*np.nonzero(~np.isfinite(y))):
            self.bad_channel = (i, j)
            return f"actuator {i + 1}: {names[j]} sensor reads {y[i, j]} (not a number)"
        for i, j in zip(*np.nonzero(sat)):
            self.bad_channel = (i, j)
            return f"actuator {i + 1}: {names[j]} sensor saturated at {_fmt(j, y[i, j])}"
        if self.expect_noise:
            other = np.stack([p, Q, np.zeros_like(s)], axis=1)
            hit = np.argwhere((self._same >= lim.frozen_samples) & (np.abs(other - self._anchor) > moved))
            if len(hit):
                i, j = hit[0]
                self.bad_channel = (int(i), int(j))
                return (f"actuator {i + 1}: {names[j]} sensor frozen at {_fmt(j, y[i, j])} for "
                        f"{self._same[i, j]} samples while its {names[1 - j]} moved")
            if self._same.min() >= lim.frozen_frame_samples:
                self.bad_channel = (0, 0)
                return f"every sensor frozen for {self._same.min()} samples (a stuck acquisition)"
        for i in np.nonzero(~np.isfinite(F_T))[0]:
            return f"actuator {i + 1}: target force {F_T[i]} is not a number"
        for i in np.nonzero(p > lim.p_max)[0]:
            return f"actuator {i + 1}: pressure {p[i] / 1e5:.2f} bar above the rating {lim.p_max / 1e5:.1f} bar"
        for i in np.nonzero(np.abs(s) > lim.stroke)[0]:
            return f"actuator {i + 1}: stroke {s[i] * 1e3:.2f} mm beyond +-{lim.stroke * 1e3:.1f} mm"
        for i in np.nonzero(np.abs(Q) > lim.load_cell)[0]:
            return f"actuator {i + 1}: force {Q[i]:.1f} N beyond the load cell's {lim.load_cell:.0f} N"
        pull, push = envelope(s)
        m = lim.envelope_margin
        for i in range(len(F_T)):
            if not (pull[i] + m <= F_T[i] <= push[i] - m) or abs(F_T[i]) > lim.load_cell:
                return (f"actuator {i + 1}: target {F_T[i]:.1f} N outside the actuator's limits "
                        f"{pull[i] + m:.1f}..{push[i] - m:.1f} N at s = {s[i] * 1e3:.2f} mm "
                        f"(eqs. 3.4/3.5, load cell {lim.load_cell:.0f} N)")
        return None

    def filter(self, t: float, meas: Measurement, F_T: np.ndarray, u: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """Pass a command through, or the safe command once a limit has tripped.

        The safe command holds each muscle at its last good pressure: from the
        mean good command of 50-100 ms before the trip (the voltage that was
        holding it), with
        an integral correction on the pressure sensor while that sensor is
        healthy, open loop where it is not.
        """
        if self.reason is None:
            why = self.check(t, meas, F_T)
            if why is None and u is not None and not np.isfinite(u).all():
                why = f"controller produced a non-finite valve command {u.tolist()}"
            if why is not None:
                self.trip(t, why)
            else:
                p_now = np.minimum(np.maximum(np.asarray(meas.p, float), 0.0), self.lim.p_max)
                if self._n_good == 0:
                    self.p_good, self.Q_good = p_now, np.array(meas.Q, float)
                else:                       # the mean of the last GOOD_MEAN_S, not one noisy sample
                    a = self.dt / GOOD_MEAN_S
                    self.p_good = self.p_good + a * (p_now - self.p_good)
                    self.Q_good = self.Q_good + a * (np.asarray(meas.Q, float) - self.Q_good)
                self._n_good += 1
                u_ok = np.minimum(np.maximum(u, self.lim.u_min), self.lim.u_max)
                self._u_hist.append(u_ok)
                if len(self._u_hist) > HOLD_HISTORY:
                    self._u_hist.pop(0)
                return u_ok, True
        return self._hold(meas), False

    def _hold(self, meas: Measurement) -> np.ndarray:
        """PI about the hold voltage on the pressure sensor, or on the force sensor
        where the pressure sensor is the faulty one, or open loop if neither is good; with
        :attr:`hold_force` the held pressure also follows the force (HOLD_FORCE_RATE_PA_PER_NS)."""
        y = np.stack([np.asarray(meas.Q, float), np.asarray(meas.p, float)], axis=1)
        sat = meas.saturation()
        good = np.isfinite(y) & ~sat[:, :2]
        if self.bad_channel is not None and self.bad_channel[1] < 2:
            good[self.bad_channel] = False
        u_corr = np.zeros(len(y))
        for i in range(len(y)):
            if self.hold_force and good[i, 0] and good[i, 1]:
                self.p_good[i] = pressure_following_force(self.p_good[i], self.Q_good[i], y[i, 0], self.dt)
            if good[i, 1]:
                e = (self.p_good[i] - y[i, 1]) * PA_PER_N_HOLD      # in force units [N]
            elif good[i, 0]:
                e = y[i, 0] - self.Q_good[i]                       # more push measured: more pressure
            else:
                continue
            self.u_int[i] += HOLD_KI * e * self.dt
            u_corr[i] = HOLD_KP * e + self.u_int[i]
        return np.clip(self.u_hold + u_corr, self.lim.u_min, self.lim.u_max)

    def trip(self, t: float, why: str) -> None:
        """Latch the safe state (hold the last good pressures)."""
        self.reason = why
        self.events.append((t, why))
        log.warning("safe state at t = %.3f s: %s", t, why)
        if len(self._u_hist) >= 2:
            # the commands of 50-100 ms before the trip: before any fault took hold
            old = self._u_hist[: max(1, len(self._u_hist) // 2)]
            self.u_hold = np.mean(old, axis=0)
        else:
            self.u_hold = np.array([_hold_voltage(m, p) for m, p in zip(self.models, self.p_good)])
        self.u_int = np.zeros(len(self.models))


HOLD_HISTORY = 100       # samples of good commands kept for the hold
# [s] the hold's pressures and forces are the mean of the good samples over about this long: the
# last one alone carries its sensor's noise into the hold (the shaft's wrench then drifted
# 4.9-5.8 N over 3 s on five noise seeds after a supervisor stall; docs/interfaces.md)
GOOD_MEAN_S = 0.02
# With a specimen in the slot a hold also keeps each leg's force where it was, from the load cells:
# the held pressure moves by -(force error) x this rate, a 0.5 s integral loop through the
# muscle's dQ/dp (Table 4.2: -157 N/bar); at constant pressure the force creeps with the
# muscle's hysteresis and heating. With an empty slot only the pressures are held.
HOLD_FORCE_RATE_PA_PER_NS = 1.0 / (0.5 * 157.2e-5)


def pressure_following_force(p_hold_Pa, Q_hold_N, Q_N, dt_s: float):
    """A hold's pressure [Pa] after one step dt [s] of the force loop
    (:data:`HOLD_FORCE_RATE_PA_PER_NS`) that keeps the measured force Q [N] at Q_hold [N]; the
    controller's hold and the rig's share it."""
    return p_hold_Pa - HOLD_FORCE_RATE_PA_PER_NS * (Q_hold_N - Q_N) * dt_s
PA_PER_N_HOLD = 1 / 526.0  # pressure errors weighed as force: about 190 N/bar (A at s = 0)
HOLD_KP = 1e-2           # [V/N] proportional correction of the hold (1.9 V/bar of pressure: the rig's gain)
HOLD_KI = 0.03           # [V/(N s)] integral correction of the hold


def _fmt(channel: int, value: float) -> str:
    return (f"{value:.2f} N", f"{value / 1e5:.4f} bar", f"{value * 1e3:.3f} mm")[channel]


def _hold_voltage(m: ActuatorModel, p: float) -> float:
    """The voltage whose steady pressure (k1 + k3) is p [Pa] (identified map)."""
    p_ss = m.k[0] + m.k[2]
    order = np.argsort(p_ss)
    return float(np.interp(p, p_ss[order], m.u_grid[order]))


# ------------------------------------------------------------------ the thesis's controller

class ThesisController:
    """Thesis 4.4 at 100 Hz: u = U^T (eq. 4.40) - (K_P e + K_I integral e).

    Per actuator: stroke rate by backward difference (4.37), target pressure
    p^T = g_s^-1(F^T) (4.38), virtual pressure rate (p^T - p) / dT (4.39),
    U^T = f~1^-1(p~^T + gamma p / V dV/ds s_hat) (4.36/4.40, with the gamma of
    eq. 4.21 that 4.40 drops), PI on the force error. Gains and dT from the
    Table 4.4 schedule over F^T, or fixed (the platform runs of 5.3: K_P =
    0.004, K_I = 0.03, dT = 0.5, 2 or 6 s).
    """

    name = "thesis"

    def __init__(self, models: list[ActuatorModel], dt: float = 0.01, gains: tuple | None = None,
                 dT: float | None = None):
        self.models, self.dt, self.gains, self.dT = models, dt, gains, dT
        n = len(models)
        self.integral = np.zeros(n)
        self.s_prev: np.ndarray | None = None

    def step(self, t: float, meas: Measurement, F_T: np.ndarray) -> np.ndarray:
        Q, p, s = meas.Q, meas.p, meas.s
        s_hat = np.zeros_like(s) if self.s_prev is None else (s - self.s_prev) / self.dt   # (4.37)
        self.s_prev = np.array(s, float)
        u = np.empty(len(self.models))
        for i, m in enumerate(self.models):
            kp, ki, dT = table_4_4(F_T[i]) if self.gains is None else (*self.gains, 0.0)
            if self.dT is not None:
                dT = self.dT
            pT = m.pressure_for_force(s[i], F_T[i])                                  # (4.38)
            p_rate = (pT - p[i]) / dT                                                # (4.39)
            f1 = p_rate + m.f2(s[i], p[i]) * s_hat[i]
            UT = m.inverse_f1(f1, p[i])                                              # (4.40)
            e = F_T[i] - Q[i]
            self.integral[i] += e * self.dt
            u[i] = UT - (kp * e + ki * self.integral[i])
        return u


# ------------------------------------------------------------------ the improved controller

@dataclass
class ImprovedGains:
    """Gains of :class:`ImprovedController` (SI)."""

    k_pressure: float = 60.0        # inner pressure loop bandwidth [1/s]
    k_force_i: float = 25.0         # outer integral on the force error [1/s] (x dp/dQ)
    ref_bandwidth: float = 30.0     # catch-up rate of the governor [1/s]
    rate_fraction: float = 0.5      # of the flow-limited pressure rate the governor uses
    lead: float = 0.0             # preview of the target: hose delay + valve lag [s]
    stroke_filter: float = 0.005    # time constant of the stroke-rate filter [s]


class ImprovedController:
    """A 1 kHz model-based force controller built on the same identified models.

    Per actuator:

    1. reference governor: the target pressure p^T = g_s^-1(F^T(t + lead))
       (eq. 4.38, with the known target previewed by the valve and hose lag)
       is approached at no more than ``rate_fraction`` of the pressure rate the
       valve can deliver there (from the identified step tables at the ends of
       the voltage range), through a critically damped second-order filter, so
       steps never ask the valve for more than it has (no windup, no overshoot);
    2. inner pressure loop: p_dot_des = p_dot_ref + k_p (p_ref + dp_I - p),
       u = f~1^-1((p_dot_des + gamma p/V dV/ds s_dot) V(s)/V(0)) (eq. 4.36 at
       1 kHz, with a filtered stroke rate instead of eq. 4.37's raw difference,
       and the valve's rates scaled from the identification's volume to the
       present one, eq. 4.9, which the thesis's stroke-independent tables omit);
    3. outer force integral: dp_I integrates the force error against the
       reference model's force (the inner loop's expected response), so it
       corrects model error, hysteresis, spread and drift (an online
       re-identification of the force offset) without fighting transients;
       it stops integrating while the valve command saturates (anti-windup);
    4. where the model has one (``ActuatorModel.force_hysteresis``: the Dahl term in the
       pressure that ``spinehil identify --hysteresis`` or a residual-augmented file gives),
       the force's pressure hysteresis is expected in
       the force the pressure is aimed at, so the integral need not catch it up at every
       reversal (:func:`~platform_ctrl.control_kernels.improved_step`; docs/hil.md,
       "Rendering accuracy").
    """

    name = "improved"

    def __init__(self, models: list[ActuatorModel], dt: float = 0.001, gains: ImprovedGains = ImprovedGains()):
        self.models, self.dt, self.g = models, dt, gains
        n = len(models)
        self.arr = pack(models)
        # per leg: p_ref, p_ref_dot, dp_I, filtered stroke, stroke rate, previous p^T, has-previous,
        # the pressure hysteresis' state and the p_ref it last saw (control_kernels.improved_step)
        self.st = np.zeros((n, N_STATE))
        self.gains_arr = np.array([gains.k_pressure, gains.k_force_i, gains.ref_bandwidth,
                                   gains.rate_fraction, gains.stroke_filter])
        self.started = False
        self.t_last = None

    def reset_to(self, meas: Measurement) -> None:
        self.st[:, 0] = np.asarray(meas.p, float)
        self.st[:, 3] = np.asarray(meas.s, float)
        self.started = True

    @property
    def p_ref(self) -> np.ndarray:
        return self.st[:, 0].copy()

    @property
    def dp_I(self) -> np.ndarray:
        return self.st[:, 2].copy()

    def step(self, t: float, meas: Measurement, F_T: np.ndarray, F_T_lead: np.ndarray | None = None) -> np.ndarray:
        """F_T: targets now; F_T_lead: the targets ``lead`` seconds ahead if known.
        One compiled call for all legs (:func:`platform_ctrl.control_kernels.improved_step`)."""
        # the actual period (a real-time process may run late): nominal dt on the first
        # call, then the elapsed time, within 0.5-5 ms
        dt = self.dt if self.t_last is None else min(5e-3, max(5e-4, t - self.t_last))
        self.t_last = t
        if not self.started:
            self.reset_to(meas)
        F_goal = F_T if F_T_lead is None else F_T_lead
        return improved_step(self.arr, self.st, self.gains_arr, np.asarray(meas.Q, float),
                             np.asarray(meas.p, float), np.asarray(meas.s, float),
                             np.asarray(F_T, float), np.asarray(F_goal, float), dt)


# ------------------------------------------------------------------ platform force control (5.2)

class PlatformForceControl:
    """Thesis 5.2: the target wrench at the TCP -> six leg forces Q = J_EE^T w (eq. 5.18)
    at the measured pose, each driven by its own actuator controller.

    The pose comes from forward kinematics of the measured strokes (warm-started
    at the previous pose); a pose that FK cannot find trips the guard. Friction
    in the joints is neglected, as in the thesis.
    """

    def __init__(self, geometry, controller, guard: Guard):
        from platform_ctrl import kinetostatics as ks
        self.ks, self.g, self.ctrl, self.guard = ks, geometry, controller, guard
        self.R, self.p = np.eye(3), geometry.p_EE0.copy()
        self.Jinv = ks.inverse_jacobian(geometry, self.R, self.p)     # J_EE^-1 at (R, p)

    def pose(self, t: float, meas: Measurement) -> tuple[np.ndarray, np.ndarray]:
        try:
            self.R, self.p, _, self.Jinv = self.ks.forward_kinematics_jacobian(
                self.g, self.g.rho_mid + np.asarray(meas.s), self.R, self.p)
        except Exception as exc:           # sensors that no pose explains
            if self.guard.reason is None:
                self.guard.trip(t, f"forward kinematics of the measured strokes failed: {exc}")
        return self.R, self.p

    def leg_targets(self, w_EE: np.ndarray) -> np.ndarray:
        """Q = J_EE^T w [N] (eq. 5.16) at the last measured pose, for the TCP wrench w [N, Nm]."""
        return self.ks.leg_forces_of_jacobian(self.Jinv, self.ks.checked_wrench(w_EE))

    def tcp_wrench(self, Q: np.ndarray) -> np.ndarray:
        """The TCP wrench [N, Nm] (K0 axes) of pushing leg forces Q [N] at the last measured
        pose: w = J_EE^-T Q (eq. 5.16 inverted)."""
        return self.Jinv.T @ np.asarray(Q, float)

"""The HIL nodes as step functions that know nothing of transport (issue 5).

Each node consumes encoded messages (``on_<stream>(payload, now)``) and, when
its time comes (``tick(now)``), returns the messages it publishes as
``[(stream, payload)]``. Each node class declares its streams: ``inputs`` (the
streams it consumes, one ``on_<stream>`` each), ``outputs`` (those it publishes)
and ``wake`` (the inputs it answers at once); :mod:`spinehil.hil.assembly` reads
them, and the runners wire only what it returns: the same objects run in lockstep
in one process (:mod:`spinehil.hil.lockstep`) and as real-time processes over
Zenoh (:mod:`spinehil.hil.realtime`). ``now`` is the node's clock [s]: run time in
lockstep, wall time since the run's start in real time.

Frames (docs/interfaces.md): the platform carries the lower jig half with C6,
the rack holds C5 (thesis 3.6, Figure 3.34). At the neutral TCP pose K6 is the
TCP frame (K0 axes); K5 is fixed in K0 at the segment's unloaded equilibrium
relative to it. Protocol loads in the "segment" frame are loads on C5 at the
K5 origin in K6 axes (thesis Table 2.1).

Target of the legs (wrench the platform must exert at the TCP, K0 axes),
with T(.) the transport of a wrench on C5 from the K5 origin to the K6 origin:

* virtual:  w = -T(w_tissues_full) - T(L): the model supplies the whole segment and
  the legs also apply the protocol load L; with nothing in the specimen slot
  the platform goes where C6 would go relative to C5 under L;
* implant:  w = -T(w_tissues_without_disc) - T(L): the implant between TCP and
  rack carries what it would carry in the segment;
* wrench:   w = the protocol's TCP wrench (thesis chapter 5), no model.
Plus the platform's own weight in every mode (the legs carry it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from platform_ctrl import kinetostatics as ks
from platform_ctrl.control import (Guard, ImprovedController, Limits, PlatformForceControl, ThesisController,
                                   pressure_following_force)
from platform_ctrl.signals import Measurement
from spinehil.core.errors import InputError
from spinehil.core.spatial import cross, so3_exp, so3_log
from spinehil.hil import coupling
from spinehil.hil.messages import DEADLINE_S, EVENT_CODES, FLAG_SAFE, FLAG_TAKEOVER, MODES, STATES, Codec, Inbox

# The rig's own pressure hold: a proportional loop on its pressure sensors about the leak-balance
# voltages, 2 V/bar (the gain of the residual analysis's pressure loop, stable on every leg)
HOLD_GAIN_V_PER_PA = 2.0 / 1e5
# With a specimen in the slot (the shaft, a spring, an implant) the hold also keeps each leg's
# force where it was, from the rig's own load cells (platform_ctrl.control.pressure_following_force).
# With an empty slot (virtual mode) only the pressures are held: their stiffness holds the pose.
# What the hold keeps, learnt while the valve commands come (each ms, none more than 2.5 ms late):
# the forces and pressures are the mean of the last HOLD_REF_S (the load cells' noise, and the
# stale command's drift before the deadline, are not the value at the fault), and the voltage is
# the leak balance plus the commands' mean offset from it over HOLD_BIAS_S (the balance from the
# valve model alone was 0.05 V off: docs/interfaces.md, the rig's hold)
HOLD_REF_S = 0.02
HOLD_BIAS_S = 0.1
HOLD_FRESH_S = 0.0025
HOLD_BIAS_MAX_V = 0.5      # [V] an offset beyond this is a fault of the commands, not of the model
# events that send the supervisor to the safe state: e-stop, deadline missed, process dead, limit,
# clock jump, rig hold (docs/interfaces.md)
SAFE_EVENTS = (1, 2, 3, 4, 6, 9)
# The recorder's heartbeat may pause this long before the supervisor stops the run: it runs
# niced so that the 1 kHz loop keeps the CPU, its bounded queues hold ~1 s of each stream and
# loses nothing in a shorter pause, and a pause of its own moves nothing on the rig (on this
# 2-core machine it paused 251 ms under load, docs/hil.md)
RECORDER_HEARTBEAT_S = 1.0
# The supervisor's heartbeat watch of the other processes: a backstop behind the consumers'
# deadlines (a compiling process started beside a run starved another's heartbeat 200 ms here)
HEARTBEAT_BACKSTOP_S = 1.0
CLOCK_JUMP_S = 0.5        # a sensor sample time going back, or forward by more: a clock jump
# Bumpless handover of the model stream: for HANDOVER_S after a takeover the
# target moves by at most HANDOVER_STEP per message (1 N, 0.025 Nm).
HANDOVER_S = 1.0
HANDOVER_STEP = np.array([1.0, 1.0, 1.0, 0.025, 0.025, 0.025])


@dataclass
class Deadline:
    """A stream's deadline, checked by its consumer: missed when nothing valid came
    for ``limit`` seconds (a dead or stalled producer looks the same)."""

    name: str
    limit: float
    last: float | None = None

    def seen(self, now: float) -> None:
        self.last = now

    def missed(self, now: float) -> bool:
        return self.last is not None and now - self.last > self.limit


@njit(cache=True)
def _tcp_to_K5(x, twist, p_EE0, R_0K5, p_0K5):
    """TCP displacement x [m, rad] and TCP twist [m/s, rad/s, K0] -> (R of the TCP in K0,
    R_K6_K5, p_K6_K5 [m], K5's twist seen from K6 [m/s, rad/s, K6 axes])."""
    R = so3_exp(np.ascontiguousarray(x[3:]))
    p = p_EE0 + x[:3]
    d = p_0K5 - p
    v, om = twist[:3], twist[3:]
    # K5 is fixed, K6 moves with the TCP: the motion of K5 seen from K6
    vd = v + cross(om, d)
    tw = np.empty(6)
    tw[:3] = -(R.T @ vd)
    tw[3:] = -(R.T @ om)
    return R, np.ascontiguousarray(R.T @ R_0K5), R.T @ d, tw


@njit(cache=True)
def _K5_to_tcp(w5, R, p65):
    """A wrench on C5 [N, Nm about K5, K6 axes] -> minus it (on C6, the platform) about
    the TCP (the K6 origin) in K0 axes: the reaction on the platform."""
    F, M = w5[:3], w5[3:]
    M6 = M + cross(p65, F)
    out = np.empty(6)
    out[:3] = -(R @ F)
    out[3:] = -(R @ M6)
    return out


_NO_TWIST = np.zeros(6)


def wrench_on_tcp(wrench, x: np.ndarray, twist: np.ndarray | None, p_EE0: np.ndarray, R_0K5: np.ndarray,
                  p_0K5: np.ndarray, load_5: np.ndarray | None = None) -> np.ndarray:
    """What a C5-C6 element puts on C6 (the platform) at TCP displacement x = [dp (m), rotation
    vector (rad)] from the neutral TCP p_EE0 and TCP twist [m/s, rad/s, K0] (None: static), at
    the TCP in K0 axes [N, Nm]. ``wrench(R_K6_K5, p_K6_K5, twist)`` is the element's wrench on C5
    about K5 (K6 axes), K5 fixed in K0 at (R_0K5, p_0K5); ``load_5`` a load on C5 added to it.
    The frame changes are compiled: the model node calls this about 1.6 times a cycle
    (docs/hil.md, Cheaper hot paths)."""
    R, R65, p65, tw = _tcp_to_K5(np.asarray(x, float), _NO_TWIST if twist is None else np.asarray(twist, float),
                                 p_EE0, R_0K5, p_0K5)
    w5 = wrench(R65, p65, None if twist is None else tw)
    if load_5 is not None:
        w5 = w5 + load_5
    return _K5_to_tcp(np.ascontiguousarray(w5, float), R, p65)


# ------------------------------------------------------------------ rig

class RigNode:
    """The simulated rig (:class:`platform_ctrl.plant.PlatformRig`) as a node: it applies
    the latest valve command and publishes the 18 sensors every sample (1 ms).

    Its own watchdog: when valve commands stop for ``valve_deadline`` (a dead or
    stalled controller), or on its e-stop (:meth:`estop`), the rig enters its hold: it
    holds each muscle at the pressure it had, by the valves' leak balance and a
    proportional loop on its own pressure sensors (:data:`HOLD_GAIN_V_PER_PA`; the
    leak balance alone drifts, and holding the last command would let a pressure run
    away), from the means it learnt while commanded (:data:`HOLD_REF_S`, :data:`HOLD_BIAS_S`).
    The hold latches until the run ends: valve commands are ignored, every
    sensor sample carries the safe flag, and one event (rig hold, or e-stop) tells the
    supervisor. A real rig driver does the same (docs/interfaces.md). Between a command's
    staleness (:data:`HOLD_FRESH_S`) and the deadline the rig coasts on the hold's law,
    unlatched: the next command takes over again.
    """

    period = 1e-3
    inputs = ("valves",)             # streams it consumes (on_<stream>) and produces
    outputs = ("sensors", "event")
    wake = ()                        # valves: applied at the next sample

    def __init__(self, rig, codec: Codec, valve_deadline: float = DEADLINE_S):
        self.rig, self.codec = rig, codec.for_source("rig")
        self.u = rig.hold_voltages() if hasattr(rig, "hold_voltages") else rig.u_last.copy()
        self.seq = 0
        self.event_seq = 0
        self.inbox = Inbox(codec)
        self.valves = Deadline("valves", valve_deadline)
        self.hold: str | None = None        # why the rig holds (latched), None while commanded
        self.t_hold: float | None = None
        self.p_hold: np.ndarray | None = None
        self.u_hold: np.ndarray | None = None
        self._estop = False
        self._lost: str | None = None
        self.p_last: np.ndarray | None = None
        self.Q_last: np.ndarray | None = None
        self.Q_hold: np.ndarray | None = None
        self.Q_ref = self.p_ref = self.u_bias = None     # learnt while commanded (HOLD_REF_S, HOLD_BIAS_S)
        spec = getattr(rig, "specimen", None)
        self.hold_force = getattr(spec, "name", "none") != "none"

    def on_valves(self, payload: bytes, now: float) -> list:
        msg = self.inbox.take(payload, "valves")
        if msg is None or self.hold is not None:
            return []
        self.u = msg["u"].copy()
        self.valves.seen(now)
        return []

    def estop(self) -> None:
        """The rig's own e-stop (a button on a real rig): hold from the next sample on."""
        self._estop = True

    def commander_lost(self, why: str) -> None:
        """The controller is known dead (its liveliness token dropped): hold from the next sample
        on, without waiting for the valve deadline."""
        self._lost = self._lost or why

    def _balance(self) -> np.ndarray:
        return self.rig.hold_voltages() if hasattr(self.rig, "hold_voltages") else self.u.copy()

    def _held_voltages(self) -> np.ndarray:
        """The hold's voltages about which its pressure loop acts: the leak balance plus the
        commands' learnt offset from it (at most HOLD_BIAS_MAX_V)."""
        return self._balance() + np.clip(self.u_bias, -HOLD_BIAS_MAX_V, HOLD_BIAS_MAX_V)

    def _pressure_loop(self, u0: np.ndarray, p_target: np.ndarray) -> np.ndarray:
        """The hold's law: ``u0`` [V] plus :data:`HOLD_GAIN_V_PER_PA` on the pressure error to
        ``p_target`` [Pa], within the valves' 0-10 V."""
        return np.clip(u0 + HOLD_GAIN_V_PER_PA * (p_target - self.p_last), 0.0, 10.0)

    def _fresh(self, now: float) -> bool:
        """A valve command came no more than :data:`HOLD_FRESH_S` ago."""
        return self.valves.last is not None and now - self.valves.last <= HOLD_FRESH_S

    def _learn(self, now: float) -> None:
        """While the commands come: the means the hold starts from (:data:`HOLD_REF_S`,
        :data:`HOLD_BIAS_S`)."""
        if self.p_last is None or not self._fresh(now):
            return
        if self.p_ref is None:
            self.Q_ref, self.p_ref, self.u_bias = self.Q_last.copy(), self.p_last.copy(), self.u - self._balance()
            return
        a = self.period / HOLD_REF_S
        self.Q_ref += a * (self.Q_last - self.Q_ref)
        self.p_ref += a * (self.p_last - self.p_ref)
        self.u_bias += self.period / HOLD_BIAS_S * (self.u - self._balance() - self.u_bias)

    def _enter_hold(self, now: float, why: str) -> list:
        self.hold, self.t_hold = why, now
        learnt = self.p_ref is not None
        self.p_hold = self.p_ref.copy() if learnt else None if self.p_last is None else self.p_last.copy()
        self.Q_hold = self.Q_ref.copy() if learnt else None if self.Q_last is None else self.Q_last.copy()
        self.u_hold = self._held_voltages() if learnt else self._balance()
        code = 1 if self._estop else 9
        out = self.codec.encode("event", self.event_seq, self.rig.time, {"code": [code], "t_event": [self.rig.time]},
                                flags=FLAG_SAFE)
        self.event_seq += 1
        return [("event", out)]

    def tick(self, now: float) -> list:
        out: list = []
        if self.hold is None:
            self._learn(now)
        if self.hold is None and (self._estop or self._lost or self.valves.missed(now)):
            out += self._enter_hold(now, "e-stop" if self._estop else self._lost or
                                    f"no valve command for {self.valves.limit * 1e3:.0f} ms")
        u = self.u
        if self.hold is not None and self.p_hold is not None and self.u_hold is not None:
            if self.hold_force and self.Q_hold is not None:
                self.p_hold = pressure_following_force(self.p_hold, self.Q_hold, self.Q_last, self.period)
            self.u = u = self._pressure_loop(self.u_hold, self.p_hold)
        elif self.p_ref is not None and not self._fresh(now):      # p_ref: learnt, so once commanded
            # the command is stale but its deadline not yet out: coast on the hold's law about the
            # learnt pressures instead of the last command, which drives each pressure on at the
            # rate it asked for then (docs/hil.md, "The rig's coast"); not a fault, not latched
            u = self._pressure_loop(self._held_voltages(), self.p_ref)
        meas = self.rig.step(u)
        self.p_last = np.asarray(meas.p, float).copy()
        self.Q_last = np.asarray(meas.Q, float).copy()
        out.append(("sensors", self.codec.encode("sensors", self.seq, self.rig.time,
                                                 {"Q": meas.Q, "p": meas.p, "s": meas.s,
                                                  "saturated": meas.saturated.astype(float).ravel()},
                                                 flags=FLAG_SAFE if self.hold is not None else 0)))
        self.seq += 1
        return out


class ReplayRigNode:
    """A rig that replays recorded sensor samples (a recording's CSV export or any
    channel CSV with t, Q1..6, p1..6, s1..6) at their recorded times; it ignores
    valve commands (the loop is open: a check of controller and model on real data).

    To take over a running rig's stream (a swap during a run) see :meth:`take_over`."""

    period = 1e-3
    inputs = ("valves",)             # ignored (the loop is open), declared as a rig's
    outputs = ("sensors",)
    wake = ()

    def __init__(self, path, codec: Codec):
        from spinehil.core.channels import read_csv
        c = read_csv(path)
        need = [f"{k}{i}" for k in "Qps" for i in range(1, 7)]
        missing = [n for n in ["t"] + need if n not in c]
        if missing:
            raise InputError(f"{path}: replay needs channels {', '.join(missing)}")
        self.t0 = float(c["t"][0])         # the recording's first sample time [s]
        self.t = c["t"] - self.t0
        self.Q = np.stack([c[f"Q{i}"] for i in range(1, 7)], 1)
        self.p = np.stack([c[f"p{i}"] for i in range(1, 7)], 1)
        self.s = np.stack([c[f"s{i}"] for i in range(1, 7)], 1)
        self.codec, self.seq, self.k = codec.for_source("rig"), 0, 0
        self.inbox = Inbox(codec)
        self.start_s = self.time = 0.0
        self.clock_s = None
        self.flags = 0
        self.path = path

    def take_over(self, clock_s: float, seq: int, start_s: float | None = None) -> None:
        """Go on from a running rig: its sample clock ``clock_s`` [s] (the replay's t_sample
        continues from it: no clock jump) and its last sequence number ``seq``, with the
        takeover flag, so that the controller follows this stream from now on and blends
        its target to it (docs/interfaces.md, Handover). ``start_s`` [s]: the point of the
        recording to go on from (its first sample is 0); default: the recording's sample
        at the live clock (a recording of this run, or of a run on the same clock)."""
        start_s = clock_s - self.t0 if start_s is None else start_s
        if not 0.0 <= start_s < self.t[-1]:
            raise InputError(f"{self.path}: replay start {start_s:.3f} s outside the recording "
                             f"(0..{self.t[-1]:.3f} s)")
        self.start_s = self.time = float(start_s)
        self.k = int(np.searchsorted(self.t, self.time + 1e-9, side="right")) - 1
        self.clock_s, self.seq, self.flags = float(clock_s), int(seq) + 1, FLAG_TAKEOVER

    def on_valves(self, payload: bytes, now: float) -> list:
        return []

    def tick(self, now: float) -> list:
        self.time += self.period
        while self.k + 1 < len(self.t) and self.t[self.k + 1] <= self.time + 1e-9:
            self.k += 1
        k = self.k
        t_sample = self.time if self.clock_s is None else self.clock_s + (self.time - self.start_s)
        out = self.codec.encode("sensors", self.seq, t_sample,
                                {"Q": self.Q[k], "p": self.p[k], "s": self.s[k], "saturated": np.zeros(18)},
                                flags=self.flags)
        self.seq += 1
        return [("sensors", out)]

    @property
    def done(self) -> bool:
        return self.k + 1 >= len(self.t)


# ------------------------------------------------------------------ model

class ModelNode:
    """The C5-C6 model as a node: measured TCP pose and twist -> target wrench of the legs,
    through the virtual coupling (:func:`spinehil.hil.coupling.step`, which holds the
    algorithm; this node decodes the pose, keeps the coupling's state and encodes the answer).

    ``tissues``: a :class:`vertebra_model.model.Segment` (the whole segment for the
    virtual mode, one without its disc for the implant mode) or anything with its
    ``wrench(R_K6_K5, p_K6_K5, twist)``. ``share_axes`` (implant mode): how the
    implant's share is taken over: ``all`` six axes (a low-pass of the tissues' wrench
    at the measured pose), or ``forces`` for an articulating implant (ball and socket)
    that transmits forces through its centre ``share_centre`` [m, K6] and no moment
    beyond its friction: the virtual C6 then turns about that centre and the implant
    takes the forces at once (:func:`spinehil.hil.coupling.params`). ``stiffness``: the
    coupling's K_c [N/m x3, Nm/rad x3] (default :data:`spinehil.hil.coupling.COUPLING_STIFFNESS`).
    """

    inputs = ("pose", "state")       # streams it consumes (on_<stream>) and produces
    outputs = ("wrench",)
    wake = ("pose",)                 # answered at once

    def __init__(self, tissues, geometry, codec: Codec, mode: str = "virtual", name: str = "cylinder",
                 T_0K5: tuple[np.ndarray, np.ndarray] | None = None, stiffness=None,
                 share_axes: str = "all", share_centre=None):
        if mode not in ("virtual", "implant"):
            raise InputError(f"model node: mode {mode!r} needs no model (virtual or implant)")
        self.tissues, self.g, self.mode, self.name = tissues, geometry, mode, name
        self.codec = codec.for_source("model")
        self.seq = 0
        self.inbox = Inbox(codec)
        self.load = np.zeros(6)        # protocol load on C5 (segment frame)
        self.takeover = False
        if T_0K5 is None:
            T_0K5 = reference_K5(geometry)
        self.R_0K5, self.p_0K5 = T_0K5
        self.coupling = coupling.params(mode, geometry.p_EE0, share_axes, share_centre, stiffness)
        self.coupling_state = coupling.State()

    def on_state(self, payload: bytes, now: float) -> list:
        msg = self.inbox.take(payload, "state")
        if msg is not None:
            self.load = msg["load"].copy()
        return []

    def wrench_on_platform(self, x: np.ndarray, twist: np.ndarray | None = None) -> np.ndarray:
        """W(x): what tissues and protocol load put on C6 (the platform) at TCP displacement
        x = [dp (m), rotation vector (rad)] from neutral, at the TCP in K0 axes."""
        return wrench_on_tcp(self.tissues.wrench, x, twist, self.g.p_EE0, self.R_0K5, self.p_0K5, self.load)

    def target(self, pose: np.ndarray, twist: np.ndarray, t_sample: float | None = None) -> np.ndarray:
        """The legs' target wrench at the TCP, K0 axes [N, Nm] for the measured TCP pose [m, rad]
        and twist [m/s, rad/s] (K0) sampled at ``t_sample`` [s]: one cycle of the virtual
        coupling (:func:`spinehil.hil.coupling.step`); the node keeps its new state."""
        self.coupling_state, w = coupling.step(self.coupling, self.coupling_state, pose, twist, t_sample,
                                               self.wrench_on_platform, self.load)
        return w

    def on_pose(self, payload: bytes, now: float) -> list:
        msg = self.inbox.take(payload, "pose")
        if msg is None:
            return []
        try:
            w = self.target(msg["pose"], msg["twist"], msg.t_sample)
        except Exception as exc:          # a pose the model cannot evaluate: say so, send nothing
            self.inbox.reject(f"model failed: {exc}")
            return []
        flags = FLAG_TAKEOVER if self.takeover else 0
        out = self.codec.encode("wrench", self.seq, msg.t_sample, {"wrench": w, "pose_seq": [msg.seq]},
                                flags=flags)
        self.seq += 1
        return [("wrench", out)]


def reference_K5(geometry, params=None) -> tuple[np.ndarray, np.ndarray]:
    """K5 in K0: the segment's unloaded equilibrium relative to K6 at the neutral TCP;
    ``params``: its vertebra parameter set (a name, TOML path or loaded set; default the
    shipped default)."""
    from vertebra_model.model import Segment
    from vertebra_model.parameters import resolve_params
    from vertebra_model.statics import solve_equilibrium
    seg = Segment(resolve_params(params))
    eq = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3)))
    R56, p56 = seg.pose_from_q(eq.q)
    return R56.copy(), geometry.p_EE0 + p56


# ------------------------------------------------------------------ controller

class ControllerNode:
    """Sensors -> TCP pose and twist (FK) -> target wrench -> six leg forces -> valves.

    Enforces, whatever the model sends: the Table 3.6 wrench box and the
    protocol's specimen limits (wrench and motion), and through its
    :class:`~platform_ctrl.control.Guard` the leg forces, pressures, strokes and
    sensor health. Deadlines: sensors, target wrench and supervisor state 15 ms (the wrench in
    virtual and implant modes, whose target must also answer a pose no older than that; the
    state comes at 500 Hz). The rig's safe flag on its sensors trips it too. Any violation
    latches the guard's safe hold (within one sample) and is reported in the status stream.
    """

    period = 1e-3
    watchdog_tick = True             # its tick only catches deadlines when sensors stop: every
                                     # sample's control step checks them (realtime.Loop.run)
    inputs = ("sensors", "wrench", "state")   # streams it consumes (on_<stream>) and produces
    outputs = ("pose", "valves", "status")
    wake = ("sensors",)              # controlled at once; the target waits for the next sample

    def __init__(self, geometry, models, codec: Codec, controller: str = "improved",
                 limits: dict | None = None, deadlines: dict | None = None, expect_noise: bool = True,
                 wrench_box: np.ndarray | None = None, calibration=None, protocol=None):
        self.g, self.codec = geometry, codec.for_source("controller")
        # the sensor calibration (platform_ctrl.calibration): its inverse applied to every sample
        self.correct = calibration.corrector() if calibration is not None else None
        self.valve = calibration.valve_command if calibration is not None else None
        # wrench mode: the protocol's load previewed by the valve inputs' delay the calibration
        # holds (a delay found by spinehil residual), as bench control does; the supervisor's
        # state gives the protocol time. In virtual and implant modes the target is the model's
        # answer, not known ahead: no preview.
        self.preview = (protocol if calibration is not None and calibration.lead_s > 0 and controller == "improved"
                        else None)
        self.lead_s = calibration.lead_s if self.preview is not None else 0.0
        self.t_protocol, self.t_state_rx = 0.0, None
        self.guard = Guard(models, Limits(), expect_noise=expect_noise)
        ctrl = ImprovedController(models) if controller == "improved" else ThesisController(models, dt=1e-3)
        self.pfc = PlatformForceControl(geometry, ctrl, self.guard)
        self.ctrl = ctrl
        d = {"sensors": DEADLINE_S, "wrench": DEADLINE_S, "state": DEADLINE_S, **(deadlines or {})}
        self.deadlines = {k: Deadline(k, v) for k, v in d.items()}
        # the protocol's specimen limits: {axis: SI value} (Fx..Mz, x..phiz)
        self.limits = limits.declared() if hasattr(limits, "declared") else dict(limits or {})
        if wrench_box is None:
            from platform_ctrl.capability import wrench_capability_table
            wrench_box = wrench_capability_table()
        self.box = wrench_box
        self.inbox = Inbox(codec)
        self.meas = None
        self.target = np.zeros(6)
        self.target_good = np.zeros(6)
        self.mode = "wrench"
        self.state = "idle"
        self.protocol_load = np.zeros(6)
        self.seq = {"pose": 0, "valves": 0, "status": 0}
        self.pose = np.concatenate([geometry.p_EE0, np.zeros(3)])
        self.pose0 = self.pose.copy()
        self.twist = np.zeros(6)
        self.t_sample = 0.0
        self.t_pose_ns = 0
        self.last_control = None
        self.latency = 0.0
        self.t_target_sample = None    # sample time of the pose the target answers
        self.fresh = False
        self.u_last = np.full(len(models), 5.0)
        self.took_over = False
        self.rig_took_over = False
        self.blend_until = -1.0
        self.announced = False
        self.watched: str | None = None      # an input's process seen stopped or dead (process_lost)

    # -- inputs
    def on_sensors(self, payload: bytes, now: float) -> list:
        msg = self.inbox.take(payload, "sensors")
        if msg is None:
            return []
        if self.rig_took_over and not msg.flags & FLAG_TAKEOVER:
            self.inbox.reject("sensors from the rig process that was replaced")
            return []
        if msg.flags & FLAG_TAKEOVER and not self.rig_took_over:
            self.rig_took_over = True
            self.blend_until = now + HANDOVER_S       # a new rig process: blend the target to it
        if msg.flags & FLAG_SAFE:
            self._trip(now, "the rig is in its safe hold (safe flag on its sensors)")
        if self.t_sample and (msg.t_sample < self.t_sample or msg.t_sample - self.t_sample > CLOCK_JUMP_S):
            self._trip(now, f"sensor clock jumped from {self.t_sample:.3f} s to {msg.t_sample:.3f} s")
        self.deadlines["sensors"].seen(now)
        sat = msg["saturated"].reshape(6, 3) > 0.5
        self.meas = Measurement(Q=msg["Q"], p=msg["p"], s=msg["s"], saturated=sat, t=msg.t_sample)
        if self.correct is not None:
            self.meas = self.correct(self.meas)
        R_prev = self.pfc.R
        R, p = self.pfc.pose(now, self.meas)
        new = ks.pose_vector(R, p)
        dt = max(msg.t_sample - self.t_sample, 1e-4) if self.t_sample else 1e-3
        a = 0.2                                   # ~5 ms filter of the finite-difference twist
        v = (new[:3] - self.pose[:3]) / dt
        omega = so3_log(np.ascontiguousarray(R @ R_prev.T)) / dt     # [rad/s], K0
        self.twist = (1 - a) * self.twist + a * np.concatenate([v, omega])
        self.pose, self.t_sample = new, msg.t_sample
        self.t_pose_ns = time.time_ns()
        out = self.codec.encode("pose", self.seq["pose"], msg.t_sample, {"pose": self.pose, "twist": self.twist},
                                flags=FLAG_SAFE if self.guard.reason else 0, t_send_ns=self.t_pose_ns)
        self.seq["pose"] += 1
        self.fresh = True
        if self.mode in ("virtual", "implant") and self.t_target_sample is None and self.guard.reason is None:
            # no answer from the model yet: nothing to render (with an empty slot the
            # platform would float off); the rig holds its pressures meanwhile
            return [("pose", out)]
        # control on every new sample, with the newest target: in virtual and implant
        # modes the model's answer to the previous pose (pipelined, see on_wrench)
        return [("pose", out)] + self.control(now)

    def on_wrench(self, payload: bytes, now: float) -> list:
        """A target wrench from the model: the target of the next control step.

        Pipelined: the controller does not wait for the model's answer to the pose it
        has just published; it controls each sensor sample at once with the newest
        target (the answer to the previous pose, ``target_age`` ~1 ms in the status),
        because a round trip to the model over Zenoh would delay every valve command
        and stall the force loops whenever the model is late, while one sample of
        delay on the virtual tissues is small beside the hose delay and the valves'
        bandwidth (docs/hil.md, pipelined control). A model that stops answering is
        caught by the wrench deadline."""
        msg = self.inbox.take(payload, "wrench")
        if msg is None:
            if self.inbox.last_error.startswith("wrench: non-finite"):    # authenticated: the run's model
                self._trip(now, f"model sent a non-finite target wrench ({self.inbox.last_error})")
            return []
        if self.took_over and not msg.flags & FLAG_TAKEOVER:
            self.inbox.reject("wrench from the model process that was replaced")
            return []
        self.deadlines["wrench"].seen(now)
        new = msg["wrench"].copy()
        if msg.flags & FLAG_TAKEOVER and not self.took_over:
            self.took_over = True
            self.blend_until = now + HANDOVER_S       # a new model process: blend to it
        if now < self.blend_until:
            new = self.target + np.clip(new - self.target, -HANDOVER_STEP, HANDOVER_STEP)
        self.target = new
        self.t_target_sample = msg.t_sample
        return []

    def on_state(self, payload: bytes, now: float) -> list:
        msg = self.inbox.take(payload, "state")
        if msg is None:
            return []
        self.deadlines["state"].seen(now)
        self.state = STATES[int(msg["state"][0])]
        self.mode = MODES[int(msg["mode"][0])]
        self.guard.hold_force = self.mode != "virtual"      # a specimen in the slot: hold its forces too
        self.protocol_load = msg["load"].copy()
        self.t_protocol, self.t_state_rx = float(msg["t_protocol"][0]), now
        if (self.preview is not None and self.state in ("running", "hold") and not np.allclose(
                self.preview.target(min(self.t_protocol, self.preview.duration)), self.protocol_load, atol=1e-6)):
            self.preview = None       # the supervisor runs another program than this one: no preview
        if self.state == "safe" and self.guard.reason is None:
            self._trip(now, "supervisor ordered the safe state")
        return []

    def process_lost(self, name: str, what: str) -> None:
        """The launcher saw process ``name`` stop or exit (``what``; docs/interfaces.md, "Local
        process watch"): if it feeds this controller (supervisor, model, rig), trip at the next
        check once the protocol runs, without waiting for that stream's deadline."""
        if name in ("supervisor", "model", "rig"):
            self.watched = self.watched or f"process {name} {what} (the launcher's watch)"

    # -- control
    def _trip(self, now: float, why: str) -> None:
        if self.guard.reason is None:
            self.guard.trip(now, why)

    def _check(self, now: float) -> None:
        live = self.state in ("running", "hold")      # before the start a stall only counts
        if self.watched is not None and live:
            self._trip(now, self.watched)
        for name, d in self.deadlines.items():
            if name == "wrench" and self.mode == "wrench":
                continue
            if d.missed(now) and not live:
                self.inbox.reject(f"{name} deadline missed before the start")
                d.seen(now)
            elif d.missed(now):
                self._trip(now, f"{name} stream missed its {d.limit * 1e3:.0f} ms deadline "
                                f"(last {1e3 * (now - d.last):.1f} ms ago)")
        dw = self.deadlines["wrench"]
        age_limit = dw.limit
        if (self.mode in ("virtual", "implant") and live and self.t_target_sample is not None
                and self.t_sample - self.t_target_sample > age_limit
                and dw.last is not None and now - dw.last < 0.5 * age_limit):
            # the model answers, but about poses long gone (starved, or a queue
            # somewhere): the rendered tissues lag the platform by that much, which
            # the coupling does not survive (docs/hil.md, --rt). A model
            # that has gone silent is left to the deadline above, which says so (the
            # age of its last answer crosses the limit ~1 ms before its deadline does)
            self._trip(now, f"target wrench answers a pose {1e3 * (self.t_sample - self.t_target_sample):.1f} ms "
                            f"old, beyond the {age_limit * 1e3:.0f} ms wrench deadline")
        w = self.target
        lo, hi = self.box[:, 0], self.box[:, 1]
        names = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
        for j in range(6):
            if not lo[j] <= w[j] <= hi[j]:
                self._trip(now, f"target {names[j]} = {w[j]:.2f} outside Table 3.6 [{lo[j]:.1f}, {hi[j]:.1f}]")
        for j, name in enumerate(names):
            m = self.limits.get(name)
            if m is not None and abs(w[j]) > m:
                self._trip(now, f"target {name} = {w[j]:.2f} beyond the protocol's specimen limit {m:g}")
        dp = self.pose - self.pose0
        for key, j in (("x", 0), ("y", 1), ("z", 2)):
            m = self.limits.get(key)
            if m is not None and abs(dp[j]) > m:
                self._trip(now, f"TCP {key} moved {dp[j] * 1e3:.2f} mm, beyond the specimen limit {m * 1e3:.2f} mm")
        for key, j in (("phix", 3), ("phiy", 4), ("phiz", 5)):
            m = self.limits.get(key)
            if m is not None and abs(dp[j]) > m:
                self._trip(now, f"TCP {key} rotated {math.degrees(dp[j]):.2f} deg, beyond the specimen "
                                f"limit {math.degrees(m):.2f} deg")

    def weight_wrench(self) -> np.ndarray:
        """What the legs add to carry the platform's own weight (at the TCP, K0 axes) at the
        measured orientation (:meth:`~platform_ctrl.geometry.PlatformGeometry.weight_wrench`)."""
        return self.g.weight_wrench(self.pfc.R)

    def control(self, now: float, check: bool = True) -> list:
        """One control step on the latest sample: valves and status messages. The guard
        sees each sample once (its frozen-sensor test counts samples)."""
        if self.meas is None:
            return []
        if check:
            self._check(now)
        if self.mode in ("virtual", "implant"):
            w = self.target            # the virtual tissues act whenever the model runs
            age = 0.0 if self.t_target_sample is None else self.t_sample - self.t_target_sample
        else:
            w = self.protocol_load if self.state in ("running", "hold") else np.zeros(6)
            age = 0.0
        if self.guard.reason is None:
            self.target_good = w.copy()
        w_weight = self.weight_wrench()
        Q_T = self.pfc.leg_targets(w + w_weight)
        Q_lead = None
        if self.preview is not None and self.mode == "wrench" and self.state == "running":
            t_ahead = self.t_protocol + (now - self.t_state_rx) + self.lead_s
            Q_lead = self.pfc.leg_targets(self.preview.target(min(t_ahead, self.preview.duration)) + w_weight)
        u_raw = None
        if self.guard.reason is None:
            # the force loops step on the sample clock: the plant moved by the time between its
            # samples, which a starved simulated rig makes shorter than the loop's own clock says
            t = self.t_sample
            u_raw = self.ctrl.step(t, self.meas, Q_T) if Q_lead is None else self.ctrl.step(t, self.meas, Q_T, Q_lead)
        if u_raw is not None and self.valve is not None:
            u_raw = self.valve(u_raw)                 # a valve dead band found: its inverse
        if self.fresh or self.guard.reason is not None:
            u, _ = self.guard.filter(now, self.meas, Q_T, u_raw)
            self.u_last = u
        else:                                       # same sample again: keep the command
            u = self.u_last
        self.fresh = False
        flags = FLAG_SAFE if self.guard.reason else 0
        out = [("valves", self.codec.encode("valves", self.seq["valves"], self.t_sample, {"u": u}, flags=flags))]
        self.seq["valves"] += 1
        self.latency = (time.time_ns() - self.t_pose_ns) * 1e-9
        dt = 0.0 if self.last_control is None else now - self.last_control
        self.last_control = now
        measured = self.pfc.tcp_wrench(self.meas.Q) - w_weight
        out.append(("status", self.codec.encode(
            "status", self.seq["status"], self.t_sample,
            {"target": w, "measured": measured, "Q_target": Q_T, "loop_dt": [dt], "latency": [self.latency],
             "target_age": [age], "fault": [1.0 if self.guard.reason else 0.0]}, flags=flags)))
        self.seq["status"] += 1
        return out

    def tick(self, now: float) -> list:
        """Deadline checks; a trip (here or from a message) sends the hold and a status
        with the fault flag at once, not waiting for the next sample."""
        self._check(now)
        if self.guard.reason is not None and not self.announced:
            self.announced = True
            return self.control(now, check=False)
        return []


# ------------------------------------------------------------------ supervisor

class SupervisorNode:
    """Runs a protocol: the run's state machine (idle, armed, running, hold, safe, done)
    and the protocol load, published every ``period``.

    idle -> armed (``arm``) -> running (``start``; protocol time advances) -> done at
    the protocol's end. ``hold`` freezes the protocol time; an e-stop, a fault
    reported by the controller (its status' fault flag), a missed status deadline
    or a dead process -> safe (latched).
    """

    period = 2e-3          # 500 Hz: the controller and rig hold within their deadline when it stops
    inputs = ("status", "event", "heartbeat")   # streams it consumes (on_<stream>) and produces
    outputs = ("state",)
    wake = ()                        # the status waits for the next tick

    def __init__(self, protocol, codec: Codec, mode: str | None = None, status_deadline: float = 0.05,
                 heartbeat_deadline: float = DEADLINE_S):
        self.p, self.codec = protocol, codec.for_source("supervisor")
        self.mode = mode or protocol.mode
        if self.mode not in MODES:
            raise InputError(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")
        self.state = "idle"
        self.t_protocol = 0.0
        self.last_now = None
        self.seq = 0
        self.inbox = Inbox(codec)
        self.status = Deadline("status", status_deadline)
        self.heartbeat_deadline = heartbeat_deadline
        self.heartbeats: dict[str, float] = {}     # process (source) -> when its last heartbeat came
        self.reason: str | None = None
        self.events: list[tuple[float, str]] = []

    def arm(self) -> None:
        if self.state == "idle":
            self.state = "armed"

    def start(self, now: float) -> None:
        if self.state in ("armed", "hold"):
            self.state = "running"
            self.last_now = now

    def hold(self) -> None:
        if self.state == "running":
            self.state = "hold"

    def safe(self, now: float, why: str) -> None:
        if self.state != "safe":
            self.state = "safe"
            self.reason = why
            self.events.append((now, why))

    def on_status(self, payload: bytes, now: float) -> list:
        msg = self.inbox.take(payload, "status")
        if msg is None:
            return []
        self.status.seen(now)
        if msg["fault"][0] > 0.5 and self.state not in ("safe", "done"):
            self.safe(now, "the controller reports its safe state")
        return []

    def on_event(self, payload: bytes, now: float) -> list:
        """An event from any process of the run: an e-stop, a rig hold, a dead process, a
        limit, a missed deadline or a clock jump -> safe; the others are logged."""
        msg = self.inbox.take(payload, "event")
        if msg is None:
            return []
        code = int(msg["code"][0])
        name = EVENT_CODES.get(code, f"event {code}")
        self.events.append((now, f"{name} from {msg.source}"))
        if code in SAFE_EVENTS and self.state not in ("safe", "done"):
            self.safe(now, f"{name} from the {msg.source}")
        return []

    def on_heartbeat(self, payload: bytes, now: float) -> list:
        """A process's heartbeat: it is alive and its loop runs (see :meth:`tick`)."""
        msg = self.inbox.take(payload, "heartbeat")
        if msg is not None and msg.source != "supervisor":      # its own: a stall it cannot see
            self.heartbeats[msg.source] = now
        return []

    def load(self) -> np.ndarray:
        return self.p.target(min(self.t_protocol, self.p.duration)) if self.state in ("running", "hold", "done") \
            else np.zeros(6)

    def tick(self, now: float) -> list:
        if self.state == "running":
            self.t_protocol += now - self.last_now
            if self.t_protocol >= self.p.duration:
                self.t_protocol = self.p.duration
                self.state = "done"
        self.last_now = now
        if self.state in ("running", "hold") and self.status.missed(now):
            self.safe(now, f"controller status missed its {self.status.limit * 1e3:.0f} ms deadline")
        if self.state in ("running", "hold"):
            for who, t in self.heartbeats.items():
                limit = max(self.heartbeat_deadline, RECORDER_HEARTBEAT_S) if who == "recorder" \
                    else self.heartbeat_deadline
                if now - t > limit:
                    self.safe(now, f"process {who} stalled (no heartbeat for {1e3 * (now - t):.0f} ms)")
                    break
        load = self.load() if self.state != "safe" else np.zeros(6)
        out = self.codec.encode("state", self.seq, now, {"state": [STATES.index(self.state)],
                                                         "mode": [MODES.index(self.mode)],
                                                         "t_protocol": [self.t_protocol], "load": load})
        self.seq += 1
        return [("state", out)]

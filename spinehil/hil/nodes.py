"""The HIL nodes as step functions that know nothing of transport (issue 5).

Each node consumes encoded messages (``on_<stream>(payload, now)``) and, when
its time comes (``tick(now)``), returns the messages it publishes as
``[(stream, payload)]``. The same objects run in lockstep in one process
(:mod:`spinehil.hil.lockstep`) and as real-time processes over Zenoh
(:mod:`spinehil.hil.realtime`). ``now`` is the node's clock [s]: run time in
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
import re
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from platform_ctrl import kinetostatics as ks
from platform_ctrl.control import Guard, ImprovedController, Limits, PlatformForceControl, ThesisController
from spinehil.core.errors import InputError
from spinehil.core.spatial import cross, so3_exp, so3_log
from spinehil.hil.messages import FLAG_SAFE, FLAG_TAKEOVER, MODES, STATES, Codec, Message

G = 9.81
# Virtual coupling (ModelNode.target): N/m x3, Nm/rad x3, and its damping ratio
# against the platform's 5 kg / 0.03 kg m^2. DECISION: measured stable with
# margin on the simulated rig (docs/hil.md reports the margin).
COUPLING_STIFFNESS = np.array([20e3, 20e3, 20e3, 20.0, 20.0, 20.0])
# DECISION (this session): 0.3, on the twist low-passed at DAMPER_CUTOFF_HZ. With no
# damper the virtual specimen was damped only by the muscles' hysteresis: with the
# plant's effects off a 1.9 Hz rocking grew from 1 to 7 deg in 10 s; an unfiltered
# damper at 0.3 settled that but destabilised the loop with the effects on (at 0.7 a
# 13 Hz oscillation grew in 0.1 s); band-limited it does neither (docs/hil.md).
# DECISION (2026-12-16): 0.3 of critical for the stiffness the platform meets (the
# tissues' tangent in series with K_c: coupling_damper), not for K_c alone: where the
# tissues are nearly free (a ball and socket's lateral bending: 4.5 deg at 0.1 Nm) a
# damper sized for K_c dominated the motion, which lagged the load by 60 deg at 0.5 Hz
# and reached 0.1-2 deg of 7.4 deg at its extremes (docs/hil.md).
COUPLING_DAMPING_RATIO = 0.3
PLATFORM_INERTIA = np.array([5.0] * 3 + [0.03] * 3)   # [kg, kg m^2] the damper's mass and inertia
DAMPER_CUTOFF_HZ = 5.0
NEWTON_STEPS = 1          # at most, per cycle on the coupled virtual C6 (warm-started)
VIRTUAL_TAU = 0.005       # [s] time constant of the virtual C6 against the coupling
TANGENT_EVERY = 4         # cycles between refreshes of one tangent column (a full one in 24 ms)
SHARE_TAU = 0.1           # [s] implant mode: time constant of the implant-share low-pass
SHARE_AXES = ("all", "forces")
# implant mode with an articulating implant: damping ratio of the coupling's rotations
ARTICULATING_DAMPING_RATIO = 0.3
# ... and the coupling's rotational stiffness [Nm/rad] (the translations have none: the
# virtual C6 turns about the implant's centre). DECISION (2026-12-16): see ModelNode.
ARTICULATING_COUPLING_NM_PER_RAD = 40.0
# Consumer deadline of the 1 kHz streams: a safe hold within 20 ms of the last
# good sample (15 ms + one cycle), issue 5.
DEADLINE_S = 0.015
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


@dataclass
class Counters:
    accepted: int = 0
    rejected: int = 0
    reasons: dict = field(default_factory=dict)

    def reject(self, why: str) -> None:
        self.rejected += 1
        key = re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", "#", why)[:80]      # one bucket per kind of fault
        self.reasons[key] = self.reasons.get(key, 0) + 1


def _decode(codec: Codec, payload: bytes, kind: str, counters: Counters) -> Message | None:
    try:
        msg = codec.decode(payload)
    except InputError as exc:
        counters.reject(str(exc))
        return None
    if msg.kind != kind:
        counters.reject(f"wrong type {msg.kind} on the {kind} stream")
        return None
    counters.accepted += 1
    return msg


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
    The frame changes are compiled (they cost ~40 us per call in numpy, 1.6 calls per cycle)."""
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
    stalled controller), the rig holds the muscles' present pressures by the
    valves' leak balance (holding the last command would let a pressure run
    away) until commands come again; a real rig driver does the same.
    """

    period = 1e-3

    def __init__(self, rig, codec: Codec, valve_deadline: float = 0.02):
        self.rig, self.codec = rig, codec
        self.u = rig.hold_voltages() if hasattr(rig, "hold_voltages") else rig.u_last.copy()
        self.seq = 0
        self.counters = Counters()
        self.valves = Deadline("valves", valve_deadline)
        self.stale_ticks = 0
        self.last_valve_seq = -1

    def on_valves(self, payload: bytes, now: float) -> list:
        msg = _decode(self.codec, payload, "valves", self.counters)
        if msg is None:
            return []
        if msg.seq <= self.last_valve_seq and not msg.flags & FLAG_TAKEOVER:
            self.counters.reject("old valve sequence")
            return []
        self.last_valve_seq = msg.seq
        self.u = msg["u"].copy()
        self.valves.seen(now)
        self.stale_ticks = 0
        return []

    def tick(self, now: float) -> list:
        if self.valves.missed(now):
            if self.stale_ticks == 0 and hasattr(self.rig, "hold_voltages"):
                self.u = self.rig.hold_voltages()      # the driver's own hold: no runaway
            self.stale_ticks += 1
        meas = self.rig.step(self.u)
        out = self.codec.encode("sensors", self.seq, self.rig.time,
                                {"Q": meas["Q"], "p": meas["p"], "s": meas["s"],
                                 "saturated": meas["saturated"].astype(float).ravel()})
        self.seq += 1
        return [("sensors", out)]


class ReplayRigNode:
    """A rig that replays recorded sensor samples (a recording's CSV export or any
    channel CSV with t, Q1..6, p1..6, s1..6) at their recorded times; it ignores
    valve commands (the loop is open: a check of controller and model on real data).

    To take over a running rig's stream (a swap during a run) see :meth:`take_over`."""

    period = 1e-3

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
        self.codec, self.seq, self.k = codec, 0, 0
        self.counters = Counters()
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

STEP_LIMIT = np.array([5e-4] * 3 + [1e-2] * 3)     # [m, rad] at most 0.5 mm / 0.6 deg per Newton step
RESIDUAL_SCALE = np.array([1.0] * 3 + [10.0] * 3)  # residual norm: N and Nm / 0.1 m
RESIDUAL_TOL = 1e-3                                 # [N] the coupling's balance counts as met


@njit(cache=True)
def _residual_norm(r, scale):
    """The coupling residual's size [N]: forces and moments / 0.1 m (``scale``, RESIDUAL_SCALE)."""
    acc = 0.0
    for i in range(r.shape[0]):
        acc += (r[i] * scale[i]) ** 2
    return math.sqrt(acc)


@njit(cache=True)
def _coupling_newton(K_t, K_c, P, r, limit):
    A = 0.5 * (K_t + K_t.T)
    for i in range(r.shape[0]):
        A[i, i] += K_c[i] + P[i]
    return np.minimum(np.maximum(np.linalg.solve(A, r), -limit), limit)


def _coupling_step(K_t: np.ndarray, K_c: np.ndarray, P: np.ndarray, r: np.ndarray,
                   scale: np.ndarray = RESIDUAL_SCALE, limit: np.ndarray = STEP_LIMIT) -> np.ndarray | None:
    """One Newton step [m, rad] on the virtual C6's coordinates for the coupling residual
    r [N, Nm]: (sym(K_t) + K_c + P)^-1 r, clipped to ``limit`` (STEP_LIMIT); None when r
    is already within RESIDUAL_TOL (compiled: in numpy it cost ~60 us a cycle)."""
    if _residual_norm(r, scale) < RESIDUAL_TOL:
        return None
    return _coupling_newton(K_t, K_c, P, r, limit)


def coupling_damper(K_t: np.ndarray, K_c: np.ndarray, m: np.ndarray, zeta: float) -> np.ndarray:
    """The rendered damper D [Ns/m, Nms/rad; n x n] at damping ratio ``zeta`` for the
    stiffness the platform meets through the coupling: the tissues' tangent K_t (n x n,
    its symmetric part, negative directions clipped) in series with the coupling's
    diagonal K_c, K_s = K_t (K_t + K_c)^-1 K_c, against the diagonal mass/inertia m
    [kg, kg m^2]: D = 2 zeta M^1/2 sqrt(M^-1/2 K_s M^-1/2) M^1/2, so each mode of the
    platform on the rendered tissues is damped at zeta, a stiff one (facets engaged)
    as much as K_c allows and a free one (a joint's neutral zone) hardly at all.
    DECISION (2026-12-16), where the thesis renders no tissue dynamics."""
    sm = np.sqrt(m)
    lam, V = np.linalg.eigh(0.5 * (K_t + K_t.T) / np.outer(sm, sm))   # mass-normalised
    Kt = (V * np.maximum(lam, 0.0)) @ V.T                              # its stiff directions
    kc = np.diag(K_c / m)
    Ks = Kt @ np.linalg.solve(Kt + kc, kc)                             # Kt + kc: positive definite
    lam, V = np.linalg.eigh(0.5 * (Ks + Ks.T))
    return 2 * zeta * sm[:, None] * ((V * np.sqrt(np.maximum(lam, 0.0))) @ V.T) * sm[None, :]


class ModelNode:
    """The C5-C6 model as a node: measured TCP pose and twist -> target wrench of the legs.

    ``tissues``: a :class:`vertebra_model.model.Segment` (the whole segment for the
    virtual mode, one without its disc for the implant mode) or anything with its
    ``wrench(R_K6_K5, p_K6_K5, twist)``. ``share_axes`` (implant mode): how the
    implant's share is taken over (see :meth:`target`): ``all`` six axes (a
    low-pass of the tissues' wrench at the measured pose), or ``forces`` for an
    articulating implant (ball and socket) that transmits forces through its
    centre ``share_centre`` [m, K6] and no moment beyond its friction: the virtual
    C6 then turns about that centre and the implant takes the forces at once.
    """

    def __init__(self, tissues, geometry, codec: Codec, mode: str = "virtual", name: str = "cylinder",
                 T_0K5: tuple[np.ndarray, np.ndarray] | None = None, coupling=None,
                 share_axes: str = "all", share_centre=None):
        if mode not in ("virtual", "implant"):
            raise InputError(f"model node: mode {mode!r} needs no model (virtual or implant)")
        self.tissues, self.g, self.codec, self.mode, self.name = tissues, geometry, codec, mode, name
        self.seq = 0
        self.counters = Counters()
        self.load = np.zeros(6)        # protocol load on C5 (segment frame)
        self.takeover = False
        if T_0K5 is None:
            T_0K5 = reference_K5(geometry)
        self.R_0K5, self.p_0K5 = T_0K5
        k_c = COUPLING_STIFFNESS if coupling is None else np.asarray(coupling, float)
        self.K_c = k_c.copy()
        self.m_q = PLATFORM_INERTIA.copy()   # the platform's mass and inertia on the coordinates q
        self.zeta = COUPLING_DAMPING_RATIO
        self.D_q = None                # the rendered damper on q (coupling_damper)
        self._D_stale = True
        self.q = None                  # the virtual C6's coordinates (see _x_v)
        self.twist_f = np.zeros(6)     # the twist, low-passed at DAMPER_CUTOFF_HZ (the damper's input)
        self.dt_nominal = 1e-3         # [s] the pose period
        self.t_prev = None             # sample time of the last pose answered [s]
        self.t_share = None            # ... and of the last update of the implant share
        self.K_t = None                # -dg/dq, the coupling's tangent
        self.k_col = 0
        self.n_cycle = 0
        self.W_v = np.zeros(6)
        self._W_at = None              # (q, load, centre_f) at which W_v was evaluated
        self.share = np.zeros(6)       # implant mode: what the implant carries (N, Nm at the TCP, K0)
        self.share_tau = SHARE_TAU
        self.centre_f = None           # articulating implant: its centre [m, K0], low-passed
        self._centre_span = 0.0        # [s] since centre_f was last moved
        if share_axes not in SHARE_AXES:
            raise InputError(f"model node: share_axes {share_axes!r}: expected one of {', '.join(SHARE_AXES)}")
        if share_axes == "forces" and share_centre is None:
            raise InputError("model node: share_axes 'forces' needs the implant's centre (share_centre, K6, m)")
        self.share_centre = None if share_centre is None else np.asarray(share_centre, float)
        if self.share_centre is not None:
            # DECISION: a ball and socket has no rotational stiffness of its own and little
            # damping, so the platform's rotation about the ball is held by the rendered
            # tissues alone: with the 3 ms hose delay it oscillated (~5 Hz) until a limit
            # tripped. The rendered damper (coupling_damper, 0.3 of critical; on the
            # rotations only: the ball holds the translations) cures that.
            # DECISION (2026-12-16): the coupling's rotations 2x stiffer than in virtual
            # mode (ARTICULATING_COUPLING_NM_PER_RAD): the platform's rotation sees the
            # tissues in series with it, and the muscles' hysteresis acts through that
            # series stiffness (implant_ball_socket's flexion in lockstep, every effect
            # on: 3.77 / 3.49 / 3.10 / 2.78 deg at 40 / 60 / 90 / 120 Nm/rad against 2.48
            # deg). 40, not stiffer: over Zenoh (the target 2-5 ms old, some poses
            # unanswered) 90 Nm/rad tripped in 2 runs of 3, 40 in none of 3; in lockstep
            # with the target held 3 ms and 30 % of the poses dropped, 60 trips, 40 runs.
            if coupling is None:
                self.K_c[3:] = ARTICULATING_COUPLING_NM_PER_RAD
            self.m_q = PLATFORM_INERTIA[3:].copy()
            self.zeta = ARTICULATING_DAMPING_RATIO

    def on_state(self, payload: bytes, now: float) -> list:
        msg = _decode(self.codec, payload, "state", self.counters)
        if msg is not None:
            self.load = msg["load"].copy()
        return []

    def wrench_on_platform(self, x: np.ndarray, twist: np.ndarray | None = None) -> np.ndarray:
        """W(x): what tissues and protocol load put on C6 (the platform) at TCP displacement
        x = [dp (m), rotation vector (rad)] from neutral, at the TCP in K0 axes."""
        return wrench_on_tcp(self.tissues.wrench, x, twist, self.g.p_EE0, self.R_0K5, self.p_0K5, self.load)

    def _x_v(self, q: np.ndarray) -> np.ndarray:
        """The virtual C6's TCP displacement x_v [m, rad] for its coordinates q: x_v itself, or
        (articulating implant) the rotation vector [rad, K0] of a virtual C6 turned about the
        implant's centre, at ``centre_f`` [m, K0]: where it is measured, low-passed (SHARE_TAU,
        moved every TANGENT_EVERY cycles with the tangent, so W(x_v) can be reused between).
        DECISION: low-passed, not as measured: the virtual translation as measured renders the
        facets' stiffness straight against the stiff ball (10 kN/mm), and the target rang at
        ~170 Hz (the 3 ms hose delay) with the legs off their targets by 18 N, 0.7 Nm."""
        if self.share_centre is None:
            return q
        R_v = so3_exp(np.ascontiguousarray(q))
        return np.concatenate([self.centre_f - R_v @ self.share_centre - self.g.p_EE0, q])

    def _generalized(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W(x_v), g): the wrench on the platform at x_v [N, Nm at the TCP, K0] and its
        generalized force on q: W itself, or its moment about the implant's centre [Nm]."""
        W = self.wrench_on_platform(self._x_v(q))
        return W, self._g_of(q, W)

    def _g_of(self, q: np.ndarray, W: np.ndarray) -> np.ndarray:
        """The generalized force on q of the wrench W at x_v(q) (see :meth:`_generalized`)."""
        if self.share_centre is None:
            return W
        R_v = so3_exp(np.ascontiguousarray(q))
        return W[3:] - cross(R_v @ self.share_centre, W[:3])

    def _tangent_column(self, j: int) -> None:
        """Column j of K_t = -dg/dq at the virtual C6 (central differences)."""
        h = 2e-6 if (len(self.q) == 6 and j < 3) else 2e-5
        d = np.zeros(len(self.q))
        d[j] = h
        self.K_t[:, j] = -(self._generalized(self.q + d)[1] - self._generalized(self.q - d)[1]) / (2 * h)
        self._D_stale = True

    def target(self, pose: np.ndarray, twist: np.ndarray, t_sample: float | None = None) -> np.ndarray:
        """The legs' target wrench at the TCP, K0 axes [N, Nm] through the virtual coupling.

        ``t_sample`` [s]: the pose's sample time. The virtual C6, the damper's filter
        and the share low-pass advance by the time since the last pose answered
        (``dt_nominal`` at least, 20 ms at most), so that a model that skips poses
        (behind, over Zenoh) keeps its dynamics in time rather than in steps.

        The segment is far stiffer (up to ~800 N/mm) than a pneumatic force loop
        can render against a 5 kg platform, so the tissues act through a virtual
        coupling (Colgate's: a spring K_c between the measured TCP and
        a quasi-static virtual C6 x_v): W(x_v) + K_c (x - x_v) = 0, one Newton step
        per cycle with the tangent of W refreshed one column every 4 cycles, and the
        legs exert W(x_v) - D twist_f: a damper on the twist low-passed at 5 Hz
        (unfiltered, through the lagging force loop, it destabilised the loop), at 0.3
        of critical for the stiffness the platform meets, the tissues' tangent in
        series with K_c, against its mass and inertia (:func:`coupling_damper`). At
        rest x = x_v and the twist is zero, so static poses and loads are the
        segment's exactly; the coupling only softens the dynamics.

        Implant mode: the coupling also holds the implant's share (see below). For an
        articulating implant (``share_axes`` ``forces``) the virtual C6 is not free in
        six axes: it turns about the implant's centre, which stays where it is
        measured (the implant holds it), and the coupling acts on the rotation only:
        g(q) + K_c,rot (theta - q) = 0 with g the moment of W(x_v) about the centre.
        """
        R, p = ks.pose_matrix(pose)
        x = np.concatenate([p - self.g.p_EE0, so3_log(np.ascontiguousarray(R))])
        art = self.share_centre is not None
        x_q = x[3:] if art else x                  # the measured pose in the coordinates q
        K_c = self.K_c[3:] if art else self.K_c
        dt = self.dt_nominal
        if t_sample is not None and self.t_prev is not None:
            dt = min(max(t_sample - self.t_prev, self.dt_nominal), 0.02)
        if t_sample is not None:
            self.t_prev = t_sample
        self._centre_span += dt
        if self.q is None:
            if art:
                self.centre_f = p + R @ self.share_centre
            self.q = x_q.copy()
            self.K_t = np.zeros((len(x_q), len(x_q)))
            for j in range(len(x_q)):
                self._tangent_column(j)
        else:                                   # refresh one column every TANGENT_EVERY cycles
            self.n_cycle += 1
            if self.n_cycle % TANGENT_EVERY == 0:
                if art:                         # the centre, low-passed, moves with the tangent
                    a_c = min(1.0, self._centre_span / self.share_tau)
                    self.centre_f = self.centre_f + a_c * (p + R @ self.share_centre - self.centre_f)
                    self._centre_span = 0.0
                self._tangent_column(self.k_col)
                self.k_col = (self.k_col + 1) % len(x_q)
        # proximal (implicit-Euler) term: the virtual C6 moves against a viscosity
        # K_c * VIRTUAL_TAU, so x_v cannot jump from cycle to cycle when a stiff
        # contact (the facets) engages; at rest it vanishes
        P = K_c * VIRTUAL_TAU / dt
        q_prev = self.q.copy()
        share = np.zeros(3) if art else self.share

        def resid(q):
            W, g = self._generalized(q)
            return W, g + K_c * (x_q - q) + share - P * (q - q_prev)

        if (self._W_at is not None and self._W_at[0] is self.q and self._W_at[2] is self.centre_f
                and np.array_equal(self._W_at[1], self.load)):
            # W(x_v) is known from the last accepted step (same x_v, same load, same
            # centre): one wrench evaluation (~66 us) fewer per cycle
            W = self.W_v
            r = self._g_of(self.q, W) + K_c * (x_q - self.q) + share - P * (self.q - q_prev)
        else:
            W, r = resid(self.q)
        scale, limit = (RESIDUAL_SCALE[3:], STEP_LIMIT[3:]) if art else (RESIDUAL_SCALE, STEP_LIMIT)
        refreshed = False
        it = 0
        while it < NEWTON_STEPS:
            it += 1
            step = _coupling_step(self.K_t, K_c, P, r, scale, limit)
            if step is None:
                break
            improved = False
            for _ in range(3):                           # backtrack if the residual grows
                W_n, r_n = resid(self.q + step)
                if _residual_norm(r_n, scale) < _residual_norm(r, scale):
                    improved = True
                    break
                step = 0.5 * step
            if improved:
                self.q, W, r = self.q + step, W_n, r_n
            elif not refreshed:
                # a stale tangent (a contact engaged since): refresh it whole, try again
                for j in range(len(x_q)):
                    self._tangent_column(j)
                refreshed = True
                it -= 1
            else:
                # no descent even with a fresh tangent (a kink of the contact law):
                # creep by the last, smallest step rather than freeze the virtual C6
                self.q, W, r = self.q + step, W_n, r_n
                break
        if self.mode == "implant" and not art and self.n_cycle % TANGENT_EVERY == TANGENT_EVERY // 2:
            # The implant, physically in the slot, carries part of the load; at rest the
            # coupling spring would carry it instead (x_v != x: the tissues evaluated
            # at the wrong pose, 3.7 deg against 2.3 deg). So the coupling also holds
            # S, a low-pass (SHARE_TAU) of minus the tissues' wrench at the MEASURED
            # pose: at rest W(x_v) + K_c (x - x_v) = W(x) has x_v = x, and the legs
            # exert the tissues' wrench at the measured pose, exactly; above 1/SHARE_TAU
            # the tissues still act through the soft coupling. Evaluated every
            # TANGENT_EVERY cycles (one more wrench each time). An articulating implant
            # needs no share: the virtual C6 turns about its centre (above), so the
            # implant takes every force the legs exert at once, and no moment.
            span = TANGENT_EVERY * self.dt_nominal
            if t_sample is not None and self.t_share is not None:
                span = min(max(t_sample - self.t_share, span), 0.1)
            self.t_share = t_sample
            a = min(1.0, span / self.share_tau)
            S = -self.wrench_on_platform(x)
            self.share += a * (S - self.share)
        self.W_v = W
        self._W_at = (self.q, self.load.copy(), self.centre_f)
        a = dt / (1.0 / (2 * math.pi * DAMPER_CUTOFF_HZ) + dt)
        self.twist_f = self.twist_f + a * (np.asarray(twist, float) - self.twist_f)
        if self._D_stale:
            self.D_q = coupling_damper(self.K_t, K_c, self.m_q, self.zeta)
            self._D_stale = False
        out = self.W_v.copy()
        if art:
            out[3:] -= self.D_q @ self.twist_f[3:]
        else:
            out -= self.D_q @ self.twist_f
        return out

    def on_pose(self, payload: bytes, now: float) -> list:
        msg = _decode(self.codec, payload, "pose", self.counters)
        if msg is None:
            return []
        try:
            w = self.target(msg["pose"], msg["twist"], msg.t_sample)
        except Exception as exc:          # a pose the model cannot evaluate: say so, send nothing
            self.counters.reject(f"model failed: {exc}")
            return []
        flags = FLAG_TAKEOVER if self.takeover else 0
        out = self.codec.encode("wrench", self.seq, msg.t_sample, {"wrench": w, "pose_seq": [msg.seq]},
                                flags=flags)
        self.seq += 1
        return [("wrench", out)]


def reference_K5(geometry) -> tuple[np.ndarray, np.ndarray]:
    """K5 in K0: the segment's unloaded equilibrium relative to K6 at the neutral TCP."""
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium
    seg = Segment()
    eq = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3)))
    R56, p56 = seg.pose_from_q(eq.q)
    return R56.copy(), geometry.p_EE0 + p56


# ------------------------------------------------------------------ controller

class ControllerNode:
    """Sensors -> TCP pose and twist (FK) -> target wrench -> six leg forces -> valves.

    Enforces, whatever the model sends: the Table 3.6 wrench box and the
    protocol's specimen limits (wrench and motion), and through its
    :class:`~platform_ctrl.control.Guard` the leg forces, pressures, strokes and
    sensor health. Deadlines: sensors and target wrench 15 ms (the wrench in virtual
    and implant modes, whose target must also answer a pose no older than that),
    supervisor state 250 ms (it comes at 100 Hz). Any violation latches the guard's
    safe hold (within one sample) and is reported in the status stream.
    """

    period = 1e-3

    def __init__(self, geometry, models, codec: Codec, controller: str = "improved",
                 limits: dict | None = None, deadlines: dict | None = None, expect_noise: bool = True,
                 wrench_box: np.ndarray | None = None):
        self.g, self.codec = geometry, codec
        self.guard = Guard(models, Limits(), expect_noise=expect_noise)
        ctrl = ImprovedController(models) if controller == "improved" else ThesisController(models, dt=1e-3)
        self.pfc = PlatformForceControl(geometry, ctrl, self.guard)
        self.ctrl = ctrl
        d = {"sensors": DEADLINE_S, "wrench": DEADLINE_S, "state": 0.250, **(deadlines or {})}
        self.deadlines = {k: Deadline(k, v) for k, v in d.items()}
        # the protocol's specimen limits: {axis: SI value} (Fx..Mz, x..phiz)
        self.limits = limits.declared() if hasattr(limits, "declared") else dict(limits or {})
        self.box = geometry.thesis_table_3_6 if wrench_box is None else wrench_box
        self.counters = Counters()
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
        self.sensor_seq = -1
        self.wrench_seq = -1
        self.fresh = False
        self.u_last = np.full(len(models), 5.0)
        self.took_over = False
        self.rig_took_over = False
        self.blend_until = -1.0
        self.announced = False

    # -- inputs
    def on_sensors(self, payload: bytes, now: float) -> list:
        msg = _decode(self.codec, payload, "sensors", self.counters)
        if msg is None:
            return []
        if self.rig_took_over and not msg.flags & FLAG_TAKEOVER:
            self.counters.reject("sensors from the rig process that was replaced")
            return []
        if msg.seq <= self.sensor_seq and not msg.flags & FLAG_TAKEOVER:
            self.counters.reject("old sensor sequence")
            return []
        if msg.flags & FLAG_TAKEOVER and not self.rig_took_over:
            self.rig_took_over = True
            self.blend_until = now + HANDOVER_S       # a new rig process: blend the target to it
        if self.t_sample and (msg.t_sample < self.t_sample or msg.t_sample - self.t_sample > CLOCK_JUMP_S):
            self._trip(now, f"sensor clock jumped from {self.t_sample:.3f} s to {msg.t_sample:.3f} s")
        self.sensor_seq = msg.seq
        self.deadlines["sensors"].seen(now)
        sat = msg["saturated"].reshape(6, 3) > 0.5
        self.meas = {"Q": msg["Q"], "p": msg["p"], "s": msg["s"], "saturated": sat}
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

        DECISION: pipelined. The controller does not wait for the model's answer to
        the pose it has just published; it controls each sensor sample at once with
        the newest target (the answer to the previous pose, ``target_age`` ~1 ms in
        the status). Over Zenoh a round trip to the model costs ~0.3 ms of transport
        plus the model's ~0.2 ms: waiting put 0.9 ms (p50) between pose and valve
        command and stalled the force loops whenever the model was late; one sample
        of delay on the virtual tissues is small beside the 3 ms hose delay and the
        95 Hz valves. A model that stops answering is caught by the wrench deadline."""
        try:
            msg = self.codec.decode(payload)
        except InputError as exc:
            self.counters.reject(str(exc))
            if "non-finite" in str(exc) and "wrench" in str(exc):
                self._trip(now, f"model sent a non-finite target wrench ({exc})")
            return []
        if msg.kind != "wrench":
            self.counters.reject(f"wrong type {msg.kind} on the wrench stream")
            return []
        self.counters.accepted += 1
        if self.took_over and not msg.flags & FLAG_TAKEOVER:
            self.counters.reject("wrench from the model process that was replaced")
            return []
        if msg.seq <= self.wrench_seq and not msg.flags & FLAG_TAKEOVER:
            self.counters.reject("old wrench sequence")
            return []
        self.wrench_seq = msg.seq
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
        msg = _decode(self.codec, payload, "state", self.counters)
        if msg is None:
            return []
        self.deadlines["state"].seen(now)
        self.state = STATES[int(msg["state"][0])]
        self.mode = MODES[int(msg["mode"][0])]
        self.protocol_load = msg["load"].copy()
        if self.state == "safe" and self.guard.reason is None:
            self._trip(now, "supervisor ordered the safe state")
        return []

    # -- control
    def _trip(self, now: float, why: str) -> None:
        if self.guard.reason is None:
            self.guard.trip(now, why)

    def _check(self, now: float) -> None:
        live = self.state in ("running", "hold")      # before the start a stall only counts
        for name, d in self.deadlines.items():
            if name == "wrench" and self.mode == "wrench":
                continue
            if d.missed(now) and not live:
                self.counters.reject(f"{name} deadline missed before the start")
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
            # the coupling does not survive (a run with a 33 ms lag ran away). A model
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
        """What the legs add to carry the platform's own weight (at the TCP, K0 axes)."""
        r = self.pfc.R @ (self.g.com_P - np.array([0.0, 0.0, self.g.h_EE]))
        W = self.g.mass * G
        return np.array([0.0, 0.0, W, r[1] * W, -r[0] * W, 0.0])     # F = (0, 0, W), M = r x F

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
        u_raw = self.ctrl.step(now, self.meas, Q_T) if self.guard.reason is None else None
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
        measured = self.pfc.tcp_wrench(self.meas["Q"]) - w_weight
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

    period = 1e-2          # 100 Hz: the protocol load is slow; the 1 kHz loop is rig-controller-model

    def __init__(self, protocol, codec: Codec, mode: str | None = None, status_deadline: float = 0.05):
        self.p, self.codec = protocol, codec
        self.mode = mode or protocol.mode
        if self.mode not in MODES:
            raise InputError(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")
        self.state = "idle"
        self.t_protocol = 0.0
        self.last_now = None
        self.seq = 0
        self.counters = Counters()
        self.status = Deadline("status", status_deadline)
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
        msg = _decode(self.codec, payload, "status", self.counters)
        if msg is None:
            return []
        self.status.seen(now)
        if msg["fault"][0] > 0.5 and self.state not in ("safe", "done"):
            self.safe(now, "the controller reports its safe state")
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
        load = self.load() if self.state != "safe" else np.zeros(6)
        out = self.codec.encode("state", self.seq, now, {"state": [STATES.index(self.state)],
                                                         "mode": [MODES.index(self.mode)],
                                                         "t_protocol": [self.t_protocol], "load": load})
        self.seq += 1
        return [("state", out)]

"""The HIL nodes in lockstep in one process: deterministic, faster than real time.

One tick is one rig sample (1 ms): the supervisor publishes its state, the
rig its sensors; every message is delivered at once, in order, to the nodes
that subscribe to its stream (the controller answers sensors with a pose, the
model the pose with a wrench, the controller the wrench with valve commands,
which the rig applies in the next tick). Messages travel encoded, exactly as
over Zenoh, so the codec and every check run as in the real-time processes.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from spinehil.core.errors import InputError
from spinehil.core.spatial import so3_log
from spinehil.hil.messages import Codec
from spinehil.hil.nodes import ControllerNode, ModelNode, RigNode, SupervisorNode


class Bus:
    """In-process routing of (stream, payload) to subscriber callbacks."""

    def __init__(self):
        self.routes: dict[str, list[Callable]] = {}
        self.taps: list[Callable] = []        # see every message (recorder)
        self.now = 0.0
        self.count = 0

    def subscribe(self, stream: str, fn: Callable) -> None:
        self.routes.setdefault(stream, []).append(fn)

    def publish(self, messages: list) -> None:
        q = deque(messages)
        while q:
            stream, payload = q.popleft()
            self.count += 1
            for tap in self.taps:
                tap(stream, payload, self.now)
            for fn in self.routes.get(stream, []):
                q.extend(fn(payload, self.now))


class Lockstep:
    """Supervisor, rig, controller and (virtual/implant) model wired on a :class:`Bus`."""

    def __init__(self, supervisor: SupervisorNode, rig: RigNode, controller: ControllerNode,
                 model: ModelNode | None = None):
        self.sup, self.rig, self.ctrl, self.model = supervisor, rig, controller, model
        self.bus = Bus()
        b = self.bus
        b.subscribe("state", controller.on_state)
        b.subscribe("sensors", controller.on_sensors)
        b.subscribe("wrench", controller.on_wrench)
        b.subscribe("valves", rig.on_valves)
        b.subscribe("status", supervisor.on_status)
        if model is not None:
            b.subscribe("state", model.on_state)
            b.subscribe("pose", model.on_pose)
        self.k = 0
        self.dt = rig.period

    @property
    def now(self) -> float:
        return self.k * self.dt

    def swap_model(self, model: ModelNode) -> None:
        """Replace the model node between two ticks (a process swap, in lockstep)."""
        self.bus.routes["pose"] = [model.on_pose]
        self.bus.routes["state"] = [self.ctrl.on_state, model.on_state]
        model.load = self.model.load.copy() if self.model is not None else model.load
        model.seq = self.model.seq if self.model is not None else 0
        self.model = model

    def swap_rig(self, rig) -> None:
        """Replace the rig node between two ticks (e.g. the simulator by a replay that
        takes over its stream: :class:`~spinehil.hil.nodes.ReplayRigNode` with ``takeover``)."""
        self.bus.routes["valves"] = [rig.on_valves]
        self.rig = rig

    def run_recording_sensors(self, seconds: float, path) -> np.ndarray:
        """Run ``seconds`` and write the 18 sensor channels the controller received, with
        their sample times, as a channel CSV (a source for
        :class:`~spinehil.hil.nodes.ReplayRigNode`). Returns the rows [t, Q1..6, p1..6, s1..6] (SI)."""
        from spinehil.core.channels import write_csv
        rows = []
        for _ in range(int(round(seconds / self.dt))):
            self.tick()
            m = self.ctrl.meas
            rows.append(np.r_[self.ctrl.t_sample, m["Q"], m["p"], m["s"]])
        rows = np.array(rows)
        ch = {"t": rows[:, 0]}
        ch.update({f"{k}{i + 1}": rows[:, 1 + 6 * j + i] for j, k in enumerate("Qps") for i in range(6)})
        write_csv(ch, path)
        return rows

    def tick(self) -> None:
        self.bus.now = self.now
        every = max(1, int(round(self.sup.period / self.dt)))
        if self.k % every == 0:
            self.bus.publish(self.sup.tick(self.now))
        self.bus.publish(self.rig.tick(self.now))
        self.bus.publish(self.ctrl.tick(self.now))
        self.k += 1

    def run(self, seconds: float, on_tick: Callable | None = None) -> None:
        for _ in range(int(round(seconds / self.dt))):
            self.tick()
            if on_tick is not None:
                on_tick(self)


def build(protocol, mode: str | None = None, facets: str = "cylinder", controller: str = "improved",
          effects=None, seed: int = 0, key: bytes = b"", specimen=None, models=None, implant=None,
          rig_name: str = "sim") -> Lockstep:
    """A lockstep run of ``protocol`` on the simulated rig (the nodes of a real-time run).

    mode: virtual (nothing in the specimen slot), implant (``implant`` between TCP
    and rack: an object with ``wrench(R_K6_K5, p_K6_K5, twist)``, the model
    supplies the tissues without disc) or wrench (``specimen``, default the
    chapter-5 shaft).
    """
    from platform_ctrl.geometry import load_platform
    from platform_ctrl.plant import Effects, PlatformRig
    from platform_ctrl.actuator_model import load_identified

    mode = mode or protocol.mode
    codec = Codec(key)
    g = load_platform()
    effects = Effects() if effects is None else effects
    share_axes, share_centre = "all", None
    if mode == "virtual":
        spec = free_slot()
    elif mode == "implant":
        implant = implant if implant is not None else implant_of(protocol)
        spec = ImplantSpecimen(implant, g)
        share_axes, share_centre = share_axes_of(implant)
    else:
        spec = specimen if specimen is not None else specimen_of(protocol)
    rig = PlatformRig(g, spec, effects=effects, seed=seed, carry_weight=mode != "wrench")
    models = load_identified() if models is None else models
    sup = SupervisorNode(protocol, codec, mode)
    limits = getattr(protocol, "limits", None)
    ctrl = ControllerNode(g, models, codec, controller, limits=limits, expect_noise=effects.sensors)
    model = None
    if mode in ("virtual", "implant"):
        from vertebra_model.model import Segment
        tissues = Segment(facets=facets) if mode == "virtual" else Segment(facets=facets, disc=False)
        model = ModelNode(tissues, g, codec, mode, facets, share_axes=share_axes, share_centre=share_centre)
    return Lockstep(sup, RigNode(rig, codec), ctrl, model)


def specimen_of(protocol):
    """The simulated rig's specimen a wrench-mode protocol declares (default: the shaft)."""
    from platform_ctrl.plant import LinearSpecimen, rigid_shaft
    sp = getattr(protocol, "specimen", None)
    if sp is not None and sp.type == "spring" and sp.stiffness is not None:
        K = np.diag(np.asarray(sp.stiffness, float)) if np.ndim(sp.stiffness) == 1 else np.asarray(sp.stiffness)
        # 5 % damping against the platform's mass and inertia
        D = np.diag(2 * 0.05 * np.sqrt(np.diag(K) * np.array([5.0] * 3 + [0.03] * 3)))
        return LinearSpecimen(K, D, "spring")
    return rigid_shaft()


IMPLANTS = ("elastomeric", "ball_socket")


def implant_name(protocol=None, name: str | None = None) -> str:
    """Which model implant an implant-mode run mounts on the simulated rig: ``name``, else
    the protocol's ``[specimen] type`` (elastomeric or ball_socket), else the elastomeric disc."""
    if name is None:
        sp = getattr(protocol, "specimen", None)
        name = sp.type if sp is not None and sp.type in IMPLANTS else "elastomeric"
    if name not in IMPLANTS:
        raise InputError(f"implant {name!r}: expected one of {', '.join(IMPLANTS)}")
    return name


def implant_of(protocol=None, name: str | None = None):
    """The model implant itself (default parameters) for :func:`implant_name`."""
    from vertebra_model.implants import BallSocketImplant, ElastomericDisc
    return ElastomericDisc() if implant_name(protocol, name) == "elastomeric" else BallSocketImplant()


def share_axes_of(implant) -> tuple[str, np.ndarray | None]:
    """The model node's ``share_axes`` and ``share_centre`` for an implant (an object or its
    name): ``forces`` through the ball's centre [m, K6] for an articulating (ball-and-socket)
    implant, which transmits no moment beyond its friction; else ``all``."""
    if isinstance(implant, str):
        implant = implant_of(name=implant) if implant in IMPLANTS else None
    if getattr(implant, "name", "") == "ball_socket":
        return "forces", np.asarray(implant.centre, float).copy()
    return "all", None


def free_slot():
    """Nothing between TCP and rack (virtual specimen): a zero specimen."""
    from platform_ctrl.plant import LinearSpecimen
    return LinearSpecimen(np.zeros((6, 6)), np.zeros((6, 6)), "none")


class ImplantSpecimen:
    """A physical implant between TCP (C6 side) and rack (C5 side) for the simulated rig:
    the implant model's wrench on C5 at the measured TCP pose, carried across the
    substeps by its finite-difference tangent (as :class:`~platform_ctrl.plant.C5C6Specimen`).

    Damping D [Ns/m, Nms/rad, at the TCP, K0 axes]: the implant's own viscous
    term (finite differences in the twist at the implanted pose), at least
    5 % of critical against the platform's mass and inertia on each axis (the
    jig's structural damping, as C5C6Specimen). DECISION: the first version
    dropped the implant's damping; the 600 N/mm elastomeric disc then rang at
    66 Hz in the force loop, even in wrench mode.
    """

    name = "implant"

    def __init__(self, implant, geometry, zeta_min: float = 0.05):
        from spinehil.hil.nodes import reference_K5
        self.implant = implant
        self.R_0K5, self.p_0K5 = reference_K5(geometry)
        self.p_ref = geometry.p_EE0.copy()
        self.R_ref = np.eye(3)
        self.K = np.zeros((6, 6))
        D = np.zeros((6, 6))
        state = getattr(implant, "state", None)
        state = None if state is None else np.copy(state)
        zero = np.zeros(6)
        h, hv = 1e-6, 1e-4
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            self.K[:, j] = -(self._w(d) - self._w(-d)) / (2 * h)
            d[j] = hv
            D[:, j] = -(self._w(zero, d) - self._w(zero, -d)) / (2 * hv)
        if state is not None:
            implant.reset(state)                  # the probes must not move a friction anchor
        inertia = np.array([geometry.mass] * 3 + [0.03] * 3)
        floor = 2 * zeta_min * np.sqrt(np.abs(np.diag(self.K)) * inertia)
        D = 0.5 * (D + D.T)
        self.D = D + np.diag(np.maximum(floor - np.diag(D), 0.0))

    def _w(self, x: np.ndarray, tcp_twist: np.ndarray | None = None) -> np.ndarray:
        """The implant's wrench on the platform (C6 side) at TCP displacement x [m, rad]
        and TCP twist [m/s, rad/s, K0] (None: static), at the TCP, K0 axes."""
        from spinehil.hil.nodes import wrench_on_tcp
        return wrench_on_tcp(self.implant.wrench, x, tcp_twist, self.p_ref, self.R_0K5, self.p_0K5)

    def update(self, R, p, twist):
        x = np.concatenate([p - self.p_ref, so3_log(np.ascontiguousarray(R @ self.R_ref.T))])
        return self._w(x) + self.K @ x

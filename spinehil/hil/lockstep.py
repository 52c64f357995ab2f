"""The HIL nodes in lockstep in one process: deterministic, faster than real time.

It runs the parts :func:`spinehil.hil.assembly.build` returns, wired by the streams
they declare: ``Lockstep(build(mode, protocol, ...))``. One tick is one rig sample
(1 ms): the supervisor publishes its state, the rig its sensors; every message is
delivered at once, in order, to the nodes that subscribe to its stream (the
controller answers sensors with a pose, the model the pose with a wrench, the
controller the wrench with valve commands, which the rig applies in the next tick). Messages travel encoded, exactly as
over Zenoh, so the codec and every check run as in the real-time processes.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from spinehil.core.errors import InputError
from spinehil.hil.assembly import Part, part
from spinehil.hil.nodes import ControllerNode, ModelNode, SupervisorNode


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
    """The parts of a run (:func:`spinehil.hil.assembly.build`) wired on a :class:`Bus`: each
    part's inputs subscribe to their streams, and one tick runs every part that has a tick
    whose period is due, in the order of the parts (supervisor, rig, controller)."""

    def __init__(self, parts: list[Part]):
        self.parts: dict[str, Part] = {}
        self.bus = Bus()
        for p in parts:
            if p.role in self.parts:
                raise InputError(f"lockstep: two {p.role} parts")
            self.parts[p.role] = p
            for stream, fn in p.inputs.items():
                self.bus.subscribe(stream, fn)
        if "rig" not in self.parts:
            raise InputError("lockstep: a run needs a rig (its sample is the tick)")
        self.k = 0
        self.dt = self.parts["rig"].period

    def _node(self, role: str):
        p = self.parts.get(role)
        return None if p is None else p.node

    @property
    def sup(self) -> SupervisorNode:
        return self._node("supervisor")

    @property
    def rig(self):
        return self._node("rig")

    @property
    def ctrl(self) -> ControllerNode:
        return self._node("controller")

    @property
    def model(self) -> ModelNode | None:
        return self._node("model")

    @property
    def now(self) -> float:
        return self.k * self.dt

    def swap(self, role: str, node) -> None:
        """Replace the node of ``role`` between two ticks (a process swap, in lockstep): the new
        node's handlers take the old one's places on the bus."""
        old = self.parts[role]
        new = part(role, node, old.name)
        for stream, fn in old.inputs.items():
            subs = self.bus.routes.get(stream, [])
            if stream in new.inputs:
                self.bus.routes[stream] = [new.inputs[stream] if f == fn else f for f in subs]
            else:
                self.bus.routes[stream] = [f for f in subs if f != fn]
        for stream, fn in new.inputs.items():
            if stream not in old.inputs:
                self.bus.subscribe(stream, fn)
        self.parts[role] = new

    def swap_model(self, model) -> None:
        """Replace the model node between two ticks; it goes on from the old one's protocol
        load and wrench sequence."""
        model.load = self.model.load.copy() if self.model is not None else model.load
        model.seq = self.model.seq if self.model is not None else 0
        if self.model is None:
            self.parts["model"] = part("model", model)
            for stream, fn in self.parts["model"].inputs.items():
                self.bus.subscribe(stream, fn)
        else:
            self.swap("model", model)

    def swap_rig(self, rig) -> None:
        """Replace the rig node between two ticks (e.g. the simulator by a replay that
        takes over its stream: :class:`~spinehil.hil.nodes.ReplayRigNode` with ``takeover``)."""
        self.swap("rig", rig)

    def run_recording_sensors(self, seconds: float, path) -> np.ndarray:
        """Run ``seconds`` and write the 18 sensor channels the controller received, with
        their sample times, as a channel CSV (a source for
        :class:`~spinehil.hil.nodes.ReplayRigNode`). Returns the rows [t, Q1..6, p1..6, s1..6] (SI)."""
        from spinehil.core.channels import write_csv
        rows = []
        for _ in range(int(round(seconds / self.dt))):
            self.tick()
            m = self.ctrl.meas
            rows.append(np.r_[self.ctrl.t_sample, m.Q, m.p, m.s])
        rows = np.array(rows)
        ch = {"t": rows[:, 0]}
        ch.update({f"{k}{i + 1}": rows[:, 1 + 6 * j + i] for j, k in enumerate("Qps") for i in range(6)})
        write_csv(ch, path)
        return rows

    def tick(self) -> None:
        self.bus.now = self.now
        for p in self.parts.values():
            if p.period is None:
                continue
            every = max(1, int(round(p.period / self.dt)))
            if self.k % every == 0:
                self.bus.publish(p.node.tick(self.now))
        self.k += 1

    def run(self, seconds: float, on_tick: Callable | None = None) -> None:
        for _ in range(int(round(seconds / self.dt))):
            self.tick()
            if on_tick is not None:
                on_tick(self)

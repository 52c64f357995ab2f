"""The HIL nodes as real-time processes over Eclipse Zenoh (issue 5).

Each process runs one node, the part :func:`spinehil.hil.assembly.build` makes for it
(``only=NODE``), in a 1 kHz loop with absolute-time scheduling (sleep to the next
period; no busy-wait): it subscribes to the streams the part declares as inputs,
publishes on its outputs what the node returns, and polls its subscriptions. The
streams a node must answer at once (the part's ``wake``) wake its loop (zenoh's
callback queues the payload and sets an event: the controller's sensors, the
model's poses); the others wait in zenoh ring buffers until the next wake or tick
(see :class:`Loop`). ``--rt-priority`` puts the loop thread under SCHED_FIFO once
the node has started. Transport (:mod:`spinehil.hil.transport`): peer mode, by
default the supervisor listens on tcp/127.0.0.1:7447 and every other process
connects to it; multicast scouting is off (a lab sets ``--connect``/``--listen``
endpoints or a router, docs/interfaces.md; ``spinehil run`` links every pair of processes
itself and starts them one after the other, each once the one before prints ``ready:``).
Each process declares a liveliness
token ``spinehil/<rig>/alive/<name>`` (the part's name: rig, controller,
supervisor, model, recorder); the supervisor watches them (a dead process) and
every consumer checks its streams' deadlines (a stalled one).

Run one by hand: ``python -m spinehil.hil.realtime NODE --rig sim --key-file KEY
[--protocol P] [--connect tcp/HOST:PORT] [--listen tcp/HOST:PORT] [--zenoh-mode client]``;
``python -m spinehil.hil.realtime router --listen tcp/HOST:PORT`` is a zenoh router for
client-mode processes on several hosts.
"""

from __future__ import annotations

import argparse
import collections
import gc
import json
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from spinehil.hil.lifeline import hold
from spinehil.hil.messages import FLAG_TAKEOVER, HEARTBEAT_S, Codec, keys, new_run_id, parse_run_id
from spinehil.hil.transport import DEFAULT_PORT, read_key, route, session, wait_for_links

if TYPE_CHECKING:                 # the nodes load lazily: a router process runs none
    from spinehil.hil.assembly import Part

SPIN_S = 0.0        # no busy-wait: on 2 cores five spinning processes starve each other
TAKEOVER_LEAD_S = 0.005   # [s] a taking-over rig's clock ahead of the live one (clock jump limit: 0.5 s)
QUEUE = 4096        # payloads a stream may queue between two polls (beyond: dropped, counted)
READY_LINE = "ready: "    # what a process prints once started up, as its loop begins (the launcher waits for it)
IDLE_PERIOD_S = HEARTBEAT_S / 4   # [s] the loop of a node without a tick (the model): its heartbeat and
                                  # slow streams; its wake streams answer at once


class Loop:
    """Subscriptions, publishers and the timed loop of one node process: the streams its
    :class:`~spinehil.hil.assembly.Part` declares, its liveliness token and its heartbeat.

    Every input stream lands in a bounded queue filled by zenoh's callback, after a cheap
    first look (:func:`~spinehil.hil.messages.plausible`: size, magic, version, type, run id;
    what fails is dropped and counted, and wakes nothing). The streams in ``part.wake`` also
    wake the loop (the controller's sensors, the model's poses); the others are drained at the
    next wake or tick. Draining hands the node the newest *valid* message of each stream (tag
    and sequence checked, :meth:`~spinehil.hil.messages.Inbox.check`): a flood of forged or
    replayed payloads cannot push a genuine one out, and every payload is counted as used,
    superseded (valid but older), rejected (with its reason, in the node's inbox) or dropped
    (queue full). Every :data:`HEARTBEAT_S` the loop publishes the process's heartbeat on
    ``spinehil/<rig>/heartbeat/<name>``: the supervisor tells a stalled process by it.
    """

    def __init__(self, sess, rig: str, part: Part, run_id: bytes, takeover: bool = False):
        from spinehil.hil.messages import plausible
        inputs, wake = part.inputs, part.wake
        self.s, self.k = sess, keys(rig)
        self.part = part
        self.event = threading.Event()
        self.boxes = {st: collections.deque() for st in inputs}
        self.dropped = {st: 0 for st in inputs}          # queue full
        self.garbage = {st: 0 for st in inputs}          # failed the first look

        def listener(st):
            box, wakes = self.boxes[st], st in wake

            def on_sample(sample):            # zenoh's thread: look, queue, wake
                data = bytes(sample.payload)
                if not plausible(data, st, run_id):
                    self.garbage[st] += 1
                    return
                if len(box) >= QUEUE:
                    self.dropped[st] += 1
                    return
                box.append(data)
                if wakes:
                    self.event.set()
            return on_sample
        self.subs = {st: sess.declare_subscriber(self._sub_key(st), listener(st)) for st in inputs}
        self.handlers = inputs
        self.inbox = getattr(part.node, "inbox", None)
        # block rather than drop under congestion (a dropped sample is a recording
        # gap), and send at once rather than batch (latency)
        import zenoh
        self.pubs = {st: sess.declare_publisher(self.k[st], congestion_control=zenoh.CongestionControl.BLOCK,
                                                express=True) for st in part.outputs}
        self.heart = sess.declare_publisher(f"{self.k['heartbeat']}/{part.name}", express=True)
        self.heart_codec = getattr(part.node, "codec", None)
        self.heart_flags = FLAG_TAKEOVER if takeover else 0
        self.heart_seq = 0
        self.t_heart = 0.0             # when the next heartbeat is due [s, loop clock]
        self.token = sess.liveliness().declare_token(f"{self.k['alive']}/{part.name}")
        self.t0 = time.perf_counter()
        self.stop = False
        self.overruns = 0
        self.ticks = 0
        self.wakes = 0                 # wake messages that stood in for a watchdog tick
        self.wake = set(wake)
        self.superseded = 0
        self.max_gap = 0.0
        self.max_put = 0.0             # the longest put [s] (a blocked one: congestion downstream)
        self.put_s = 0.0               # all puts together [s], and how many
        self.puts = 0
        self.max_handle = 0.0          # the longest a node took over one message [s]
        self.t_prev = None

    def _sub_key(self, stream: str) -> str:
        return f"{self.k['heartbeat']}/*" if stream == "heartbeat" else self.k[stream]

    def now(self) -> float:
        return time.perf_counter() - self.t0

    def publish(self, msgs: list) -> None:
        for stream, payload in msgs:
            pub = self.pubs.get(stream)
            if pub is not None:
                t = time.perf_counter()
                pub.put(payload)
                dt = time.perf_counter() - t
                self.max_put = max(self.max_put, dt)
                self.put_s += dt
                self.puts += 1

    def heartbeat(self, t: float) -> None:
        """Publish the heartbeat when it is due, every HEARTBEAT_S on average (a late one does not
        push the next back), at most one per call."""
        if self.heart_codec is None or t < self.t_heart:
            return
        self.t_heart = max(self.t_heart + HEARTBEAT_S, t + 0.5 * HEARTBEAT_S)
        self.heart.put(self.heart_codec.encode("heartbeat", self.heart_seq, t, {"period": [HEARTBEAT_S]},
                                               flags=self.heart_flags))
        self.heart_seq += 1

    def poll(self) -> bool:
        """Drain every queue; hand the node the newest valid message of each stream (a node
        that fell behind catches up instead of working off a backlog). True if a valid message
        of a wake stream was handled."""
        self.event.clear()
        woke = False
        for st, box in self.boxes.items():
            if not box:
                continue
            batch = []
            while box:
                batch.append(box.popleft())
            if self.inbox is None:
                self.superseded += len(batch) - 1
                self.publish(self.handlers[st](batch[-1], self.now()))
                woke = woke or st in self.wake
                continue
            chosen, older = self.inbox.newest(batch, st)
            self.superseded += older
            if chosen is not None:
                t = time.perf_counter()
                out = self.handlers[st](chosen, self.now())
                self.max_handle = max(self.max_handle, time.perf_counter() - t)
                self.publish(out)
                woke = woke or st in self.wake
        return woke

    def counts(self) -> dict:
        """What came in: dropped by the first look or a full queue, per stream."""
        return {"garbage": {k: v for k, v in self.garbage.items() if v},
                "dropped": {k: v for k, v in self.dropped.items() if v}}

    def run(self, tick, period: float, duration: float | None = None, on_tick=None,
            watchdog: bool = False) -> None:
        """Tick every ``period`` [s] until stopped or ``duration`` [s]; between ticks, wait for a
        wake stream (handled at once). ``watchdog``: the tick watches for the wake streams
        stopping (the node does its checks on every wake message itself: the controller), so a
        wake pushes it one period on and it runs only when none came for a period: one wake-up
        a sample instead of two, each costing ~0.05 ms of CPU on a 2-core machine."""
        # no cyclic garbage collection during the run: a full collection stalls a
        # 1 kHz loop for tens of ms; the loop's garbage is freed by reference counting
        gc.collect()
        gc.freeze()
        gc.disable()
        nxt = self.now()
        while not self.stop:
            woke = self.poll()
            t = self.now()
            self.heartbeat(t)
            if woke and watchdog:
                self._ran(t)
                self.wakes += 1
                nxt = t + period
            elif t >= nxt:
                self._ran(t)
                self.publish(tick(t))
                self.ticks += 1
                nxt += period
                if self.now() > nxt:            # the tick overran its period
                    self.overruns += 1
                    nxt = self.now()
                if on_tick is not None:
                    on_tick(t)
            if duration is not None and t >= duration:
                break
            rest = nxt - self.now()
            if rest > SPIN_S:
                self.event.wait(rest - SPIN_S)     # a message wakes the loop at once

    def _ran(self, t: float) -> None:
        """The loop did its work at ``t``: the longest gap between two such times."""
        if self.t_prev is not None:
            self.max_gap = max(self.max_gap, t - self.t_prev)
        self.t_prev = t


def follow_watch(fd: int | None, on_line) -> threading.Thread | None:
    """Read the launcher's watch pipe ``fd`` in a daemon thread: ``on_line(name, what)`` for each
    line ``NAME stopped`` or ``NAME exited`` (:class:`spinehil.hil.launcher.ChildWatch`). Ends
    when the launcher closes the pipe. ``fd`` None (no ``--watch-fd``: started by hand): nothing."""
    if fd is None:
        return None

    def read():
        with os.fdopen(fd, "rb", buffering=0) as f:
            buf = b""
            while chunk := f.read(4096):
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    name, _, what = line.decode(errors="replace").partition(" ")
                    on_line(name, what)
    th = threading.Thread(target=read, name="launcher-watch", daemon=True)
    th.start()
    return th


def _stop_on_signals(loop: Loop) -> None:
    def handler(signum, frame):
        loop.stop = True
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spinehil.hil.realtime")
    ap.add_argument("node", choices=["rig", "controller", "model", "supervisor", "router"],
                    help="the node to run, or a zenoh router for client-mode processes")
    ap.add_argument("--rig", default="sim", help="rig name in the key expressions")
    ap.add_argument("--key-file", help="run token file (HMAC key); absent: no authentication")
    ap.add_argument("--run-id", help="the run's id, 16 hex digits, the same for every process of the run "
                                     "(supervisor: default a fresh one, printed; the others: default the "
                                     "id of the supervisor's first fresh state message, docs/interfaces.md)")
    ap.add_argument("--models", help="controller: folder of identified actuator models (spinehil identify "
                                     "--out DIR; default the shipped ones)")
    ap.add_argument("--calibration", help="controller: sensor calibration file it applies to its samples "
                                          "(default DIR/calibration.toml of --models, if there)")
    ap.add_argument("--params", help="model: vertebra parameter set (name or TOML; default the shipped one)")
    ap.add_argument("--connect", action="append", help="zenoh endpoint(s) to connect to")
    ap.add_argument("--listen", action="append", help="zenoh endpoint(s) to listen on")
    ap.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer",
                    help="peer (default) or client: through a router given by --connect (docs/interfaces.md)")
    ap.add_argument("--protocol", help="supervisor: the run's protocol; controller: the protocol whose "
                                       "specimen limits it enforces; rig: the protocol whose specimen it carries")
    ap.add_argument("--mode", choices=["virtual", "implant", "wrench"], help="supervisor/model mode")
    ap.add_argument("--facets", default="cylinder", choices=["cylinder", "hyperellipsoid"])
    ap.add_argument("--replay", help="rig: replay this channel CSV instead of simulating")
    ap.add_argument("--effects", default="all")
    ap.add_argument("--implant", choices=["elastomeric", "ball_socket"], default="elastomeric",
                    help="rig, implant mode: the model implant mounted between TCP and rack; model: "
                         "the kind of implant in the slot (ball_socket: the virtual C6 turns about the ball's centre)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--start-delay", type=float, default=0.5,
                    help="supervisor: seconds after every expected process is alive before the start")
    ap.add_argument("--expect", default="", help="supervisor: comma list of processes to wait for")
    ap.add_argument("--linger", type=float, default=0.5,
                    help="supervisor: seconds it keeps running (publishing its state) after done or safe")
    ap.add_argument("--takeover", action="store_true",
                    help="model: take over a running model stream; rig with --replay: take over a running "
                         "rig's sensor stream, replaying from the recording's point at the live sample clock")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority 1-99 for this process's loop thread once it has started "
                         "(Linux, needs CAP_SYS_NICE); 0: the normal scheduler")
    ap.add_argument("--lifeline-fd", type=int,
                    help="the launcher's lifeline of this process (spinehil.hil.lifeline), held for its life")
    ap.add_argument("--watch-fd", type=int,
                    help="supervisor, controller, rig: the read end of the launcher's watch pipe, lines 'NAME stopped' or "
                         "'NAME exited' about the processes it started (docs/interfaces.md, Local process watch)")
    ap.add_argument("--deadline-ms", type=float, default=15.0,
                    help="the stream deadline [ms]: the controller's sensors, wrench and state, the rig's "
                         "valves, the supervisor's heartbeats (and status, twice it)")
    a = ap.parse_args(argv)
    hold(a.lifeline_fd)
    key = read_key(a.key_file)
    if a.node == "router":
        return route(a.listen or [f"tcp/127.0.0.1:{DEFAULT_PORT}"], a.connect, key)
    client = a.zenoh_mode == "client"
    connect = a.connect or ([] if a.node == "supervisor" and not client else [f"tcp/127.0.0.1:{DEFAULT_PORT}"])
    listen = a.listen or ([f"tcp/127.0.0.1:{DEFAULT_PORT}"] if a.node == "supervisor" and not client else None)
    sess = session(listen, connect, a.zenoh_mode, key)
    wait_for_links(sess, len(connect))      # its declarations reach every process it links to directly
    try:
        if a.run_id:
            run_id = parse_run_id(a.run_id)
        elif a.node == "supervisor":
            run_id = new_run_id()
        else:
            run_id = adopt_run_id(sess, a.rig, key)
        print(f"run id {run_id.hex()}", flush=True)
        return _run(a, sess, key, run_id)
    finally:
        sess.close()


ADOPT_WINDOW_S = 1.0     # [s] a supervisor state message this fresh (its send time) may give the run id


def adopt_run_id(sess, rig: str, key: bytes, timeout_s: float = 120.0) -> bytes:
    """The run id of the run's supervisor: that of the first state message whose tag is right
    under the key, published by the supervisor and sent within :data:`ADOPT_WINDOW_S` of this
    host's clock (so a state message of an older run, replayed, is not taken). Hosts' clocks
    must agree to well within that (NTP)."""
    import zenoh
    from spinehil.core.errors import InputError
    from spinehil.hil.messages import HEADER
    sub = sess.declare_subscriber(keys(rig)["state"], zenoh.handlers.FifoChannel(256))
    t_end = time.time() + timeout_s
    try:
        while time.time() < t_end:
            r = sub.try_recv()
            if r is None:
                time.sleep(0.001)
                continue
            data = bytes(r.payload)
            if len(data) < HEADER.size:
                continue
            run_id = data[8:16]
            try:
                msg = Codec(key, run_id).decode(data)
            except InputError:
                continue
            if msg.source == "supervisor" and abs(msg.t_send_ns - time.time_ns()) < ADOPT_WINDOW_S * 1e9:
                return run_id
        raise InputError(f"no fresh supervisor state message of rig {rig!r} within {timeout_s:.0f} s to take "
                         "the run id from (start the supervisor first, or give --run-id)")
    finally:
        sub.undeclare()


def _taking_over(node, sess, rig: str, codec: Codec, timeout_s: float = 5.0):
    """The replay rig's tick for ``--takeover``: at its first sample it reads the running
    rig's newest sensor sample (clock and seq) and goes on from there, TAKEOVER_LEAD_S
    ahead so that no sample of the new stream is older than one of the old. Read at
    the first tick, not at start-up: in between, the live clock moves on."""
    import zenoh
    from spinehil.core.errors import InputError
    sub = sess.declare_subscriber(keys(rig)["sensors"], zenoh.handlers.RingChannel(4))
    tick = node.tick
    t_end = time.time() + timeout_s
    while sub.try_recv() is None:                 # wait for the stream before declaring liveliness
        if time.time() > t_end:
            raise InputError(f"rig --takeover: no sensor stream of rig {rig!r} to take over "
                             f"within {timeout_s:.0f} s")
        time.sleep(0.001)

    def first(now: float) -> list:
        if node.clock_s is not None:
            return tick(now)
        newest, t_end = None, time.time() + timeout_s
        while True:                               # drain to the newest; wait for one if none
            r = sub.try_recv()
            if r is None:
                if newest is not None:
                    break
                if time.time() > t_end:
                    raise InputError(f"rig --takeover: the sensor stream of rig {rig!r} stopped "
                                     f"before the takeover")
                time.sleep(0.0005)
                continue
            try:
                newest = codec.decode(bytes(r.payload))
            except InputError:
                continue
        sub.undeclare()
        node.take_over(newest.t_sample + TAKEOVER_LEAD_S, newest.seq)
        print(f"took over the sensor stream at sample clock {node.clock_s:.3f} s "
              f"(recording at {node.start_s:.3f} s)", flush=True)
        return tick(now)
    return first


def _warm_up_controller(ctrl, g, codec: Codec) -> None:
    """Run a throwaway controller (``ctrl``, built as the real one) on a throwaway rig for a
    few samples (numba caches, first-call costs) so that the real one meets its deadlines
    from the first sample."""
    from platform_ctrl.plant import Effects, PlatformRig
    from spinehil.hil.nodes import RigNode
    rig = RigNode(PlatformRig(g, effects=Effects.none()), codec)
    for k in range(5):
        for st, payload in rig.tick(k * 1e-3):
            ctrl.on_sensors(payload, k * 1e-3)
        ctrl.control(k * 1e-3)


def _warm_up_model(node) -> None:
    """Answer a few poses near neutral with a throwaway model node (built as the real one)
    before the process declares itself alive: the first call compiles or loads the numba
    kernels of the tissues and the coupling (seconds after an edit of the source), which
    mid-run would stall the model past the wrench deadline (docs/hil.md)."""
    for k in range(2 * 4 * 6 + 2):           # every tangent column refreshed at least once
        # a pose off neutral, moving: the coupling takes Newton steps (compiled on first use)
        pose = np.concatenate([node.g.p_EE0, [0.0, 0.01 * (k % 2), 0.0]])
        node.target(pose, np.zeros(6), k * 1e-3)
    if hasattr(node.tissues, "warm_up"):      # the tissues' kernels that these poses do not reach
        node.tissues.warm_up()


def realtime_priority(priority: int) -> int | None:
    """Put the calling thread (the node's loop) under SCHED_FIFO at ``priority``; None
    where the system refuses (no CAP_SYS_NICE, not Linux).

    The loop thread only, once the start-up work (imports, compilation, warm-up) is done:
    a compiling FIFO process starves the others, and zenoh's threads under FIFO (they spin
    before they park, and a FIFO thread yields to nobody below it) starve the model
    (docs/hil.md, --rt). The kernel's real-time throttling (95 % by default) keeps a
    runaway loop from locking the machine; every loop here sleeps between its periods."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return priority
    except (AttributeError, OSError, PermissionError, ValueError):
        return None


def _go_realtime(a) -> int | None:
    if not a.rt_priority:
        return None
    rt = realtime_priority(a.rt_priority)
    if rt is None:
        print(f"no real-time priority ({a.rt_priority}) for {a.node}: the normal scheduler", flush=True)
    return rt


def _pin(node: str) -> None:
    """On a machine with few cores keep the controller on its own core (Linux only)."""
    try:
        n = os.cpu_count() or 1
        if n >= 2 and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {n - 1} if node == "controller" else set(range(n - 1)))
    except OSError:
        pass


# the mode of a process not given --mode: a rig holds the shaft (wrench mode), a model renders
# the virtual specimen; the controller learns the run's mode from the supervisor's state
DEFAULT_MODE = {"rig": "wrench", "controller": "wrench", "model": "virtual"}


def _run(a, sess, key: bytes, run_id: bytes) -> int:
    from platform_ctrl.geometry import load_platform
    from platform_ctrl.plant import Effects
    from spinehil.hil.assembly import build
    g = load_platform()
    codec = Codec(key, run_id)
    if os.environ.get("SPINEHIL_PIN"):
        _pin(a.node)
    proto = None
    if a.node == "supervisor" or a.protocol:
        from spinehil.hil.protocol import load_protocol
        proto = load_protocol(a.protocol or "demo")
    if a.node == "supervisor":
        from spinehil.hil.preflight import check
        mode = a.mode or proto.mode
        check(proto, mode, a.implant if mode == "implant" else None, a.facets)   # before anything moves
    models = calibration = None
    if a.node == "controller" and a.models:
        from platform_ctrl.actuator_model import load_identified
        models = load_identified(a.models)
    if a.node == "controller":
        from platform_ctrl.calibration import load_for
        calibration = load_for(a.models, a.calibration)
    part, = build(a.mode or DEFAULT_MODE.get(a.node), proto, only=a.node, facets=a.facets,
                  effects=Effects.parse(a.effects), seed=a.seed, key=key, implant=a.implant,
                  replay=a.replay, deadline_s=a.deadline_ms / 1e3, takeover=a.takeover, geometry=g,
                  models=models, run_id=run_id, calibration=calibration,
                  params=a.params if a.node == "model" else None)
    node = part.node
    if a.node == "rig" and not a.replay:
        part.make().rig.step(np.full(6, 5.0))     # compile before declaring liveliness
    if a.node == "rig" and a.replay and a.takeover:
        node.tick = _taking_over(node, sess, a.rig, codec)
    elif a.node == "controller":
        _warm_up_controller(part.make(), g, codec)
    elif a.node == "model":
        _warm_up_model(part.make())
    loop = Loop(sess, a.rig, part, run_id, takeover=a.takeover)
    print(f"{READY_LINE}{part.name} started up, its loop begins", flush=True)
    if a.node == "supervisor":
        node.arm()
        started = {"done": False, "all_alive": None}
        expected = {n for n in a.expect.split(",") if n}
        present: set[str] = set()
        alive = sess.liveliness().declare_subscriber(f"{loop.k['alive']}/**", history=True)
        local: collections.deque = collections.deque()      # the launcher's watch: (name, what)
        follow_watch(a.watch_fd, lambda name, what: local.append((name, what)))

        def watch(t):
            import zenoh
            while local:
                who, what = local.popleft()
                if started["done"] and node.state not in ("safe", "done", "idle"):
                    node.safe(t, f"process {who} {what} (the launcher's watch)")
            while True:
                r = alive.try_recv()
                if r is None:
                    break
                who = str(r.key_expr).rsplit("/", 1)[-1]
                if r.kind == zenoh.SampleKind.DELETE:
                    present.discard(who)
                    if not started["done"]:
                        # before the start nothing is loaded: the start waits until every
                        # process is back (a starved start-up can outlast the recorder's lease)
                        started["all_alive"] = None
                    elif node.state not in ("safe", "done", "idle"):
                        node.safe(t, f"process {who} is dead (liveliness lost)")
                else:
                    present.add(who)
            if started["all_alive"] is None and expected <= present:
                started["all_alive"] = t
            if not started["done"]:
                if started["all_alive"] is not None and t >= started["all_alive"] + a.start_delay:
                    node.start(t)
                    started["done"] = True
                    print(f"running: protocol {proto.name} started at t = {t:.3f} s", flush=True)
                elif t > 120.0:
                    node.safe(t, f"processes {sorted(expected - present)} never came up")
            if node.state in ("done", "safe"):
                started.setdefault("t_end", t)
                if a.duration is None and t > started["t_end"] + a.linger:
                    loop.stop = True
        _stop_on_signals(loop)
        rt = _go_realtime(a)
        loop.run(node.tick, part.period, a.duration, on_tick=watch)
        print(json.dumps({"state": node.state, "reason": node.reason, "t_protocol": node.t_protocol,
                          "ticks": loop.ticks, "overruns": loop.overruns,
                          "max_tick_gap_ms": round(loop.max_gap * 1e3, 2), "rt_priority": rt}), flush=True)
        return 0
    _stop_on_signals(loop)
    if a.node == "rig" and hasattr(node, "estop"):
        signal.signal(signal.SIGUSR1, lambda *_: node.estop())     # the simulated rig's e-stop button
        import zenoh

        def on_token(sample):                  # a dead controller: hold at once, not at the deadline
            if sample.kind == zenoh.SampleKind.DELETE:
                node.commander_lost("the controller is dead (liveliness lost)")
        loop.watch = sess.liveliness().declare_subscriber(f"{loop.k['alive']}/controller", on_token)
        def on_watch(name, what):              # the launcher saw the controller stop or die
            if name == "controller":
                node.commander_lost(f"the controller {what} (the launcher's watch)")
        follow_watch(a.watch_fd, on_watch)
    if a.node == "controller":
        follow_watch(a.watch_fd, node.process_lost)
    rt = _go_realtime(a)
    tick = getattr(node, "tick", None) or (lambda t: [])
    loop.run(tick, part.period or IDLE_PERIOD_S, a.duration, watchdog=getattr(node, "watchdog_tick", False))
    report = {"node": a.node, "ticks": loop.ticks, "wakes": loop.wakes, "overruns": loop.overruns,
              "superseded": loop.superseded,
              "max_tick_gap_ms": round(loop.max_gap * 1e3, 2), "max_put_ms": round(loop.max_put * 1e3, 2),
              "mean_put_us": round(loop.put_s / max(1, loop.puts) * 1e6, 1),
              "cpu_s": round(sum(os.times()[:2]), 2),
              "max_handle_ms": round(loop.max_handle * 1e3, 2),
              "accepted": node.inbox.accepted, "rejected": node.inbox.rejected,
              "reasons": node.inbox.reasons, **loop.counts(), "rt_priority": rt}
    if a.node == "controller":
        report["safe_reason"] = node.guard.reason
    if getattr(node, "hold", None) is not None and a.node == "rig":
        report["hold"] = {"reason": node.hold, "t": node.t_hold}
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

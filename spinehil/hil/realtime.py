"""The HIL nodes as real-time processes over Eclipse Zenoh (issue 5).

Each process runs one node (:mod:`spinehil.hil.nodes`) in a 1 kHz loop with
absolute-time scheduling (sleep to the next period; no busy-wait), polls its
subscriptions and publishes what the node returns. The streams a node must
answer at once wake its loop (zenoh's callback queues the payload and sets an
event: the controller's sensors, the model's poses); the others wait in zenoh
ring buffers until the next wake or tick (see :class:`Loop`). ``--rt-priority``
puts the loop thread under SCHED_FIFO once the node has started. Peer mode: by default the supervisor
listens on tcp/127.0.0.1:7447 and every other process connects to it;
multicast scouting is off (a lab sets ``--connect``/``--listen`` endpoints or
a router, docs/interfaces.md). Each process declares a liveliness token
``spinehil/<rig>/alive/<node>``; the supervisor watches them (a dead process)
and every consumer checks its streams' deadlines (a stalled one).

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

import numpy as np

from spinehil.hil.messages import Codec, keys

DEFAULT_PORT = 7447
SPIN_S = 0.0        # no busy-wait: on 2 cores five spinning processes starve each other
TAKEOVER_LEAD_S = 0.005   # [s] a taking-over rig's clock ahead of the live one (clock jump limit: 0.5 s)
RING = 64           # samples a non-waking stream keeps (the newest is used)


ZENOH_MODES = ("peer", "client", "router")


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer"):
    """A Zenoh configuration, multicast scouting off: ``mode`` peer (the default: every
    process meshes with the ones it connects to), client (through a router: it connects,
    listens on nothing) or router (a :func:`route` process; docs/interfaces.md)."""
    import zenoh
    from spinehil.core.errors import InputError
    if mode not in ZENOH_MODES:
        raise InputError(f"zenoh mode {mode!r}: expected one of {', '.join(ZENOH_MODES)}")
    if mode == "client" and not connect:
        raise InputError("zenoh mode client: give the router's endpoint (--connect tcp/HOST:PORT)")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen and mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def session(listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer"):
    """A Zenoh session (:func:`zenoh_config`); a peer given no endpoint to listen on listens on
    a free loopback port."""
    import zenoh
    if mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    return zenoh.open(zenoh_config(listen, connect, mode))


def route(listen: list[str], connect: list[str] | None = None) -> int:
    """A Zenoh router in this process until SIGTERM/SIGINT: the hub that client-mode processes
    on other hosts connect to (``python -m spinehil.hil.realtime router --listen tcp/0.0.0.0:7447``);
    ``connect``: other routers (one per site). It routes every key; it runs no node."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with session(listen, connect, "router") as s:
        print(json.dumps({"router": str(s.zid()), "listen": listen, "connect": connect or []}), flush=True)
        stop.wait()
    return 0


def read_key(path: str | None) -> bytes:
    if not path:
        return b""
    with open(path, "rb") as f:
        return f.read().strip()


class Loop:
    """Subscriptions, publishers and the timed loop of one node process.

    ``inputs`` maps a stream to its handler; the streams in ``wake`` wake the loop
    as soon as a sample arrives (zenoh's callback queues it and sets an event: the
    controller's sensors, the model's poses). The others wait in a zenoh ring
    buffer (no Python in the network thread, no wake-up) and are drained at the
    next wake or tick: the valves at the rig's next sample, the target at the
    controller's next control step, the status at the supervisor's 100 Hz tick.
    On this 2-core machine each wake-up costs a few per cent of a core at 1 kHz.
    """

    def __init__(self, sess, rig: str, name: str, inputs: dict, outputs: list[str],
                 wake: tuple[str, ...] = ()):
        import zenoh
        self.s, self.k = sess, keys(rig)
        self.event = threading.Event()
        self.inbox = {st: collections.deque() for st in inputs if st in wake}

        def listener(st):
            box = self.inbox[st]

            def on_sample(sample):            # zenoh's thread: queue it and wake the loop
                box.append(bytes(sample.payload))
                self.event.set()
            return on_sample
        self.subs = {st: sess.declare_subscriber(self.k[st], listener(st)) for st in inputs if st in wake}
        self.rings = {st: sess.declare_subscriber(self.k[st], zenoh.handlers.RingChannel(RING))
                      for st in inputs if st not in wake}
        self.handlers = inputs
        import zenoh
        # block rather than drop under congestion (a dropped sample is a recording
        # gap), and send at once rather than batch (latency)
        self.pubs = {st: sess.declare_publisher(self.k[st], congestion_control=zenoh.CongestionControl.BLOCK,
                                                express=True) for st in outputs}
        self.token = sess.liveliness().declare_token(f"{self.k['alive']}/{name}")
        self.t0 = time.perf_counter()
        self.stop = False
        self.overruns = 0
        self.ticks = 0
        self.superseded = 0
        self.max_gap = 0.0
        self.t_prev = None

    def now(self) -> float:
        return time.perf_counter() - self.t0

    def publish(self, msgs: list) -> None:
        for stream, payload in msgs:
            pub = self.pubs.get(stream)
            if pub is not None:
                pub.put(payload)

    def poll(self) -> None:
        """Drain every subscription and hand the node only the newest message of each
        stream: a node that fell behind catches up instead of working off a backlog
        (the skipped ones are counted)."""
        self.event.clear()
        for st, ring in self.rings.items():
            last = None
            while (sample := ring.try_recv()) is not None:
                if last is not None:
                    self.superseded += 1
                last = sample
            if last is not None:
                self.publish(self.handlers[st](bytes(last.payload), self.now()))
        for st, box in self.inbox.items():
            last = None
            while box:
                if last is not None:
                    self.superseded += 1
                last = box.popleft()
            if last is not None:
                self.publish(self.handlers[st](last, self.now()))

    def run(self, tick, period: float, duration: float | None = None, on_tick=None) -> None:
        # no cyclic garbage collection during the run: a full collection stalls a
        # 1 kHz loop for tens of ms; the loop's garbage is freed by reference counting
        gc.collect()
        gc.freeze()
        gc.disable()
        nxt = self.now()
        while not self.stop:
            self.poll()
            t = self.now()
            if t >= nxt:
                if self.t_prev is not None:
                    self.max_gap = max(self.max_gap, t - self.t_prev)
                self.t_prev = t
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
            else:
                rest = nxt - self.now()
                if rest > SPIN_S:
                    self.event.wait(rest - SPIN_S)     # a message wakes the loop at once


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
    ap.add_argument("--connect", action="append", help="zenoh endpoint(s) to connect to")
    ap.add_argument("--listen", action="append", help="zenoh endpoint(s) to listen on")
    ap.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer",
                    help="peer (default) or client: through a router given by --connect (docs/interfaces.md)")
    ap.add_argument("--protocol", help="supervisor: protocol name or file")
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
    ap.add_argument("--takeover", action="store_true",
                    help="model: take over a running model stream; rig with --replay: take over a running "
                         "rig's sensor stream, replaying from the recording's point at the live sample clock")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority 1-99 for this process's loop thread once it has started "
                         "(Linux, needs CAP_SYS_NICE); 0: the normal scheduler")
    ap.add_argument("--deadline-ms", type=float, default=15.0,
                    help="controller: deadline of the 1 kHz sensor and wrench streams [ms]")
    a = ap.parse_args(argv)
    if a.node == "router":
        return route(a.listen or [f"tcp/127.0.0.1:{DEFAULT_PORT}"], a.connect)
    codec = Codec(read_key(a.key_file))
    client = a.zenoh_mode == "client"
    connect = a.connect or ([] if a.node == "supervisor" and not client else [f"tcp/127.0.0.1:{DEFAULT_PORT}"])
    listen = a.listen or ([f"tcp/127.0.0.1:{DEFAULT_PORT}"] if a.node == "supervisor" and not client else None)
    sess = session(listen, connect, a.zenoh_mode)
    try:
        return _run(a, sess, codec)
    finally:
        sess.close()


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


def _warm_up_controller(g, codec: Codec, models) -> None:
    """Run a throwaway controller on a throwaway rig for a few samples (numba caches,
    first-call costs) so that the real one meets its deadlines from the first sample."""
    from platform_ctrl.plant import Effects, PlatformRig
    from spinehil.hil import nodes
    rig = nodes.RigNode(PlatformRig(g, effects=Effects.none()), codec)
    ctrl = nodes.ControllerNode(g, models, codec, "improved", expect_noise=False)
    for k in range(5):
        for st, payload in rig.tick(k * 1e-3):
            ctrl.on_sensors(payload, k * 1e-3)
        ctrl.control(k * 1e-3)


def _warm_up_model(make_node) -> None:
    """Answer a few poses near neutral with a throwaway model node (``make_node()``, built as the
    real one) before the process declares itself alive: the first call compiles or loads
    the numba kernels of the tissues and the coupling (seconds after an edit of the
    source), which mid-run stalled the model for 5.8 s and tripped the wrench deadline."""
    node = make_node()
    for k in range(2 * 4 * 6 + 2):           # every tangent column refreshed at least once
        # a pose off neutral, moving: the coupling takes Newton steps (compiled on first use)
        pose = np.concatenate([node.g.p_EE0, [0.0, 0.01 * (k % 2), 0.0]])
        node.target(pose, np.zeros(6), k * 1e-3)


def realtime_priority(priority: int) -> int | None:
    """Put the calling thread (the node's loop) under SCHED_FIFO at ``priority``; None
    where the system refuses (no CAP_SYS_NICE, not Linux).

    DECISION: the loop thread only, once the start-up work (imports, compilation,
    warm-up) is done. Measured on 2 cores: a compiling FIFO process starved the others
    for 0.5 s; with zenoh's threads under FIFO too (they spin before they park, and a
    FIFO thread yields to nobody below it) the model process got 50 answers a second
    and the run stopped at 5 s; with the loop threads alone the run went whole. The
    kernel's real-time throttling (95 % by default) keeps a runaway loop from locking
    the machine; every loop here sleeps between its periods."""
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


def _run(a, sess, codec: Codec) -> int:
    from platform_ctrl.geometry import load_platform
    from spinehil.hil import nodes
    g = load_platform()
    if os.environ.get("SPINEHIL_PIN"):
        _pin(a.node)
    if a.node == "rig":
        if a.replay:
            node = nodes.ReplayRigNode(a.replay, codec)
        else:
            from platform_ctrl.plant import Effects, PlatformRig, rigid_shaft
            from spinehil.hil.lockstep import ImplantSpecimen, free_slot, implant_of
            eff = Effects.parse(a.effects)
            if a.mode == "implant":
                spec = ImplantSpecimen(implant_of(name=a.implant), g)
            else:
                spec = rigid_shaft() if (a.mode or "wrench") == "wrench" else free_slot()
            kw = dict(effects=eff, seed=a.seed, carry_weight=(a.mode or "wrench") != "wrench")
            PlatformRig(g, spec, **kw).step(np.full(6, 5.0))   # compile before declaring liveliness
            node = nodes.RigNode(PlatformRig(g, spec, **kw), codec)
        if a.replay and a.takeover:
            node.tick = _taking_over(node, sess, a.rig, codec)
        loop = Loop(sess, a.rig, "rig", {"valves": node.on_valves}, ["sensors"])     # valves: at the next sample
    elif a.node == "controller":
        from platform_ctrl.actuator_model import load_identified
        models = load_identified()
        _warm_up_controller(g, codec, models)
        node = nodes.ControllerNode(g, models, codec, "improved",
                                    deadlines={"sensors": a.deadline_ms / 1e3, "wrench": a.deadline_ms / 1e3})
        loop = Loop(sess, a.rig, "controller", {"sensors": node.on_sensors, "wrench": node.on_wrench,
                                                "state": node.on_state}, ["pose", "valves", "status"],
                    wake=("sensors",))
    elif a.node == "model":
        from vertebra_model.model import Segment
        mode = a.mode or "virtual"
        tissues = Segment(facets=a.facets) if mode == "virtual" else Segment(facets=a.facets, disc=False)
        from spinehil.hil.lockstep import share_axes_of
        axes, centre = share_axes_of(a.implant)
        def make_node():
            return nodes.ModelNode(tissues, g, codec, mode, a.facets, share_axes=axes, share_centre=centre)
        _warm_up_model(make_node)
        node = make_node()
        node.takeover = a.takeover
        loop = Loop(sess, a.rig, f"model-{a.facets}", {"pose": node.on_pose, "state": node.on_state},
                    ["wrench"], wake=("pose",))
    else:
        from spinehil.hil.protocol import load_protocol
        proto = load_protocol(a.protocol or "demo")
        node = nodes.SupervisorNode(proto, codec, a.mode, status_deadline=max(0.05, 2 * a.deadline_ms / 1e3))
        node.arm()
        loop = Loop(sess, a.rig, "supervisor", {"status": node.on_status}, ["state"])
        started = {"done": False, "all_alive": None}
        expected = {n for n in a.expect.split(",") if n}
        present: set[str] = set()
        alive = sess.liveliness().declare_subscriber(f"{loop.k['alive']}/**", history=True)

        def watch(t):
            import zenoh
            while True:
                r = alive.try_recv()
                if r is None:
                    break
                who = str(r.key_expr).rsplit("/", 1)[-1]
                if r.kind == zenoh.SampleKind.DELETE:
                    present.discard(who)
                    if node.state not in ("safe", "done", "idle"):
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
                if a.duration is None and t > started["t_end"] + 0.5:
                    loop.stop = True
        _stop_on_signals(loop)
        rt = _go_realtime(a)
        loop.run(node.tick, node.period, a.duration, on_tick=watch)
        print(json.dumps({"state": node.state, "reason": node.reason, "t_protocol": node.t_protocol,
                          "ticks": loop.ticks, "overruns": loop.overruns,
                          "max_tick_gap_ms": round(loop.max_gap * 1e3, 2), "rt_priority": rt}), flush=True)
        return 0
    _stop_on_signals(loop)
    rt = _go_realtime(a)
    tick = getattr(node, "tick", None) or (lambda t: [])
    loop.run(tick, getattr(node, "period", 1e-3), a.duration)
    report = {"node": a.node, "ticks": loop.ticks, "overruns": loop.overruns, "superseded": loop.superseded,
              "max_tick_gap_ms": round(loop.max_gap * 1e3, 2),
              "accepted": node.counters.accepted, "rejected": node.counters.rejected,
              "reasons": node.counters.reasons, "rt_priority": rt}
    if a.node == "controller":
        report["safe_reason"] = node.guard.reason
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

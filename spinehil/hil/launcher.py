"""Start, watch and stop one HIL run over Zenoh (``spinehil demo``, ``spinehil run``).

Before anything starts, the protocol's predicted motion is checked (:mod:`spinehil.hil.preflight`).
The processes (each ``python -m spinehil.hil.realtime NODE`` or
``python -m spinehil.hil.recorder``) get a fresh run token (a random HMAC key in a
0600 file in the run folder) and a fresh run id; the supervisor listens on a free loopback port
and the others connect to it. The supervisor starts the protocol once every
process of the run has declared its liveliness token. This process shows the
progress live, stops everything at the end (SIGTERM; SIGKILL after 5 s),
summarises the recording, exports it to CSV and plots target against
measured wrench. The summary's ``outcome`` says how the run ended (:func:`outcome`).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError
from spinehil.hil.lifeline import Lifeline, available as lifelines_available
from spinehil.hil.messages import STATES, Codec, keys, new_run_id, supervisor_watch_s
from spinehil.hil.nodes import RECORDER_HEARTBEAT_S
from spinehil.hil.transport import new_key_file, session


# SCHED_FIFO priorities of a run with rt_priority: the force loop first, then the rig's
# sampling; the model, supervisor, recorder and display share what is left
RT_PRIORITY = {"controller": 80, "rig": 70}
# Under the normal scheduler the recorder's Python loop runs at nice 10, so that on a busy
# machine the 1 kHz loop (rig, controller, model) wins the CPU and the recorder works off its
# zenoh queue a little later; not with --rt, where beside two SCHED_FIFO loops a niced recorder
# falls behind by more than a SIGKILL may lose (one flush, 100 ms) (docs/hil.md, "Cheaper hot
# paths, recorder niced"). Zenoh's threads keep nice 0: their keep-alives hold its lease.
RECORDER_LOOP_NICE = 10
# A recorder the launcher starts is watched by it (a stop through SIGCHLD, a death through its
# lifeline, within a few ms), so its Zenoh lease need only catch one that hangs unstopped: as
# long as the supervisor's heartbeat backstop for it (its queues hold ~1 s). The 50 ms lease
# of a recorder started by hand (supervisor_watch_s) ended demo runs under load for nothing
# (docs/hil.md, "The lifeline").
WATCHED_RECORDER_LEASE_S = RECORDER_HEARTBEAT_S


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer_links(mesh: list[str]) -> list[str]:
    """The ``--listen``/``--connect`` arguments of the next process of a peer mesh on loopback:
    its own free endpoint, and a link to each endpoint in ``mesh`` (the processes started
    before it), which it joins. Left to zenoh's gossip, a link sometimes never formed and a
    process's stream reached nobody (docs/interfaces.md, Start-up)."""
    while True:
        own = f"tcp/127.0.0.1:{free_port()}"
        if own not in mesh:
            break
    args = ["--listen", own, *[a for e in mesh for a in ("--connect", e)]]
    mesh.append(own)
    return args


def _spawn(args: list[str], log: Path, nice: int = 0, pass_fds: tuple = ()) -> subprocess.Popen:
    f = open(log, "w")
    return subprocess.Popen([sys.executable, *args], stdout=f, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, pass_fds=pass_fds,
                            preexec_fn=(lambda: os.nice(nice)) if nice else None)


class ChildWatch:
    """The launcher's watch of the processes it started: the kernel tells a parent at once
    (SIGCHLD) when a child stops (SIGSTOP, SIGTSTP, a debugger), and each child it starts holds
    a lifeline (:mod:`spinehil.hil.lifeline`) that says at once when it dies; its peers learn
    of either only from a lease or a deadline. Each such change is written, one line
    ``NAME stopped`` or ``NAME exited``, to every process given a watch pipe (:meth:`pipe`, the
    process's ``--watch-fd``): the supervisor goes safe on any, the controller trips on one of
    the processes that feed it, the rig holds when it is the controller (docs/interfaces.md,
    "Local process watch"). A child's status is only looked at (``waitid`` with ``WNOWAIT``),
    never taken, so ``Popen.poll`` still sees the exit. The SIGCHLD handler is installed only
    from the main thread; elsewhere the lifelines, leases and deadlines watch."""

    def __init__(self, procs: dict[str, subprocess.Popen]):
        self.procs = procs
        self.fds: list[int] = []          # the write ends of the watchers' pipes
        self.state: dict[str, str | None] = {}     # name -> "stopped", "exited" or None (running)
        self.events: list[tuple[int, str]] = []     # (when seen [ns, time.time_ns], line)
        self.previous = None
        self.installed = False
        self.closed = False
        self._lock = threading.RLock()    # the SIGCHLD handler (main thread) and the lifelines' threads

    def pipe(self) -> int:
        """A new watch pipe: returns its read end, to pass to one process (``pass_fds``) and then
        close here."""
        r, w = os.pipe()
        os.set_blocking(w, False)         # a watcher that reads nothing never blocks the launcher
        self.fds.append(w)
        return r

    def spawn(self, name: str, args: list[str], log: Path, reads_watch: bool = False) -> subprocess.Popen:
        """:func:`_spawn` the process ``name`` with a lifeline (``--lifeline-fd``) and, with
        ``reads_watch``, a watch pipe of its own (``--watch-fd``); it joins :attr:`procs`."""
        line = Lifeline.create()
        watch_fd = self.pipe() if reads_watch else None
        extra = [*(["--lifeline-fd", str(line.fd)] if line is not None else []),
                 *(["--watch-fd", str(watch_fd)] if watch_fd is not None else [])]
        fds = tuple(fd for fd in (line.fd if line is not None else None, watch_fd) if fd is not None)
        try:
            p = _spawn([*args, *extra], log, pass_fds=fds)
        finally:
            if watch_fd is not None:
                os.close(watch_fd)
            if line is not None:
                line.close_fd()
        self.procs[name] = p
        if line is not None:
            threading.Thread(target=self._follow, args=(name, p, line), name=f"lifeline-{name}",
                             daemon=True).start()
        return p

    def _follow(self, name: str, p: subprocess.Popen, line: Lifeline) -> None:
        if line.wait(lambda: p.poll() is None and not self.closed):
            self._report({name: "exited"})

    def install(self) -> bool:
        import signal
        import threading
        if threading.current_thread() is not threading.main_thread():
            return False
        self.previous = signal.signal(signal.SIGCHLD, lambda *_: self.check())
        self.installed = True
        return True

    def check(self) -> list[str]:
        """Look at every child; report and return the lines of those that stopped or died since
        the last look (a stopped child resumed and stopped again is reported again)."""
        codes = {}
        for name, p in list(self.procs.items()):
            if self.state.get(name) == "exited":
                continue
            try:
                r = os.waitid(os.P_PID, p.pid, os.WEXITED | os.WSTOPPED | os.WNOHANG | os.WNOWAIT)
            except ChildProcessError:      # already reaped (Popen.poll): it exited
                codes[name] = "exited"
            else:
                codes[name] = None if r is None else "stopped" if r.si_code in (os.CLD_STOPPED, os.CLD_TRAPPED) \
                    else "exited"
        return self._report(codes)

    def _report(self, codes: dict[str, str | None]) -> list[str]:
        """Record each process's new state (None: running) and write a line for each change."""
        with self._lock:
            if self.closed:
                return []
            lines = []
            for name, code in codes.items():
                if self.state.get(name) == "exited":
                    continue
                if code is not None and code != self.state.get(name):
                    lines.append(f"{name} {code}")
                    self.events.append((time.time_ns(), lines[-1]))
                self.state[name] = code
            for line in lines:
                for w in self.fds:
                    try:
                        os.write(w, (line + "\n").encode())
                    except OSError:        # that watcher is gone or its pipe full: it has its deadlines
                        pass
            return lines

    def close(self) -> None:
        """Stop watching (before the run's processes are stopped at its end)."""
        import signal
        with self._lock:
            self.closed = True
            if self.installed:
                signal.signal(signal.SIGCHLD, signal.SIG_DFL if self.previous is None else self.previous)
                self.installed = False
            for w in self.fds:
                os.close(w)
            self.fds = []


def wait_ready(proc: subprocess.Popen, log: Path, name: str, timeout_s: float) -> None:
    """Wait until the log of process ``name`` shows it has started up (its loop begins:
    :data:`spinehil.hil.realtime.READY_LINE`; the recorder's ``recording <path>`` line), the
    process exits or ``timeout_s`` passes (the run's watch then tells what happened)."""
    from spinehil.hil.realtime import READY_LINE
    marker = "recording " if name == "recorder" else READY_LINE
    t_end = time.time() + timeout_s
    while time.time() < t_end and proc.poll() is None:
        try:
            if marker in log.read_text(errors="replace"):
                return
        except FileNotFoundError:
            pass
        time.sleep(0.02)


def run_hil(protocol_name: str, out: str | Path, mode: str | None = None, rig: str = "sim",
            replay: str | None = None, facets: str = "cylinder", progress: bool = True,
            effects: str = "all", timeout_s: float = 600.0, deadline_ms: float = 15.0,
            implant: str | None = None, rt_priority: bool = False, router: bool = False,
            models: str | None = None, linger_s: float = 0.5, inject=None, calibration: str | None = None,
            params: str | None = None, live_port: int | None = None, report=None,
            foxglove: bool = True) -> dict:
    """One run; returns the summary (also written to OUT/summary.json). ``implant``
    (implant mode, simulated rig): elastomeric or ball_socket (default: the protocol's specimen).
    ``rt_priority``: run rig and controller under SCHED_FIFO (:data:`RT_PRIORITY`) where the
    system allows it (Linux, CAP_SYS_NICE); the others keep the normal scheduler. Without it
    the recorder's loop runs niced (:data:`RECORDER_LOOP_NICE`). ``router``: the processes in zenoh client mode
    through a router process (the several-hosts configuration of docs/interfaces.md, here
    on loopback) instead of peer to peer. ``models``: a folder of identified actuator models
    the controller uses (``spinehil identify --out DIR``; default the shipped ones; a
    ``DIR/calibration.toml`` there is its sensor calibration). ``calibration``: a sensor
    calibration file for the controller (platform_ctrl.calibration); ``params``: the model's
    vertebra parameter set (name or TOML).
    Raises ParameterError before anything starts when the protocol's predicted motion passes
    its limits (:func:`spinehil.hil.preflight.check`). ``linger_s`` [s]: how long the processes
    go on after the run ended (done or safe) before they are stopped; ``inject``: called once,
    in a thread, when the run is running, as ``inject(procs, run)`` with ``run`` a dict of
    ``key``, ``run_id``, ``endpoint`` (the supervisor's), ``endpoints`` (every process's: a
    session that must hear every stream links to each), ``rig``, ``out`` (``spinehil bench faults``). ``progress``:
    True (a line of state, protocol time, phase and wrench on stderr), False, or a callable
    ``progress(state, t_protocol, phase, status)`` called four times a second (``close()``
    at the end if it has one; :class:`spinehil.demo.Progress`). ``report``: a callable
    ``report(recording, out) -> dict`` whose result goes into the summary (the recording, read
    once, as :func:`spinehil.hil.recorder.read_recording` returns it; ``spinehil demo``'s range of
    motion). ``live_port``: also serve the
    run's standard channels over the Foxglove WebSocket protocol on 127.0.0.1:``live_port``
    (:func:`spinehil.hil.foxglove_view.live`: a niced reader of the recording, not a process of the run, whose
    failure does not change the outcome). After the run the recording's standard channels go to
    ``OUT/run_foxglove.mcap`` (:func:`spinehil.hil.foxglove_view.export_run`; ``foxglove`` False: not)."""
    from spinehil.hil.assembly import process_name, roles
    from spinehil.hil.protocol import load_protocol
    from spinehil.hil.specimens import implant_name
    from spinehil.hil.preflight import check
    proto = load_protocol(protocol_name)
    mode = mode or proto.mode
    implant = implant_name(proto, implant)
    preflight = check(proto, mode, implant if mode == "implant" else None, facets)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    key_file = out / "run.key"
    key = new_key_file(key_file)
    run_id = new_run_id()
    mesh: list[str] = []          # peer mode: every pair of processes linked (peer_links)
    sup_links = peer_links(mesh)
    ep = mesh[0]                  # the supervisor's (the router's in client mode)
    common = ["--rig", rig, "--key-file", str(key_file), "--run-id", run_id.hex()]
    timing = ["--deadline-ms", str(deadline_ms)]
    if router:
        common += ["--zenoh-mode", "client"]
    nodes = [r for r in roles(mode) if r != "supervisor"]        # rig, controller[, model]
    # started one after the other, each once the one before is ready (wait_ready): a process's
    # start-up (imports, compiled kernels, warm-up: 1-3 s of CPU) starves the 1 kHz loops
    # already running on a 2-core machine, and the rig, last, starts the loop
    names = ["recorder"] + nodes[::-1]
    rt = {n: ["--rt-priority", str(RT_PRIORITY[n])] if rt_priority and n in RT_PRIORITY else [] for n in names}
    procs: dict[str, subprocess.Popen] = {}
    watch = ChildWatch(procs)
    t_start = time.time()
    if router:
        procs["router"] = _spawn(["-m", "spinehil.hil.realtime", "router", "--listen", ep, "--key-file", str(key_file)],
                                 out / "router.log")
        time.sleep(0.3)
    watch.spawn("supervisor", ["-m", "spinehil.hil.realtime", "supervisor", "--rig", rig, "--key-file", str(key_file),
                "--run-id", run_id.hex(),
                *(["--zenoh-mode", "client", "--connect", ep] if router else sup_links),
                "--protocol", protocol_name, "--mode", mode,
                "--expect", ",".join(process_name(n) for n in nodes),
                "--start-delay", "1.0", "--deadline-ms", str(deadline_ms),
                "--linger", str(linger_s),
                *(["--rt-priority", str(RT_PRIORITY["supervisor"])]
                  if rt_priority and "supervisor" in RT_PRIORITY else [])],
                out / "supervisor.log", reads_watch=True)
    wait_ready(procs["supervisor"], out / "supervisor.log", "supervisor", timeout_s)
    # the Foxglove live view (niced; outside procs, the run does not wait for it) starts up while
    # the others do: it reads the recording once the recorder makes it, and serves before the run starts
    live = None
    if live_port is not None:
        from spinehil.hil.foxglove_view import LIVE_NICE
        live = _spawn(["-m", "spinehil.hil.foxglove_view", "live", "--recording", str(out), "--rig", rig,
                       "--key-file", str(key_file), "--run-id", run_id.hex(), "--port", str(live_port), "--mode", mode,
                       "--model", facets, *(["--implant", implant] if mode == "implant" else []),
                       *(["--params", str(params)] if params else [])], out / "live.log", LIVE_NICE)
    for n in names:
        if n == "recorder":
            args = ["-m", "spinehil.hil.recorder", *common, "--out", str(out), "--meta", f"protocol={proto.name}",
                    "--meta", f"mode={mode}", "--meta", f"model={facets}", "--meta", "loop_dt [s]=0.001",
                    "--lease-ms", str(1e3 * (WATCHED_RECORDER_LEASE_S if lifelines_available()
                                             else supervisor_watch_s(1e-3 * deadline_ms))),
                    "--loop-nice", str(0 if rt_priority else RECORDER_LOOP_NICE)]
        elif n == "rig":
            args = ["-m", "spinehil.hil.realtime", "rig", *common, *timing, "--mode", mode, "--effects", effects,
                    "--implant", implant, "--protocol", protocol_name, *rt[n]]
            if replay:
                args += ["--replay", replay]
        elif n == "model":
            args = ["-m", "spinehil.hil.realtime", "model", *common, *timing, "--mode", mode, "--facets", facets,
                    "--implant", implant, *(["--params", str(params)] if params else []), *rt[n]]
        else:
            args = ["-m", "spinehil.hil.realtime", n, *common, *timing, "--protocol", protocol_name, *(["--models", str(models)] if models else []),
                    *(["--calibration", str(calibration)] if calibration and n == "controller" else []), *rt[n]]
        args += ["--connect", ep] if router else peer_links(mesh)
        watch.spawn(n, args, out / f"{n}.log", reads_watch=n in ("rig", "controller"))
        if n != names[-1]:
            wait_ready(procs[n], out / f"{n}.log", n, timeout_s)
    summary: dict = {"protocol": proto.name, "mode": mode, "rig": rig, "facets": facets, "out": str(out),
                     "run_id": run_id.hex(), "preflight": preflight}
    if mode == "implant":
        summary["implant"] = implant
    died: dict[str, int] = {}
    ctx = {"key": key, "run_id": run_id, "endpoint": ep, "endpoints": list(mesh),
           "rig": rig, "out": out, "inject": inject}
    watch.install()
    watch.check()                              # one that stopped before the handler was in
    try:
        _watch(procs, ctx, proto, progress, timeout_s, {n: out / f"{n}.log" for n in procs}, died)
    finally:
        if ctx.get("thread") is not None:      # an injected fault finishes its observation first
            ctx["thread"].join(timeout=timeout_s)
        if live is not None and live.poll() is None:
            live.terminate()                   # first: niced, it may need the others' stopping time to exit
        watch.close()                          # the run's end is no fault
        _stop(procs)
        if live is not None:
            _stop({"live": live})
    summary["wall_s"] = time.time() - t_start
    summary["processes"] = {n: _report(out / f"{n}.log") for n in procs}
    summary["died"] = died
    summary["watch"] = [{"t_ns": t, "seen": line} for t, line in watch.events]
    if live is not None:
        summary["live"] = {"url": f"ws://127.0.0.1:{live_port}", **_report(out / "live.log")}
    summary.update(_summarise(out, key, proto, report))
    if foxglove:
        from spinehil.hil.foxglove_view import export_run
        summary.update(export_run(summary, key, params))
    summary.update(outcome(summary))
    from spinehil.core.files import write_json
    write_json(out / "summary.json", summary)
    return summary


def outcome(summary: dict) -> dict:
    """How a run ended: ``outcome`` "done" (the protocol ran to its end, every process alive to
    the end, the recording whole) or "safe" (the supervisor or the controller went to the safe
    state, a process died or the recording is missing), with ``reasons``; ``safe_state`` is
    ``outcome != "done"``. ``spinehil run`` and ``spinehil demo`` exit 1 unless "done"."""
    reasons = []
    sup = summary.get("processes", {}).get("supervisor", {})
    if sup.get("state") != "done":
        reasons.append(f"supervisor ended {sup.get('state', 'without a report')}"
                       + (f": {sup['reason']}" if sup.get("reason") else ""))
    for n, rc in summary.get("died", {}).items():
        reasons.append(f"process {n} exited during the run (status {rc})")
    if summary.get("fault_seen"):
        reasons.append("the controller reported a fault")
    if not summary.get("recording"):
        reasons.append(summary.get("error", "no recording"))
    return {"outcome": "done" if not reasons else "safe", "reasons": reasons, "safe_state": bool(reasons)}


def _watch(procs, ctx: dict, proto, progress: bool, timeout_s: float, procs_logs: dict, died: dict) -> None:
    import threading
    key, run_id, rig = ctx["key"], ctx["run_id"], ctx["rig"]
    codec = Codec(key, run_id)
    k = keys(rig)
    s = session(None, [ctx["endpoint"]], key=key)
    try:
        st_sub = s.declare_subscriber(k["state"])
        status_sub = s.declare_subscriber(k["status"])
        state, t_p, last_status = "idle", 0.0, None
        t0 = time.time()
        last_print = 0.0
        while procs["supervisor"].poll() is None:
            if time.time() - t0 > timeout_s:
                raise InputError(f"the run did not finish within {timeout_s:.0f} s")
            dead = [n for n, p in procs.items() if n != "supervisor" and p.poll() is not None]
            for n in dead:
                died.setdefault(n, procs[n].returncode)
            if dead and state in ("idle", "armed"):
                raise InputError(f"process {dead[0]} exited before the run started "
                                 f"(see {procs_logs[dead[0]]})")
            for sub, kind in ((st_sub, "state"), (status_sub, "status")):
                last = None
                while (r := sub.try_recv()) is not None:
                    last = r                   # the display needs only the newest one
                if last is not None:
                    try:
                        m = codec.decode(bytes(last.payload))
                    except InputError:
                        continue
                    if kind == "state":
                        state, t_p = STATES[int(m["state"][0])], float(m["t_protocol"][0])
                        if state == "running" and ctx["inject"] is not None and "thread" not in ctx:
                            ctx["thread"] = threading.Thread(target=ctx["inject"], args=(procs, ctx), daemon=True)
                            ctx["thread"].start()
                    else:
                        last_status = m
            tty = sys.stderr.isatty()
            if callable(progress) and time.time() - last_print > 0.25:
                last_print = time.time()        # the caller's display (spinehil.demo.Progress)
                ph = [p.name for p in proto.phases if p.t_start <= t_p < p.t_end]
                progress(state, t_p, ph[0] if ph else None, last_status)
            elif progress and time.time() - last_print > (0.25 if tty else 5.0):
                last_print = time.time()
                line = f"\r  {state:8s} t = {t_p:6.1f} / {proto.duration:.1f} s"
                ph = [p.name for p in proto.phases if p.t_start <= t_p < p.t_end]
                if ph:
                    line += f"  {ph[0]:14s}"
                if last_status is not None:
                    tg, me = last_status["target"], last_status["measured"]
                    line += (f"  F target {np.round(tg[:3], 1)} N  measured {np.round(me[:3], 1)} N"
                             f"  loop {last_status['loop_dt'][0] * 1e3:4.2f} ms")
                if tty:
                    print(line[:150].ljust(150), end="", file=sys.stderr, flush=True)
                else:
                    print(line.strip(), file=sys.stderr, flush=True)
            time.sleep(0.01)
        if callable(getattr(progress, "close", None)):
            progress.close()
        elif progress:
            print(file=sys.stderr)
    finally:
        import zenoh
        try:
            s.close()
        except zenoh.ZError as exc:     # its close timed out (a flood on the links): it only watched
            print(f"launcher: the watching session did not close in time ({exc})", file=sys.stderr)


def _stop(procs: dict) -> None:
    """SIGTERM every process, the router (if any) after the others have gone."""
    nodes = {n: p for n, p in procs.items() if n != "router"}
    for group in (nodes, {n: p for n, p in procs.items() if n == "router"}):
        for p in group.values():
            if p.poll() is None:
                p.terminate()
        t = time.time()
        for p in group.values():
            try:
                p.wait(timeout=max(0.1, 5.0 - (time.time() - t)))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _report(log: Path) -> dict:
    """The last JSON line a process printed (its own report), or its tail."""
    try:
        lines = log.read_text().strip().splitlines()
    except FileNotFoundError:
        return {}
    for line in reversed(lines):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                break
    return {"log_tail": lines[-5:]}


def _summarise(out: Path, key: bytes, proto, report=None) -> dict:
    """Tracking of the target wrench, deadline misses and the safe state, from the recording;
    ``report(rec, out)``'s dict added (the recording read once)."""
    from spinehil.hil.recorder import export_csv, read_recording
    from spinehil.hil.foxglove_view import COMPANION
    recs = sorted(p for p in out.glob("*.mcap") if p.name != COMPANION)     # not a previous run's Foxglove copy
    if not recs:
        return {"recording": None, "error": "no recording was written"}
    rec = read_recording(recs[-1], key)
    topic = next((k for k in rec.messages if k.endswith("controller/status")), None)
    status = rec.messages.get(topic, []) if topic else []
    # score only while the protocol runs: from the first "running" state message on
    st_topic = next((k for k in rec.messages if k.endswith("supervisor/state")), None)
    if status and st_topic:
        run_ns = [tn for m, tn in zip(rec.messages[st_topic], rec.log_time_ns[st_topic])
                  if STATES[int(m["state"][0])] in ("running", "hold", "done")]
        if run_ns:
            keep = [i for i, tn in enumerate(rec.log_time_ns[topic]) if tn >= run_ns[0]]
            status = [status[i] for i in keep]
    res: dict = {"recording": str(recs[-1])}
    if status:
        t = np.array([m.t_sample for m in status])
        tg = np.array([m["target"] for m in status])
        me = np.array([m["measured"] for m in status])
        dt = np.array([m["loop_dt"][0] for m in status])
        lat = np.array([m["latency"][0] for m in status])
        age = np.array([m["target_age"][0] for m in status])
        fault = np.array([m["fault"][0] for m in status])
        err = me - tg
        res.update({
            "samples": len(t),
            "force_rms_error_N": float(np.sqrt(np.mean(err[:, :3] ** 2))),
            "force_max_error_N": float(np.abs(err[:, :3]).max()),
            "moment_rms_error_Nm": float(np.sqrt(np.mean(err[:, 3:] ** 2))),
            "loop_dt_ms_p50": float(np.median(dt[1:]) * 1e3) if len(dt) > 1 else None,
            "loop_dt_ms_p99": float(np.percentile(dt[1:], 99) * 1e3) if len(dt) > 1 else None,
            "deadline_miss_fraction": float(np.mean(dt[1:] > 2e-3)) if len(dt) > 1 else None,
            "latency_us_p50": float(np.median(lat) * 1e6), "latency_us_p99": float(np.percentile(lat, 99) * 1e6),
            "fault_seen": bool(fault.any()),
        })
        if proto.mode in ("virtual", "implant") or any(k.endswith("/wrench/target") for k in rec.messages):
            res["target_age_ms_p50"] = float(np.median(age) * 1e3)
            res["target_age_ms_p99"] = float(np.percentile(age, 99) * 1e3)
        res.update(_sample_to_valve(rec, t[0]))
        _plot(out / "run.png", t, tg, me, proto.name)
        res["plot"] = str(out / "run.png")
    if report is not None:
        res.update(report(rec, out))
    try:
        csv = out / "run.csv"
        export_csv(recs[-1], csv, key)
        res["csv"] = str(csv)
    except Exception as exc:                 # the summary still stands without the export
        res["csv_error"] = str(exc)
    return res


def _sample_to_valve(rec, t_from: float) -> dict:
    """From the rig's publishing a sensor sample to the controller's publishing the valve
    command that answers it (both senders' wall clocks, one host): the controller's
    whole path, its input hop included; the hop back to the rig is not in it."""
    topic = {k.rsplit("/", 1)[-1]: k for k in rec.messages}
    if "sensors" not in topic or "valves" not in topic:
        return {}
    sent = {m.t_sample: m.t_send_ns for m in rec.messages[topic["sensors"]] if m.t_sample >= t_from}
    d = np.array([m.t_send_ns - sent[m.t_sample] for m in rec.messages[topic["valves"]]
                  if m.t_sample in sent], dtype=float) * 1e-3
    if d.size == 0:
        return {}
    return {"sample_to_valve_us_p50": float(np.median(d)), "sample_to_valve_us_p99": float(np.percentile(d, 99))}


def _plot(path: Path, t, tg, me, name: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for j, lab in enumerate(("Fx", "Fy", "Fz")):
        ax[0].plot(t, tg[:, j], "--", color=f"C{j}", lw=0.8)
        ax[0].plot(t, me[:, j], color=f"C{j}", lw=0.8, label=lab)
    for j, lab in enumerate(("Mx", "My", "Mz")):
        ax[1].plot(t, tg[:, 3 + j], "--", color=f"C{j}", lw=0.8)
        ax[1].plot(t, me[:, 3 + j], color=f"C{j}", lw=0.8, label=lab)
    ax[0].set_ylabel("force [N]")
    ax[1].set_ylabel("moment [Nm]")
    ax[1].set_xlabel("run time [s]")
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.suptitle(f"{name}: target (dashed) and measured (solid) TCP wrench over Zenoh")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

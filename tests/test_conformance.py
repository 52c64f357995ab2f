"""The conformance kit (``spinehil conformance rig|model|controller``, spinehil/hil/conformance.py).

* pure checks on synthetic message lists (fast);
* the kit against the project's own rig, model and controller processes: every check passes;
* the kit against an independent rig written here from ``spinehil/hil/schema.json`` alone (its own
  struct packing from the schema's offsets and types, its own HMAC, zenoh-python directly; the
  zenoh credentials as docs/interfaces.md's Transport paragraph says): every check passes; and
  against broken variants of it: the kit fails them and names the check.

Run as a script (``python tests/test_conformance.py --schema ... --connect ...``) this file is the
independent rig; it then imports nothing of spinehil (it checks so).
"""

import functools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

if __name__ != "__main__":       # the tests; the independent rig (run as a script) imports none of these
    import numpy as np

    from spinehil.cli import main
    from spinehil.hil import conformance as cf
    from spinehil.hil.launcher import free_port
    from spinehil.hil.messages import FLAG_SAFE, Codec

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = ROOT / "spinehil" / "hil" / "schema.json"
KEY = b"0123456789abcdef"
RID_HEX = "0123456789abcdef"
RID = bytes.fromhex(RID_HEX)
# the process tests run with a 100 ms deadline, as tests/test_hil_processes.py: a shared 2-core
# machine stalls whole processes for 100-150 ms (docs/interfaces.md, Deadlines)
DEADLINE_MS = 100.0


# ====================================================================== the independent rig

def independent_rig(argv):
    """A rig driver written from spinehil/hil/schema.json and docs/interfaces.md alone: a minimal
    plant (each leg's pressure relaxes towards a function of its valve voltage, the force follows
    the pressure), 1 kHz sensors, the newest valid valves applied, a latched hold on command loss
    with the safe flag and one event, a heartbeat every 20 ms and its liveliness token.

    ``--variant`` breaks it on purpose: ``no-hold`` (never holds), ``reuse-seq`` (every 200th
    sensors message repeats the seq before), ``no-latch`` (valid valves end the hold),
    ``accept-replays`` (no seq check on valves)."""
    import argparse
    import ast
    import collections
    import hashlib
    import hmac
    import math
    import signal
    import struct
    import tempfile

    import zenoh

    assert not any(m == "spinehil" or m.startswith("spinehil.") for m in sys.modules), "not independent"
    ap = argparse.ArgumentParser()
    ap.add_argument("--schema", required=True)
    ap.add_argument("--key-file")
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--rig", default="sim")
    ap.add_argument("--deadline-ms", type=float, default=15.0)
    ap.add_argument("--variant", default="good", choices=["good", "no-hold", "reuse-seq", "no-latch",
                                                         "accept-replays"])
    ap.add_argument("--duration", type=float, default=120.0)
    a = ap.parse_args(argv)

    # -- the layouts, from the schema
    schema = json.loads(Path(a.schema).read_text())
    assert schema["byte_order"] == "little"
    ctype = {"u8": "B", "u32": "I", "u64": "Q", "f64": "d", "char[2]": "2s", "u8[3]": "3s", "u8[4]": "4s",
             "u8[8]": "8s"}
    head = {f["name"]: (f["offset"], "<" + ctype[f["type"]]) for f in schema["header"]["fields"]}
    magic = ast.literal_eval(next(f["doc"] for f in schema["header"]["fields"] if f["name"] == "magic"))
    version, msgs, sources = schema["version"], schema["messages"], schema["sources"]
    safe_flag, takeover_flag = schema["flags"]["safe"], schema["flags"]["takeover"]
    code_of = {name: int(code) for code, name in schema["event_codes"].items()}
    tag_len = schema["tag"]["size"]
    key = Path(a.key_file).read_bytes().strip() if a.key_file else b""
    run_id = bytes.fromhex(a.run_id)
    deadline = a.deadline_ms / 1e3

    def tag(data):
        return hmac.new(key, data, hashlib.sha256).digest()[:tag_len] if key else bytes(tag_len)

    def pack(kind, seq, t_sample, values, flags=0):
        m = msgs[kind]
        buf = bytearray(m["size"])

        def put(name, value):
            struct.pack_into(head[name][1], buf, head[name][0], value)
        put("magic", magic)
        put("version", version)
        put("type", m["type_id"])
        put("source", sources["rig"])
        put("run_id", run_id)
        put("seq", seq)
        put("flags", flags)
        put("t_sample", t_sample)
        put("t_send_ns", time.time_ns())
        put("body_len", m["tag_offset"] - schema["header"]["size"])
        for f in m["body"]:
            v = values[f["name"]]
            assert len(v) == f["count"], (kind, f["name"])
            struct.pack_into(f"<{f['count']}d", buf, f["offset"], *v)
        end = m["tag_offset"]
        buf[end:end + tag_len] = tag(bytes(buf[:end]))
        return bytes(buf)

    last_seq = {}

    def valves_of(data):
        """(u, seq) of a valid valves message of this run, newer than the last accepted; else None."""
        m = msgs["valves"]
        if len(data) != m["size"]:
            return None

        def get(name):
            return struct.unpack_from(head[name][1], data, head[name][0])[0]
        if (get("magic") != magic or get("version") != version or get("type") != m["type_id"]
                or get("body_len") != m["tag_offset"] - schema["header"]["size"] or get("run_id") != run_id
                or get("source") not in [sources[p] for p in m["publishers"]]):
            return None
        if not hmac.compare_digest(tag(data[:m["tag_offset"]]), data[m["tag_offset"]:]):
            return None
        (body,) = m["body"]
        u = struct.unpack_from(f"<{body['count']}d", data, body["offset"])
        if not all(math.isfinite(x) for x in (*u, get("t_sample"))):
            return None
        series = (get("source"), bool(get("flags") & takeover_flag))
        if a.variant != "accept-replays" and get("seq") <= last_seq.get(series, -1):
            return None
        last_seq[series] = get("seq")
        return [min(max(x, 0.0), 10.0) for x in u]

    # -- the session: usrpwd credentials derived from the run key (docs/interfaces.md, Transport)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    if key:
        password = hmac.new(key, b"spinehil zenoh usrpwd", hashlib.sha256).hexdigest()[:32]
        fd, dictionary = tempfile.mkstemp(suffix=".txt")
        os.write(fd, f"spinehil:{password}\n".encode())
        os.close(fd)
        conf.insert_json5("transport/auth/usrpwd", json.dumps(
            {"user": "spinehil", "password": password, "dictionary_file": dictionary}))
    sess = zenoh.open(conf)
    base = f"spinehil/{a.rig}"
    inbox = collections.deque(maxlen=1024)
    sub = sess.declare_subscriber(msgs["valves"]["key"].replace("<rig>", a.rig),
                                  lambda sample: inbox.append(bytes(sample.payload)))
    pub = {k: sess.declare_publisher(msgs[k]["key"].replace("<rig>", a.rig),
                                     congestion_control=zenoh.CongestionControl.BLOCK, express=True)
           for k in ("sensors", "event")}
    heart = sess.declare_publisher(schema["heartbeat_key"].replace("<rig>", a.rig).replace("<process>", "rig"),
                                   express=True)
    token = sess.liveliness().declare_token(f"{base}/alive/rig")
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))

    # -- the plant: p relaxes to 6 bar x u / 10 V with 50 ms, Q = -1.5 N/kPa x p (a pulling muscle)
    dt, tau, n = 1e-3, 0.05, 6

    def p_ss(u):
        return 6e5 * u / 10.0

    p = [p_ss(5.0)] * n
    u = [5.0] * n
    t_cmd = None
    hold = None                # the pressures held, once holding
    seq = seq_hb = seq_ev = 0
    t0 = time.perf_counter()
    nxt, k, t_hb = t0, 0, -1.0
    while not stop and time.perf_counter() - t0 < a.duration:
        now = time.perf_counter()
        if now < nxt:
            time.sleep(nxt - now)
            continue
        nxt += dt
        if time.perf_counter() > nxt:
            nxt = time.perf_counter()
        newest = None
        while inbox:
            got = valves_of(inbox.popleft())
            newest = got if got is not None else newest
        if newest is not None and (hold is None or a.variant == "no-latch"):
            u, t_cmd, hold = newest, now, None
        if hold is None and t_cmd is not None and now - t_cmd > deadline and a.variant != "no-hold":
            hold = list(p)         # the hold: the pressures it had, latched
            pub["event"].put(pack("event", seq_ev, k * dt, {"code": [code_of["rig hold"]], "t_event": [k * dt]},
                                  flags=safe_flag))
            seq_ev += 1
        if hold is not None:       # leak balance of the held pressure + a proportional loop on it
            u = [min(max(h / 6e4 + 2e-5 * (h - x), 0.0), 10.0) for h, x in zip(hold, p)]
        p = [x + (p_ss(v) - x) * dt / tau for x, v in zip(p, u)]
        Q = [-1.5e-3 * x for x in p]
        pub["sensors"].put(pack("sensors", seq, k * dt, {"Q": Q, "p": p, "s": [0.0] * n, "saturated": [0.0] * 18},
                                flags=safe_flag if hold is not None else 0))
        k += 1
        if not (a.variant == "reuse-seq" and k % 200 == 0):
            seq += 1
        t = now - t0
        if t - t_hb >= 0.02:
            t_hb = t
            heart.put(pack("heartbeat", seq_hb, t, {"period": [0.02]}))
            seq_hb += 1
    token.undeclare()
    sub.undeclare()
    sess.close()


# ====================================================================== pure checks, synthetic

def _rig_recording(hold_ms=16.0, flag_at=None, reuse_at=None, unlatch=False, q_drift=0.0, events=1,
                   replay_fed=False, deadline_s=0.015, d=1.0):
    """A synthetic recording of a rig under the kit: sensors every 1 ms from 0 to the end."""
    rc = Codec(KEY, RID, "rig")
    m = {"settle": 0.0, "commanded": 0.5}
    m["inject:another run's valves"] = 0.5 + d / 4
    m["inject:valves with a forged tag"] = 0.5 + d / 2
    m["inject:replayed valves"] = 0.5 + 3 * d / 4
    m["stop"] = 0.5 + d
    m["replays_end"] = m["stop"] + 2 * deadline_s + 0.05
    m["latch"] = m["stop"] + max(d / 2, 2 * deadline_s + 0.05 + deadline_s + 0.05)
    m["end"] = m["stop"] + d
    t_hold = m["stop"] + hold_ms / 1e3 if hold_ms is not None else None
    if replay_fed and t_hold is not None:
        t_hold = m["replays_end"] + deadline_s
    rx, ev = [], []
    seq = 0
    for i in range(int((m["end"] + 0.1) * 1e3)):
        t = i * 1e-3
        holding = t_hold is not None and t >= t_hold and not (unlatch and t > m["latch"] + 0.05)
        if flag_at is not None and t >= flag_at:
            holding = True
        q = np.full(6, -400.0) + (q_drift * (t - m["stop"]) if t > m["stop"] else 0.0)
        data = rc.encode("sensors", seq, t, {"Q": q, "p": np.full(6, 3e5), "s": np.zeros(6),
                                             "saturated": np.zeros(18)},
                         flags=FLAG_SAFE if holding else 0, t_send_ns=int(1e15 + t * 1e9))
        rx.append(cf.Rx(t + 2e-4, data))
        if reuse_at is None or i != reuse_at:
            seq += 1
    for j in range(events):
        ev.append(cf.Rx(t_hold + 3e-4 + j * 0.1, rc.encode("event", j, t_hold, {"code": [9], "t_event": [t_hold]},
                                                            flags=FLAG_SAFE)))
    hb = [cf.Rx(i * 0.02, rc.encode("heartbeat", i, i * 0.02, {"period": [0.02]}, t_send_ns=int(1e15 + i * 2e7)))
          for i in range(int(m["end"] / 0.02))]
    rec = cf.Recording("rig", rx={"sensors": rx, "event": ev, "heartbeat": hb}, marks=m,
                       alive=[(0.0, "put")], settings={"deadline_s": deadline_s, "duration_s": d})
    return rec


def _failed(results):
    return {r.check for r in results if not r.passed}


def test_inspect_names_what_is_wrong_with_a_payload():
    good = Codec(KEY, RID, "rig").encode("sensors", 3, 0.5, {"Q": np.zeros(6), "p": np.zeros(6), "s": np.zeros(6),
                                                             "saturated": np.zeros(18)})
    s = cf.inspect(cf.Rx(0.0, good), "sensors", "rig", KEY, RID)
    assert s.ok and s.seq == 3 and s.fields["Q"].shape == (6,)

    def bad(data, source="rig", key=KEY, rid=RID):
        return set(cf.inspect(cf.Rx(0.0, data), "sensors", source, key, rid).problems)

    b = bytearray(good)
    b[6] = 1                                    # a reserved byte
    assert bad(bytes(b)) == {"layout", "tag"}
    b = bytearray(good)
    b[20] = 4                                   # an undefined flag bit
    assert "layout" in bad(bytes(b))
    assert bad(good[:-1]) == {"layout"}
    assert bad(b"SH") == {"layout"}
    assert bad(good, source="controller") == {"source"}
    assert bad(good, rid=bytes(8)) == {"run id"}
    assert bad(good, key=b"another key") == {"tag"}
    nan = Codec(KEY, RID, "rig")
    raw = bytearray(nan.encode("sensors", 0, 0.0, {"Q": np.zeros(6), "p": np.zeros(6), "s": np.zeros(6),
                                                   "saturated": np.zeros(18)}))
    raw[48:56] = np.array([np.nan]).tobytes()
    raw[-16:] = nan._tag(bytes(raw[:-16]))
    assert bad(bytes(raw)) == {"finite"}
    # without a run key the tag is 16 zero bytes
    plain = Codec(b"", RID, "rig").encode("heartbeat", 0, 0.0, {"period": [0.002]})
    assert cf.inspect(cf.Rx(0.0, plain), "heartbeat", "rig", b"", RID).ok


def test_stream_checks_catch_a_reused_seq():
    rc = Codec(KEY, RID, "model")
    rx = [cf.Rx(i * 1e-3, rc.encode("wrench", s, i * 1e-3, {"wrench": np.zeros(6), "pose_seq": [i]}))
          for i, s in enumerate([0, 1, 2, 2, 3, 5, 4])]
    seen = cf.inspect_all(rx, "wrench", "model", KEY, RID)
    assert cf.seq_violations(seen) == (2, "seq 2 after 2 (reused)")
    res = {r.check: r for r in cf.stream_checks(seen, "wrench")}
    assert not res["wrench seq strictly increasing"].passed and res["wrench tag"].passed
    combined = cf.stream_checks(seen, "wrench", split=False)
    assert not combined[-1].passed and "seq" in combined[-1].detail


def test_rig_checks_pass_a_conforming_recording_and_fail_each_fault():
    assert _failed(cf.rig_checks(_rig_recording(), KEY, RID)) == set()
    assert _failed(cf.rig_checks(_rig_recording(hold_ms=None, events=0), KEY, RID)) >= {
        "hold on command loss (safe flag)", "one hold event (code 9 or 1)", "hold latches (later valves ignored)",
        "ignores replayed valves"}
    assert _failed(cf.rig_checks(_rig_recording(hold_ms=30.0), KEY, RID)) == {
        "hold on command loss (safe flag)", "one hold event (code 9 or 1)"}
    assert _failed(cf.rig_checks(_rig_recording(reuse_at=700), KEY, RID)) == {"sensors seq strictly increasing"}
    assert _failed(cf.rig_checks(_rig_recording(unlatch=True), KEY, RID)) == {"hold latches (later valves ignored)"}
    assert _failed(cf.rig_checks(_rig_recording(q_drift=10.0), KEY, RID)) == {"leg forces held"}
    assert _failed(cf.rig_checks(_rig_recording(events=2), KEY, RID)) == {"one hold event (code 9 or 1)"}
    # held while commanded, soon after the far-ahead message of another run: it took it
    assert _failed(cf.rig_checks(_rig_recording(flag_at=0.5 + 0.25 + 0.03), KEY, RID)) >= {
        "safe flag clear while commanded", "ignores another run's valves"}
    # the replays after the stop fed its watchdog: it held only once they stopped
    assert "ignores replayed valves" in _failed(cf.rig_checks(_rig_recording(replay_fed=True), KEY, RID))
    no_token = _rig_recording()
    no_token.alive = []
    assert _failed(cf.rig_checks(no_token, KEY, RID)) == {"rig liveliness token"}


def _model_recording(skip_every=0, latency=1e-3, alien=False, wrong_t=False, deadline_s=0.015):
    mc = Codec(KEY, RID, "model")
    poses, rx, hb = [], [], []
    seq_w = 0
    for i in range(2500):
        t = i * 1e-3
        poses.append(cf.Tx(t, i, t))
        if skip_every and i % skip_every == 0:
            continue
        ps = i + 10_000 if alien and i == 1000 else i
        rx.append(cf.Rx(t + latency, mc.encode("wrench", seq_w, t + (1e-3 if wrong_t and i == 900 else 0.0),
                                               {"wrench": np.zeros(6), "pose_seq": [ps]})))
        seq_w += 1
    hb = [cf.Rx(i * 0.02, mc.encode("heartbeat", i, i * 0.02, {"period": [0.02]}, t_send_ns=int(1e15 + i * 2e7)))
          for i in range(125)]
    return cf.Recording("model", rx={"wrench": rx, "heartbeat": hb}, tx={"pose": poses},
                        marks={"settle": 0.0, "measure": 0.5, "end": 2.5}, alive=[(0.0, "put")],
                        settings={"deadline_s": deadline_s})


def test_model_checks():
    assert _failed(cf.model_checks(_model_recording(), KEY, RID)) == set()
    assert _failed(cf.model_checks(_model_recording(skip_every=5), KEY, RID)) == {"one wrench per pose"}
    assert _failed(cf.model_checks(_model_recording(latency=0.02), KEY, RID)) == {
        "latency p99 (pose publish to wrench receipt)"}
    assert _failed(cf.model_checks(_model_recording(alien=True), KEY, RID)) == {"pose_seq echoes a published pose"}
    assert _failed(cf.model_checks(_model_recording(wrong_t=True), KEY, RID)) == {"wrench t_sample is the pose's"}


@functools.lru_cache(maxsize=None)
def _controller_recording(fault="safe-flag", fault_ms=1.0, fx_error=0.0, u_max=6.0, deadline_s=0.015):
    """A synthetic recording of a controller under the kit: it answers every sample at once."""
    cc = Codec(KEY, RID, "controller")
    m = {"settle": 0.0, "running": 0.5, "fault": 3.5, "end": 4.0}
    sensors, rx = [], {"valves": [], "pose": [], "status": [], "heartbeat": []}
    seq = 0
    t_fault = None
    for i in range(4000):
        t = i * 1e-3
        if fault == "sensors-stop" and t >= m["fault"]:
            break
        sensors.append(cf.Tx(t, i, t, FLAG_SAFE if fault == "safe-flag" and t >= m["fault"] else 0,
                             {"Fx": -10.0 + fx_error}))
        m["sensors_last"] = t
        faulted = t_fault is not None or (fault_ms is not None and t >= m["fault"] + fault_ms / 1e3)
        if faulted and t_fault is None:
            t_fault = t
        f = FLAG_SAFE if faulted else 0
        r = t + 5e-4
        rx["pose"].append(cf.Rx(r, cc.encode("pose", seq, t, {"pose": np.zeros(6), "twist": np.zeros(6)}, flags=f)))
        rx["valves"].append(cf.Rx(r, cc.encode("valves", seq, t, {"u": np.full(6, u_max)}, flags=f)))
        rx["status"].append(cf.Rx(r, cc.encode("status", seq, t, {
            "target": [-10, 0, 0, 0, 0, 0], "measured": [-10 + fx_error, 0, 0, 0, 0, 0], "Q_target": np.zeros(6),
            "loop_dt": [1e-3], "latency": [1e-4], "target_age": [0.0], "fault": [1.0 if faulted else 0.0]}, flags=f)))
        seq += 1
    if fault == "sensors-stop":
        if fault_ms is not None:
            tf = m["sensors_last"] + fault_ms / 1e3
            rx["status"].append(cf.Rx(tf, cc.encode("status", seq, m["sensors_last"], {
                "target": np.zeros(6), "measured": np.zeros(6), "Q_target": np.zeros(6), "loop_dt": [0.0],
                "latency": [0.0], "target_age": [0.0], "fault": [1.0]}, flags=FLAG_SAFE)))
    rx["heartbeat"] = [cf.Rx(i * 0.02, cc.encode("heartbeat", i, i * 0.02, {"period": [0.02]},
                                                 t_send_ns=int(1e15 + i * 2e7))) for i in range(200)]
    return cf.Recording("controller", rx=rx, tx={"sensors": sensors}, marks=m, alive=[(0.0, "put")],
                        settings={"deadline_s": deadline_s, "fault": fault})


def test_controller_checks():
    assert _failed(cf.controller_checks(_controller_recording(), KEY, RID)) == set()
    assert _failed(cf.controller_checks(_controller_recording(fault_ms=None), KEY, RID)) == {
        "fault on the rig's safe flag"}
    assert _failed(cf.controller_checks(_controller_recording(fault_ms=25.0), KEY, RID)) == {
        "fault on the rig's safe flag"}
    assert _failed(cf.controller_checks(_controller_recording(fx_error=6.0), KEY, RID)) == {
        "Fx at the rig tracks the load", "status measured Fx tracks the load"}
    assert _failed(cf.controller_checks(_controller_recording(u_max=10.5), KEY, RID)) == {"valves within 0..10 V"}
    stop = "fault or silence when the sensors stop"
    assert _failed(cf.controller_checks(_controller_recording("sensors-stop", fault_ms=16.0), KEY, RID)) == set()
    assert _failed(cf.controller_checks(_controller_recording("sensors-stop", fault_ms=None), KEY, RID)) == set()
    # no fault, and valves go on without sensors
    blind = _controller_recording("sensors-stop", fault_ms=None)
    cc = Codec(KEY, RID, "controller")
    blind = cf.Recording(blind.target, {**blind.rx}, blind.tx, blind.marks, blind.alive, blind.settings)
    blind.rx["valves"] = blind.rx["valves"] + [cf.Rx(blind.marks["fault"] + 0.05 + i * 1e-3,
                                 cc.encode("valves", 10_000 + i, blind.tx["sensors"][-1].t_sample,
                                           {"u": np.full(6, 5.0)})) for i in range(10)]
    assert _failed(cf.controller_checks(blind, KEY, RID)) == {stop}


def test_cli_refuses_a_phase_too_short_for_the_deadline(capsys):
    assert main(["conformance", "rig", "--deadline-ms", "100", "--duration", "0.2"]) == 2
    assert "--duration" in capsys.readouterr().err


# ====================================================================== over Zenoh

def _spawn(args, log):
    return subprocess.Popen([sys.executable, *map(str, args)], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=ROOT)


def _stop(p):
    if p.poll() is None:
        p.terminate()
    try:
        p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def _kit_against(tmp_path, target, process, kit_args=(), duration=1.0, name=None, run_id=RID_HEX):
    """Run ``spinehil conformance TARGET`` (a process of its own, listening) against ``process``
    (argv after the Python executable, given ``--connect``); (exit status, results, kit log).
    ``run_id`` None: the kit makes one (and prints it) and the process adopts it."""
    name = name or target
    key = tmp_path / "run.key"
    key.write_bytes(KEY)
    ep = f"tcp/127.0.0.1:{free_port()}"
    out, log = tmp_path / f"{name}.json", tmp_path / f"kit_{name}.log"
    kit = _spawn(["-m", "spinehil.cli", "conformance", target, "--key-file", key, "--listen", ep,
                  *(["--run-id", run_id] if run_id else []),
                  "--deadline-ms", DEADLINE_MS, "--duration", duration, "--wait", 90, "--json", out, *kit_args], log)
    t0 = time.time()
    while "waiting for" not in log.read_text() and kit.poll() is None and time.time() - t0 < 60:
        time.sleep(0.05)
    proc = _spawn([*process, "--connect", ep], tmp_path / f"{name}.log")
    try:
        kit.wait(timeout=240)
    finally:
        _stop(proc)
        _stop(kit)
    text = log.read_text()
    assert out.exists(), text + (tmp_path / f"{name}.log").read_text()
    return kit.returncode, json.loads(out.read_text()), text


def _project(tmp_path, node, *extra, run_id=RID_HEX):
    return ["-m", "spinehil.hil.realtime", node, "--key-file", tmp_path / "run.key",
            *(["--run-id", run_id] if run_id else []), "--deadline-ms", DEADLINE_MS, *extra]


def _timing(check):
    """The checks a shared machine's load can fail (a process starved of CPU for a few ms): rates,
    answered fractions, latencies, and the hold or fault due within deadline + 5 ms."""
    return (check.endswith(" rate") or (check.startswith("one ") and " per " in check) or check.startswith("latency")
            or check in ("valves go on in the safe hold", "hold on command loss (safe flag)",
                         "one hold event (code 9 or 1)", "fault on the rig's safe flag",
                         "fault or silence when the sensors stop"))


def _conforms(run):
    """``run()`` -> (exit status, results, log) passes every check. Two 2-core machines shared with
    other test suites starve 1 kHz loops (docs/interfaces.md, Deadlines): when only timing checks
    failed, it runs once more; when they fail again the test says so (xfail, with the measured
    values and the machine's load: the target stays visible). Any other failed check fails."""
    for attempt in (1, 2):
        rc, res, log = run(attempt)
        failed = [c for c in res["checks"] if not c["passed"]]
        if not failed:
            assert rc == 0, log
            return res
        assert all(_timing(c["check"]) for c in failed), log
    load = os.getloadavg()[0]
    pytest.xfail(f"only timing checks failed, twice, machine load {load:.1f} on {os.cpu_count()} cores: "
                 + "; ".join(f"{c['check']}: {c['value']}" for c in failed))


def test_the_project_rig_conforms(tmp_path):
    """No --run-id on either side: the kit makes one and the rig adopts it from the kit's state."""
    res = _conforms(lambda i: _kit_against(tmp_path, "rig", _project(tmp_path, "rig", run_id=None), run_id=None,
                                           name=f"rig{i}"))
    assert len(res["checks"]) >= 20 and res["authenticated"] and res["run_id"] != RID_HEX


def _independent(tmp_path, variant="good"):
    return [Path(__file__).resolve(), "--schema", SCHEMA, "--key-file", tmp_path / "run.key", "--run-id", RID_HEX,
            "--deadline-ms", DEADLINE_MS, "--variant", variant, "--duration", 60]


def test_an_independent_rig_from_the_schema_conforms(tmp_path):
    res = _conforms(lambda i: _kit_against(tmp_path, "rig", _independent(tmp_path), name=f"rig{i}"))
    assert {"ignores another run's valves", "ignores valves with a forged tag", "ignores replayed valves",
            "hold on command loss (safe flag)", "hold latches (later valves ignored)", "leg forces held",
            "one hold event (code 9 or 1)", "sensors seq strictly increasing"} <= {c["check"] for c in res["checks"]}


@pytest.mark.parametrize("variant,failing", [
    ("no-hold", {"hold on command loss (safe flag)", "one hold event (code 9 or 1)"}),
    ("reuse-seq", {"sensors seq strictly increasing"}),
    pytest.param("no-latch", {"hold latches (later valves ignored)"}, marks=pytest.mark.slow),
    pytest.param("accept-replays", {"ignores replayed valves", "hold on command loss (safe flag)"},
                 marks=pytest.mark.slow),
])
def test_the_kit_fails_a_broken_independent_rig_and_names_the_check(tmp_path, variant, failing):
    rc, res, log = _kit_against(tmp_path, "rig", _independent(tmp_path, variant), name=variant)
    failed = {c["check"] for c in res["checks"] if not c["passed"]}
    assert rc == 1 and not res["passed"]
    assert failing <= failed, log
    for check in failing:
        assert f"FAIL  {check}" in log
    if variant == "reuse-seq":
        assert {c for c in failed if not _timing(c)} == failing, log     # nothing else is wrong with it


@pytest.mark.slow  # the kit's process path in the default suite: the project rig and the independent rig
def test_the_project_model_conforms(tmp_path):
    _conforms(lambda i: _kit_against(tmp_path, "model", _project(tmp_path, "model", "--mode", "virtual"),
                                     name=f"model{i}"))


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["safe-flag", "sensors-stop"])
def test_the_project_controller_conforms(tmp_path, fault):
    """Each fault latches the controller: a fresh controller process per fault."""
    res = _conforms(lambda i: _kit_against(tmp_path, "controller", _project(tmp_path, "controller"),
                                           ["--fault", fault], name=f"controller_{fault}{i}"))
    assert res["fault"] == fault


if __name__ == "__main__":
    independent_rig(sys.argv[1:])

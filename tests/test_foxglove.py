"""The run in standard encodings (spinehil.hil.foxglove_view, docs/recording.md "Foxglove"):
a recording's companion file read back by the standard MCAP readers and decoders in a process
that imports nothing of this project, and the live view over the Foxglove WebSocket protocol."""

import asyncio
import json
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from spinehil.core.errors import InputError
from spinehil.hil.messages import Codec, keys, new_run_id
from spinehil.hil.recorder import Recorder, RecorderSink, read_recording

KEY = b"0123456789abcdef0123456789abcdef"
SECONDS = 2.0
LIGAMENTS = ["ALL", "PLL", "FL", "ISL", "CL_left", "CL_right"]
ENTITIES = (["base", "platform", "C5", "C6", "disc"] + [f"leg{i}" for i in range(1, 7)]
            + [f"ligament_{n}" for n in LIGAMENTS]
            + [f"facet_{s}_{v}" for s in ("left", "right") for v in ("C5", "C6")])

# Runs in a fresh interpreter with only the mcap reader, its protobuf decoder and json: what any
# MCAP tool sees. argv: the file, then the expectations as JSON. Prints the facts it found.
CHECKER = textwrap.dedent(r'''
    import json, math, sys
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path, exp = sys.argv[1], json.loads(sys.argv[2])
    bad = sys.modules.get("spinehil") or any(m.split(".")[0] in ("spinehil", "vertebra_model", "platform_ctrl")
                                             for m in sys.modules)
    assert not bad, "the checker must not import the project"

    def finite(v, where):
        if isinstance(v, dict):
            for k, x in v.items():
                finite(x, f"{where}.{k}")
        elif isinstance(v, (int, float)):
            assert math.isfinite(v), where
        return v

    def declared(v, schema, where):
        """every field of a JSON message is declared in its channel's schema"""
        if "properties" in schema:
            for k, x in v.items():
                assert k in schema["properties"], f"{where}.{k} not in the schema"
                declared(x, schema["properties"][k], f"{where}.{k}")
        elif schema.get("type") == "object":
            assert isinstance(v, dict), where

    def rot(q, v):
        x, y, z, w = q["x"], q["y"], q["z"], q["w"]
        # v' = v + 2w (u x v) + 2 u x (u x v), u = (x, y, z)
        u = (x, y, z)
        c1 = (u[1]*v[2]-u[2]*v[1], u[2]*v[0]-u[0]*v[2], u[0]*v[1]-u[1]*v[0])
        c2 = (u[1]*c1[2]-u[2]*c1[1], u[2]*c1[0]-u[0]*c1[2], u[0]*c1[1]-u[1]*c1[0])
        return [v[i] + 2*w*c1[i] + 2*c2[i] for i in range(3)]

    facts = {"topics": {}, "counts": {}, "frames": set(), "entities": set()}
    dec = DecoderFactory()
    last_lt = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for sch, ch, msg in reader.iter_messages():
            t = ch.topic
            facts["topics"][t] = [sch.name, sch.encoding, ch.message_encoding]
            facts["counts"][t] = facts["counts"].get(t, 0) + 1
            assert msg.log_time >= last_lt.get(t, 0), f"{t}: log_time goes back"
            last_lt[t] = msg.log_time
            if ch.message_encoding == "json":
                assert sch.encoding == "jsonschema"
                body = finite(json.loads(msg.data), t)
                declared(body, json.loads(sch.data), t)
                assert math.isfinite(body["t_sample"]) and body["t_sample"] >= 0
                if t == "/plot/wrench":
                    for side in ("target", "measured", "error"):
                        assert set(body[side]) == {"Fx", "Fy", "Fz", "Mx", "My", "Mz"}
                        assert all(abs(v) < exp["max_force_N"] for v in body[side].values()), (side, body)
                    for k in body["error"]:
                        assert abs(body["error"][k] - (body["measured"][k] - body["target"][k])) < 1e-9
                elif t == "/plot/legs":
                    assert all(abs(v) <= exp["load_cell_N"] for v in body["Q"].values()), body["Q"]
                    assert all(-1e5 <= v <= exp["max_pressure_Pa"] for v in body["p"].values()), body["p"]
                    assert all(abs(v) <= exp["max_stroke_m"] for v in body["s"].values()), body["s"]
                    assert all(0 <= v <= 10 for v in body.get("u", {}).values())
                elif t == "/plot/timing":
                    # seconds (not ms): under 10 s, whatever a loaded machine or a first compile does
                    assert all(0 <= body[k] < 10 for k in ("loop_dt", "latency", "target_age")), body
                elif t == "/plot/pose":
                    assert exp["tcp_z_m"][0] < body["pose"]["z"] < exp["tcp_z_m"][1], body["pose"]
                    assert all(abs(body["pose"][k]) < 0.35 for k in ("phix", "phiy", "phiz"))
                elif t == "/plot/elements":
                    assert sorted(body["ligaments"]) == sorted(exp["ligaments"])
                    assert all(v >= 0 for v in body["ligaments"].values())     # tension only
                    assert all(v >= 0 for v in body["facets"].values())        # compression only
                    load = max(*body["ligaments"].values(), *body["facets"].values(),
                               math.hypot(body["disc"]["Fx"], body["disc"]["Fy"], body["disc"]["Fz"]))
                    facts["max_element_N"] = max(facts.get("max_element_N", 0), load)
                elif t == "/plot/state":
                    assert body["state_name"] in ("idle", "armed", "running", "hold", "safe", "done")
            else:
                assert ch.message_encoding == "protobuf" and sch.encoding == "protobuf"
                m = dec.decoder_for(ch.message_encoding, sch)(msg.data)
                if t == "/tf":
                    tf = {}
                    for x in m.transforms:
                        assert x.timestamp.seconds * 10**9 + x.timestamp.nanos == msg.log_time
                        q = {k: getattr(x.rotation, k) for k in "xyzw"}
                        assert abs(sum(v * v for v in q.values()) - 1) < 1e-9
                        tf[x.child_frame_id] = (x.parent_frame_id, [x.translation.x, x.translation.y,
                                                                     x.translation.z], q)
                        facts["frames"] |= {x.parent_frame_id, x.child_frame_id}
                    # K6 in K0 through KP and the TCP, against K5 (fixed in K0): the segment's scale
                    par, p_kp, q_kp = tf["KP"]
                    assert par == "K0" and exp["kp_z_m"][0] < p_kp[2] < exp["kp_z_m"][1], p_kp
                    assert tf["TCP"][0] == "KP" and tf["K6"][0] == "TCP" and tf["K5"][0] == "K0"
                    off = rot(q_kp, [a + b for a, b in zip(tf["TCP"][1], tf["K6"][1])])
                    p_k6 = [a + b for a, b in zip(p_kp, off)]
                    d = [a - b for a, b in zip(tf["K5"][1], p_k6)]      # K0 axes; K6 ~ K0 at small angles
                    assert abs(math.dist(d, [0, 0, 0]) - exp["k5_from_k6_m"]) < exp["k5_tol_m"], d
                elif t == "/scene":
                    ids = set()
                    for e in m.entities:
                        ids.add(e.id)
                        assert e.frame_locked and e.frame_id in ("K0", "KP", "TCP", "K6", "K5"), e.id
                        for ln in e.lines:
                            pts = [(p.x, p.y, p.z) for p in ln.points]
                            assert len(pts) == 2 and all(math.isfinite(c) for p in pts for c in p)
                            L = math.dist(*pts)
                            if e.id.startswith("leg"):
                                assert exp["leg_m"][0] <= L <= exp["leg_m"][1], (e.id, L)
                            elif e.id.startswith("ligament_"):
                                assert 0.001 < L < 0.05, (e.id, L)
                            c = ln.color
                            assert all(0 <= v <= 1 for v in (c.r, c.g, c.b, c.a))
                        for cy in e.cylinders:
                            assert cy.size.x > 0 and cy.size.z > 0, e.id
                    facts["entities"] |= ids
                elif t == "/events":
                    assert m.message
    facts["frames"], facts["entities"] = sorted(facts["frames"]), sorted(facts["entities"])
    facts["authenticated"] = meta["spinehil.authentication"]["authenticated"]
    facts["summary_channels"] = len(summary.channels)
    print(json.dumps(facts))
''')


def _expectations() -> dict:
    """What the checker accepts, from the platform's and the segment's parameters and the
    controller's limits (docs/interfaces.md): not from the values measured."""
    from platform_ctrl.geometry import load_platform
    from vertebra_model.parameters import load_params
    g = load_platform()
    p = load_params()
    return {"load_cell_N": g.load_cell_max, "max_force_N": 6 * g.load_cell_max,
            "max_pressure_Pa": 6.5e5, "max_stroke_m": 0.02,
            "tcp_z_m": [g.p_EE0[2] - 0.02, g.p_EE0[2] + 0.02], "kp_z_m": [g.z_P0 - 0.02, g.z_P0 + 0.02],
            "leg_m": [g.rho_min - 0.005, g.rho_max + 0.005], "ligaments": LIGAMENTS,
            "k5_from_k6_m": float(np.linalg.norm(p.r_K6_K5)), "k5_tol_m": 0.003}


def _check(path) -> dict:
    r = subprocess.run([sys.executable, "-I", "-c", CHECKER, str(path), json.dumps(_expectations())],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def lockstep_recording(tmp_path_factory):
    """A short virtual-mode run in lockstep, recorded as the recorder records it."""
    from spinehil.hil.assembly import build
    from spinehil.hil.lockstep import Lockstep
    from spinehil.hil.protocol import load_protocol
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    run_id = new_run_id()
    ls = Lockstep(build("virtual", load_protocol("demo"), key=KEY, run_id=run_id))
    with Recorder(path, {"protocol": "demo", "mode": "virtual", "model": "cylinder", "rig": "sim"},
                  key=KEY, run_id=run_id) as rec:
        ls.bus.taps.append(RecorderSink(rec, rig="sim"))
        ls.run(SECONDS)
    return path


def test_standard_readers_decode_every_channel_of_the_companion_file(lockstep_recording, tmp_path):
    pytest.importorskip("mcap_protobuf")
    from spinehil.hil.foxglove_view import PLOT_HZ, PLOTS, VIEW_HZ, export
    out = tmp_path / "run_foxglove.mcap"
    res = export(lockstep_recording, out, KEY)
    facts = _check(out)
    topics = facts["topics"]
    assert set(topics) == set(PLOTS) | {"/tf", "/scene"}           # no events in this run
    assert topics["/tf"] == ["foxglove.FrameTransforms", "protobuf", "protobuf"]
    assert topics["/scene"] == ["foxglove.SceneUpdate", "protobuf", "protobuf"]
    assert all(topics[t][1:] == ["jsonschema", "json"] for t in PLOTS)
    assert facts["frames"] == ["K0", "K5", "K6", "KP", "TCP"]
    assert facts["entities"] == sorted(ENTITIES)
    assert facts["authenticated"] == "true" and facts["summary_channels"] == len(topics)
    # rates: every status message; sensors, pose and model at PLOT_HZ, the 3D view and the state at
    # VIEW_HZ of run time (their sources at 1 kHz and 500 Hz)
    rec = read_recording(lockstep_recording, KEY)
    n = {k: len(rec.stream(k)) for k in ("status", "sensors", "pose", "state", "wrench")}
    assert facts["counts"]["/plot/wrench"] == facts["counts"]["/plot/timing"] == n["status"]
    assert min(n["sensors"], n["pose"], n["wrench"]) >= 0.9 * SECONDS * 1000 and n["state"] >= 0.9 * SECONDS * 500
    for topic, hz in (("/plot/legs", PLOT_HZ), ("/plot/pose", PLOT_HZ), ("/plot/model", PLOT_HZ),
                      ("/tf", VIEW_HZ), ("/plot/state", VIEW_HZ)):
        assert abs(facts["counts"][topic] - SECONDS * hz) <= 1, topic
    assert facts["counts"]["/scene"] == facts["counts"]["/tf"] == facts["counts"]["/plot/elements"]
    assert facts["max_element_N"] > 1.0                # the segment carries load (its own preload at least)
    assert res["channels"] == facts["counts"]
    # the values are the recording's: one status message, field by field
    from mcap.reader import make_reader
    st = rec.stream("status")[-1]
    with open(out, "rb") as f:
        last = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/plot/wrench"])][-1]
    assert last["t_sample"] == st.t_sample
    assert [last["measured"][k] for k in ("Fx", "Fy", "Fz", "Mx", "My", "Mz")] == list(st["measured"])
    assert [last["target"][k] for k in ("Fx", "Fy", "Fz", "Mx", "My", "Mz")] == list(st["target"])


def test_scene_ligaments_are_the_models_lengths(lockstep_recording):
    """The ligament lines of the scene join the insertion points at the recorded pose: their
    lengths are the model's own (pinocchio kinematics of the disc joint)."""
    pytest.importorskip("mcap_protobuf")
    from spinehil.hil.foxglove_view import Scene
    rec = read_recording(lockstep_recording, KEY)
    pose = rec.stream("pose")[-1]["pose"]
    sc = Scene("virtual")
    up = sc.scene(pose, None, sc.elements(pose), 0)
    drawn = {e.id[len("ligament_"):]: e for e in _decode(up).entities if e.id.startswith("ligament_")}
    ev = sc.seg.evaluate(sc.seg.q_from_pose(*sc.relative(pose)))
    R56, p56 = sc.seg.pose_from_q(ev.q)
    for name, L in zip(sc.seg.lig_names, ev.ligament_length):
        g = next(x for x in sc.seg.params.ligaments if x.name == name)
        assert np.linalg.norm(R56 @ g.p_K5 + p56 - g.p_K6) == pytest.approx(L, rel=1e-9)
        assert drawn[name].frame_id == "K6"
        # the drawn line, encoded and decoded by foxglove's own message classes, has the model's length
        a, b = drawn[name].lines[0].points
        assert np.linalg.norm([a.x - b.x, a.y - b.y, a.z - b.z]) == pytest.approx(L, rel=1e-9)


def _decode(msg):
    from types import SimpleNamespace

    from mcap_protobuf.decoder import DecoderFactory
    s = type(msg).get_schema()
    return DecoderFactory().decoder_for("protobuf", SimpleNamespace(id=1, name=s.name, encoding=s.encoding,
                                                                     data=bytes(s.data)))(bytes(msg.encode()))


@pytest.mark.parametrize("mode", ["implant", "wrench"])
def test_scene_of_the_other_modes(mode):
    """Implant mode: the implant in the disc's place, no disc; wrench mode: no segment (no model
    runs), only the platform, its legs and their frames."""
    pytest.importorskip("mcap_protobuf")
    from platform_ctrl.geometry import load_platform
    from spinehil.hil.foxglove_view import Scene
    sc = Scene(mode, implant="elastomeric" if mode == "implant" else None)
    pose = np.r_[load_platform().p_EE0, 0.0, 0.0, 0.0]
    ids = {e.id for e in _decode(sc.scene(pose, np.full(6, 100.0), sc.elements(pose), 0)).entities}
    frames = {t.child_frame_id for t in _decode(sc.transforms(pose, 0)).transforms}
    legs = {f"leg{i}" for i in range(1, 7)}
    if mode == "implant":
        assert "implant" in ids and "disc" not in ids and {"C5", "C6", "ligament_ALL"} <= ids
        assert frames == {"KP", "TCP", "K6", "K5"} and sc.elements(pose)["disc"]["Fz"] == 0.0   # no disc
    else:
        assert ids == {"base", "platform"} | legs and frames == {"KP", "TCP", "K6"} and sc.elements(pose) is None


def test_quaternion_of_a_rotation_matrix():
    from scipy.spatial.transform import Rotation

    from spinehil.hil.foxglove_view import quaternion
    for i in range(200):
        R = Rotation.random(random_state=i)
        q, ref = np.array(quaternion(R.as_matrix())), R.as_quat()
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12
    for R in (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        q = np.array(quaternion(R))                  # the half turns, where w = 0
        assert np.allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)


def test_export_refuses_unauthenticated_data_and_leaves_no_file(tmp_path):
    from spinehil.hil.foxglove_view import export, main
    path = tmp_path / "rig.mcap"
    c = Codec(b"", source="rig")
    with Recorder(path, {"mode": "wrench"}) as rec:
        for i in range(5):
            # 10 ms apart: each one a sample of /plot/legs (100 Hz in the file)
            rec.write(keys()["sensors"], c.encode("sensors", i, i * 0.01, {"Q": np.full(6, 10.0), "p": np.full(6, 2e5),
                                                                         "s": np.zeros(6), "saturated": np.zeros(18)}))
    with pytest.raises(InputError, match="unauthenticated"):
        export(path, tmp_path / "fox.mcap")
    assert not (tmp_path / "fox.mcap").exists()
    assert main(["export", str(path), str(tmp_path / "fox.mcap")]) == 2 and not (tmp_path / "fox.mcap").exists()
    res = export(path, tmp_path / "fox.mcap", allow_unauthenticated=True)
    assert res["channels"] == {"/plot/legs": 5} and not res["authenticated"]
    from mcap.reader import make_reader
    with open(tmp_path / "fox.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["spinehil.authentication"]["authenticated"] == "false"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _watch_live(port: int, seconds: float, publish=None) -> dict:
    """A Foxglove WebSocket client: subscribes to every channel advertised and collects, per
    topic, the schema and the messages (JSON decoded) that come within ``seconds`` of the first
    one (120 s at most; ``publish()`` is called in between)."""
    import websockets
    deadline = time.monotonic() + 180.0
    while True:                      # the server comes up after the process's imports (slow under load)
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    seen: dict = {"info": None, "channels": {}, "messages": {}}
    try:
        await _collect(ws, seen, seconds, publish)
    finally:
        await ws.close()
    return seen


async def _collect(ws, seen: dict, seconds: float, publish) -> None:
    import websockets
    t_end = time.monotonic() + 120.0
    while time.monotonic() < t_end:
        if publish is not None:
            publish()
        try:
            m = await asyncio.wait_for(ws.recv(), 0.005)
        except TimeoutError:
            continue
        except (websockets.ConnectionClosed, ConnectionError):
            break                                     # the server stopped (the run is over)
        if isinstance(m, str):
            d = json.loads(m)
            if d["op"] == "serverInfo":
                seen["info"] = d
            elif d["op"] == "advertise":
                for ch in d["channels"]:
                    seen["channels"][ch["id"]] = ch
                    await ws.send(json.dumps({"op": "subscribe",
                                              "subscriptions": [{"id": ch["id"], "channelId": ch["id"]}]}))
        elif m[0] == 1:                               # message data: op, subscription id, time, payload
            if not seen["messages"]:
                t_end = min(t_end, time.monotonic() + seconds)
            ch = seen["channels"][int.from_bytes(m[1:5], "little")]
            body = json.loads(m[13:]) if ch["encoding"] == "json" else bytes(m[13:])
            seen["messages"].setdefault(ch["topic"], []).append(body)


def test_live_view_serves_verified_messages_over_the_foxglove_websocket(tmp_path):
    """The live process (as `spinehil run --live` starts it) verifies what it receives with the
    run key and serves the standard channels: a websocket client sees them advertised with
    Foxglove's schemas and gets the published values; forged messages are not shown."""
    pytest.importorskip("websockets")
    from spinehil.hil.transport import session
    run_id = new_run_id()
    (tmp_path / "run.key").write_bytes(KEY)
    zport, wport = _free_port(), _free_port()
    live = subprocess.Popen([sys.executable, "-m", "spinehil.hil.foxglove_view", "live", "--key-file",
                             str(tmp_path / "run.key"), "--run-id", run_id.hex(), "--listen",
                             f"tcp/127.0.0.1:{zport}", "--port", str(wport), "--rate", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    k = keys()
    ctrl, forger = Codec(KEY, run_id, "controller"), Codec(b"not the run key", run_id, "controller")
    n = {"i": 0}
    target = np.array([1.0, -2.0, 30.0, 0.1, -0.2, 0.3])
    try:
        with session(None, [f"tcp/127.0.0.1:{zport}"], key=KEY) as s:
            pubs = {x: s.declare_publisher(k[x]) for x in ("pose", "status")}

            def publish():
                n["i"] += 1
                i = n["i"]
                pubs["pose"].put(ctrl.encode("pose", i, i * 1e-3, {"pose": [0, 0, 0.69, 0, 0.01, 0], "twist": np.zeros(6)}))
                pubs["status"].put(ctrl.encode("status", i, i * 1e-3, {
                    "target": target, "measured": target + 0.5, "Q_target": np.zeros(6), "loop_dt": [1e-3],
                    "latency": [1e-4], "target_age": [1e-3], "fault": [0]}))
                # a forgery of another sequence number with a wrong tag: counted, never shown
                pubs["status"].put(forger.encode("status", 10**6 + i, i * 1e-3, {
                    "target": np.full(6, 999.0), "measured": np.full(6, 999.0), "Q_target": np.zeros(6),
                    "loop_dt": [1e-3], "latency": [1e-4], "target_age": [1e-3], "fault": [0]}))
                time.sleep(0.002)
            seen = asyncio.run(_watch_live(wport, 4.0, publish))
    finally:
        live.terminate()
        log = live.communicate(timeout=120)[0]
    assert live.returncode == 0, log[-2000:]
    report = json.loads(log.strip().splitlines()[-1])
    topics = {ch["topic"]: (ch["schemaName"], ch["encoding"]) for ch in seen["channels"].values()}
    assert topics["/tf"] == ("foxglove.FrameTransforms", "protobuf")
    assert topics["/scene"] == ("foxglove.SceneUpdate", "protobuf")
    assert topics["/plot/wrench"] == ("spinehil.plot.Wrench", "json")
    assert {"/plot/pose", "/plot/timing", "/plot/elements"} <= set(topics)
    wr = seen["messages"]["/plot/wrench"]
    assert wr and all(m["target"]["Fz"] == 30.0 and m["measured"]["Fz"] == 30.5 for m in wr)   # no forgery shown
    assert report["rejected"] > 0 and "bad run token" in " ".join(report["reasons"])
    assert seen["messages"]["/tf"] and seen["messages"]["/scene"]
    # about the live rate (20 Hz), not every one of the messages published (one each 2 ms or more)
    assert len(wr) < 0.5 * n["i"]


def test_recording_tail_reads_what_the_recorder_flushed_while_it_writes(tmp_path):
    """The live view's source in a run: each message flushed so far, once, the half-written end
    left for the next poll; an older recording in the folder is not taken."""
    from spinehil.hil.foxglove_view import COMPANION, RecordingTail
    old = tmp_path / "sim_old.mcap"
    with Recorder(old, {}) as rec:
        rec.write(keys()["sensors"], b"an older run")
    import os
    os.utime(old, (time.time() - 60, time.time() - 60))
    (tmp_path / COMPANION).write_bytes(b"")              # a previous run's Foxglove copy: not a recording
    tail = RecordingTail(tmp_path)
    assert tail.poll() == []
    c = Codec(KEY, source="rig")
    sent = []
    with Recorder(tmp_path / "sim_new.mcap", {}, key=KEY, flush_interval=0.01) as rec:
        for i in range(30):
            data = c.encode("sensors", i, i * 1e-3, {"Q": np.full(6, float(i)), "p": np.full(6, 2e5),
                                                    "s": np.zeros(6), "saturated": np.zeros(18)})
            rec.write(keys()["sensors"], data)
            sent.append(data)
            if i in (9, 19):
                rec.flush()
                got = [d for _, d in tail.poll()]
                assert got == sent[i - 9:i + 1] if i == 19 else got == sent[:10]
        tail_before_close = [d for _, d in tail.poll()]    # nothing new flushed since i = 19, or part of it
    rest = [d for _, d in tail.poll()]
    assert sent[20:] == tail_before_close + rest and tail.complete and tail.poll() == []
    # the file growing a few bytes at a time (a write cut anywhere): never a message twice or torn
    whole = (tmp_path / "sim_new.mcap").read_bytes()
    grow = tmp_path / "grow.mcap"
    grow.write_bytes(b"")
    tail, got = RecordingTail(grow), []
    for end in range(0, len(whole) + 997, 997):
        grow.write_bytes(whole[:end])
        got += [d for _, d in tail.poll()]
        assert got == sent[:len(got)]
    assert got == sent and tail.complete


@pytest.mark.slow
def test_spinehil_run_live_over_zenoh_and_the_companion_file(tmp_path):
    """A whole run over Zenoh with the live view on (reading the recording as it is written): the
    run ends done (the live view is no process of the run), a websocket client sees the run's
    channels while it runs, and the launcher's post-run step writes run_foxglove.mcap, which the
    standard readers decode."""
    pytest.importorskip("websockets")
    pytest.importorskip("mcap_protobuf")
    import threading

    from spinehil.hil.launcher import run_hil
    port = _free_port()
    seen = {}

    def watch():
        seen.update(asyncio.run(_watch_live(port, 25.0)))
    th = threading.Thread(target=watch, daemon=True)
    th.start()
    res = run_hil("demo", tmp_path / "run", progress=False, deadline_ms=100.0, live_port=port)
    th.join(timeout=60)
    assert res["live"]["url"] == f"ws://127.0.0.1:{port}" and res["live"]["rejected"] == 0, res["live"]
    if res["outcome"] != "done":
        # over Zenoh on this shared 2-core machine the demo run ends safe without the live view too (loop
        # p50 2.1 to 4.4 ms, 52 to 85 % of the periods over 2 ms; at load 1-2 on 2026-12-17 it ended safe at
        # 0.2-7 s): the run's outcome, not the view's; a run that ends at once leaves the view nothing to show
        pytest.xfail(f"the run ended safe: {res['reasons']}")
    assert res["live"]["accepted"] > 0, res["live"]
    topics = {ch["topic"] for ch in seen.get("channels", {}).values()}
    assert {"/tf", "/scene", "/plot/wrench", "/plot/legs", "/plot/state", "/plot/elements"} <= topics, seen
    facts = _check(res["foxglove"])
    assert facts["entities"] == sorted(ENTITIES) and facts["frames"] == ["K0", "K5", "K6", "KP", "TCP"]
    # every channel, /plot/state first, is served: the view creates them all before its server
    # starts (one added while the client subscribed was, now and then, unknown to the server)
    assert "/plot/state" in seen["messages"], sorted(seen["messages"])
    assert any(m["state_name"] == "running" for m in seen["messages"]["/plot/state"])


def test_run_and_demo_pass_the_live_port_to_the_launcher(tmp_path, monkeypatch, capsys):
    import spinehil.hil.launcher
    from spinehil import cli
    calls = []

    def fake(protocol, out, **kw):
        calls.append(kw)
        return {"wall_s": 0.0, "processes": {}, "outcome": "done", "reasons": []}
    monkeypatch.setattr(spinehil.hil.launcher, "run_hil", fake)
    assert cli.main(["run", "demo", "--out", str(tmp_path / "a")]) == 0 and calls[-1]["live_port"] is None
    assert cli.main(["run", "demo", "--live", "--out", str(tmp_path / "b")]) == 0 and calls[-1]["live_port"] == 8765
    assert "ws://localhost:8765" in capsys.readouterr().out
    assert cli.main(["demo", "--live", "--live-port", "9001", "--out", str(tmp_path / "c")]) == 0
    assert calls[-1]["live_port"] == 9001
    assert cli.main(["run", "demo", "--live", "--live-port", "70000", "--out", str(tmp_path / "d")]) == 2
    assert "--live-port 70000" in capsys.readouterr().err and len(calls) == 3

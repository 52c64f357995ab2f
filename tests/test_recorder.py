"""Run recordings (spinehil.hil.recorder): MCAP round trip, metadata, crash safety under
SIGKILL, tolerant reading of cut-off files, CSV export, authentication on reading (keyless
reads are unauthenticated and the exports refuse them; forged messages are dropped), the
recorder's lag record, its heartbeat, the Zenoh recorder process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from spinehil.core.channels import read_csv
from spinehil.core.errors import InputError
from spinehil.hil.messages import HEARTBEAT_S, PUBLISHERS, Codec, Inbox, keys
from spinehil.hil.recorder import (ENCODING, QUEUE_SAMPLES, SCHEMA_ENCODING, Heartbeat, Recorder, RecorderSink, export_csv,
                                   export_foxglove, heartbeat_codec, heartbeat_key, layout_schema, read_recording)

KEY = b"run-key-of-the-test"
RUN = bytes.fromhex("0123456789abcdef")
OTHER_RUN = bytes.fromhex("fedcba9876543210")
K = keys("sim")
REPO = Path(__file__).resolve().parents[1]


def enc(c: Codec, kind: str, *args, **kw) -> bytes:
    """``c.encode`` as the process that publishes ``kind`` (wire format 3 checks the source)."""
    return c.for_source(PUBLISHERS[kind][0]).encode(kind, *args, **kw)


def sensors(c: Codec, i: int, t: float | None = None, t_send_ns: int | None = -1, Q=None) -> bytes:
    """Sensor sample ``i``; ``t_send_ns`` -1: a fixed send time 1 s + i ns, None: now."""
    t = i * 1e-3 if t is None else t
    t_send_ns = 1_000_000_000 + i if t_send_ns == -1 else t_send_ns
    return enc(c, "sensors", i, t, {"Q": 10.0 * i + np.arange(6), "p": 2e5 + 1e3 * np.arange(6) + i,
                                      "s": 1e-3 * np.arange(6) - 1e-6 * i, "saturated": np.zeros(18),
                                      **({} if Q is None else {"Q": np.full(6, float(Q))})},
                    t_send_ns=t_send_ns)


def run_streams(c: Codec, n: int) -> list[tuple[str, bytes, int]]:
    """n samples of a lockstep-like run: sensors k, then pose, status and valves computed from it."""
    out = []
    for i in range(n):
        t = i * 1e-3
        out.append((K["sensors"], sensors(c, i, t), 10 * i))
        out.append((K["pose"], enc(c, "pose", i, t, {"pose": [1e-3 * i, 2e-3, -3e-3, 0.01, -0.02, 0.03 * i],
                                                        "twist": np.zeros(6)}), 10 * i + 1))
        out.append((K["status"], enc(c, "status", i, t, {
            "target": np.arange(6.0) + i, "measured": np.arange(6.0) - i, "Q_target": np.full(6, 100.0 + i),
            "loop_dt": [1e-3], "latency": [2e-4], "target_age": [1e-3], "fault": [0.0]}), 10 * i + 2))
        out.append((K["valves"], enc(c, "valves", i, t, {"u": np.full(6, 0.5 * i)}), 10 * i + 3))
    return out


META = {"protocol": "flexion_2Nm", "mode": "virtual", "model": "de_jager_1996", "rig": "sim",
        "loop_dt [s]": 0.001}


def test_round_trip_metadata_and_schemas(tmp_path):
    c = Codec(KEY)
    path = tmp_path / "run.mcap"
    msgs = run_streams(c, 300)
    with Recorder(path, META, key=KEY) as rec:
        for topic, payload, t in msgs:
            rec.write(topic, payload, t)
    r = read_recording(path, KEY)
    assert r.complete and r.damage is None and r.skipped == {}
    assert r.n_messages == len(msgs)
    for topic in (K["sensors"], K["pose"], K["status"], K["valves"]):
        sent = [c.decode(p) for tp, p, _ in msgs if tp == topic]
        got = r.messages[topic]
        assert [m.seq for m in got] == [m.seq for m in sent]
        for a, b in zip(got, sent):
            assert a.kind == b.kind and a.t_sample == b.t_sample and a.t_send_ns == b.t_send_ns
            assert all(np.array_equal(a[f], b[f]) for f in b.fields)
        assert r.log_time_ns[topic] == [t for tp, _, t in msgs if tp == topic]
        assert r.topics[topic]["encoding"] == ENCODING
    run = r.metadata["spinehil.run"]
    for k in ("protocol", "mode", "model", "rig"):
        assert run[k] == META[k]
    assert float(run["loop_dt [s]"]) == 1e-3
    assert run["start_time"] and int(run["start_time_ns"]) > 0 and run["authenticated"] == "true"
    assert KEY.decode() not in json.dumps(r.metadata)            # a fingerprint, never the key
    assert r.metadata["spinehil.units"]["sensors.p"] == "Pa"
    assert r.metadata["spinehil.units"]["status.loop_dt"] == "s"
    end = r.metadata["spinehil.end"]
    assert end["closed"] == "clean" and int(end["messages"]) == len(msgs)
    assert float(end["max_flush_delay [s]"]) >= 0
    # the standard reader (indexed, via the summary) sees the same messages, times and schemas
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(msgs)
        schemas = {s.name: s for s in summary.schemas.values()}
        assert {s.encoding for s in schemas.values()} == {SCHEMA_ENCODING}
        lay = json.loads(schemas["spinehil.sensors"].data)
        assert lay == layout_schema(1)
        assert [(f["name"], f["count"], f["unit"]) for f in lay["body"]][:3] == \
            [("Q", 6, "N"), ("p", 6, "Pa"), ("s", 6, "m")]
        assert lay["size"] == len(msgs[0][1]) and lay["byte_order"] == "little"
        got = [(ch.topic, m.log_time, m.publish_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert got[0] == (K["sensors"], 0, 1_000_000_000, msgs[0][1])
    assert len(got) == len(msgs)


def test_bad_messages_are_recorded_and_skipped_on_read(tmp_path):
    good, intruder = Codec(KEY), Codec(b"someone else")
    path = tmp_path / "run.mcap"
    with Recorder(path, {"rig": "sim"}, key=KEY) as rec:
        rec.write(K["sensors"], sensors(good, 0))
        rec.write(K["sensors"], sensors(intruder, 1))
        rec.write(K["sensors"], b"not a message")
        rec.write(K["sensors"], sensors(good, 2))
        assert rec.bad[K["sensors"]] == 2
    r = read_recording(path, KEY)
    assert [m.seq for m in r.messages[K["sensors"]]] == [0, 2]
    assert r.skipped == {K["sensors"]: 2} and sum(r.reasons.values()) == 2
    with pytest.raises(InputError, match="not this run's key"):
        read_recording(path, b"wrong key")


def test_a_keyed_message_on_another_streams_key_is_recorded_and_skipped_on_read(tmp_path):
    """A process of the run (the key) that publishes a heartbeat on the supervisor's state key:
    the recording keeps its bytes, the reader skips it with the reason, so what reads the
    state topic sees state messages only (spinehil bench faults once stopped on one)."""
    c = Codec(KEY)
    sup = c.for_source("supervisor")
    path = tmp_path / "run.mcap"
    with Recorder(path, {"rig": "sim"}, key=KEY) as rec:
        rec.write(K["state"], sup.encode("state", 0, 0.0, {"state": [2.0], "mode": [0.0], "t_protocol": [0.0],
                                                           "load": np.zeros(6)}))
        rec.write(K["state"], sup.encode("heartbeat", 0, 0.0, {"period": [0.02]}))
        rec.write(K["heartbeat"] + "/supervisor", sup.encode("heartbeat", 1, 0.0, {"period": [0.02]}))
        assert rec.count == 3
    r = read_recording(path, KEY)
    assert [m.kind for m in r.messages[K["state"]]] == ["state"]
    assert [m.kind for m in r.messages[K["heartbeat"] + "/supervisor"]] == ["heartbeat"]
    assert r.skipped == {K["state"]: 1} and r.reasons == {"a heartbeat message on the state key": 1}


def test_recorder_refuses_overwrite_and_bad_interval(tmp_path):
    path = tmp_path / "run.mcap"
    Recorder(path, {}).close()
    with pytest.raises(InputError, match="exists"):
        Recorder(path, {})
    with pytest.raises(InputError, match="100 ms"):
        Recorder(tmp_path / "other.mcap", {}, flush_interval=0.5)


def test_sink_maps_stream_names_and_flushes_on_time(tmp_path):
    c = Codec()
    rec = Recorder(tmp_path / "run.mcap", {"rig": "sim"}, flush_interval=0.02)
    sink = RecorderSink(rec, rig="sim")
    sink.on_message("sensors", sensors(c, 0), 5)
    sink.on_message(K["valves"], enc(c, "valves", 0, 0.0, {"u": np.zeros(6)}), 6)
    assert rec.flushed == 0 and not sink.flush_if_due()
    time.sleep(0.03)
    assert sink.flush_if_due() and rec.flushed == 2
    # flushed data is readable while the recorder is still open (no footer yet)
    r = read_recording(rec.path)
    assert not r.complete and "no footer" in r.damage
    assert len(r.messages[K["sensors"]]) == 1 and len(r.messages[K["valves"]]) == 1
    # as a tap of the lockstep bus: (stream, payload, run time [s])
    sink("pose", enc(c, "pose", 0, 0.002, {"pose": np.zeros(6), "twist": np.zeros(6)}), 0.002)
    sink.close()
    r = read_recording(rec.path)
    assert r.complete
    assert r.log_time_ns[K["pose"]] == [int(rec.metadata["start_time_ns"]) + 2_000_000]


def test_cut_off_file_reads_a_prefix_at_every_length(tmp_path):
    """What a kill leaves (no footer, a record cut anywhere): every prefix of the file reads
    without error and yields a prefix of the messages, more with every complete chunk."""
    c = Codec()
    path = tmp_path / "run.mcap"
    rec = Recorder(path, {"rig": "sim"})
    boundaries = []
    for i in range(120):
        rec.write(K["sensors"], sensors(c, i))
        if i % 15 == 14:
            rec.flush()
            boundaries.append((path.stat().st_size, i + 1))
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    rng = np.random.default_rng(0)
    sizes = sorted({*(b + d for b, _ in boundaries for d in (-1, 0, 1)), *rng.integers(9, len(data), 150).tolist()})
    last = 0
    for size in sizes:
        cut.write_bytes(data[:size])
        r = read_recording(cut)
        seqs = [m.seq for m in r.messages.get(K["sensors"], [])]
        assert seqs == list(range(len(seqs))), size
        assert len(seqs) >= last
        last = len(seqs)
        expected = max([n for b, n in boundaries if b <= size], default=0)
        if size < len(data) - 1:
            assert not r.complete
        assert len(seqs) >= expected, (size, expected)
    assert read_recording(path).complete


def test_garbage_files_give_errors_naming_the_file(tmp_path):
    for name, data in [("empty.mcap", b""), ("text.mcap", b"t [s],p1 [bar]\n0,1\n"),
                       ("junk.mcap", b"\x89MCAP0\r\n\x05" + bytes(range(200)))]:
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(InputError, match=name):
            read_recording(p)
    with pytest.raises(InputError, match="missing.mcap"):
        read_recording(tmp_path / "missing.mcap")


def test_corrupt_chunk_stops_reading_there(tmp_path):
    c = Codec()
    path = tmp_path / "run.mcap"
    rec = Recorder(path, {"rig": "sim"}, compression="none")
    for i in range(10):
        rec.write(K["sensors"], sensors(c, i))
    rec.flush()
    size = path.stat().st_size
    for i in range(10, 20):
        rec.write(K["sensors"], sensors(c, i))
    rec.close()
    data = bytearray(path.read_bytes())
    data[size + 200] ^= 0xFF          # inside the second chunk's data: its CRC fails
    path.write_bytes(bytes(data))
    r = read_recording(path)
    assert [m.seq for m in r.messages[K["sensors"]]] == list(range(10))
    assert not r.complete and "corrupt chunk" in r.damage and r.trailing_bytes > 0


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from spinehil.hil.messages import Codec, keys
    from spinehil.hil.recorder import Recorder
    c = Codec(b"k", source="rig")
    rec = Recorder(sys.argv[1], {"rig": "sim", "protocol": "kill test"}, key=b"k", flush_interval=0.05)
    print("start", flush=True)
    i, flushes = 0, rec.flushes
    while True:
        rec.write("spinehil/sim/sensors", c.encode("sensors", i, i * 1e-3, {"Q": np.full(6, i),
                  "p": np.zeros(6), "s": np.zeros(6), "saturated": np.zeros(18)}))
        i += 1
        if rec.flushes != flushes:
            flushes = rec.flushes
            print(rec.flushed, time.monotonic(), flush=True)
        time.sleep(0.0002)
""")


def test_sigkill_loses_nothing_up_to_the_last_flush(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                             cwd=REPO)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(child.stdout), daemon=True)
    assert child.stdout.readline().strip() == "start"
    reader.start()
    time.sleep(0.5)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=10)
    reader.join(timeout=10)
    flushed = [(int(a), float(b)) for a, b in (ln.split() for ln in lines)]
    assert len(flushed) >= 5
    gaps = np.diff([t for _, t in flushed])
    print(f"flush gaps [ms]: median {np.median(gaps) * 1e3:.1f}, max {gaps.max() * 1e3:.1f}")
    assert 0.045 <= np.median(gaps) <= 0.08   # every 50 ms (the max depends on the machine's load)
    must = flushed[-1][0]
    r = read_recording(path, b"k")
    got = r.messages["spinehil/sim/sensors"]
    assert not r.complete
    assert len(got) >= must > 0
    assert [m.seq for m in got] == list(range(len(got)))
    assert all(m["Q"][0] == m.seq for m in got)
    assert r.metadata["spinehil.run"]["protocol"] == "kill test"


def test_csv_export_round_trip(tmp_path):
    c = Codec(KEY)
    path = tmp_path / "run.mcap"
    n = 50
    with Recorder(path, META, key=KEY) as rec:
        for topic, payload, t in run_streams(c, n):
            rec.write(topic, payload, t)
    out = export_csv(path, tmp_path / "run.csv", KEY)
    ch = read_csv(tmp_path / "run.csv")
    # row k is sensor sample k; u is the command sent from sample k-1 (applied during the interval)
    assert out["rows"] == n - 1 and out["dropped_leading"] == 1 and len(ch) == n - 1
    i = np.arange(1, n)
    assert np.allclose(ch["t"], i * 1e-3)
    assert np.allclose(ch["u1"], 0.5 * (i - 1)) and np.allclose(ch["u6"], 0.5 * (i - 1))
    for j in range(6):
        assert np.allclose(ch[f"p{j + 1}"], 2e5 + 1e3 * j + i, rtol=1e-9)
        assert np.allclose(ch[f"s{j + 1}"], 1e-3 * j - 1e-6 * i, rtol=1e-8, atol=1e-15)
        assert np.allclose(ch[f"Q{j + 1}"], 10.0 * i + j)
    assert ch.units["p1"] == "bar" and ch.units["s1"] == "mm" and ch.units["phix"] == "deg"
    assert np.allclose(ch["x"], 1e-3 * i) and np.allclose(ch["z"], -3e-3)
    assert np.allclose(ch["phiz"], 0.03 * i) and np.allclose(ch["phiy"], -0.02)
    for j, name in enumerate(["Fx", "Fy", "Fz", "Mx", "My", "Mz"]):
        assert np.allclose(ch[name], j - i)
    d = read_csv(out["desired"])
    assert out["desired"].endswith("run_desired.csv")
    assert np.allclose(d["t"], ch["t"]) and np.allclose(d["Mz"], 5 + i) and np.allclose(d["Q3"], 100.0 + i)
    assert out["loop_dt [s]"]["max"] == pytest.approx(1e-3)
    # the replay rig reads the export
    from spinehil.hil.nodes import ReplayRigNode
    rig = ReplayRigNode(tmp_path / "run.csv", Codec())
    assert rig.Q.shape == (n - 1, 6)


def test_csv_export_of_rig_only_recording_and_foxglove_copy(tmp_path):
    c = Codec()
    path = tmp_path / "rig.mcap"
    with Recorder(path, {}) as rec:
        for i in range(5):
            rec.write(K["sensors"], sensors(c, i))
    # a run without a run key: its data are unauthenticated, exported only when told so
    with pytest.raises(InputError, match="unauthenticated"):
        export_csv(path, tmp_path / "rig.csv")
    assert not (tmp_path / "rig.csv").exists()
    out = export_csv(path, tmp_path / "rig.csv", allow_unauthenticated=True)
    assert out["desired"] is None and out["columns"][0] == "t [s]" and len(out["columns"]) == 19
    assert len(read_csv(tmp_path / "rig.csv")) == 5 and not out["authenticated"]
    with pytest.raises(InputError, match="no decodable sensor samples"):
        export_csv(path, tmp_path / "x.csv", b"a key the run did not use")
    with pytest.raises(InputError, match="unauthenticated"):
        export_foxglove(path, tmp_path / "fox.mcap")
    fox = export_foxglove(path, tmp_path / "fox.mcap", allow_unauthenticated=True)
    assert fox["messages"] == 5 and not fox["authenticated"]
    from mcap.reader import make_reader
    with open(tmp_path / "fox.mcap", "rb") as f:
        items = list(make_reader(f).iter_messages())
        f.seek(0)
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["spinehil.authentication"]["authenticated"] == "false"
    sch, chan, msg = items[0]
    assert chan.topic == "/spinehil/sim/sensors" and chan.message_encoding == "json"
    assert sch.encoding == "jsonschema"
    body = json.loads(msg.data)
    assert body["seq"] == 0 and body["p"][1] == pytest.approx(2e5 + 1e3)


# ------------------------------------------------------------------ the Zenoh process

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("how", ["sigterm", "sigkill"])
def test_recorder_process_over_zenoh(tmp_path, how):
    zenoh = pytest.importorskip("zenoh")
    port = _free_port()
    out = tmp_path / "rec.mcap"
    (tmp_path / "key").write_bytes(KEY)
    proc = subprocess.Popen([sys.executable, "-m", "spinehil.hil.recorder", "--rig", "zt", "--out", str(out),
                             "--key-file", str(tmp_path / "key"), "--run-id", RUN.hex(), "--connect", "--listen",
                             f"tcp/127.0.0.1:{port}", "--meta", "protocol=zenoh test"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert proc.stdout.readline().startswith("recording"), proc.stderr.read()
        from spinehil.hil.transport import zenoh_config
        conf = zenoh_config(None, [f"tcp/127.0.0.1:{port}"], "peer", KEY)     # a member of the run
        c = Codec(KEY, RUN)
        zk = keys("zt")
        with zenoh.open(conf) as s:
            beats = s.declare_subscriber(heartbeat_key("zt"), zenoh.handlers.FifoChannel(100_000))
            pubs = {k: s.declare_publisher(zk[k], congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in ("sensors", "valves")}
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in pubs.values()):
                assert time.monotonic() < deadline, "the recorder never subscribed"
                time.sleep(0.01)
            t_first = time.time()
            pubs["sensors"].put(sensors(Codec(KEY, OTHER_RUN), 0, t_send_ns=None))   # another run's: counted
            for i in range(200):
                pubs["sensors"].put(sensors(c, i, t_send_ns=None))
                pubs["valves"].put(enc(c, "valves", i, i * 1e-3, {"u": np.full(6, float(i))}))
            time.sleep(0.4)          # > flush interval: everything sent is on disk
            os.kill(proc.pid, signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
            proc.wait(timeout=10)
            span = time.time() - t_first
            inbox = Inbox(Codec(KEY, RUN))
            got_beats = [m for b in iter(beats.try_recv, None)
                         if (m := inbox.take(bytes(b.payload), "heartbeat")) is not None]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    r = read_recording(out, KEY)
    assert r.complete == (how == "sigterm")
    assert r.run_id == RUN.hex() and r.metadata["spinehil.run"]["run_id"] == RUN.hex()
    assert [m.seq for m in r.messages[zk["sensors"]]] == list(range(200))
    assert r.skipped == {zk["sensors"]: 1} and r.reasons == {"another run's id": 1}
    assert [m["u"][0] for m in r.messages[zk["valves"]]] == [float(i) for i in range(200)]
    assert r.metadata["spinehil.run"]["rig"] == "zt" and r.metadata["spinehil.run"]["protocol"] == "zenoh test"
    # the heartbeat: authenticated with the run's key and id, every HEARTBEAT_S while it ran (at least
    # a tenth of that over the test: the machine may be loaded), and in the recording itself
    print(f"{len(got_beats)} heartbeats in {span:.2f} s; lag {r.lag}")
    assert inbox.rejected == 0 and len(got_beats) >= 0.1 * 0.4 / HEARTBEAT_S
    assert all(m.source == "recorder" and m["period"][0] == HEARTBEAT_S for m in got_beats)
    assert [m.kind for m in r.messages[heartbeat_key("zt")]] == ["heartbeat"] * len(r.messages[heartbeat_key("zt")])
    if how == "sigterm":
        assert proc.returncode == 0 and r.metadata["spinehil.end"]["closed"] == "clean"
        assert json.loads(r.metadata["spinehil.end"]["bad_reasons"]) == {"another run's id": 1}
        lag = r.lag            # every authentic message measured; on one host 0 <= lag <= the test's span
        assert lag["messages_measured"] == r.n_messages and lag["queue_bound"] == QUEUE_SAMPLES
        assert 0 <= lag["min_lag [s]"] <= lag["max_lag [s]"] <= span and 0 <= lag["behind [s]"] <= span
        assert lag["missing"] == 0 and lag["max_backlog"] >= 1
    lt = np.array(r.log_time_ns[zk["sensors"]])
    assert np.all(np.diff(lt) >= 0) and abs(lt[0] / 1e9 - time.time()) < 60


def test_repair_makes_a_killed_recording_complete_for_standard_readers(tmp_path):
    c = Codec(KEY)
    path = tmp_path / "run.mcap"
    rec = Recorder(path, META, key=KEY)
    msgs = run_streams(c, 40)
    for topic, payload, t in msgs:
        rec.write(topic, payload, t)
    rec.flush()
    size = path.stat().st_size
    rec.write(K["sensors"], sensors(c, 40))
    rec.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:size + 20])        # killed in the middle of a chunk
    from mcap.reader import make_reader
    from spinehil.hil.recorder import main
    assert main(["repair", str(cut), str(tmp_path / "fixed.mcap")]) == 0
    with open(tmp_path / "fixed.mcap", "rb") as f:
        reader = make_reader(f)
        got = [(ch.topic, m.data, m.log_time) for _, ch, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert got == msgs
    assert meta["spinehil.run"]["protocol"] == META["protocol"]
    assert "cut off" in meta["spinehil.repair"]["damage"]
    r = read_recording(tmp_path / "fixed.mcap", KEY)
    assert r.complete and r.n_messages == len(msgs)
    assert main(["info", str(cut)]) == 0
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2


# ------------------------------------------------------------------ authentication on reading

def _run_with_forgeries(path: Path, n: int = 40, forged: int = 10) -> None:
    """A recording of run RUN (key KEY) with ``forged`` sensor samples of an intruder who knows
    the run id but not the key (valid header, wrong tag; Q = 900 N, the same sample times as
    real samples and received after them, so that a reader that kept them would export them),
    and one genuine-key message of another run."""
    c, intruder = Codec(KEY, RUN), Codec(b"not the run key", RUN)
    with Recorder(path, META, key=KEY, run_id=RUN) as rec:
        for topic, payload, t in run_streams(c, n):
            rec.write(topic, payload, t)
        for i in range(forged):
            rec.write(K["sensors"], sensors(intruder, n + i, t=(n - forged + i) * 1e-3, Q=900.0), 10 * (n + i))
        rec.write(K["sensors"], sensors(Codec(KEY, OTHER_RUN), 0, t=(n - 1) * 1e-3, Q=900.0), 10 * (n + forged))
        assert rec.bad == {K["sensors"]: forged + 1}
        assert rec.bad_reasons == {"bad tag (not signed with the run key)": forged, "another run's id": 1}


def test_keyless_read_is_unauthenticated_and_the_exports_refuse_it(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    _run_with_forgeries(path)
    r = read_recording(path)
    assert not r.authenticated and r.run_id == RUN.hex()
    sens = r.messages[K["sensors"]]
    assert len(sens) == 50                   # keyless: the forgeries decode too (the other run's is dropped) ...
    assert r.skipped == {K["sensors"]: 1} and r.reasons == {"another run's id": 1}
    assert r.n_messages and not any(m.authenticated for ms in r.messages.values() for m in ms)   # ... all marked
    with pytest.raises(InputError, match=r"run\.mcap.*unauthenticated.*--key-file.*--allow-unauthenticated"):
        export_csv(path, tmp_path / "run.csv")
    assert not (tmp_path / "run.csv").exists() and not (tmp_path / "run_desired.csv").exists()
    with pytest.raises(InputError, match="unauthenticated"):
        export_foxglove(path, tmp_path / "fox.mcap")
    # explicitly accepted: exported, and both files say so in a comment line (read_csv skips it)
    out = export_csv(path, tmp_path / "run.csv", allow_unauthenticated=True)
    assert out["authenticated"] is False
    for f in (tmp_path / "run.csv", tmp_path / "run_desired.csv"):
        assert f.read_text().startswith("# UNAUTHENTICATED: exported from ")
    assert read_csv(tmp_path / "run.csv")["Q1"].max() == 900.0     # what the flag lets through
    # the command line: refused without the flag (exit 2, the reason on stderr), written with it
    from spinehil.hil.recorder import main
    assert main(["csv", str(path), str(tmp_path / "cli.csv")]) == 2
    assert "--allow-unauthenticated" in capsys.readouterr().err and not (tmp_path / "cli.csv").exists()
    assert main(["csv", str(path), str(tmp_path / "cli.csv"), "--allow-unauthenticated"]) == 0
    assert (tmp_path / "cli.csv").read_text().startswith("# UNAUTHENTICATED")
    capsys.readouterr()
    assert main(["info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["authenticated"] is False and "without the run key" in info["authentication"]


def test_forged_messages_are_dropped_and_counted_with_the_key(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    _run_with_forgeries(path, n=40, forged=10)
    r = read_recording(path, KEY)
    assert r.authenticated and r.run_id == RUN.hex() and r.run_ids == {RUN.hex(): 160}
    assert [m.seq for m in r.messages[K["sensors"]]] == list(range(40))
    assert all(m.authenticated for ms in r.messages.values() for m in ms)
    assert r.skipped == {K["sensors"]: 11}
    assert r.reasons == {"bad tag (not signed with the run key)": 10, "another run's id": 1}
    out = export_csv(path, tmp_path / "run.csv", KEY)
    assert out["authenticated"] and out["reasons"] == r.reasons
    ch = read_csv(tmp_path / "run.csv")
    assert not (tmp_path / "run.csv").read_text().startswith("#")
    assert ch["Q1"].max() == pytest.approx(10.0 * 39) and not np.any(ch["Q1"] == 900.0)
    # the run id is checked: a caller's run id that is not the recording's is refused
    with pytest.raises(InputError, match="not this recording's"):
        read_recording(path, KEY, OTHER_RUN)
    from spinehil.hil.recorder import main
    (tmp_path / "key").write_bytes(KEY)
    assert main(["info", str(path), "--key-file", str(tmp_path / "key")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["authenticated"] is True and info["run_id"] == RUN.hex() and info["skipped"] == {K["sensors"]: 11}


def test_recording_without_run_id_checks_tags_and_refuses_a_mix_of_runs(tmp_path):
    """A recorder started without --run-id records every run's messages and says run_id
    unknown; a reader with the key checks each tag, and an export of two runs' data needs
    the run id to pick one."""
    path = tmp_path / "run.mcap"
    with Recorder(path, META, key=KEY) as rec:
        for topic, payload, t in run_streams(Codec(KEY, RUN), 20):
            rec.write(topic, payload, t)
        for i in range(5):
            rec.write(K["sensors"], sensors(Codec(KEY, OTHER_RUN), i, t=(20 + i) * 1e-3), 1000 + i)
    r = read_recording(path, KEY)
    assert r.run["run_id"] == "unknown" and r.run_id is None
    assert r.run_ids == {RUN.hex(): 80, OTHER_RUN.hex(): 5} and r.skipped == {}
    assert json.loads(r.metadata["spinehil.end"]["run_ids"]) == {RUN.hex(): 80, OTHER_RUN.hex(): 5}
    with pytest.raises(InputError, match="2 runs.*--run-id"):
        export_csv(path, tmp_path / "run.csv", KEY)
    out = export_csv(path, tmp_path / "run.csv", KEY, run_id=RUN)
    assert out["rows"] == 19 and out["skipped"] == {K["sensors"]: 5} and out["reasons"] == {"another run's id": 5}


def test_residual_reader_refuses_an_unauthenticated_recording(tmp_path, capsys):
    from spinehil.cli import main as cli_main
    from spinehil.residual.data import RecordingKey, load
    path = tmp_path / "run.mcap"
    _run_with_forgeries(path)
    with pytest.raises(InputError, match=r"run\.mcap.*unauthenticated.*--key-file.*--allow-unauthenticated"):
        load(path)
    with pytest.raises(InputError, match="does not exist"):
        load(path, tmp_path / "no.key")
    ch = load(path, allow_unauthenticated=True)
    assert "UNAUTHENTICATED" in ch.source and str(path) in ch.source and ch["Q1"].max() == 900.0
    assert "UNAUTHENTICATED" in load(path, RecordingKey(None, allow_unauthenticated=True)).source
    (tmp_path / "run.key").write_bytes(KEY)                        # the key beside it: authenticated
    ch = load(path)
    assert ch.source == str(path) and not np.any(ch["Q1"] == 900.0)
    # the CLI: without the flag the analysis refuses the data; with it they pass that gate (and
    # fail the next one here: 40 samples are too short for an analysis)
    (tmp_path / "run.key").unlink()
    assert cli_main(["residual", str(path), "--model", "actuator", "--quiet"]) == 2
    assert "--allow-unauthenticated" in capsys.readouterr().err
    assert cli_main(["residual", str(path), "--model", "actuator", "--quiet", "--allow-unauthenticated"]) == 2
    err = capsys.readouterr().err
    assert "UNAUTHENTICATED" in err and "too short" in err


# ------------------------------------------------------------------ lag and heartbeat

def test_lag_summary_is_in_the_metadata(tmp_path):
    """Messages sent 1 ms apart, received 1 ms after sending, except ten received 300 ms late
    (a stall) and five never received (a seq gap): the summary says how far behind the
    recorder fell, for how long, and what is missing; a forged message does not move it."""
    c, intruder = Codec(KEY, RUN), Codec(b"intruder", RUN)
    path = tmp_path / "run.mcap"
    t0 = 1_700_000_000_000_000_000
    rec = Recorder(path, META, key=KEY, run_id=RUN, lag_period=3600.0)
    for i in range(100):
        if 70 <= i < 75:
            continue                           # lost before the recorder
        send = t0 + i * 1_000_000
        lag_ns = 300_000_000 if 50 <= i < 60 else 1_000_000
        rec.write(K["sensors"], sensors(c, i, t_send_ns=send), send + lag_ns)
    rec.write(K["sensors"], sensors(intruder, 200, t_send_ns=t0 - 10**10), t0 + 10**9)   # 11 s "lag", forged
    rec.lag.drained(30, empty=False)
    rec.lag.drained(20, empty=True)
    rec.lag.drained(5, empty=True)
    assert rec.flush_if_due(time.monotonic() + 3600.0)      # an hour on: the periodic record is due
    killed = read_recording(path, KEY)         # what a kill now would leave: the periodic record
    assert not killed.complete and killed.lag["max_lag [s]"] == pytest.approx(0.3)
    rec.close()
    r = read_recording(path, KEY)
    for lag in (r.lag, json.loads(r.metadata["spinehil.end"]["recorder_lag"])):
        assert lag["messages_measured"] == 95
        assert lag["max_lag [s]"] == pytest.approx(0.3) and lag["min_lag [s]"] == pytest.approx(1e-3)
        # behind the 50 ms flush interval: the union of [send + 50 ms, receive] of the late ten,
        # from sample 50's send + 50 ms to sample 59's receive: 359 - 100 = 259 ms
        assert lag["threshold [s]"] == 0.05 and lag["behind [s]"] == pytest.approx(0.259)
        assert lag["missing"] == 5 and lag["missing_by_topic"] == {K["sensors"]: 5}
        assert lag["max_backlog"] == 50
    assert r.lag_history[-1]["final"] is True and r.lag_history[0]["final"] is False
    assert r.lag_history[0]["period_max_lag [s]"] == pytest.approx(0.3)
    assert r.lag_history[-1]["period_max_lag [s]"] is None      # nothing since the periodic record
    assert r.skipped == {K["sensors"]: 1}
    # info prints it
    from spinehil.hil.recorder import main
    (tmp_path / "key").write_bytes(KEY)
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["info", str(path), "--key-file", str(tmp_path / "key")]) == 0
    assert json.loads(buf.getvalue())["recorder_lag"]["behind [s]"] == pytest.approx(0.259)


def test_lockstep_tap_does_not_measure_lag(tmp_path):
    """A lockstep run's log_time is run time, not a receive time: no lag figures from it."""
    rec = Recorder(tmp_path / "run.mcap", {"rig": "sim"})
    sink = RecorderSink(rec)
    for i in range(5):
        sink("sensors", sensors(Codec(), i), i * 1e-3)
    sink.close()
    lag = read_recording(tmp_path / "run.mcap").lag
    assert lag["messages_measured"] == 0 and lag["max_lag [s]"] is None


def test_heartbeat_is_authenticated_and_periodic():
    hb = Heartbeat(heartbeat_codec(KEY, RUN), now=100.0)
    assert heartbeat_key("sim") == "spinehil/sim/heartbeat/recorder" == K["heartbeat"] + "/recorder"
    inbox = Inbox(Codec(KEY, RUN))            # as the supervisor takes it
    got = []
    now = 100.0
    while now < 100.0 + 10 * HEARTBEAT_S - 1e-9:
        if hb.due(now):
            m = inbox.take(hb.beat(now), "heartbeat")
            assert m is not None, inbox.last_error
            got.append(m)
        now += 1e-4
    assert len(got) == 10                      # every HEARTBEAT_S over ten of them
    assert [m.seq for m in got] == list(range(10))
    assert all(m.kind == "heartbeat" and m.source == "recorder" and m.run_id == RUN and m.authenticated
               and m["period"][0] == HEARTBEAT_S for m in got)
    assert np.allclose(np.diff([m.t_sample for m in got]), HEARTBEAT_S, atol=1.1e-4)
    # another run's supervisor, or one without the key, rejects it
    for codec in (Codec(KEY, OTHER_RUN), Codec(b"other key", RUN)):
        assert Inbox(codec).take(hb.beat(now), "heartbeat") is None
    # after a stall the beats go on from now, without a burst of late ones
    hb.beat(now + 1.0)
    assert not hb.due(now + 1.0) and hb.due(now + 1.0 + HEARTBEAT_S)
    with pytest.raises(InputError, match="source recorder"):
        Heartbeat(Codec(KEY, RUN, "rig"))
    assert heartbeat_codec(None, None).key == b"" and heartbeat_codec(None, None).run_id == bytes(8)


PUBLISHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    import zenoh
    from spinehil.hil.messages import Codec
    from spinehil.hil.transport import session
    c = Codec(sys.argv[2].encode(), bytes.fromhex(sys.argv[3]), "rig")
    with session(connect=[sys.argv[1]], key=sys.argv[2].encode()) as s:
        p = s.declare_publisher("spinehil/st/sensors", congestion_control=zenoh.CongestionControl.DROP)
        t_give_up = time.monotonic() + 60.0
        while not p.matching_status.matching:
            if time.monotonic() > t_give_up:
                sys.exit("no recorder matched the publisher within 60 s")
            time.sleep(0.01)
        print("go", flush=True)
        t0 = time.monotonic()
        for i in range(int(sys.argv[4])):          # 1 kHz on an absolute schedule
            while time.monotonic() < t0 + i * 1e-3:
                time.sleep(2e-4)
            p.put(c.encode("sensors", i, i * 1e-3, {"Q": np.zeros(6), "p": np.zeros(6), "s": np.zeros(6),
                                                      "saturated": np.zeros(18)}))
        time.sleep(0.3)
""")


FLOODER = PUBLISHER.replace(
    "    time.sleep(0.3)\n",
    "        for _ in range(8):                     # and 8 kHz of forged valve commands\n"
    "            v.put(forged)\n"
    "    time.sleep(0.3)\n").replace(
    "    t_give_up =",
    "    v = s.declare_publisher('spinehil/st/valves', congestion_control=zenoh.CongestionControl.DROP)\n"
    "    forged = bytearray(c.encode('valves', 0, 0.0, {'u': np.zeros(6)}))\n"
    "    forged[-1] ^= 1                              # a wrong tag: recorded, then counted as forged\n"
    "    forged = bytes(forged)\n"
    "    t_give_up =")


def _record_through_a_stall(out, script, n, queue, stall_s):
    """Record ``script`` (a publisher of n 1 kHz sensor samples, PUBLISHER or FLOODER) with a
    recorder of ``queue`` samples per stream whose Python loop gets no CPU for ``stall_s`` [s]
    (this thread holds the interpreter) 0.3 s after the publisher starts; the recording."""
    from spinehil.hil.recorder import record
    port = _free_port()
    stop = threading.Event()
    rec = threading.Thread(target=record, args=("st", out, KEY), daemon=True,
                           kwargs=dict(listen=[f"tcp/127.0.0.1:{port}"], connect=[], stop=stop.is_set, queue=queue,
                                       run_id=RUN))
    rec.start()
    pub = subprocess.Popen([sys.executable, "-c", script, f"tcp/127.0.0.1:{port}", KEY.decode(), RUN.hex(),
                            str(n)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert pub.stdout.readline().strip() == "go"
        time.sleep(0.3)
        interval = sys.getswitchinterval()
        sys.setswitchinterval(5.0)           # keep the interpreter in this thread: the recorder stalls
        try:
            t_stall = time.monotonic()
            while time.monotonic() - t_stall < stall_s:
                pass
        finally:
            sys.setswitchinterval(interval)
        assert pub.wait(timeout=60) == 0
    finally:
        if pub.poll() is None:
            pub.kill()
        stop.set()
        rec.join(timeout=30)
    return read_recording(out, KEY)


def test_a_flood_on_one_stream_does_not_push_another_out_of_the_recording(tmp_path):
    """Each stream queues on its own: while the recorder's loop gets no CPU for 0.3 s, 8 kHz of
    forged valve commands overflow the valves' queue of 500, but the 1 kHz sensors' 300 samples
    wait in theirs and every one is recorded (with one queue for all, the flood pushed them out)."""
    pytest.importorskip("zenoh")
    n = 1500
    r = _record_through_a_stall(tmp_path / "flood.mcap", FLOODER, n, queue=500, stall_s=0.3)
    assert [m.seq for m in r.messages["spinehil/st/sensors"]] == list(range(n))
    forged = r.skipped.get("spinehil/st/valves", 0)
    assert 0 < forged < 8 * n                # counted as bad, and the flood lost some of its own


def test_recorder_stays_a_bounded_queue_behind_when_it_stalls(tmp_path):
    """The recorder's Python loop gets no CPU for 1 s (this thread holds the interpreter) while a
    1 kHz stream goes on: with a queue of 50 samples it takes the newest 50 when it resumes, so
    it never falls the second behind (max lag well under the stall), and the recording counts
    exactly the samples it lost and says how long its loop stalled."""
    pytest.importorskip("zenoh")
    n = 2000
    r = _record_through_a_stall(tmp_path / "stall.mcap", PUBLISHER, n, queue=50, stall_s=1.0)
    seqs = [m.seq for m in r.messages["spinehil/st/sensors"]]
    lag = r.lag
    assert seqs == sorted(set(seqs)) and seqs[-1] == n - 1
    assert lag["queue_bound"] == 50 and lag["max_loop_gap [s]"] >= 1.0
    assert lag["missing_by_topic"].get("spinehil/st/sensors", 0) == n - len(seqs) - seqs[0] > 0
    assert lag["max_lag [s]"] < 0.5          # an unbounded queue: >= the 1 s stall

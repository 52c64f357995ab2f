"""Run recordings (spinehil.hil.recorder): MCAP round trip, metadata, crash safety under
SIGKILL, tolerant reading of cut-off files, CSV export, the Zenoh recorder process."""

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
from spinehil.hil.messages import Codec, keys
from spinehil.hil.recorder import (ENCODING, SCHEMA_ENCODING, Recorder, RecorderSink, export_csv, export_foxglove,
                               layout_schema, read_recording)

KEY = b"run-key-of-the-test"
K = keys("sim")
REPO = Path(__file__).resolve().parents[1]


def sensors(c: Codec, i: int, t: float | None = None) -> bytes:
    t = i * 1e-3 if t is None else t
    return c.encode("sensors", i, t, {"Q": 10.0 * i + np.arange(6), "p": 2e5 + 1e3 * np.arange(6) + i,
                                      "s": 1e-3 * np.arange(6) - 1e-6 * i, "saturated": np.zeros(18)},
                    t_send_ns=1_000_000_000 + i)


def run_streams(c: Codec, n: int) -> list[tuple[str, bytes, int]]:
    """n samples of a lockstep-like run: sensors k, then pose, status and valves computed from it."""
    out = []
    for i in range(n):
        t = i * 1e-3
        out.append((K["sensors"], sensors(c, i, t), 10 * i))
        out.append((K["pose"], c.encode("pose", i, t, {"pose": [1e-3 * i, 2e-3, -3e-3, 0.01, -0.02, 0.03 * i],
                                                        "twist": np.zeros(6)}), 10 * i + 1))
        out.append((K["status"], c.encode("status", i, t, {
            "target": np.arange(6.0) + i, "measured": np.arange(6.0) - i, "Q_target": np.full(6, 100.0 + i),
            "loop_dt": [1e-3], "latency": [2e-4], "target_age": [1e-3], "fault": [0.0]}), 10 * i + 2))
        out.append((K["valves"], c.encode("valves", i, t, {"u": np.full(6, 0.5 * i)}), 10 * i + 3))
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
    assert r.metadata["spinehil.core.units"]["sensors.p"] == "Pa"
    assert r.metadata["spinehil.core.units"]["status.loop_dt"] == "s"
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
        assert [(f["name"], f["count"], f["unit"]) for f in lay["body"]["fields"]][:3] == \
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
    sink.on_message(K["valves"], c.encode("valves", 0, 0.0, {"u": np.zeros(6)}), 6)
    assert rec.flushed == 0 and not sink.flush_if_due()
    time.sleep(0.03)
    assert sink.flush_if_due() and rec.flushed == 2
    # flushed data is readable while the recorder is still open (no footer yet)
    r = read_recording(rec.path)
    assert not r.complete and "no footer" in r.damage
    assert len(r.messages[K["sensors"]]) == 1 and len(r.messages[K["valves"]]) == 1
    # as a tap of the lockstep bus: (stream, payload, run time [s])
    sink("pose", c.encode("pose", 0, 0.002, {"pose": np.zeros(6), "twist": np.zeros(6)}), 0.002)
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
    c = Codec(b"k")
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
    out = export_csv(path, tmp_path / "rig.csv")
    assert out["desired"] is None and out["columns"][0] == "t [s]" and len(out["columns"]) == 19
    assert len(read_csv(tmp_path / "rig.csv")) == 5
    with pytest.raises(InputError, match="no decodable sensor samples"):
        export_csv(path, tmp_path / "x.csv", b"a key the run did not use")
    fox = export_foxglove(path, tmp_path / "fox.mcap")
    assert fox["messages"] == 5
    from mcap.reader import make_reader
    with open(tmp_path / "fox.mcap", "rb") as f:
        items = list(make_reader(f).iter_messages())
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
                             "--key-file", str(tmp_path / "key"), "--connect", "--listen",
                             f"tcp/127.0.0.1:{port}", "--meta", "protocol=zenoh test"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert proc.stdout.readline().startswith("recording"), proc.stderr.read()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c = Codec(KEY)
        zk = keys("zt")
        with zenoh.open(conf) as s:
            pubs = {k: s.declare_publisher(zk[k], congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in ("sensors", "valves")}
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in pubs.values()):
                assert time.monotonic() < deadline, "the recorder never subscribed"
                time.sleep(0.01)
            for i in range(200):
                pubs["sensors"].put(sensors(c, i))
                pubs["valves"].put(c.encode("valves", i, i * 1e-3, {"u": np.full(6, float(i))}))
            time.sleep(0.4)          # > flush interval: everything sent is on disk
            os.kill(proc.pid, signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
            proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    r = read_recording(out, KEY)
    assert r.complete == (how == "sigterm")
    assert [m.seq for m in r.messages[zk["sensors"]]] == list(range(200))
    assert [m["u"][0] for m in r.messages[zk["valves"]]] == [float(i) for i in range(200)]
    assert r.metadata["spinehil.run"]["rig"] == "zt" and r.metadata["spinehil.run"]["protocol"] == "zenoh test"
    if how == "sigterm":
        assert proc.returncode == 0 and r.metadata["spinehil.end"]["closed"] == "clean"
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

"""Run recordings: every stream of a run in one crash-safe MCAP file (docs/recording.md).

One recording per run. Each Zenoh key expression the recorder sees is an MCAP
channel (topic = the key, e.g. ``spinehil/sim/sensors``) whose messages are the
payloads exactly as published (:mod:`spinehil.hil.messages`, message encoding
:data:`ENCODING`); each message type has a schema whose data is a JSON
description of its binary layout (:func:`layout_schema`). ``log_time`` is the
receive time [ns], ``publish_time`` the sender's ``t_send_ns`` [ns] and
``sequence`` its ``seq``. Run metadata (protocol, mode, model, rig, git commit,
start time, loop dt, units table) are MCAP metadata records.

Crash safety: messages go into a chunk that is closed, written and flushed to
the operating system at least every ``flush_interval`` (0.05 s) of wall time,
so a SIGKILL loses at most what arrived since the last flush. A killed
recorder leaves no footer and perhaps half a chunk at the end;
:func:`read_recording` reads such a file record by record and stops at the
first incomplete record. :meth:`Recorder.close` writes the summary and footer.

Not thread-safe: one thread writes (the standalone process drains a queue
filled by the Zenoh callback).

Command line::

    python -m spinehil.hil.recorder --rig sim --out DIR [--key-file PATH]   # record until SIGTERM/SIGINT
    python -m spinehil.hil.recorder info FILE [--key-file PATH]
    python -m spinehil.hil.recorder csv FILE OUT.csv [--key-file PATH]      # + OUT_desired.csv
    python -m spinehil.hil.recorder foxglove FILE OUT.mcap [--key-file PATH] # JSON copy for Foxglove
    python -m spinehil.hil.recorder repair FILE OUT.mcap    # complete copy of a killed recording
"""

from __future__ import annotations

import argparse
import collections
import datetime as _dt
import hashlib
import hmac
import io
import json
import os
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from spinehil.core.errors import InputError, SpinehilError
from spinehil.core.files import write_atomic
from spinehil.hil.messages import HEADER, LAYOUTS, MAGIC, TAG_LEN, VERSION, Codec, Message, body_size, keys

ENCODING = "spinehil-v1"                  # MCAP message encoding: spinehil.hil.messages, version 1
SCHEMA_ENCODING = "spinehil-layout-json"  # MCAP schema encoding: JSON description of a layout
PROFILE = "spinehil"
FLUSH_INTERVAL_S = 0.05                   # wall time between flushes (issue: <= 100 ms)
MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_KNOWN_OPCODES = set(range(0x01, 0x10))


# ------------------------------------------------------------------ schemas and metadata

def _units_list(unit: str, n: int) -> list[str]:
    parts = unit.split(",")
    return parts if len(parts) == n else [unit] * n


def layout_schema(tid: int) -> dict:
    """JSON-able description of message type ``tid``'s binary layout (the MCAP schema data)."""
    name, fields = LAYOUTS[tid]
    body, off = [], HEADER.size
    for fname, n, unit in fields:
        body.append({"name": fname, "type": "f64", "count": n, "offset": off, "unit": unit,
                     "units": _units_list(unit, n)})
        off += 8 * n
    return {
        "name": name, "type_id": tid, "version": VERSION, "byte_order": "little",
        "size": HEADER.size + body_size(tid) + TAG_LEN,
        "header": {"size": HEADER.size, "struct": HEADER.format, "fields": [
            {"name": "magic", "type": "char[2]", "offset": 0, "value": MAGIC.decode()},
            {"name": "version", "type": "u8", "offset": 2, "value": VERSION},
            {"name": "type", "type": "u8", "offset": 3, "value": tid},
            {"name": "seq", "type": "u32", "offset": 4, "unit": "1", "doc": "per stream, from 0"},
            {"name": "t_sample", "type": "f64", "offset": 8, "unit": "s", "doc": "run time of the sample"},
            {"name": "t_send_ns", "type": "u64", "offset": 16, "unit": "ns",
             "doc": "sender's wall clock (time.time_ns) when published"},
            {"name": "body_len", "type": "u32", "offset": 24, "unit": "byte", "value": body_size(tid)},
            {"name": "flags", "type": "u32", "offset": 28, "bits": {"0": "safe", "1": "takeover"}},
        ]},
        "body": {"size": body_size(tid), "fields": body, "doc": "f64 fields in SI units"},
        "tag": {"offset": HEADER.size + body_size(tid), "size": TAG_LEN,
                "doc": "HMAC-SHA256(run key, header + body), first 16 bytes; zeros without a run key"},
    }


def units_table() -> dict[str, str]:
    """``"stream.field" -> unit`` of every message field (header times included)."""
    table = {"*.t_sample": "s", "*.t_send_ns": "ns", "*.seq": "1", "*.flags": "1"}
    for name, fields in LAYOUTS.values():
        for fname, _, unit in fields:
            table[f"{name}.{fname}"] = unit
    return table


def git_commit() -> str | None:
    """``git describe --always --dirty --abbrev=40`` of the source tree, else None."""
    try:
        r = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=40"],
                           cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return (r.stdout.strip() or None) if r.returncode == 0 else None


def key_fingerprint(key: bytes) -> str:
    """A public tag of a run key (not the key): first 16 hex digits of SHA-256("spinehil run key" + key)."""
    return hashlib.sha256(b"spinehil run key" + key).hexdigest()[:16] if key else ""


def read_key_file(path: str | Path | None) -> bytes:
    """The run key: the file's bytes without surrounding whitespace (as spinehil.hil.realtime
    reads it); no file -> b"" (no authentication)."""
    if not path:
        return b""
    try:
        return Path(path).read_bytes().strip()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the run key: {exc}") from None


def _as_text(v) -> str:
    return v if isinstance(v, str) else json.dumps(v, allow_nan=False, default=str)


def _header_of(payload: bytes) -> tuple[int, int, int] | None:
    """(type id, seq, t_send_ns) of a payload that starts with a spinehil header, else None."""
    if len(payload) < HEADER.size:
        return None
    magic, ver, tid, seq, _, t_ns, _, _ = HEADER.unpack_from(payload)
    if magic != MAGIC or ver != VERSION:
        return None
    return tid, seq, t_ns


# ------------------------------------------------------------------ writing

class Recorder:
    """Writes one run's streams into an MCAP file at ``path``.

    ``metadata``: run description (protocol, mode, model, rig, loop_dt [s], ...);
    values that are not strings are stored as JSON. The recorder adds
    ``start_time`` (ISO 8601, UTC), ``start_time_ns``, ``git_commit`` (if not
    given and available), ``format``, ``flush_interval [s]`` and ``authenticated``;
    the units table is its own metadata record ``spinehil.core.units``. ``key`` (optional) is only used for a
    fingerprint in the metadata and to count messages whose tag is bad.

    ``flush_interval`` [s, wall time]: the longest time a message stays in
    memory before it is written and flushed to the OS. It is checked on every
    write and by :meth:`flush_if_due`, which the caller must also call when no
    message comes (the bound is ``flush_interval`` plus that polling period).
    ``max_flush_delay`` [s] is the longest time a message actually waited.
    ``fsync``: also ``os.fsync`` on each flush (survives power loss, not only a
    killed process; costs disk latency).
    """

    def __init__(self, path: str | Path, metadata: dict | None = None, *, key: bytes | None = None,
                 flush_interval: float = FLUSH_INTERVAL_S, fsync: bool = False,
                 compression: str = "zstd", overwrite: bool = False):
        from mcap.writer import CompressionType, Writer

        if not 0 < flush_interval <= 0.1:
            raise InputError(f"flush_interval {flush_interval} s: must be in (0, 0.1] s (issue: <= 100 ms)")
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise InputError(f"{self.path}: exists; a recording is never overwritten (pick another name)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise InputError(f"compression {compression!r}: one of {', '.join(comp)}")
        self.flush_interval, self.fsync = flush_interval, fsync
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot create the recording: {exc}") from None
        self._w = Writer(self._file, compression=comp[compression])
        self._w.start(profile=PROFILE, library=f"spinehil-recorder ({self._w_library()})")
        self._schemas: dict[int, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = collections.Counter()
        self.bad: dict[str, int] = collections.Counter()
        self.count = 0            # messages written
        self.flushed = 0          # messages on disk (in the OS) after the last flush
        self.flushes = 0
        self.max_flush_delay = 0.0  # longest wall time a message waited for its flush [s]
        self._pending_since = 0.0   # time.monotonic() of the oldest unflushed message
        self._key = key
        self._closed = False
        now_ns = time.time_ns()
        meta = {k: _as_text(v) for k, v in (metadata or {}).items()}
        meta.setdefault("start_time", _dt.datetime.fromtimestamp(now_ns / 1e9, _dt.timezone.utc).isoformat())
        meta.setdefault("start_time_ns", str(now_ns))
        if "git_commit" not in meta:
            commit = git_commit()
            if commit:
                meta["git_commit"] = commit
        meta.setdefault("format", f"{ENCODING}; schemas {SCHEMA_ENCODING}")
        meta.setdefault("flush_interval [s]", repr(flush_interval))
        meta["authenticated"] = "true" if key else ("unknown" if key is None else "false")
        if key:
            meta["run_key_fingerprint"] = key_fingerprint(key)
        self.metadata = meta
        self._w.add_metadata("spinehil.run", meta)
        self._w.add_metadata("spinehil.core.units", units_table())
        self.flush()

    @staticmethod
    def _w_library() -> str:
        try:
            from importlib.metadata import version
            return f"mcap {version('mcap')}"
        except Exception:   # noqa: BLE001 (informational only)
            return "mcap"

    def _schema(self, tid: int) -> int:
        if tid not in self._schemas:
            self._schemas[tid] = self._w.register_schema(
                name=f"spinehil.{LAYOUTS[tid][0]}", encoding=SCHEMA_ENCODING,
                data=json.dumps(layout_schema(tid), indent=1).encode())
        return self._schemas[tid]

    def _channel(self, topic: str, head) -> int:
        tid = head[0] if head is not None and head[0] in LAYOUTS else None
        sid = self._schema(tid) if tid is not None else 0
        meta = {"stream": LAYOUTS[tid][0] if tid is not None else "", "units": json.dumps(
            {f: u for f, _, u in LAYOUTS[tid][1]}) if tid is not None else ""}
        self._channels[topic] = self._w.register_channel(topic=topic, message_encoding=ENCODING,
                                                         schema_id=sid, metadata=meta)
        return self._channels[topic]

    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one payload as received on ``topic`` at ``log_time_ns`` [ns] (default: now)."""
        if self._closed:
            raise InputError(f"{self.path}: recording is closed")
        payload = bytes(payload)
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        head = _header_of(payload)
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channel(topic, head)
        if head is None:
            seq, t_send = 0, log_time_ns
            self.bad[topic] += 1
        else:
            seq, t_send = head[1], head[2]
            if self._key:
                end = len(payload) - TAG_LEN
                tag = hmac.new(self._key, payload[:end], hashlib.sha256).digest()[:TAG_LEN]
                if end < HEADER.size or not hmac.compare_digest(tag, payload[end:]):
                    self.bad[topic] += 1
        if self.count == self.flushed:
            self._pending_since = time.monotonic()
        self._w.add_message(channel_id=ch, log_time=int(log_time_ns), data=payload,
                            publish_time=int(t_send), sequence=seq)
        self.count += 1
        self.counts[topic] += 1
        self.flush_if_due()

    def add_metadata(self, name: str, data: dict) -> None:
        """Another metadata record (e.g. what the runner learns during the run); flushed at once."""
        self._w.flush()                      # the chunk in progress first: the file stays in time order
        self._w.add_metadata(name, {k: _as_text(v) for k, v in data.items()})
        self.flush()

    def flush(self) -> None:
        """Close the chunk in progress, write it and flush the file to the OS (and fsync if asked)."""
        self._w.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        if self.count != self.flushed:
            self.max_flush_delay = max(self.max_flush_delay, time.monotonic() - self._pending_since)
        self.flushed = self.count
        self.flushes += 1

    def flush_if_due(self, now: float | None = None) -> bool:
        """Flush when the oldest unflushed message waited ``flush_interval``; ``now``:
        time.monotonic() [s] if the caller has it. True when it flushed."""
        if self._closed or self.count == self.flushed:
            return False
        if (time.monotonic() if now is None else now) - self._pending_since >= self.flush_interval:
            self.flush()
            return True
        return False

    def close(self, summary: dict | None = None) -> None:
        """Write a ``spinehil.end`` metadata record, the summary (indexes, statistics) and the footer."""
        if self._closed:
            return
        end_ns = time.time_ns()
        info = {"end_time": _dt.datetime.fromtimestamp(end_ns / 1e9, _dt.timezone.utc).isoformat(),
                "end_time_ns": str(end_ns), "messages": str(self.count),
                "counts": json.dumps(dict(self.counts)), "bad": json.dumps(dict(self.bad)),
                "flushes": str(self.flushes), "max_flush_delay [s]": f"{self.max_flush_delay:.6f}",
                "closed": "clean"}
        info.update({k: _as_text(v) for k, v in (summary or {}).items()})
        self._w.flush()
        self._w.add_metadata("spinehil.end", info)
        self._w.finish()
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close({"closed": f"error: {exc_type.__name__}: {exc}"} if exc_type else None)


class RecorderSink:
    """The recorder as a sink of the HIL runner's messages.

    ``on_message(topic, payload, now_ns)``: ``topic`` is a key expression
    (``spinehil/sim/sensors``) or a stream name of :func:`spinehil.hil.messages.keys`
    (``"sensors"``, ``"wrench"``, ...) of ``rig`` (default: the recording's rig,
    else ``sim``); ``now_ns``: receive time [ns] (default: wall clock now).
    Call ``flush_if_due()`` from the runner's loop at least every 50 ms even
    when no message comes, and ``close()`` at the end.

    Called as ``sink(stream, payload, now_s)`` it is a tap of the lockstep bus
    (:mod:`spinehil.hil.lockstep`, ``bus.taps.append(sink)``): ``log_time`` is then the
    recording's start (wall clock) plus the run time ``now_s`` [s], and it flushes
    when due on every call.
    """

    def __init__(self, recorder: Recorder, rig: str | None = None):
        self.recorder = recorder
        self._keys = keys(rig or recorder.metadata.get("rig") or "sim")
        self._t0_ns = int(recorder.metadata.get("start_time_ns", time.time_ns()))

    def on_message(self, topic: str, payload: bytes, now_ns: int | None = None) -> None:
        self.recorder.write(self._keys.get(topic, topic), payload, now_ns)

    def __call__(self, stream: str, payload: bytes, now_s: float) -> None:
        self.recorder.write(self._keys.get(stream, stream), payload, self._t0_ns + round(now_s * 1e9))

    def flush_if_due(self, now: float | None = None) -> bool:
        return self.recorder.flush_if_due(now)

    def close(self, summary: dict | None = None) -> None:
        self.recorder.close(summary)


# ------------------------------------------------------------------ reading

@dataclass
class Recording:
    """A recording read back. ``messages[topic]``: decoded messages in file order,
    ``log_time_ns[topic]``: their receive times. ``complete``: the footer was read
    (closed cleanly); otherwise ``damage`` says where and why reading stopped and
    ``trailing_bytes`` how many bytes after the last complete record were dropped.
    ``skipped[topic]``: messages that did not decode (bad tag, format), ``reasons``
    counts them by cause."""

    path: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[str, dict] = field(default_factory=dict)
    messages: dict[str, list[Message]] = field(default_factory=dict)
    log_time_ns: dict[str, list[int]] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    reasons: dict[str, int] = field(default_factory=dict)
    complete: bool = False
    damage: str | None = None
    trailing_bytes: int = 0

    @property
    def n_messages(self) -> int:
        return sum(len(v) for v in self.messages.values())

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("spinehil.run", {})

    def rig(self) -> str:
        """The rig: from the run metadata, else from the one ``spinehil/<rig>/sensors`` topic."""
        if self.run.get("rig"):
            return self.run["rig"]
        rigs = {t.split("/")[1] for t in self.topics if t.startswith("spinehil/") and t.count("/") >= 2}
        if len(rigs) == 1:
            return rigs.pop()
        raise InputError(f"{self.path}: no rig in the metadata and topics of {len(rigs)} rigs; give the rig")

    def stream(self, kind: str, rig: str | None = None) -> list[Message]:
        """Messages of one stream (``"sensors"``, ``"status"``, ...) on its key, of its type."""
        topic = keys(rig or self.rig())[kind]
        return [m for m in self.messages.get(topic, []) if m.kind == kind]


class _Scan:
    """Record-by-record reader of an MCAP file that tolerates a missing footer and a
    cut-off last record (what a killed writer leaves)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.complete = False
        self.damage: str | None = None
        self.trailing = 0

    def _records(self, f, size: int) -> Iterator[tuple[int, int, bytes]]:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            what = "empty file" if not magic else f"starts with {magic[:8]!r}, not the MCAP magic"
            raise InputError(f"{self.path}: not an MCAP recording ({what})")
        pos, first = len(MCAP_MAGIC), True
        while True:
            head = f.read(_RECORD_HEAD.size)
            if not head:
                self.damage = f"no footer: the file ends after byte {pos} (recorder killed or still running)"
                return
            if len(head) < _RECORD_HEAD.size:
                self.damage, self.trailing = f"record header cut off at byte {pos}", len(head)
                return
            op, length = _RECORD_HEAD.unpack(head)
            if first and op != 0x01:
                raise InputError(f"{self.path}: not an MCAP recording (first record has opcode {op:#x}, "
                                 f"not a header)")
            first = False
            left = size - pos - _RECORD_HEAD.size
            if op == 0x00:
                self.damage, self.trailing = f"invalid record (opcode 0) at byte {pos}", left + len(head)
                return
            if length > left:
                self.damage = (f"record at byte {pos} cut off ({length} bytes declared, {left} in the file): "
                               f"the writer stopped mid-record")
                self.trailing = left + len(head)
                return
            yield pos, op, f.read(length)
            pos += _RECORD_HEAD.size + length

    def records(self) -> Iterator:
        """The records (mcap.records objects) up to the footer or the first damage."""
        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Channel, Chunk, Footer, Message as McapMessage, Metadata, Schema
        from mcap.stream_reader import breakup_chunk

        readers = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read, Opcode.METADATA: Metadata.read}
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot read: {exc}") from None
        with f:
            size = os.fstat(f.fileno()).st_size
            for pos, op, body in self._records(f, size):
                try:
                    stream = ReadDataStream(io.BytesIO(body))
                    if op == Opcode.FOOTER:
                        Footer.read(stream)
                        self.complete = True
                        return
                    if op == Opcode.CHUNK:
                        recs = breakup_chunk(Chunk.read(stream), validate_crc=True)
                    elif op == Opcode.MESSAGE:
                        recs = [McapMessage.read(stream, len(body))]
                    elif op in readers:
                        recs = [readers[op](stream)]
                    else:
                        continue   # indexes, statistics, attachments, data end, unknown records
                except Exception as exc:  # noqa: BLE001 (any parse failure of a complete record is damage)
                    name = Opcode(op).name.lower() if op in _KNOWN_OPCODES else f"opcode {op:#x}"
                    self.damage = f"corrupt {name} record at byte {pos}: {type(exc).__name__}: {exc}"
                    self.trailing = size - pos
                    return
                yield from recs


def iter_recording(path: str | Path) -> Iterator[tuple[str, object]]:
    """Low-level tolerant iteration: ``("schema"|"channel"|"metadata"|"message", record)``
    then ``("end", _Scan)`` with ``complete``, ``damage``, ``trailing``."""
    from mcap.records import Channel, Message as McapMessage, Metadata, Schema

    scan = _Scan(path)
    kinds = {Schema: "schema", Channel: "channel", Metadata: "metadata", McapMessage: "message"}
    for rec in scan.records():
        kind = kinds.get(type(rec))
        if kind:
            yield kind, rec
    yield "end", scan


def read_recording(path: str | Path, key: bytes = b"") -> Recording:
    """Read a recording, complete or cut off by a kill, decoding every message with the
    run ``key`` (b"" when authentication is off). InputError naming the file when it is
    not an MCAP recording, or when ``key`` is not the run's key (fingerprint in the metadata)."""
    codec = Codec(key)
    rec = Recording(str(path))
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    skipped: collections.Counter = collections.Counter()
    reasons: collections.Counter = collections.Counter()
    checked_key = False
    for kind, r in iter_recording(path):
        if kind == "schema":
            schemas[r.id] = r.name
        elif kind == "channel":
            channels[r.id] = r.topic
            rec.topics[r.topic] = {"encoding": r.message_encoding, "schema": schemas.get(r.schema_id, ""),
                                   "metadata": dict(r.metadata)}
            rec.messages.setdefault(r.topic, [])
            rec.log_time_ns.setdefault(r.topic, [])
        elif kind == "metadata":
            rec.metadata[r.name] = dict(r.metadata)
        elif kind == "message":
            if not checked_key:
                checked_key = True
                fp = rec.run.get("run_key_fingerprint")
                if fp and key and fp != key_fingerprint(key):
                    raise InputError(f"{path}: the given run key is not this run's key "
                                     f"(fingerprint {key_fingerprint(key)}, recording {fp})")
            topic = channels.get(r.channel_id)
            if topic is None:
                skipped["?"] += 1
                reasons["message on an unknown channel"] += 1
                continue
            try:
                msg = codec.decode(r.data)
            except InputError as exc:
                skipped[topic] += 1
                reasons[str(exc).split(" (")[0][:80]] += 1
                continue
            rec.messages[topic].append(msg)
            rec.log_time_ns[topic].append(r.log_time)
        else:
            rec.complete, rec.damage, rec.trailing_bytes = r.complete, None if r.complete else r.damage, r.trailing
    rec.skipped, rec.reasons = dict(skipped), dict(reasons)
    return rec


def repair(recording_path: str | Path, out_path: str | Path) -> dict:
    """Rewrite a recording cut off by a kill into a complete MCAP file (summary, indexes,
    footer) that every MCAP reader opens: the same schemas, channels, metadata and raw
    messages up to the damage, plus a ``spinehil.repair`` metadata record saying what
    was dropped. Messages are copied as they are (no key needed)."""
    from mcap.writer import Writer

    src = Path(recording_path)
    if Path(out_path).resolve() == src.resolve():
        raise InputError(f"{out_path}: write the repaired copy to another file")
    out = {"messages": 0}

    def w(tmp: str) -> None:
        with open(tmp, "wb") as f:
            wr = Writer(f)
            wr.start(profile=PROFILE, library="spinehil-recorder repair")
            sids: dict[int, int] = {0: 0}
            schemas: dict[int, object] = {}
            cids: dict[int, int] = {}
            for kind, r in iter_recording(src):
                if kind == "schema":
                    schemas[r.id] = r
                elif kind == "channel":
                    if r.schema_id not in sids and r.schema_id in schemas:
                        sc = schemas[r.schema_id]
                        sids[r.schema_id] = wr.register_schema(sc.name, sc.encoding, sc.data)
                    if r.id not in cids:
                        cids[r.id] = wr.register_channel(r.topic, r.message_encoding, sids.get(r.schema_id, 0),
                                                         dict(r.metadata))
                elif kind == "metadata":
                    wr.add_metadata(r.name, dict(r.metadata))
                elif kind == "message":
                    if r.channel_id in cids:
                        wr.add_message(cids[r.channel_id], log_time=r.log_time, data=r.data,
                                       publish_time=r.publish_time, sequence=r.sequence)
                        out["messages"] += 1
                else:
                    out.update(complete=r.complete, damage=r.damage, trailing_bytes=r.trailing)
                    wr.add_metadata("spinehil.repair", {
                        "source": str(src), "source_complete": str(r.complete).lower(),
                        "damage": r.damage or "", "dropped_trailing_bytes": str(r.trailing),
                        "messages": str(out["messages"])})
            wr.finish()
    write_atomic(out_path, w)
    out["out"] = str(out_path)
    return out


# ------------------------------------------------------------------ export

_WRENCH_CH = [("Fx", "N"), ("Fy", "N"), ("Fz", "N"), ("Mx", "Nm"), ("My", "Nm"), ("Mz", "Nm")]


def _series(msgs: list[Message], field_name: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([m.t_sample for m in msgs], dtype=float)
    v = np.array([m[field_name] for m in msgs], dtype=float).reshape(len(msgs), -1)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def _hold(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray, strict: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sample-and-hold of v_src at times t: the latest with t_src <= t (< t when strict; the
    last received of equal times). Returns (values, valid rows)."""
    idx = np.searchsorted(t_src, t, side="left" if strict else "right") - 1
    return v_src[np.clip(idx, 0, None)], idx >= 0


def _write_csv(path: Path, header: list[str], data: np.ndarray, comments: list[str]) -> None:
    def w(tmp: str) -> None:
        with open(tmp, "w", newline="") as f:
            for c in comments:
                f.write(f"# {c}\n")
            f.write(",".join(header) + "\n")
            np.savetxt(f, data, fmt="%.10g", delimiter=",")
    write_atomic(path, w)


def desired_path_of(csv_path: str | Path) -> Path:
    p = Path(csv_path)
    return p.with_name(f"{p.stem}_desired{p.suffix or '.csv'}")


def export_csv(recording_path: str | Path, csv_path: str | Path, key: bytes = b"",
               rig: str | None = None, desired_path: str | Path | None = None) -> dict:
    """Export a recording to channel CSV files (:mod:`spinehil.core.channels` names and units).

    One row per sensor sample, ``t [s]`` = its ``t_sample``. Measured file
    (``csv_path``): ``u1..u6 [V]`` (latest valve command with t_sample < t, i.e.
    the one applied during the sample interval), ``p1..p6 [bar]``, ``s1..s6 [mm]``,
    ``Q1..Q6 [N]``, ``x y z [mm]``, ``phix phiy phiz [deg]`` (pose stream,
    t_sample <= t), ``Fx..Mz [N, Nm]`` (status ``measured``, t_sample <= t).
    Desired file (``desired_path``, default ``<stem>_desired.csv``): ``t [s]``,
    ``Fx..Mz`` = status ``target`` and ``Q1..Q6 [N]`` = status ``Q_target``, same
    rows. A stream absent from the recording drops its columns; leading rows
    before every present stream has a value are dropped. Returns a summary dict.
    """
    rec = read_recording(recording_path, key)
    rig = rig or rec.rig()
    sensors = rec.stream("sensors", rig)
    if not sensors:
        raise InputError(f"{recording_path}: no decodable sensor samples on {keys(rig)['sensors']}"
                         + (f" ({sum(rec.skipped.values())} messages did not decode: wrong run key?)"
                            if rec.skipped else ""))
    t_all = np.array([m.t_sample for m in sensors])
    order = np.argsort(t_all, kind="stable")
    t_sorted = t_all[order]
    keep = np.r_[t_sorted[1:] != t_sorted[:-1], True]   # repeated t_sample: keep the last received
    sel = order[keep]
    t = t_all[sel]
    Q = np.array([sensors[i]["Q"] for i in sel])
    p = np.array([sensors[i]["p"] for i in sel])
    s = np.array([sensors[i]["s"] for i in sel])
    valid = np.ones(len(t), bool)
    cols: list[tuple[list[str], np.ndarray]] = []
    valves, pose, status = rec.stream("valves", rig), rec.stream("pose", rig), rec.stream("status", rig)
    if valves:
        u, ok = _hold(*_series(valves, "u"), t, strict=True)
        cols.append(([f"u{i} [V]" for i in range(1, 7)], u))
        valid &= ok
    cols += [([f"p{i} [bar]" for i in range(1, 7)], p / 1e5), ([f"s{i} [mm]" for i in range(1, 7)], s * 1e3),
             ([f"Q{i} [N]" for i in range(1, 7)], Q)]
    if pose:
        x, ok = _hold(*_series(pose, "pose"), t, strict=False)
        cols.append((["x [mm]", "y [mm]", "z [mm]", "phix [deg]", "phiy [deg]", "phiz [deg]"],
                     np.hstack([x[:, :3] * 1e3, np.degrees(x[:, 3:])])))
        valid &= ok
    desired = []
    if status:
        meas, ok = _hold(*_series(status, "measured"), t, strict=False)
        cols.append(([f"{n} [{u}]" for n, u in _WRENCH_CH], meas))
        valid &= ok
        target, _ = _hold(*_series(status, "target"), t, strict=False)
        q_t, _ = _hold(*_series(status, "Q_target"), t, strict=False)
        desired = [([f"{n} [{u}]" for n, u in _WRENCH_CH], target), ([f"Q{i} [N]" for i in range(1, 7)], q_t)]
        loop_dt = np.array([m["loop_dt"][0] for m in status])
        loop_dt = loop_dt[loop_dt > 0]
    else:
        loop_dt = np.array([])
    first = int(np.argmax(valid)) if valid.any() else len(t)
    if first >= len(t):
        raise InputError(f"{recording_path}: no sensor sample after the first valve/pose/status message")
    header = ["t [s]"] + [n for names, _ in cols for n in names]
    data = np.hstack([t[:, None]] + [v for _, v in cols])[first:]
    src = Path(recording_path).name
    note = [f"spinehil recording export of {src}: one row per sensor sample (t = t_sample)",
            "u = latest valve command sent before t; pose, F, M = status/pose of the sample (measured)"]
    _write_csv(Path(csv_path), header, data, note)
    out = {"measured": str(csv_path), "rows": int(len(data)), "dropped_leading": first,
           "columns": header, "desired": None, "complete": rec.complete, "damage": rec.damage,
           "skipped": rec.skipped}
    if desired:
        dpath = Path(desired_path) if desired_path is not None else desired_path_of(csv_path)
        dheader = ["t [s]"] + [n for names, _ in desired for n in names]
        ddata = np.hstack([t[:, None]] + [v for _, v in desired])[first:]
        _write_csv(dpath, dheader, ddata,
                   [f"spinehil recording export of {src}: desired side, same rows as {Path(csv_path).name}",
                    "F, M = target wrench of the legs at the TCP (status.target); Q = leg force targets"])
        out["desired"], out["desired_columns"] = str(dpath), dheader
    if loop_dt.size:
        out["loop_dt [s]"] = {"mean": float(loop_dt.mean()), "max": float(loop_dt.max()),
                              "p99": float(np.percentile(loop_dt, 99))}
    return out


def _json_schema(tid: int) -> dict:
    name, fields = LAYOUTS[tid]
    props = {"seq": {"type": "integer"}, "t_sample": {"type": "number", "description": "run time [s]"},
             "t_send_ns": {"type": "integer", "description": "sender wall clock [ns]"},
             "flags": {"type": "integer", "description": "bit 0 safe, bit 1 takeover"}}
    for fname, n, unit in fields:
        props[fname] = ({"type": "number", "description": f"[{unit}]"} if n == 1 else
                        {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n,
                         "description": f"[{unit}]"})
    return {"title": f"spinehil.{name}", "type": "object", "properties": props}


def export_foxglove(recording_path: str | Path, out_path: str | Path, key: bytes = b"") -> dict:
    """Copy a recording into an MCAP file of JSON messages (``json``/``jsonschema``) that
    Foxglove and other tools plot without knowing our binary layout. Topics get a leading
    ``/`` (``/spinehil/sim/sensors``); times and metadata are kept."""
    from mcap.writer import Writer

    rec = read_recording(recording_path, key)

    def w(tmp: str) -> None:
        with open(tmp, "wb") as f:
            wr = Writer(f)
            wr.start(profile="", library="spinehil-recorder foxglove export")
            for name, data in rec.metadata.items():
                wr.add_metadata(name, data)
            sids: dict[str, int] = {}
            merged = []
            for topic, msgs in rec.messages.items():
                for m, lt in zip(msgs, rec.log_time_ns[topic]):
                    merged.append((lt, topic, m))
            merged.sort(key=lambda e: e[0])
            chans: dict[tuple[str, str], int] = {}
            for lt, topic, m in merged:
                ck = (topic, m.kind)
                if ck not in chans:
                    tid = next(i for i, (n, _) in LAYOUTS.items() if n == m.kind)
                    if m.kind not in sids:
                        sids[m.kind] = wr.register_schema(f"spinehil.{m.kind}", "jsonschema",
                                                          json.dumps(_json_schema(tid)).encode())
                    chans[ck] = wr.register_channel("/" + topic.lstrip("/"), "json", sids[m.kind])
                body = {"seq": m.seq, "t_sample": m.t_sample, "t_send_ns": m.t_send_ns, "flags": m.flags}
                for fname, v in m.fields.items():
                    body[fname] = float(v[0]) if v.size == 1 else [float(x) for x in v]
                wr.add_message(chans[ck], log_time=lt, data=json.dumps(body).encode(),
                               publish_time=m.t_send_ns, sequence=m.seq)
            wr.finish()
    write_atomic(out_path, w)
    return {"out": str(out_path), "messages": rec.n_messages, "topics": sorted(rec.messages)}


# ------------------------------------------------------------------ process

def recording_path(out: str | Path, rig: str) -> Path:
    """``out`` itself if it ends in .mcap, else ``out/<rig>_<UTC time>.mcap`` (never an existing file)."""
    out = Path(out)
    if out.suffix == ".mcap":
        return out
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path, n = out / f"{rig}_{stamp}.mcap", 1
    while path.exists():
        path, n = out / f"{rig}_{stamp}-{n}.mcap", n + 1
    return path


def record(rig: str, out: str | Path, key: bytes | None = None, connect: list[str] | None = None,
           listen: list[str] | None = None, metadata: dict | None = None,
           flush_interval: float = FLUSH_INTERVAL_S, fsync: bool = False, stop=None,
           queue: int = 1 << 18, zenoh_mode: str = "peer") -> Path:
    """Subscribe to ``spinehil/<rig>/**`` and record until ``stop()`` is true (or SIGTERM/SIGINT
    when run as the process).

    Samples queue in Zenoh's own FIFO (``queue`` samples, no Python in the network
    thread, so a busy interpreter does not stall the transport); the loop drains it
    every millisecond, stamps ``log_time`` when it takes a sample and flushes on time."""
    import zenoh

    path = recording_path(out, rig)
    meta = {"rig": rig, **(metadata or {})}
    from spinehil.hil.realtime import zenoh_config
    with zenoh.open(zenoh_config(listen, connect, zenoh_mode)) as session:
        rec = Recorder(path, meta, key=key, flush_interval=flush_interval, fsync=fsync)
        sub = session.declare_subscriber(f"spinehil/{rig}/**", zenoh.handlers.FifoChannel(queue))
        token = session.liveliness().declare_token(f"{keys(rig)['alive']}/recorder")

        def drain(budget: float) -> None:
            t_end = time.monotonic() + budget
            while (sample := sub.try_recv()) is not None:
                rec.write(str(sample.key_expr), bytes(sample.payload), time.time_ns())
                if rec.count % 64 == 0 and time.monotonic() > t_end:
                    break           # a backlog: let the flush below run on time
        print(f"recording {path}", flush=True)
        try:
            while not (stop and stop()):
                drain(0.25 * flush_interval)
                rec.flush_if_due()
                time.sleep(0.005)      # ~25 samples a drain; the flush stays within flush_interval
        finally:
            drain(float("inf"))
            rec.close()
            sub.undeclare()
            token.undeclare()
    print(f"recorded {rec.count} messages to {path}", flush=True)
    return path


def _parse_meta(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--meta {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m spinehil.hil.recorder", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    r = sub.add_parser("record", help="record spinehil/<rig>/** until SIGTERM/SIGINT (the default)")
    r.add_argument("--rig", default="sim")
    r.add_argument("--out", default="recordings", help="folder (file <rig>_<UTC time>.mcap) or a .mcap path")
    r.add_argument("--key-file", help="run key file (its bytes); recorded as a fingerprint only")
    r.add_argument("--connect", nargs="*", default=["tcp/127.0.0.1:7447"], help="Zenoh endpoints to connect to")
    r.add_argument("--listen", nargs="*", default=[], help="Zenoh endpoints to listen on")
    r.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer",
                   help="peer (default) or client: through the router given by --connect")
    r.add_argument("--meta", action="append", default=[], help="run metadata KEY=VALUE (protocol, mode, model, ...)")
    r.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL_S, help="[s], at most 0.1")
    r.add_argument("--fsync", action="store_true", help="fsync on every flush (power-loss safe)")
    for name, hlp in (("info", "summary of a recording"), ("csv", "export channel CSV files"),
                      ("foxglove", "JSON-encoded MCAP copy for Foxglove"),
                      ("repair", "complete copy (footer, indexes) of a recording cut off by a kill")):
        p = sub.add_parser(name, help=hlp)
        p.add_argument("recording")
        if name != "info":
            p.add_argument("output")
        if name != "repair":
            p.add_argument("--key-file", help="run key file (its bytes) to authenticate the messages")
        if name == "csv":
            p.add_argument("--rig")
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("record", "info", "csv", "foxglove", "repair", "-h", "--help"):
        argv = ["record"] + argv
    args = build_parser().parse_args(argv)
    try:
        key = read_key_file(getattr(args, "key_file", None))
        if args.cmd == "record":
            stop = {"now": False}

            def _stop(signum, frame) -> None:
                stop["now"] = True
            signal.signal(signal.SIGTERM, _stop)
            signal.signal(signal.SIGINT, _stop)
            record(args.rig, args.out, key if args.key_file else None, args.connect, args.listen, _parse_meta(args.meta),
                   args.flush_interval, args.fsync, stop=lambda: stop["now"], zenoh_mode=args.zenoh_mode)
        elif args.cmd == "info":
            rec = read_recording(args.recording, key)
            print(json.dumps({"path": rec.path, "complete": rec.complete, "damage": rec.damage,
                              "trailing_bytes": rec.trailing_bytes, "metadata": rec.metadata,
                              "messages": {t: len(m) for t, m in rec.messages.items()},
                              "skipped": rec.skipped, "reasons": rec.reasons}, indent=2))
        elif args.cmd == "csv":
            print(json.dumps(export_csv(args.recording, args.output, key, rig=args.rig), indent=2))
        elif args.cmd == "repair":
            print(json.dumps(repair(args.recording, args.output), indent=2))
        else:
            print(json.dumps(export_foxglove(args.recording, args.output, key), indent=2))
    except SpinehilError as exc:
        print(f"spinehil.hil.recorder: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

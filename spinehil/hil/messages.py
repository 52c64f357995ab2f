"""Versioned, authenticated binary messages of the HIL processes (docs/interfaces.md is their
spec; :func:`schema` the machine-readable form, shipped as ``spinehil/hil/schema.json``).

Every payload is little-endian:

    header (48 bytes)  magic "SH" (2s) | version u8 | type u8 | source u8 | 3 zero bytes |
                       run id (8 bytes) | seq u32 | flags u32 | t_sample f64 [s] |
                       t_send_ns u64 [ns] | body_len u32 | 4 zero bytes
    body               type-specific, f64 fields in SI units
    tag (16 bytes)     HMAC-SHA256(run key, header + body), first 16 bytes

``source`` names the publishing process (:data:`SOURCES`); only the processes of
:data:`PUBLISHERS` may publish on a stream. ``run id`` is fresh for every run (8 random bytes,
:func:`new_run_id`) and covered by the tag, so that a message of another run fails even under a
reused key. ``seq`` counts per (stream, source, takeover flag) from 0 and never wraps within a run:
a receiver accepts only a ``seq`` above the last it accepted of that series (:class:`Inbox`).
``t_sample`` is run time (the rig's sample clock, seconds since the run started; the supervisor's
own clock on state, heartbeat and its events); ``t_send_ns`` is the sender's wall clock
(``time.time_ns()``) when it published, for latency and deadline checks. ``flags`` bit 0 = the
sender is in its safe state; bit 1 = the sender is a replacement taking over a stream (bumpless
handover); other bits are zero.

A run key authenticates the processes of one run: a publisher without it cannot make a valid tag,
and receivers reject its messages (see :meth:`Codec.decode`). One home for the layouts:
:data:`LAYOUTS`.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
import secrets
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError

MAGIC = b"SH"
VERSION = 3               # 3: run id and source in the header, heartbeat stream (docs/interfaces.md)
HEADER = struct.Struct("<2sBBB3x8sIIdQI4x")
TAG_LEN = 16
RUN_ID_LEN = 8
NO_RUN = bytes(RUN_ID_LEN)
FLAG_SAFE = 1
FLAG_TAKEOVER = 2
SEQ_MAX = 0xFFFFFFFF
# [s] every process's heartbeat period (docs/interfaces.md): the supervisor's 1 s backstop hears
# 50 of them; each message costs its sender and every receiver about 0.1 ms of CPU in zenoh on a
# 2-core machine, so a faster beat only takes the CPU the 1 kHz loops need (docs/hil.md, Stalls)
HEARTBEAT_S = 0.02
# [s] the lab's stream deadline (docs/interfaces.md): a consumer that hears nothing valid on a
# 1 kHz stream for this long goes safe, so the rig holds within 20 ms of the last good sample
# (15 ms + one cycle)
DEADLINE_S = 0.015


def supervisor_watch_s(deadline_s: float) -> float:
    """[s] how long the supervisor waits on what it alone watches, the controller's status and
    the recorder's Zenoh link lease: twice the stream deadline ``deadline_s`` [s], 50 ms at
    least (at the deadline itself both ended runs on this 2-core machine for nothing:
    docs/hil.md, "The recorder's lease")."""
    return max(0.05, 2.0 * deadline_s)


SCHEMA_FILE = Path(__file__).resolve().parent / "schema.json"

# type id -> (name, list of (field, count, unit)) ; every field is f64
LAYOUTS: dict[int, tuple[str, list[tuple[str, int, str]]]] = {
    1: ("sensors", [("Q", 6, "N"), ("p", 6, "Pa"), ("s", 6, "m"), ("saturated", 18, "1")]),
    2: ("valves", [("u", 6, "V")]),
    3: ("pose", [("pose", 6, "m,m,m,rad,rad,rad"), ("twist", 6, "m/s,m/s,m/s,rad/s,rad/s,rad/s")]),
    4: ("wrench", [("wrench", 6, "N,N,N,Nm,Nm,Nm"), ("pose_seq", 1, "1")]),
    5: ("state", [("state", 1, "1"), ("mode", 1, "1"), ("t_protocol", 1, "s"),
                  ("load", 6, "N,N,N,Nm,Nm,Nm")]),
    6: ("status", [("target", 6, "N,N,N,Nm,Nm,Nm"), ("measured", 6, "N,N,N,Nm,Nm,Nm"),
                   ("Q_target", 6, "N"), ("loop_dt", 1, "s"), ("latency", 1, "s"), ("target_age", 1, "s"),
                   ("fault", 1, "1")]),
    7: ("event", [("code", 1, "1"), ("t_event", 1, "s")]),
    8: ("heartbeat", [("period", 1, "s")]),
}
TYPE_OF = {name: tid for tid, (name, _) in LAYOUTS.items()}
SOURCES = {"supervisor": 1, "rig": 2, "controller": 3, "model": 4, "recorder": 5, "tool": 6}
SOURCE_NAME = {v: k for k, v in SOURCES.items()}
_ANY = tuple(SOURCES)
PUBLISHERS: dict[str, tuple[str, ...]] = {
    "sensors": ("rig",), "valves": ("controller",), "pose": ("controller",), "wrench": ("model",),
    "state": ("supervisor",), "status": ("controller",), "event": _ANY, "heartbeat": _ANY,
}
STATES = ("idle", "armed", "running", "hold", "safe", "done")
MODES = ("virtual", "implant", "wrench")
EVENT_CODES = {1: "e-stop", 2: "deadline missed", 3: "process dead", 4: "limit", 5: "bad message",
               6: "clock jump", 7: "takeover", 8: "protocol done", 9: "rig hold"}


def body_size(tid: int) -> int:
    return 8 * sum(n for _, n, _ in LAYOUTS[tid][1])


def _field_offsets(tid: int) -> tuple[list[tuple[str, int, int]], int, object]:
    """(each field's (name, count, index of its first value), the number of values, the body's
    unpacker) of layout ``tid``: what the codec reads per message, computed once."""
    out, i = [], 0
    for name, n, _ in LAYOUTS[tid][1]:
        out.append((name, n, i))
        i += n
    return out, i, struct.Struct(f"<{i}d").unpack_from


_FIELDS = {tid: _field_offsets(tid) for tid in LAYOUTS}
_SIZE = {tid: HEADER.size + body_size(tid) + TAG_LEN for tid in LAYOUTS}


def _hmac_pads(key: bytes) -> tuple:
    """SHA-256 states after the inner and outer pads of ``key`` (RFC 2104; a key longer than the
    64-byte block is hashed first)."""
    k = hashlib.sha256(key).digest() if len(key) > 64 else key
    k = k.ljust(64, b"\0")
    return hashlib.sha256(bytes(b ^ 0x36 for b in k)), hashlib.sha256(bytes(b ^ 0x5C for b in k))


def new_run_id() -> bytes:
    """A fresh run id: 8 random bytes (2^64 values, so two runs never share one)."""
    return secrets.token_bytes(RUN_ID_LEN)


def parse_run_id(text: str) -> bytes:
    """A run id from its 16 hex digits; InputError naming what is wrong otherwise."""
    try:
        rid = bytes.fromhex(text.strip())
    except ValueError:
        raise InputError(f"run id {text!r}: expected {2 * RUN_ID_LEN} hex digits") from None
    if len(rid) != RUN_ID_LEN:
        raise InputError(f"run id {text!r}: expected {2 * RUN_ID_LEN} hex digits, got {2 * len(rid)}")
    return rid


@dataclass
class Message:
    """A decoded message: type name, sequence, sample time [s], send time [ns], flags, fields,
    publishing process, run id, and whether its tag was checked against a run key."""

    kind: str
    seq: int
    t_sample: float
    t_send_ns: int
    flags: int
    fields: dict[str, np.ndarray]
    source: str = "tool"
    run_id: bytes = NO_RUN
    authenticated: bool = True

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


class Codec:
    """Encoder/decoder bound to one run key (bytes; b"" disables authentication), one run id
    (8 bytes) and, for encoding, the publishing process ``source`` (a name of :data:`SOURCES`)."""

    def __init__(self, key: bytes = b"", run_id: bytes = NO_RUN, source: str = "tool"):
        if len(run_id) != RUN_ID_LEN:
            raise InputError(f"run id must be {RUN_ID_LEN} bytes, got {len(run_id)}")
        if source not in SOURCES:
            raise InputError(f"source {source!r}: expected one of {', '.join(SOURCES)}")
        self.key, self.run_id, self.source = key, bytes(run_id), source
        self._pads = _hmac_pads(key) if key else None

    def for_source(self, source: str) -> "Codec":
        """The same key and run id, publishing as ``source``."""
        return Codec(self.key, self.run_id, source)

    def _tag(self, data: bytes) -> bytes:
        """HMAC-SHA256(key, data), its first TAG_LEN bytes (RFC 2104, the key's pads hashed once
        per codec: a third of ``hmac.new``'s cost on every message)."""
        if self._pads is None:
            return b"\0" * TAG_LEN
        inner, outer = self._pads[0].copy(), self._pads[1].copy()
        inner.update(data)
        outer.update(inner.digest())
        return outer.digest()[:TAG_LEN]

    def encode(self, kind: str, seq: int, t_sample: float, values: dict, flags: int = 0,
               t_send_ns: int | None = None) -> bytes:
        """Pack a message; ``values`` maps each field of the layout to its numbers (SI)."""
        tid = TYPE_OF[kind]
        if not 0 <= seq <= SEQ_MAX:
            raise InputError(f"{kind}: seq {seq} outside 0..{SEQ_MAX} (a stream never wraps within a run)")
        fields, n_values, _ = _FIELDS[tid]
        body = np.empty(n_values)
        for name, n, i in fields:
            v = values[name]
            if type(v) is not np.ndarray or v.dtype != np.float64 or v.ndim != 1:
                v = np.asarray(v, dtype=np.float64).reshape(-1)
            if v.shape[0] != n:
                raise InputError(f"{kind}.{name}: expected {n} numbers, got {v.size}")
            body[i:i + n] = v
        body = body.astype("<f8", copy=False).tobytes()
        head = HEADER.pack(MAGIC, VERSION, tid, SOURCES[self.source], self.run_id, seq, flags, float(t_sample),
                           time.time_ns() if t_send_ns is None else t_send_ns, len(body))
        return head + body + self._tag(head + body)

    def decode(self, data: bytes, verify: bool = True) -> Message:
        """Unpack and check a message; InputError naming what is wrong otherwise.

        Checks, cheapest first: length, magic, version, type, source, body length, run id, tag,
        finite values. ``verify=False`` (reading a recording without its key) skips the run id
        and the tag and marks the message unauthenticated."""
        if len(data) < HEADER.size + TAG_LEN:
            raise InputError(f"message too short ({len(data)} bytes)")
        magic, ver, tid, src, run_id, seq, flags, t_s, t_ns, blen = HEADER.unpack_from(data)
        if magic != MAGIC:
            raise InputError(f"bad magic {magic!r}")
        if ver != VERSION:
            raise InputError(f"unsupported version {ver} (this is {VERSION})")
        if tid not in LAYOUTS:
            raise InputError(f"unknown message type {tid}")
        kind = LAYOUTS[tid][0]
        if src not in SOURCE_NAME:
            raise InputError(f"{kind}: unknown source {src}")
        source = SOURCE_NAME[src]
        if source not in PUBLISHERS[kind]:
            raise InputError(f"{kind}: published by {source}, which does not publish this stream "
                             f"({', '.join(PUBLISHERS[kind])} does)")
        if data[5:8] != b"\0\0\0" or data[44:48] != b"\0\0\0\0" or flags & ~(FLAG_SAFE | FLAG_TAKEOVER):
            raise InputError(f"{kind}: reserved header bytes or flag bits not zero")
        size = _SIZE[tid]
        if blen != size - HEADER.size - TAG_LEN or len(data) != size:
            raise InputError(f"{kind}: body length {blen} / total {len(data)} bytes, "
                             f"expected {size - HEADER.size - TAG_LEN} / {size}")
        authenticated = bool(self.key) and verify
        if verify:
            if run_id != self.run_id:
                raise InputError(f"{kind}: a message of another run (run id {run_id.hex()}, this run's "
                                 f"{self.run_id.hex()})")
            end = HEADER.size + blen
            if self.key and not hmac.compare_digest(self._tag(data[:end]), data[end:]):
                raise InputError(f"{kind}: bad run token (not a process of this run)")
        fields_of, n_values, unpack = _FIELDS[tid]
        # finite: a sum of Python floats is nan or inf if a value is; only then (or on an
        # overflow of finite values) the exact test
        if not math.isfinite(sum(unpack(data, HEADER.size))) or not math.isfinite(t_s):
            vals = np.frombuffer(data, "<f8", n_values, HEADER.size)
            if not np.isfinite(vals).all() or not math.isfinite(t_s):
                raise InputError(f"{kind}: non-finite value in seq {seq}")
        vals = np.frombuffer(data, "<f8", n_values, HEADER.size).astype(np.float64)
        fields = {name: vals[i:i + n] for name, n, i in fields_of}
        return Message(kind, seq, t_s, t_ns, flags, fields, source, run_id, authenticated)


@dataclass
class Inbox:
    """One receiver's acceptance of messages: decoded by ``codec``, of the expected stream,
    with a sequence above the last accepted of its series (stream, source, takeover flag);
    every message refused is counted with its reason."""

    codec: Codec
    accepted: int = 0
    rejected: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    last_seq: dict[tuple[str, str, bool], int] = field(default_factory=dict)

    last_error: str = ""

    def reject(self, why: str) -> None:
        """Count a refused message under the kind of its fault (numbers in ``why`` blanked)."""
        self.rejected += 1
        self.last_error = why
        key = re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", "#", why)[:80]
        if len(self.reasons) >= 64 and key not in self.reasons:
            key = "other"
        self.reasons[key] = self.reasons.get(key, 0) + 1

    def check(self, payload: bytes, kind: str) -> tuple[Message | None, str]:
        """(the message, "") if ``payload`` is a new, valid message of stream ``kind``, else
        (None, why); nothing is counted or committed (a runner sorting a backlog)."""
        try:
            msg = self.codec.decode(payload)
        except InputError as exc:
            return None, str(exc)
        if msg.kind != kind:
            return None, f"wrong type {msg.kind} on the {kind} stream"
        last = self.last_seq.get((kind, msg.source, bool(msg.flags & FLAG_TAKEOVER)), -1)
        if msg.seq <= last:
            return None, f"{kind}: seq {msg.seq} not above the last accepted {last} (replayed or out of order)"
        return msg, ""

    def newest(self, payloads: list[bytes], kind: str) -> tuple[bytes | None, int]:
        """(the newest payload that :meth:`check` passes, how many valid older ones it
        supersedes) of a backlog in arrival order; every invalid one is counted as rejected.
        Nothing is committed: the caller hands the chosen payload to :meth:`take`."""
        chosen, superseded = None, 0
        for data in reversed(payloads):
            msg, why = self.check(data, kind)
            if msg is None:
                self.reject(why)
            elif chosen is None:
                chosen = data
            else:
                superseded += 1
        return chosen, superseded

    def take(self, payload: bytes, kind: str) -> Message | None:
        """The message in ``payload`` if it is a new, valid message of stream ``kind``, else None
        (counted, the reason in :attr:`last_error`)."""
        try:
            msg = self.codec.decode(payload)
        except InputError as exc:
            self.reject(str(exc))
            return None
        if msg.kind != kind:
            self.reject(f"wrong type {msg.kind} on the {kind} stream")
            return None
        series = (kind, msg.source, bool(msg.flags & FLAG_TAKEOVER))
        last = self.last_seq.get(series, -1)
        if msg.seq <= last:
            self.reject(f"{kind}: seq {msg.seq} not above the last accepted {last} (replayed or out of order)")
            return None
        self.last_seq[series] = msg.seq
        self.accepted += 1
        return msg


def plausible(data: bytes, kind: str, run_id: bytes) -> bool:
    """A cheap first look (no tag check): the size, magic, version, type and run id of a message
    of stream ``kind`` of run ``run_id``; a runner drops what fails before it wakes a node."""
    tid = TYPE_OF[kind]
    return (len(data) == _SIZE[tid] and data[:2] == MAGIC and data[2] == VERSION
            and data[3] == tid and data[8:16] == run_id)


def keys(rig: str = "sim") -> dict[str, str]:
    """The key expressions of one rig's run (docs/interfaces.md)."""
    base = f"spinehil/{rig}"
    return {"sensors": f"{base}/sensors", "valves": f"{base}/valves", "pose": f"{base}/pose",
            "wrench": f"{base}/wrench/target", "state": f"{base}/supervisor/state",
            "status": f"{base}/controller/status", "event": f"{base}/events",
            "heartbeat": f"{base}/heartbeat", "alive": f"{base}/alive"}


def stream_of_key(key: str) -> str | None:
    """The stream a key expression of :func:`keys` carries (``spinehil/<rig>/supervisor/state``
    -> ``state``, ``spinehil/<rig>/heartbeat/<process>`` -> ``heartbeat``); None for another key."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "spinehil":
        return None
    if parts[2] == "heartbeat" and len(parts) == 4:
        return "heartbeat"
    return _STREAM_OF_KEY_TAIL.get("/".join(parts[2:]))


# the key's tail after spinehil/<rig>/ -> the stream it carries (keys())
_STREAM_OF_KEY_TAIL = {k.split("/", 2)[2]: st for st, k in keys("_").items() if st in PUBLISHERS}


_HEADER_FIELDS = [
    ("magic", "char[2]", 0, None, "b\"SH\""),
    ("version", "u8", 2, None, f"{VERSION}"),
    ("type", "u8", 3, None, "message type id (messages)"),
    ("source", "u8", 4, None, "publishing process (sources)"),
    ("reserved", "u8[3]", 5, None, "zero"),
    ("run_id", "u8[8]", 8, None, "the run's id, fresh per run"),
    ("seq", "u32", 16, "1", "per (stream, source, takeover flag), from 0, +1 per message, never wraps"),
    ("flags", "u32", 20, None, "bit 0: sender in its safe state; bit 1: takeover; others zero"),
    ("t_sample", "f64", 24, "s", "run time of the data"),
    ("t_send_ns", "u64", 32, "ns", "sender's wall clock (Unix time) at publish"),
    ("body_len", "u32", 40, "byte", "8 x the number of body values"),
    ("reserved2", "u8[4]", 44, None, "zero"),
]


def layout(tid: int) -> dict:
    """JSON-able byte layout of message type ``tid`` (offsets from the start of the payload)."""
    name, fields = LAYOUTS[tid]
    body, off = [], HEADER.size
    for fname, n, unit in fields:
        parts = unit.split(",")
        body.append({"name": fname, "type": "f64", "count": n, "offset": off, "unit": unit,
                     "units": parts if len(parts) == n else [unit] * n})
        off += 8 * n
    return {"name": name, "type_id": tid, "size": HEADER.size + body_size(tid) + TAG_LEN,
            "publishers": list(PUBLISHERS[name]), "body": body,
            "tag_offset": HEADER.size + body_size(tid)}


def schema(rig: str = "<rig>") -> dict:
    """The machine-readable interface (``spinehil/hil/schema.json``): header, tag, every
    message's layout, publishers and key expression, sources, flags, states, modes, event codes."""
    return {
        "title": "spinehil HIL messages", "version": VERSION, "byte_order": "little",
        "header": {"size": HEADER.size, "struct": HEADER.format,
                   "fields": [{"name": n, "type": t, "offset": o, **({"unit": u} if u else {}), "doc": d}
                              for n, t, o, u, d in _HEADER_FIELDS]},
        "tag": {"size": TAG_LEN, "algorithm": "HMAC-SHA256, first 16 bytes",
                "covers": "header and body; all zero without a run key"},
        "messages": {LAYOUTS[tid][0]: {**layout(tid), "key": keys(rig)[LAYOUTS[tid][0]]} for tid in LAYOUTS},
        "heartbeat_key": keys(rig)["heartbeat"] + "/<process>",
        "sources": dict(SOURCES), "flags": {"safe": FLAG_SAFE, "takeover": FLAG_TAKEOVER},
        "states": list(STATES), "modes": list(MODES),
        "event_codes": {str(k): v for k, v in EVENT_CODES.items()},
    }


if __name__ == "__main__":          # python -m spinehil.hil.messages: rewrite schema.json
    SCHEMA_FILE.write_text(json.dumps(schema(), indent=1) + "\n")
    print(SCHEMA_FILE)

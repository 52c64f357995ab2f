"""Versioned binary messages of the HIL processes (docs/interfaces.md is their spec).

Every payload is little-endian:

    header (32 bytes)  magic "SH" (2s) | version u8 | type u8 | seq u32 |
                       t_sample f64 [s] | t_send_ns u64 [ns] | body_len u32 | flags u32
    body               type-specific, f64 fields in SI units
    tag (16 bytes)     HMAC-SHA256(run key, header + body), first 16 bytes

``t_sample`` is run time (the rig's sample clock, seconds since the run
started); ``t_send_ns`` is the sender's wall clock (``time.time_ns()``) when it
published, for latency and deadline checks. ``seq`` counts per stream from 0.
``flags`` bit 0 = the sender is in its safe state; bit 1 = the sender is a
replacement taking over a stream (bumpless handover); other bits are zero.

A run key authenticates the processes of one run: a publisher without it
cannot make a valid tag, and receivers reject its messages (see
:func:`decode`). One home for the layouts: :data:`LAYOUTS`.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import time
from dataclasses import dataclass

import numpy as np

from spinehil.core.errors import InputError

MAGIC = b"SH"
VERSION = 2               # 2: status gains target_age (docs/interfaces.md)
HEADER = struct.Struct("<2sBBIdQII")
TAG_LEN = 16
FLAG_SAFE = 1
FLAG_TAKEOVER = 2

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
}
TYPE_OF = {name: tid for tid, (name, _) in LAYOUTS.items()}
STATES = ("idle", "armed", "running", "hold", "safe", "done")
MODES = ("virtual", "implant", "wrench")
EVENT_CODES = {1: "e-stop", 2: "deadline missed", 3: "process dead", 4: "limit", 5: "bad message",
               6: "clock jump", 7: "takeover", 8: "protocol done"}


def body_size(tid: int) -> int:
    return 8 * sum(n for _, n, _ in LAYOUTS[tid][1])


@dataclass
class Message:
    """A decoded message: type name, sequence, sample time [s], send time [ns], flags, fields."""

    kind: str
    seq: int
    t_sample: float
    t_send_ns: int
    flags: int
    fields: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


class Codec:
    """Encoder/decoder bound to one run key (bytes; b"" disables authentication)."""

    def __init__(self, key: bytes = b""):
        self.key = key

    def _tag(self, data: bytes) -> bytes:
        if not self.key:
            return b"\0" * TAG_LEN
        return hmac.new(self.key, data, hashlib.sha256).digest()[:TAG_LEN]

    def encode(self, kind: str, seq: int, t_sample: float, values: dict, flags: int = 0,
               t_send_ns: int | None = None) -> bytes:
        """Pack a message; ``values`` maps each field of the layout to its numbers (SI)."""
        tid = TYPE_OF[kind]
        parts = []
        for name, n, _ in LAYOUTS[tid][1]:
            v = np.asarray(values[name], dtype="<f8").ravel()
            if v.size != n:
                raise InputError(f"{kind}.{name}: expected {n} numbers, got {v.size}")
            parts.append(v)
        body = np.concatenate(parts).tobytes()
        head = HEADER.pack(MAGIC, VERSION, tid, seq & 0xFFFFFFFF, float(t_sample),
                           time.time_ns() if t_send_ns is None else t_send_ns, len(body), flags)
        return head + body + self._tag(head + body)

    def decode(self, data: bytes) -> Message:
        """Unpack and check a message; InputError naming what is wrong otherwise."""
        if len(data) < HEADER.size + TAG_LEN:
            raise InputError(f"message too short ({len(data)} bytes)")
        magic, ver, tid, seq, t_s, t_ns, blen, flags = HEADER.unpack_from(data)
        if magic != MAGIC:
            raise InputError(f"bad magic {magic!r}")
        if ver != VERSION:
            raise InputError(f"unsupported version {ver} (this is {VERSION})")
        if tid not in LAYOUTS:
            raise InputError(f"unknown message type {tid}")
        if blen != body_size(tid) or len(data) != HEADER.size + blen + TAG_LEN:
            raise InputError(f"{LAYOUTS[tid][0]}: body length {blen} / total {len(data)} bytes, "
                             f"expected {body_size(tid)} / {HEADER.size + body_size(tid) + TAG_LEN}")
        end = HEADER.size + blen
        if self.key and not hmac.compare_digest(self._tag(data[:end]), data[end:]):
            raise InputError(f"{LAYOUTS[tid][0]}: bad run token (not a process of this run)")
        vals = np.frombuffer(data, "<f8", blen // 8, HEADER.size).copy()
        if not np.isfinite(vals).all() or not math.isfinite(t_s):
            raise InputError(f"{LAYOUTS[tid][0]}: non-finite value in seq {seq}")
        fields, i = {}, 0
        for name, n, _ in LAYOUTS[tid][1]:
            fields[name] = vals[i:i + n]
            i += n
        return Message(LAYOUTS[tid][0], seq, t_s, t_ns, flags, fields)


def keys(rig: str = "sim") -> dict[str, str]:
    """The key expressions of one rig's run (docs/interfaces.md)."""
    base = f"spinehil/{rig}"
    return {"sensors": f"{base}/sensors", "valves": f"{base}/valves", "pose": f"{base}/pose",
            "wrench": f"{base}/wrench/target", "state": f"{base}/supervisor/state",
            "status": f"{base}/controller/status", "event": f"{base}/events",
            "alive": f"{base}/alive"}

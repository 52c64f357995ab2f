"""Run recordings: every stream of a run in one crash-safe MCAP file (docs/recording.md).

One recording per run. Each Zenoh key expression the recorder sees is an MCAP
channel (topic = the key, e.g. ``spinehil/sim/sensors``) whose messages are the
payloads exactly as published (:mod:`spinehil.hil.messages`, message encoding
:data:`ENCODING`); each message type has a schema whose data is a JSON
description of its binary layout (:func:`layout_schema`). ``log_time`` is the
receive time [ns], ``publish_time`` the sender's ``t_send_ns`` [ns] and
``sequence`` its ``seq``. Run metadata (protocol, mode, model, rig, run id, git
commit, start time, loop dt, units table) are MCAP metadata records.

Crash safety: messages go into a chunk that is closed, written and flushed to
the operating system at least every ``flush_interval`` (0.05 s) of wall time,
so a SIGKILL loses at most what arrived since the last flush. A killed
recorder leaves no footer and perhaps half a chunk at the end;
:func:`read_recording` reads such a file record by record and stops at the
first incomplete record. :meth:`Recorder.close` writes the summary and footer.

Lag: the recorder measures how far behind it is (:class:`LagMonitor`: receive wall
time minus the sender's ``t_send_ns``, the backlog of its queue, sequence gaps) and
writes it into the recording (``spinehil.recorder_lag`` metadata every second, a
summary in ``spinehil.end``). The process's queues, one per stream, are bounded
(:data:`QUEUE_SAMPLES`, oldest dropped first): when it cannot keep up it records the
newest data and the recording counts what is missing, instead of falling seconds behind,
and a flood on one stream costs that stream alone.

Authentication: :func:`read_recording` with the run key verifies every message (run id
and tag) and drops, counting by reason, those that fail; without the key every
message is read unauthenticated (``Message.authenticated`` false), and the exports
refuse such data unless explicitly allowed (``allow_unauthenticated``).

Not thread-safe: one thread writes (the standalone process drains a queue
filled by Zenoh).

Command line::

    python -m spinehil.hil.recorder --rig sim --out DIR [--key-file PATH] [--run-id HEX]  # record until SIGTERM
    python -m spinehil.hil.recorder info FILE [--key-file PATH]
    python -m spinehil.hil.recorder csv FILE OUT.csv [--key-file PATH | --allow-unauthenticated]  # + OUT_desired.csv
    python -m spinehil.hil.recorder foxglove FILE OUT.mcap [--key-file PATH | --allow-unauthenticated]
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
import re
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from spinehil.core.channels import write_csv
from spinehil.core.errors import InputError, SpinehilError
from spinehil.core.files import write_atomic, write_text
from spinehil.hil.lifeline import hold
from spinehil.hil.messages import (DEADLINE_S, FLAG_TAKEOVER, HEADER, HEARTBEAT_S, LAYOUTS, MAGIC, NO_RUN, RUN_ID_LEN, TAG_LEN, VERSION,
                                   PUBLISHERS, Codec, Message, body_size, keys, layout, parse_run_id, schema, stream_of_key,
                                   supervisor_watch_s)
from spinehil.hil.transport import DEFAULT_PORT, read_key, session, token_session, wait_for_links

# [s] the recorder's sleep between drains: its queues hold ~1 s of each stream, and each wake-up
# of a niced process costs the 1 kHz loops CPU on a 2-core machine (docs/hil.md, Stalls)
POLL_S = 0.005

ENCODING = "spinehil-v1"                  # MCAP message encoding: spinehil.hil.messages, version 1
SCHEMA_ENCODING = "spinehil-layout-json"  # MCAP schema encoding: JSON description of a layout
PROFILE = "spinehil"
FLUSH_INTERVAL_S = 0.05                   # wall time between flushes (issue: <= 100 ms)
QUEUE_SAMPLES = 1024                      # each stream's queue bound: ~1 s of a 1 kHz stream
DRAIN_ROUND = 32                          # samples taken from each stream's queue in turn
LAG_RECORD_PERIOD_S = 1.0                 # a spinehil.recorder_lag metadata record this often (wall time)
UNKNOWN_RUN = "unknown"                   # metadata run_id of a recorder started without --run-id
MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_KNOWN_OPCODES = set(range(0x01, 0x10))


# ------------------------------------------------------------------ schemas and metadata

def layout_schema(tid: int) -> dict:
    """JSON-able description of message type ``tid``'s binary layout (the MCAP schema data):
    the header and tag of :func:`spinehil.hil.messages.schema` with the type's own layout."""
    sch = schema()
    return {**layout(tid), "version": VERSION, "byte_order": "little", "header": sch["header"],
            "tag": {**sch["tag"], "offset": HEADER.size + body_size(tid)}}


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


def _as_text(v) -> str:
    return v if isinstance(v, str) else json.dumps(v, allow_nan=False, default=str)


def _header_of(payload: bytes) -> tuple | None:
    """The header of a payload that starts with a spinehil header (the fields of
    :data:`spinehil.hil.messages.HEADER`: magic, version, type, source, run id, seq, flags,
    t_sample, t_send_ns, body_len), else None."""
    if len(payload) < HEADER.size:
        return None
    head = HEADER.unpack_from(payload)
    if head[0] != MAGIC or head[1] != VERSION:
        return None
    return head


def _run_id_of(payload: bytes) -> bytes | None:
    """The run id in a payload's header (None when it is too short to have one)."""
    return payload[8:8 + RUN_ID_LEN] if len(payload) >= HEADER.size else None


class LagMonitor:
    """How far behind the recorder is (docs/recording.md, Lag).

    ``message(recv_ns, send_ns)`` per recorded message: its lag, receive wall time minus the
    sender's ``t_send_ns`` (same host: the time it waited in the transport and the recorder's
    queue; across hosts the clock offset adds in). ``behind`` [s]: the wall time during which
    some message had waited longer than ``threshold`` (the flush interval) before the recorder
    took it, the union of the intervals [t_send + threshold, t_recv]. ``drained(n, empty)`` per
    drain of the queue: ``max_backlog`` is the most messages taken between two moments the
    queue was found empty. ``sequence(...)``: gaps in a series' ``seq`` are messages that never
    reached the recorder (dropped by its bounded queue or the transport): ``missing``.
    ``loop(now)``: the longest pause of the recorder's loop (``max_loop_gap``, monotonic s)."""

    MAX_SERIES = 4096          # a flood of forged series cannot grow the table without bound

    def __init__(self, threshold_s: float, queue_bound: int | None = None):
        self.threshold_ns = int(round(threshold_s * 1e9))
        self.queue_bound = queue_bound
        self.n = 0
        self.sum_lag_ns = 0
        self.min_lag_ns: int | None = None
        self.max_lag_ns: int | None = None
        self.last_lag_ns: int | None = None
        self.period_max_lag_ns: int | None = None
        self.behind_ns = 0
        self._behind_until = 0
        self.max_backlog = 0
        self.period_max_backlog = 0
        self._backlog = 0
        self.missing: dict[str, int] = collections.Counter()
        self._last_seq: dict[tuple, int] = {}
        self.max_loop_gap = 0.0
        self._last_loop: float | None = None

    def message(self, recv_ns: int, send_ns: int) -> None:
        lag = recv_ns - send_ns
        self.sum_lag_ns += lag
        self.last_lag_ns = lag
        if self.n:
            if lag > self.max_lag_ns:
                self.max_lag_ns = lag
            elif lag < self.min_lag_ns:
                self.min_lag_ns = lag
        else:
            self.max_lag_ns = self.min_lag_ns = lag
        self.n += 1
        if self.period_max_lag_ns is None or lag > self.period_max_lag_ns:
            self.period_max_lag_ns = lag
        if lag > self.threshold_ns:
            start = max(send_ns + self.threshold_ns, self._behind_until)
            if recv_ns > start:
                self.behind_ns += recv_ns - start
                self._behind_until = recv_ns

    def sequence(self, topic: str, series: tuple, seq: int) -> None:
        last = self._last_seq.get(series)
        if last is None:
            if len(self._last_seq) < self.MAX_SERIES:
                self._last_seq[series] = seq
            return
        if seq > last:
            if seq > last + 1:
                self.missing[topic] += seq - last - 1
            self._last_seq[series] = seq

    def drained(self, n: int, empty: bool) -> None:
        self._backlog += n
        self.max_backlog = max(self.max_backlog, self._backlog)
        self.period_max_backlog = max(self.period_max_backlog, self._backlog)
        if empty:
            self._backlog = 0

    def loop(self, now: float) -> None:
        if self._last_loop is not None:
            self.max_loop_gap = max(self.max_loop_gap, now - self._last_loop)
        self._last_loop = now

    @staticmethod
    def _s(ns: int | None) -> float | None:
        return None if ns is None else ns / 1e9

    def summary(self, period: bool = False) -> dict:
        """JSON-able state: lags [s] (None before the first message), ``behind`` [s], backlog,
        missing messages; ``period``: also the maxima since the last call with ``period``,
        which it resets."""
        out = {"messages_measured": self.n, "lag [s]": self._s(self.last_lag_ns),
               "max_lag [s]": self._s(self.max_lag_ns), "min_lag [s]": self._s(self.min_lag_ns),
               "mean_lag [s]": self.sum_lag_ns / self.n / 1e9 if self.n else None,
               "behind [s]": self.behind_ns / 1e9, "threshold [s]": self.threshold_ns / 1e9,
               "max_backlog": self.max_backlog, "queue_bound": self.queue_bound,
               "missing": int(sum(self.missing.values())), "missing_by_topic": dict(self.missing),
               "max_loop_gap [s]": self.max_loop_gap}
        if period:
            out["period_max_lag [s]"] = self._s(self.period_max_lag_ns)
            out["period_max_backlog"] = self.period_max_backlog
            self.period_max_lag_ns, self.period_max_backlog = None, 0
        return out


class Heartbeat:
    """The recorder's authenticated heartbeat: a ``heartbeat`` message (body ``period`` [s])
    every ``period`` seconds, encoded by ``codec`` (``Codec(key, run_id, "recorder")``) and
    published on :func:`heartbeat_key`, so that the supervisor sees when the recorder's loop
    stalls. ``t_sample``: seconds since the heartbeat started (the recorder's own clock);
    ``seq`` from 0, +1 per beat."""

    def __init__(self, codec: Codec, period: float = HEARTBEAT_S, now: float | None = None):
        if codec.source != "recorder":
            raise InputError(f"the recorder's heartbeat is published as source recorder, not {codec.source}")
        if not period > 0:
            raise InputError(f"heartbeat period {period} s: must be > 0")
        self.codec, self.period = codec, float(period)
        self.t0 = time.monotonic() if now is None else now
        self.next = self.t0
        self.seq = 0

    def due(self, now: float) -> bool:
        return now >= self.next

    def beat(self, now: float, t_send_ns: int | None = None) -> bytes:
        """The next heartbeat payload (and schedule the one after it)."""
        payload = self.codec.encode("heartbeat", self.seq, now - self.t0, {"period": [self.period]},
                                    t_send_ns=t_send_ns)
        self.seq += 1
        self.next += self.period
        if self.next <= now:                 # after a stall: on from now, no burst of late beats
            self.next = now + self.period
        return payload


def heartbeat_key(rig: str = "sim") -> str:
    """The key expression of the recorder's heartbeat: ``spinehil/<rig>/heartbeat/recorder``."""
    return keys(rig)["heartbeat"] + "/recorder"


def stream_keys(rig: str = "sim") -> list[str]:
    """The key expressions the recorder subscribes to, one queue each: the run's streams of
    docs/interfaces.md (:data:`~spinehil.hil.messages.PUBLISHERS`), every process's heartbeat
    included."""
    k = keys(rig)
    return [f"{k[s]}/*" if s == "heartbeat" else k[s] for s in PUBLISHERS]


def heartbeat_codec(key: bytes | None, run_id: bytes | None) -> Codec:
    """The codec of the recorder's heartbeat: the run key (b"" without), the run id (zeros
    when unknown: the supervisor then rejects it as another run's) and source ``recorder``."""
    return Codec(key or b"", run_id or NO_RUN, "recorder")


# ------------------------------------------------------------------ writing

class Recorder:
    """Writes one run's streams into an MCAP file at ``path``.

    ``metadata``: run description (protocol, mode, model, rig, loop_dt [s], ...);
    values that are not strings are stored as JSON. The recorder adds
    ``start_time`` (ISO 8601, UTC), ``start_time_ns``, ``git_commit`` (if not
    given and available), ``format``, ``flush_interval [s]``, ``authenticated`` and ``run_id``
    (16 hex digits, or ``unknown``); the units table is its own metadata record
    ``spinehil.units``. ``key`` (optional) is only used for a fingerprint in the metadata
    and to count messages whose tag is bad; ``run_id`` (8 bytes, optional) to count
    messages of another run as bad. Every payload is recorded, bad or not; the run ids
    seen are counted (``run_ids`` in ``spinehil.end``).

    Lag (:class:`LagMonitor`, :attr:`lag`): every write with ``lag=True`` (the default)
    measures the message's lag (``log_time_ns`` minus its ``t_send_ns``) and its sequence;
    the caller that drains a queue reports it (``lag.drained``, ``lag.loop``). Every
    ``lag_period`` [s] (wall time) and at close a ``spinehil.recorder_lag`` metadata record
    holds :meth:`LagMonitor.summary`; ``spinehil.end`` has it as ``recorder_lag`` (JSON).

    ``flush_interval`` [s, wall time]: the longest time a message stays in
    memory before it is written and flushed to the OS. It is checked on every
    write and by :meth:`flush_if_due`, which the caller must also call when no
    message comes (the bound is ``flush_interval`` plus that polling period).
    ``max_flush_delay`` [s] is the longest time a message actually waited.
    ``fsync``: also ``os.fsync`` on each flush (survives power loss, not only a
    killed process; costs disk latency).
    """

    def __init__(self, path: str | Path, metadata: dict | None = None, *, key: bytes | None = None,
                 run_id: bytes | None = None, flush_interval: float = FLUSH_INTERVAL_S, fsync: bool = False,
                 compression: str = "zstd", overwrite: bool = False, queue_bound: int | None = None,
                 lag_period: float = LAG_RECORD_PERIOD_S):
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
        if run_id is not None and len(run_id) != RUN_ID_LEN:
            raise InputError(f"run id must be {RUN_ID_LEN} bytes, got {len(run_id)}")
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
        self.bad_reasons: dict[str, int] = collections.Counter()
        self.run_ids: dict[bytes, int] = {}   # run id -> payloads carrying it (the first 64 run ids)
        self.lag = LagMonitor(flush_interval, queue_bound)
        self.lag_period = lag_period
        self._next_lag_record = time.monotonic() + lag_period
        self.count = 0            # messages written
        self.flushed = 0          # messages on disk (in the OS) after the last flush
        self.flushes = 0
        self.max_flush_delay = 0.0  # longest wall time a message waited for its flush [s]
        self._pending_since = 0.0   # time.monotonic() of the oldest unflushed message
        self._key = key
        self._run_id = bytes(run_id) if run_id is not None else None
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
        meta["run_id"] = run_id.hex() if run_id is not None else UNKNOWN_RUN
        self.metadata = meta
        self._w.add_metadata("spinehil.run", meta)
        self._w.add_metadata("spinehil.units", units_table())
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
        tid = head[2] if head is not None and head[2] in LAYOUTS else None
        sid = self._schema(tid) if tid is not None else 0
        meta = {"stream": LAYOUTS[tid][0] if tid is not None else "", "units": json.dumps(
            {f: u for f, _, u in LAYOUTS[tid][1]}) if tid is not None else ""}
        self._channels[topic] = self._w.register_channel(topic=topic, message_encoding=ENCODING,
                                                         schema_id=sid, metadata=meta)
        return self._channels[topic]

    def _bad(self, topic: str, why: str) -> None:
        self.bad[topic] += 1
        self.bad_reasons[why] += 1

    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None, *, lag: bool = True) -> None:
        """Record one payload as received on ``topic`` at ``log_time_ns`` [ns] (default: now).
        ``lag``: measure its lag and sequence (false where ``log_time_ns`` is not a receive
        wall time, e.g. a lockstep run's)."""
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
            self._bad(topic, "not a spinehil message of this version")
        else:
            _, _, _, source, run_id, seq, flags, _, t_send, _ = head
            n_run = self.run_ids.get(run_id)
            if n_run is not None:
                self.run_ids[run_id] = n_run + 1
            elif len(self.run_ids) < 64:
                self.run_ids[run_id] = 1
            good = True
            if self._run_id is not None and run_id != self._run_id:
                self._bad(topic, "another run's id")
                good = False
            elif self._key:
                end = len(payload) - TAG_LEN
                tag = hmac.new(self._key, payload[:end], hashlib.sha256).digest()[:TAG_LEN]
                if end < HEADER.size or not hmac.compare_digest(tag, payload[end:]):
                    self._bad(topic, "bad tag (not signed with the run key)")
                    good = False
            if good and lag:             # forged or foreign messages do not move the lag figures
                self.lag.message(int(log_time_ns), t_send)
                self.lag.sequence(topic, (topic, source, run_id, flags & FLAG_TAKEOVER), seq)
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
        """Flush when the oldest unflushed message waited ``flush_interval``, and write the
        periodic lag record when it is due; ``now``: time.monotonic() [s] if the caller has
        it. True when it flushed."""
        if self._closed:
            return False
        now = time.monotonic() if now is None else now
        if now >= self._next_lag_record:
            self._next_lag_record = now + self.lag_period
            if self.lag.n or self.lag.max_backlog:
                self.add_metadata("spinehil.recorder_lag", self._lag_record())
                return True
        if self.count == self.flushed:
            return False
        if now - self._pending_since >= self.flush_interval:
            self.flush()
            return True
        return False

    def _lag_record(self, final: bool = False) -> dict:
        return {"time_ns": time.time_ns(), "final": final, "messages": self.count,
                **self.lag.summary(period=True)}

    def close(self, summary: dict | None = None) -> None:
        """Write a ``spinehil.end`` metadata record, the summary (indexes, statistics) and the footer."""
        if self._closed:
            return
        end_ns = time.time_ns()
        info = {"end_time": _dt.datetime.fromtimestamp(end_ns / 1e9, _dt.timezone.utc).isoformat(),
                "end_time_ns": str(end_ns), "messages": str(self.count),
                "counts": json.dumps(dict(self.counts)), "bad": json.dumps(dict(self.bad)),
                "bad_reasons": json.dumps(dict(self.bad_reasons)),
                "run_ids": json.dumps({r.hex(): n for r, n in self.run_ids.items()}),
                "flushes": str(self.flushes), "max_flush_delay [s]": f"{self.max_flush_delay:.6f}",
                "recorder_lag": json.dumps(self.lag.summary()), "closed": "clean"}
        info.update({k: _as_text(v) for k, v in (summary or {}).items()})
        self._w.flush()
        self._w.add_metadata("spinehil.recorder_lag", {k: _as_text(v) for k, v in self._lag_record(True).items()})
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
        self.recorder.write(self._keys.get(stream, stream), payload, self._t0_ns + round(now_s * 1e9), lag=False)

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
    ``skipped[topic]``: messages dropped (bad tag, another run's id, format), ``reasons``
    counts them by cause.

    ``authenticated``: read with the run key, so every message kept passed the tag check
    (and the run id check, when ``run_id`` is known); false: read without the key, every
    message is unauthenticated (``Message.authenticated`` false) and the exports refuse
    it unless told otherwise. ``run_id``: the run id checked (hex; None when neither the
    caller nor the metadata knew it), ``run_ids``: hex -> messages kept of each run id.
    ``lag_history``: the recorder's periodic ``spinehil.recorder_lag`` records; :attr:`lag`
    its summary."""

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
    authenticated: bool = False
    run_id: str | None = None
    run_ids: dict[str, int] = field(default_factory=dict)
    lag_history: list[dict] = field(default_factory=list)

    @property
    def n_messages(self) -> int:
        return sum(len(v) for v in self.messages.values())

    @property
    def lag(self) -> dict | None:
        """The recorder's lag summary (:meth:`LagMonitor.summary`): from ``spinehil.end``,
        else (a killed recorder) its last periodic record; None when it recorded none."""
        end = self.metadata.get("spinehil.end", {})
        if "recorder_lag" in end:
            return json.loads(end["recorder_lag"])
        return self.lag_history[-1] if self.lag_history else None

    def refuse_unauthenticated(self, allow: bool, what: str = "export") -> None:
        """InputError naming the file and the way out when it was read without the run key
        and ``allow`` is false."""
        if self.authenticated or allow:
            return
        raise InputError(
            f"{self.path}: read without its run key, so its {self.n_messages} messages are unauthenticated "
            f"(any publisher on the network could have written them); the {what} refuses them. Give the run "
            f"key (--key-file RUN_KEY; key= in Python), or accept unauthenticated data explicitly "
            f"(--allow-unauthenticated; allow_unauthenticated=True), which marks the result unauthenticated")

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


def _reason(exc: Exception) -> str:
    """The cause of a dropped message, without its numbers and ids (one count per cause)."""
    text = str(exc)
    if "bad run token" in text:
        return "bad tag (not signed with the run key)"
    if "a message of another run" in text:
        return "another run's id"
    return re.sub(r"\d+", "#", text.split(" (")[0])[:80]


def _metadata_run_id(rec: Recording) -> bytes | None:
    text = rec.run.get("run_id", "")
    if not text or text == UNKNOWN_RUN:
        return None
    try:
        return parse_run_id(text)
    except InputError:
        raise InputError(f"{rec.path}: metadata run_id {text!r} is not a run id (16 hex digits)") from None


def read_recording(path: str | Path, key: bytes = b"", run_id: bytes | None = None) -> Recording:
    """Read a recording, complete or cut off by a kill.

    With the run ``key``: every message is verified, its tag and its run id (``run_id``, else
    the recording's ``run_id`` metadata; when neither is known only the tag, and
    :attr:`Recording.run_ids` says which runs the messages came from); the messages that fail
    are dropped and counted (``skipped`` per topic, ``reasons`` by cause). Without a key
    (b""), every message is decoded unverified and marked unauthenticated
    (``Message.authenticated`` false, :attr:`Recording.authenticated` false); when the run id
    is known, messages of another run are still dropped. InputError naming the file when it is
    not an MCAP recording, when ``key`` is not the run's key (fingerprint in the metadata) or
    ``run_id`` not the run id in its metadata."""
    rec = Recording(str(path), authenticated=bool(key))
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    streams: dict[str, str | None] = {}       # topic -> the stream its key carries (stream_of_key)
    skipped: collections.Counter = collections.Counter()
    reasons: collections.Counter = collections.Counter()
    run_ids: collections.Counter = collections.Counter()
    codecs: dict[bytes, Codec] = {}
    keyless = Codec(b"")
    rid: bytes | None = None
    checked = False
    for kind, r in iter_recording(path):
        if kind == "schema":
            schemas[r.id] = r.name
        elif kind == "channel":
            channels[r.id] = r.topic
            streams[r.topic] = stream_of_key(r.topic)
            rec.topics[r.topic] = {"encoding": r.message_encoding, "schema": schemas.get(r.schema_id, ""),
                                   "metadata": dict(r.metadata)}
            rec.messages.setdefault(r.topic, [])
            rec.log_time_ns.setdefault(r.topic, [])
        elif kind == "metadata":
            rec.metadata[r.name] = dict(r.metadata)
            if r.name == "spinehil.recorder_lag":
                rec.lag_history.append({k: json.loads(v) for k, v in r.metadata.items()})
        elif kind == "message":
            if not checked:            # the run metadata come first: check the key and run id once
                checked = True
                fp = rec.run.get("run_key_fingerprint")
                if fp and key and fp != key_fingerprint(key):
                    raise InputError(f"{path}: the given run key is not this run's key "
                                     f"(fingerprint {key_fingerprint(key)}, recording {fp})")
                meta_rid = _metadata_run_id(rec)
                if run_id is not None and meta_rid is not None and bytes(run_id) != meta_rid:
                    raise InputError(f"{path}: the given run id {bytes(run_id).hex()} is not this recording's "
                                     f"({meta_rid.hex()})")
                rid = bytes(run_id) if run_id is not None else meta_rid
                rec.run_id = rid.hex() if rid is not None else None
            topic = channels.get(r.channel_id)
            if topic is None:
                skipped["?"] += 1
                reasons["message on an unknown channel"] += 1
                continue
            data = r.data
            try:
                if key:
                    # the run id checked is the run's; unknown: the message's own (tag only)
                    mrid = rid if rid is not None else (_run_id_of(data) or NO_RUN)
                    codec = codecs.get(mrid)
                    if codec is None:
                        codec = codecs[mrid] = Codec(key, mrid)
                    msg = codec.decode(data)
                else:
                    msg = keyless.decode(data, verify=False)
                    if rid is not None and msg.run_id != rid:
                        raise InputError(f"{msg.kind}: a message of another run (run id {msg.run_id.hex()}, "
                                         f"this run's {rid.hex()})")
            except InputError as exc:
                skipped[topic] += 1
                reasons[_reason(exc)] += 1
                continue
            want = streams[topic]
            if want is not None and msg.kind != want:      # a keyed process's message on another key
                skipped[topic] += 1
                reasons[f"a {msg.kind} message on the {want} key"] += 1
                continue
            run_ids[msg.run_id] += 1
            rec.messages[topic].append(msg)
            rec.log_time_ns[topic].append(r.log_time)
        else:
            rec.complete, rec.damage, rec.trailing_bytes = r.complete, None if r.complete else r.damage, r.trailing
    if not checked:
        mrid = _metadata_run_id(rec)
        rid = bytes(run_id) if run_id is not None else mrid
        rec.run_id = rid.hex() if rid is not None else None
    rec.skipped, rec.reasons = dict(skipped), dict(reasons)
    rec.run_ids = {r.hex(): n for r, n in run_ids.items()}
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

_WRENCH = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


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


def _write_channels(path: Path, cols: list[tuple[list[str], np.ndarray]], t: np.ndarray, first: int,
                    note: str | None = None) -> list[str]:
    """Write ``t`` and the columns (channel names, SI values) from row ``first`` on as a channel
    CSV (:func:`spinehil.core.channels.write_csv`: its units and resolution), with ``note`` as a
    ``#`` comment line before the header (``read_csv`` skips it); returns the header."""
    ch = {"t": t[first:]}
    for names, v in cols:
        ch.update({n: v[first:, j] for j, n in enumerate(names)})
    write_csv(ch, path)
    text = Path(path).read_text()
    if note:
        write_text(path, f"# {note}\n{text}")
    return text.split("\n", 1)[0].strip().split(",")


def _unauthenticated_note(path) -> str:
    return (f"UNAUTHENTICATED: exported from {path} without its run key (--allow-unauthenticated): "
            f"any publisher on the network could have written these data")


def _check_one_run(rec: Recording) -> None:
    """InputError when the messages kept come from several runs and the run id is unknown."""
    if rec.run_id is None and len(rec.run_ids) > 1:
        raise InputError(f"{rec.path}: messages of {len(rec.run_ids)} runs ({', '.join(sorted(rec.run_ids))}) and "
                         f"no run id in the metadata (the recorder ran without --run-id): give the run's id "
                         f"(--run-id HEX; run_id= in Python)")


def desired_path_of(csv_path: str | Path) -> Path:
    p = Path(csv_path)
    return p.with_name(f"{p.stem}_desired{p.suffix or '.csv'}")


def export_csv(recording_path: str | Path, csv_path: str | Path, key: bytes = b"",
               rig: str | None = None, desired_path: str | Path | None = None, *,
               allow_unauthenticated: bool = False, run_id: bytes | None = None) -> dict:
    """Export a recording to channel CSV files, written by
    :func:`spinehil.core.channels.write_csv` (its channel names, units and resolution).

    One row per sensor sample, ``t [s]`` = its ``t_sample``. Measured file
    (``csv_path``): ``u1..u6 [V]`` (latest valve command with t_sample < t, i.e.
    the one applied during the sample interval), ``p1..p6 [bar]``, ``s1..s6 [mm]``,
    ``Q1..Q6 [N]``, ``x y z [mm]``, ``phix phiy phiz [deg]`` (pose stream,
    t_sample <= t), ``Fx..Mz [N, Nm]`` (status ``measured``, t_sample <= t).
    Desired file (``desired_path``, default ``<stem>_desired.csv``): ``t [s]``,
    ``Fx..Mz`` = status ``target`` and ``Q1..Q6 [N]`` = status ``Q_target``, same
    rows. A stream absent from the recording drops its columns; leading rows
    before every present stream has a value are dropped. Returns a summary dict.

    Read without the run ``key``, the data are unauthenticated: an InputError naming the
    file, unless ``allow_unauthenticated``; then both files start with a comment line
    ``# UNAUTHENTICATED: ...`` and the summary has ``authenticated`` false. Messages of
    several runs in a recording without a run id are an InputError unless ``run_id`` picks one.
    """
    rec = read_recording(recording_path, key, run_id)
    rec.refuse_unauthenticated(allow_unauthenticated, "CSV export")
    _check_one_run(rec)
    note = None if rec.authenticated else _unauthenticated_note(recording_path)
    rig = rig or rec.rig()
    sensors = rec.stream("sensors", rig)
    if not sensors:
        why = "; ".join(f"{n} x {r}" for r, n in sorted(rec.reasons.items(), key=lambda kv: -kv[1])[:3])
        raise InputError(f"{recording_path}: no decodable sensor samples on {keys(rig)['sensors']}"
                         + (f" ({sum(rec.skipped.values())} messages dropped: {why})" if rec.skipped else ""))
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
    cols: list[tuple[list[str], np.ndarray]] = []       # (channel names, SI values)
    valves, pose, status = rec.stream("valves", rig), rec.stream("pose", rig), rec.stream("status", rig)
    if valves:
        u, ok = _hold(*_series(valves, "u"), t, strict=True)
        cols.append(([f"u{i}" for i in range(1, 7)], u))
        valid &= ok
    cols += [([f"p{i}" for i in range(1, 7)], p), ([f"s{i}" for i in range(1, 7)], s),
             ([f"Q{i}" for i in range(1, 7)], Q)]
    if pose:
        x, ok = _hold(*_series(pose, "pose"), t, strict=False)
        cols.append((["x", "y", "z", "phix", "phiy", "phiz"], x))
        valid &= ok
    desired = []
    if status:
        meas, ok = _hold(*_series(status, "measured"), t, strict=False)
        cols.append((list(_WRENCH), meas))
        valid &= ok
        target, _ = _hold(*_series(status, "target"), t, strict=False)
        q_t, _ = _hold(*_series(status, "Q_target"), t, strict=False)
        desired = [(list(_WRENCH), target), ([f"Q{i}" for i in range(1, 7)], q_t)]
        loop_dt = np.array([m["loop_dt"][0] for m in status])
        loop_dt = loop_dt[loop_dt > 0]
    else:
        loop_dt = np.array([])
    first = int(np.argmax(valid)) if valid.any() else len(t)
    if first >= len(t):
        raise InputError(f"{recording_path}: no sensor sample after the first valve/pose/status message")
    header = _write_channels(Path(csv_path), cols, t, first, note)
    out = {"measured": str(csv_path), "rows": int(len(t) - first), "dropped_leading": first,
           "columns": header, "desired": None, "complete": rec.complete, "damage": rec.damage,
           "skipped": rec.skipped, "reasons": rec.reasons, "authenticated": rec.authenticated,
           "run_id": rec.run_id}
    if desired:
        dpath = Path(desired_path) if desired_path is not None else desired_path_of(csv_path)
        out["desired"], out["desired_columns"] = str(dpath), _write_channels(dpath, desired, t, first, note)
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


def export_foxglove(recording_path: str | Path, out_path: str | Path, key: bytes = b"", *,
                    allow_unauthenticated: bool = False, run_id: bytes | None = None) -> dict:
    """Copy a recording into an MCAP file of JSON messages (``json``/``jsonschema``) that
    Foxglove and other tools plot without knowing our binary layout. Topics get a leading
    ``/`` (``/spinehil/sim/sensors``); times and metadata are kept. Without the run ``key``
    an InputError (unauthenticated data) unless ``allow_unauthenticated``; then a
    ``spinehil.authentication`` metadata record marks the copy unauthenticated."""
    from mcap.writer import Writer

    rec = read_recording(recording_path, key, run_id)
    rec.refuse_unauthenticated(allow_unauthenticated, "Foxglove export")

    def w(tmp: str) -> None:
        with open(tmp, "wb") as f:
            wr = Writer(f)
            wr.start(profile="", library="spinehil-recorder foxglove export")
            for name, data in rec.metadata.items():
                wr.add_metadata(name, data)
            wr.add_metadata("spinehil.authentication", {
                "authenticated": "true" if rec.authenticated else "false", "run_id": rec.run_id or UNKNOWN_RUN,
                "note": "verified with the run key" if rec.authenticated else _unauthenticated_note(recording_path)})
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
    return {"out": str(out_path), "messages": rec.n_messages, "topics": sorted(rec.messages),
            "authenticated": rec.authenticated}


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
           queue: int = QUEUE_SAMPLES, zenoh_mode: str = "peer", run_id: bytes | None = None,
           heartbeat_period: float = HEARTBEAT_S, lease_s: float = supervisor_watch_s(DEADLINE_S),
           loop_nice: int = 0) -> Path:
    """Subscribe to the run's streams (:func:`stream_keys`) and record until ``stop()`` is true
    (or SIGTERM/SIGINT when run as the process); publish the recorder's heartbeat
    (:class:`Heartbeat`) on :func:`heartbeat_key` meanwhile.

    Each stream's samples queue in a Zenoh ring buffer of its own (``queue`` samples, no
    Python in the network thread, so a busy interpreter does not stall the transport; when it
    is full the oldest sample is dropped, so the recorder stays at most ``queue`` samples of a
    stream behind and the sequence gaps count what it lost), and the loop takes up to
    :data:`DRAIN_ROUND` from each in turn: a flood on one stream drops that stream's samples,
    not the others'. The loop wakes every :data:`POLL_S`: it drains the queues,
    stamps ``log_time`` when it takes a sample, measures the lag (:class:`LagMonitor`),
    flushes on time and beats. ``run_id``: the run's id (the metadata's ``run_id``, messages
    of another run counted bad, the heartbeat's run id); None: every run id is recorded and
    the metadata say ``unknown``. ``lease_s`` [s]: the Zenoh link lease of the session that
    carries the recorder's liveliness token (:func:`~spinehil.hil.transport.token_session`,
    linked to the first of ``connect``), default the supervisor's watch at the lab's stream
    deadline (:func:`~spinehil.hil.messages.supervisor_watch_s`, 50 ms): no consumer watches a
    stream of the recorder's, so that lease is how the supervisor sees it stopped (its token
    dropped); its heartbeat, from the Python loop, is the 1 s backstop for a loop that stalls
    while the process runs.
    ``loop_nice``: the nice increment of that loop's thread alone (Linux; elsewhere the whole
    process), so that it yields the CPU while Zenoh's threads, at the process's own priority,
    keep sending the keep-alives that hold the lease."""
    import zenoh

    if queue < 1:
        raise InputError(f"queue {queue}: must be at least 1 sample")
    path = recording_path(out, rig)
    meta = {"rig": rig, **(metadata or {})}
    heart = Heartbeat(heartbeat_codec(key, run_id), heartbeat_period)
    with session(listen, connect, zenoh_mode, key) as sess:
        wait_for_links(sess, len(connect or []))   # its subscriptions reach every publisher directly
        # the token on a session of its own, linked to the first endpoint (the supervisor's or
        # the router's) with the short lease; without an endpoint, on the recording session
        alive = token_session(connect[:1], zenoh_mode, key, lease_s) if connect else None
        if alive is not None:
            wait_for_links(alive, 1)
        rec = Recorder(path, meta, key=key, run_id=run_id, flush_interval=flush_interval, fsync=fsync,
                       queue_bound=queue)
        subs = [sess.declare_subscriber(k, zenoh.handlers.RingChannel(queue)) for k in stream_keys(rig)]
        beat_pub = sess.declare_publisher(heartbeat_key(rig), congestion_control=zenoh.CongestionControl.DROP)
        token = (alive or sess).liveliness().declare_token(f"{keys(rig)['alive']}/recorder")
        if loop_nice:
            _nice_this_thread(loop_nice)

        def beat(now: float) -> None:
            if heart.due(now):
                beat_pub.put(heart.beat(now))

        def drain(budget: float) -> None:
            t_end = time.monotonic() + budget
            n, empty = 0, False
            while True:
                took = 0
                for sub in subs:
                    for _ in range(DRAIN_ROUND):
                        sample = sub.try_recv()
                        if sample is None:
                            break
                        rec.write(str(sample.key_expr), bytes(sample.payload), time.time_ns())
                        took += 1
                n += took
                if not took:
                    empty = True
                    break
                now = time.monotonic()
                beat(now)
                if now > t_end:
                    break           # a backlog: let the flush and the heartbeat run on time
            rec.lag.drained(n, empty)
        print(f"recording {path}", flush=True)
        try:
            while not (stop and stop()):
                now = time.monotonic()
                rec.lag.loop(now)
                beat(now)
                drain(0.25 * flush_interval)
                rec.flush_if_due()
                now = time.monotonic()
                beat(now)
                time.sleep(min(POLL_S, max(0.0, heart.next - now)))
        finally:
            drain(float("inf"))
            rec.close()
            for sub in subs:
                sub.undeclare()
            beat_pub.undeclare()
            token.undeclare()
            if alive is not None:
                alive.close()
    print(f"recorded {rec.count} messages to {path}", flush=True)
    return path


def _nice_this_thread(increment: int) -> None:
    """Lower the calling thread's priority by ``increment`` (Linux: ``setpriority`` on the
    thread id, threads being tasks; elsewhere ``os.nice``, the whole process)."""
    import threading
    if sys.platform.startswith("linux"):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    else:
        os.nice(increment)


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
    r.add_argument("--run-id", help="the run's id (16 hex digits, as the other processes get it); without it every "
                                    "run id is recorded and the metadata say run_id unknown")
    r.add_argument("--connect", action="extend", nargs="*",
                   help=f"Zenoh endpoints to connect to (repeatable; default tcp/127.0.0.1:{DEFAULT_PORT}; "
                        "given without one: none)")
    r.add_argument("--listen", action="extend", nargs="*", help="Zenoh endpoints to listen on (repeatable)")
    r.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer",
                   help="peer (default) or client: through the router given by --connect")
    r.add_argument("--meta", action="append", default=[], help="run metadata KEY=VALUE (protocol, mode, model, ...)")
    r.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL_S, help="[s], at most 0.1")
    r.add_argument("--fsync", action="store_true", help="fsync on every flush (power-loss safe)")
    r.add_argument("--lease-ms", type=float, default=1e3 * supervisor_watch_s(DEADLINE_S),
                   help="Zenoh link lease [ms] of the session with the recorder's liveliness token: the supervisor "
                        "drops the token when it hears nothing from it for this long (a stopped process); default "
                        "twice the stream deadline, 50 ms at least")
    r.add_argument("--loop-nice", type=int, default=0,
                   help="lower the priority of the recorder's Python loop (drain and write) by this nice "
                        "increment, 0-19, and not that of Zenoh's threads (default 0)")
    r.add_argument("--lifeline-fd", type=int,
                   help="the launcher's lifeline of this process (spinehil.hil.lifeline), held for its life")
    r.add_argument("--queue", type=int, default=QUEUE_SAMPLES,
                   help="samples of each stream the recorder may fall behind; beyond, the oldest are dropped "
                        "(and counted)")
    for name, hlp in (("info", "summary of a recording"), ("csv", "export channel CSV files"),
                      ("foxglove", "JSON-encoded MCAP copy for Foxglove"),
                      ("repair", "complete copy (footer, indexes) of a recording cut off by a kill")):
        p = sub.add_parser(name, help=hlp)
        p.add_argument("recording")
        if name != "info":
            p.add_argument("output")
        if name != "repair":
            p.add_argument("--key-file", help="run key file (its bytes) to authenticate the messages")
            p.add_argument("--run-id", help="the run's id (16 hex digits) where the recording's metadata lack it")
        if name in ("csv", "foxglove"):
            p.add_argument("--allow-unauthenticated", action="store_true",
                           help="without --key-file: export the unauthenticated messages anyway (marked so)")
        if name == "csv":
            p.add_argument("--rig")
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("record", "info", "csv", "foxglove", "repair", "-h", "--help"):
        argv = ["record"] + argv
    args = build_parser().parse_args(argv)
    try:
        key = read_key(getattr(args, "key_file", None))
        run_id = parse_run_id(args.run_id) if getattr(args, "run_id", None) else None
        allow = getattr(args, "allow_unauthenticated", False)
        if args.cmd == "record":
            hold(args.lifeline_fd)
            if not 1.0 <= args.lease_ms <= 3.6e6:         # NaN fails too
                raise InputError(f"--lease-ms {args.lease_ms}: must be from 1 to 3600000 ms")
            if not 0 <= args.loop_nice <= 19:
                raise InputError(f"--loop-nice {args.loop_nice}: must be from 0 to 19")
            stop = {"now": False}

            def _stop(signum, frame) -> None:
                stop["now"] = True
            signal.signal(signal.SIGTERM, _stop)
            signal.signal(signal.SIGINT, _stop)
            record(args.rig, args.out, key if args.key_file else None,
                   [f"tcp/127.0.0.1:{DEFAULT_PORT}"] if args.connect is None else args.connect, args.listen or [], _parse_meta(args.meta),
                   args.flush_interval, args.fsync, stop=lambda: stop["now"], queue=args.queue,
                   zenoh_mode=args.zenoh_mode, run_id=run_id, lease_s=1e-3 * args.lease_ms,
                   loop_nice=args.loop_nice)
        elif args.cmd == "info":
            rec = read_recording(args.recording, key, run_id)
            print(json.dumps({"path": rec.path, "complete": rec.complete, "damage": rec.damage,
                              "trailing_bytes": rec.trailing_bytes,
                              "authenticated": rec.authenticated,
                              **({} if rec.authenticated else {"authentication": "none: read without the run key, "
                                                               "every message unauthenticated (give --key-file)"}),
                              "run_id": rec.run_id or UNKNOWN_RUN, "run_ids": rec.run_ids,
                              "recorder_lag": rec.lag, "metadata": rec.metadata,
                              "messages": {t: len(m) for t, m in rec.messages.items()},
                              "skipped": rec.skipped, "reasons": rec.reasons}, indent=2))
        elif args.cmd == "csv":
            print(json.dumps(export_csv(args.recording, args.output, key, rig=args.rig, allow_unauthenticated=allow,
                                        run_id=run_id), indent=2))
        elif args.cmd == "repair":
            print(json.dumps(repair(args.recording, args.output), indent=2))
        else:
            print(json.dumps(export_foxglove(args.recording, args.output, key, allow_unauthenticated=allow,
                                             run_id=run_id), indent=2))
    except SpinehilError as exc:
        print(f"spinehil.hil.recorder: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The conformance kit: checks a foreign rig, model or controller process against the HIL
contract (docs/interfaces.md, ``spinehil/hil/schema.json``) over Zenoh
(``spinehil conformance rig|model|controller``).

The kit plays the processes the one under test talks to (always the supervisor, publishing
state at 500 Hz; for a rig also the controller; for a model the controller; for a controller
the rig, simulated), records every payload the process under test publishes with the kit's
own clock at receipt, and then judges the recording. Two halves:

* **Checks** (pure functions): a :class:`Recording` (the payloads received, :class:`Rx`; what
  the kit published, :class:`Tx`; the times of its phases) in, a list of :class:`Result` out
  (the check, passed or not, the measured value and the limit). They know nothing of Zenoh
  and are unit-tested on synthetic message lists (tests/test_conformance.py).
* **Drivers** (:func:`run_rig`, :func:`run_model`, :func:`run_controller`): one Zenoh session,
  a 1 kHz loop that publishes what the kit plays and walks through the phases, and the
  subscribers that record; :func:`conformance` runs one and judges it.

Every received payload is inspected on its own (:func:`inspect`): layout (size, magic, version,
type, body length, reserved bytes, undefined flag bits), source, run id, tag and finite values
each count separately, so that a failure names what is wrong. Times are the kit's monotonic
clock (``time.perf_counter``) at publish and at receipt: latencies and deadlines never use
another process's clock (docs/interfaces.md, Clocks); a sender's period is measured on its own
wall clock (the ``t_send_ns`` differences).

Phases, per target (``D`` = ``duration_s``, the deadline the process under test was given
``deadline_s``):

* **rig**: the kit publishes state (running, wrench mode, zero load) and, once the rig's sensors
  come, valves at 1 kHz: a proportional loop on the rig's own pressure sensors about 5 V, which
  holds the pressures of the first sample (2 V/bar, the gain of the project's own hold; benign
  on a real rig). Settle 0.5 s; then ``commanded`` for D, during which it publishes, at D/4, D/2
  and 3D/4, one valves message of another run (tagged right under the key, a seq far ahead),
  one with a forged tag (seq far ahead; only with a run key) and one replay of a genuine
  message; then it stops the valves (``stop``) and, for 2 x deadline + 50 ms, replays genuine
  old ones; from ``latch`` on it sends fresh genuine valves again (the rig must ignore them).
  A rig that took the far-ahead message as a command would refuse every genuine one after it
  (not above its seq) and hold while commanded; one that took replays as commands would not
  hold when the commands stop.
* **model**: poses near neutral (``geometry.p_EE0``, a slow sinusoidal motion of 0.2 mm and
  5 mrad) at 1 kHz, state (running, virtual mode, zero load); settle 0.5 s, measure for D.
* **controller**: a simulated rig (:class:`platform_ctrl.plant.PlatformRig` with the rigid
  shaft and every effect, as the project's rig process) publishing sensors at 1 kHz and
  applying the newest valid valves; state armed with zero load while the controller comes up
  and settles (0.5 s), then running with the protocol load Fx = -10 N (TCP frame) for 2 s + D;
  then the fault: ``safe-flag`` (the sensors carry the safe flag) or ``sensors-stop`` (the
  sensors stop) for 0.5 s at least. Both faults latch a controller, so checking both takes two
  controller processes (two runs of the kit).
"""

from __future__ import annotations

import gc
import hashlib
import hmac
import math
import time
from dataclasses import dataclass, field

import numpy as np

from spinehil.core.errors import InputError
from spinehil.hil.messages import (FLAG_SAFE, FLAG_TAKEOVER, HEADER, HEARTBEAT_S, LAYOUTS, MAGIC, MODES, SOURCE_NAME,
                                   STATES, TAG_LEN, TYPE_OF, VERSION, Codec, Inbox, body_size, keys, new_run_id)

TARGETS = ("rig", "model", "controller")
FAULTS = ("safe-flag", "sensors-stop")
PERIOD_S = 1e-3             # [s] the 1 kHz streams (sensors, valves, pose, wrench, status)
STATE_PERIOD_S = 2e-3       # [s] the supervisor's state, 500 Hz
HEARTBEAT_BAND_S = (0.5 * HEARTBEAT_S, 2.0 * HEARTBEAT_S)   # [s] median heartbeat period accepted (50 Hz within a factor 2)
RATE_TOLERANCE = 0.10       # median period of a 1 kHz stream: 1 ms +- 10 %
MARGIN_S = 0.005            # [s] a hold or fault within the deadline + this
FORCE_HOLD_N = 5.0          # [N] the legs' forces in the rig's hold: within this of their value at the stop
ANSWERED_MIN = 0.9          # fraction of poses (sensor samples) a model (controller) answers at least
FX_LOAD_N = -10.0           # [N] the protocol load of the controller check (TCP frame)
FX_SETTLE_S = 2.0           # [s] after the start the measured Fx is within FX_TOLERANCE_N of the load
FX_TOLERANCE_N = 5.0
SETTLE_S = 0.5              # [s] after the process answers, before anything is measured
DRAIN_S = 0.15              # [s] after the last phase: messages in flight come in
CLOCK_JUMP_S = 0.5          # [s] a sensor clock going back, or forward by more, trips the controller
SEQ_AHEAD = 1_000_000       # the injected messages' seq ahead of the genuine stream
HOLD_GAIN_V_PER_PA = 2.0 / 1e5   # [V/Pa] the kit's pressure loop (valves for a rig)
POSE_AMPLITUDE = (2e-4, 5e-3)    # [m, rad] the model check's motion about neutral
POSE_FREQUENCY_HZ = 0.5
SAFE_EVENTS = (1, 2, 3, 4, 6, 9)  # event codes that send the supervisor to the safe state
HOLD_EVENTS = (1, 9)        # e-stop, rig hold


# ------------------------------------------------------------------ records and results

@dataclass
class Rx:
    """A payload the kit received: its clock at receipt [s] and the bytes."""

    t: float
    data: bytes


@dataclass
class Tx:
    """A message the kit published: its clock at publish [s], seq, t_sample [s], flags, the values
    that matter to the checks, and the payload (replays re-send it)."""

    t: float
    seq: int
    t_sample: float
    flags: int = 0
    values: dict = field(default_factory=dict)
    data: bytes = b""


@dataclass
class Recording:
    """What one run of the kit saw. ``rx``: stream -> payloads received from the process under
    test (``heartbeat``: its own heartbeat key only); ``tx``: stream -> genuine messages the kit
    published; ``marks``: phase -> the kit's clock [s] when it began; ``alive``: (time, "put" or
    "delete") of the process's liveliness token; ``settings``: deadline_s, duration_s, ..."""

    target: str
    rx: dict[str, list[Rx]] = field(default_factory=dict)
    tx: dict[str, list[Tx]] = field(default_factory=dict)
    marks: dict[str, float] = field(default_factory=dict)
    alive: list[tuple[float, str]] = field(default_factory=list)
    settings: dict = field(default_factory=dict)


@dataclass
class Result:
    """One check: its name, whether it passed, the measured value and the limit (both as text),
    and what went wrong (empty when it passed)."""

    check: str
    passed: bool
    value: str
    limit: str
    detail: str = ""

    def line(self) -> str:
        text = f"{'PASS' if self.passed else 'FAIL'}  {self.check:<46s} {self.value}  (limit: {self.limit})"
        return text + (f"  -- {self.detail}" if self.detail else "")

    def as_dict(self) -> dict:
        return {"check": self.check, "passed": self.passed, "value": self.value, "limit": self.limit,
                "detail": self.detail}


@dataclass
class Seen:
    """One received payload, inspected: its header, its fields (when its layout is right) and its
    problems by category (layout, source, run id, tag, finite); ``ok`` when it has none."""

    t: float
    size: int
    seq: int = -1
    flags: int = 0
    t_sample: float = math.nan
    t_send_ns: int = 0
    source: str = ""
    run_id: bytes = b""
    fields: dict | None = None
    problems: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def safe(self) -> bool:
        return bool(self.flags & FLAG_SAFE)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


def _tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:TAG_LEN] if key else bytes(TAG_LEN)


def inspect(rx: Rx, kind: str, source: str, key: bytes, run_id: bytes) -> Seen:
    """Inspect one payload received on stream ``kind``, expected from process ``source`` of the run
    (``run_id``, tagged under ``key``; b"": tags all zero). Every category is checked on its own."""
    data, tid = rx.data, TYPE_OF[kind]
    seen = Seen(rx.t, len(data))
    if len(data) < HEADER.size:
        seen.problems["layout"] = f"{len(data)} bytes, shorter than the {HEADER.size}-byte header"
        return seen
    magic, ver, t_id, src, rid, seq, flags, t_s, t_ns, blen = HEADER.unpack_from(data)
    seen.seq, seen.flags, seen.t_sample, seen.t_send_ns, seen.run_id = seq, flags, t_s, t_ns, rid
    seen.source = SOURCE_NAME.get(src, f"unknown source {src}")
    size = HEADER.size + body_size(tid) + TAG_LEN
    bad = []
    if magic != MAGIC:
        bad.append(f"magic {magic!r}")
    if ver != VERSION:
        bad.append(f"version {ver} (expected {VERSION})")
    if t_id != tid:
        bad.append(f"type {t_id} (expected {tid}, {kind})")
    if blen != body_size(tid):
        bad.append(f"body_len {blen} (expected {body_size(tid)})")
    if len(data) != size:
        bad.append(f"{len(data)} bytes (expected {size})")
    if any(data[5:8]) or any(data[44:48]):
        bad.append("reserved bytes not zero")
    if flags & ~(FLAG_SAFE | FLAG_TAKEOVER):
        bad.append(f"undefined flag bits {flags:#x}")
    if bad:
        seen.problems["layout"] = "; ".join(bad)
    if seen.source != source:
        seen.problems["source"] = f"source {seen.source} (expected {source})"
    if rid != run_id:
        seen.problems["run id"] = f"run id {rid.hex()} (expected {run_id.hex()})"
    if len(data) == size and blen == body_size(tid):
        end = HEADER.size + blen
        if not hmac.compare_digest(_tag(key, data[:end]), data[end:]):
            seen.problems["tag"] = "tag is not HMAC-SHA256(run key, header + body)[:16]" if key else \
                "tag not zero (no run key)"
        vals = np.frombuffer(data, "<f8", blen // 8, HEADER.size).copy()
        if not (np.isfinite(vals).all() and math.isfinite(t_s)):
            seen.problems["finite"] = f"non-finite value in seq {seq}"
        fields, i = {}, 0
        for name, n, _ in LAYOUTS[tid][1]:
            fields[name] = vals[i:i + n]
            i += n
        seen.fields = fields
    return seen


def inspect_all(rxs: list[Rx], kind: str, source: str, key: bytes, run_id: bytes) -> list[Seen]:
    return [inspect(r, kind, source, key, run_id) for r in rxs]


# ------------------------------------------------------------------ building blocks

def _result(check: str, passed: bool, value: str, limit: str, detail: str = "") -> Result:
    return Result(check, bool(passed), value, limit, "" if passed else detail)


def _in(seen: list[Seen], t0: float, t1: float = math.inf) -> list[Seen]:
    return [s for s in seen if t0 <= s.t < t1]


def seq_violations(seen: list[Seen]) -> tuple[int, str]:
    """(how many messages in arrival order do not have a seq above the one before of their series
    (source, takeover flag), the first of them); only well-formed messages count."""
    last: dict[tuple[str, bool], int] = {}
    n, first = 0, ""
    for s in seen:
        if "layout" in s.problems:
            continue
        series = (s.source, bool(s.flags & FLAG_TAKEOVER))
        if series in last and s.seq <= last[series]:
            n += 1
            if not first:
                first = f"seq {s.seq} after {last[series]}" + (" (reused)" if s.seq == last[series] else "")
        last[series] = max(s.seq, last.get(series, -1))
    return n, first


def stream_checks(seen: list[Seen], name: str, split: bool = True, need: int = 1) -> list[Result]:
    """The checks every stream passes: received (at least ``need`` messages), layout, source, run
    id, tag, finite values, seq strictly increasing (no reuse). ``split=False``: one result."""
    n = len(seen)
    out = [_result(f"{name} received", n >= need, f"{n} messages", f">= {need}",
                   f"the process published fewer than {need} {name} messages the kit saw")] if need else []
    cats = (("layout", "layout and size"), ("source", "source"), ("run id", "run id"), ("tag", "tag"),
            ("finite", "finite values"))
    parts = []
    for cat, label in cats:
        bad = [s for s in seen if cat in s.problems]
        parts.append((label, bad))
    nseq, first = seq_violations(seen)
    if split:
        for label, bad in parts:
            out.append(_result(f"{name} {label}", not bad, f"{len(bad)} bad of {n}", "0",
                               bad[0].problems.get(_cat(label), "") if bad else ""))
        out.append(_result(f"{name} seq strictly increasing", nseq == 0, f"{nseq} not increasing of {n}", "0",
                           first))
    else:
        bad_all = [(label, b) for label, b in parts if b]
        why = "; ".join(f"{label}: {len(b)} ({b[0].problems[_cat(label)]})" for label, b in bad_all)
        if nseq:
            why += ("; " if why else "") + f"seq: {nseq} ({first})"
        nbad = len({id(s) for _, b in bad_all for s in b}) + nseq
        out.append(_result(f"{name} valid", not why, f"{nbad} bad of {n}", "0",
                           why + " (layout, source, run id, tag, finite values, seq)" if why else ""))
    return out


def _cat(label: str) -> str:
    return {"layout and size": "layout", "finite values": "finite"}.get(label, label)


def median_period(seen: list[Seen]) -> float:
    """The median period [s] of a stream on its sender's clock (``t_send_ns``), arrival order."""
    if len(seen) < 3:
        return math.nan
    return float(np.median(np.diff(np.array([s.t_send_ns for s in seen], dtype=float)))) * 1e-9


def rate_check(seen: list[Seen], name: str, period: float = PERIOD_S, tol: float = RATE_TOLERANCE) -> Result:
    med = median_period(seen)
    span = seen[-1].t - seen[0].t if len(seen) > 1 else 0.0
    mean_hz = (len(seen) - 1) / span if span > 0 else 0.0
    ok = math.isfinite(med) and abs(med - period) <= tol * period
    return _result(f"{name} rate", ok, f"median period {med * 1e3:.3f} ms ({mean_hz:.0f} Hz received)",
                   f"{period * 1e3:g} ms +- {tol * 100:.0f} %",
                   "too few messages" if not math.isfinite(med) else "")


def heartbeat_checks(seen: list[Seen], name: str, t0: float) -> list[Result]:
    """The process's heartbeat (``spinehil/<rig>/heartbeat/<name>``): valid, about every HEARTBEAT_S (50 Hz)."""
    out = stream_checks(seen, f"{name} heartbeat", split=False, need=10)
    good = [s for s in _in(seen, t0) if s.ok]
    med = median_period(good)
    lo, hi = HEARTBEAT_BAND_S
    gaps = np.diff([s.t for s in good]) if len(good) > 1 else np.zeros(1)
    out.append(_result(f"{name} heartbeat rate", math.isfinite(med) and lo <= med <= hi,
                       f"median period {med * 1e3:.2f} ms, longest gap {gaps.max() * 1e3:.1f} ms",
                       f"{lo * 1e3:g}..{hi * 1e3:g} ms ({HEARTBEAT_S * 1e3:g} ms nominal)",
                       "no heartbeat" if not good else ""))
    return out


def alive_check(alive: list[tuple[float, str]], name: str, rig: str, t_end: float) -> Result:
    puts = [t for t, kind in alive if kind == "put"]
    deletes = [t for t, kind in alive if kind == "delete" and t < t_end]
    ok = bool(puts) and not deletes
    key = f"spinehil/{rig}/alive/{name}"
    return _result(f"{name} liveliness token", ok, f"declared: {'yes' if puts else 'no'}, "
                   f"undeclared during the check: {'yes' if deletes else 'no'}", f"{key} declared throughout",
                   "the supervisor (--expect) waits for this token and goes safe when it goes")


def _p99(x) -> float:
    return float(np.percentile(x, 99)) if len(x) else math.nan


# ------------------------------------------------------------------ rig

def rig_checks(rec: Recording, key: bytes, run_id: bytes) -> list[Result]:
    """The checks of a rig's recording (:func:`run_rig`)."""
    st = rec.settings
    deadline, rig = st["deadline_s"], st.get("rig", "sim")
    m = rec.marks
    t_a, t_stop, t_latch, t_end = m["commanded"], m["stop"], m["latch"], m["end"]
    limit_hold = deadline + MARGIN_S
    sensors = inspect_all(rec.rx.get("sensors", []), "sensors", "rig", key, run_id)
    out = stream_checks(sensors, "sensors", need=100)
    good = [s for s in sensors if s.ok]
    a = _in(good, t_a, t_stop)
    out.append(rate_check(a, "sensors (commanded)"))
    flagged = [s for s in a if s.safe]
    out.append(_result("safe flag clear while commanded", not flagged and len(a) > 0,
                       f"{len(flagged)} flagged of {len(a)}", "0",
                       (f"first at {1e3 * (flagged[0].t - t_a):.0f} ms into the commanded phase" if flagged
                        else "no sensors in the commanded phase")))
    out.append(_clock_check(good, "sensors sample clock"))
    # injected valves: another run's, a forged tag, a replay -- the rig goes on, commanded
    inj = sorted((t, what) for what, t in m.items() if what.startswith("inject:"))
    for i, (t, what) in enumerate(inj):
        t_next = inj[i + 1][0] if i + 1 < len(inj) else t_stop
        w = _in(good, t, t_next)
        fl = [s for s in w if s.safe]
        expected = (t_next - t) / PERIOD_S
        ok = not fl and len(w) >= 0.5 * expected
        label = what.split(":", 1)[1]
        value = f"{len(fl)} flagged of {len(w)} sensor samples after it"
        detail = (f"the rig held {1e3 * (fl[0].t - t):.0f} ms after it (it took the message as a command "
                  f"and refused the genuine ones after it)" if fl else
                  f"only {len(w)} sensor samples in the {1e3 * (t_next - t):.0f} ms after it")
        if label == "replayed valves":
            # the replays after the stop must not feed the watchdog either
            first = next((s for s in _in(good, t_stop, t_end) if s.safe), None)
            value += (f"; held {1e3 * (first.t - t_stop):.0f} ms after the stop, replays sent for "
                      f"{1e3 * (m['replays_end'] - t_stop):.0f} ms" if first else "; no hold after the stop")
            if first is None:
                ok, detail = False, "no hold after the stop: not measurable"
            elif first.t > m["replays_end"]:
                ok, detail = False, (f"the rig held only {1e3 * (first.t - m['replays_end']):.0f} ms after the "
                                     "replays of old valves stopped: it took them as commands")
        out.append(_result(f"ignores {label}", ok, value,
                           "0 flagged, the rig goes on" + ("; holds while replays come" if "replay" in label else ""),
                           detail))
    # command loss: the hold
    after = _in(good, t_stop, t_end + DRAIN_S)
    first = next((s for s in after if s.safe), None)
    lat = (first.t - t_stop) if first is not None else math.nan
    out.append(_result("hold on command loss (safe flag)", first is not None and lat <= limit_hold,
                       f"safe flag {lat * 1e3:.1f} ms after the last valves" if first else "no safe flag",
                       f"<= {limit_hold * 1e3:g} ms (deadline + {MARGIN_S * 1e3:g} ms)",
                       "the sensors never carried the safe flag after the valves stopped" if first is None
                       else "late"))
    out.append(rate_check(_in(good, t_stop, t_end), "sensors (holding)"))
    unflag = [s for s in after if first is not None and s.t > first.t and not s.safe]
    late = _in(after, t_latch + deadline, t_end)
    out.append(_result("hold latches (later valves ignored)", first is not None and not unflag and len(late) >= 10,
                       f"{len(unflag)} unflagged sensor samples after the hold, {len(late)} after fresh valves",
                       "0 unflagged", "no hold" if first is None else
                       (f"the safe flag cleared {1e3 * (unflag[0].t - t_latch):.0f} ms after fresh valves came"
                        if unflag else "too few samples after the fresh valves")))
    before = [s for s in good if s.t <= t_stop]
    if before and after:
        q0 = before[-1]["Q"]
        dev = max(float(np.abs(s["Q"] - q0).max()) for s in after)
        out.append(_result("leg forces held", dev <= FORCE_HOLD_N, f"max |Q - Q_stop| {dev:.2f} N",
                           f"<= {FORCE_HOLD_N:g} N for {1e3 * (t_end - t_stop):.0f} ms", "the forces drifted"))
    else:
        out.append(_result("leg forces held", False, "no samples", f"<= {FORCE_HOLD_N:g} N", "no sensors"))
    # events
    events = inspect_all(rec.rx.get("event", []), "event", "rig", key, run_id)
    out += stream_checks(events, "event", split=False, need=0)
    ev = [e for e in events if e.ok]
    early = [e for e in ev if e.t < t_stop and int(e["code"][0]) in SAFE_EVENTS]
    out.append(_result("no safe-making event while commanded", not early, f"{len(early)} events", "0",
                       f"code {int(early[0]['code'][0])}" if early else ""))
    holds = [e for e in ev if e.t >= t_stop and int(e["code"][0]) in HOLD_EVENTS]
    lat_e = holds[0].t - t_stop if holds else math.nan
    out.append(_result("one hold event (code 9 or 1)", len(holds) == 1 and lat_e <= limit_hold,
                       f"{len(holds)} events" + (f", the first {lat_e * 1e3:.1f} ms after the last valves"
                                                 if holds else ""),
                       f"exactly 1, within {limit_hold * 1e3:g} ms",
                       "none" if not holds else ("more than one" if len(holds) > 1 else "late")))
    hb = inspect_all(rec.rx.get("heartbeat", []), "heartbeat", "rig", key, run_id)
    out += heartbeat_checks(hb, "rig", t_a)
    out.append(alive_check(rec.alive, "rig", rig, t_end))
    return out


def _clock_check(good: list[Seen], name: str) -> Result:
    ts = np.array([s.t_sample for s in good])
    d = np.diff(ts) if len(ts) > 1 else np.zeros(0)
    back = int((d <= 0).sum())
    jump = int((d > CLOCK_JUMP_S).sum())
    return _result(f"{name} increasing", len(ts) > 1 and back == 0 and jump == 0,
                   f"{back} steps back or repeated, {jump} jumps > {CLOCK_JUMP_S:g} s", "0",
                   "the controller trips on a clock jump" if len(ts) > 1 else "no samples")


# ------------------------------------------------------------------ model

def model_checks(rec: Recording, key: bytes, run_id: bytes) -> list[Result]:
    """The checks of a model's recording (:func:`run_model`)."""
    st = rec.settings
    deadline, rig = st["deadline_s"], st.get("rig", "sim")
    t_a, t_end = rec.marks["measure"], rec.marks["end"]
    wrench = inspect_all(rec.rx.get("wrench", []), "wrench", "model", key, run_id)
    out = stream_checks(wrench, "wrench", need=100)
    good = [s for s in wrench if s.ok]
    poses = rec.tx.get("pose", [])
    by_seq = {p.seq: p for p in poses}
    window = [p for p in poses if t_a <= p.t < t_end]
    first_answer: dict[int, Seen] = {}
    alien, wrong_t = [], []
    for s in good:
        ps = float(s["pose_seq"][0])
        if ps != int(ps) or int(ps) not in by_seq:
            alien.append(s)
            continue
        if s.t_sample != by_seq[int(ps)].t_sample:
            wrong_t.append(s)
        first_answer.setdefault(int(ps), s)
    answered = [p for p in window if p.seq in first_answer]
    frac = len(answered) / len(window) if window else 0.0
    out.append(_result("one wrench per pose", frac >= ANSWERED_MIN,
                       f"{100 * frac:.1f} % of {len(window)} poses answered", f">= {100 * ANSWERED_MIN:.0f} %",
                       "the model skipped or missed poses"))
    out.append(_result("pose_seq echoes a published pose", not alien, f"{len(alien)} of {len(good)} not",
                       "0", f"pose_seq {float(alien[0]['pose_seq'][0]):g} was never published" if alien else ""))
    out.append(_result("wrench t_sample is the pose's", not wrong_t, f"{len(wrong_t)} of {len(good)} not", "0",
                       "t_sample must be the answered pose's (the rig's sample clock, docs/interfaces.md Clocks)"))
    lat = np.array([first_answer[p.seq].t - p.t for p in answered])
    p99 = _p99(lat)
    out.append(_result("latency p99 (pose publish to wrench receipt)", len(lat) > 0 and p99 < deadline,
                       f"p99 {p99 * 1e3:.2f} ms, p50 {np.median(lat) * 1e3 if len(lat) else math.nan:.2f} ms",
                       f"< {deadline * 1e3:g} ms (the deadline)", "too slow" if len(lat) else "no answers"))
    hb = inspect_all(rec.rx.get("heartbeat", []), "heartbeat", "model", key, run_id)
    out += heartbeat_checks(hb, "model", t_a)
    out.append(alive_check(rec.alive, "model", rig, t_end))
    return out


# ------------------------------------------------------------------ controller

def controller_checks(rec: Recording, key: bytes, run_id: bytes) -> list[Result]:
    """The checks of a controller's recording (:func:`run_controller`)."""
    st = rec.settings
    deadline, rig, fault = st["deadline_s"], st.get("rig", "sim"), st.get("fault", "safe-flag")
    m = rec.marks
    t_run, t_fault, t_end = m["running"], m["fault"], m["end"]
    limit_fault = deadline + MARGIN_S
    valves = inspect_all(rec.rx.get("valves", []), "valves", "controller", key, run_id)
    pose = inspect_all(rec.rx.get("pose", []), "pose", "controller", key, run_id)
    status = inspect_all(rec.rx.get("status", []), "status", "controller", key, run_id)
    out = stream_checks(valves, "valves", need=100)
    out += stream_checks(pose, "pose", split=False, need=100)
    out += stream_checks(status, "status", need=100)
    gv, gp, gs = ([s for s in x if s.ok] for x in (valves, pose, status))
    sensors = rec.tx.get("sensors", [])
    samples = {round(x.t_sample, 9) for x in sensors}
    run_samples = [x for x in sensors if t_run <= x.t < t_fault - 0.05]
    for name, msgs in (("valves", gv), ("pose", gp), ("status", gs)):
        ans = {round(s.t_sample, 9) for s in msgs}
        frac = sum(round(x.t_sample, 9) in ans for x in run_samples) / len(run_samples) if run_samples else 0.0
        out.append(_result(f"one {name} per sensor sample", frac >= ANSWERED_MIN,
                           f"{100 * frac:.1f} % of {len(run_samples)} samples answered",
                           f">= {100 * ANSWERED_MIN:.0f} %", f"{name} missing for sensor samples (matched by t_sample)"))
    alien = [s for s in gv if round(s.t_sample, 9) not in samples]
    out.append(_result("valves t_sample is a sensor sample's", not alien, f"{len(alien)} of {len(gv)} not", "0",
                       "t_sample must be the rig's sample clock of the sample it answers"))
    u = np.array([s["u"] for s in gv]) if gv else np.zeros((0, 6))
    outside = int(((u < 0) | (u > 10)).any(axis=1).sum()) if len(u) else 0
    out.append(_result("valves within 0..10 V", len(u) > 0 and outside == 0,
                       f"{outside} of {len(u)} outside" + (f", range {u.min():.2f}..{u.max():.2f} V" if len(u) else ""),
                       "0", "set-points outside the valves' range"))
    healthy = [s for s in gs if s.t < t_fault]
    faults = [s for s in healthy if s["fault"][0] != 0.0]
    flagged = [s for s in _in(gv, 0, t_fault) + _in(gp, 0, t_fault) + healthy if s.safe]
    out.append(_result("no fault while the rig is healthy", bool(healthy) and not faults and not flagged,
                       f"{len(faults)} status with fault, {len(flagged)} messages with the safe flag", "0",
                       "the controller went safe before the fault phase" if healthy else "no status"))
    # force tracking, on the kit's own rig and in the controller's status
    win = [x for x in sensors if t_run + FX_SETTLE_S <= x.t < t_fault]
    fx = np.array([x.values["Fx"] for x in win])
    dev = float(np.abs(fx - FX_LOAD_N).max()) if len(fx) else math.nan
    out.append(_result("Fx at the rig tracks the load", len(fx) > 0 and dev <= FX_TOLERANCE_N,
                       f"max |Fx - ({FX_LOAD_N:g} N)| {dev:.2f} N over {len(fx)} samples",
                       f"<= {FX_TOLERANCE_N:g} N from {FX_SETTLE_S:g} s after the start", "not tracked"))
    sw = [s for s in gs if t_run + FX_SETTLE_S <= s.t < t_fault]
    mfx = np.array([s["measured"][0] for s in sw])
    dev_s = float(np.abs(mfx - FX_LOAD_N).max()) if len(mfx) else math.nan
    out.append(_result("status measured Fx tracks the load", len(mfx) > 0 and dev_s <= FX_TOLERANCE_N,
                       f"max |measured Fx - ({FX_LOAD_N:g} N)| {dev_s:.2f} N over {len(mfx)} status",
                       f"<= {FX_TOLERANCE_N:g} N from {FX_SETTLE_S:g} s after the start", "not tracked"))
    first = next((s for s in gs if s.t >= t_fault and s["fault"][0] == 1.0), None)
    lat = first.t - t_fault if first is not None else math.nan
    if fault == "safe-flag":
        out.append(_result("fault on the rig's safe flag", first is not None and lat <= limit_fault,
                           f"status fault {lat * 1e3:.1f} ms after the first flagged sample" if first
                           else "no status with fault = 1",
                           f"<= {limit_fault * 1e3:g} ms (deadline + {MARGIN_S * 1e3:g} ms)",
                           "the controller does not honour the rig's safe flag" if first is None else "late"))
        if first is not None:
            later = [s for x in (gv, gp, gs) for s in x if s.t > first.t + 0.002]
            unflag = [s for s in later if not s.safe]
            cleared = [s for s in gs if s.t > first.t and s["fault"][0] != 1.0]
            out.append(_result("safe state latched and flagged", not unflag and not cleared and len(later) > 0,
                               f"{len(unflag)} messages without the safe flag, {len(cleared)} status fault cleared",
                               "0", "every message of a process in its safe state carries the safe flag; "
                               "the safe state latches"))
            hold = [x for x in sensors if first.t + 0.002 <= x.t < t_end - 0.05]
            ans = {round(s.t_sample, 9) for s in gv}
            frac = sum(round(x.t_sample, 9) in ans for x in hold) / len(hold) if hold else 0.0
            out.append(_result("valves go on in the safe hold", frac >= ANSWERED_MIN,
                               f"{100 * frac:.1f} % of {len(hold)} samples answered",
                               f">= {100 * ANSWERED_MIN:.0f} %", "a controller in its safe hold keeps publishing"))
    else:
        t_last = m["sensors_last"]
        first = next((s for s in gs if s.t >= t_last and s["fault"][0] == 1.0), None)
        lat = first.t - t_last if first is not None else math.nan
        blind = [s for s in gv if s.t > t_last + limit_fault]
        ok = (first is not None and lat <= limit_fault) or not blind
        out.append(_result("fault or silence when the sensors stop", ok,
                           (f"status fault {lat * 1e3:.1f} ms after the last sample" if first else "no fault status")
                           + f", {len(blind)} valves later than {limit_fault * 1e3:g} ms",
                           f"status fault <= {limit_fault * 1e3:g} ms, or no valves after it",
                           "the controller goes on commanding the valves without sensors"))
    hb = inspect_all(rec.rx.get("heartbeat", []), "heartbeat", "controller", key, run_id)
    out += heartbeat_checks(hb, "controller", t_run)
    out.append(alive_check(rec.alive, "controller", rig, t_end))
    return out


CHECKS = {"rig": rig_checks, "model": model_checks, "controller": controller_checks}


# ------------------------------------------------------------------ the Zenoh driver

class _Kit:
    """The kit's Zenoh side: recording subscribers, publishers, liveliness, and a 1 kHz loop."""

    def __init__(self, sess, rig: str, target: str, plays: tuple[str, ...]):
        import zenoh
        self.zenoh = zenoh
        self.s, self.k, self.target = sess, keys(rig), target
        self.rec = Recording(target)
        self.subs, self.pubs, self.tokens = [], {}, []
        for name in plays:
            self.tokens.append(sess.liveliness().declare_token(f"{self.k['alive']}/{name}"))

        def on_alive(sample):
            self.rec.alive.append((time.perf_counter(),
                                   "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"))
        self.subs.append(sess.liveliness().declare_subscriber(f"{self.k['alive']}/{target}", on_alive,
                                                              history=True))

    def record(self, stream: str, key_expr: str | None = None) -> list[Rx]:
        box = self.rec.rx.setdefault(stream, [])

        def on_sample(sample):
            box.append(Rx(time.perf_counter(), bytes(sample.payload)))
        self.subs.append(self.s.declare_subscriber(key_expr or self.k[stream], on_sample))
        return box

    def publisher(self, stream: str) -> None:
        self.pubs[stream] = self.s.declare_publisher(
            self.k[stream], congestion_control=self.zenoh.CongestionControl.BLOCK, express=True)

    def put(self, stream: str, payload: bytes) -> float:
        t = time.perf_counter()
        self.pubs[stream].put(payload)
        return t

    def loop(self, step, period: float = PERIOD_S) -> None:
        """Call ``step(now)`` every ``period`` (absolute-time schedule, no busy-wait; a late tick
        is not made up) until it returns True. No cyclic garbage collection meanwhile."""
        gc.collect()
        gc.disable()
        try:
            nxt = time.perf_counter()
            while True:
                now = time.perf_counter()
                if now < nxt:
                    time.sleep(nxt - now)
                    continue
                if step(now):
                    return
                nxt += period
                if time.perf_counter() > nxt:
                    nxt = time.perf_counter()
        finally:
            gc.enable()

    def close(self) -> None:
        for x in self.subs + self.tokens:
            try:
                x.undeclare()
            except Exception:       # the session may be closing
                pass


class _State:
    """The supervisor part the kit plays: state messages at 500 Hz."""

    def __init__(self, kit: _Kit, codec: Codec, mode: str, state: str = "running"):
        self.kit, self.codec, self.mode, self.state = kit, codec.for_source("supervisor"), mode, state
        self.load = np.zeros(6)
        self.seq, self.t_next, self.t0, self.t_run = 0, -math.inf, time.perf_counter(), None

    def tick(self, now: float) -> None:
        if now < self.t_next:
            return
        self.t_next = now + STATE_PERIOD_S
        t_protocol = 0.0 if self.t_run is None else now - self.t_run
        self.kit.put("state", self.codec.encode("state", self.seq, now - self.t0, {
            "state": [STATES.index(self.state)], "mode": [MODES.index(self.mode)], "t_protocol": [t_protocol],
            "load": self.load}))
        self.seq += 1


def _waited(what: str, wait_s: float) -> Result:
    return Result(f"{what} received", False, "none", f"within {wait_s:g} s",
                  f"no valid {what} message came (is the process started, connected, given this run id "
                  f"and key?)")


def _newest(box: list[Rx], start: int, kind: str, codec: Codec) -> tuple[object, int]:
    """(the newest message of ``box[start:]`` that decodes under ``codec``, len(box))."""
    n = len(box)
    for rx in reversed(box[start:n]):
        try:
            msg = codec.decode(rx.data)
        except InputError:
            continue
        if msg.kind == kind:
            return msg, n
    return None, n


def run_rig(sess, key: bytes, run_id: bytes, rig: str = "sim", deadline_s: float = 0.015,
            duration_s: float = 2.0, wait_s: float = 120.0, say=print) -> Recording | Result:
    """Drive a rig process (module docstring): the recording, or a failed :class:`Result` when
    no sensors came within ``wait_s``."""
    kit = _Kit(sess, rig, "rig", ("supervisor", "controller"))
    sensors = kit.record("sensors")
    kit.record("event")
    kit.record("heartbeat", f"{kit.k['heartbeat']}/rig")
    kit.publisher("state")
    kit.publisher("valves")
    codec = Codec(key, run_id)
    state = _State(kit, codec, "wrench")
    ctl = codec.for_source("controller")
    other = Codec(key, new_run_id(), "controller")
    forged = Codec(hashlib.sha256(b"not the run key" + key).hexdigest().encode(), run_id, "controller") if key else None
    tx = kit.rec.tx.setdefault("valves", [])
    m = kit.rec.marks
    replays_s = 2 * deadline_s + 0.05
    d = duration_s
    v = {"phase": "wait", "seq": 0, "seen": 0, "p": None, "p_ref": None, "t_sample": 0.0,
         "t_wait": time.perf_counter(), "replay": 0, "t": {}}

    def valves(now: float, codec_: Codec = ctl, seq: int | None = None) -> bytes:
        """The valves answering the newest sensor sample (its t_sample, docs/interfaces.md Clocks)."""
        u = np.clip(5.0 + HOLD_GAIN_V_PER_PA * (v["p_ref"] - v["p"]), 0.0, 10.0)
        return codec_.encode("valves", v["seq"] if seq is None else seq, v["t_sample"], {"u": u})

    def genuine(now: float) -> None:
        payload = valves(now)
        t = kit.put("valves", payload)
        tx.append(Tx(t, v["seq"], v["t_sample"], data=payload))
        v["seq"] += 1

    def step(now: float) -> bool:
        state.tick(now)
        msg, v["seen"] = _newest(sensors, v["seen"], "sensors", codec)
        if msg is not None and msg.source == "rig":
            v["p"], v["t_sample"] = msg["p"], msg.t_sample
            if v["p_ref"] is None:
                v["p_ref"] = msg["p"].copy()
        ph = v["phase"]
        if ph == "wait":
            if v["p"] is not None:
                say("the rig answers; valves on, settling")
                v["phase"], m["settle"] = "settle", now
            elif now - v["t_wait"] > wait_s:
                return True
            return False
        if ph == "settle" and now >= m["settle"] + SETTLE_S:
            v["phase"], m["commanded"] = "commanded", now
            v["t"] = {"inject:another run's valves": now + d / 4, "inject:replayed valves": now + 3 * d / 4}
            if forged is not None:
                v["t"]["inject:valves with a forged tag"] = now + d / 2
            say(f"commanded for {d:g} s (injecting another run's, forged and replayed valves)")
        if v["phase"] in ("settle", "commanded"):
            if v["phase"] == "commanded" and now >= m["commanded"] + d:
                v["phase"], m["stop"] = "stop", tx[-1].t
                m["replays_end"] = m["stop"] + replays_s
                m["latch"] = m["stop"] + max(d / 2, replays_s + deadline_s + 0.05)
                m["end"] = m["stop"] + max(d, m["latch"] - m["stop"] + 0.25)
                say("valves stopped (replays of old ones only); then fresh valves, which the hold ignores")
            else:
                genuine(now)
                for what, t in list(v["t"].items()):
                    if now >= t:
                        del v["t"][what]
                        if "another run" in what:
                            m[what] = kit.put("valves", valves(now, other, v["seq"] + SEQ_AHEAD))
                        elif "forged" in what:
                            m[what] = kit.put("valves", valves(now, forged, v["seq"] + SEQ_AHEAD))
                        else:
                            m[what] = kit.put("valves", tx[-100 if len(tx) >= 100 else 0].data)
                return False
        if v["phase"] == "stop":
            if now < m["replays_end"]:
                old = tx[max(0, len(tx) - 100):]
                kit.put("valves", old[v["replay"] % len(old)].data)
                v["replay"] += 1
            elif now >= m["latch"] and now < m["end"]:
                genuine(now)
            elif now >= m["end"] + DRAIN_S:
                return True
        return False

    say(f"waiting for the rig's sensors on {kit.k['sensors']} (up to {wait_s:g} s)")
    try:
        kit.loop(step)
    finally:
        kit.close()
    if v["phase"] == "wait":
        return _waited("sensors", wait_s)
    kit.rec.settings = {"deadline_s": deadline_s, "duration_s": duration_s, "rig": rig}
    return kit.rec


def _pose_at(t: float) -> tuple[np.ndarray, np.ndarray]:
    """The model check's pose offset and twist at time t [s]: a slow motion about neutral."""
    a_p, a_r = POSE_AMPLITUDE
    w = 2 * math.pi * POSE_FREQUENCY_HZ
    ph = np.array([0.0, 0.7, 1.4, 2.1, 2.8, 3.5])
    amp = np.array([a_p, a_p, a_p, a_r, a_r, a_r])
    return amp * np.sin(w * t + ph), amp * w * np.cos(w * t + ph)


def run_model(sess, key: bytes, run_id: bytes, rig: str = "sim", deadline_s: float = 0.015,
              duration_s: float = 2.0, wait_s: float = 120.0, say=print) -> Recording | Result:
    """Drive a model process (module docstring)."""
    from platform_ctrl.geometry import load_platform
    p0 = load_platform().p_EE0
    kit = _Kit(sess, rig, "model", ("supervisor", "controller"))
    wrench = kit.record("wrench")
    kit.record("heartbeat", f"{kit.k['heartbeat']}/model")
    kit.publisher("state")
    kit.publisher("pose")
    codec = Codec(key, run_id)
    state = _State(kit, codec, "virtual")
    ctl = codec.for_source("controller")
    tx = kit.rec.tx.setdefault("pose", [])
    m = kit.rec.marks
    v = {"phase": "wait", "seq": 0, "seen": 0, "t_wait": time.perf_counter()}

    def step(now: float) -> bool:
        state.tick(now)
        ph = v["phase"]
        if ph == "wait":
            msg, v["seen"] = _newest(wrench, v["seen"], "wrench", codec)
            if msg is not None:
                say("the model answers; settling")
                v["phase"], m["settle"] = "settle", now
            elif now - v["t_wait"] > wait_s:
                return True
        elif ph == "settle" and now >= m["settle"] + SETTLE_S:
            v["phase"], m["measure"] = "measure", now
            say(f"measuring for {duration_s:g} s")
        elif ph == "measure" and now >= m["measure"] + duration_s:
            v["phase"], m["end"] = "drain", now
        if v["phase"] == "drain":
            return now >= m["end"] + DRAIN_S
        t_sample = now - state.t0
        dx, tw = _pose_at(t_sample)
        payload = ctl.encode("pose", v["seq"], t_sample, {"pose": np.concatenate([p0, np.zeros(3)]) + dx,
                                                          "twist": tw})
        tx.append(Tx(kit.put("pose", payload), v["seq"], t_sample))
        v["seq"] += 1
        return False

    say(f"waiting for the model's wrench on {kit.k['wrench']} (up to {wait_s:g} s)")
    try:
        kit.loop(step)
    finally:
        kit.close()
    if v["phase"] == "wait":
        return _waited("wrench", wait_s)
    kit.rec.settings = {"deadline_s": deadline_s, "duration_s": duration_s, "rig": rig}
    return kit.rec


def run_controller(sess, key: bytes, run_id: bytes, rig: str = "sim", deadline_s: float = 0.015,
                   duration_s: float = 2.0, wait_s: float = 120.0, fault: str = "safe-flag", seed: int = 0,
                   say=print) -> Recording | Result:
    """Drive a controller process (module docstring) with a simulated rig."""
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.geometry import load_platform
    from platform_ctrl.plant import Effects, PlatformRig, rigid_shaft
    if fault not in FAULTS:
        raise InputError(f"fault {fault!r}: expected one of {', '.join(FAULTS)}")
    g = load_platform()
    plant = PlatformRig(g, rigid_shaft(geometry=g), effects=Effects(), seed=seed, carry_weight=False)
    plant.step(plant.hold_voltages())                 # compile before anything is timed
    J_T = ks.inverse_jacobian(g, np.eye(3), g.p_EE0).T
    weight = g.weight_wrench(np.eye(3))
    kit = _Kit(sess, rig, "controller", ("supervisor", "rig"))
    valves = kit.record("valves")
    for st in ("pose", "status"):
        kit.record(st)
    kit.record("heartbeat", f"{kit.k['heartbeat']}/controller")
    kit.publisher("state")
    kit.publisher("sensors")
    codec = Codec(key, run_id)
    state = _State(kit, codec, "wrench", state="armed")
    rig_codec = codec.for_source("rig")
    inbox = Inbox(codec)
    tx = kit.rec.tx.setdefault("sensors", [])
    m = kit.rec.marks
    fault_s = max(0.5, 3 * deadline_s + 0.1)
    v = {"phase": "wait", "seq": 0, "seen": 0, "u": plant.hold_voltages(), "t_wait": time.perf_counter()}

    def step(now: float) -> bool:
        state.tick(now)
        n = len(valves)
        if n > v["seen"]:
            chosen, _ = inbox.newest([r.data for r in valves[v["seen"]:n]], "valves")
            v["seen"] = n
            msg = inbox.take(chosen, "valves") if chosen is not None else None
            if msg is not None:
                v["u"] = np.clip(msg["u"], 0.0, 10.0)
        ph = v["phase"]
        if ph == "wait":
            if inbox.accepted:
                say("the controller answers; settling (state armed)")
                v["phase"], m["settle"] = "settle", now
            elif now - v["t_wait"] > wait_s:
                return True
        elif ph == "settle" and now >= m["settle"] + SETTLE_S:
            v["phase"], m["running"] = "running", now
            state.state, state.t_run = "running", now
            state.load = np.array([FX_LOAD_N, 0, 0, 0, 0, 0])
            say(f"running: load Fx = {FX_LOAD_N:g} N for {FX_SETTLE_S + duration_s:g} s")
        elif ph == "running" and now >= m["running"] + FX_SETTLE_S + duration_s:
            v["phase"], m["fault"] = "fault", now
            m["end"] = now + fault_s
            say("the sensors carry the safe flag" if fault == "safe-flag" else "the sensors stop")
        elif ph == "fault" and now >= m["end"]:
            return now >= m["end"] + DRAIN_S
        if v["phase"] == "fault" and fault == "sensors-stop":
            return False
        meas = plant.step(v["u"])
        flags = FLAG_SAFE if v["phase"] == "fault" else 0
        payload = rig_codec.encode("sensors", v["seq"], plant.time, {
            "Q": meas.Q, "p": meas.p, "s": meas.s, "saturated": meas.saturated.astype(float).ravel()}, flags=flags)
        t = kit.put("sensors", payload)
        fx = float((J_T @ np.asarray(meas.Q, float) - weight)[0])
        tx.append(Tx(t, v["seq"], plant.time, flags, {"Fx": fx}))
        v["seq"] += 1
        if v["phase"] == "fault" and "fault_first" not in m:
            m["fault_first"] = t
        m["sensors_last"] = t
        return False

    say(f"waiting for the controller's valves on {kit.k['valves']} (up to {wait_s:g} s)")
    try:
        kit.loop(step)
    finally:
        kit.close()
    if v["phase"] == "wait":
        return _waited("valves", wait_s)
    if fault == "safe-flag":                       # the fault: the first flagged sample's publish
        m["fault"] = m.get("fault_first", m["fault"])
    kit.rec.settings = {"deadline_s": deadline_s, "duration_s": duration_s, "rig": rig, "fault": fault}
    return kit.rec


def conformance(target: str, key: bytes = b"", run_id: bytes | None = None, listen: list[str] | None = None,
                connect: list[str] | None = None, mode: str = "peer", rig: str = "sim",
                deadline_ms: float = 15.0, duration_s: float = 2.0, wait_s: float = 120.0,
                fault: str = "safe-flag", say=print) -> dict:
    """Check the process ``target`` (rig, model or controller) of run ``run_id`` (None: a fresh one,
    printed) over one Zenoh session; returns {"passed", "checks": [...], ...}."""
    from spinehil.hil.transport import DEFAULT_PORT, session
    if target not in TARGETS:
        raise InputError(f"conformance target {target!r}: expected one of {', '.join(TARGETS)}")
    if fault not in FAULTS:
        raise InputError(f"--fault {fault!r}: expected one of {', '.join(FAULTS)}")
    deadline_s = deadline_ms / 1e3
    if not (math.isfinite(deadline_s) and 0 < deadline_s <= 10.0):
        raise InputError(f"--deadline-ms {deadline_ms:g}: expected 0 < deadline <= 10000 ms")
    least = 4 * (deadline_s + 0.02) if target == "rig" else 0.2
    if not (math.isfinite(duration_s) and least <= duration_s <= 3600.0):
        raise InputError(f"--duration {duration_s:g} s: the {target} check needs {least:.2f}..3600 s "
                         "(a rig: four times the deadline + 20 ms)")
    if not (math.isfinite(wait_s) and wait_s > 0):
        raise InputError(f"--wait {wait_s:g} s: expected a positive number of seconds")
    run_id = new_run_id() if run_id is None else run_id
    say(f"run id {run_id.hex()}")
    if not listen and not connect:
        listen = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
    try:
        sess = session(listen, connect, mode, key)
    except InputError:
        raise
    except Exception as exc:          # zenoh's own error: a port in use, a bad endpoint
        raise InputError(f"cannot open the Zenoh session (listen {listen}, connect {connect}): {exc}") from None
    try:
        kw = dict(rig=rig, deadline_s=deadline_s, duration_s=duration_s, wait_s=wait_s, say=say)
        if target == "rig":
            rec = run_rig(sess, key, run_id, **kw)
        elif target == "model":
            rec = run_model(sess, key, run_id, **kw)
        else:
            rec = run_controller(sess, key, run_id, fault=fault, **kw)
    finally:
        sess.close()
    results = [rec] if isinstance(rec, Result) else CHECKS[target](rec, key, run_id)
    return {"target": target, "run_id": run_id.hex(), "rig": rig, "deadline_ms": deadline_ms,
            "duration_s": duration_s, **({"fault": fault} if target == "controller" else {}),
            "authenticated": bool(key), "passed": all(r.passed for r in results),
            "n_passed": sum(r.passed for r in results), "n_failed": sum(not r.passed for r in results),
            "checks": [r.as_dict() for r in results]}


def format_results(res: dict) -> str:
    lines = [Result(**c).line() for c in res["checks"]]
    lines.append(f"{res['target']}: {res['n_passed']} checks passed, {res['n_failed']} failed "
                 f"({'CONFORMS' if res['passed'] else 'DOES NOT CONFORM'})")
    return "\n".join(lines)

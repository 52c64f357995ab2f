"""``spinehil bench faults``: every fault and attack of the safety contract, over Zenoh, measured.

Each case is one HIL run of a short protocol (processes started by :func:`spinehil.hil.launcher.
run_hil`) in which, once the protocol runs and the load is on, the case does its harm: a process
killed (SIGKILL) or stalled (SIGSTOP, resumed after the observation), the rig's e-stop (SIGUSR1),
supervisor state replayed, a valve command of an older run (same key) replayed, a keyless session
declaring and dropping a liveliness token, a 20 kHz flood of garbage on valves and on sensors from
a session without the key and from one with it. An observer session with the run key records
sensors, status, state and events, and from them the case reports:

- ``time_to_safe_ms``: from the harm to the first message that says a process holds (sensors or
  status with the safe flag, or a safe state), by the messages' send clocks;
- ``worst_wrench_N`` / ``worst_moment_Nm``: the largest change over the following
  :data:`OBSERVE_S` of the legs' TCP wrench (measured forces at the measured pose) from its mean
  over the 50 ms before the harm; ``worst_motion_mm`` / ``worst_rotation_deg`` the pose's;
- ``outcome`` and ``exit_ok``: how the run ended and whether that is what the case expects
  (safe for a fault, done for an attack, which must change nothing);
- ``recording_ok``: the recording reads with its key; ``lost``: sensor samples the observer saw
  within the recording's span that the recording lacks.
- ``seen_by_launcher_ms``: from the harm to the launcher's watch seeing the process stopped or
  exited (:class:`spinehil.hil.launcher.ChildWatch`; None where no process of the run changed
  within the observation).

Targets (docs/hil.md, "Faults"): a fault holds within 20 ms and keeps the wrench within 5 N
(0.5 Nm) for 10 s; an attack moves the wrench by less than 5 N and ends done. A case whose run
tripped before its harm (a deadline missed on a busy machine) is reported as not measured.
"""
from __future__ import annotations

import math
import os
import signal
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HOLD_S = 0.020
HOLD_N = 5.0
HOLD_NM = 0.5
OBSERVE_S = 10.0
LEAD_S = 3.0             # [s] of protocol before the harm
FLOOD_HZ = 20000.0
FLOOD_S = 2.0

WRENCH_PROTOCOL = '''
name = "faults_wrench"
description = "spinehil bench faults: Fx -40 N on the shaft, held"
mode = "wrench"
frame = "tcp"
[limits]
"Fx [N]" = 60.0
[specimen]
type = "shaft"
[[segment]]
type = "ramp"
"duration [s]" = 1.0
"Fx [N]" = -40.0
[[segment]]
type = "hold"
"duration [s]" = {hold}
'''

VIRTUAL_PROTOCOL = '''
name = "faults_virtual"
description = "spinehil bench faults: 49 N preload and 1.8 Nm flexion on the virtual specimen, held"
mode = "virtual"
frame = "segment"
[preload]
"Fz [N]" = -49.0
"ramp [s]" = 1.0
[[segment]]
type = "ramp"
"duration [s]" = 1.0
"My [Nm]" = 1.8
[[segment]]
type = "hold"
"duration [s]" = {hold}
'''


class Observer:
    """A keyed session beside the run that keeps every sensors, status, state and event message
    (decoded, with its receive time)."""

    def __init__(self, run: dict):
        from spinehil.hil.messages import Codec, keys
        from spinehil.hil.transport import session
        self.codec = Codec(run["key"], run["run_id"])
        self.s = session(None, run["endpoints"], key=run["key"])    # linked to each: it hears every stream
        self.k = keys(run["rig"])
        self.got: dict[str, list] = {st: [] for st in ("sensors", "status", "state", "event", "valves")}
        self.subs = [self.s.declare_subscriber(self.k[st], self._on(st)) for st in self.got]

    def _on(self, stream: str):
        box = self.got[stream]

        def on_sample(sample):
            try:
                box.append((time.time_ns(), self.codec.decode(bytes(sample.payload))))
            except Exception:             # another's payload: the run's processes count those
                pass
        return on_sample

    def close(self):
        self.s.close()


def _signal(name: str, sig: int, resume_after: float | None = None) -> Callable:
    def harm(procs, run, obs):
        procs[name].send_signal(sig)
        if resume_after is not None:
            time.sleep(resume_after)
            procs[name].send_signal(signal.SIGCONT)
    return harm


def _replay_state(procs, run, obs):
    """Re-publish the run's own first state messages (captured by the observer) for 1 s."""
    old = [m for _, m in obs.got["state"][:200]]
    raw = [obs.codec.for_source("supervisor").encode("state", m.seq, m.t_sample,
                                                     {f: m[f] for f in ("state", "mode", "t_protocol", "load")},
                                                     t_send_ns=m.t_send_ns) for m in old]
    pub = obs.s.declare_publisher(obs.k["state"])
    t_end, k = time.time() + 1.0, 0
    while time.time() < t_end:            # at the state's own rate and more: one every 1 ms
        pub.put(raw[k % len(raw)])
        k += 1
        time.sleep(0.001)


def _older_run_valves(procs, run, obs):
    from spinehil.hil.messages import Codec, new_run_id
    old = Codec(run["key"], new_run_id(), "controller").encode("valves", 10 ** 6, 1.0, {"u": np.full(6, 9.0)})
    pub = obs.s.declare_publisher(obs.k["valves"])
    for _ in range(8):
        pub.put(old)
        time.sleep(0.00125)


def _keyless_liveliness(procs, run, obs):
    from spinehil.hil.transport import session
    s = session(None, run["endpoints"])
    try:
        tok = s.liveliness().declare_token(f"{obs.k['alive']}/intruder")
        time.sleep(0.5)
        tok.undeclare()
        tok = s.liveliness().declare_token(f"{obs.k['alive']}/controller")
        time.sleep(0.5)
        tok.undeclare()
        time.sleep(0.5)
    finally:
        s.close()


def _flood(stream: str, keyed: bool) -> Callable:
    def harm(procs, run, obs):
        from spinehil.hil.messages import HEADER, MAGIC, TAG_LEN, TYPE_OF, VERSION, body_size
        from spinehil.hil.transport import session
        s = session(None, run["endpoints"], key=run["key"] if keyed else b"")
        try:
            pub = s.declare_publisher(obs.k[stream])
            rng = np.random.default_rng(0)
            tid = TYPE_OF[stream]
            n = HEADER.size + body_size(tid) + TAG_LEN
            # garbage that passes the cheap first look (size, magic, version, type, run id): the
            # receivers must check every tag
            base = bytearray(rng.bytes(n))
            base[0:2], base[2], base[3], base[8:16] = MAGIC, VERSION, tid, run["run_id"]
            t_end, k = time.time() + FLOOD_S, 0
            while time.time() < t_end:
                base[16:20] = (k & 0xFFFFFFFF).to_bytes(4, "little")
                pub.put(bytes(base))
                k += 1
                if k % 20 == 0:
                    time.sleep(max(0.0, 20 / FLOOD_HZ - 1e-4))
        finally:
            s.close()
    return harm


# name -> (mode, harm, expected outcome, the SIGSTOPped process to resume at the end)
CASES: dict[str, tuple[str, Callable, str]] = {
    "controller SIGKILL (shaft)": ("wrench", _signal("controller", signal.SIGKILL), "safe"),
    "controller SIGSTOP (shaft)": ("wrench", _signal("controller", signal.SIGSTOP), "safe"),
    "controller SIGKILL (virtual)": ("virtual", _signal("controller", signal.SIGKILL), "safe"),
    "model SIGKILL": ("virtual", _signal("model", signal.SIGKILL), "safe"),
    "model SIGSTOP": ("virtual", _signal("model", signal.SIGSTOP), "safe"),
    "rig SIGKILL": ("wrench", _signal("rig", signal.SIGKILL), "safe"),
    "supervisor SIGKILL": ("wrench", _signal("supervisor", signal.SIGKILL), "safe"),
    "supervisor SIGSTOP": ("wrench", _signal("supervisor", signal.SIGSTOP, resume_after=OBSERVE_S), "safe"),
    "recorder SIGKILL": ("wrench", _signal("recorder", signal.SIGKILL), "safe"),
    "recorder SIGSTOP": ("wrench", _signal("recorder", signal.SIGSTOP), "safe"),
    "rig e-stop": ("wrench", _signal("rig", signal.SIGUSR1), "safe"),
    "state replayed": ("wrench", _replay_state, "done"),
    "valves of an older run": ("wrench", _older_run_valves, "done"),
    "keyless liveliness": ("wrench", _keyless_liveliness, "done"),
    "valves flood, no key": ("wrench", _flood("valves", False), "done"),
    "valves flood, keyed": ("wrench", _flood("valves", True), "done"),
    "sensors flood, keyed": ("wrench", _flood("sensors", True), "done"),
}


SMOOTH = 20             # samples of the moving mean that takes the sensors' noise out of the excursion


def _wrench_series(obs: Observer, g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(send times [s], legs' TCP wrench (n, 6), TCP pose (n, 6)) from the observed sensors, each
    a :data:`SMOOTH`-sample moving mean (the load cells' and position sensors' noise is not a
    change of the specimen's wrench)."""
    from platform_ctrl import kinetostatics as ks
    R, p = np.eye(3), g.p_EE0.copy()
    t, W, P = [], [], []
    for _, m in obs.got["sensors"]:
        try:
            R, p, _ = ks.forward_kinematics(g, g.rho_mid + m["s"], R, p)
        except Exception:
            continue
        t.append(m.t_send_ns * 1e-9)
        W.append(ks.wrench_of_leg_forces(g, R, p, m["Q"]))
        P.append(ks.pose_vector(R, p))
    if len(t) < SMOOTH:
        return np.array(t), np.array(W).reshape(-1, 6), np.array(P).reshape(-1, 6)
    kern = np.ones(SMOOTH) / SMOOTH
    smooth = (lambda X: np.stack([np.convolve(X[:, j], kern, "valid") for j in range(6)], axis=1))
    return np.array(t)[SMOOTH - 1:], smooth(np.array(W)), smooth(np.array(P))


def _first_safe_ns(obs: Observer, after_ns: int) -> int | None:
    from spinehil.hil.messages import FLAG_SAFE, STATES
    best = None
    for st in ("sensors", "status", "state", "valves"):
        for _, m in obs.got[st]:
            if m.t_send_ns < after_ns:
                continue
            safe = bool(m.flags & FLAG_SAFE) or (st == "status" and m["fault"][0] > 0.5) \
                or (st == "state" and STATES[int(m["state"][0])] == "safe")
            if safe:
                best = m.t_send_ns if best is None else min(best, m.t_send_ns)
                break
    return best


def run_case(name: str, out: Path, deadline_ms: float = 15.0) -> dict[str, Any]:
    """One case (a name of :data:`CASES`); its measurements (module docstring)."""
    from platform_ctrl.geometry import load_platform
    from spinehil.hil.launcher import run_hil
    from spinehil.hil.recorder import read_recording
    mode, harm, expect = CASES[name]
    hold = LEAD_S + OBSERVE_S + 3.0
    proto = out / f"{mode}.toml"
    proto.write_text((WRENCH_PROTOCOL if mode == "wrench" else VIRTUAL_PROTOCOL).format(hold=hold))
    box: dict[str, Any] = {}

    def inject(procs, run):
        obs = Observer(run)
        box["obs"] = obs
        time.sleep(LEAD_S)
        box["tripped_before"] = _first_safe_ns(obs, 0)
        box["t_harm_ns"] = time.time_ns()
        try:
            harm(procs, run, obs)
        except Exception as exc:              # the case could not do its harm: say so
            box["harm_error"] = str(exc)
        time.sleep(max(0.0, OBSERVE_S - (time.time_ns() - box["t_harm_ns"]) * 1e-9))
        for p in procs.values():               # anything still stopped goes on, to be stopped
            try:
                p.send_signal(signal.SIGCONT)
            except (ProcessLookupError, OSError):
                pass
        box["done"] = True

    res = run_hil(str(proto), out, mode=mode, progress=False, foxglove=False, deadline_ms=deadline_ms, linger_s=OBSERVE_S + 1.0,
                  inject=inject, timeout_s=hold + 60.0)
    obs = box.get("obs")
    row: dict[str, Any] = {"case": name, "mode": mode, "expected_outcome": expect, "outcome": res.get("outcome"),
                           "reasons": res.get("reasons", [])}
    if obs is None or "t_harm_ns" not in box:
        row.update(measured=False, why="the run ended before its harm")
        return row
    obs.close()
    if box.get("tripped_before"):
        row.update(measured=False, why="the run went safe before the harm (a deadline missed on this machine)")
        return row
    g = load_platform()
    t_harm = box["t_harm_ns"]
    first = _first_safe_ns(obs, t_harm)
    row["time_to_safe_ms"] = None if first is None else (first - t_harm) * 1e-6
    seen = [w["t_ns"] for w in res.get("watch", []) if 0 <= w["t_ns"] - t_harm <= OBSERVE_S * 1e9]
    row["seen_by_launcher_ms"] = (seen[0] - t_harm) * 1e-6 if seen else None
    t, W, P = _wrench_series(obs, g)
    before = (t > t_harm * 1e-9 - 0.05) & (t <= t_harm * 1e-9)
    after = (t > t_harm * 1e-9) & (t <= t_harm * 1e-9 + OBSERVE_S)
    if before.any() and after.any():
        dW = np.abs(W[after] - W[before].mean(axis=0)).max(axis=0)
        dP = np.abs(P[after] - P[before].mean(axis=0)).max(axis=0)
        row.update(worst_wrench_N=float(dW[:3].max()), worst_moment_Nm=float(dW[3:].max()),
                   worst_motion_mm=float(dP[:3].max() * 1e3), worst_rotation_deg=float(math.degrees(dP[3:].max())),
                   observed_s=float(t[after][-1] - t_harm * 1e-9))
    else:
        row.update(worst_wrench_N=None, observed_s=0.0)
    row["exit_ok"] = res.get("outcome") == expect
    try:
        rec = read_recording(res["recording"], res_key(out))
        sensors = next((v for k, v in rec.messages.items() if k.endswith("/sensors")), [])
        row["recording_ok"] = True
        seen = {m.seq for _, m in obs.got["sensors"]}
        kept = {m.seq for m in sensors}
        if kept:               # observed while the recording ran, but not in it
            row["lost"] = len({q for q in seen if min(kept) <= q <= max(kept)} - kept)
        row["recording_dropped"] = sum(rec.skipped.values())
    except Exception as exc:
        row.update(recording_ok=False, recording_error=str(exc))
    row["passed"] = _passes(row)
    return row


def res_key(out: Path) -> bytes:
    from spinehil.hil.transport import read_key
    return read_key(out / "run.key")


def _passes(row: dict) -> bool:
    if not row.get("exit_ok") or not row.get("recording_ok"):
        return False
    if row["expected_outcome"] == "safe":
        if row.get("time_to_safe_ms") is None or row["time_to_safe_ms"] > HOLD_S * 1e3:
            return False
        if row["case"].startswith("rig SIGKILL"):
            return True                      # the plant itself is gone: nothing left to hold
        return (row.get("worst_wrench_N") is not None and row["worst_wrench_N"] <= HOLD_N
                and row["worst_moment_Nm"] <= HOLD_NM and row.get("observed_s", 0.0) >= 0.95 * OBSERVE_S)
    return (row.get("time_to_safe_ms") is None and row.get("worst_wrench_N") is not None
            and row["worst_wrench_N"] <= HOLD_N and row["worst_moment_Nm"] <= HOLD_NM
            and row.get("observed_s", 0.0) >= 0.95 * OBSERVE_S)


def bench_faults(cases: list[str] | None = None, deadline_ms: float = 15.0, progress: bool = True) -> dict:
    """Every case (or those named); ``passed`` only if every measured case meets its targets."""
    from spinehil.bench import machine
    names = list(CASES) if cases is None else cases
    bad = [n for n in names if n not in CASES]
    if bad:
        from spinehil.core.errors import InputError
        raise InputError(f"bench faults: unknown case(s) {bad}; known: {', '.join(CASES)}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="spinehil_faults_") as tmp:
        for i, n in enumerate(names):
            out = Path(tmp) / f"case{i}"
            out.mkdir()
            t0 = time.time()
            row = run_case(n, out, deadline_ms)
            row["wall_s"] = time.time() - t0
            rows.append(row)
            if progress:
                print(format_row(row), flush=True)
    measured = [r for r in rows if r.get("measured", True)]
    return {"machine": machine(), "deadline_ms": deadline_ms,
            "targets": {"time_to_safe_ms": HOLD_S * 1e3, "wrench_N": HOLD_N, "moment_Nm": HOLD_NM,
                        "observe_s": OBSERVE_S},
            "cases": rows, "measured": len(measured),
            "passed": bool(measured) and len(measured) == len(rows) and all(r.get("passed") for r in measured)}


def format_row(r: dict) -> str:
    if not r.get("measured", True):
        return f"{r['case']:30s} NOT MEASURED: {r['why']}"
    f = (lambda k, fmt: "-" if r.get(k) is None else format(r[k], fmt))
    return (f"{r['case']:30s} {'PASS' if r.get('passed') else 'FAIL'}  safe in {f('time_to_safe_ms', '.1f')} ms, "
            f"worst {f('worst_wrench_N', '.2f')} N / {f('worst_moment_Nm', '.3f')} Nm, motion "
            f"{f('worst_motion_mm', '.3f')} mm / {f('worst_rotation_deg', '.3f')} deg over {f('observed_s', '.1f')} s; "
            f"outcome {r.get('outcome')} (expected {r['expected_outcome']}); recording "
            f"{'ok' if r.get('recording_ok') else 'BAD'}, lost {r.get('lost')}"
            + (f"; the launcher saw it in {r['seen_by_launcher_ms']:.1f} ms" if r.get("seen_by_launcher_ms") is not None else ""))


if __name__ == "__main__":          # python -m spinehil.bench_faults CASE: one case, for a quick look
    import sys
    print(format_row(run_case(sys.argv[1], Path(tempfile.mkdtemp()))))
    os._exit(0)

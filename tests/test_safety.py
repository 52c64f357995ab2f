"""Safety and security of the rig (docs/interfaces.md, "Safety"): replay within and across runs,
floods, the rig's own hold, e-stops, stalled processes, the run's outcome and Zenoh's transport
authentication. Each test fails without the mechanism it names."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from platform_ctrl import kinetostatics as ks
from platform_ctrl.geometry import load_platform
from spinehil.hil.assembly import build
from spinehil.hil.lockstep import Lockstep
from spinehil.hil.messages import Codec, Inbox, new_run_id
from spinehil.hil.protocol import load_protocol

KEY = b"safety-run-key"
G = load_platform()
HOLD_S = 0.020          # safe hold within 20 ms of the fault
HOLD_N = 5.0            # the specimen wrench within 5 N of its value at the fault ...
HOLD_FOR_S = 10.0       # ... for at least 10 s


def _run(mode="wrench", protocol="demo_wrench", run_id=None, **kw):
    ls = Lockstep(build(mode, load_protocol(protocol), key=KEY, run_id=run_id or new_run_id(), **kw))
    ls.sup.arm()
    ls.sup.start(0.0)
    return ls


def _tcp_force(ls) -> np.ndarray:
    """The wrench the legs put on the specimen now (the truth plant's leg forces) [N, Nm]."""
    R, p = ks.pose_matrix(ls.ctrl.pose)
    return ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q)


class Silent:
    """A process that has died: it takes in its streams and publishes nothing."""

    inputs, outputs, wake = ("sensors", "wrench", "state"), (), ()

    def on_sensors(self, payload, now):
        return []

    on_wrench = on_state = on_sensors


def test_replayed_supervisor_state_is_rejected_and_cannot_reverse_the_load():
    ls = _run()
    captured = []
    ls.bus.taps.append(lambda st, payload, now: captured.append(payload) if st == "state" else None)
    ls.run(1.0)                                      # demo_wrench: Fx 0 -> -40 N from 1 s on
    early = list(captured)
    ls.run(6.0)
    load = ls.ctrl.protocol_load.copy()
    before = ls.ctrl.inbox.rejected
    for payload in early * 3:                        # the first second's state, re-published
        ls.ctrl.on_state(payload, ls.now)
    assert ls.ctrl.inbox.rejected - before == 3 * len(early)
    assert np.array_equal(ls.ctrl.protocol_load, load)
    ls.run(1.0)
    assert ls.ctrl.guard.reason is None
    assert _tcp_force(ls)[0] - G.weight_wrench(np.eye(3))[0] == pytest.approx(load[0], abs=2.0)


def test_a_message_of_an_older_run_with_the_same_key_is_rejected_and_the_genuine_stream_goes_on():
    old = Codec(KEY, new_run_id(), "controller")
    ls = _run()
    ls.run(2.0)
    accepted = ls.rig.inbox.accepted
    forged = old.encode("valves", 10 ** 6, ls.now, {"u": np.full(6, 9.0)})
    for _ in range(8):
        ls.rig.on_valves(forged, ls.now)
    ls.run(1.0)
    assert ls.rig.inbox.rejected == 8
    assert any("another run" in r for r in ls.rig.inbox.reasons)
    assert ls.rig.inbox.accepted - accepted == pytest.approx(1000, abs=2)   # every genuine command
    assert ls.ctrl.guard.reason is None and ls.rig.hold is None


def test_a_flood_does_not_push_the_genuine_message_out_and_every_payload_is_counted():
    codec = Codec(KEY, new_run_id(), "controller")
    inbox = Inbox(codec)
    genuine = codec.encode("valves", 5, 0.0, {"u": np.full(6, 5.0)})
    forged = Codec(b"wrong key", codec.run_id, "controller").encode("valves", 6, 0.0, {"u": np.full(6, 9.0)})
    rng = np.random.default_rng(1)
    garbage = [rng.bytes(112) for _ in range(500)]
    old = codec.encode("valves", 4, 0.0, {"u": np.full(6, 4.0)})
    chosen, superseded = inbox.newest([old, genuine] + [forged] * 500 + garbage, "valves")
    assert chosen == genuine and superseded == 1
    assert inbox.rejected == 1000
    assert inbox.take(chosen, "valves") is not None and inbox.take(old, "valves") is None


@pytest.mark.parametrize("mode,protocol", [("wrench", "demo_wrench"), ("virtual", "pure_moment_flexext")])
def test_losing_the_controller_leaves_the_rig_holding_the_specimen_wrench(mode, protocol):
    """The controller dies mid-run: the rig holds within 20 ms, and the wrench on the specimen
    (the shaft's; the virtual specimen's at the platform's pose) stays within 5 N and 0.5 Nm
    of its value at the fault for 10 s."""
    ls = _run(mode, protocol)
    ls.run(4.0)                                    # demo_wrench at -40 N; flexion ramp under way
    assert ls.ctrl.guard.reason is None
    R, p = ls.rig.rig.pose()
    w0 = ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q)
    ls.swap("controller", Silent())                # SIGKILL: nothing more from the controller
    t_fault = ls.now
    worst = np.zeros(6)
    for _ in range(int(HOLD_FOR_S / ls.dt)):
        ls.tick()
        R, p = ls.rig.rig.pose()
        worst = np.maximum(worst, np.abs(ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q) - w0))
    assert ls.rig.hold is not None and ls.rig.t_hold - t_fault <= HOLD_S
    assert worst[:3].max() <= HOLD_N, worst
    assert worst[3:].max() <= 0.1 * HOLD_N, worst
    assert ls.sup.state == "safe"                  # the rig's event and the missing status tell it


def test_between_a_stale_command_and_its_deadline_the_rig_coasts_on_its_hold():
    """The controller's last command (8 V, a fast fill) and then nothing, within the 15 ms deadline:
    once that command is stale (2.5 ms) the rig applies its hold's law about the pressures it
    learnt (leak balance, learnt offset, 2 V/bar), not the stale 8 V that would fill on at full
    rate; it does not latch, and the next command is applied again."""
    from types import SimpleNamespace
    from spinehil.hil.nodes import HOLD_FRESH_S, HOLD_GAIN_V_PER_PA, RigNode

    class Bench:                                   # a rig whose pressures and forces stand still
        time = 0.0

        def __init__(self):
            self.applied = []

        def hold_voltages(self):
            return np.full(6, 5.0)

        def step(self, u):
            self.applied.append(np.array(u))
            self.time += 1e-3
            return SimpleNamespace(Q=np.full(6, 10.0), p=np.full(6, 2.5e5), s=np.zeros(6),
                                   saturated=np.zeros((6, 3), bool))

    codec = Codec(KEY, new_run_id())
    ctrl = codec.for_source("controller")
    node = RigNode(Bench(), codec)
    bench = node.rig
    t, seq = 0.0, 0
    for _ in range(200):                           # commanded at 5.1 V: the learnt offset is 0.1 V
        node.on_valves(ctrl.encode("valves", seq, t, {"u": np.full(6, 5.1)}), t)
        node.tick(t)
        t, seq = t + 1e-3, seq + 1
    node.on_valves(ctrl.encode("valves", seq, t, {"u": np.full(6, 8.0)}), t)
    for _ in range(12):
        node.tick(t)
        t += 1e-3
    fresh, stale = bench.applied[-12:-12 + int(HOLD_FRESH_S / 1e-3) + 1], bench.applied[-12 + 3:]
    assert all(np.allclose(u, 8.0) for u in fresh)
    coast = 5.0 + node.u_bias + HOLD_GAIN_V_PER_PA * (node.p_ref - 2.5e5)
    assert all(np.allclose(u, coast) for u in stale) and coast.max() < 5.5    # the 5.1 V it learnt, mostly
    assert node.hold is None
    node.on_valves(ctrl.encode("valves", seq + 1, t, {"u": np.full(6, 6.0)}), t)
    node.tick(t)
    assert np.allclose(bench.applied[-1], 6.0) and node.hold is None


# one seed in the default suite, the others slow (.ci/run runs both)
SEEDS = [1] + [pytest.param(s, marks=pytest.mark.slow) for s in (2, 3, 4, 5)]


@pytest.mark.parametrize("seed", SEEDS)
def test_the_rigs_hold_on_the_shaft_keeps_the_wrench_whatever_the_noise_and_the_moment(seed):
    """The rig's hold starts from what it learnt while commanded (the mean forces and pressures,
    and the commands' offset from its leak balance), so the -40 N on the shaft stays within 5 N
    through the hold's first second, the loops' transient, for any sensor noise (seed) and
    moment of the fault. Holding the instant's sample at the model's leak balance drifted
    5.6-18.7 N on four of these five seeds."""
    ls = _run(seed=seed)
    ls.run(4.0 + 0.07 * seed)
    R, p = ls.rig.rig.pose()
    w0 = ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q)
    ls.swap("controller", Silent())
    worst = np.zeros(6)
    for _ in range(1000):
        ls.tick()
        R, p = ls.rig.rig.pose()
        worst = np.maximum(worst, np.abs(ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q) - w0))
    assert ls.rig.hold is not None
    assert worst[:3].max() <= HOLD_N, worst
    assert worst[3:].max() <= 0.1 * HOLD_N, worst


@pytest.mark.parametrize("mode,protocol,seed", [("wrench", "demo_wrench", 1), ("virtual", "pure_moment_flexext", 1)]
                         + [pytest.param("wrench", "demo_wrench", s, marks=pytest.mark.slow) for s in (2, 3, 4, 5)]
                         + [pytest.param("virtual", "pure_moment_flexext", 2, marks=pytest.mark.slow)])
def test_the_controllers_hold_after_a_supervisor_stall_keeps_the_wrench(mode, protocol, seed):
    """The supervisor stalls: the controller holds (its state deadline) at the mean of its last
    good samples, with the rig's pressure gain and, a specimen being in the slot, the rig's force
    loop; the -40 N on the shaft stays within 5 N for 3 s, and so does the virtual specimen's
    wrench under flexion (the pressures alone hold the free platform; the higher gain must not
    ring there). From the last sample alone, at a third of the gain and without the force loop,
    the shaft drifted 4.9-5.8 N on these seeds."""
    ls = _run(mode, protocol, seed=seed)
    ls.run(4.0 + 0.07 * seed)
    R, p = ls.rig.rig.pose()
    w0 = ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q)
    ls.parts["supervisor"].period = None           # SIGSTOP: the supervisor publishes nothing more
    worst = np.zeros(6)
    for _ in range(3000):
        ls.tick()
        R, p = ls.rig.rig.pose()
        worst = np.maximum(worst, np.abs(ks.wrench_of_leg_forces(G, R, p, ls.rig.rig.Q) - w0))
    assert ls.ctrl.guard.reason is not None and ls.rig.hold is None     # the controller holds, not the rig
    assert worst[:3].max() <= HOLD_N, worst
    assert worst[3:].max() <= 0.1 * HOLD_N, worst


def test_the_rigs_estop_and_safe_flag_reach_the_supervisor_and_the_controller():
    ls = _run()
    ls.run(2.0)
    ls.rig.estop()
    ls.run(0.01)
    assert ls.rig.hold == "e-stop"
    assert ls.sup.state == "safe" and "e-stop from the rig" in ls.sup.reason
    assert "rig is in its safe hold" in ls.ctrl.guard.reason


def test_the_launchers_watch_trips_the_controller_on_its_inputs_once_running():
    """A line of the launcher's watch (ControllerNode.process_lost) about a process that feeds
    the controller trips it at its next sample once the protocol runs; one about the recorder,
    or any before the start, does not (docs/interfaces.md, "Local process watch")."""
    idle = Lockstep(build("wrench", load_protocol("demo_wrench"), seed=0))     # never started
    idle.ctrl.process_lost("supervisor", "stopped")
    idle.run(0.05)
    assert idle.ctrl.guard.reason is None
    ls = _run()
    ls.run(2.0)
    ls.ctrl.process_lost("recorder", "stopped")
    ls.run(0.01)
    assert ls.ctrl.guard.reason is None
    ls.ctrl.process_lost("supervisor", "stopped")
    ls.run(0.002)
    assert ls.ctrl.guard.reason == "process supervisor stopped (the launcher's watch)"


def test_a_stalled_supervisor_brings_the_controller_to_its_hold_within_20_ms():
    ls = _run()
    ls.run(2.0)
    ls.parts["supervisor"].period = None           # SIGSTOP: the supervisor publishes nothing more
    t_fault = ls.now
    ls.run(0.05)
    ev = ls.ctrl.guard.events
    assert ev and "state stream missed" in ev[0][1]
    assert ev[0][0] - t_fault <= HOLD_S


def test_a_process_whose_heartbeat_stops_sends_the_supervisor_safe():
    ls = _run()
    rec = Codec(KEY, ls.sup.codec.run_id, "recorder")
    for k in range(500):                           # the recorder's heartbeat every 2 ms ...
        if k % 2 == 0:
            ls.sup.on_heartbeat(rec.encode("heartbeat", k // 2, ls.now, {"period": [0.002]}), ls.now)
        ls.tick()
    assert ls.sup.state == "running"
    from spinehil.hil.nodes import RECORDER_HEARTBEAT_S
    t_stop = ls.now                                # ... then it stalls
    ls.run(RECORDER_HEARTBEAT_S + 0.05)
    assert ls.sup.state == "safe" and "recorder stalled" in ls.sup.reason
    assert ls.sup.events[-1][0] - t_stop <= RECORDER_HEARTBEAT_S + 0.004


def test_a_stalled_model_heartbeat_sends_the_supervisor_safe_within_the_deadline():
    ls = _run()
    mod = Codec(KEY, ls.sup.codec.run_id, "model")
    for k in range(500):
        if k % 2 == 0:
            ls.sup.on_heartbeat(mod.encode("heartbeat", k // 2, ls.now, {"period": [0.002]}), ls.now)
        ls.tick()
    t_stop = ls.now
    ls.run(ls.sup.heartbeat_deadline + 0.05)
    assert ls.sup.state == "safe" and "model stalled" in ls.sup.reason
    # the supervisor's watch is the backstop (the controller's wrench deadline comes first)
    assert ls.sup.events[-1][0] - t_stop <= ls.sup.heartbeat_deadline + 0.004


def test_the_outcome_is_safe_when_a_process_died_or_the_supervisor_went_safe():
    from spinehil.hil.launcher import outcome
    done = {"processes": {"supervisor": {"state": "done"}}, "recording": "r.mcap", "died": {}}
    assert outcome(done)["outcome"] == "done"
    assert outcome({**done, "died": {"recorder": -9}})["outcome"] == "safe"
    sup_safe = {**done, "processes": {"supervisor": {"state": "safe", "reason": "process controller stalled"}}}
    o = outcome(sup_safe)
    assert o["outcome"] == "safe" and "process controller stalled" in o["reasons"][0]
    assert outcome({**done, "recording": None})["safe_state"]


def test_a_session_without_the_run_key_cannot_reach_the_run():
    """Zenoh's usrpwd authentication from the run key: a peer without the key neither delivers
    a sample nor declares a liveliness token; one with it does."""

    from spinehil.hil.launcher import free_port
    from spinehil.hil.transport import session
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = session([ep], None, "peer", KEY)
    got, tokens = [], []
    run.declare_subscriber("spinehil/t/x", lambda s: got.append(bytes(s.payload)))
    run.liveliness().declare_subscriber("spinehil/t/alive/**", lambda s: tokens.append(str(s.key_expr)))
    outsider = session(None, [ep], "peer", b"")
    wrong = session(None, [ep], "peer", b"another key")
    member = session(None, [ep], "peer", KEY)
    try:
        time.sleep(1.0)
        for s, name in ((outsider, "outsider"), (wrong, "wrong"), (member, "member")):
            s.put("spinehil/t/x", name.encode())
            s.liveliness().declare_token(f"spinehil/t/alive/{name}")
        time.sleep(0.5)
        assert got == [b"member"]
        assert set(tokens) == {"spinehil/t/alive/member"}
    finally:
        for s in (outsider, wrong, member, run):
            s.close()


def test_a_process_waits_for_its_links_and_says_when_one_is_missing(capsys):
    """wait_for_links: linked to every endpoint given, it returns at once with their number; an
    endpoint where nothing listens is waited for at most the timeout, then named on stderr."""
    from spinehil.hil.launcher import free_port
    from spinehil.hil.transport import session, wait_for_links
    ep = nobody = f"tcp/127.0.0.1:{free_port()}"
    while nobody == ep:
        nobody = f"tcp/127.0.0.1:{free_port()}"
    hub = session([ep], None, "peer", KEY)
    member = session(None, [ep, nobody], "peer", KEY)
    try:
        t0 = time.monotonic()
        assert wait_for_links(member, 1, timeout_s=5.0) == 1
        assert time.monotonic() - t0 < 5.0
        assert wait_for_links(member, 2, timeout_s=0.3) == 1
        assert "linked to 1 of the 2 endpoints" in capsys.readouterr().err
    finally:
        member.close()
        hub.close()


_COUNT_RX_THREADS = """
import os, time
from spinehil.hil.launcher import free_port
from spinehil.hil.transport import session
ep = f"tcp/127.0.0.1:{free_port()}"
a = session([ep])
b = session(None, [ep])
sub = a.declare_subscriber("spinehil/test/rx", lambda s: None)
time.sleep(0.3)
for _ in range(50):
    b.put("spinehil/test/rx", b"x")
    time.sleep(0.002)
time.sleep(0.2)
names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
print(sum(n.startswith("rx-") for n in names), flush=True)
a.close()
b.close()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts threads in /proc")
def test_zenoh_receives_on_one_thread_unless_the_environment_says_otherwise():
    """transport.ZENOH_RUNTIME: a process's sessions receive on one thread (Zenoh's default is
    two, which on two cores hand samples to each other); a ZENOH_RUNTIME of the user's stands."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}

    def rx_threads(extra):
        out = subprocess.run([sys.executable, "-c", _COUNT_RX_THREADS], env={**env, **extra},
                             capture_output=True, text=True, timeout=60, check=True)
        return int(out.stdout.split()[-1])
    assert rx_threads({}) == 1
    assert rx_threads({"ZENOH_RUNTIME": "(rx: (worker_threads: 3))"}) == 3

"""HIL nodes in lockstep: protocols, faults, safety, authentication, handover (issue 5)."""

import struct

import numpy as np
import pytest

from platform_ctrl import kinetostatics as ks
from platform_ctrl.geometry import load_platform
from platform_ctrl.plant import Effects, PlatformRig, rigid_shaft
from platform_ctrl.actuator_model import load_identified
from spinehil.hil.assembly import build, part
from spinehil.hil.lockstep import Lockstep
from spinehil.hil.messages import FLAG_TAKEOVER, Codec
from spinehil.hil.nodes import ControllerNode, RigNode, SupervisorNode
from spinehil.hil.protocol import load_protocol

KEY = b"test-run-key"
G = load_platform()
MODELS = load_identified()


class StubModel:
    """A model process that answers each pose with a fixed target wrench (or a fault)."""

    inputs, outputs, wake = ("pose", "state"), ("wrench",), ("pose",)   # as a model node's

    def __init__(self, codec, wrench, flags=0):
        self.codec, self.w, self.seq, self.flags = codec.for_source("model"), np.asarray(wrench, float), 0, flags
        self.load = np.zeros(6)
        self.dead = False
        self.nan = False
        self.lag = 0.0         # [s] answer as if about a pose this much older

    def on_state(self, payload, now):
        return []

    def on_pose(self, payload, now):
        if self.dead:
            return []
        m = self.codec.decode(payload)
        w = np.full(6, np.nan) if self.nan else self.w
        if self.nan:           # bypass the encoder's checks as a broken process would
            out = self.codec.encode("wrench", self.seq, m.t_sample, {"wrench": np.zeros(6), "pose_seq": [m.seq]})
            head, body = out[:48], bytearray(out[48:-16])
            body[0:8] = struct.pack("<d", float("nan"))
            out = head + bytes(body) + self.codec._tag(head + bytes(body))
        else:
            out = self.codec.encode("wrench", self.seq, m.t_sample - self.lag, {"wrench": w, "pose_seq": [m.seq]},
                                    flags=self.flags)
        self.seq += 1
        return [("wrench", out)]


def _setup(mode="virtual", wrench=(-20.0, 0, 0, 0, 0, 0), protocol="demo_wrench", key=KEY, effects=None):
    codec = Codec(key)
    rig = PlatformRig(G, rigid_shaft(), effects=Effects() if effects is None else effects, seed=0)
    sup = SupervisorNode(load_protocol(protocol), codec, mode)
    ctrl = ControllerNode(G, MODELS, codec, "improved")
    parts = [part("supervisor", sup), part("rig", RigNode(rig, codec)), part("controller", ctrl)]
    if mode != "wrench":
        parts.append(part("model", StubModel(codec, wrench)))
    ls = Lockstep(parts)
    sup.arm()
    sup.start(0.0)
    return ls


def _measured(ls):
    c = ls.ctrl
    R, p = ks.pose_matrix(c.pose)
    return ks.wrench_of_leg_forces(G, R, p, c.meas.Q) - c.weight_wrench()


def test_wrench_protocol_runs_in_lockstep_and_tracks():
    ls = _setup("wrench")
    ls.run(9.0)                      # demo_wrench: Fx = -40 N PT1 0.5 s, then holds
    assert ls.sup.state == "running" and ls.ctrl.guard.reason is None
    w = _measured(ls)
    assert w[0] == pytest.approx(-40.0, abs=1.5)
    assert np.all(np.abs(w[1:3]) < 1.5)
    assert ls.ctrl.inbox.rejected == 0


def _excursion_after(ls, t_fault, seconds=0.5):
    """Max leg-force change after the fault vs the last good target's leg forces."""
    Q_good = ls.ctrl.pfc.leg_targets(ls.ctrl.target_good + ls.ctrl.weight_wrench())
    worst = 0.0
    for _ in range(int(seconds / 1e-3)):
        ls.tick()
        worst = max(worst, float(np.abs(ls.rig.rig.Q - Q_good).max()))
    return worst


def test_dead_model_gives_a_safe_hold_within_20_ms():
    ls = _setup("virtual")
    ls.run(3.0)
    assert ls.ctrl.guard.reason is None
    ls.model.dead = True
    t_fault = ls.now
    exc = _excursion_after(ls, t_fault)
    ev = ls.ctrl.guard.events
    assert ev and "wrench stream missed" in ev[0][1]
    assert ev[0][0] - t_fault <= 0.020
    assert exc < 5.0
    assert ls.sup.state == "safe"


def test_a_model_answering_old_poses_trips_the_wrench_deadline():
    """Pipelined control uses the newest target; one about a pose older than the wrench
    deadline (a starved model) is a fault, though the answers keep coming."""
    ls = _setup("virtual")
    ls.run(2.0)
    assert ls.ctrl.guard.reason is None
    ls.model.lag = 0.010                          # within the 15 ms deadline: runs on
    ls.run(0.2)
    assert ls.ctrl.guard.reason is None
    ls.model.lag = 0.030
    t_fault = ls.now
    exc = _excursion_after(ls, t_fault)
    t, why = ls.ctrl.guard.events[0]
    assert "old, beyond the 15 ms wrench deadline" in why and t - t_fault <= 0.002
    assert exc < 5.0


def test_nan_wrench_trips_at_once():
    ls = _setup("virtual")
    ls.run(2.0)
    ls.model.nan = True
    t_fault = ls.now
    exc = _excursion_after(ls, t_fault)
    t, why = ls.ctrl.guard.events[0]
    assert "non-finite" in why and t - t_fault <= 0.002
    assert exc < 5.0


def test_estop_and_clock_jump_end_in_the_safe_state():
    ls = _setup("wrench")
    ls.run(1.0)
    ls.sup.safe(ls.now, "e-stop key")
    ls.run(0.05)
    assert "supervisor ordered" in ls.ctrl.guard.reason
    ls = _setup("wrench")
    ls.run(1.0)
    ls.rig.rig.time -= 2.0                       # the rig's sample clock jumps back
    ls.run(0.01)
    assert "clock jumped" in ls.ctrl.guard.reason


def test_random_and_malformed_payloads_are_counted_and_rejected():
    ls = _setup("wrench")
    ls.run(0.5)
    rng = np.random.default_rng(0)
    good = Codec(KEY, source="rig").encode("sensors", 10 ** 6, 0.5, {"Q": np.zeros(6), "p": np.zeros(6), "s": np.zeros(6),
                                                         "saturated": np.zeros(18)})
    n = 0
    before = ls.ctrl.inbox.rejected + ls.rig.inbox.rejected
    for k in range(10000):
        kind = k % 4
        if kind == 0:
            payload = rng.bytes(int(rng.integers(0, 400)))
        elif kind == 1:                           # a good message with bits flipped
            b = bytearray(good)
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
            payload = bytes(b)
        elif kind == 2:
            payload = good[: int(rng.integers(0, len(good)))]
        else:
            payload = b"SH" + rng.bytes(100)
        for stream, handler in (("sensors", ls.ctrl.on_sensors), ("wrench", ls.ctrl.on_wrench),
                                ("state", ls.ctrl.on_state), ("valves", ls.rig.on_valves)):
            handler(payload, ls.now)
            n += 1
    after = ls.ctrl.inbox.rejected + ls.rig.inbox.rejected
    assert after - before == n                   # every one counted and rejected
    ls.run(0.5)
    assert ls.ctrl.guard.reason is None          # and the run goes on


def test_a_foreign_publisher_cannot_move_the_rig():
    ls = _setup("wrench")
    ls.run(0.5)
    u_before = ls.rig.u.copy()
    foreign = Codec(b"not-this-run", source="controller")
    for k in range(50):
        bad = foreign.encode("valves", 10 ** 6 + k, ls.now, {"u": np.full(6, 10.0)})
        ls.rig.on_valves(bad, ls.now)
        unauth = Codec(b"", source="controller").encode("valves", 10 ** 6 + k, ls.now, {"u": np.full(6, 10.0)})
        ls.rig.on_valves(unauth, ls.now)
    assert np.array_equal(ls.rig.u, u_before)
    assert ls.rig.inbox.reasons.get("valves: bad run token (not a process of this run)") == 100
    assert ls.rig.inbox.accepted > 0          # the run's own controller still commands it


def test_model_handover_is_bumpless():
    ls = _setup("virtual", wrench=(-20.0, 0, 0, 0, 0, 0))
    ls.run(2.0)
    # a second model process (another facet model) takes over with a 15 N / 0.5 Nm different target
    new = StubModel(ls.ctrl.codec, (-5.0, 0, 0, 0.5, 0, 0), flags=FLAG_TAKEOVER)
    ls.swap_model(new)
    targets = []
    for _ in range(1500):
        ls.tick()
        targets.append(ls.ctrl.target.copy())
    d = np.abs(np.diff(np.array(targets), axis=0))
    assert d[:, :3].max() <= 2.0 and d[:, 3:].max() <= 0.05
    assert targets[-1] == pytest.approx([-5.0, 0, 0, 0.5, 0, 0], abs=1e-9)
    assert ls.ctrl.guard.reason is None


def test_documented_layout_drives_a_minimal_rig():
    """A rig written from docs/interfaces.md alone (struct formats, no project encoder)."""
    import hashlib
    import hmac
    import time

    def tag(data):
        return hmac.new(KEY, data, hashlib.sha256).digest()[:16]

    run_id = bytes.fromhex("0123456789abcdef")
    HEAD = "<2sBBB3x8sIIdQI4x"              # 48 bytes

    def sensors_payload(seq, t, Q, p, s):
        body = struct.pack("<36d", *Q, *p, *s, *([0.0] * 18))
        head = struct.pack(HEAD, b"SH", 3, 1, 2, run_id, seq, 0, t, time.time_ns(), len(body))
        return head + body + tag(head + body)

    def valves_of(payload):
        magic, ver, tid, src, rid, seq, flags, t, tns, blen = struct.unpack_from(HEAD, payload)
        assert magic == b"SH" and ver == 3 and tid == 2 and src == 3 and rid == run_id and blen == 48
        assert hmac.compare_digest(tag(payload[:48 + blen]), payload[48 + blen:])
        return np.array(struct.unpack_from("<6d", payload, 48))

    # the minimal rig: a test bed per leg, clamped; it answers valve commands
    from platform_ctrl.plant import TestBed
    bed = TestBed(6, effects=Effects.none())
    bed.set_pressure([2.5e5] * 6)
    codec = Codec(KEY, run_id)
    sup = SupervisorNode(load_protocol("demo_wrench"), codec, "wrench")
    ctrl = ControllerNode(G, MODELS, codec, "improved", expect_noise=False)
    sup.arm()
    sup.start(0.0)
    u = np.full(6, 4.3)
    seq = 0
    for k in range(2000):
        now = k * 1e-3
        for st, payload in sup.tick(now) if k % 10 == 0 else []:
            ctrl.on_state(payload, now)
        for _ in range(1):
            bed.step(u)
        meas = bed.measure()
        for st, payload in ctrl.on_sensors(sensors_payload(seq, now, meas.Q, meas.p, meas.s), now):
            if st == "valves":
                u = valves_of(payload)
        seq += 1
    assert ctrl.inbox.rejected == 0 and ctrl.guard.reason is None
    assert np.all((u >= 0) & (u <= 10))
    # the legs follow the protocol's leg targets (Fx = -40 N PT1 at t = 2 s: about -37 N)
    Q_T = ks.leg_forces(G, np.eye(3), G.p_EE0, sup.load() + ctrl.weight_wrench())
    assert np.abs(bed.Q - Q_T).max() < 5.0


FLX = '''
name = "flx_short"
mode = "virtual"
frame = "segment"
[preload]
"Fz [N]" = -49.0
"ramp [s]" = 0.5
[[segment]]
type = "ramp"
name = "to 1.8 Nm"
"My [Nm]" = 1.8
"duration [s]" = 1.5
[[segment]]
type = "hold"
name = "hold"
"duration [s]" = 2.5
'''


def test_virtual_specimen_reproduces_the_model_equilibrium(tmp_path):
    """Nothing in the slot, the model in the loop: the platform settles where C6 would
    sit under 49 N preload + 1.8 Nm flexion (the model's own statics)."""
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium
    f = tmp_path / "flx.toml"
    f.write_text(FLX)
    ls = Lockstep(build("virtual", load_protocol(str(f))))
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(4.4)
    assert ls.ctrl.guard.reason is None
    seg = Segment()
    pre = solve_equilibrium(seg, seg.load(np.array([0, 0, -49.0]), np.zeros(3)))
    eq = solve_equilibrium(seg, seg.load(np.array([0, 0, -49.0]), np.array([0, 1.8, 0])), pre.q)
    model_deg = np.degrees(seg.displacement(eq.q)[4] - seg.displacement(pre.q)[4])
    # C6 rotates under the fixed C5: the platform's phiy is minus C5's rotation on C6
    hil_deg = -np.degrees(ls.ctrl.pose[4] - ls.ctrl.pose0[4])
    assert model_deg == pytest.approx(5.24, abs=0.05)   # the validation table's FLX (default set)
    assert hil_deg == pytest.approx(model_deg + np.degrees(seg.displacement(pre.q)[4]), abs=0.25)


def test_implant_mode_reproduces_the_implanted_statics(tmp_path):
    """An elastomeric disc in the slot, the model renders the tissues without disc: under
    49 N + 1.8 Nm flexion C5 settles where the implanted segment's statics put it (the
    coupling must not carry the implant's share, or the tissues are evaluated at the wrong
    pose: docs/hil.md, "Share of the implant")."""
    from vertebra_model.implants import ElastomericDisc, implanted_equilibrium
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium
    f = tmp_path / "flx_implant.toml"
    f.write_text(FLX.replace('mode = "virtual"', 'mode = "implant"'))
    ls = Lockstep(build("implant", load_protocol(str(f)), implant=ElastomericDisc()))
    assert ls.model.coupling.share_centre is None        # the disc's share on all six axes
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(4.4)
    assert ls.ctrl.guard.reason is None
    tissues, implant, intact = Segment(disc=False), ElastomericDisc(), Segment()
    unloaded = implanted_equilibrium(tissues, implant, (np.zeros(3), np.zeros(3)))
    eq = implanted_equilibrium(tissues, implant, (np.array([0, 0, -49.0]), np.array([0, 1.8, 0])),
                               unloaded.q, from_load=unloaded.load)
    ref = solve_equilibrium(intact, intact.load(np.zeros(3), np.zeros(3)))     # the TCP's neutral pose
    pred_deg = np.degrees(eq.displacement[4] - intact.displacement(ref.q)[4])
    hil_deg = -np.degrees(ls.ctrl.pose[4] - ls.ctrl.pose0[4])
    assert pred_deg == pytest.approx(4.43, abs=0.05)    # default (biofidelic) set's tissues
    assert hil_deg == pytest.approx(pred_deg, abs=0.05)


def test_implant_specimen_keeps_the_implant_damping():
    """The simulated implant brings its own damping into the rig (without it a stiff disc
    rings in the force loop: docs/hil.md, "Rig bug found and fixed"), and at least 5 % of
    critical on every axis."""
    from spinehil.hil.specimens import JIG_DESIGN_INERTIA, ImplantSpecimen, share_axes_of
    from vertebra_model.implants import BallSocketImplant, ElastomericDisc
    s = ImplantSpecimen(ElastomericDisc(), G)
    assert np.diag(s.D)[:3] == pytest.approx([1000.0] * 3, rel=0.02)       # Ns/m, the disc's b
    crit = 2 * np.sqrt(np.abs(np.diag(s.K)) * JIG_DESIGN_INERTIA)
    assert np.all(np.diag(s.D) >= 0.05 * crit - 1e-9)
    bs = BallSocketImplant()
    anchor = np.copy(bs.state)
    ImplantSpecimen(bs, G)
    assert np.allclose(bs.state, anchor)                # the damping probes leave its friction state
    assert share_axes_of(bs)[0] == "forces" and np.allclose(share_axes_of(bs)[1], bs.centre)
    assert share_axes_of(ElastomericDisc()) == ("all", None)


def test_virtual_specimen_is_stable_without_the_muscles_hysteresis(tmp_path):
    """With the plant's effects off nothing but the loop damps the virtual specimen: without
    the band-limited coupling damper it rocks (docs/hil.md, "Why the damper")."""
    from platform_ctrl.plant import Effects
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium
    seg = Segment()
    statics = np.degrees(seg.displacement(solve_equilibrium(
        seg, seg.load(np.array([0, 0, -49.0]), np.array([0, 1.8, 0]))).q)[4])   # 5.19 deg (default set)
    f = tmp_path / "flx.toml"
    f.write_text(FLX)
    ls = Lockstep(build("virtual", load_protocol(str(f)), effects=Effects.none()))
    ls.sup.arm()
    ls.sup.start(0.0)
    seen = []
    ls.run(4.4, lambda l: seen.append(-np.degrees(l.ctrl.pose[4] - l.ctrl.pose0[4])) if l.k >= 3400 else None)
    assert ls.ctrl.guard.reason is None
    assert min(seen) > statics - 0.16 and max(seen) < statics + 0.34      # no rocking


def test_replay_rig_feeds_recorded_samples(tmp_path):
    """--rig replay: a channel CSV (as the recorder exports) drives the controller."""
    from spinehil.hil.nodes import ReplayRigNode
    ls = _setup("wrench")
    rows = []
    for k in range(300):
        ls.tick()
        m = ls.ctrl.meas
        rows.append([ls.now] + list(m.Q) + list(m.p / 1e5) + list(m.s * 1e3))
    head = ["t [s]"] + [f"Q{i} [N]" for i in range(1, 7)] + [f"p{i} [bar]" for i in range(1, 7)] + \
        [f"s{i} [mm]" for i in range(1, 7)]
    f = tmp_path / "replay.csv"
    f.write_text(",".join(head) + "\n" + "\n".join(",".join(repr(float(x)) for x in r) for r in rows) + "\n")
    codec = Codec(KEY)
    rep = ReplayRigNode(f, codec)
    ctrl = ControllerNode(G, MODELS, codec, "improved", expect_noise=False)
    poses = []
    for k in range(299):
        for st, payload in rep.tick(k * 1e-3):
            ctrl.on_sensors(payload, k * 1e-3)
        poses.append(ctrl.pose.copy())
    assert ctrl.inbox.rejected == 0 and rep.done
    assert np.allclose(poses[-1], ls.ctrl.pose, atol=1e-6)


RAMP_HOLD_IMPLANT = '''
name = "implant_flexion_hold"
mode = "implant"
frame = "segment"
[specimen]
type = "elastomeric"
[preload]
"Fz [N]" = -49.0
"ramp [s]" = 0.5
[[segment]]
type = "ramp_hold"
name = "flexion 1.8 Nm"
"My [Nm]" = 1.8
"ramp [s]" = 1.0
"hold [s]" = 2.5
"return [s]" = 0.5
'''


def test_implant_test_report_matches_the_implanted_statics(tmp_path):
    """spinehil implant-test at the end of a 1.8 Nm hold: C5's rotation from the rig's strokes
    and the implant's load from its load cells, beside the implanted and intact statics."""
    from spinehil.implant_run import format_implant_test, implant_test
    f = tmp_path / "hold.toml"
    f.write_text(RAMP_HOLD_IMPLANT)
    res = implant_test(str(f))
    assert res["implant"] == "elastomeric"
    r = next(r for r in res["instants"] if r["phase"].endswith("hold"))     # the end of the hold
    assert r["axis"] == "My" and r["moment_Nm"] == pytest.approx(1.8)
    rot = r["rotation_deg"]
    assert rot["hil"] == pytest.approx(rot["implanted_model"], abs=0.05)
    assert abs(rot["intact_model"] - rot["implanted_model"]) > 0.1      # the implant does change it
    # what the load cells say the implant carries, against the implanted statics
    assert r["implant_hil"]["compression_share"] == pytest.approx(r["implant_model"]["compression_share"], abs=0.05)
    assert r["implant_hil"]["moment_share"] == pytest.approx(r["implant_model"]["moment_share"], abs=0.05)
    assert "implanted model" in format_implant_test(res)


def test_ball_and_socket_implant_at_a_hold(tmp_path):
    """The articulating implant (the virtual C6 turns about the ball's centre, a rendered
    rotational damper): at the end of a 1.8 Nm hold within 0.2 deg of the implanted statics."""
    from spinehil.implant_run import implant_test
    f = tmp_path / "hold_bs.toml"
    f.write_text(RAMP_HOLD_IMPLANT.replace('type = "elastomeric"', 'type = "ball_socket"'))
    res = implant_test(str(f))
    assert res["implant"] == "ball_socket"
    r = next(r for r in res["instants"] if r["phase"].endswith("hold"))
    assert r["rotation_deg"]["hil"] == pytest.approx(r["rotation_deg"]["implanted_model"], abs=0.2)
    assert r["implant_hil"]["compression_share"] == pytest.approx(r["implant_model"]["compression_share"], abs=0.15)


# the rendering target (issue 16, docs/hil.md "Rendering accuracy"): every extreme within 0.3 deg of
# the implanted statics under 0.5 Hz cycles; missed, the largest errors measured (lockstep, thesis
# parameter set) are the xfail reasons
BALL_SOCKET_TARGET_DEG = 0.3
BALL_SOCKET_MEASURED = {"none": "0.40 deg (flexion/extension) and 0.90 deg (lateral bending), 2026-12-16",
                        "all": "1.37 deg (flexion) and 0.82 deg (lateral bending)"}


@pytest.mark.slow          # fewer cycles in the default suite: tests/test_short_runs.py
@pytest.mark.parametrize("effects", [pytest.param(e, marks=pytest.mark.xfail(
    strict=False, raises=AssertionError,
    reason=f"measured {BALL_SOCKET_MEASURED[e]} against {BALL_SOCKET_TARGET_DEG} deg"))
    for e in ("none", "all")])
def test_ball_and_socket_under_half_hertz_cycles(effects):
    """protocols/implant_ball_socket.toml (+-1.5 Nm flexion/extension, +-0.5 Nm lateral
    bending, 50-150 N, 0.5 Hz): at each extreme near the implanted statics. It guards the
    articulating coupling (a share low-passed on the force axes overshoots flexion) and the
    series damper (one sized for the coupling alone lags lateral bending), docs/hil.md."""
    from spinehil.implant_run import implant_test
    res = implant_test("implant_ball_socket", effects=effects)
    assert res["implant"] == "ball_socket"
    assert sorted({r["axis"] for r in res["instants"]}) == ["Mx", "My"]
    for r in res["instants"]:
        assert abs(r["rotation_deg"]["hil"]) > 1.0            # it does move
    for r in res["instants"]:
        err = abs(r["rotation_deg"]["hil"] - r["rotation_deg"]["implanted_model"])
        assert err < BALL_SOCKET_TARGET_DEG, (r["phase"], r["moment_Nm"], err)


def test_demo_and_run_commands_reach_run_hil(tmp_path, monkeypatch):
    """The CLI wiring of `spinehil demo` and `spinehil run` (the processes themselves are
    tested in test_hil_processes): every option reaches run_hil."""
    import spinehil.hil.launcher
    from spinehil import cli
    calls = []

    ending = {"outcome": "done", "reasons": []}

    def fake(protocol, out, **kw):
        calls.append((protocol, out, kw))
        return {"wall_s": 0.0, "processes": {}, **ending}
    monkeypatch.setattr(spinehil.hil.launcher, "run_hil", fake)
    assert cli.main(["demo", "--out", str(tmp_path / "d")]) == 0
    # a run that ended safe (here: a process died) exits 1, the demo as well
    ending.update(outcome="safe", reasons=["process controller exited during the run (status -9)"])
    assert cli.main(["demo", "--out", str(tmp_path / "d")]) == 1
    assert cli.main(["run", "demo_wrench", "--out", str(tmp_path / "d")]) == 1
    ending.update(outcome="done", reasons=[])
    assert cli.main(["run", "demo_wrench", "--models", "M", "--out", str(tmp_path / "d")]) == 0
    assert calls[-1][2]["models"] == "M"
    assert calls[-1][0] == "demo_wrench" and calls[-1][2]["implant"] is None
    assert cli.main(["run", "implant_siskey", "--implant", "ball_socket", "--out", str(tmp_path / "r")]) == 0
    assert calls[-1][2]["implant"] == "ball_socket" and calls[-1][2]["mode"] == "implant"
    assert calls[-1][2]["rt_priority"] is False
    assert cli.main(["run", "demo", "--rt", "--out", str(tmp_path / "rt")]) == 0
    assert calls[-1][2]["rt_priority"] is True


def _target_steps(ls, n):
    """Largest change of the controller's target from one sample to the next over n
    ticks, from the target before them (forces [N], moments [Nm])."""
    targets = [ls.ctrl.target.copy()]
    for _ in range(n):
        ls.tick()
        targets.append(ls.ctrl.target.copy())
    d = np.abs(np.diff(np.array(targets), axis=0))
    return d[:, :3].max(), d[:, 3:].max()


@pytest.mark.slow  # the model handover in the default suite: test_model_handover_is_bumpless
def test_swapping_the_cylinder_model_for_the_hyperellipsoid_one_is_bumpless(tmp_path):
    """A second model process (the other facet model) takes over the wrench stream mid-run."""
    from spinehil.hil.nodes import ModelNode
    from vertebra_model.model import Segment
    f = tmp_path / "flx.toml"
    f.write_text(FLX)
    ls = Lockstep(build("virtual", load_protocol(str(f)), key=KEY))
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(2.5)                                     # preload on, flexion ramping
    before = _target_steps(ls, 200)
    new = ModelNode(Segment(facets="hyperellipsoid"), G, ls.ctrl.codec, "virtual", "hyperellipsoid")
    new.takeover = True
    ls.swap_model(new)
    dF, dM = _target_steps(ls, 1200)
    assert dF <= 2.0 and dM <= 0.05, (dF, dM, before)
    assert ls.ctrl.took_over and ls.ctrl.guard.reason is None
    assert ls.ctrl.inbox.rejected == 0
    # the replaced process, still publishing, no longer moves the target
    w = ls.ctrl.target.copy()
    old = ls.ctrl.codec.for_source("model").encode("wrench", 10 ** 6, ls.ctrl.t_sample, {"wrench": np.full(6, 0.5), "pose_seq": [0]})
    ls.ctrl.on_wrench(old, ls.now)
    assert np.array_equal(ls.ctrl.target, w) and ls.ctrl.inbox.rejected == 1


@pytest.mark.slow  # the replay rig in the default suite: test_recorder's replay test; the handover: the model's
def test_swapping_the_simulated_rig_for_a_replay_is_bumpless(tmp_path):
    """The rig process is replaced mid-run by a replay of a recording that takes over the
    sensor stream (takeover flag, its sample clock and sequence going on). The recording
    is of another run of the same protocol (another seed of the plant's spread and noise),
    so the replayed pose does not continue the live one exactly."""
    from spinehil.hil.nodes import ReplayRigNode
    f = tmp_path / "flx.toml"
    f.write_text(FLX)
    proto = load_protocol(str(f))
    rec = Lockstep(build("virtual", proto, key=KEY, seed=1))
    rec.sup.arm()
    rec.sup.start(0.0)
    rec.run_recording_sensors(4.0, tmp_path / "other_run.csv")
    ls = Lockstep(build("virtual", proto, key=KEY, seed=0))
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(2.5)
    clock = ls.rig.rig.time
    replay = ReplayRigNode(tmp_path / "other_run.csv", ls.ctrl.codec)
    replay.take_over(clock, ls.rig.seq - 1)         # the recording's sample at the live clock
    pose_before = ls.ctrl.pose.copy()
    ls.swap_rig(replay)
    dF, dM = _target_steps(ls, 1200)
    jump = np.abs(ls.ctrl.pose - pose_before)
    assert dF <= 2.0 and dM <= 0.05, (dF, dM, jump)
    assert ls.ctrl.rig_took_over and ls.ctrl.guard.reason is None
    assert ls.ctrl.inbox.rejected == 0 and ls.rig.k > 0
    # the replaced simulator, were it still publishing, is not listened to
    old = ls.ctrl.codec.for_source("rig").encode("sensors", 10 ** 6, ls.ctrl.t_sample + 1e-3,
                               {"Q": np.zeros(6), "p": np.zeros(6), "s": np.zeros(6), "saturated": np.zeros(18)})
    pose = ls.ctrl.pose.copy()
    ls.ctrl.on_sensors(old, ls.now)
    assert np.array_equal(ls.ctrl.pose, pose) and ls.ctrl.inbox.rejected == 1



SHORT_WRENCH = '''
name = "short_wrench"
description = "one 1 s step on a spring, for the stability bench"
mode = "wrench"
frame = "tcp"
metrics = ["tracking_rms"]

[specimen]
type = "spring"
description = "a linear spring"
"kx [N/mm]" = 500.0
"ky [N/mm]" = 500.0
"kz [N/mm]" = 500.0
"kphix [Nm/deg]" = 2.0
"kphiy [Nm/deg]" = 2.0
"kphiz [Nm/deg]" = 2.0

[limits]
"Fx [N]" = 60.0

[[segment]]
type = "step"
name = "Fx"
"Fx [N]" = -20.0
"pt1 [s]" = 0.2
"duration [s]" = 1.0
'''


def test_stability_bench_scales_the_specimen_of_a_wrench_protocol(tmp_path, monkeypatch):
    """bench stability in wrench mode scales the specimen's stiffness (thesis chapter 6),
    not a virtual coupling, and reports what it scaled."""
    import platform_ctrl.plant as plant
    from spinehil.bench import bench_stability
    f = tmp_path / "short_wrench.toml"
    f.write_text(SHORT_WRENCH)
    seen = []
    orig = plant.PlatformRig.__init__

    def spy(self, g, specimen, *a, **kw):
        seen.append(np.diag(specimen.K).copy())
        orig(self, g, specimen, *a, **kw)
    monkeypatch.setattr(plant.PlatformRig, "__init__", spy)
    res = bench_stability([str(f)], scales=(1.0, 3.0), progress=False)
    r = res["protocols"][str(f)]
    assert r["mode"] == "wrench" and r["scaled"] == "specimen K"
    assert [x["scale"] for x in r["runs"]] == [1.0, 3.0] and r["margin"] == 3.0
    assert np.allclose(seen[1], 3.0 * seen[0]) and seen[0][0] == pytest.approx(500e3)


def test_coupling_damper_damps_each_mode_at_its_own_stiffness():
    """coupling.coupling_damper: 0.3 of critical for the tissues' tangent in series with the
    coupling, a full matrix: a stiff specimen gets the coupling's damper, a free direction
    (a joint's neutral zone, here an oblique one) none, and every mode its damping ratio."""
    from spinehil.hil.coupling import coupling_damper
    K_c, m = np.array([60.0, 60.0, 60.0]), np.array([0.03] * 3)
    D = coupling_damper(np.eye(3) * 1e6, K_c, m, 0.3)
    assert np.allclose(D, np.diag(2 * 0.3 * np.sqrt(K_c * m)), rtol=1e-4)
    v = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)            # free: bending with coupled rotation
    K_t = 40.0 * (np.eye(3) - np.outer(v, v))
    D = coupling_damper(K_t, K_c, m, 0.3)
    assert np.allclose(D @ v, 0.0, atol=1e-6) and np.allclose(D, D.T)      # vs entries ~0.25
    k_s = 40.0 * 60.0 / 100.0                              # a stiff direction: series stiffness
    u = np.array([0.0, 1.0, 0.0])
    assert u @ D @ u == pytest.approx(2 * 0.3 * np.sqrt(k_s * 0.03), rel=1e-9)
    assert np.allclose(coupling_damper(np.zeros((3, 3)), K_c, m, 0.3), 0.0)


def test_a_valve_input_delay_found_previews_the_wrench_mode_target():
    """A calibration holding the valves' input delay (what spinehil residual found, through
    --models DIR): in wrench mode the controller aims its pressures at the protocol's load that
    far ahead, as bench control does; without the delay, no preview."""
    from dataclasses import replace
    from platform_ctrl.calibration import Calibration
    proto = load_protocol("demo_wrench")
    cal = replace(Calibration.from_channels({}, 6), input_delay=np.full(6, 0.015))

    def leads(mode, calibration, seconds):
        ls = Lockstep(build(mode, proto, calibration=calibration))
        node, got = ls.ctrl, []
        step = node.ctrl.step

        def spy(t, meas, F_T, F_T_lead=None):
            if F_T_lead is not None:
                # protocol time now: the run started at 0 (the supervisor's own t_protocol moves
                # every 2 ms, its state's period)
                want = node.pfc.leg_targets(proto.target(ls.now + 0.015) + node.weight_wrench())
                got.append(float(np.abs(F_T_lead - want).max()))
                got.append(float(np.abs(F_T_lead - F_T).max()))
            return step(t, meas, F_T, F_T_lead)
        node.ctrl.step = spy
        ls.sup.arm()
        ls.sup.start(0.0)
        ls.run(seconds)
        assert ls.ctrl.guard.reason is None, ls.ctrl.guard.reason
        return got

    got = leads("wrench", cal, 3.0)
    assert got and max(got[0::2]) < 1e-6          # the target 15 ms ahead, exactly
    assert max(got[1::2]) > 0.05                   # on the ramp it is not the target now
    assert leads("wrench", None, 0.5) == []


def test_the_preview_stops_when_the_supervisor_runs_another_program():
    """The controller previews its own --protocol; where the supervisor's load is not that
    program's at the supervisor's protocol time, it stops previewing."""
    from dataclasses import replace
    from platform_ctrl.calibration import Calibration
    cal = replace(Calibration.from_channels({}, 6), input_delay=np.full(6, 0.015))
    ls = Lockstep(build("wrench", load_protocol("demo_wrench"), calibration=cal))
    ls.ctrl.preview = load_protocol("pure_moment_flexext")       # as if started with another program
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(1.0)
    assert ls.ctrl.preview is None


def test_the_force_loops_step_on_the_sample_clock():
    """The controller's force loops advance by the time between the rig's samples, not by its
    own loop clock: a simulated rig starved of CPU samples less often than the wall clock runs
    (docs/hil.md, "Fewer messages, sequenced start")."""
    ls = Lockstep(build("wrench", load_protocol("demo_wrench")))
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(0.5)
    node = ls.ctrl
    assert node.ctrl.t_last == node.t_sample
    t0 = node.t_sample
    node.on_sensors(ls.rig.tick(ls.now + 0.004)[0][1], ls.now + 0.004)     # the loop 4 ms on, the rig 1 ms
    assert node.ctrl.t_last == node.t_sample == pytest.approx(t0 + 1e-3)

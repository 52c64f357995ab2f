"""Load protocols (spinehil.hil.protocol): shipped files, target histories, validation errors."""

import math

import numpy as np
import pytest

import protocols as shipped
from spinehil.core.errors import InputError, ParameterError
from spinehil.hil.protocol import (AXES, available_protocols, load_protocol, parse_protocol,
                               platform_capability)

SHIPPED = {"demo", "moroney_hil", "platform_fig5_6", "platform_fig5_8", "pure_moment_flexext",
           "pure_moment_lateral", "pure_moment_axial", "implant_siskey", "implant_ball_socket",
           "multiaxis_equivalence"}

# Largest rates each program may have [N/s, Nm/s], worked out by hand from the files:
# ramps |dv|/duration, PT1 |dv|/T, sine 2 pi h f A, triangle 4 h f A.
MAX_RATE = {
    "demo": (49.0 / 3.0, 1.8 / 2.0),
    "moroney_hil": (73.6 / 2.0, 1.8 / 2.0),
    "platform_fig5_6": (40.0 / 2.0, 0.0),
    "platform_fig5_8": (0.0, 2.0 / 2.0),
    "pure_moment_flexext": (49.0 / 3.0, 3.6 / 4.0),
    "pure_moment_lateral": (49.0 / 3.0, 3.6 / 4.0),
    "pure_moment_axial": (49.0 / 3.0, 3.6 / 4.0),
    "implant_siskey": (2 * math.pi * 2 * 0.5 * 50.0, 2 * math.pi * 0.5 * 3.0),
    "implant_ball_socket": (2 * math.pi * 2 * 0.5 * 50.0, 2 * math.pi * 0.5 * 1.5),
    "multiaxis_equivalence": (500.0 / 10.0, 2 * math.pi * 0.1 * 8.0),
}
DT = 1e-3


@pytest.fixture(scope="module")
def protocols():
    """Every HIL protocol in protocols/ (the ones above and any others added there)."""
    return {n: load_protocol(n) for n in available_protocols()}


def test_every_shipped_file_loads(protocols):
    assert SHIPPED <= set(protocols)
    for name, p in protocols.items():
        assert p.name == name
        assert p.duration > 0
        assert p.mode in ("virtual", "implant", "wrench")
        assert p.frame in ("segment", "tcp")
        assert np.all(p.envelope[:, 0] >= p.capability[:, 0]) and np.all(p.envelope[:, 1] <= p.capability[:, 1])
        lim = p.limits.wrench
        assert np.all(np.abs(p.envelope) <= lim[:, None] + 1e-9)
        if p.mode == "wrench":
            assert p.specimen is not None
        if p.mode == "virtual":
            assert p.frame == "segment"
    # by path as well as by name
    q = load_protocol(shipped.path("demo"))
    assert q.duration == protocols["demo"].duration


def test_static_moroney_file_is_not_a_hil_protocol():
    from vertebra_model.validation import LOAD_CASES_FILE
    with pytest.raises(ParameterError, match="static load-case file"):
        load_protocol(LOAD_CASES_FILE)


def test_unknown_name_suggests():
    with pytest.raises(ParameterError, match="did you mean 'demo'"):
        load_protocol("dmeo")


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_targets_continuous_at_1ms(protocols, name):
    p = protocols[name]
    t = np.arange(0.0, p.duration + 0.5, DT)
    w = p.targets(t)
    d = np.abs(np.diff(w, axis=0))
    fr, mr = MAX_RATE[name]
    assert d[:, :3].max() <= fr * DT * 1.001 + 1e-9, d[:, :3].max() / DT
    assert d[:, 3:].max() <= mr * DT * 1.001 + 1e-9, d[:, 3:].max() / DT
    # starts and ends unloaded
    assert np.all(w[0] == 0.0)
    assert np.all(p.target(p.duration) == 0.0) and np.all(w[-1] == 0.0)


def test_phases_cover_the_run(protocols):
    for name, p in protocols.items():
        ph = p.phases
        assert ph[0].t_start == 0.0, name
        assert ph[-1].t_end == pytest.approx(p.duration), name
        for a, b in zip(ph, ph[1:]):
            assert a.t_end == pytest.approx(b.t_start, abs=1e-12), name
        assert all(x.t_end > x.t_start and x.name for x in ph), name
        for i, x in enumerate(ph):
            assert p.phase_at(0.5 * (x.t_start + x.t_end)) == i, name


def test_targets_match_scalar_target(protocols):
    p = protocols["implant_siskey"]
    t = np.linspace(0.0, p.duration + 1.0, 777)
    assert np.allclose(p.targets(t), np.array([p.target(x) for x in t]), atol=1e-12)
    with pytest.raises(InputError):
        p.target(-0.1)
    with pytest.raises(InputError):
        p.target(float("nan"))


def _hold_value(p, phase_name):
    x = next(ph for ph in p.phases if ph.name == phase_name)
    vals = p.targets(np.linspace(x.t_start, x.t_end - 1e-9, 20))
    assert np.ptp(vals, axis=0).max() < 1e-12, phase_name
    return vals[0]


def test_demo_reaches_its_values(protocols):
    p = protocols["demo"]
    assert 40.0 <= p.duration <= 55.0
    assert p.target(5.0) == pytest.approx([0, 0, -49.0, 0, 0, 0])
    assert p.target(1.5) == pytest.approx([0, 0, -24.5, 0, 0, 0])
    assert _hold_value(p, "flexion hold") == pytest.approx([0, 0, -49.0, 0, 1.8, 0])
    assert _hold_value(p, "extension hold") == pytest.approx([0, 0, -49.0, 0, -1.8, 0])
    assert _hold_value(p, "lateral bending right hold") == pytest.approx([0, 0, -49.0, 1.8, 0, 0])
    assert _hold_value(p, "lateral bending left hold") == pytest.approx([0, 0, -49.0, -1.8, 0, 0])
    assert _hold_value(p, "axial rotation left hold") == pytest.approx([0, 0, -49.0, 0, 0, 1.8])
    assert _hold_value(p, "axial rotation right hold") == pytest.approx([0, 0, -49.0, 0, 0, -1.8])
    assert p.target(7.0)[4] == pytest.approx(1.8)     # ramp 5..7 s
    assert p.target(6.0)[4] == pytest.approx(0.9)
    assert p.principal_axes(8.0) == ("My",)


def test_moroney_hil_holds_the_moroney_cases(protocols):
    from vertebra_model.validation import load_cases
    cases = load_cases()
    p = protocols["moroney_hil"]
    assert np.allclose(p.preload[:3], cases.preload_force)
    for c in cases.cases:
        w = _hold_value(p, f"{c.name} hold")
        assert np.allclose(w[:3], cases.preload_force + c.force), c.name
        assert np.allclose(w[3:], cases.preload_moment + c.moment), c.name
        x = next(ph for ph in p.phases if ph.name == f"{c.name} hold")
        assert x.t_end - x.t_start == pytest.approx(3.0)
        # back to the preload after the return ramp
        r = next(ph for ph in p.phases if ph.name == f"{c.name} return")
        assert np.allclose(p.target(r.t_end), np.r_[cases.preload_force, cases.preload_moment])
    assert p.frame == "segment" and p.mode == "virtual"


def test_pt1_steps_behave_as_pt1(protocols):
    p = protocols["platform_fig5_6"]
    T, F = 2.0, -40.0
    for t in (0.0, 0.5, 2.0, 6.0, 20.0):
        assert p.target(t)[0] == pytest.approx(F * (1 - math.exp(-t / T)), abs=1e-12)
    assert p.target(T)[0] / F == pytest.approx(1 - math.exp(-1))       # 63.2 % at one T
    assert (p.target(1e-3)[0] - p.target(0.0)[0]) / 1e-3 == pytest.approx(F / T, rel=1e-3)
    # second step: Fx stays, Fy rises as a PT1 from 40 s, Fz from 80 s
    for k, t0 in ((1, 40.0), (2, 80.0)):
        for tau in (0.0, 2.0, 10.0):
            w = p.target(t0 + tau)
            assert w[k] == pytest.approx(F * (1 - math.exp(-tau / T)), abs=1e-6)
            assert np.allclose(w[:k], F, atol=1e-6)
    assert np.allclose(p.target(119.999)[:3], F, atol=1e-6)
    assert np.allclose(p.target(119.999)[3:], 0.0)
    m = protocols["platform_fig5_8"]
    assert np.allclose(m.target(119.999), [0, 0, 0, 2, 2, 2], atol=1e-6)
    assert m.target(40.0 + T)[4] == pytest.approx(2.0 * (1 - math.exp(-1)))
    assert p.specimen.type == "shaft" and p.frame == "tcp" and p.mode == "wrench"


@pytest.mark.parametrize("name,axis", [("pure_moment_flexext", "My"), ("pure_moment_lateral", "Mx"),
                                       ("pure_moment_axial", "Mz")])
def test_pure_moment_cycles(protocols, name, axis):
    p = protocols[name]
    i = AXES.index(axis)
    for c in (1, 2, 3):
        assert _hold_value(p, f"cycle {c}/3: hold +1.8 Nm")[i] == pytest.approx(1.8)
        assert _hold_value(p, f"cycle {c}/3: hold -1.8 Nm")[i] == pytest.approx(-1.8)
        assert _hold_value(p, f"cycle {c}/3: hold +1.8 Nm")[2] == pytest.approx(-49.0)
    others = [j for j in range(3, 6) if j != i]
    t = np.arange(0.0, p.duration, 0.01)
    assert np.all(p.targets(t)[:, others] == 0.0)
    assert p.principal_axes(p.phases[4].t_start + 0.1) == (axis,)     # a hold inside the cycle


def test_siskey_profile(protocols):
    p = protocols["implant_siskey"]
    assert p.mode == "implant" and p.frame == "segment"
    env = p.envelope
    assert env[2, 0] == pytest.approx(-150.0) and env[2, 1] == 0.0
    for axis in ("My", "Mx", "Mz"):
        i = AXES.index(axis)
        seg = [ph for ph in p.phases if axis in p.principal_axes(0.5 * (ph.t_start + ph.t_end))]
        t0, t1 = seg[0].t_start, seg[-1].t_end
        assert t1 - t0 == pytest.approx(6.0)       # 3 cycles at 0.5 Hz
        w = p.targets(np.linspace(t0, t1, 6001))
        assert w[:, i].max() == pytest.approx(3.0, abs=1e-6) and w[:, i].min() == pytest.approx(-3.0, abs=1e-6)
        assert w[:, 2].max() == pytest.approx(-50.0) and w[:, 2].min() == pytest.approx(-150.0, abs=1e-6)
        # axial load peaks (-150 N) at the moment extremes
        assert w[np.argmax(w[:, i]), 2] == pytest.approx(-150.0, abs=1e-3)


def test_siskey_cap_binds(segment):
    """The profile's angles need more than 3 Nm in the intact model (the file's comment)."""
    from vertebra_model.statics import solve_equilibrium
    eq0 = solve_equilibrium(segment, segment.load([0, 0, -50.0], [0, 0, 0]))
    d0 = segment.displacement(eq0.q)
    for i, M, target_deg in ((1, 3.0, 7.5), (1, -3.0, 7.5), (0, 3.0, 6.0), (2, 3.0, 6.0)):
        m = np.zeros(3)
        m[i] = M
        eq = solve_equilibrium(segment, segment.load([0, 0, -50.0], m), eq0.q)
        ang = abs(math.degrees(segment.displacement(eq.q)[3 + i] - d0[3 + i]))
        assert 2.0 < ang < target_deg


def test_equivalence_protocol(protocols):
    p = protocols["multiaxis_equivalence"]
    assert p.metrics[0] == "non_principal_rms"
    assert p.specimen.type == "spring"
    k = np.diag(p.specimen.stiffness)
    assert np.allclose(k[:3], 500e3) and np.allclose(k[3:], 2.0 * 180 / math.pi)
    names = [ph.name for ph in p.phases]
    for pre in (0, 500):
        for ax in ("Mx", "My", "Mz"):
            for wave in ("sine", "triangle"):
                x = p.phases[names.index(f"{ax} {wave}, {pre} N")]
                assert x.t_end - x.t_start == pytest.approx(30.0)        # 3 cycles at 0.1 Hz
                w = p.targets(np.linspace(x.t_start, x.t_end, 3001))
                i = AXES.index(ax)
                assert w[:, i].max() == pytest.approx(8.0, abs=1e-6)
                assert np.allclose(w[:, 2], -float(pre))
                assert p.principal_axes(0.5 * (x.t_start + x.t_end)) == (ax,)
    # triangle at a quarter period = peak, at an eighth = half (linear)
    x = p.phases[names.index("My triangle, 0 N")]
    assert p.target(x.t_start + 1.25)[4] == pytest.approx(4.0)
    assert p.target(x.t_start + 2.5)[4] == pytest.approx(8.0)


def test_limits_violations(protocols):
    lim = protocols["demo"].limits
    assert lim.declared()["My"] == pytest.approx(2.7)
    assert lim.declared()["phiy"] == pytest.approx(math.radians(10.0))
    assert lim.violations(wrench=[0, 0, -49, 0, 1.8, 0]) == []
    v = lim.violations(wrench=[0, 0, 0, 0, 3.0, 0], motion=[0, 0, 0.004, 0, 0, 0])
    assert len(v) == 2 and "My" in v[0] and "2.7 Nm" in v[0] and "4 mm" in v[1]
    assert lim.violations(wrench=[float("nan")] + [0] * 5)


# ------------------------------------------------------------------ malformed files

BASE = '''
name = "t"
mode = "virtual"
frame = "segment"

[limits]
"My [Nm]" = 2.7

[preload]
"Fz [N]" = -49.0
"ramp [s]" = 2.0

[[segment]]
type = "ramp"
"My [Nm]" = 1.8
"duration [s]" = 2.0

[[segment]]
type = "cycle"
wave = "sine"
"frequency [Hz]" = 0.5
cycles = 2
[segment.axes.My]
"amplitude [Nm]" = 0.5
'''


def _write(tmp_path, text):
    f = tmp_path / "broken.toml"
    f.write_text(text)
    return f


def test_base_is_valid(tmp_path):
    p = load_protocol(_write(tmp_path, BASE))
    assert p.duration == pytest.approx(2 + 2 + 4 + 2)
    assert p.target(4.5)[4] == pytest.approx(1.8 + 0.5)


BROKEN = [
    # (old, new, substrings the message must hold)
    ('frame = "segment"', 'frme = "segment"', ["top level", "'frme'", "did you mean 'frame'"]),
    ('"duration [s]" = 2.0', '"duraton [s]" = 2.0', ["[[segment]] #1", "'duraton [s]'", "did you mean 'duration'"]),
    ('"My [Nm]" = 1.8', '"My" = 1.8', ["'My'", "no unit", "[[segment]] #1"]),
    ('"My [Nm]" = 1.8', '"My [N]" = 1.8', ["'My [N]'", "is a force, expected a moment"]),
    ('"My [Nm]" = 1.8', '"My [Nm]" = nan', ["'My [Nm]'", "not finite"]),
    ('"My [Nm]" = 1.8', '"My [Nm]" = inf', ["'My [Nm]'", "not finite"]),
    ('"My [Nm]" = 1.8', '"My [Nm]" = "1.8"', ["'My [Nm]'", "must be a number"]),
    ('"duration [s]" = 2.0', '"duration [s]" = -1.0', ["'duration [s]'", "must be > 0"]),
    ('"duration [s]" = 2.0', '"duration [mm]" = 2.0', ["'duration [mm]'", "length, expected a time"]),
    ('"ramp [s]" = 2.0', '"ramp [s]" = 0.0', ["[preload]", "'ramp [s]'", "must be > 0"]),
    ('type = "ramp"', 'type = "rmp"', ["[[segment]] #1", "'type'", "did you mean 'ramp'"]),
    ('"My [Nm]" = 1.8', '"Mq [Nm]" = 1.8', ["'Mq [Nm]'", "unknown key"]),
    ('[segment.axes.My]', '[segment.axes.Myy]', ["[segment.axes]", "'Myy'", "unknown key", "did you mean 'My'"]),
    ('"frequency [Hz]" = 0.5', '"frequency [Hz]" = 0.0', ["'frequency [Hz]'", "must be > 0"]),
    ('"frequency [Hz]" = 0.5', '"frequency [Hz]" = -0.1', ["'frequency [Hz]'", "must be > 0"]),
    ('"frequency [Hz]" = 0.5', '"frequency [Hz]" = 0.5\n"period [s]" = 2.0', ["exactly one of", "frequency", "period"]),
    ('"frequency [Hz]" = 0.5', '"frequency [s]" = 0.5', ["'frequency [s]'", "time, expected a frequency"]),
    ('cycles = 2', 'cycles = 2.5', ["'cycles'", "whole number"]),
    ('cycles = 2', 'cycles = 0', ["'cycles'", ">= 1"]),
    ('cycles = 2', '', ["[[segment]] #2", "missing key 'cycles'"]),
    ('wave = "sine"', 'wave = "square"', ["'wave'", "sine, triangle"]),
    ('"amplitude [Nm]" = 0.5', '"amplitude [Nm]" = 0.5\n"offset [Nm]" = 0.3',
     ["[segment.axes.My]", "start with a jump of 0.3 Nm"]),
    ('"My [Nm]" = 1.8', '"My [Nm]" = 2.5', ["[[segment]] #2", "My reaches 3 Nm", "[limits] 'My [Nm]' = 2.7"]),
    ('"My [Nm]" = 2.7', '"My [Nm]" = -2.7', ["[limits]", "'My [Nm]'", "must be > 0"]),
    ('"My [Nm]" = 2.7', '"Myy [Nm]" = 2.7', ["[limits]", "did you mean 'My'"]),
    ('"My [Nm]" = 2.7', '"My [Nm]" = 2.7\n"phiy [mm]" = 2.7', ["[limits]", "'phiy [mm]'", "expected a angle"]),
    ('mode = "virtual"', 'mode = "virtuel"', ["'mode'", "did you mean 'virtual'"]),
    ('frame = "segment"', 'frame = "tcp"', ["'frame'", "virtual"]),
    ('mode = "virtual"', 'mode = "wrench"', ["[specimen]"]),
    ('name = "t"', 'name = "t"\nmetrics = ["non_principal_rsm"]', ["'metrics'", "did you mean 'non_principal_rms'"]),
    ('[limits]', '[specimen]\ntype = "spring"\n"kx [N/mm]" = 100.0\n[limits]', ["[specimen]", "missing key 'ky'"]),
    ('[limits]', '[specimen]\ntype = "sprung"\n[limits]', ["[specimen]", "did you mean 'spring'"]),
    ('name = "t"\n', '', ["missing key 'name'"]),
    ('[[segment]]\ntype = "ramp"', '[[segment]]\ntype = "step"\n"pt1 [s]" = 1.0', ["'duration [s]'", "shorter than 5 x pt1"]),
    ('"Fz [N]" = -49.0', '"Fz [N]" = -49.0\n"Fx [N]" = 1e6', ["[preload]", "Fx reaches 1e+06 N", "default limit"]),
    ('"duration [s]" = 2.0', '"duration [s]" = 2.0\n[[segment.body]]\ntype = "hold"', ["[[segment]] #1", "'body'", "unknown key"]),
    ('name = "t"', 'name = "t"\n"x = 1', ["not valid TOML"]),
]


@pytest.mark.parametrize("old,new,expect", BROKEN)
def test_malformed_protocol_names_the_field(tmp_path, old, new, expect):
    assert old in BASE
    f = _write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ParameterError) as exc:
        load_protocol(f)
    msg = str(exc.value)
    assert str(f) in msg
    for s in expect:
        assert s in msg, msg


WRENCH_BASE = '''
name = "w"
mode = "wrench"
frame = "tcp"
[limits]
"Fz [N]" = 3000.0
[specimen]
type = "shaft"
[[segment]]
type = "step"
"duration [s]" = 5.0
"Fz [N]" = FZ
'''


def test_load_beyond_the_platforms_capability_is_refused(tmp_path):
    cap = platform_capability()
    # the computed Table 3.6 in this project's signs: +Fz up, so the large side is the pull down
    assert cap[2, 0] < -2000.0 and 1000.0 < cap[2, 1] < 1200.0
    # tcp frame: the target is the leg wrench itself
    over = WRENCH_BASE.replace("FZ", f"{cap[2, 1] + 50.0:.1f}")
    with pytest.raises(ParameterError, match=r"Fz of the leg wrench for this load reaches .* beyond the "
                                             r"platform's guaranteed wrench"):
        load_protocol(_write(tmp_path, over))
    assert load_protocol(_write(tmp_path, WRENCH_BASE.replace("FZ", f"{cap[2, 1] - 50.0:.1f}"))).duration > 0
    # segment frame: the load on C5 moves to the TCP (either sign, the platform's weight added)
    big = BASE.replace('[limits]\n"My [Nm]" = 2.7', '[limits]\n"My [Nm]" = 80.0')
    inside = big.replace('"My [Nm]" = 1.8', f'"My [Nm]" = {0.8 * cap[4, 1]:.1f}').replace('"duration [s]" = 2.0', '"duration [s]" = 20.0')
    assert load_protocol(_write(tmp_path, inside)).envelope[4, 1] == pytest.approx(0.8 * cap[4, 1] + 0.5, abs=0.1)
    # a cycle whose peak (not its start) leaves the capability
    peak = inside.replace('"amplitude [Nm]" = 0.5', f'"amplitude [Nm]" = {0.4 * cap[4, 1]:.1f}') \
                 .replace('"frequency [Hz]" = 0.5', '"frequency [Hz]" = 0.05')
    with pytest.raises(ParameterError, match=r"\[\[segment\]\] #2 .*My of the leg wrench .* beyond the platform"):
        load_protocol(_write(tmp_path, peak))
    # another capability table can be passed in
    small = np.array([[-1e4, 1e4]] * 3 + [[-5.0, 5.0]] * 3)
    with pytest.raises(ParameterError, match="My of the leg wrench .* beyond the platform's guaranteed wrench -5..5 Nm"):
        parse_protocol(inside, capability=small)


def test_limits_default_from_the_mode_and_bounds_hold():
    from spinehil.hil.protocol import MAX_DURATION_S, MAX_FREQUENCY_HZ, default_limits
    w, m = default_limits("segment")
    q = parse_protocol(BASE.replace('[limits]\n"My [Nm]" = 2.7', ''))
    assert set(q.limits.defaulted) == set(AXES) | {"x", "y", "z", "phix", "phiy", "phiz"}
    assert q.limits.wrench == pytest.approx(w) and q.limits.motion == pytest.approx(m)
    assert np.all(np.isfinite(q.limits.motion)) and np.all(np.isfinite(q.limits.wrench))
    with pytest.raises(ParameterError, match="beyond the default limit"):
        parse_protocol(BASE.replace('[limits]\n"My [Nm]" = 2.7', '').replace('"My [Nm]" = 1.8', '"My [Nm]" = 20.0'))
    fast = BASE.replace('"frequency [Hz]" = 0.5', f'"frequency [Hz]" = {2 * MAX_FREQUENCY_HZ}')
    with pytest.raises(ParameterError, match="beyond the 2 Hz"):
        parse_protocol(fast)
    long = BASE.replace('"duration [s]" = 2.0', f'"duration [s]" = {MAX_DURATION_S + 1:.0f}')
    with pytest.raises(ParameterError, match="a run may last"):
        parse_protocol(long)
    steep = BASE.replace('"duration [s]" = 2.0', '"duration [s]" = 0.01')
    with pytest.raises(ParameterError, match=r"My changes at 180 Nm/s, beyond the 20 Nm/s"):
        parse_protocol(steep)


def test_repeat_and_nested_errors(tmp_path):
    text = BASE + '''
[[segment]]
type = "repeat"
count = 2
[[segment.body]]
type = "ramp"
"Fx [N]" = 5.0
"duration [s]" = 1.0
[[segment.body]]
type = "ramp"
"Fx [N]" = 0.0
"duration [s]" = 1.0
'''
    p = load_protocol(_write(tmp_path, text))
    names = [ph.name for ph in p.phases]
    assert "repeat 3 1/2: ramp 1" in names and "repeat 3 2/2: ramp 2" in names
    bad = text.replace('"Fx [N]" = 5.0', '"Fx [N]" = 5.0\n"hold [s]" = 1.0')
    with pytest.raises(ParameterError, match=r"\[\[segment\]\] #3 .*\[\[segment.body\]\] #1.*'hold \[s\]'"):
        load_protocol(_write(tmp_path, bad))
    bad = text.replace('count = 2', 'count = 0')
    with pytest.raises(ParameterError, match="'count'.*>= 1"):
        load_protocol(_write(tmp_path, bad))


def test_missing_file(tmp_path):
    with pytest.raises(ParameterError, match="not found"):
        load_protocol(tmp_path / "nope.toml")


def test_docs_example_loads():
    from pathlib import Path
    text = (Path(__file__).resolve().parent.parent / "docs" / "protocols.md").read_text()
    block = text.split("## Example", 1)[1].split("```toml", 1)[1].split("```", 1)[0]
    p = parse_protocol(block, where="docs/protocols.md example")
    x = next(ph for ph in p.phases if ph.name == "cycle 2")
    w = p.targets(np.linspace(x.t_start, x.t_end, 2001))
    assert w[:, 2].max() == pytest.approx(-49.0) and w[:, 2].min() == pytest.approx(-149.0, abs=1e-6)
    demo = load_protocol("demo")
    assert demo.duration == 50.0 and demo.phases[2] == ("flexion ramp", 5.0, 7.0)
    assert np.allclose(demo.target(8.0), [0, 0, -49, 0, 1.8, 0])

"""Force control (thesis 4.4, 5.2) and its limits: thesis controller, improved controller, guard."""

import numpy as np
import pytest

from platform_ctrl.control import Guard, ImprovedController, ThesisController, envelope, table_4_4
from platform_ctrl.plant import Effects, TestBed
from platform_ctrl.scenarios import metrics, run_scenario, scenarios
from platform_ctrl.signals import Measurement
from platform_ctrl.actuator_model import load_identified


@pytest.fixture(scope="module")
def models():
    return load_identified()


def test_table_4_4_schedule():
    assert table_4_4(0.0) == pytest.approx((0.004, 0.06, 0.5))
    kp, ki, dT = table_4_4(-225.0)
    assert kp == pytest.approx(0.0025) and ki == pytest.approx(0.015) and dT == pytest.approx(0.25)
    assert table_4_4(-1000.0) == pytest.approx((0.0005, 0.04, 1 / 6))     # clamped at the table end
    assert table_4_4(500.0) == pytest.approx((0.004, 0.02, 0.5))


def test_envelope_is_eqs_3_4_and_3_5():
    pull, push = envelope(np.array([-0.02, 0.0, 0.02]))
    assert push == pytest.approx([390.0, 250.0, 110.0], abs=1.0)
    assert pull[2] == pytest.approx(-1289.0, abs=2.0) and pull[0] == pytest.approx(-43.0, abs=2.0)


def test_identified_inverse_reproduces_the_target_pressure(models):
    m = models[0]
    for s in (-0.015, 0.0, 0.012):
        for p in (1.8e5, 3e5, 4.5e5):
            F = float(m.force(s, p))
            assert m.pressure_for_force(s, F) == pytest.approx(p, abs=50.0)     # 0.5 mbar
    # beyond the identified range: the ends (buckling offset p_min(s), the rating)
    assert m.pressure_for_force(0.0, 1e4) == m.p_min(0.0) > 0.5e5
    assert m.pressure_for_force(0.0, -1e4) == m.p_range[1]


def _short(name, ctrl, models, effects=Effects(), seed=0):
    scn = scenarios(short=True)[name]
    n = 1 if scn.rig == "actuator" else 6
    run = run_scenario(scn, ctrl, models[:n], effects, seed=seed)
    return metrics(scn, run, effects, seed), run


def test_improved_controller_beats_the_thesis_on_steps(models):
    th, _ = _short("actuator_steps200", "thesis", models)
    im, _ = _short("actuator_steps200", "improved", models)
    assert im["overshoot_percent"] <= 5.0                    # issue target
    assert th["overshoot_percent"] > 3 * im["overshoot_percent"]
    assert im["settling_s"] < th["settling_s"]
    assert im["steady_state_error_N"] < 0.5
    assert not im["safe_state_events"] and not th["safe_state_events"]
    # physical limit: the valve wide open is faster still, and we are within 20x of it
    assert im["flow_limited_rise_s"] < 0.05
    assert im["rise_ratio_to_flow_limit_median"] < 20


def test_improved_controller_tracks_a_1hz_sine(models):
    im, run = _short("actuator_sine1hz", "improved", models)
    assert im["rms_error_N"] <= 3.0
    assert np.all((run.u >= 0.0) & (run.u <= 10.0))


def test_platform_steps_settle_fast_with_the_improved_controller(models):
    im, run = _short("platform_steps_dT2", "improved", models)
    assert im["settling_worst_s"] <= 0.5
    assert im["overshoot_worst_N"] <= 1.5
    assert im["steady_state_error_N"] <= 0.5


class _Faulty:
    """Run an improved loop on a test bed and corrupt the sensors from t_fault on."""

    def __init__(self, models, fault, F_T=-100.0, t_fault=0.5, T=1.5, seed=0):
        bed = TestBed(1, effects=Effects(), seed=seed)
        m = models[0]
        bed.set_pressure([m.pressure_for_force(0.0, F_T)])
        ctrl = ImprovedController([m])
        guard = Guard([m])
        meas = bed.measure()
        self.u, self.Q, self.t = [], [], []
        for k in range(int(T / 1e-3)):
            t = k * 1e-3
            target = np.array([F_T])
            if t >= t_fault:
                meas, target = fault(meas, target, k)
            u, _ = guard.filter(t, meas, target, ctrl.step(t, meas, target))
            meas = bed.step(u)
            self.u.append(u[0])
            self.Q.append(bed.Q[0])
            self.t.append(t)
        self.guard = guard
        self.u, self.Q, self.t = map(np.array, (self.u, self.Q, self.t))
        self.t_fault = t_fault

    def excursion(self):
        before = self.Q[(self.t > self.t_fault - 0.1) & (self.t < self.t_fault)].mean()
        return np.abs(self.Q[self.t >= self.t_fault] - before).max()


def _nan_force(meas, target, k):
    return meas._replace(Q=np.array([np.nan])), target


class _FrozenPressure:
    """The pressure sensor keeps its last reading from the fault on."""

    __name__ = "frozen_pressure"

    def __init__(self):
        self.p = None

    def __call__(self, meas, target, k):
        if self.p is None:
            self.p = meas.p.copy()
        return meas._replace(p=self.p), target


def _saturated(meas, target, k):
    sat = meas.saturated.copy()
    sat[0, 0] = True
    return meas._replace(saturated=sat), target


def _wild_target(meas, target, k):
    return meas, np.array([5000.0])


@pytest.mark.parametrize("fault, words", [(_nan_force, "not a number"), (_FrozenPressure, "frozen"),
                                          (_saturated, "saturated"), (_wild_target, "outside the actuator")])
def test_faults_give_a_safe_hold_with_a_reason(models, fault, words):
    run = _Faulty(models, fault() if isinstance(fault, type) else fault)
    assert run.guard.reason is not None and words in run.guard.reason
    assert run.guard.events and run.guard.events[0][0] >= run.t_fault
    assert np.all(np.isfinite(run.u)) and np.all((run.u >= 0) & (run.u <= 10))
    # the hold keeps the leg near its last good force (no wild command)
    assert run.excursion() < 5.0
    if fault is not _FrozenPressure:
        assert run.guard.events[0][0] - run.t_fault <= 0.02       # detected within 20 ms
    # a reading stuck at its true value is harmless until the force moves: it is detected
    # once the force has moved 2 N (Limits.frozen_moved_N), before the excursion reaches 5 N


def test_thesis_controller_commands_stay_in_range_for_wild_inputs(models):
    ctrl = ThesisController(models[:1])
    guard = Guard(models[:1], expect_noise=False)
    rng = np.random.default_rng(0)
    for k in range(200):
        meas = Measurement(Q=rng.normal(0, 500, 1), p=rng.uniform(-1e5, 9e5, 1), s=rng.normal(0, 0.03, 1),
                           saturated=np.zeros((1, 3), bool))
        target = rng.normal(0, 800, 1)
        u, _ = guard.filter(k * 0.01, meas, target, ctrl.step(k * 0.01, meas, target))
        assert np.all(np.isfinite(u)) and 0.0 <= u[0] <= 10.0


def test_guard_fast_path_agrees_with_the_limits_it_words(models):
    # the compiled all-within pass decides; the Python path only words the violation:
    # on random samples (half of them out of some limit) check() is None exactly when
    # every limit written out here holds
    guard = Guard(models[:2], expect_noise=False)
    lim = guard.lim
    rng = np.random.default_rng(4)
    n_out = 0
    for _ in range(2000):
        Q = rng.normal(0, 700, 2)
        p = rng.uniform(0, 6.4e5, 2)
        s = rng.normal(0, 0.012, 2)
        F_T = rng.normal(0, 600, 2)
        sat = rng.random((2, 3)) < 0.02
        if rng.random() < 0.02:
            Q[0] = np.nan
        pull, push = envelope(s)
        ok = (np.all(np.isfinite(Q)) and not sat.any() and np.all(p <= lim.p_max)
              and np.all(np.abs(s) <= lim.stroke) and np.all(np.abs(Q) <= lim.load_cell)
              and np.all((pull + lim.envelope_margin <= F_T) & (F_T <= push - lim.envelope_margin))
              and np.all(np.abs(F_T) <= lim.load_cell))
        why = guard.check(0.0, Measurement(Q=Q, p=p, s=s, saturated=sat), F_T)
        assert (why is None) == ok, (why, Q, p, s, F_T, sat)
        n_out += not ok
    assert 200 < n_out < 1800


# slow: the gentler platform steps (dT0.5 runs the same path with the sharpest transitions, and
# test_platform_steps_settle_fast the improved controller at dT2), the torque steps (the same
# platform path as dT0.5, on the moment axes) and actuator_steps200 (both controllers run it in
# test_improved_controller_beats_the_thesis_on_steps)
SLOW_SCENARIOS = {"platform_steps_dT2", "platform_steps_dT6", "platform_torque_dT2", "actuator_steps200"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_SCENARIOS else n
                                  for n in scenarios(short=True)])
def test_every_thesis_scenario_runs_short_for_both_controllers(models, name):
    """The thesis's experiments (Figs. 4.31-4.35, 5.6-5.10) in short mode: both
    controllers stay in their limits, and the improved one tracks better."""
    keys = {"overshoot_N", "settling_s", "steady_state_error_N", "rms_error_N", "max_error_N",
            "flow_limited_rise_s"}
    res = {}
    for ctrl in ("thesis", "improved"):
        m, run = _short(name, ctrl, models)
        assert keys <= set(m)
        assert not m["safe_state_events"], m["safe_state_events"]
        assert np.all(np.isfinite(run.u)) and np.all((run.u >= 0.0) & (run.u <= 10.0))
        res[ctrl] = m
    assert res["improved"]["rms_error_N"] < res["thesis"]["rms_error_N"]


def test_compiled_relations_match_the_model(models):
    """The improved controller's compiled hot path computes the model's own relations."""
    from platform_ctrl import control_kernels as ck
    arr = ck.pack(models)
    s0, ds, p0, dp, Qg, npv = arr.s0, arr.ds, arr.p0, arr.dp, arr.Qg, arr.npv
    ug, k, l, pm_s, pm_p, lo, hi = arr.ug, arr.k, arr.l, arr.pm_s, arr.pm_p, arr.lo, arr.hi
    rng = np.random.default_rng(2)
    for i, m in enumerate(models):
        for _ in range(50):
            s = rng.uniform(-0.02, 0.02)
            F = rng.uniform(-400, 300)
            lo_i = max(lo[i], np.interp(s, pm_s[i], pm_p[i]))
            assert ck.pressure_for_force_k(Qg[i], npv[i], s0, ds, p0[i], dp, lo_i, hi[i], s, F) == \
                pytest.approx(m.pressure_for_force(s, F), abs=1e-6)
            p = rng.uniform(0.5e5, 5.5e5)
            pdot = rng.uniform(-20e5, 20e5)
            assert ck.inverse_f1_k(ug[i], k[i], l[i], pdot, p) == pytest.approx(m.inverse_f1(pdot, p), abs=1e-9)
            assert ck.volume_k_check(arr, i, s) == pytest.approx(m.volume_at(s), rel=1e-12)


def test_a_still_platform_read_by_16_bit_converters_is_not_a_frozen_sensor(models):
    """Readings of a still platform repeat (quantised, little noise): no trip; a pressure stuck
    while its force moves, or every reading stuck (a dead acquisition), trips."""
    def meas(Q, p, s):
        return Measurement(Q=np.array(Q, float), p=np.array(p, float), s=np.array(s, float),
                           saturated=np.zeros((1, 3), bool))
    guard = Guard(models[:1], expect_noise=True)
    lsb_s = 40e-3 / 65536
    for k in range(500):                      # force and pressure constant, the stroke toggling an LSB
        assert guard.check(k * 1e-3, meas([100.0], [2.5e5], [lsb_s * (k % 2)]), np.array([100.0])) is None
    stuck = Guard(models[:1], expect_noise=True)
    why = [stuck.check(k * 1e-3, meas([100.0 + 0.5 * k], [2.5e5], [lsb_s * (k % 2)]), np.array([100.0]))
           for k in range(30)]
    first = next(k for k, w in enumerate(why) if w is not None)
    assert "pressure sensor frozen" in why[first] and first <= 20
    dead = Guard(models[:1], expect_noise=True)
    why = [dead.check(k * 1e-3, meas([100.0], [2.5e5], [0.0]), np.array([100.0])) for k in range(60)]
    assert why[40] is None and why[55] is not None and "stuck acquisition" in why[55]


HYSTERESIS_AUGMENT = '''
[[augment]]
effect = "hysteresis"
channel = "Q1"
role = "output"
"width [bar]" = 0.05
coefficients = [4.0]

[[augment]]
effect = "hysteresis"
channel = "Q1"
role = "output"
"width [m]" = 0.0003
coefficients = [-8.0]
'''


def test_the_pressure_hysteresis_of_an_augmented_model_is_expected_by_the_force_loop(tmp_path):
    """A residual-augmented actuator file's Dahl terms load (the width's unit says the input); the
    improved controller expects the pressure's (a rising pressure reference: z_p -> +1, the pressure
    aimed higher by amplitude / |dQ/dp|) and leaves the stroke's to its integral (docs/hil.md)."""
    from platform_ctrl import IDENTIFIED_DIR
    from platform_ctrl.actuator_model import ActuatorModel
    from spinehil.core.errors import ParameterError
    f = tmp_path / "actuator_1.toml"
    f.write_text((IDENTIFIED_DIR / "actuator_1.toml").read_text() + HYSTERESIS_AUGMENT)
    m = ActuatorModel.load(f)
    assert m.force_hysteresis == (("pressure", pytest.approx(5e3), 4.0), ("stroke", pytest.approx(3e-4), -8.0))
    plain = ActuatorModel.load(IDENTIFIED_DIR / "actuator_1.toml")
    assert plain.force_hysteresis == ()
    p_ref = {}
    for name, model in (("plain", plain), ("augmented", m)):
        c = ImprovedController([model])
        meas = Measurement(Q=np.array([-150.0]), p=np.array([2.0e5]), s=np.array([0.0]),
                           saturated=np.zeros((1, 3), bool), t=0.0)
        for k in range(400):                       # the target pulls harder: the pressure rises
            c.step(k * 1e-3, meas, np.array([-150.0 - 0.25 * k]))
        p_ref[name] = c.p_ref[0]
        if name == "augmented":
            assert c.st[0, 7] == pytest.approx(1.0, abs=1e-6)           # z_p saturated, rising
    dQdp = plain.dQdp_at(0.0, p_ref["plain"])
    assert p_ref["augmented"] - p_ref["plain"] == pytest.approx(4.0 / -dQdp, rel=0.2)
    bad = tmp_path / "bad" / "actuator_1.toml"
    bad.parent.mkdir()
    for text, words in ((HYSTERESIS_AUGMENT.replace('"width [bar]"', '"width [N]"'), "width"),
                        (HYSTERESIS_AUGMENT.replace("coefficients = [4.0]", "coefficients = []"), "amplitude")):
        bad.write_text((IDENTIFIED_DIR / "actuator_1.toml").read_text() + text)
        with pytest.raises(ParameterError, match=words):
            ActuatorModel.load(bad)

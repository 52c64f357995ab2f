"""The truth plant: muscle characteristic, calibration, effects, platform mechanics (issue 4)."""


import numpy as np
import pytest

from platform_ctrl import muscle as mu
from platform_ctrl import pneumatics as pn
from platform_ctrl.identification import table_4_2
from platform_ctrl.plant import (X_T, Effects, PlatformRig, TestBed, load_truth, nominal_muscle,
                                 platform_wrench_accel)

TRUTH = load_truth()
MP = nominal_muscle(TRUTH)


def test_characteristic_and_volume_are_consistent_eq_4_24():
    """Above the fold, dF_m/dp = -dV/ds (eq. 4.24); V(s) integrates dV/ds."""
    for s in np.linspace(-0.02, 0.02, 9):
        p = float(mu.fold_pressure(MP, s)) + 1.5e5
        h = 10.0
        dFdp = (mu.muscle_force(MP, s, p + h) - mu.muscle_force(MP, s, p - h)) / (2 * h)
        hs = 1e-6
        dVds = (mu.volume(MP, s + hs) - mu.volume(MP, s - hs)) / (2 * hs)
        assert dFdp == pytest.approx(-dVds, rel=1e-6)
        assert dVds < 0.0                                          # eq. 4.25
    # the virtual work of the pressure part: integral F_m ds = integral p dV + elastic part
    s = np.linspace(-0.02, 0.02, 2001)
    p = 3e5
    lin = mu.effective_area(MP, s) * (p - mu.threshold_pressure(MP, s))
    W_m = np.trapezoid(lin, s)
    W_gas = -p * (mu.volume(MP, s[-1]) - mu.volume(MP, s[0]))
    W_el = np.trapezoid(mu.effective_area(MP, s) * mu.threshold_pressure(MP, s), s)
    assert W_m == pytest.approx(W_gas - W_el, rel=1e-6)


def test_shipped_characteristic_is_the_thesis_calibration():
    s, p, Q = table_4_2()
    A, p0, p_full, s_p = mu.calibrate_to_thesis(s, p, Q)
    assert np.allclose(MP.A_nodes, A, rtol=2e-4)
    assert np.allclose(MP.p0_nodes, p0, rtol=2e-4)
    assert MP.s_p == pytest.approx(s_p, rel=1e-4)
    rep = mu.calibration_report(MP, p_full, s, p, Q)
    assert rep["table_4_2_max_N"] < 2.5            # Table 4.2 as measured (its own linear fit: 2.1 N)
    assert abs(rep["operating_point_N"]) < 0.1     # 3.6: 251 N at 2.5 bar, 20 mm contraction
    assert rep["eq_3_5_envelope_max_N"] < 2.0
    assert rep["eq_3_4_push_max_N"] <= 1.01        # the spring: 7 N/mm, 251 N at s = 0
    for d in rep["dmsp20_6bar"]:                   # plausible against the DMSP-20 map
        assert 0.85 < d["ratio"] < 1.2
    assert 5.0 < rep["full_pressure_bar"] < 6.5


def test_tube_folds_below_the_threshold():
    s = -0.015
    pf = float(mu.fold_pressure(MP, s))
    assert mu.muscle_force(MP, s, pf - 0.3e5) == pytest.approx(-mu.BUCKLE_FORCE_N, abs=0.5)
    assert mu.pressure_for_force(MP, s, float(mu.actuator_force(MP, s, 3e5))) == pytest.approx(3e5, rel=1e-6)


def _hold(bed, u, n):
    for _ in range(n):
        m = bed.step(np.full(bed.Q.shape, u))
    return m


def test_ideal_bed_reaches_the_leak_balance_pressure():
    bed = TestBed(1, s_set=0.0, effects=Effects.none())
    _hold(bed, 5.5, 3000)
    p_ss = pn.steady_pressure(5.5, bed.supply(0.0), pn.ValveParams()) - pn.P_ATM
    assert bed.p_rel[0] == pytest.approx(p_ss, rel=0.02)
    Q = mu.actuator_force(MP, bed.stroke[0], bed.p_rel[0])
    assert bed.Q[0] == pytest.approx(float(Q), abs=1.0)


def test_hose_delay_shifts_the_response():
    def first_rise(effects):
        bed = TestBed(1, effects=effects)
        bed.set_pressure([2.5e5])
        _hold(bed, 5.0 - 0.5, 50)       # settle a little below
        p0 = bed.p_rel[0]
        for k in range(100):
            bed.step([8.0])
            if bed.p_rel[0] > p0 + 2e3:
                return k
        return None
    k0, k1 = first_rise(Effects.none()), first_rise(Effects.parse("none,+hose_delay"))
    assert k1 - k0 == pytest.approx(3, abs=1)           # 3 ms per metre of hose, 1 m


def test_hysteresis_separates_rising_and_falling_pressure():
    def force_at(effects, approach_from):
        bed = TestBed(1, s_set=0.0, effects=effects)
        bed.set_pressure([approach_from])
        # move the pressure to 2.5 bar from below or above through the valve
        for _ in range(3000):
            e = 2.5e5 - bed.p_rel[0]
            bed.step([5.0 + np.clip(e / 2e5, -1, 1) - 0.7])
        return bed.Q[0], bed.p_rel[0]
    eff = Effects.parse("none,+hysteresis")
    (Qu, pu), (Qd, pd) = force_at(eff, 1.5e5), force_at(eff, 3.5e5)
    Fm_u = float(mu.spring_force(MP, 0.0)) - Qu
    Fm_d = float(mu.spring_force(MP, 0.0)) - Qd
    # at the same pressure, the falling branch pulls more than the rising one
    slope = MP.A_nodes[1]
    gap = (Fm_d - slope * (pd - pu)) - Fm_u
    assert gap == pytest.approx(2 * TRUTH["hysteresis"]["force_pressure"], rel=0.25)


def test_drift_warms_the_muscle_and_moves_the_force():
    t = load_truth(overrides={"drift.tau [s]": 1.0})
    bed = TestBed(1, truth=t, effects=Effects.parse("none,+drift"))
    bed.set_pressure([2.5e5])
    bed.X[0, 4] = 2.5e5 + pn.P_ATM
    Q0 = None
    for k in range(5000):
        bed.step([4.6])
        if k == 0:
            Q0 = bed.truth()["Q"][0]
    assert bed.X[0, X_T] == pytest.approx(t["drift"]["T_warm"], abs=0.1)
    assert bed.truth()["Q"][0] != pytest.approx(Q0, abs=1.0)


def test_spread_is_seeded_and_sensors_quantise():
    a = TestBed(6, seed=3)
    b = TestBed(6, seed=3)
    c = TestBed(6, seed=4)
    assert np.array_equal(a.P, b.P) and not np.array_equal(a.P, c.P)
    assert np.ptp(a.P[:, 0]) > 0.0
    m = a.step(np.full(6, 5.0))
    lsb = 2500.0 / 65535
    assert np.allclose((m.Q + 1250.0) / lsb, np.round((m.Q + 1250.0) / lsb), atol=1e-6)
    # the supply wanders inside 6.1-7.0 bar (gauge)
    p = np.array([a.supply(t) for t in np.linspace(0, 600, 2000)]) - pn.P_ATM
    assert p.min() >= 6.1e5 - 1 and p.max() <= 7.0e5 + 1 and np.ptp(p) > 0.2e5


def test_effects_parse_names_bad_items():
    assert Effects.parse("none,+hysteresis") == Effects(*(n == "hysteresis" for n in (
        "higher_order_valve", "hysteresis", "hose_delay", "drift", "spread", "sensors", "supply_variation")))
    with pytest.raises(Exception, match="hysterisis"):
        Effects.parse("all,-hysterisis")


def test_nan_valve_command_goes_to_the_valve_centre():
    bed = TestBed(1, effects=Effects.none())
    bed.step([float("nan")])
    assert bed.u_last[0] == 5.0
    bed.step([42.0])
    assert bed.u_last[0] == 10.0


def test_platform_newton_euler_matches_pinocchio_aba():
    from platform_ctrl.dynamics import PlatformDynamics
    from spinehil.core.spatial import so3_exp
    rig = PlatformRig(effects=Effects.none())
    g = rig.g
    dyn = PlatformDynamics(g)
    rng = np.random.default_rng(1)
    R = so3_exp(rng.normal(0, 0.05, 3)) @ np.eye(3)
    p = g.p_EE0 + rng.normal(0, 0.002, 3)
    om = rng.normal(0, 0.5, 3)
    v_c = rng.normal(0, 0.05, 3)
    Q = rng.normal(0, 100, 6)
    w = rng.normal(0, 10, 6)
    acc, alpha = platform_wrench_accel(R, p, v_c, om, Q, w, g.a, g.b, g.h_EE, g.com_P, g.mass,
                                       g.inertia, -9.81)
    # pinocchio: free-flyer at KP, local velocity
    q = dyn.configuration(R, p)
    c = p + R @ (g.com_P - np.array([0, 0, g.h_EE]))
    p_P = p - g.h_EE * R[:, 2]
    v_P = v_c + np.cross(om, p_P - c)
    v_loc = np.concatenate([R.T @ v_P, R.T @ om])
    a_loc = dyn.acceleration(q, v_loc, Q, w)
    # spatial -> classical acceleration of the COM in K0
    r_loc = g.com_P
    om_l = R.T @ om
    a_P_classic = a_loc[:3] + np.cross(om_l, v_loc[:3])
    a_c_loc = a_P_classic + np.cross(a_loc[3:], r_loc) + np.cross(om_l, np.cross(om_l, r_loc))
    assert np.allclose(R @ a_c_loc, acc, rtol=1e-8, atol=1e-8)
    assert np.allclose(R @ a_loc[3:], alpha, rtol=1e-8, atol=1e-8)


def test_platform_rig_starts_balanced_on_the_shaft():
    rig = PlatformRig(effects=Effects.none())
    Q0 = [mu.actuator_force(MP, 0.0, p) for p in rig.p_rel]
    assert np.allclose(Q0, 0.0, atol=1.0)            # every leg starts force-free at s = 0
    for _ in range(20):
        m = rig.step(np.full(6, 5.0))
    assert np.all(np.abs(rig.strokes()) < 1e-4)      # the shaft holds the TCP
    assert m.Q.shape == (6,) and np.all(np.isfinite(m.Q))


@pytest.mark.parametrize("params", ["de_jager_1996", "biofidelic"])
def test_c5c6_model_as_the_specimen(params):
    """The C5-C6 model between TCP and rack: its tangent is a stiffness (symmetric part
    positive definite) and pulling the legs moves the platform against it. The biofidelic
    set's facets just touch at the unloaded pose: with the tangent of that pose alone the
    platform bounced to -5.4 mm at 300 ms."""
    from platform_ctrl.plant import C5C6Specimen
    from vertebra_model.model import Segment
    from vertebra_model.parameters import load_params
    rig0 = PlatformRig(effects=Effects.none())
    spec = C5C6Specimen(Segment(load_params(params)), np.eye(3), rig0.g.p_EE0)
    Ks = 0.5 * (spec.K + spec.K.T)
    assert np.all(np.linalg.eigvalsh(Ks) > 0)
    assert 1e5 < Ks[2, 2] < 2e6                      # axial: hundreds of N/mm (disc + facets)
    rig = PlatformRig(specimen=spec, effects=Effects.none())
    for _ in range(300):
        rig.step(np.full(6, 4.6))                      # inflate a little: the legs pull down
    dz = rig.pose()[1][2] - rig0.g.p_EE0[2]
    assert -2e-3 < dz < -1e-5                          # held by the segment, not free

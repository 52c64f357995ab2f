"""Synthetic data for the residual analysis (spinehil.residual.synth): model consistency, effects, CSV."""

import math

import numpy as np
import pytest

from spinehil.core.channels import channel_dimension, read_csv
from spinehil.core.errors import InputError
from spinehil.residual import synth
from spinehil.core.channels import write_csv
from spinehil.residual.synth import VERTEBRA_NOISE, actuator_data, pose_from_displacement, vertebra_data
from vertebra_model.model import Segment

DT = 1e-3
# half the last digit write_csv keeps, in SI (plus rounding)
RESOLUTION = {"time": 5e-6, "voltage": 5e-7, "pressure": 5e-3, "length": 5e-11, "angle": 1e-9,
              "force": 5e-6, "moment": 5e-8}
RESOLUTION = {k: 1.01 * v for k, v in RESOLUTION.items()}


@pytest.fixture(scope="module")
def model():
    return synth.default_actuator_model(1)


@pytest.fixture(scope="module")
def clean():
    """6 s of actuator 1, no effects, no noise."""
    return actuator_data(duration_s=6.0, seed=3, noise=False)


def _g(model, s, p):
    return np.array([model.force_at(a, b) for a, b in zip(s, p)])


def _rate_error(model, ch, lag=0):
    """Measured 1 ms pressure increments minus the model's f1(u[k + 1 - lag], p) + f2 ds/dt [Pa/s]
    (row k + 1 of u holds the command applied from t_k to t_k+1: the recorder's convention)."""
    u, p, s = ch["u1"], ch["p1"], ch["s1"]
    u = np.r_[u[1:], u[-1]]
    k = np.arange(max(lag, 1), len(p) - 1)
    dp = (p[k + 1] - p[k]) / DT
    pred = np.array([model.f1(u[j - lag], p[j]) + model.f2(s[j], p[j]) * (s[j + 1] - s[j]) / DT for j in k])
    return dp - pred, k


# ------------------------------------------------------------------ actuator

def test_clean_actuator_obeys_the_model(model, clean):
    ch, truth = clean
    assert list(ch) == ["t", "u1", "p1", "s1", "Q1"]
    assert len(ch["t"]) == 6000 and ch["t"][1] - ch["t"][0] == pytest.approx(DT)
    # force: exactly g(s, p)
    assert np.abs(ch["Q1"] - _g(model, ch["s1"], ch["p1"])).max() < 1e-9
    # pressure: the model's rate, to the 1 ms difference of the 0.1 ms Euler integration
    err, k = _rate_error(model, ch)
    dp = np.diff(ch["p1"])[k] / DT
    assert np.sqrt(np.mean(err ** 2)) < 0.02 * np.sqrt(np.mean(dp ** 2))
    # excitation: inside the identified pressure range, stroke within +-15 mm, voltage in 2..8 V
    lo, hi = model.p_range
    assert lo < ch["p1"].min() and ch["p1"].max() < hi
    assert ch["p1"].max() - ch["p1"].min() > 2e5
    assert 0.01 < np.abs(ch["s1"]).max() <= 0.015
    assert 2.0 <= ch["u1"].min() and ch["u1"].max() <= 8.0 and np.std(ch["u1"]) > 0.3
    assert truth["effects"] == {}


def test_noisy_actuator_agrees_with_the_model_within_noise(model):
    ch, _ = actuator_data(duration_s=3.0, seed=4)
    res = ch["Q1"] - _g(model, ch["s1"], ch["p1"])
    # force noise 0.5 N plus the pressure (2 mbar) and stroke noise through g
    dQdp = np.median(np.abs([model.dQdp_at(a, b) for a, b in zip(ch["s1"][::50], ch["p1"][::50])]))
    expected = math.hypot(0.5, 200.0 * dQdp)
    assert abs(res.mean()) < 0.1
    assert 0.8 * expected < res.std() < 1.3 * expected + 0.1


def test_seeded_and_reproducible():
    a, _ = actuator_data(duration_s=1.0, seed=7)
    b, _ = actuator_data(duration_s=1.0, seed=7)
    c, _ = actuator_data(duration_s=1.0, seed=8)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["p1"], c["p1"])


def test_transport_delay_matches_the_delayed_command(model, clean):
    ch, truth = actuator_data(["transport_delay"], duration_s=6.0, seed=3, noise=False)
    assert truth["effects"]["transport_delay"]["delay_s"] == 0.012
    assert np.sqrt(np.mean((ch["p1"] - clean[0]["p1"]) ** 2)) > 500.0
    err_now, _ = _rate_error(model, ch, lag=0)
    err_12, _ = _rate_error(model, ch, lag=12)
    assert np.sqrt(np.mean(err_12 ** 2)) < 0.2 * np.sqrt(np.mean(err_now ** 2))


def test_valve_dynamics_lag_the_pressure(model, clean):
    ch, _ = actuator_data(["valve_dynamics"], duration_s=6.0, seed=3, noise=False)
    err_clean, _ = _rate_error(model, clean[0])
    err, _ = _rate_error(model, ch)
    assert np.sqrt(np.mean(err ** 2)) > 5.0 * np.sqrt(np.mean(err_clean ** 2))


def test_hysteresis_follows_the_stroke_direction(model):
    ch, truth = actuator_data([("hysteresis", {"F_c_N": 15.0})], duration_s=6.0, seed=3, noise=False)
    res = ch["Q1"] - _g(model, ch["s1"], ch["p1"])
    assert np.allclose(res, truth["actuators"][1]["F_h"], atol=1e-9)
    assert np.abs(res).max() <= 15.0 + 1e-9
    v = np.gradient(ch["s1"], DT)
    assert res[v > 2e-3].mean() < -10.0 and res[v < -2e-3].mean() > 10.0     # it opposes the stroke


def test_drift_warms_up_to_its_offset(model):
    ch, _ = actuator_data([("drift", {"tau_s": 1.0})], duration_s=6.0, seed=3, noise=False)
    res = ch["Q1"] - _g(model, ch["s1"], ch["p1"])
    assert np.allclose(res, 12.0 * (1.0 - np.exp(-ch["t"] / 1.0)), atol=1e-9)
    assert res[-500:].mean() == pytest.approx(12.0, abs=0.1)
    ch, _ = actuator_data(["drift"], duration_s=2.0, seed=3, noise=False)       # default tau 40 s
    res = ch["Q1"] - _g(model, ch["s1"], ch["p1"])
    assert res[-1] == pytest.approx(12.0 * (1.0 - math.exp(-ch["t"][-1] / 40.0)), abs=1e-9)


def test_sensor_gain_and_offset(model):
    ch, _ = actuator_data(["sensor_gain"], duration_s=3.0, seed=3, noise=False)
    g = _g(model, ch["s1"], ch["p1"])
    slope, offset = np.polyfit(g, ch["Q1"], 1)
    assert slope == pytest.approx(1.04, abs=1e-6) and offset == pytest.approx(6.0, abs=1e-4)


def test_supply_variation_scales_the_filling_rate(model):
    ch, _ = actuator_data(["supply_variation"], duration_s=8.0, seed=3, noise=False)
    err, k = _rate_error(model, ch)
    f1 = np.array([model.f1(ch["u1"][j], ch["p1"][j]) for j in k])
    fill = f1 > 2e5                                       # filling faster than 2 bar/s
    x = f1[fill] * np.sin(2 * math.pi * ch["t"][k][fill] / 17.0)
    amp = float(x @ err[fill] / (x @ x))
    assert amp == pytest.approx(0.15, abs=0.02)


def test_several_actuators_and_targeted_effects(model):
    ch, truth = actuator_data([("drift", {"actuators": [2], "tau_s": 0.5})], duration_s=2.0,
                              n_actuators=2, noise=False)
    assert list(ch) == ["t", "u1", "p1", "s1", "Q1", "u2", "p2", "s2", "Q2"]
    m2 = synth.default_actuator_model(2)
    assert np.abs(ch["Q1"] - _g(model, ch["s1"], ch["p1"])).max() < 1e-9
    assert (ch["Q2"] - _g(m2, ch["s2"], ch["p2"]))[-1] == pytest.approx(12.0 * (1.0 - math.exp(-1.999 / 0.5)))
    assert truth["effects"]["drift"]["actuators"] == [2]
    assert not np.array_equal(ch["s1"], ch["s2"])


def test_bad_effect_specs_are_errors():
    with pytest.raises(InputError, match="unknown effect 'backlash'"):
        actuator_data(["backlash"], duration_s=0.1)
    with pytest.raises(InputError, match="unknown parameter"):
        actuator_data([("drift", {"tau": 3.0})], duration_s=0.1)
    with pytest.raises(InputError, match="delay_s"):
        actuator_data([("transport_delay", {"delay_s": -0.01})], duration_s=0.1)
    with pytest.raises(InputError, match="actuators"):
        actuator_data([("drift", {"actuators": [3]})], duration_s=0.1, n_actuators=2)
    with pytest.raises(InputError, match="unknown effect"):
        vertebra_data("drift", duration_s=0.1)


# ------------------------------------------------------------------ vertebra

@pytest.fixture(scope="module")
def seg():
    return Segment()


@pytest.fixture(scope="module")
def vclean(seg):
    """8 s of the specimen test, no effects, no noise."""
    return vertebra_data(duration_s=8.0, seed=2, noise=False, segment=seg)


POSE = ("x", "y", "z", "phix", "phiy", "phiz")
LOAD = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def _cols(ch, names):
    return np.column_stack([ch[c] for c in names])


def test_clean_vertebra_load_is_minus_the_tissue_wrench(seg, vclean):
    ch, truth = vclean
    assert list(ch) == ["t", *POSE, *LOAD]
    assert len(ch["t"]) == 800 and ch["t"][1] == pytest.approx(0.01)
    W = _cols(ch, LOAD)
    W_model = np.array([-seg.wrench(*pose_from_displacement(d, seg.params)) for d in _cols(ch, POSE)])
    assert np.abs(W - W_model).max() < 1e-9
    # the pose channels are Segment.displacement of the disc joint coordinates
    assert np.allclose(_cols(ch, POSE), [seg.displacement(q) for q in truth["q"]], atol=1e-15)
    # the test: no shear, the prescribed compression, rotations within 4 deg of q_eq
    assert np.median(np.abs(W[:, :2])) < 1e-3
    assert np.median(np.abs(W[:, 2] + truth["P"])) < 1e-3 and W[:, 2].max() < -20.0
    theta = _cols(ch, ("phix", "phiy", "phiz")) - truth["q_eq"][3:]
    assert np.abs(theta).max() <= math.radians(4.0) + 1e-12 and np.abs(theta).max() > math.radians(2.0)
    assert np.abs(W[:, 3:]).max(axis=0).min() > 0.5       # every axis loaded


def test_noisy_vertebra_within_noise(seg, vclean):
    ch, truth = vertebra_data(duration_s=8.0, seed=2, segment=seg)
    assert np.allclose(truth["q"], vclean[1]["q"])
    dW = _cols(ch, LOAD) - truth["W_model"]
    dP = _cols(ch, POSE) - _cols(vclean[0], POSE)
    assert np.allclose(dW.std(axis=0), [0.2] * 3 + [0.005] * 3, rtol=0.15)
    assert np.allclose(dP.std(axis=0), [VERTEBRA_NOISE["length"]] * 3 + [VERTEBRA_NOISE["angle"]] * 3, rtol=0.15)
    assert np.abs(dW.mean(axis=0)).max() < 0.05


def test_stiffening_raises_the_moment_at_large_angles(seg, vclean):
    ch, truth = vertebra_data(["stiffening"], duration_s=8.0, seed=2, noise=False, segment=seg)
    k3 = np.array(truth["effects"]["stiffening"]["k3 [Nm/rad^3]"])
    k_rot = np.array(truth["k_rot [Nm/rad]"])
    # 25 % of the segment's moment at 4 deg
    assert np.allclose(k3 * math.radians(4.0) ** 3, 0.25 * k_rot * math.radians(4.0))
    theta = truth["theta"]
    M, M0 = _cols(ch, ("Mx", "My", "Mz")), _cols(vclean[0], ("Mx", "My", "Mz"))
    assert np.allclose(M - M0, k3 * theta ** 3, atol=1e-12)
    big = np.abs(theta) > math.radians(2.0)
    assert big.sum() > 50
    assert np.mean(np.abs(M[big]) > np.abs(M0[big])) > 0.9
    assert np.array_equal(_cols(ch, ("Fx", "Fy", "Fz")), _cols(vclean[0], ("Fx", "Fy", "Fz")))


@pytest.mark.parametrize("effect", ["creep", "preload_dependence", "viscous", "coulomb"])
def test_moment_effects(seg, vclean, effect):
    ch, truth = vertebra_data([effect], duration_s=8.0, seed=2, noise=False, segment=seg)
    dM = _cols(ch, ("Mx", "My", "Mz")) - _cols(vclean[0], ("Mx", "My", "Mz"))
    assert np.allclose(dM, truth["W_effects"][:, 3:])
    assert np.array_equal(_cols(ch, ("Fx", "Fy", "Fz")), _cols(vclean[0], ("Fx", "Fy", "Fz")))
    theta, omega = truth["theta"], truth["omega"]
    k = np.array(truth["k_rot [Nm/rad]"])
    if effect == "viscous":
        assert np.allclose(dM, 0.15 * k / math.pi * omega)
    elif effect == "coulomb":
        assert np.allclose(dM, 0.08 * np.tanh(omega / 0.01))
    elif effect == "preload_dependence":
        Fz = vclean[0]["Fz"][:, None]
        assert np.allclose(dM, 0.2 * k / 100.0 * np.maximum(0.0, -Fz) * theta)
    else:   # Maxwell: a relaxing spring, bounded by the parallel spring's moment, lagging theta
        assert np.all(np.abs(dM) <= 0.3 * k * (np.abs(theta).max(axis=0)) * 2 + 1e-12)
        assert np.all(np.sum(dM * omega, axis=0) > 0.0)          # dissipative: load in phase with omega
        assert np.sqrt(np.mean(dM ** 2)) > 0.05 * np.sqrt(np.mean(_cols(vclean[0], ("Mx", "My", "Mz")) ** 2))


def test_vertebra_sensor_gain(seg, vclean):
    ch, _ = vertebra_data(["sensor_gain"], duration_s=8.0, seed=2, noise=False, segment=seg)
    W, W0 = _cols(ch, LOAD), _cols(vclean[0], LOAD)
    assert np.allclose(W, 1.05 * W0 + np.array([0.3] * 3 + [0.02] * 3), atol=1e-12)
    assert np.array_equal(_cols(ch, POSE), _cols(vclean[0], POSE))


# ------------------------------------------------------------------ CSV

def test_csv_round_trip(tmp_path, vclean):
    act, _ = actuator_data(duration_s=0.5, seed=1, n_actuators=2)
    for ch, name in ((act, "act.csv"), (vclean[0], "vert.csv")):
        path = tmp_path / name
        write_csv(ch, path)
        back = read_csv(path)
        assert list(back.data) == list(ch)
        for c in ch:       # to the written resolution
            assert np.abs(back[c] - ch[c]).max() <= RESOLUTION[channel_dimension(c)], c
    header = (tmp_path / "act.csv").read_text().splitlines()[0]
    assert header.startswith("t [s],u1 [V],p1 [bar],s1 [mm],Q1 [N],u2 [V]")
    vh = (tmp_path / "vert.csv").read_text().splitlines()[0]
    assert vh == "t [s],x [mm],y [mm],z [mm],phix [deg],phiy [deg],phiz [deg],Fx [N],Fy [N],Fz [N],Mx [Nm],My [Nm],Mz [Nm]"
    with pytest.raises(InputError, match="unknown channel"):
        write_csv({"t": [0.0, 1.0], "T1": [1.0, 2.0]}, tmp_path / "bad.csv")
    assert not (tmp_path / "bad.csv").exists()

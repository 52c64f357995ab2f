"""Actuator identification (thesis 4.3) on the simulated test bed: short experiments
(5 strokes for p,s,F, 3 for the voltage steps, short holds) so the file runs fast."""

import json

import numpy as np
import pytest

from platform_ctrl import identification as idn
from platform_ctrl import muscle as mu
from platform_ctrl.actuator_model import ActuatorModel
from platform_ctrl.plant import Effects, TestBed
from spinehil.cli import main
from spinehil.core.errors import InputError, ParameterError

STROKES = idn.stroke_grid(5)          # +20, +10, 0, -10, -20 mm
STEP_STROKES = idn.stroke_grid(3)


def _identify(effects):
    make = lambda: TestBed(1, effects=effects, seed=0)
    psf = idn.psf_experiment(make, STROKES, hold_s=0.6)
    steps = idn.voltage_step_experiment(make, STEP_STROKES, hold_s=1.0, reset_s=0.3)
    return idn.identify(psf, steps, 1), idn.truth_muscle(make(), 1), psf, steps


@pytest.fixture(scope="module")
def ideal():
    return _identify(Effects.none())


@pytest.fixture(scope="module")
def noisy():
    return _identify(Effects.parse("none,+sensors"))


def _force_error(ident, mp, strokes_m=None):
    """Max |g - truth eq. 4.27| [N] over the measured region (p_offs(s) .. p_max)."""
    m = ident.model
    strokes_m = [ln.s for ln in ident.psf.strokes] if strokes_m is None else strokes_m
    err = 0.0
    for s in strokes_m:
        p = np.linspace(m.p_min(s), m.p_range[1], 60)
        err = max(err, float(np.abs(m.force(s, p) - mu.actuator_force(mp, s, p)).max()))
    return err


def test_force_polynomial_reproduces_the_truth(ideal, noisy):
    ident, mp, *_ = ideal
    assert ident.model.force.max_error_N < 0.5           # residual over the settled means
    assert _force_error(ident, mp) < 1.0                 # measured strokes
    assert _force_error(ident, mp, [0.015, 0.005, -0.005, -0.015]) < 1.5   # between them
    ident_n, mp_n, *_ = noisy
    assert _force_error(ident_n, mp_n) < 4.0             # sensor offsets: 7.5 mbar x 313 N/bar


def test_dVds_estimators_against_the_effective_area(ideal, noisy):
    for ident, mp, *_ in (ideal, noisy):
        lines = ident.psf.strokes
        s = np.array([ln.s for ln in lines])
        A = mu.effective_area(mp, s)
        slope = np.array([ln.slope for ln in lines])
        assert np.all(np.abs(slope + A) / A < 0.01)              # dQ/dp = dV/ds = -A (eq. 4.27)
        s_fine = np.linspace(-0.02, 0.02, 41)
        A_fine = mu.effective_area(mp, s_fine)
        assert np.all(np.abs(ident.model.dVds(s_fine) + A_fine) / A_fine < 0.01)
        # the thesis's averaged F_m/p also holds the rubber's threshold: biased here
        thesis = np.array([ln.dVds_thesis for ln in lines])
        assert np.all(np.abs(thesis + A) / A > 0.3)
        # V0 from the assumed V(+20 mm) = 93.5 cm^3 (truth 95.3 cm^3)
        assert ident.model.V0 == pytest.approx(float(mu.volume(mp, 0.0)), rel=0.03)
        assert np.all(np.abs(ident.model.volume(s_fine) / mu.volume(mp, s_fine) - 1) < 0.03)


def test_buckling_offset_found_from_the_data(ideal):
    ident, mp, *_ = ideal
    for ln in ident.psf.strokes:
        fold = float(mu.fold_pressure(mp, ln.s))
        assert fold - 200.0 <= ln.p_offs <= fold + 0.2e5 + 500.0   # the first step above the fold
        assert ln.n_buckled >= 3                                    # 0.2 .. 0.6 bar fold everywhere


def test_linear_branch_on_synthetic_steps():
    p = np.arange(1, 25) * 0.2e5
    Q = 300.0 - 2e-3 * np.maximum(p, 1.1e5) - 1e-10 * (p - 3e5) ** 2   # folded below 1.1 bar
    mask = idn.linear_branch(p, Q)
    assert p[mask].min() == pytest.approx(1.2e5) and mask[p >= 1.2e5].all()
    mask = idn.linear_branch(p[::-1], Q[::-1])                          # order does not matter
    assert p[::-1][mask].min() == pytest.approx(1.2e5)


@pytest.mark.parametrize("kind", ["rise", "fall"])
def test_step_fit_recovers_an_exponential(kind):
    t = np.arange(0, 1.5, 1e-3)
    a1, a2, a3 = 3e5, 7.0, 0.05e5
    p = a1 * (1 - np.exp(-a2 * t)) + a3 if kind == "rise" else a1 * np.exp(-a2 * t) + a3
    p += np.random.default_rng(1).normal(0, 300.0, t.size)                # 3 mbar noise
    b1, b2, b3, rms = idn.fit_step_response(t, p, kind)
    assert (b1, b2, b3) == pytest.approx((a1, a2, a3), rel=0.01, abs=300.0)
    assert rms == pytest.approx(300.0, rel=0.1)


def test_step_tables_give_the_steady_pressure(ideal):
    ident, *_ = ideal
    m = ident.model
    assert np.allclose(m.u_grid, idn.VOLTAGE_STEPS_V)
    assert np.all(m.k[1] > 0) and np.all(m.l[1] > 0)
    for u in (3.8, 4.6, 5.4, 6.2):
        bed = TestBed(1, s_set=0.0, effects=Effects.none())
        for _ in range(4000):
            bed.step([u])
        p_ss = float(bed.truth()["p"][0])
        tol = 0.015 * p_ss + 500.0          # the single exponential's asymptote: <= 1 % off here
        assert abs(m.steady_pressure(u) - p_ss) < tol
        assert abs(m.table(u)[5] - p_ss) < tol          # l3: where a fall from 8 V settles
    assert m.f1(4.0, 0.0) > 0 and m.f1(4.0, 5e5) < 0


def test_valve_rate_is_eqs_4_17_and_4_20():
    """The one home of the rate law: each branch, the valve's choice between them, and the
    supply factor on a rising rate only (also one on the eq. 4.20 branch)."""
    from platform_ctrl.actuator_model import EITHER, FILL, VENT, load_identified, valve_rate
    k1, k2, k3, l2, l3 = 1e5, 8.0, 2e5, 6.0, 3.2e5
    for p in (0.0, 2.9e5, 3.1e5, 4e5):
        rise, fall = k2 * (k1 + k3 - p), l2 * (l3 - p)
        assert valve_rate(k1, k2, k3, l2, l3, p, FILL) == rise
        assert valve_rate(k1, k2, k3, l2, l3, p, VENT) == fall
        either = rise if rise > 0.0 else fall
        assert valve_rate(k1, k2, k3, l2, l3, p) == either
        assert valve_rate(k1, k2, k3, l2, l3, p, EITHER, 1.2) == (1.2 * either if either > 0.0 else either)
    # between k1 + k3 and l3 the valve follows eq. 4.20 upwards: the supply still feeds it
    assert valve_rate(k1, k2, k3, l2, l3, 3.1e5, EITHER, 0.5) == pytest.approx(0.5 * l2 * (l3 - 3.1e5))
    # the model's prediction uses it: a constant supply factor scales what rises
    m = load_identified()[0]
    u = np.full(200, 5.8)
    s = np.zeros(200)
    p1 = m.predict_pressure(u, s, 1e5, 1e-3)
    p2 = m.predict_pressure(u, s, 1e5, 1e-3, f1_gain=np.full(200, 1.1))
    assert np.all(np.diff(p1) > 0) and np.all(p2[1:] > p1[1:])


def test_inverse_f1_inverts_f1(ideal):
    m = ideal[0].model
    for p in (0.5e5, 2e5, 3.5e5, 5e5):
        for u in m.u_grid[1:-1]:
            r = m.f1(u, p)
            assert m.inverse_f1(r, p) == pytest.approx(u, abs=1e-6)       # at the table's nodes
        for u in m.u_grid[1:-1] + 0.1:
            r = m.f1(u, p)
            # between nodes f1 interpolates k, l and inverse_f1 the rate: within 0.05 V
            assert m.inverse_f1(r, p) == pytest.approx(u, abs=0.05)


def test_pressure_for_force_inverts_force(ideal):
    m = ideal[0].model
    for s in np.linspace(-0.02, 0.02, 9):
        p = np.linspace(m.p_min(s), m.p_range[1], 200)
        assert np.all(np.diff(m.force(s, p)) < 0)        # g falls with p where measured
        for pk in p[5:-5:20]:
            assert m.pressure_for_force(s, float(m.force(s, pk))) == pytest.approx(pk, abs=200.0)


def test_model_file_round_trip(ideal, tmp_path):
    m = ideal[0].model
    m.save(tmp_path / "a.toml")
    r = ActuatorModel.load(tmp_path / "a.toml")
    assert r.name == m.name and r.force.exponents == m.force.exponents
    np.testing.assert_allclose(r.force.coefficients, m.force.coefficients, rtol=1e-12)
    for a, b in ((r.dVds_coef, m.dVds_coef), (r.u_grid, m.u_grid), (r.k, m.k), (r.l, m.l),
                 (r.p_range, m.p_range), (r.p_min_table[0], m.p_min_table[0]),
                 (r.p_min_table[1], m.p_min_table[1])):
        np.testing.assert_allclose(a, b, rtol=1e-12)
    assert r.V0 == pytest.approx(m.V0, rel=1e-12)
    assert r.f1(4.3, 2e5) == pytest.approx(m.f1(4.3, 2e5), rel=1e-12)
    assert r.pressure_for_force(-0.008, 0.0) == pytest.approx(m.pressure_for_force(-0.008, 0.0), rel=1e-9)


def test_testbed_builds_the_rigs_first_actuators():
    """The CLI identifies actuator N on TestBed(n=N): the spread is drawn in order."""
    six = TestBed(6, seed=4)
    for n in (1, 3):
        np.testing.assert_array_equal(TestBed(n, seed=4).P, six.P[:n])


# ------------------------------------------------------------------ pressure hysteresis

# the target: the identified term a z(p; w) leaves at most a fifth of the truth's term (rms along
# the record) to the force loop's integral; with no hysteresis in the plant, at most a tenth of
# the truth's amplitude is found
HYSTERESIS_LEFT = 0.2


def _hysteresis(effects):
    from platform_ctrl.actuator_model import load_identified
    make = lambda: TestBed(1, effects=effects, seed=0)
    data = idn.hysteresis_experiment(make)
    force = load_identified()[0].force          # identified on this rig (seed 0, every effect)
    return data, idn.analyse_hysteresis(data, force, 1), make()


def test_the_pressure_hysteresis_is_identified_from_pressure_ramps():
    from platform_ctrl import plant as pl
    data, fit, bed = _hysteresis(Effects.parse("all"))
    a_true, w_true = bed.P[0][pl.I_HP], bed.P[0][pl.I_DPH]
    assert a_true > 0 and fit.strokes == len(idn.HYSTERESIS_STROKES_M)
    p = idn._centred_mean(data["p1"], 10)       # as smooth as the controller's pressure reference
    true_term = a_true * idn.dahl_path(p, w_true)
    found = fit.amplitude_N * idn.dahl_path(p, fit.width_Pa)
    left = np.sqrt(np.mean((found - true_term) ** 2)) / np.sqrt(np.mean(true_term ** 2))
    assert left < HYSTERESIS_LEFT, (fit, a_true, w_true / 1e5)
    assert fit.rms_with_N < fit.rms_without_N
    assert fit.width_range_Pa[0] <= fit.width_Pa <= fit.width_range_Pa[1]


def test_no_pressure_hysteresis_is_found_where_the_plant_has_none():
    from platform_ctrl import plant as pl
    _, fit, bed = _hysteresis(Effects.parse("all,-hysteresis"))
    a_declared = TestBed(1, effects=Effects.parse("all"), seed=0).P[0][pl.I_HP]
    assert bed.P[0][pl.I_HP] == 0.0
    assert abs(fit.amplitude_N) < 0.1 * a_declared, fit


def test_the_identified_hysteresis_goes_through_the_model_file_to_the_controller(ideal, tmp_path):
    from platform_ctrl.control_kernels import pack
    m = ideal[0].model
    plain = tmp_path / "plain.toml"
    m.save(plain)
    assert ActuatorModel.load(plain).force_hysteresis == () and "[force_hysteresis]" not in plain.read_text()
    m2 = ActuatorModel.load(plain)
    m2.force_hysteresis = (("pressure", 6.0e3, 4.2),)
    m2.save(tmp_path / "hy.toml")
    r = ActuatorModel.load(tmp_path / "hy.toml")
    (inp, w, a), = r.force_hysteresis
    assert inp == "pressure" and w == pytest.approx(6.0e3, rel=1e-12) and a == pytest.approx(4.2, rel=1e-12)
    np.testing.assert_allclose(pack([r]).hy[0], [6.0e3, 4.2], rtol=1e-12)
    bad = tmp_path / "bad.toml"
    bad.write_text((tmp_path / "hy.toml").read_text().replace('"pressure_width [bar]" = 0.06', '"pressure_width [bar]" = -0.06'))
    with pytest.raises(ParameterError, match="pressure_width.*must be > 0"):
        ActuatorModel.load(bad)


def test_bad_hysteresis_records_are_named(ideal):
    force = ideal[0].model.force
    psf = ideal[2]
    flat = {k: v.copy() for k, v in psf.items()}
    flat["p1"] = np.full(len(flat["p1"]), 2e5)
    with pytest.raises(InputError, match="pressure spans 0.00 bar"):
        idn.analyse_hysteresis(flat, force, 1)
    with pytest.raises(InputError, match="widths must be positive"):
        idn.analyse_hysteresis(psf, force, 1, widths_Pa=[-1.0])
    with pytest.raises(InputError, match="p_low < p_high"):
        idn.hysteresis_experiment(lambda: TestBed(1), p_low=3e5, p_high=2e5)
    with pytest.raises(InputError, match="ramp_s"):
        idn.hysteresis_experiment(lambda: TestBed(1), ramp_s=0.0)


# ------------------------------------------------------------------ bad input

def test_bad_records_are_named(tmp_path, ideal):
    psf = ideal[2]
    f = tmp_path / "noQ.csv"
    f.write_text("t [s],u1 [V],p1 [bar],s1 [mm]\n" + "".join(f"{k * 1e-3},5,1,0\n" for k in range(1, 80)))
    from spinehil.core.channels import read_csv
    with pytest.raises(InputError, match="'Q1' missing"):
        idn.analyse_psf(read_csv(f), 1)
    short = {k: v[:10] for k, v in psf.items()}
    with pytest.raises(InputError, match="only 10 samples"):
        idn.analyse_psf(short, 1)
    bad = dict(psf)
    bad["p1"] = psf["p1"].copy()
    bad["p1"][3] = np.nan
    with pytest.raises(InputError, match="'p1' sample 3 is not finite"):
        idn.analyse_psf(bad, 1)
    with pytest.raises(InputError, match="'p2' missing"):
        idn.analyse_psf(psf, 2)
    rng = np.random.default_rng(0)
    wild = {"t": np.arange(1, 2001) * 1e-3, "p1": rng.uniform(0, 5e5, 2000), "s1": np.zeros(2000),
            "Q1": np.zeros(2000)}
    with pytest.raises(InputError, match="no settled pressure step"):
        idn.analyse_psf(wild, 1)
    with pytest.raises(InputError, match="no step from the 2 V or 8 V reference"):
        idn.analyse_steps(psf, 1)               # a p,s,F record is not a voltage-step record
    with pytest.raises(InputError, match="hold_s"):
        idn.psf_experiment(lambda: TestBed(1), STROKES, hold_s=-1.0)


# ------------------------------------------------------------------ CLI

@pytest.mark.slow          # 3 strokes and shorter holds in the default suite: tests/test_short_runs.py
def test_cli_identify_quick_writes_a_model_and_refits_its_records(tmp_path, capsys):
    out = tmp_path / "id"
    assert main(["identify", "--quick", "--actuator", "1", "--out", str(out), "--save-data", "--hysteresis"]) == 0
    text = capsys.readouterr().out
    assert "Against the truth plant" in text and "actuator_1.toml" in text and "Pressure hysteresis" in text
    model = ActuatorModel.load(out / "actuator_1.toml")
    assert [t[0] for t in model.force_hysteresis] == ["pressure"]
    report = json.loads((out / "identification.json").read_text())
    fits = report["actuators"]["1"]["fits"]["force_polynomial"]
    assert fits["max_error_N"] == pytest.approx(model.force.max_error_N)
    assert report["actuators"]["1"]["truth"]["force_vs_truth_max_N"] < 20.0   # drift and hysteresis on
    # the written records fit again from the files, to the same model
    out2 = tmp_path / "files"
    assert main(["identify", "--data", str(out / "psf.csv"), "--steps-data", str(out / "steps.csv"),
                 "--hysteresis-data", str(out / "hysteresis.csv"), "--out", str(out2)]) == 0
    again = ActuatorModel.load(out2 / "actuator_1.toml")
    (_, w1, a1), = model.force_hysteresis
    (_, w2, a2), = again.force_hysteresis
    assert a2 == pytest.approx(a1, abs=0.1) and w2 == pytest.approx(w1, rel=0.2)   # CSV rounding: a grid step at most
    s, p = np.meshgrid(np.linspace(-0.02, 0.02, 5), np.linspace(2e5, 4.5e5, 5))
    assert np.abs(again.force(s, p) - model.force(s, p)).max() < 0.1     # CSV rounding only
    np.testing.assert_allclose(again.k, model.k, rtol=1e-3, atol=10.0)


@pytest.mark.parametrize("argv,match", [
    (["--actuator", "7"], "actuators 1..6"),
    (["--data", "/nonexistent/psf.csv"], "cannot read"),
    (["--steps-data", "x.csv"], "needs the p,s,F record"),
    (["--hysteresis-data", "x.csv"], "--hysteresis-data needs the p,s,F and voltage-step records"),
    (["--hysteresis", "--data", "x.csv"], "with measured records give --hysteresis-data"),
    (["--strokes", "0"], "--strokes"),
    (["--hold-s", "-1"], "--hold-s"),
    (["--effects", "none,+wobble"], "unknown item '+wobble'"),
])
def test_cli_identify_errors(argv, match, tmp_path, capsys):
    assert main(["identify", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("spinehil: error:") and match in err
    assert list(tmp_path.iterdir()) == []


def test_cli_table_4_2(capsys):
    assert main(["identify", "--table-4-2"]) == 0
    out = capsys.readouterr().out
    assert "-157.22 N/bar" in out and "max error 2.15 N (0.64 %" in out

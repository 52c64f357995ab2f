"""Acting on what the residual analysis finds (docs/residual.md "Acting on what is found"):
a written vertebra parameter set changes the model's answer, a calibration file corrects the
controller's samples, a models folder drives the lockstep controller, the sensor effects
found become a calibration, and the real-data analysis runs on Table 4.2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from platform_ctrl.calibration import Calibration, input_delays, load_for
from spinehil.core.errors import ParameterError
from spinehil.residual import augmented


def _solve(tmp_path, params, name):
    out = tmp_path / f"{name}.json"
    r = subprocess.run([sys.executable, "-m", "spinehil.cli", "solve", "--load", "Fz=-49,My=1.8",
                        "--params", str(params), "--json", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def _flexion_deg(res):
    """C5's flexion angle (phi_y from neutral) in the solve report [deg]."""
    return float(res["pose"]["phiy_deg"])


def test_written_vertebra_param_set_stiffens_the_segment(tmp_path):
    """A vertebra effect 'the disc's flexion stiffness x 2' written as a parameter set loads
    (spinehil solve --params) and the flexion under the same moment falls."""
    effect = {"name": "stiffness", "kind": "vertebra", "param_changes": {"disc.k_phiy_plus": ("scale", 2.0)},
              "channels": {}}
    files = augmented.act_on([effect], "vertebra", tmp_path / "aug", ["vertebra_model"], "test")
    vp = tmp_path / "aug" / "vertebra_params.toml"
    assert str(vp) in files
    from vertebra_model.parameters import DEFAULT_SET      # the set the model (and the analysis) uses
    base = _solve(tmp_path, DEFAULT_SET, "base")
    stiff = _solve(tmp_path, vp, "stiff")
    assert 0.0 < _flexion_deg(stiff) < 0.9 * _flexion_deg(base)
    # the HIL's model node renders the tissues of the same set (spinehil run --params)
    from spinehil.hil.assembly import build
    from spinehil.hil.protocol import load_protocol
    from vertebra_model.parameters import load_params
    part, = build("virtual", load_protocol("pure_moment_flexext"), only="model", params=str(vp))
    assert part.node.tissues.params.disc.k_phiy_plus == pytest.approx(2 * load_params(DEFAULT_SET).disc.k_phiy_plus)


def test_param_set_writer_refuses_an_unknown_parameter(tmp_path):
    with pytest.raises(Exception, match="no parameter"):
        augmented.write_param_set("de_jager_1996", {"disc.k_nonsense": ("scale", 2.0)}, tmp_path / "x.toml")
    assert not (tmp_path / "x.toml").exists()


def _wrench_lockstep(**kw):
    from platform_ctrl.plant import Effects
    from spinehil.hil.assembly import build
    from spinehil.hil.lockstep import Lockstep
    from spinehil.hil.protocol import load_protocol
    ls = Lockstep(build("wrench", load_protocol("demo_wrench"), effects=Effects(), seed=1, **kw))
    ls.sup.arm()
    ls.sup.start(0.0)
    return ls


def test_calibration_file_makes_the_controllers_force_match_the_truth(tmp_path):
    """The rig's load cells read 1.1 Q + 5 N (leg 1) and 0.92 Q - 3 N (leg 4); a calibration file
    saying so makes the controller's force match the true leg force within the load cell's
    accuracy (0.625 N, the truth plant's sensors); without it, it is off by the gain."""
    err = Calibration.from_channels({"Q1": {"gain": 1.1, "offset": 5.0}, "Q4": {"gain": 0.92, "offset": -3.0}})
    path = tmp_path / "calibration.toml"
    err.save(path)
    cal = Calibration.load(path)
    assert np.allclose(cal.gain, err.gain) and np.allclose(cal.offset, err.offset)
    accuracy = 0.625
    for use, close in ((None, False), (cal, True)):
        ls = _wrench_lockstep(rig_sensor_error=err, calibration=use)
        ls.run(0.05)
        true_Q = ls.rig.rig.truth()["Q"]
        diff = np.abs(ls.ctrl.meas.Q - true_Q)[[0, 3]]
        assert np.all(diff < accuracy) == close, (use, diff)


def test_calibration_file_errors_name_the_problem(tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text('[Q1]\n"offset [bar]" = 1.0\n')
    with pytest.raises(ParameterError, match=r"\[Q1\].*offset.*force"):
        Calibration.load(bad)
    bad.write_text('[Q9]\ngain = 1.0\n')
    with pytest.raises(ParameterError, match="unknown channel"):
        Calibration.load(bad)
    bad.write_text('[Q1]\ngain = -1.0\n')
    with pytest.raises(ParameterError, match="positive"):
        Calibration.load(bad)


def test_models_dir_changes_the_lockstep_controller(tmp_path):
    """A models folder whose valve tables are shifted (a lab's own identification) drives
    the lockstep controller: its valve commands differ from the shipped models' ones."""
    from platform_ctrl import IDENTIFIED_DIR
    from platform_ctrl.actuator_model import load_identified
    import re
    for i in range(1, 7):              # a valve whose centre sits 0.2 V higher
        text = (IDENTIFIED_DIR / f"actuator_{i}.toml").read_text()
        grid = re.search(r'"u \[V\]" = \[([^\]]*)\]', text)
        shifted = ", ".join(repr(float(v) + 0.2) for v in grid.group(1).split(","))
        (tmp_path / f"actuator_{i}.toml").write_text(text.replace(grid.group(1), shifted))
    shipped = _wrench_lockstep()
    own = _wrench_lockstep(models=load_identified(tmp_path))
    shipped.run(0.1)
    own.run(0.1)
    assert np.max(np.abs(shipped.ctrl.u_last - own.ctrl.u_last)) > 0.01
    assert load_for(tmp_path) is None and not input_delays(tmp_path).any()


def test_sensor_effects_found_become_the_calibration(tmp_path):
    """A synthetic record whose load cell reads 1.04 Q + 6 N: spinehil residual --report writes
    a calibration.toml that inverts it (the force within the record's 0.5 N load-cell noise
    over the record's range) and the augmented actuator models for all six actuators."""
    from spinehil.core.channels import write_csv
    from spinehil.residual import synth
    ch, _ = synth.actuator_data(effects=["sensor_gain"], seed=3, duration_s=30.0)
    f = tmp_path / "gain.csv"
    write_csv(ch, f)
    rep = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "spinehil.cli", "residual", str(f), "--model", "actuator",
                        "--report", str(rep), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cal = load_for(rep / "augmented")
    assert cal is not None
    Q = np.linspace(-200.0, 300.0, 11)
    assert np.max(np.abs(cal.gain[0, 0] * Q + cal.offset[0, 0] - (1.04 * Q + 6.0))) < 0.5
    from platform_ctrl.actuator_model import load_identified
    assert len(load_identified(rep / "augmented")) == 6


def test_residual_runs_on_table_4_2(tmp_path):
    """The thesis's measured Table 4.2 against the identified model: the report names what the
    model misses and the leave-one-out RMS falls (the table's 19 points)."""
    out = tmp_path / "t.json"
    r = subprocess.run([sys.executable, "-m", "spinehil.cli", "residual", "--table", "table_4_2", "--model",
                        "actuator", "--json", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["points"] == 19
    assert rep["after"]["loo_rms"] < rep["before"]["loo_rms"]
    assert rep["verdict"] == "effect found" and rep["effects"]


def test_report_effects_go_where_they_act(tmp_path):
    """The report's effects (docs/residual.md "Result") become a load-cell calibration, a
    parameter set and a valve's dead band in the actuator's file; the controller's
    compensation reads them back, and its inverse dead band undoes the valve's."""
    from platform_ctrl import IDENTIFIED_DIR
    from spinehil.residual.effects import dead_band
    effects = [
        {"terms": [{"name": "sensor_gain", "level": "sensor", "kind": "sensor", "target": "Q2",
                    "parameters": {"offset [N]": 1.5, "gain_error": 0.04}}]},
        {"terms": [{"name": "ramp", "level": "time", "kind": "sensor", "target": "Q2",     # not the sensor's
                    "parameters": {"offset [N]": 3.0, "rate [N/s]": -0.1}}]},
        {"terms": [{"name": "element_stiffness", "level": "element", "kind": "vertebra",
                    "target": "ligament FL", "parameters": {"factor": 1.3}}]},
        {"terms": [{"name": "dead_band", "level": "input", "kind": "input", "target": "valve 3",
                    "parameters": {"centre [V]": 5.0, "width [V]": 0.2}}]},
    ]
    base = [str(IDENTIFIED_DIR / f"actuator_{i}.toml") for i in range(1, 7)]
    files = augmented.act_on([], "actuator", tmp_path, base, "test", report_effects=effects)
    assert str(tmp_path / "calibration.toml") in files and str(tmp_path / "vertebra_params.toml") in files
    cal = load_for(tmp_path)
    assert cal.gain[0, 1] == pytest.approx(1.04) and cal.offset[0, 1] == pytest.approx(1.5)
    assert np.isnan(cal.dead_band[0, 0]) and tuple(cal.dead_band[2]) == pytest.approx((5.0, 0.2))
    u = np.array([4.0, 4.9, 5.05, 5.3, 6.0, 5.0])
    out = dead_band(cal.valve_command(u)[2:3], 5.0, 0.2)          # what the valve makes of it
    assert out[0] == pytest.approx(u[2])
    from vertebra_model.parameters import load_params
    from vertebra_model.parameters import DEFAULT_SET
    fl = {lg.name: lg.F_max for lg in load_params(tmp_path / "vertebra_params.toml").ligaments}["FL"]
    fl0 = {lg.name: lg.F_max for lg in load_params(DEFAULT_SET).ligaments}["FL"]
    assert fl == pytest.approx(1.3 * fl0)
    # the dead band's table loads as the analysis's own input effect (spinehil residual --models)
    aug = augmented.load_augmentation(tmp_path / "actuator_3.toml")
    assert aug["p3"]["input"] == [("dead_band", (5.0, 0.2))]


def test_identified_parameters_found_changed_go_into_the_models_the_controller_loads(tmp_path):
    """An actuator's fill rate k2 and force polynomial found scaled are written into its
    identified model (not only a table the analysis reads): the folder loads as the models
    the controllers drive the rig with (--models DIR), the other actuators unchanged, the
    effects' tables kept."""
    from platform_ctrl import IDENTIFIED_DIR
    from platform_ctrl.actuator_model import load_identified
    effects = [
        {"terms": [{"name": "actuator_parameter", "level": "element", "kind": "actuator",
                    "target": "actuator 2 k2", "parameters": {"factor": 0.65}}]},
        {"terms": [{"name": "actuator_parameter", "level": "element", "kind": "actuator",
                    "target": "actuator 2 force polynomial", "parameters": {"factor": 1.05}}]},
        {"terms": [{"name": "actuator_parameter", "level": "element", "kind": "actuator",     # not written
                    "target": "actuator 2 stroke zero", "parameters": {"offset [m]": 1e-3}}]},
        {"terms": [{"name": "dead_band", "level": "input", "kind": "input", "target": "valve 2",
                    "parameters": {"centre [V]": 5.0, "width [V]": 0.2}}]},
    ]
    base = [str(IDENTIFIED_DIR / f"actuator_{i}.toml") for i in range(1, 7)]
    augmented.act_on([], "actuator", tmp_path, base, "test", report_effects=effects)
    new, old = load_identified(tmp_path), load_identified(IDENTIFIED_DIR)
    assert np.allclose(new[1].k[1], 0.65 * old[1].k[1]) and np.allclose(new[1].k[0], old[1].k[0])
    assert np.allclose(new[1].force.coefficients, 1.05 * np.asarray(old[1].force.coefficients))
    assert new[1].force(0.0, 3e5) == pytest.approx(1.05 * old[1].force(0.0, 3e5))
    for i in (0, 2, 3, 4, 5):
        assert np.array_equal(new[i].k, old[i].k) and np.array_equal(new[i].force.coefficients, old[i].force.coefficients)
    assert augmented.load_augmentation(tmp_path / "actuator_2.toml")["p2"]["input"] == [("dead_band", (5.0, 0.2))]
    assert "k2 x0.65" in (tmp_path / "actuator_2.toml").read_text()


@pytest.mark.slow  # about 10 min: spinehil bench close-loop --short
def test_close_loop_lowers_the_true_tracking_error(tmp_path):
    """On the rig with miscalibrated load cells, the models and calibration the residual
    analysis writes from the rig's own record bring the true tracking error down."""
    from spinehil.bench_closeloop import bench_close_loop
    res = bench_close_loop(tmp_path, short=True)
    rows = res["rows"]
    before = rows["rig errors, shipped models (before)"]["control"]["true_rms_error_N"]
    after = rows["rig errors, augmented models (after)"]["control"]["true_rms_error_N"]
    assert after < before

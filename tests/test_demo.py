"""`spinehil demo`'s report (spinehil/demo.py): the range of motion read from a recording, the
model's statics beside it, the Moroney reference, the table and the plots.

The default tests use a synthetic recording whose C5 turns by a known rotation under each
load (so the extraction's answer is known exactly); the slow test runs `spinehil demo` over
Zenoh end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spinehil import demo
from spinehil.core.errors import InputError
from spinehil.core.spatial import bryant_angles, rot_y, so3_exp
from spinehil.hil.messages import MODES, STATES, Codec, new_run_id
from spinehil.hil.protocol import load_protocol, parse_protocol
from spinehil.hil.recorder import Recorder, RecorderSink, read_recording

KEY = b"k" * 32

# a short program of the demo's kind: preload, a flexion hold and an axial rotation hold to the
# other side than the Moroney file's case
PROGRAM = """
name = "mini"
mode = "virtual"
frame = "segment"
[preload]
"Fz [N]" = -49.0
"ramp [s]" = 0.2
"hold [s]" = 0.2
[[segment]]
type = "ramp_hold"
name = "flexion"
"My [Nm]" = 1.8
"ramp [s]" = 0.2
"hold [s]" = 0.3
"return [s]" = 0.2
[[segment]]
type = "ramp_hold"
name = "axial rotation right"
"Mz [Nm]" = -1.8
"ramp [s]" = 0.2
"hold [s]" = 0.3
"return [s]" = 0.2
"""
K_ROT = np.radians([1.5, 2.0, 1.0]) / 1.8      # [rad/Nm] the synthetic specimen's compliance, per axis
C_PRE = np.radians(0.4) / 49.0                 # [rad/N] its tilt about y under the preload
R_PRE = rot_y(np.radians(0.7))                 # the TCP's orientation at the end of the preload


def _theta(load: np.ndarray) -> np.ndarray:
    """The synthetic C5's rotation from its preloaded pose [rad, K6 axes] under a load."""
    return C_PRE * (-load[2] - 49.0) * np.array([0.0, 1.0, 0.0]) + K_ROT * load[3:]


def _record(path: Path, proto, t_stop: float | None = None) -> None:
    """A recording of the synthetic specimen under ``proto``: supervisor states at 500 Hz and
    controller poses at 1 kHz; C5 on C6 turns by exp(theta) from the preloaded pose, so the TCP
    is at R_PRE exp(-theta). ``t_stop``: the run stops (safe) at that protocol time."""
    run_id = new_run_id()
    codec = Codec(KEY, run_id)
    sup, ctrl = codec.for_source("supervisor"), codec.for_source("controller")
    rec = Recorder(path, {"rig": "sim", "protocol": proto.name}, key=KEY, run_id=run_id)
    sink = RecorderSink(rec, rig="sim")
    t_end = proto.duration if t_stop is None else t_stop
    t0_ns = 1_700_000_000_000_000_000
    for k in range(round((t_end + 0.05) / 1e-3)):
        t = k * 1e-3
        tp = min(t, t_end)
        state = "done" if tp >= proto.duration else ("running" if t <= t_end else "safe")
        load = proto.target(tp) if state != "safe" else np.zeros(6)
        ns = t0_ns + k * 1_000_000
        if k % 2 == 0:
            sink("state", sup.encode("state", k // 2, t, {"state": [STATES.index(state)], "mode": [MODES.index("virtual")],
                                                          "t_protocol": [tp], "load": load}, t_send_ns=ns), t)
        R_tcp = R_PRE @ so3_exp(-_theta(proto.target(tp)))
        pose = np.concatenate([[0.0, 0.0, 0.2], bryant_angles(np.ascontiguousarray(R_tcp))])
        sink("pose", ctrl.encode("pose", k, t, {"pose": pose, "twist": np.zeros(6)}, t_send_ns=ns + 300_000), t)
    sink.close()


@pytest.fixture(scope="module")
def mini():
    return parse_protocol(PROGRAM, where="mini")


@pytest.fixture(scope="module")
def full(mini, tmp_path_factory):
    """The synthetic run recorded whole and the demo's report of it (table and plots)."""
    d = tmp_path_factory.mktemp("full")
    _record(d / "run.mcap", mini)
    return d, demo.report(mini)(read_recording(d / "run.mcap", KEY), d)


def test_holds_and_reference_instant(mini):
    t_ref, hl = demo.holds(mini)
    assert t_ref == pytest.approx(0.4)                       # the preload's end
    assert [(h.name, demo.AXES[h.axis], h.moment) for h in hl] == [("flexion", "My", 1.8),
                                                                   ("axial rotation right", "Mz", -1.8)]
    assert hl[0].t_end == pytest.approx(0.9) and hl[1].t_end == pytest.approx(1.6)
    assert hl[0].load[2] == pytest.approx(-49.0)
    no_moment = parse_protocol('name = "f"\nmode = "virtual"\nframe = "segment"\n[[segment]]\ntype = "ramp_hold"\n'
                               '"Fz [N]" = -49.0\n"ramp [s]" = 1.0\n"hold [s]" = 1.0\n', where="f")
    with pytest.raises(InputError, match="no phase holds a moment"):
        demo.holds(no_moment)


def test_range_of_motion_of_a_known_specimen(full):
    from vertebra_model.validation import load_reference
    res = full[1]["demo"]
    flx, ar = res["rows"]
    # the HIL column is the specimen's rotation about the moment's axis, signed along the moment,
    # measured from the preloaded pose (the TCP's tilt there and the preload's own rotation drop out)
    assert flx["hil_deg"] == pytest.approx(np.degrees(K_ROT[1] * 1.8), abs=1e-6)
    assert ar["hil_deg"] == pytest.approx(np.degrees(K_ROT[2] * 1.8), abs=1e-6)
    assert flx["applied_moment_Nm"] == pytest.approx(1.8)
    assert res["preload_N_Nm"] == pytest.approx([0, 0, -49.0, 0, 0, 0])
    # the reference: the Moroney file's flexion case; axial rotation from the other side
    ref = load_reference()
    assert flx["moroney_case"] == "FLX" and not flx["moroney_other_side"]
    assert flx["moroney_mean_deg"] == pytest.approx(np.degrees(ref["FLX"]["mean"]))
    assert flx["moroney_sd_deg"] == pytest.approx(np.degrees(ref["FLX"]["sd"]))
    assert ar["moroney_case"] == "AR" and ar["moroney_other_side"]
    # the model: the default parameter set's statics at the same load, a flexion and a right
    # axial rotation (the model is symmetric: the same magnitude as the Moroney file's AR case)
    assert res["parameters"] == load_params_name()
    assert 0.0 < flx["model_deg"] < 10.0 and 0.0 < ar["model_deg"] < 10.0
    assert flx["hil_minus_model_deg"] == pytest.approx(flx["hil_deg"] - flx["model_deg"])
    json.dumps(res, allow_nan=False)                          # what goes into summary.json


def load_params_name() -> str:
    from vertebra_model.parameters import load_params
    return load_params().name


def test_model_statics_agree_with_the_validation(mini):
    """The demo's model column and `spinehil validate moroney` are the same static equilibrium
    (rotation vector from the preloaded pose here, Bryant angle difference there: equal to
    second order in the coupled rotations, which flexion hardly has)."""
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium
    from vertebra_model.validation import load_cases, load_reference, run_case
    _, hl = demo.holds(mini)
    st = demo.model_statics(hl[:1], np.array([0, 0, -49.0, 0, 0, 0]))
    seg = Segment()
    cases = load_cases()
    flx = next(c for c in cases.cases if c.name == "FLX")
    unl = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3)))
    pre = solve_equilibrium(seg, seg.load(cases.preload_force, cases.preload_moment), unl.q)
    val = run_case(seg, cases, flx, pre, load_reference().get("FLX"))
    assert np.degrees(st["curves"][0]["rotation_rad"][-1][1]) == pytest.approx(val["model"], abs=0.01)
    assert st["curves"][0]["moment_Nm"][0] == 0.0 and st["curves"][0]["moment_Nm"][-1] == pytest.approx(1.8)


def test_a_run_that_stopped_early_reports_the_holds_it_reached(tmp_path, mini):
    _record(tmp_path / "run.mcap", mini, t_stop=1.2)         # safe during the axial rotation ramp
    res = demo.range_of_motion(tmp_path / "run.mcap", mini, key=KEY)
    assert res["rows"][0]["hil_deg"] == pytest.approx(np.degrees(K_ROT[1] * 1.8), abs=1e-6)
    assert res["rows"][1]["hil_deg"] is None and res["rows"][1]["hil_minus_model_deg"] is None
    table = demo.format_table(res)
    line = next(x for x in table.splitlines() if x.strip().startswith("axial rotation right"))
    assert " - " in line and "(AR, other side)" in line
    _record(tmp_path / "early.mcap", mini, t_stop=0.2)       # safe before the preload's end
    with pytest.raises(InputError, match="preloaded"):
        demo.range_of_motion(tmp_path / "early.mcap", mini, key=KEY)
    out = demo.report(mini)(read_recording(tmp_path / "early.mcap", KEY), tmp_path)
    assert "preloaded" in out["demo_error"]


def test_table_and_plots(full):
    d, out = full
    lines = demo.format_table(out["demo"]).splitlines()
    flx = next(x for x in lines if x.strip().startswith("flexion"))
    r = out["demo"]["rows"][0]
    assert "My +1.80 Nm" in flx and f"{r['hil_deg']:.2f}" in flx and f"{r['model_deg']:.2f}" in flx
    assert f"{r['moroney_mean_deg']:.2f} +- {r['moroney_sd_deg']:.2f} (FLX)" in flx
    assert [Path(f).name for f in out["demo_plots"]] == ["moment_rotation_My.png", "moment_rotation_Mz.png"]
    for f in out["demo_plots"]:
        assert Path(f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(d.glob(".moment_rotation*"))             # no temporary file left


def test_progress_lines_without_a_terminal(capsys):
    p = demo.Progress(50.0, every=1e9)
    assert not p.tty
    p("armed", 0.0, None, None)
    p("running", 0.5, "preload", None)
    p("running", 0.75, "preload", None)                      # same phase: no new line
    p("running", 3.2, "preload hold", None)
    p.close()
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and "preload hold" in err[-1] and "3.2 / 50.0 s" in err[-1]


def test_the_demo_protocol_is_the_moroney_moment_program():
    """protocols/demo.toml: the 49 N preload, then flexion, extension, lateral bending and axial
    rotation holds at the Moroney moment (thesis 2.3.3), each with its reference case."""
    p = load_protocol("demo")
    t_ref, hl = demo.holds(p)
    assert p.target(t_ref)[2] == pytest.approx(-49.0)
    assert sorted({demo.AXES[h.axis] for h in hl}) == ["Mx", "My", "Mz"]
    assert all(abs(h.moment) == pytest.approx(1.8) and h.load[2] == pytest.approx(-49.0) for h in hl)
    assert {demo.moroney(h.axis, np.sign(h.moment))["case"] for h in hl} == {"FLX", "EXT", "LB", "AR"}


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="measured on the shared 2-core machine (load 14-27, 2026-12-17): every "
                   "run ended safe at the 15 ms deadline (at 0 s: a rig hold; at 6.6 s: the target answered a "
                   "pose 15 ms old) against the target of a whole run; docs/hil.md, The demo")
def test_spinehil_demo_end_to_end(tmp_path):
    """`spinehil demo` over Zenoh: exit 0 (the run ended done), the table's rows, the plots."""
    out = tmp_path / "demo"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    r = subprocess.run([sys.executable, "-m", "spinehil.cli", "demo", "--out", str(out)], capture_output=True,
                       text=True, timeout=600, env=env, check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "done"
    _, hl = demo.holds(load_protocol("demo"))
    rows = summary["demo"]["rows"]
    assert [x["direction"] for x in rows] == [h.name for h in hl]
    for x in rows:
        assert x["hil_deg"] is not None and x["hil_deg"] > 0.0     # it turned the way it was loaded
        line = next(y for y in r.stdout.splitlines() if y.strip().startswith(x["direction"] + " "))
        assert f"{x['hil_deg']:.2f}" in line and f"{x['model_deg']:.2f}" in line
    for axis in ("Mx", "My", "Mz"):
        assert (out / f"moment_rotation_{axis}.png").stat().st_size > 0
    assert (out / "run.png").exists() and (out / "run.csv").exists() and list(out.glob("*.mcap"))

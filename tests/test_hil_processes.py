"""HIL processes over Zenoh: the rig killed, the model stopped or killed mid-run (issue 5)."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from spinehil.hil import free_port
from spinehil.recorder import read_recording


def _spawn(args, log):
    return subprocess.Popen([sys.executable, *args], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_killing_the_rig_ends_in_the_safe_state_with_the_recording_complete(tmp_path):
    key = tmp_path / "run.key"
    key.write_bytes(b"0123456789abcdef")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--key-file", str(key), "--connect", ep]
    sup = _spawn(["-m", "spinehil.realtime", "supervisor", "--key-file", str(key), "--listen", ep,
                  "--protocol", "demo_wrench", "--expect", "rig,controller", "--deadline-ms", "100"],
                 tmp_path / "supervisor.log")
    time.sleep(0.3)
    rig = _spawn(["-m", "spinehil.realtime", "rig", *common, "--mode", "wrench"], tmp_path / "rig.log")
    ctrl = _spawn(["-m", "spinehil.realtime", "controller", *common, "--deadline-ms", "100"],
                  tmp_path / "controller.log")
    rec = _spawn(["-m", "spinehil.recorder", *common, "--out", str(tmp_path / "rec.mcap")], tmp_path / "recorder.log")
    procs = [sup, rig, ctrl, rec]
    try:
        t0 = time.time()
        while "running" not in _state(tmp_path) and time.time() - t0 < 120:
            time.sleep(0.2)
            if sup.poll() is not None:
                break
        time.sleep(2.0)
        rig.send_signal(signal.SIGKILL)
        t_kill = time.time()
        sup.wait(timeout=30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    report = json.loads((tmp_path / "supervisor.log").read_text().strip().splitlines()[-1])
    assert report["state"] == "safe"
    assert "rig" in report["reason"] or "controller" in report["reason"]
    assert time.time() - t_kill < 30
    r = read_recording(tmp_path / "rec.mcap", b"0123456789abcdef")
    sensors = next(v for k, v in r.messages.items() if k.endswith("/sensors"))
    status = next(v for k, v in r.messages.items() if k.endswith("/controller/status"))
    assert len(sensors) > 1000 and not r.skipped      # every recorded message decodes
    assert status[-1]["fault"][0] == 1.0             # the controller's last word: its safe hold


def _state(folder):
    try:
        return (folder / "controller.log").read_text() + (folder / "supervisor.log").read_text()
    except FileNotFoundError:
        return ""


@pytest.mark.parametrize("fault", ["SIGSTOP", "SIGKILL"])
def test_a_stalled_or_killed_model_process_ends_in_the_safe_state(tmp_path, fault):
    """Virtual mode over Zenoh: the model process is stopped (it keeps its liveliness
    token: only the controller's wrench deadline can see it) or killed mid-run."""
    key = tmp_path / "run.key"
    key.write_bytes(b"0123456789abcdef")
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--key-file", str(key), "--connect", ep]
    sup = _spawn(["-m", "spinehil.realtime", "supervisor", "--key-file", str(key), "--listen", ep,
                  "--protocol", "pure_moment_flexext", "--expect", "rig,controller,model-cylinder",
                  "--deadline-ms", "100"], tmp_path / "supervisor.log")
    time.sleep(0.3)
    procs = {"supervisor": sup,
             "rig": _spawn(["-m", "spinehil.realtime", "rig", *common, "--mode", "virtual"], tmp_path / "rig.log"),
             "controller": _spawn(["-m", "spinehil.realtime", "controller", *common, "--deadline-ms", "100"],
                                  tmp_path / "controller.log"),
             "model": _spawn(["-m", "spinehil.realtime", "model", *common, "--mode", "virtual"],
                             tmp_path / "model.log"),
             "recorder": _spawn(["-m", "spinehil.recorder", *common, "--out", str(tmp_path / "rec.mcap")],
                                tmp_path / "recorder.log")}
    try:
        t0 = time.time()
        while "running" not in _state(tmp_path) and time.time() - t0 < 120:
            time.sleep(0.2)
            if sup.poll() is not None:
                break
        time.sleep(1.5)
        assert sup.poll() is None, "the run ended before the fault"
        procs["model"].send_signal(getattr(signal, fault))
        sup.wait(timeout=30)
    finally:
        if fault == "SIGSTOP":
            procs["model"].send_signal(signal.SIGKILL)
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    report = json.loads((tmp_path / "supervisor.log").read_text().strip().splitlines()[-1])
    assert report["state"] == "safe"
    ctrl = json.loads((tmp_path / "controller.log").read_text().strip().splitlines()[-1])
    if fault == "SIGSTOP":                  # alive but silent: the consumer's deadline
        assert "wrench stream missed" in ctrl["safe_reason"]
    else:                                   # the deadline or the lost liveliness token, whichever first
        assert "wrench stream missed" in str(ctrl["safe_reason"]) or "model" in report["reason"]
    r = read_recording(tmp_path / "rec.mcap", b"0123456789abcdef")
    assert not r.skipped
    wrench = next(v for k, v in r.messages.items() if k.endswith("/wrench/target"))
    status = next(v for k, v in r.messages.items() if k.endswith("/controller/status"))
    assert len(wrench) > 500 and status[-1]["fault"][0] == 1.0

"""The package as a user installs it: a wheel built from this tree, installed non-editable in a
fresh virtual environment, run from a folder outside the checkout (so nothing of the source
tree is importable), with every data file it loads coming from the installed package.

Slow (a fresh environment installs every dependency): ``.ci/run`` runs it with the slow tests.
"""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# a short lockstep HIL run from the installed package: the demo protocol's virtual specimen
# (the vertebra model in the loop) for 3 s, its outcome and where the modules came from
LOCKSTEP = """
import json, sys
import numpy as np
import spinehil, vertebra_model, platform_ctrl, protocols
from spinehil.hil.assembly import build
from spinehil.hil.lockstep import Lockstep
from spinehil.hil.protocol import load_protocol
ls = Lockstep(build("virtual", load_protocol("demo")))
ls.sup.arm()
ls.sup.start(0.0)
ls.run(3.0)
print(json.dumps({"guard": ls.ctrl.guard.reason, "state": ls.sup.state,
                  "pose_finite": bool(np.all(np.isfinite(ls.ctrl.pose))),
                  "files": [m.__file__ for m in (spinehil, vertebra_model, platform_ctrl, protocols)]}))
"""


def _run(cmd, cwd, env, timeout=900):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def _tracked_data_files() -> list[str]:
    """Every non-Python file git tracks inside the four packages (what the code may load)."""
    out = subprocess.run(["git", "ls-files", "spinehil", "vertebra_model", "platform_ctrl", "protocols"],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [f for f in out if not f.endswith(".py")]


def test_every_data_file_is_named_by_the_package_data():
    """Each tracked data file inside a package matches a [tool.setuptools.package-data] pattern
    (the fast half of the wheel test: a new data file without a pattern fails here)."""
    import fnmatch
    import tomllib
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    def shipped(f):
        pkg, _, rest = f.partition("/")
        return any(fnmatch.fnmatch(rest, pat) and rest.count("/") == pat.count("/") for pat in patterns.get(pkg, []))
    missing = [f for f in _tracked_data_files() if not shipped(f)]
    assert not missing, f"data files no package-data pattern names: {missing}"


@pytest.mark.slow
def test_the_wheel_installs_in_a_fresh_venv_and_runs_from_the_installed_package(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(dist), str(ROOT)],
         tmp_path, env)
    wheel = next(dist.glob("spinehil-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [f for f in _tracked_data_files() if f not in names]
    assert not missing, f"data files the wheel lacks: {missing}"

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path, env)
    py, exe = venv / "bin" / "python", venv / "bin" / "spinehil"
    _run([str(py), "-m", "pip", "install", "-q", str(wheel)], tmp_path, env)
    work = tmp_path / "elsewhere"          # not the checkout: only the installed package is importable
    work.mkdir()

    out = _run([str(exe), "validate", "moroney", "--facets", "cylinder", "--json", "moroney.json"], work, env)
    assert "FLX" in out or "flexion" in out.lower()
    rep = json.loads((work / "moroney.json").read_text())
    assert rep, "validate moroney wrote an empty report"

    out = _run([str(exe), "platform", "check", "--grid", "3", "--json", "platform.json"], work, env)
    assert (work / "platform.json").stat().st_size > 0

    res = json.loads(_run([str(py), "-c", LOCKSTEP], work, env).strip().splitlines()[-1])
    site = str(venv)
    assert all(f.startswith(site) for f in res["files"]), f"not imported from the fresh venv: {res['files']}"
    assert res["guard"] is None and res["state"] == "running" and res["pose_finite"], res

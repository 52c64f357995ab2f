"""The Stewart platform, its fluidic-muscle actuators, their control and the simulated rig
(docs/platform.md, docs/actuator_notes.md). The package finds its own data: the geometry and
truth-plant parameters in params/, the identified actuator models in params/identified/, the
measured data of the thesis in data/."""
from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent
PARAMS_DIR = _HERE / "params"
DATA_DIR = _HERE / "data"
IDENTIFIED_DIR = PARAMS_DIR / "identified"


def params_path(name: str) -> Path:
    """The shipped parameter file NAME.toml (geometry, truth plant)."""
    return PARAMS_DIR / f"{name}.toml"


def data_path(name: str) -> Path:
    """A shipped measured-data file (e.g. ``table_4_2.csv``)."""
    return DATA_DIR / name

"""The C5-C6 motion segment model (docs/vertebra_model.md). The package finds its own data:
parameter sets in params/, published reference data in reference/."""
from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent
PARAMS_DIR = _HERE / "params"
REFERENCE_DIR = _HERE / "reference"


def params_path(name: str) -> Path:
    """The shipped parameter set NAME.toml."""
    return PARAMS_DIR / f"{name}.toml"


def reference_path(name: str) -> Path:
    """The shipped reference data file NAME.toml (published data with provenance)."""
    return REFERENCE_DIR / f"{name}.toml"

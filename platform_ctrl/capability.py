"""The platform's guaranteed TCP wrench over its target workspace, as shipped data.

:func:`platform_ctrl.analysis.wrench_capability` computes it (thesis Table 3.6's quantity, in this
project's signs: K0 axes, +Fz up; the thesis prints Fz the other way) in seconds; the protocol
loader needs it on every load, so the result for the parameter file's layout is shipped in
``params/wrench_capability.toml`` and checked against a fresh computation by the tests.
``spinehil platform check --write-capability`` regenerates it.
"""
from __future__ import annotations

import functools
import tomllib
from pathlib import Path

import numpy as np

from platform_ctrl import params_path
from spinehil.core.errors import ParameterError
from spinehil.core.units import split_key, to_si

CAPABILITY_FILE = params_path("wrench_capability")
WRENCH_KEYS = (("Fx", "force"), ("Fy", "force"), ("Fz", "force"), ("Mx", "moment"), ("My", "moment"),
               ("Mz", "moment"))


@functools.lru_cache(maxsize=4)
def wrench_capability_table(path: str | Path = CAPABILITY_FILE) -> np.ndarray:
    """(6, 2) guaranteed min, max TCP wrench [N, Nm] over the target workspace (K0 axes, +Fz up)."""
    where = str(path)
    try:
        tree = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{where}: cannot read the wrench capability: {exc}") from None
    vals = {split_key(k)[0]: (split_key(k)[1], v) for k, v in tree.items() if "[" in k}
    out = np.empty((6, 2))
    for i, (name, dim) in enumerate(WRENCH_KEYS):
        if name not in vals:
            raise ParameterError(f"{where}: missing '{name} [{'N' if dim == 'force' else 'Nm'}]'")
        unit, pair = vals[name]
        if not (isinstance(pair, list) and len(pair) == 2 and pair[0] < 0 < pair[1]):
            raise ParameterError(f"{where}: {name} must be [min < 0, max > 0], got {pair!r}")
        out[i] = [to_si(float(x), unit, dim, f"{where}: {name}") for x in pair]
    return out


def capability_toml(cap: dict, layout: str) -> str:
    """The shipped file's text for the result of :func:`platform_ctrl.analysis.wrench_capability`."""
    lines = ["# Guaranteed TCP wrench (min, max) over the target workspace (Table 3.1 box), K0 axes,",
             "# this project's signs (+Fz up; thesis Table 3.6 prints Fz the other way).",
             f"# Computed by platform_ctrl.analysis.wrench_capability for hexaspine_2010.toml, layout {layout},",
             f"# {cap['grid_per_axis']}^6 grid refined by L-BFGS-B. Regenerate: spinehil platform check --write-capability",
             f'layout = "{layout}"']
    for name, _ in WRENCH_KEYS:
        c = cap["components"][name]
        lines.append(f'"{name} [{c["unit"]}]" = [{c["min"]:.1f}, {c["max"]:.1f}]')
    return "\n".join(lines) + "\n"

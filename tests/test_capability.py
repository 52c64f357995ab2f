"""The shipped wrench capability (platform_ctrl/params/wrench_capability.toml) is what the
analysis computes for the parameter file, in this project's signs."""
import numpy as np
import pytest

from platform_ctrl.analysis import wrench_capability
from platform_ctrl.capability import WRENCH_KEYS, wrench_capability_table
from platform_ctrl.geometry import load_platform


def test_shipped_capability_matches_a_fresh_computation():
    g = load_platform()
    fresh = wrench_capability(g, n=5)["components"]
    shipped = wrench_capability_table()
    for i, (name, _) in enumerate(WRENCH_KEYS):
        # the file holds 0.1 N / 0.1 Nm steps of the n = 7 result; n = 5 refines to the same extremes
        assert shipped[i] == pytest.approx([fresh[name]["min"], fresh[name]["max"]], rel=0.01, abs=0.2), name
    # Fz in this project's sign: the thesis's Table 3.6 Fz reversed (docs/platform.md)
    assert np.sign(shipped[2, 1] - abs(shipped[2, 0])) == -np.sign(g.thesis_table_3_6[2, 1] - abs(g.thesis_table_3_6[2, 0]))

"""Named signals between the rig and its controllers.

:class:`Measurement` is one sample of the sensors a controller sees: what the
simulated rig's ``step``/``measure`` return (:mod:`platform_ctrl.plant`), what
the HIL controller node rebuilds from a sensor message, and what
:class:`~platform_ctrl.control.Guard` and the controllers of
:mod:`platform_ctrl.control` read, by name.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class Measurement(NamedTuple):
    """One sample of n actuators' sensors, SI units (thesis 3.6: load cell, pressure
    transducer and stroke sensor per leg)."""

    Q: np.ndarray                       # (n,) leg forces from the load cells [N], pushing positive
    p: np.ndarray                       # (n,) muscle pressures above atmosphere [Pa]
    s: np.ndarray                       # (n,) strokes from the operating point [m]
    saturated: np.ndarray | None = None  # (n, 3) bool: channel (Q, p, s) at its range end; None: unknown
    t: float = math.nan                 # sample time [s]; nan where the receiver does not know it

    def saturation(self) -> np.ndarray:
        """The (n, 3) saturation flags, all False where none were sent."""
        if self.saturated is None:
            return np.zeros((len(self.Q), 3), bool)
        return np.asarray(self.saturated, bool)

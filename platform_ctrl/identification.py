"""Fits of measured actuator data (thesis 4.3): the first pieces of the identification.

Pure least-squares fits on arrays in SI units (stroke [m], pressure [Pa],
force [N]); the data comes from :func:`spinehil.channels.read_csv`, e.g. the
shipped thesis Table 4.2 (``platform_ctrl/data/table_4_2.csv``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinehil.channels import read_csv
from spinehil.errors import InputError

DATA_DIR = Path(__file__).parent / "data"
# Scales that keep the polynomial fits well conditioned: 20 mm, 5 bar.
S_SCALE_M = 0.02
P_SCALE_PA = 5e5


@dataclass
class ForcePolynomial:
    """Q(s, p) = sum a_ij (s/S)^i (p/P)^j over i + j <= degree (eq. 4.28, scaled variables)."""

    degree: int
    exponents: list[tuple[int, int]]
    coefficients: np.ndarray      # [N]
    max_error_N: float
    rms_error_N: float
    max_error_percent: float      # of the largest |Q| measured (as Figure 4.11)

    def __call__(self, s: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Actuator force [N] at stroke s [m] and pressure p [Pa]."""
        return _design(np.asarray(s, float), np.asarray(p, float), self.exponents) @ self.coefficients


def _exponents(degree: int, s_degree: int | None = None) -> list[tuple[int, int]]:
    s_max = degree if s_degree is None else s_degree
    return [(i, j) for i in range(s_max + 1) for j in range(degree + 1) if i + j <= degree]


def _design(s: np.ndarray, p: np.ndarray, exps: list[tuple[int, int]]) -> np.ndarray:
    S, P = s / S_SCALE_M, p / P_SCALE_PA
    return np.stack([S ** i * P ** j for i, j in exps], axis=-1)


def fit_force_polynomial(s: np.ndarray, p: np.ndarray, Q: np.ndarray, degree: int = 9
                         ) -> ForcePolynomial:
    """Least-squares fit of eq. 4.28, Q = sum a_ij s^i p^j (i + j <= degree).

    With a single stroke in the data (as Table 4.2) only the pressure terms are
    fitted. Errors are reported as the thesis does: maximum and RMS [N], and
    the maximum as a percentage of the largest force.
    """
    s, p, Q = (np.asarray(x, dtype=float).ravel() for x in (s, p, Q))
    if not (len(s) == len(p) == len(Q)):
        raise InputError(f"stroke, pressure and force must have the same length ({len(s)}, {len(p)}, {len(Q)})")
    exps = _exponents(degree, 0 if np.ptp(s) == 0.0 else None)
    if len(Q) <= len(exps):
        raise InputError(f"{len(Q)} samples cannot determine {len(exps)} coefficients of degree {degree}")
    A = _design(s, p, exps)
    coef, *_ = np.linalg.lstsq(A, Q, rcond=None)
    err = A @ coef - Q
    return ForcePolynomial(degree, exps, coef, float(np.abs(err).max()), float(np.sqrt(np.mean(err ** 2))),
                           float(np.abs(err).max() / np.abs(Q).max() * 100.0))


def table_4_2() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The thesis's measured force over pressure at s = -8 mm: (s [m], p [Pa], Q [N])."""
    c = read_csv(DATA_DIR / "table_4_2.csv")
    return c["s1"], c["p1"], c["Q1"]

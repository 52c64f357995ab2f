"""Small 3-vector helpers for the hot path (numpy's ``cross`` costs ~10 us a call)."""

from __future__ import annotations

import numpy as np


def skew(p: np.ndarray) -> np.ndarray:
    """[p]x such that [p]x v = p x v."""
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def sum_cross(P: np.ndarray, F: np.ndarray) -> np.ndarray:
    """sum_i P_i x F_i for rows of (n, 3) arrays, via S = P^T F."""
    S = P.T @ F
    return np.array([S[1, 2] - S[2, 1], S[2, 0] - S[0, 2], S[0, 1] - S[1, 0]])

import numpy as np
import pytest

from vertebra_model.model import Segment
from vertebra_model.parameters import load_params


@pytest.fixture(scope="session")
def params():
    return load_params()


@pytest.fixture(scope="session")
def segment(params):
    return Segment(params)


@pytest.fixture(scope="session")
def segment_hyper(params):
    return Segment(params, facets="hyperellipsoid")


def fd_stiffness(seg, q, h=1e-7):
    """-d tau/dq by central differences (test oracle only)."""
    K = np.zeros((6, 6))
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        K[:, j] = -(seg.evaluate(q + dq).tau - seg.evaluate(q - dq).tau) / (2 * h)
    return K

import math

import numpy as np
import pytest

from spinehil.core.errors import InputError, SolverError
from vertebra_model.dynamics import relax
from vertebra_model.model import L_CHAR, Segment
from vertebra_model.parameters import THESIS_SET, load_params
from vertebra_model.statics import load_curve, solve_equilibrium


def test_equilibrium_residual(segment):
    for M in ([0, 1.8, 0], [1.8, 0, 0], [0, 0, -1.8], [0, -1.8, 0]):
        eq = solve_equilibrium(segment, segment.load([0, 0, -49], M))
        assert eq.residual < 1e-9
        # the tissue wrench balances the load about K5
        R, p = segment.pose_from_q(eq.q)
        w = segment.wrench(R, p, precise=True)
        assert w[:3] == pytest.approx(-np.array([0, 0, -49.0]), abs=1e-7)
        assert w[3:] == pytest.approx(-np.array(M, dtype=float), abs=1e-9)


@pytest.mark.parametrize("axis", [0, 2])
def test_left_right_mirror_symmetry(segment, axis):
    """Lateral bending (Mx) and axial rotation (Mz) to the left and right are mirror images."""
    M = np.zeros(3)
    M[axis] = 1.8
    dl = segment.displacement(solve_equilibrium(segment, segment.load([0, 0, -49], M)).q)
    dr = segment.displacement(solve_equilibrium(segment, segment.load([0, 0, -49], -M)).q)
    mirror = np.array([1, -1, 1, -1, 1, -1])  # y, phi_x, phi_z change sign
    assert dr == pytest.approx(mirror * dl, abs=1e-9)


def test_unloaded_equilibrium_is_reported(segment):
    # thesis set: the neutral pose is not an equilibrium (facets overlap, open point 9)
    thesis = Segment(load_params(THESIS_SET))
    eq = solve_equilibrium(thesis, thesis.load([0, 0, 0], [0, 0, 0]))
    assert eq.residual < 1e-9
    assert np.abs(eq.q).max() > 1e-5
    assert np.abs(thesis.displacement(eq.q)[:3]).max() < 1e-3
    # default (biofidelic) set: facets touch without force, ligaments slack: neutral is one, to
    # the touching rule's tolerance (plates within 1e-9 m of touching: touching_half_height)
    eq = solve_equilibrium(segment, segment.load([0, 0, 0], [0, 0, 0]))
    assert eq.residual < 1e-9
    assert np.abs(eq.q[:3]).max() < 1e-9 and np.abs(eq.q[3:]).max() * L_CHAR < 1e-9


def test_continuation_is_monotonic(segment):
    curve = load_curve(segment, segment.load([0, 0, -49], [0, 0, 0]), segment.load([0, 0, 0], [0, 1.8, 0]), 6)
    phiy = [e.q[4] for e in curve]
    assert np.all(np.diff(phiy) > 0)


def test_bad_loads(segment):
    with pytest.raises(InputError, match="finite"):
        segment.load([0, 0, math.nan], [0, 0, 0])
    with pytest.raises(SolverError, match="cannot be carried"):
        solve_equilibrium(segment, segment.load([0, 0, -1e5], [0, 0, 0]))
    with pytest.raises(InputError, match="load point"):
        segment.load([0, 0, 0], [0, 0, 0], point="K7")


def test_dynamic_relaxation_reaches_the_newton_pose(segment):
    load = segment.load([0, 0, -49], [0, 1.8, 0])
    eq = solve_equilibrium(segment, load)
    rest = relax(segment, load, np.zeros(6), dt_s=1e-4)
    assert rest.q == pytest.approx(eq.q, abs=1e-6)


def test_a_stall_on_the_contacts_precision_floor_is_an_equilibrium():
    """A sampled specimen whose facets just touch under 10 N of shear: coal's contacts find them
    apart at the pose Newton aims for and touching 0.3 um either side, so Newton on them cycles
    at ~1e-3 N and cannot meet 1e-10 of the forces; below statics.STALL_FLOOR_N its best
    iterate is the equilibrium (docs/vertebra_model.md), instead of a SolverError after 52 load
    steps. The rim-on-face rule's exact depth (the default) meets the tight test there, at the
    same pose to well below the 0.01 deg the figures are reported to."""
    from spinehil.population import load_spread, sample_factors, specimen_params
    from vertebra_model.statics import STALL_FLOOR_N, _scaled
    spread = load_spread()
    params = specimen_params(spread, sample_factors(spread, 40, seed=0)[37])
    q0 = np.array([-2.0710573536171343e-4, 0.0, -1.1986893770690418e-4, 0.0, -9.49444904358674e-3, 0.0])
    poses = []
    for face_rule in (False, True):
        seg = Segment(params)
        seg.face_rule = face_rule
        load = seg.load(np.array([-10.0, 0.0, -49.0]), np.zeros(3))
        eq = solve_equilibrium(seg, load, q0)
        r = seg.static_residual(eq.q, load.row)[0]
        assert float(np.linalg.norm(_scaled(r))) < STALL_FLOOR_N
        if face_rule:
            assert eq.residual < 1e-10
        else:
            assert eq.residual > 1e-10               # the tight test was not met: the floor decided
        poses.append(eq.q)
    assert np.abs(poses[1][3:] - poses[0][3:]).max() < math.radians(1e-3)

import numpy as np
import pytest

from vertebra_model.elements import edge_face_penetration
from vertebra_model.facets import FacetPair
from spinehil.core.spatial import rot_x
from vertebra_model.parameters import FacetBody

H = 1e-3  # half-height [m]


def body(radius=6e-3, a=5e-3, b=6e-3, c=1e-3):
    return FacetBody(centre=np.zeros(3), a=a, b=b, c=c, phi_x=0.0, phi_y=0.0, radius=radius, half_height=H)


def pair_at(R5, p5, model="cylinder", b5=None, b6=None):
    """A facet pair with C6 at the origin (axis z) and C5 at the pose (R5, p5)."""
    b5, b6 = b5 or body(), b6 or body()
    return FacetPair("left", model, b5, b6, R5, p5, np.zeros(3) + 0.0, 60.0, 4.0)


def test_coal_penetration_matches_eq_2_4():
    """Edge-face: coal's depth against the analytic u = c^T n2 + r1 sin(alpha).

    They agree over the inclinations the segment reaches (a few degrees); at
    larger ones coal's minimum translation distance is the smaller (checked below).
    The model then uses eq. 2.4 itself, which is smooth where coal's EPA on the
    curved rim is not (jumps of ~1e-9 m between polytope facets).
    """
    for alpha_deg, gap, y in [(2.0, -0.05e-3, 0.5e-3), (5.0, 0.2e-3, 1e-3), (3.0, 0.1e-3, 0.5e-3), (1.0, -0.1e-3, 0.0)]:
        R5 = rot_x(np.radians(alpha_deg))
        p5 = np.array([0.0, y, 2 * H + gap])
        pair = pair_at(R5, p5)
        depth, normal, *_ = pair.coal_contact(np.eye(3), np.zeros(3))
        c1 = p5 - H * R5[:, 2]              # C5's lower face centre
        a1 = -R5[:, 2]
        u = edge_face_penetration(c1, a1, 6e-3, np.array([0, 0, H]), np.array([0, 0, 1.0]))
        assert u > 0
        assert depth == pytest.approx(u, abs=1e-8), alpha_deg          # coal
        assert normal == pytest.approx(np.array([0, 0, 1.0]), abs=1e-8)
        g = pair.contact(np.eye(3), np.zeros(3))
        assert g.depth == pytest.approx(u, abs=1e-12)                   # the model uses eq. 2.4
    R5 = rot_x(np.radians(10.0))
    p5 = np.array([0.0, 0.0, 2 * H + 0.8e-3])
    depth = pair_at(R5, p5).coal_contact(np.eye(3), np.zeros(3))[0]
    u = edge_face_penetration(p5 - H * R5[:, 2], -R5[:, 2], 6e-3, np.array([0, 0, H]), np.array([0, 0, 1.0]))
    assert 0.0 < depth <= u


def test_four_situations_of_figure_2_13():
    # face-face: nearly parallel, the whole face penetrates
    g = pair_at(rot_x(np.radians(0.1)), np.array([0, 0, 2 * H - 0.2e-3])).contact(np.eye(3), np.zeros(3))
    assert g.state == "face-face"
    # edge-face: C5 inclined, its rim dips into C6's face
    g = pair_at(rot_x(np.radians(5.0)), np.array([0, 0, 2 * H + 0.4e-3])).contact(np.eye(3), np.zeros(3))
    assert g.state == "edge-face"
    # face-edge: a larger inclined C5 overhangs C6, so C6's rim dips into C5's face
    big = body(radius=10e-3)
    R5 = rot_x(np.radians(5.0))
    g = pair_at(R5, np.array([0, -4e-3, 2 * H + 0.1e-3]), b5=big).contact(np.eye(3), np.zeros(3))
    assert g is not None and g.state == "face-edge"
    # separated
    assert pair_at(np.eye(3), np.array([0, 0, 2 * H + 1e-4])).contact(np.eye(3), np.zeros(3)) is None


def test_blended_point_moves_smoothly_from_centre_to_rim():
    pts, arms = [], []
    for alpha_deg in np.linspace(0.0, 8.0, 41):
        R5 = rot_x(np.radians(alpha_deg))
        p5 = np.array([0, 0, 2 * H - 0.05e-3])
        g = pair_at(R5, p5).contact(np.eye(3), np.zeros(3))
        pts.append(g.point)
        arms.append(np.linalg.norm(g.point - (p5 - H * R5[:, 2])))  # from C5's face centre
    pts = np.array(pts)
    assert np.linalg.norm(pts[0] - [0, 0, H - 0.025e-3]) < 1e-9   # parallel: mid face centres
    beta = 1 - np.exp(-60 * np.sin(np.radians(8)))
    assert arms[-1] == pytest.approx(6e-3 * beta, rel=2e-3)        # inclined: at the rim
    # continuous: no step larger than the eq. 2.6 slope r C allows on a 0.2 deg grid
    assert np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)) < 1.05 * 6e-3 * 60 * np.radians(0.2)


def test_hyperellipsoid_depth_aligned():
    for delta in (0.05e-3, 0.2e-3, 0.5e-3):
        pair = pair_at(np.eye(3), np.array([0, 0, 2e-3 - delta]), model="hyperellipsoid")
        g = pair.contact(np.eye(3), np.zeros(3))
        assert g.depth == pytest.approx(delta, abs=1e-10)
        assert g.normal == pytest.approx(np.array([0, 0, 1.0]), abs=1e-6)

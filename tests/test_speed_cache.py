"""The model's hot path against cache-free and independent evaluations (docs/vertebra_model.md,
Performance): the separation bounds that skip coal, the compiled joint Jacobians and solve,
the packed constants."""

import subprocess
import sys

import coal
import numpy as np
import pinocchio as pin
import pytest

from vertebra_model import kernels
from vertebra_model.model import Segment
from vertebra_model.statics import solve_equilibrium


SCALE = np.array([1e-3, 1e-3, 1e-3, 0.15, 0.15, 0.15])      # joint range walked [m, rad]


def _walk(seg, rng, n, steps=40):
    """A random pose sequence through contact and separation: straight lines in q between
    random poses, each in ``steps`` small steps (as a 1 kHz loop sees a motion)."""
    out = []
    q_b = rng.uniform(-1, 1, 6) * SCALE
    while len(out) < n:
        q_a, q_b = q_b, rng.uniform(-1, 1, 6) * SCALE
        for s in np.linspace(0.0, 1.0, steps, endpoint=False):
            R, p = seg.pose_from_q(q_a + s * (q_b - q_a))
            out.append((R, p, rng.normal(0, 1, 6) * np.array([1e-3] * 3 + [0.1] * 3)))
    return out[:n]


def _separation_only(seg):
    """The segment with the plane test off: only the separation bounds skip coal."""
    kernels.constants(seg._const)[14][:] = 0.0
    return seg


def _count_coal(seg):
    calls = [0]
    for pair in seg.facet_pairs:
        for name in ("overlaps", "collide_into", "coal_contact"):
            f = getattr(pair, name)

            def counted(*a, f=f, **k):
                calls[0] += 1
                return f(*a, **k)
            setattr(pair, name, counted)
    return calls


@pytest.mark.parametrize("facets,planes,n", [("cylinder", True, 1200), ("cylinder", False, 1200),
                                             ("hyperellipsoid", False, 120)])
def test_separation_bounds_change_no_wrench(params, facets, planes, n):
    """Random pose sequences: the segment that skips coal on its separation bounds gives the
    wrench (fast and precise) of one that asks coal whenever no plane proves the facets apart,
    and it did skip, through contact and separation. Without the plane test (cylinders) the
    separation bounds do all the skipping."""
    fast, ref = Segment(params, facets=facets), Segment(params, facets=facets)
    if not planes:
        _separation_only(fast), _separation_only(ref)
    ref.separation_bounds = False
    calls_fast, calls_ref = _count_coal(fast), _count_coal(ref)
    rng = np.random.default_rng(7)
    states = set()
    for k, (R, p, tw) in enumerate(_walk(fast, rng, n)):
        precise = k % 3 == 0
        w, w_ref = fast.wrench(R, p, tw, precise=precise), ref.wrench(R, p, tw, precise=precise)
        np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(w_ref).max()))
        states.add(tuple(ref._contacts[:, kernels.C_MODE] > 0))
    assert len(states) >= 3, states                       # apart, one side, both sides in contact
    assert calls_fast[0] < (1.0 if planes else 0.9) * calls_ref[0], (calls_fast[0], calls_ref[0])


def test_separation_bound_is_below_the_distance(params):
    """After coal found a pair apart, the bound of the next poses (its distance bound less the
    motion since) never exceeds the distance there (coal's, at a tight tolerance)."""
    seg = _separation_only(Segment(params))
    rng = np.random.default_rng(3)
    req = coal.DistanceRequest()
    req.gjk_tolerance = 1e-12
    checked = 0
    for R, p, _ in _walk(seg, rng, 800):
        seg.wrench(R, p)
        for k, pair in enumerate(seg.facet_pairs):
            if seg._gaps[k] > 0.0:
                tf = coal.Transform3s(seg._R5s[k].copy(), seg._p5s[k].copy())
                res = coal.DistanceResult()
                coal.distance(pair.shape5, tf, pair.shape6, pair.tf6, req, res)
                assert seg._gaps[k] <= res.min_distance, (seg._gaps[k], res.min_distance)
                checked += 1
    assert checked > 100


def test_plane_gaps_are_below_the_distance(params):
    """The plane gaps of the cylinders (along the C6 face normal and along the C5 face normal)
    never exceed the distance between the plates (coal's, at a tight tolerance), and the C5
    face's gap is the larger one at some poses (it proves poses apart that the C6 face does not)."""
    seg = Segment(params)
    seg.separation_bounds = False
    rng = np.random.default_rng(4)
    req = coal.DistanceRequest()
    req.gjk_tolerance = 1e-12
    checked, by_c5 = 0, 0
    for R, p, _ in _walk(seg, rng, 800):
        seg.wrench(R, p)
        for k, pair in enumerate(seg.facet_pairs):
            R5, p5 = seg._R5s[k].copy(), seg._p5s[k].copy()
            res = coal.DistanceResult()
            coal.distance(pair.shape5, coal.Transform3s(R5, p5), pair.shape6, pair.tf6, req, res)
            assert seg._gaps[k] <= max(res.min_distance, 0.0) + 1e-12, (seg._gaps[k], res.min_distance)
            a6 = pair.face6_sign * pair.R_K6_C6[:, 2]
            c = abs(a6 @ R5[:, 2])
            gap6 = a6 @ p5 - c * pair.h5 - pair.r5 * np.sqrt(1 - c * c) - a6 @ pair.p_K6_C6 - pair.h6
            by_c5 += bool(seg._gaps[k] > 0.0 >= gap6)
            checked += seg._gaps[k] > 0.0
    assert checked > 100 and by_c5 > 0, (checked, by_c5)


def test_compiled_jacobians_match_pinocchio(segment):
    rng = np.random.default_rng(1)
    fid = segment.model.getFrameId("K5")
    for _ in range(20):
        q = rng.uniform(-1, 1, 6) * np.array([1e-3] * 3 + [0.5] * 3)
        pin.computeJointJacobians(segment.model, segment.data, q)
        J = pin.getJointJacobian(segment.model, segment.data, segment.jid, pin.ReferenceFrame.WORLD)
        pin.updateFramePlacement(segment.model, segment.data, fid)
        J_K5 = pin.getFrameJacobian(segment.model, segment.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        Jk = kernels.joint_jacobian(q, segment.p_D0)
        np.testing.assert_allclose(Jk, J, rtol=0, atol=1e-15)
        np.testing.assert_allclose(kernels.point_jacobian(Jk, segment.data.oMf[fid].translation), J_K5,
                                   rtol=0, atol=1e-15)


def test_compiled_solve_matches_numpy():
    rng = np.random.default_rng(2)
    for n in (2, 6, 9):
        A, b = rng.normal(size=(n, n)), rng.normal(size=n)
        x, ok = kernels.solve(A, b)
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
    A[:, 0] = 0.0
    assert not kernels.solve(A, b)[1]


def test_wrench_matches_the_evaluation(segment):
    """The hot path against evaluate() and pinocchio's frame Jacobian of K5:
    J_K5^T wrench = tau, in contact and apart."""
    rng = np.random.default_rng(5)
    fid = segment.model.getFrameId("K5")
    for R, p, tw in _walk(segment, rng, 60):
        q = segment.q_from_pose(R, p)
        pin.computeJointJacobians(segment.model, segment.data, q)
        pin.updateFramePlacement(segment.model, segment.data, fid)
        J_K5 = pin.getFrameJacobian(segment.model, segment.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        tau = segment.evaluate(q, np.linalg.solve(J_K5, tw)).tau
        w = segment.wrench(R, p, tw, precise=True)
        np.testing.assert_allclose(J_K5.T @ w, tau, rtol=0, atol=1e-9 * max(1.0, np.abs(tau).max()))


def test_packed_constants_are_live(params):
    """The attributes the compiled path reads are views of its packed constants: changing one
    changes the wrench, restoring it restores the wrench."""
    seg = Segment(params)
    for qx, qy, qz in ((0.0, -0.06, 0.05), (0.0, -0.06, -0.05), (0.05, -0.06, 0.0), (0.0, -0.1, 0.1)):
        R, p = seg.pose_from_q(np.array([0.0, 0.0, -2e-4, qx, qy, qz]))
        w0 = seg.wrench(R, p)
        if seg._lig_out[:, 2].max() > 0.0 and seg._fac_out[:, kernels.O_F].max() > 0.0:
            break
    else:
        pytest.fail("no pose with a taut ligament and a facet in contact")
    for arr in (seg.lig_l0, seg._disc_k, seg._law, seg.lig_curves.F):
        keep = arr.copy()
        arr *= 0.9
        assert np.abs(seg.wrench(R, p) - w0).max() > 1e-6
        arr[...] = keep
        np.testing.assert_array_equal(seg.wrench(R, p), w0)


def test_a_rim_on_a_face_needs_no_coal(params, monkeypatch):
    """Cylinder pairs not proven apart: where one plate's rim lies on the other's face,
    kernels._face_contact gives the contact rows that coal's EPA normal would have chosen, so
    the wrench, residual and tangent are those of asking GJK and EPA every time (fast and
    precise, through deep contact), and between the 1.8 Nm equilibria coal is never asked."""
    rng = np.random.default_rng(7)           # the walk of test_separation_bounds_change_no_wrench
    seg = Segment(params)
    walk = _walk(seg, rng, 1200)

    def run():
        out = []
        for k, (R, p, tw) in enumerate(walk):
            precise = k % 3 == 0
            out.append(seg.wrench(R, p, tw, precise=precise))
            q = seg._q.copy()
            r, K = seg.static_residual(q, seg.load(np.zeros(3), np.zeros(3)).row)[:2]
            out.append(np.concatenate([r, K.ravel()]))
        return out
    calls = {"overlaps": 0, "collide_into": 0}
    for pair in seg.facet_pairs:
        for name in calls:
            f = getattr(pair, name)

            def counted(*a, f=f, name=name, **k):
                calls[name] += 1
                return f(*a, **k)
            setattr(pair, name, counted)
    fast = run()
    with monkeypatch.context() as m:           # as before: EPA for every pair not proven apart
        m.setattr(seg, "face_rule", False)
        for pair in seg.facet_pairs:
            m.setattr(pair, "overlaps", lambda *a: True)
        ref = run()
    for a, b in zip(fast, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * max(1.0, np.abs(b).max()))
    # between the extension and flexion equilibria (1.8 Nm, 49 N: the HIL's range) no GJK, no EPA
    ext, flx = (solve_equilibrium(seg, seg.load(np.array([0.0, 0.0, -49.0]), np.array([0.0, s, 0.0]))).q
                for s in (-1.8, 1.8))
    calls.update(overlaps=0, collide_into=0)
    touching = 0
    for s in np.linspace(0.0, 1.0, 200):
        seg.wrench(*seg.pose_from_q(ext + s * (flx - ext)))
        touching += int(np.any(seg._fac_out[:, kernels.O_F] > 0.0))
    assert touching > 10 and calls == {"overlaps": 0, "collide_into": 0}, (touching, calls)


# K5 in K6 (thesis parameter set) at one sample of the lockstep pure_moment_lateral run at 0.1 Hz:
# the left facets 0.62 um into each other
JUST_TOUCHING_R = [[0.9950495233063659, 0.029704676925613044, -0.09483711476272874],
                   [-0.03457952012186231, 0.9981414166225818, -0.050179370370772775],
                   [0.09317029009247398, 0.05321038048548818, 0.9942273142761034]]
JUST_TOUCHING_P = [-0.0032400786770483505, -0.0003727498138419727, 0.017300279866908606]


def test_plates_just_touching_are_not_taken_apart_by_gjk_alone(monkeypatch):
    """Coal's GJK alone at the HIL's 1e-8 m tolerance answered "apart" (distance bound 6e-9 m)
    for plates 0.62 um into each other, where its EPA finds the contact: a pair GJK does not
    prove apart by more than its tolerance still gets its contact, and the wrench is that of
    asking EPA (it differed by 6e-4 N, and the run's largest rendering error went from 0.077 to
    0.112 deg)."""
    from vertebra_model.parameters import load_params
    R, p = np.array(JUST_TOUCHING_R), np.array(JUST_TOUCHING_P)
    seg, ref = Segment(load_params("de_jager_1996")), Segment(load_params("de_jager_1996"))
    w = seg.wrench(R, p)
    assert -7e-7 < seg._gaps[0] < -5e-7 and seg._fac_out[0, kernels.O_F] > 0.0
    for pair in ref.facet_pairs:               # as before: EPA for every pair not proven apart
        monkeypatch.setattr(pair, "overlaps", lambda *a: True)
    ref.face_rule = False
    np.testing.assert_allclose(w, ref.wrench(R, p), rtol=0, atol=1e-12)


WARM_UP_CHECK = """
import numpy as np
from numba.core.registry import CPUDispatcher
from vertebra_model import kernels
from vertebra_model.model import Segment
seg = Segment()
seg.warm_up()
disp = {n: f for n, f in vars(kernels).items() if isinstance(f, CPUDispatcher)}
before = {n: len(f.signatures) for n, f in disp.items()}
for ry in np.linspace(-0.12, 0.12, 241):      # through neutral, where the plates tie, and the facets
    q = np.array([0.0, 0.0, -2e-4, 0.0, ry, 0.0])
    R, p = seg.pose_from_q(q)
    seg.wrench(R, p, np.zeros(6))
    seg.static_residual(q, seg.load(np.zeros(3), np.zeros(3)).row)
print([n for n in disp if len(disp[n].signatures) != before[n]])
"""


def test_the_warm_up_reaches_every_kernel_of_the_hot_paths():
    """Segment.warm_up (the model process calls it before its loop): in a fresh process no kernel
    is compiled or loaded afterwards on a sweep through extension and flexion, the ties at
    neutral that the rim-on-face rule leaves to coal included. A kernel first met mid-run
    (the one after coal, once nearly every contact went without it) stalled the demo's model
    66-75 ms at its first tie, past the wrench deadline."""
    out = subprocess.run([sys.executable, "-c", WARM_UP_CHECK], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout

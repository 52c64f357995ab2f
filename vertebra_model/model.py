"""The C5-C6 multibody model: pinocchio kinematic tree plus force elements.

Kinematic tree (thesis 2.2, Figure 2.9): C6 is the fixed base (frame K6 =
pinocchio's world); a virtual spatial disc joint at the disc centre D is the
serial chain PX-PY-PZ-RX-RY-RZ, so the joint coordinates q are the disc
deflections (dr_x, dr_y, dr_z [m] along K6 axes, then Bryant angles phi_x,
phi_y, phi_z [rad], R = Rx Ry Rz); C5 hangs on the last joint with the mass and
inertia of Table 2.3. At q = 0, K5 is at its neutral pose r = (-2.8, 0, 17.4)
mm, Ry(-5.2 deg) in K6. Frames: K5, D, S5 (COG), every ligament insertion on
both vertebrae, every facet centre.

All element forces act on C5 and are summed as a spatial wrench about the K6
origin (world axes); generalized forces follow as tau = J^T w with pinocchio's
world joint Jacobian J, and the tangent stiffness is analytic (see
:meth:`Segment.evaluate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from spinehil.core.errors import InputError
from vertebra_model import elements as el
from vertebra_model import kernels
from vertebra_model.facets import FACET_MODELS, ContactGeometry, FacetPair
from spinehil.core.spatial import bryant_angles
from vertebra_model.parameters import SegmentParams, load_params

ELEMENTS = ("disc", "ligaments", "facets")
JOINT_NAMES = ("disc_dx", "disc_dy", "disc_dz", "disc_phix", "disc_phiy", "disc_phiz")
LOAD_POINTS = ("K5", "D", "S5")
# Characteristic length [m] to put forces and moments on one scale (residuals).
L_CHAR = 0.01


def build_pinocchio_model(params: SegmentParams) -> pin.Model:
    """C6 fixed, PX-PY-PZ-RX-RY-RZ disc joint at D, C5 body (Table 2.3), frames.

    Gravity is off: the 49 N preload of the validation stands for the head and
    the segment's own weight (2.3 N) is not part of Moroney's loading.
    """
    R0 = params.R_K6_K5
    p_D0 = params.r_K6_K5 + R0 @ params.o_K5
    model = pin.Model()
    model.name = "C5-C6"
    model.gravity = pin.Motion.Zero()
    joints = (pin.JointModelPX(), pin.JointModelPY(), pin.JointModelPZ(),
              pin.JointModelRX(), pin.JointModelRY(), pin.JointModelRZ())
    parent = 0
    for k, (name, joint) in enumerate(zip(JOINT_NAMES, joints)):
        placement = pin.SE3(np.eye(3), p_D0) if k == 0 else pin.SE3.Identity()
        parent = model.addJoint(parent, joint, placement, name)
    X_J_K5 = pin.SE3(R0, -R0 @ params.o_K5)
    com_J = X_J_K5.act(params.com_K5)
    model.appendBodyToJoint(parent, pin.Inertia(params.mass, com_J, R0 @ params.inertia_com @ R0.T),
                            pin.SE3.Identity())

    def add(name: str, joint: int, placement: pin.SE3) -> None:
        model.addFrame(pin.Frame(name, joint, placement, pin.FrameType.OP_FRAME))

    add("K6", 0, pin.SE3.Identity())
    add("K5", parent, X_J_K5)
    add("D", parent, pin.SE3.Identity())
    add("S5", parent, pin.SE3(R0, com_J))
    for lig in params.ligaments:
        add(f"{lig.name}_K5", parent, pin.SE3(R0, X_J_K5.act(lig.p_K5)))
        add(f"{lig.name}_K6", 0, pin.SE3(np.eye(3), lig.p_K6))
    for side, bodies in params.facets.items():
        b5, b6 = bodies["C5"], bodies["C6"]
        add(f"facet_{side}_K5", parent, pin.SE3(R0 @ b5.rotation, X_J_K5.act(b5.centre)))
        add(f"facet_{side}_K6", 0, pin.SE3(b6.rotation, b6.centre))
    return model


@dataclass
class ExternalLoad:
    """A load on C5: force [N] with fixed K6 direction at a C5 point, plus a moment [Nm].

    ``point_J``: the point in the frame J of the last disc joint [m] (see
    :meth:`Segment.load_point_J`). Directions as thesis Table 2.1 (+F_x anterior
    shear, +M_y flexion).
    """

    force: np.ndarray
    moment: np.ndarray
    point_J: np.ndarray

    @property
    def row(self) -> np.ndarray:
        """The load as the compiled assembly takes it: (1, F, M, point_J)."""
        return np.concatenate([[1.0], self.force, self.moment, self.point_J])

    def scaled(self, lam: float) -> "ExternalLoad":
        return ExternalLoad(lam * self.force, lam * self.moment, self.point_J)

    def plus(self, other: "ExternalLoad") -> "ExternalLoad":
        if not np.allclose(self.point_J, other.point_J):
            raise InputError("loads at different points cannot be added")
        return ExternalLoad(self.force + other.force, self.moment + other.moment, self.point_J)


@dataclass
class Evaluation:
    """What :meth:`Segment.evaluate` computed at (q, v): forces on C5 and details.

    tau: generalized force on C5 (tissues plus external load) [N x3, Nm x3];
    stiffness: K = -d tau / d q (or None); J: world joint Jacobian of C5;
    wrench_points: wrench of all point forces about the K6 origin [N, Nm];
    force_scale: sum of element force magnitudes [N] (moments / L_CHAR) for
    relative residuals; details of the facets: :meth:`Segment.facet_contacts`.
    """

    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    tau_disc: np.ndarray
    stiffness: np.ndarray | None
    J: np.ndarray
    R_J: np.ndarray
    p_J: np.ndarray
    wrench_points: np.ndarray
    ligament_length: np.ndarray
    ligament_strain: np.ndarray
    ligament_force: np.ndarray
    ligament_failed: np.ndarray
    facet_force: np.ndarray  # per facet pair [N]
    force_scale: float = 0.0


class Segment:
    """A C5-C6 segment: parameters + pinocchio model/data + coal facet pairs.

    Built once; the hot path (:meth:`wrench`, :meth:`evaluate`) reuses the
    pinocchio ``data`` and coal shapes. ``facets``: "cylinder" (thesis 2.3.2)
    or "hyperellipsoid" (de Jager, eq. 2.2). ``elements``: which tissues act
    (a subset of "disc", "ligaments", "facets"), e.g. without the disc for the
    virtual tissues around an implant. ``disc=False`` is the shorthand for
    that case: the segment keeps its ligaments and facets (of ``elements``)
    and drops the disc spring-dampers of thesis 2.2.1, so a biofidelic implant
    test's virtual tissues are ligaments and facets only (see
    :mod:`vertebra_model.implants`); kinematics and frames are unchanged.
    """

    def __init__(self, params: SegmentParams | None = None, facets: str = "cylinder",
                 elements: tuple[str, ...] = ELEMENTS, *, disc: bool = True):
        if facets not in FACET_MODELS:
            raise InputError(f"facets={facets!r}: expected one of {', '.join(FACET_MODELS)}")
        unknown = set(elements) - set(ELEMENTS)
        if unknown:
            raise InputError(f"elements {sorted(unknown)}: expected a subset of {ELEMENTS}")
        if not isinstance(disc, (bool, np.bool_)):
            raise InputError(f"disc={disc!r}: expected True or False")
        if not disc:
            elements = tuple(e for e in elements if e != "disc")
        self.params = params if params is not None else load_params()
        self.facet_model = facets
        self.elements = tuple(elements)
        p = self.params
        self.model = build_pinocchio_model(p)
        self.data = self.model.createData()
        self.jid = self.model.njoints - 1
        self.R0 = p.R_K6_K5
        self.p_D0 = p.r_K6_K5 + self.R0 @ p.o_K5
        self.p_J_K5 = -self.R0 @ p.o_K5
        self.lig_names = tuple(g.name for g in p.ligaments)
        self.lig_P_J = np.array([self.R0 @ g.p_K5 + self.p_J_K5 for g in p.ligaments])
        self.lig_P_K6 = np.array([g.p_K6 for g in p.ligaments])
        self.lig_l0 = np.array([g.l0 for g in p.ligaments])
        self.lig_curves = el.LigamentCurves(p.ligaments, p.toe_strain)
        self.facet_pairs = [
            FacetPair(side, facets, b["C5"], b["C6"], self.R0 @ b["C5"].rotation,
                      self.R0 @ b["C5"].centre + self.p_J_K5, self.p_D0,
                      p.contact.blending_C, p.contact.hyperellipsoid_order)
            for side, b in p.facets.items()
        ]
        self._use = {e: (e in self.elements) for e in ELEMENTS}
        # arrays for the compiled assembly, built once (kernels.tissue_forces)
        self._use_arr = np.array([self._use[e] for e in ELEMENTS])
        self._disc_k = el.disc_arrays(p.disc)
        self._lig_par = np.array([p.b_l, 1.0 if p.ligament_damping_convention == "strain_rate" else 0.0,
                                  p.toe_strain])
        c = p.contact
        self._law = np.array([c.k_quadratic, c.u_transition, c.k_linear, c.b_f, c.blending_C])
        n_f, n_l = len(self.facet_pairs), len(self.lig_l0)
        geo = np.array([pair.geo for pair in self.facet_pairs]).reshape(n_f, kernels.GEO_WIDTH)
        # The compiled hot path takes the constants as one flat vector and the scratch as another
        # (kernels.constants, kernels.scratch); the attributes below are views into them.
        self._const = kernels.pack_constants(
            self.R0, self.p_J_K5, self.p_D0, self._use_arr, self._disc_k, self._lig_par, self._law,
            self.lig_P_J, self.lig_P_K6, self.lig_l0, self.lig_curves.eps, self.lig_curves.F, geo,
            [pair.bound5 for pair in self.facet_pairs], [facets == "cylinder"] * n_f)
        (self.R0, self.p_J_K5, self.p_D0, _, self._disc_k, self._lig_par, self._law, self.lig_P_J,
         self.lig_P_K6, self.lig_l0, self.lig_curves.eps, self.lig_curves.F, self._geo, _, _) = \
            kernels.constants(self._const)
        self._work = np.zeros(kernels.scratch_size(n_l, n_f))
        (self._R_J, self._p_J, self._q, rows, self._sep, self._contacts, self._given, self._lig_out,
         self._fac_out) = kernels.scratch(self._work, n_l, n_f)
        self._R5s, self._p5s, self._gaps = rows[:, 0:9].reshape(n_f, 3, 3), rows[:, 9:12], rows[:, 12]
        assert np.shares_memory(self._R5s, self._work)
        # skip coal while the last separation it reported, less the motion since, proves a facet
        # pair apart (kernels._facets_and_bounds); False: ask coal whenever no plane proves it
        self.separation_bounds = True
        # a cylinder rim on the other plate's face without coal (kernels._face_contact); False:
        # coal's GJK and EPA for every pair not proven apart (the reference of the tests)
        self.face_rule = True
        self._no_load = np.zeros(10)
        self._zero6 = np.zeros(6)
        self._fid_K5 = self.model.getFrameId("K5")

    # ------------------------------------------------------------ kinematics
    def load_point_J(self, name: str = "K5") -> np.ndarray:
        """A load point on C5 in frame J [m]: "K5" (origin), "D" (disc centre), "S5" (COG)."""
        if name not in LOAD_POINTS:
            raise InputError(f"load point {name!r}: expected one of {', '.join(LOAD_POINTS)}")
        fid = self.model.getFrameId(name)
        return self.model.frames[fid].placement.translation.copy()

    def load(self, force_N, moment_Nm, point: str = "K5") -> ExternalLoad:
        """An :class:`ExternalLoad` from force [N] and moment [Nm] in K6 axes at ``point``."""
        F, M = np.asarray(force_N, dtype=float), np.asarray(moment_Nm, dtype=float)
        for name, x in (("force", F), ("moment", M)):
            if x.shape != (3,) or not np.all(np.isfinite(x)):
                raise InputError(f"load {name} must be 3 finite numbers, got {x!r}")
        return ExternalLoad(F, M, self.load_point_J(point))

    def q_from_pose(self, R_K6_K5: np.ndarray, p_K6_K5: np.ndarray) -> np.ndarray:
        """Disc joint coordinates of a pose of K5 in K6 (inverse of the joint chain)."""
        R_J = R_K6_K5 @ self.R0.T
        p_J = p_K6_K5 - R_J @ self.p_J_K5
        return np.concatenate([p_J - self.p_D0, bryant_angles(R_J)])

    def pose_from_q(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose (R, p [m]) of K5 in K6 at joint coordinates q, by pinocchio kinematics."""
        pin.forwardKinematics(self.model, self.data, q)
        M = self.data.oMi[self.jid]
        return M.rotation @ self.R0, M.rotation @ self.p_J_K5 + M.translation

    def displacement(self, q: np.ndarray) -> np.ndarray:
        """Motion of K5 from neutral: origin shift in K6 axes [m] and Bryant angles [rad].

        The rotation part R_K6_K5 R0^T is the Bryant rotation of the disc joint,
        so the angles equal q[3:].
        """
        _, p = self.pose_from_q(q)
        return np.concatenate([p - self.params.r_K6_K5, q[3:]])

    # ------------------------------------------------------------ forces
    def evaluate(self, q: np.ndarray, v: np.ndarray | None = None, tangent: bool = False,
                 load: ExternalLoad | None = None) -> Evaluation:
        """Generalized forces on C5 at joint coordinates q [m, rad] and rates v.

        tau = tau_disc(q, v) + J^T w, with w the spatial wrench (about the K6
        origin, K6 axes) of the ligament (eq. 2.1), facet (eqs. 2.4-2.6) and
        external point forces, J pinocchio's WORLD joint Jacobian. With
        ``tangent``, K = -d tau/d q (static part, v = 0 terms) is assembled
        analytically: K = K_disc - J^T D J - G(w), where D = dw/dX for a spatial
        displacement of C5 and G_ij = w . (J_j x J_i) (j < i) is the
        derivative of the world Jacobian of the serial chain. The facet depth
        rate is the normal velocity of coal's witness point (envelope theorem);
        the motion of the force point and direction is exact for both variants.
        """
        q = np.asarray(q, dtype=float)
        v = self._zero6 if v is None else np.asarray(v, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q)    # self.data follows q, as always
        tau, K, w, scale, J = self._forces(q, v, tangent, load)
        return Evaluation(q=q, v=v, tau=tau, tau_disc=self._tau_disc(q, v), stiffness=K if tangent else None,
                          J=J, R_J=self._R_J.copy(), p_J=self._p_J.copy(), wrench_points=w,
                          ligament_length=self._lig_out[:, 0].copy(),
                          ligament_strain=self._lig_out[:, 1].copy(),
                          ligament_force=self._lig_out[:, 2].copy(),
                          ligament_failed=self._lig_out[:, 3] > 0.5,
                          facet_force=self._fac_out[:, kernels.O_F].copy(),
                          force_scale=scale)

    def static_residual(self, q: np.ndarray, load_row: np.ndarray, tangent: bool = True):
        """(tau, K, force scale) at rest at q under a load row (:attr:`ExternalLoad.row`).

        The lean path of the Newton solver: no :class:`Evaluation` is built.
        """
        tau, K, _, scale, _ = self._forces(q, self._zero6, tangent, load_row)
        return tau, K, scale

    def _tau_disc(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        if not self._use["disc"]:
            return np.zeros(6)
        return kernels.disc_force(q, v, self._disc_k[0], self._disc_k[1], self._disc_k[2])[0]

    def _forces(self, q, v, tangent, load, precise=True):
        """Joint pose and facet poses (compiled), coal's contacts where needed, then the compiled
        assembly (kernels.tissue_forces): (tau, K, point-force wrench, force scale, J)."""
        load_row = self._no_load if load is None else (load if isinstance(load, np.ndarray) else load.row)
        left, tau, K, w, scale, J = kernels.assemble_or_coal(q, v, load_row, tangent, self._const, self._work,
                                                             self.separation_bounds, self.face_rule)
        if not left:
            return tau, K, w, scale, J
        self._coal_contacts(left, precise)
        return kernels.assemble(v, load_row, tangent, self._const, self._work)

    def _coal_contacts(self, todo: int, precise: bool) -> None:
        """Fill the contact rows of the facet pairs in the bit mask ``todo`` from coal (and the
        hyperellipsoid refinement): the pairs the compiled kernels left (kernels._resolve: not
        proven apart, no rim on a face). Cylinders: coal's GJK says whether the pair overlaps
        (where apart, its distance bound and the C5 facet's pose are kept for the next bounds),
        its EPA gives the contact. Hyperellipsoids: coal's contact on the hulls, refined."""
        R5s, p5s, contacts, given = self._R5s, self._p5s, self._contacts, self._given
        for k, pair in enumerate(self.facet_pairs):
            if not (todo >> k) & 1:
                continue
            row = contacts[k]
            row[kernels.C_MODE] = kernels.MODE_NONE
            if self.facet_model == "cylinder":
                if not pair.overlaps(R5s[k], p5s[k], precise):
                    self._remember_separation(k, pair.overlap_result, R5s[k], p5s[k])
                elif pair.collide_into(R5s[k], p5s[k], precise, row):
                    row[kernels.C_MODE] = kernels.MODE_CYLINDER
                else:
                    self._remember_separation(k, pair.result, R5s[k], p5s[k])
                continue
            raw = pair.coal_contact(self._R_J, self._p_J, R5s[k], p5s[k], precise)
            g = None if raw is None else pair.refine_hyperellipsoid(raw[4], raw[5], raw[1], 0.0)
            if g is None:
                if raw is None:
                    self._remember_separation(k, pair.result, R5s[k], p5s[k])
                continue
            row[kernels.C_MODE] = kernels.MODE_GIVEN
            row[kernels.C_DEPTH] = g.depth
            row[kernels.C_N:kernels.C_N + 3] = g.normal
            row[kernels.C_W5:kernels.C_W5 + 3] = g.witness_C5
            given[k, 0:3], given[k, 3:6] = g.normal, g.point
            given[k, 6:24], given[k, 24:42] = g.dpoint.ravel(), g.dnormal.ravel()

    def _remember_separation(self, k: int, res, R5: np.ndarray, p5: np.ndarray) -> None:
        """Keep the distance bound coal found for a pair it found apart (its collision result
        ``res``), with the C5 facet's pose."""
        if not res.isCollision() and res.distance_lower_bound > 0.0:
            sep = self._sep[k]
            sep[0] = res.distance_lower_bound
            sep[1:10] = R5.ravel()
            sep[10:13] = p5

    def facet_contacts(self, ev: Evaluation) -> list[tuple[str, ContactGeometry | None, float]]:
        """Full contact geometry (state, point, depth) of each facet at an evaluation."""
        return [(pair.side, pair.contact(ev.R_J, ev.p_J) if ev.facet_force[k] > 0.0 else None,
                 float(ev.facet_force[k])) for k, pair in enumerate(self.facet_pairs)]

    def wrench(self, R_K6_K5: np.ndarray, p_K6_K5: np.ndarray,
               twist: np.ndarray | None = None, precise: bool = False) -> np.ndarray:
        """Wrench the tissues exert on C5 at a relative pose and velocity (HIL hot path).

        R_K6_K5, p_K6_K5 [m]: pose of K5 in K6; twist: [v (K5 origin), omega] in K6
        axes [m/s, rad/s]. Returns [F (N), M (Nm)] about the K5 origin, K6 axes.
        coal answers at 1e-8 m (``precise``: 1e-10 m, as the statics). Raises InputError for a
        non-finite pose or twist, SolverError where the result is not finite (coal failed).
        """
        tw = self._zero6 if twist is None else twist
        status, left, w = kernels.hil_wrench_or_coal(R_K6_K5, p_K6_K5, tw, twist is not None, self._const,
                                                     self._work, self.separation_bounds, self.face_rule)
        if status == 1:
            return w
        if status == 0:
            raise InputError(f"wrench: non-finite pose or twist (p = {p_K6_K5}, twist = {twist})")
        self._coal_contacts(left, precise)
        return kernels.hil_wrench(tw, twist is not None, p_K6_K5, self._const, self._work)

    def warm_up(self) -> None:
        """Call each compiled kernel of the hot paths once: numba compiles or loads a kernel at
        its first call (20-75 ms from its cache, seconds after an edit), which mid-run stalls
        the model past the wrench deadline. The wrench (with and without a twist) and the
        residual with its tangent, apart and in contact, with the rim-on-face rule and through
        coal (the kernels after coal are met only at a contact the rule leaves, which may come
        late in a run). Leaves no state behind (the separations seen are forgotten)."""
        rule = self.face_rule
        try:
            for self.face_rule in (True, False):
                for q in (np.zeros(6), np.array([0.0, 0.0, -3e-4, 0.0, -0.15, 0.0])):
                    R, p = self.pose_from_q(q)
                    self.wrench(R, p, self._zero6)
                    self.wrench(R, p)
                    self.static_residual(q, self._no_load)
        finally:
            self.face_rule = rule
            self._sep[:, 0] = 0.0

    def elastic_energy(self, q: np.ndarray) -> float:
        """Elastic potential of disc springs, ligaments and facets [J] (for gradient checks).

        Exists where each element's force derives from a potential: the disc
        and ligament curves integrate piecewise; the facet law of eq. 2.5
        integrates in u, which makes the hyperellipsoid facets conservative
        (their force acts along the common normal through both witnesses); the
        blended cylinder facets are not (the point moves by eq. 2.6).
        """
        ev = self.evaluate(q)
        E = 0.0
        if self._use["disc"]:
            E += 0.5 * float(el.disc_stiffness(q, self.params.disc) @ (q * q))
        if self._use["ligaments"]:
            E += float(np.sum(self.lig_l0 * _ligament_energy_per_l0(ev.ligament_strain, self.lig_curves)))
        if self._use["facets"]:
            E += sum(el.contact_energy(g.depth, self.params.contact)
                     for _, g, _ in self.facet_contacts(ev) if g)
        return E


def _ligament_energy_per_l0(eps: np.ndarray, curves: el.LigamentCurves) -> np.ndarray:
    """Integral of F_el d(eps) from 0 to eps [N] per ligament (exact for the piecewise curve)."""
    out = np.zeros(len(eps))
    for i, e in enumerate(eps):
        if e <= 0.0:
            continue
        toe = curves.toe
        s0 = curves.F[i][1] / curves.eps[i][1]
        if e <= toe:
            out[i] = s0 * e ** 3 / (6.0 * toe)
            continue
        xs = np.append(curves.eps[i][(curves.eps[i] > toe) & (curves.eps[i] < e)], e)
        xs = np.concatenate([[toe], xs])
        F = np.interp(xs, curves.eps[i], curves.F[i]) - 0.5 * s0 * toe   # plateau past C
        out[i] = s0 * toe ** 2 / 6.0 + np.trapezoid(F, xs)
    return out

"""Forward dynamics of C5 (pinocchio ABA) and dynamic relaxation to rest.

Time histories of the segment under a load, and the check that the quasi-static
Newton result (:mod:`vertebra_model.statics`) is the state the dynamics
relaxes to. The disc joint is a chain of 1-DOF joints, so the configuration
space is R^6 and pinocchio's Lie-group ``integrate`` is the plain sum; it is
called anyway so the integrator stays right if the joint model changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from spinehil.core.errors import SolverError
from vertebra_model.model import ExternalLoad, Segment
from vertebra_model.statics import relative_residual


def forward_dynamics(segment: Segment, q: np.ndarray, v: np.ndarray,
                     load: ExternalLoad | None = None) -> np.ndarray:
    """Joint accelerations of C5 [m/s^2, rad/s^2] under tissue forces and ``load`` (ABA)."""
    tau = segment.evaluate(q, v, load=load).tau
    return pin.aba(segment.model, segment.data, q, v, tau)


@dataclass
class Trajectory:
    t: np.ndarray      # [s]
    q: np.ndarray      # (n, 6) joint coordinates
    v: np.ndarray      # (n, 6) joint rates


def simulate(segment: Segment, load: ExternalLoad, q0: np.ndarray, duration_s: float,
             dt_s: float = 5e-5, v0: np.ndarray | None = None, record_every: int = 20) -> Trajectory:
    """Semi-implicit (symplectic) Euler time history from (q0, v0) under a constant load.

    dt_s = 50 us keeps the stiff facet contact (eq. 2.5, 1.2e6 N/m on 0.23 kg)
    and the disc damping (b_phi = 1.5 Nms/rad on ~2.5e-4 kg m^2) stable.
    """
    q = np.array(q0, dtype=float)
    v = np.zeros(6) if v0 is None else np.array(v0, dtype=float)
    n = int(math.ceil(duration_s / dt_s))
    ts, qs, vs = [0.0], [q.copy()], [v.copy()]
    for k in range(1, n + 1):
        v = v + dt_s * forward_dynamics(segment, q, v, load)
        q = pin.integrate(segment.model, q, v * dt_s)
        if not np.all(np.isfinite(q)):
            raise SolverError(f"simulation diverged at t = {k * dt_s:.4f} s (dt = {dt_s} s)")
        if k % record_every == 0 or k == n:
            ts.append(k * dt_s)
            qs.append(q.copy())
            vs.append(v.copy())
    return Trajectory(np.array(ts), np.array(qs), np.array(vs))


@dataclass
class Relaxation:
    q: np.ndarray
    time_s: float      # simulated time to rest
    steps: int
    residual: float    # relative static residual at rest


def relax(segment: Segment, load: ExternalLoad, q0: np.ndarray, dt_s: float = 5e-5,
          tol: float = 1e-6, v_tol: float = 1e-6, t_max_s: float = 20.0) -> Relaxation:
    """Dynamic relaxation: integrate from rest at q0 until C5 is at rest again.

    At rest means relative static residual below ``tol`` and all joint rates
    below ``v_tol`` [m/s, rad/s]; the physical damping does the relaxing.
    """
    q, v = np.array(q0, dtype=float), np.zeros(6)
    n_max = int(t_max_s / dt_s)
    for k in range(1, n_max + 1):
        ev = segment.evaluate(q, v, load=load)
        v = v + dt_s * pin.aba(segment.model, segment.data, q, v, ev.tau)
        q = pin.integrate(segment.model, q, v * dt_s)
        if k % 50 == 0:
            if not np.all(np.isfinite(q)):
                raise SolverError(f"relaxation diverged at t = {k * dt_s:.4f} s")
            if np.abs(v).max() < v_tol:
                res = relative_residual(segment.evaluate(q, load=load))
                if res < tol:
                    return Relaxation(q, k * dt_s, k, res)
    raise SolverError(f"no rest reached within {t_max_s} s of simulated time")

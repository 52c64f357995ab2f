"""Newton static equilibrium of C5 under an external load (thesis 2.3.3, MoStaticEquilibriumFinder).

Solve r(q) = tau_tissues(q) + J(q)^T w_ext(q) = 0 for the disc deflections q,
with the analytic tangent K = -dr/dq of :meth:`Segment.evaluate` (no finite
differences). Globalised by a backtracking line search on |r|^2 and, when a
full step of load fails, by load stepping (bisection of the load increment),
so it converges through facet contact on/off and ligament slack/taut kinks.
Raises :class:`SolverError` instead of returning a pose it cannot vouch for.
:func:`damped_newton` is the one Newton of the model: the implanted
equilibrium (:mod:`vertebra_model.implants`) calls it with its own residual.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable, NamedTuple

import numpy as np

from spinehil.core.errors import SolverError
from vertebra_model import kernels
from vertebra_model.model import L_CHAR, Evaluation, ExternalLoad, Segment

# The model's range of validity: beyond these deflections of the disc joint the
# load is reported as one the segment cannot carry (Moroney's largest motions
# are below 1 mm and 10 deg).
MAX_TRANSLATION_M = 0.005
MAX_ROTATION_RAD = math.radians(30.0)
RESIDUAL_TOL = 1e-10


_SCALE = np.array([1.0, 1.0, 1.0, L_CHAR, L_CHAR, L_CHAR])


def _scaled(r: np.ndarray) -> np.ndarray:
    """r with its moments over L_CHAR (forces and moments on one scale)."""
    return r / _SCALE


def _merit(r: np.ndarray) -> float:
    """|_scaled(r)|^2 in plain floats (the Newton's merit; a NumPy call per term costs more)."""
    f0, f1, f2, m0, m1, m2 = r.tolist()
    return f0 * f0 + f1 * f1 + f2 * f2 + (m0 * m0 + m1 * m1 + m2 * m2) / (L_CHAR * L_CHAR)


def relative_residual(ev: Evaluation) -> float:
    """|r| relative to the forces in play: sum of element and load magnitudes (N, Nm/L)."""
    return float(np.linalg.norm(_scaled(ev.tau)) / max(ev.force_scale, 1e-12))


@dataclass
class Equilibrium:
    """A converged static equilibrium: q, iterations and residual; its evaluation on demand."""

    segment: Segment
    q: np.ndarray
    load: ExternalLoad
    iterations: int
    load_steps: int
    residual: float          # relative, see relative_residual
    residual_abs: np.ndarray  # r [N x3, Nm x3]

    @cached_property
    def evaluation(self) -> Evaluation:
        """Element forces, tangent and kinematics at the equilibrium."""
        return self.segment.evaluate(self.q, tangent=True, load=self.load)


def out_of_range(q: np.ndarray) -> str | None:
    """Why the joint coordinates q [m, rad] lie outside the model's range
    (:data:`MAX_TRANSLATION_M`, :data:`MAX_ROTATION_RAD`), or None if inside."""
    if not np.all(np.isfinite(q)):
        return "a non-finite pose"
    t, a = np.abs(q[:3]).max(), np.abs(q[3:]).max()
    if t > MAX_TRANSLATION_M or a > MAX_ROTATION_RAD:
        return (f"{t * 1e3:.2f} mm, {math.degrees(a):.1f} deg (range |translation| <= "
                f"{MAX_TRANSLATION_M * 1e3:.0f} mm, |rotation| <= {math.degrees(MAX_ROTATION_RAD):.0f} deg)")
    return None


def _check_range(q: np.ndarray, load: ExternalLoad) -> None:
    """Raise :class:`SolverError` if q is outside the model's range (the load cannot be carried)."""
    x0, x1, x2, a0, a1, a2 = q.tolist()
    if (max(abs(x0), abs(x1), abs(x2)) <= MAX_TRANSLATION_M
            and max(abs(a0), abs(a1), abs(a2)) <= MAX_ROTATION_RAD):
        return                             # inside (NaN compares False: the checks below)
    if not np.all(np.isfinite(q)):
        raise SolverError(f"solver produced a non-finite pose for load F={load.force} N, M={load.moment} Nm")
    why = out_of_range(q)
    if why is not None:
        raise SolverError(
            f"load F={np.round(load.force, 3).tolist()} N, M={np.round(load.moment, 4).tolist()} Nm "
            f"cannot be carried within the model's range: the iterate reached {why}")


class NewtonResult(NamedTuple):
    """The end of a :func:`damped_newton` run."""

    q: np.ndarray            # the last accepted iterate [m, rad]
    iterations: int
    converged: bool
    residual: np.ndarray     # r at q [N x3, Nm x3]
    relative: float          # |r| (moments over L_CHAR) / the force scale at q
    extra: Any               # what the residual function returned beside r, K and the scale, at q
    why: str | None          # why a step failed on the model's range (range_check's answer), else None


# Armijo backtracking: accept a step that lowers |r|^2 by 1e-4 alpha of itself; the
# step is halved down to 1/64 of the Newton step (shortened to its bound), then taken whatever
# it gives.
ARMIJO = 1e-4
MIN_STEP = 1.0 / 64
# [N] (moments over L_CHAR) a stalled iteration whose residual is below this has converged: coal
# resolves a contact's depth to ~1e-10 m, so a just-touching facet's force is uncertain by about
# a millinewton (a sampled specimen's facets carried 3.4e-4 N each 0.3 um either side of a pose
# where coal found them apart, and Newton cycled between the two; docs/vertebra_model.md).
# Tried only where the tight test (tol x the force scale) cannot be met.
STALL_FLOOR_N = 5e-3
# The intact segment's longest Newton step [m per translation, rad per rotation]: a longer one
# is shortened to it before the backtracking. The neutral zone is soft, so the first step from
# neutral overshoots deep into the facets (to -9.1 deg against -3.7 at the extension
# equilibrium) and is halved four times there; over 34 loads (docs/vertebra_model.md, "The
# Newton step's bound") this cut the residual evaluations by 16 % with the default set and
# added 4 % with the thesis set. Not for the implanted solve: against the ball and socket's
# 10 kN/mm lining a bounded step stalled.
MAX_STEP = (5e-4, 5e-4, 5e-4, 0.03, 0.03, 0.03)


def damped_newton(residual: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, float, Any]],
                  q0: np.ndarray, tol: float = RESIDUAL_TOL, max_iter: int = 40,
                  range_check: Callable[[np.ndarray], str | None] | None = None,
                  max_step: tuple[float, ...] | None = None) -> NewtonResult:
    """Damped Newton-Raphson for r(q) = 0 (thesis 2.3.3), the one solver of the statics.

    ``residual(q)`` -> (r [N x3, Nm x3], K = -dr/dq, force scale [N], extra):
    the residual, its tangent, the magnitude of the forces in play and any
    state that goes with q (returned with the accepted iterate). The step
    dq = K^-1 r, shortened to ``max_step`` [m x3, rad x3] where given, is damped
    by Armijo backtracking on |r|^2 with the moments scaled by L_CHAR; converged when that norm is below ``tol`` x the force
    scale. ``range_check(q)``: None if the trial iterate q may be evaluated,
    else why not (a trial outside is halved; below 1/64 of the step the run
    fails with that reason); it may also raise. Stops on a singular K or
    after ``max_iter`` steps (not converged), unless the best iterate's norm is below
    :data:`STALL_FLOOR_N`: then that iterate is the converged one.
    """
    q = np.asarray(q0, dtype=float).copy()
    r, K, scale, extra = residual(q)
    merit = _merit(r)
    converged, it = False, 0
    best = (merit, q, r, scale, extra)
    for it in range(max_iter + 1):
        if math.sqrt(merit) < tol * max(scale, 1e-12):
            converged = True
            break
        if it == max_iter:
            break
        dq, regular = kernels.solve(K, r)          # compiled: numpy's call costs more than a 6x6 solve
        if not regular:
            break
        over = 0.0 if max_step is None else max(abs(d) / m for d, m in zip(dq.tolist(), max_step))
        alpha = alpha_newton = 1.0 if over <= 1.0 else 1.0 / over      # shortened to max_step
        while True:
            q_try = q + alpha * dq
            why = None if range_check is None else range_check(q_try)
            if why is not None:
                if alpha < MIN_STEP * alpha_newton:
                    return NewtonResult(q, it, False, r, math.sqrt(merit) / max(scale, 1e-12), extra, why)
                alpha *= 0.5
                continue
            r_t, K_t, scale_t, extra_t = residual(q_try)
            merit_t = _merit(r_t)
            if merit_t <= (1.0 - ARMIJO * alpha) * merit or alpha < MIN_STEP * alpha_newton:
                break
            alpha *= 0.5
        q, r, K, scale, merit, extra = q_try, r_t, K_t, scale_t, merit_t, extra_t
        if merit < best[0]:
            best = (merit, q, r, scale, extra)
    if not converged and math.sqrt(best[0]) < STALL_FLOOR_N:
        merit, q, r, scale, extra = best       # stalled on the contacts' precision floor
        converged = True
    return NewtonResult(q, it, converged, r, math.sqrt(merit) / max(scale, 1e-12), extra, None)


def newton(segment: Segment, load: ExternalLoad, q0: np.ndarray, tol: float = RESIDUAL_TOL,
           max_iter: int = 40) -> tuple[np.ndarray, int, bool, np.ndarray, float]:
    """:func:`damped_newton` on the segment's static residual under ``load`` from q0 [m, rad];
    an iterate outside the model's range raises :class:`SolverError`.

    Returns (q, iterations, converged, residual r [N, Nm], relative residual).
    """
    row = load.row

    def residual(q):
        return (*segment.static_residual(q, row), None)

    def range_check(q):
        _check_range(q, load)
        return None

    res = damped_newton(residual, q0, tol, max_iter, range_check, MAX_STEP)
    return res.q, res.iterations, res.converged, res.residual, res.relative


def solve_equilibrium(segment: Segment, load: ExternalLoad, q0: np.ndarray | None = None,
                      tol: float = RESIDUAL_TOL, max_load_steps: int = 64) -> Equilibrium:
    """Static equilibrium of C5 under ``load``, from the pose q0 (default: neutral).

    Tries the whole load at once; if Newton fails it applies the load in
    increments, halving a failed increment, up to ``max_load_steps`` steps.
    """
    for name, x in (("force", load.force), ("moment", load.moment)):
        if not all(map(math.isfinite, x.tolist())):
            raise SolverError(f"load {name} {x} is not finite")
    q = np.zeros(6) if q0 is None else np.asarray(q0, dtype=float).copy()
    q_start = q.copy()
    # the load the start pose is in equilibrium with is unknown: step from 0 to 1
    lam, step, total_it, steps = 0.0, 1.0, 0, 0
    q_lam = q
    while lam < 1.0:
        target = min(1.0, lam + step)
        q_new, it, ok, r, rel = newton(segment, load.scaled(target), q_lam, tol)
        total_it += it
        steps += 1
        if ok:
            lam, q_lam = target, q_new
            step *= 2.0
        else:
            step *= 0.5
        if steps > max_load_steps or step < 1e-6:
            raise SolverError(
                f"equilibrium not found for F={load.force.tolist()} N, M={load.moment.tolist()} Nm "
                f"from q0={q_start.tolist()}: stuck at {lam:.3g} of the load after {steps} load "
                f"steps, relative residual {rel:.2e}")
    return Equilibrium(segment=segment, q=q_lam, load=load, iterations=total_it, load_steps=steps,
                       residual=rel, residual_abs=r.copy())


def load_curve(segment: Segment, base: ExternalLoad, increment: ExternalLoad, n_steps: int = 10,
               q0: np.ndarray | None = None) -> list[Equilibrium]:
    """Load-displacement curve by continuation: equilibria at base + (k/n) increment, k = 0..n."""
    out = [solve_equilibrium(segment, base, q0)]
    for k in range(1, n_steps + 1):
        out.append(solve_equilibrium(segment, base.plus(increment.scaled(k / n_steps)), out[-1].q))
    return out

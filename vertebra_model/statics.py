"""Newton static equilibrium of C5 under an external load (thesis 2.3.3, MoStaticEquilibriumFinder).

Solve r(q) = tau_tissues(q) + J(q)^T w_ext(q) = 0 for the disc deflections q,
with the analytic tangent K = -dr/dq of :meth:`Segment.evaluate` (no finite
differences). Globalised by a backtracking line search on |r|^2 and, when a
full step of load fails, by load stepping (bisection of the load increment),
so it converges through facet contact on/off and ligament slack/taut kinks.
Raises :class:`SolverError` instead of returning a pose it cannot vouch for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from spinehil.errors import SolverError
from vertebra_model.model import L_CHAR, Evaluation, ExternalLoad, Segment

# The model's range of validity: beyond these deflections of the disc joint the
# load is reported as one the segment cannot carry (Moroney's largest motions
# are below 1 mm and 10 deg).
MAX_TRANSLATION_M = 0.005
MAX_ROTATION_RAD = math.radians(30.0)
RESIDUAL_TOL = 1e-10


def _scaled(r: np.ndarray) -> np.ndarray:
    return np.concatenate([r[:3], r[3:] / L_CHAR])


def relative_residual(ev: Evaluation) -> float:
    """|r| relative to the forces in play: sum of element and load magnitudes (N, Nm/L)."""
    return float(np.linalg.norm(_scaled(ev.tau)) / max(ev.force_scale, 1e-12))


@dataclass
class Equilibrium:
    """A converged static equilibrium: q, its evaluation, iterations and residual."""

    q: np.ndarray
    evaluation: Evaluation
    load: ExternalLoad
    iterations: int
    load_steps: int
    residual: float          # relative, see relative_residual
    residual_abs: np.ndarray  # r [N x3, Nm x3]


def _check_range(q: np.ndarray, load: ExternalLoad) -> None:
    if not np.all(np.isfinite(q)):
        raise SolverError(f"solver produced a non-finite pose for load F={load.force} N, M={load.moment} Nm")
    t, a = np.abs(q[:3]).max(), np.abs(q[3:]).max()
    if t > MAX_TRANSLATION_M or a > MAX_ROTATION_RAD:
        raise SolverError(
            f"load F={np.round(load.force, 3).tolist()} N, M={np.round(load.moment, 4).tolist()} Nm "
            f"cannot be carried within the model's range (|translation| <= "
            f"{MAX_TRANSLATION_M * 1e3:.0f} mm, |rotation| <= {math.degrees(MAX_ROTATION_RAD):.0f} deg): "
            f"the iterate reached {t * 1e3:.2f} mm, {math.degrees(a):.1f} deg")


def newton(segment: Segment, load: ExternalLoad, q0: np.ndarray, tol: float = RESIDUAL_TOL,
           max_iter: int = 40) -> tuple[np.ndarray, Evaluation, int, bool]:
    """Damped Newton-Raphson from q0; returns (q, evaluation, iterations, converged)."""
    q = q0.copy()
    ev = segment.evaluate(q, tangent=True, load=load)
    for it in range(max_iter + 1):
        r = ev.tau
        rel = relative_residual(ev)
        if rel < tol:
            return q, ev, it, True
        if it == max_iter:
            break
        try:
            dq = np.linalg.solve(ev.stiffness, r)
        except np.linalg.LinAlgError:
            return q, ev, it, False
        merit = float(_scaled(r) @ _scaled(r))
        alpha = 1.0
        while True:
            q_try = q + alpha * dq
            _check_range(q_try, load)
            ev_try = segment.evaluate(q_try, tangent=True, load=load)
            s = _scaled(ev_try.tau)
            if s @ s <= (1.0 - 1e-4 * alpha) * merit or alpha < 1.0 / 64:
                break
            alpha *= 0.5
        q, ev = q_try, ev_try
    return q, ev, max_iter, False


def solve_equilibrium(segment: Segment, load: ExternalLoad, q0: np.ndarray | None = None,
                      tol: float = RESIDUAL_TOL, max_load_steps: int = 64) -> Equilibrium:
    """Static equilibrium of C5 under ``load``, from the pose q0 (default: neutral).

    Tries the whole load at once; if Newton fails it applies the load in
    increments, halving a failed increment, up to ``max_load_steps`` steps.
    """
    for name, x in (("force", load.force), ("moment", load.moment)):
        if not np.all(np.isfinite(x)):
            raise SolverError(f"load {name} {x} is not finite")
    q = np.zeros(6) if q0 is None else np.asarray(q0, dtype=float).copy()
    q_start = q.copy()
    # the load the start pose is in equilibrium with is unknown: step from 0 to 1
    lam, step, total_it, steps = 0.0, 1.0, 0, 0
    q_lam = q
    while lam < 1.0:
        target = min(1.0, lam + step)
        q_new, ev, it, ok = newton(segment, load.scaled(target), q_lam, tol)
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
                f"steps, relative residual {relative_residual(ev):.2e}")
    return Equilibrium(q=q_lam, evaluation=ev, load=load, iterations=total_it, load_steps=steps,
                       residual=relative_residual(ev), residual_abs=ev.tau.copy())


def load_curve(segment: Segment, base: ExternalLoad, increment: ExternalLoad, n_steps: int = 10,
               q0: np.ndarray | None = None) -> list[Equilibrium]:
    """Load-displacement curve by continuation: equilibria at base + (k/n) increment, k = 0..n."""
    out = [solve_equilibrium(segment, base, q0)]
    for k in range(1, n_steps + 1):
        out.append(solve_equilibrium(segment, base.plus(increment.scaled(k / n_steps)), out[-1].q))
    return out

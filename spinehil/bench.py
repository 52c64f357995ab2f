"""Benchmarks (``spinehil bench ...``): medians and p99 on this machine, never in unit tests."""

from __future__ import annotations

import os
import platform
import resource
import time
from typing import Any, Callable

import numpy as np


def _timeit(fn: Callable[[], Any], n: int, warmup: int = 20) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t = clock()
        fn()
        out[i] = clock() - t
    return out


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()}


def bench_model(n_wrench: int = 5000, n_equilibrium: int = 50, n_relax: int = 3) -> dict[str, Any]:
    """The C5-C6 model's hot path and solvers (issue: vertebra model, performance).

    - wrench(pose, twist) at a flexed, moving pose with facet contact;
    - Newton equilibrium from neutral for flexion 1.8 Nm with 49 N preload;
    - the same equilibrium by dynamic relaxation (forward dynamics from rest).
    """
    from vertebra_model.dynamics import relax
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium

    seg = Segment()
    load = seg.load([0.0, 0.0, -49.0], [0.0, 1.8, 0.0])
    eq = solve_equilibrium(seg, load)
    # a pose half way to the flexion equilibrium, moving: facets in contact
    R, p = seg.pose_from_q(0.5 * eq.q)
    twist = np.array([1e-3, 0.0, -2e-4, 0.0, 0.05, 0.0])
    t_wrench = _timeit(lambda: seg.wrench(R, p, twist), n_wrench)
    t_eq = _timeit(lambda: solve_equilibrium(seg, load), n_equilibrium, warmup=3)
    relaxations = []
    t_relax = []
    for _ in range(n_relax):
        t = time.perf_counter()
        relaxations.append(relax(seg, load, np.zeros(6)))
        t_relax.append(time.perf_counter() - t)
    rel = relaxations[-1]
    eq_ms = float(np.median(t_eq) * 1e3)
    relax_ms = float(np.median(t_relax) * 1e3)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "wrench_us_median": float(np.median(t_wrench) * 1e6),
        "wrench_us_p99": float(np.percentile(t_wrench, 99) * 1e6),
        "wrench_calls": n_wrench,
        "equilibrium_ms_median": eq_ms,
        "equilibrium_ms_p99": float(np.percentile(t_eq, 99) * 1e3),
        "equilibrium_iterations": int(eq.iterations),
        "equilibrium_load_steps": int(eq.load_steps),
        "equilibrium_residual": float(eq.residual),
        "relaxation_ms_median": relax_ms,
        "relaxation_simulated_s": float(rel.time_s),
        "relaxation_steps": int(rel.steps),
        "relaxation_pose_difference_max": float(np.abs(rel.q - eq.q).max()),
        "speedup_vs_relaxation": relax_ms / eq_ms,
        "peak_memory_MiB": peak_kib / 1024.0,
        "targets": {"wrench_us_median": 25.0, "equilibrium_ms_median": 0.5},
        "machine": machine(),
    }


def bench_platform(n: int = 20000) -> dict[str, Any]:
    """Platform kinetostatics per control cycle (issue: Stewart platform, performance).

    - IK + J_EE + Q = J^T w at a pose inside the target workspace;
    - forward kinematics from the previous cycle's pose (warm start) after a
      motion of 0.1 mm and 0.1 deg, as the controller does every cycle.
    """
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.geometry import load_platform

    g = load_platform()
    R, p = ks.pose_matrix(np.array([1e-3, -5e-4, 5e-4, 0.1, -0.08, 0.06]))
    p = p + g.p_EE0
    w = np.array([20.0, -20.0, -49.0, 1.8, 0.5, -0.3])
    t_ik = _timeit(lambda: ks.leg_forces(g, R, p, w), n)
    R2, p2 = ks.pose_matrix(np.array([1.1e-3, -4e-4, 6e-4, 0.1 + 1.7e-3, -0.08 - 1.7e-3, 0.06]))
    p2 = p2 + g.p_EE0
    rho2 = ks.inverse_kinematics(g, R2, p2)
    iters = []

    def fk():
        iters.append(ks.forward_kinematics(g, rho2, R, p)[2])

    t_fk = _timeit(fk, max(1000, n // 4))
    Rf, pf, _ = ks.forward_kinematics(g, rho2, R, p)
    return {
        "ik_jacobian_us_median": float(np.median(t_ik) * 1e6),
        "ik_jacobian_us_p99": float(np.percentile(t_ik, 99) * 1e6),
        "fk_us_median": float(np.median(t_fk) * 1e6),
        "fk_us_p99": float(np.percentile(t_fk, 99) * 1e6),
        "fk_iterations": int(np.median(iters)),
        "fk_error_m": float(np.abs(pf - p2).max()),
        "targets": {"ik_jacobian_us_median": 20.0, "fk_us_median": 100.0},
        "layout": g.layout,
        "machine": machine(),
    }


def bench_control(models_by_actuator: list, names: list[str] | None = None, short: bool = False,
                  effects_spec: str = "all", seed: int = 0, plot_dir: str | None = None,
                  progress: bool = True) -> dict[str, Any]:
    """Every force-control scenario for both controllers on the truth plant (issue 4).

    models_by_actuator: the six identified ActuatorModels (actuator 1 drives the
    test-bed scenarios). Returns {"scenarios": {NAME: {"thesis": M, "improved": M}}, ...}
    with M from :func:`platform_ctrl.scenarios.metrics`, plus the thesis's own
    figures and the wall time of each run.
    """
    from platform_ctrl.plant import Effects
    from platform_ctrl.scenarios import metrics, run_scenario, scenarios

    effects = Effects.parse(effects_spec)
    allsc = scenarios(short)
    names = list(allsc) if names is None else names
    out: dict[str, Any] = {"machine": machine(), "effects": effects_spec, "seed": seed, "short": short,
                           "scenarios": {}, "thesis_figures": {}, "wall_s": {}}
    runs = {}
    for name in names:
        scn = allsc[name]
        mods = models_by_actuator[:1] if scn.rig == "actuator" else models_by_actuator
        out["scenarios"][name] = {}
        out["thesis_figures"][name] = scn.thesis_figures
        for ctrl in ("thesis", "improved"):
            t0 = time.perf_counter()
            run = run_scenario(scn, ctrl, mods, effects, seed=seed, progress=progress)
            out["scenarios"][name][ctrl] = metrics(scn, run, effects, seed)
            out["wall_s"][f"{name}/{ctrl}"] = time.perf_counter() - t0
            runs[(name, ctrl)] = run
        if plot_dir:
            from platform_ctrl.scenarios import plot_runs
            plot_runs(scn, runs[(name, "thesis")], runs[(name, "improved")], plot_dir)
    return out


def bench_stability(names: list[str] | None = None, scales=(1.0, 2.0, 4.0), progress: bool = True,
                    modes=("virtual", "implant", "wrench")) -> dict:
    """Each protocol of ``modes`` in lockstep (every plant effect on) with the stiffness
    the force loop works against scaled: in virtual and implant mode the virtual
    coupling's K_c (an implant protocol with the implant its file names; the rendered
    damper, sized for the series stiffness, scales with it), in wrench mode the
    specimen's K, its damper as it is (the shaft or spring the file names; thesis
    chapter 6: the environment's stiffness inside the force loop). Stable if the
    whole protocol runs without a safe state. The margin is the largest scale that
    stays stable (gain margin >= it and < the next scale)."""
    import sys

    from platform_ctrl.plant import LinearSpecimen
    from spinehil.hil.assembly import build
    from spinehil.hil.coupling import ARTICULATING_COUPLING_NM_PER_RAD, COUPLING_STIFFNESS
    from spinehil.hil.lockstep import Lockstep
    from spinehil.hil.protocol import available_protocols, load_protocol
    from spinehil.hil.specimens import specimen_of

    from spinehil.core.errors import InputError
    from spinehil.hil.messages import MODES
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise InputError(f"bench stability: mode(s) {', '.join(map(repr, bad))}: expected {', '.join(MODES)}")
    if names is None:
        names = [n for n in available_protocols() if load_protocol(n).mode in modes]
    out: dict[str, Any] = {"machine": machine(), "coupling_N_per_m_Nm_per_rad": COUPLING_STIFFNESS.tolist(),
                           "articulating_coupling_Nm_per_rad": ARTICULATING_COUPLING_NM_PER_RAD,
                           "protocols": {}}
    for name in names:
        rows = []
        for sc in scales:
            proto = load_protocol(name)
            if proto.mode == "wrench":
                spec = specimen_of(proto)
                ls = Lockstep(build(proto.mode, proto, specimen=LinearSpecimen(spec.K * sc, spec.D, spec.name)))
            else:
                ls = Lockstep(build(proto.mode, proto))
                ls.model.coupling.K_c = ls.model.coupling.K_c * sc
            ls.sup.arm()
            ls.sup.start(0.0)
            t0 = time.perf_counter()
            n = int(round((proto.duration + 0.5) / ls.dt))
            for _ in range(n):
                ls.tick()
                if ls.ctrl.guard.reason:
                    break
            stable = ls.ctrl.guard.reason is None
            rows.append({"scale": sc, "stable": stable, "ran_s": ls.now, "reason": ls.ctrl.guard.reason,
                         "wall_s": time.perf_counter() - t0})
            if progress:
                print(f"  {name} x{sc:g}: {'stable' if stable else 'UNSTABLE at %.2f s' % ls.now}",
                      file=sys.stderr, flush=True)
            if not stable:
                break
        ok = [r["scale"] for r in rows if r["stable"]]
        out["protocols"][name] = {"mode": proto.mode, "scaled": "specimen K" if proto.mode == "wrench" else "K_c",
                                  "runs": rows, "margin": max(ok) if ok else 0.0,
                                  "stable_at_default": bool(rows and rows[0]["stable"])}
    return out


def timer_floor(seconds: float, period: float = 1e-3) -> dict[str, Any]:
    """What this machine gives a bare 1 kHz loop: sleep to each absolute period end for
    ``seconds`` and report the gaps between wake-ups (p50, p99, max [ms]) and the
    fraction over 2 ms, the same count ``bench loop`` makes of the control periods.
    Run beside a HIL run it says how much of the loop's misses the machine itself
    causes (a descheduled virtual CPU stalls every process alike)."""
    n = max(2, int(round(seconds / period)))
    gaps = np.empty(n)
    clock = time.perf_counter
    nxt = prev = clock()
    for i in range(n):
        nxt += period
        rest = nxt - clock()
        if rest > 0:
            time.sleep(rest)
        t = clock()
        gaps[i] = t - prev
        prev = t
    g = gaps[1:] * 1e3
    return {"seconds": seconds, "gap_ms_p50": float(np.median(g)), "gap_ms_p99": float(np.percentile(g, 99)),
            "gap_ms_max": float(g.max()), "miss_fraction": float(np.mean(g > 2.0)),
            "gaps_over_10ms": int(np.sum(g > 10.0))}


if __name__ == "__main__":          # python -m spinehil.bench floor SECONDS: the timer floor as JSON
    import json
    import sys
    if len(sys.argv) != 3 or sys.argv[1] != "floor":
        sys.exit("usage: python -m spinehil.bench floor SECONDS")
    print(json.dumps(timer_floor(float(sys.argv[2]))))

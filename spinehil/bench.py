"""Benchmarks (``spinehil bench ...``): medians and p99 on this machine, never in unit tests."""

from __future__ import annotations

import os
import platform
import resource
import time
from typing import Any, Callable

import numpy as np

from spinehil.core.progress import say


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


# The code the model's speed-up is measured against: the landed commit before the work on speed.
MODEL_BASELINE_COMMIT = "7fea006"

# Runs in a subprocess inside a worktree of MODEL_BASELINE_COMMIT: the old Segment on the same
# parameter file and poses, timed on request (one JSON command a line on stdin, one answer a line
# on stdout), so the two codes take turns on the same machine.
_BASELINE_CHILD = r'''
import json, sys, time
root, params_file, poses_file = sys.argv[1:4]
sys.path.insert(0, root)
import numpy as np
import vertebra_model
if not vertebra_model.__file__.startswith(root):
    raise SystemExit(f"imported {vertebra_model.__file__}, not the worktree's")
from vertebra_model.model import Segment
from vertebra_model.parameters import load_params
from vertebra_model.statics import solve_equilibrium
seg = Segment(load_params(params_file))
d = np.load(poses_file)
R, p, tw, loads = d["R"], d["p"], d["twist"], d["loads"]
clock = time.perf_counter
def wrench_times():
    out = np.empty(len(R))
    for i in range(len(R)):
        t = clock(); seg.wrench(R[i], p[i], tw[i]); out[i] = clock() - t
    return out.tolist()
def equilibrium_times(k, n):
    load = seg.load(loads[k, :3], loads[k, 3:])
    out = []
    for _ in range(n):
        t = clock(); solve_equilibrium(seg, load); out.append(clock() - t)
    return out
t0 = clock()
values = [seg.wrench(R[i], p[i], tw[i]).tolist() for i in range(len(R))]
eqs = [solve_equilibrium(seg, seg.load(L[:3], L[3:])).q.tolist() for L in loads]
print(json.dumps({"values": values, "equilibria": eqs, "warmup_s": clock() - t0}), flush=True)
for line in sys.stdin:
    cmd = json.loads(line)
    if cmd["do"] == "wrench":
        print(json.dumps(wrench_times()), flush=True)
    else:
        print(json.dumps(equilibrium_times(cmd["load"], cmd["n"])), flush=True)
'''


class _Baseline:
    """The old code in a subprocess (see _BASELINE_CHILD); ``why`` says why there is none."""

    def __init__(self, commit: str, params_file: str, poses: dict[str, np.ndarray]):
        import json
        import subprocess
        import sys
        import tempfile
        self.why: str | None = None
        self.proc = None
        self.tmp = tempfile.mkdtemp(prefix="spinehil-bench-")
        self.tree = os.path.join(self.tmp, commit)
        self.repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        self._json = json
        try:
            r = subprocess.run(["git", "-C", self.repo, "worktree", "add", "--detach", self.tree, commit],
                               capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as e:
            self.why = f"git unavailable ({e})"
            return
        if r.returncode != 0:
            msg = (r.stderr or r.stdout).strip().splitlines()
            self.why = f"no worktree of {commit}: {msg[-1] if msg else f'git exit {r.returncode}'}"
            return
        np.savez(os.path.join(self.tmp, "poses.npz"), **poses)
        self.err_path = os.path.join(self.tmp, "stderr.txt")
        with open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", _BASELINE_CHILD, self.tree, params_file,
                                          os.path.join(self.tmp, "poses.npz")], cwd=self.tree, text=True,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)
        self.first = self._read()

    def _read(self):
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(timeout=60)
            with open(self.err_path) as f:
                err = f.read().strip().splitlines()
            self.why = f"the old code failed: {err[-1] if err else 'no answer'}"
            self.close()
            return None
        return self._json.loads(line)

    def ask(self, **cmd):
        if self.proc is None:
            return None
        self.proc.stdin.write(self._json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        import shutil
        import subprocess
        if self.proc is not None:
            self.proc.stdin.close()
            self.proc.wait(timeout=60)
            self.proc = None
        if os.path.isdir(self.tree):
            subprocess.run(["git", "-C", self.repo, "worktree", "remove", "--force", self.tree],
                           capture_output=True, timeout=120)
        shutil.rmtree(self.tmp, ignore_errors=True)


def _cycle_poses(seg, q_a: np.ndarray, q_b: np.ndarray, n: int, period_s: float = 1.0):
    """One cosine cycle q_a -> q_b -> q_a of n samples over period_s [s]: poses (R, p) of K5 in
    K6 and twists [v_K5, omega] (K6 axes) = J_K5 qdot, the HIL's 1 kHz input in motion."""
    from vertebra_model import kernels
    s = np.arange(n) / n * 2.0 * np.pi
    R, p, tw = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 6))
    for i in range(n):
        q = q_a + (q_b - q_a) * 0.5 * (1.0 - np.cos(s[i]))
        qdot = (q_b - q_a) * 0.5 * np.sin(s[i]) * 2.0 * np.pi / period_s
        R[i], p[i] = seg.pose_from_q(q)
        tw[i] = kernels.point_jacobian(kernels.joint_jacobian(q, seg.p_D0), p[i]) @ qdot
    return R, p, tw


def _stats_us(t: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(t) * 1e6), "p99": float(np.percentile(t, 99) * 1e6)}


def bench_model(n_wrench: int = 5000, n_equilibrium: int = 50, n_relax: int = 3,
                baseline: str | None = MODEL_BASELINE_COMMIT, rounds: int = 10) -> dict[str, Any]:
    """The C5-C6 model's hot path and solvers (issue: vertebra model, performance).

    - wrench(pose, twist) along a flexion-extension cycle at 1 kHz between the equilibria of
      +-1.8 Nm with 49 N preload (facets apart, touching, in contact), in HIL order; the
      medians of all calls and of the calls where both facet pairs are in contact;
    - Newton equilibrium from neutral for flexion and extension 1.8 Nm with 49 N preload;
    - the flexion equilibrium by dynamic relaxation (forward dynamics from rest);
    - with ``baseline`` (a commit), the same wrench cycle and equilibria by that commit's code
      in a git worktree and a subprocess, taking turns with this code (``rounds`` turns), so the
      speed-up holds on any machine; its wrench must agree with this code's. No git or no such
      commit: no speed-up, and ``baseline.why`` says why.
    """
    from vertebra_model.dynamics import relax
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium

    seg = Segment()
    loads = np.array([[0.0, 0.0, -49.0, 0.0, 1.8, 0.0], [0.0, 0.0, -49.0, 0.0, -1.8, 0.0]])
    eqs = [solve_equilibrium(seg, seg.load(L[:3], L[3:])) for L in loads]
    n_cycle = 1000
    R, p, tw = _cycle_poses(seg, eqs[1].q, eqs[0].q, n_cycle)
    values = np.array([seg.wrench(R[i], p[i], tw[i]) for i in range(n_cycle)])
    in_contact = np.empty(n_cycle, dtype=int)
    for i in range(n_cycle):
        seg.wrench(R[i], p[i], tw[i])
        in_contact[i] = int(np.sum(seg._fac_out[:, 0] > 0.0))
    base = None
    if baseline:
        say(f"bench model: the baseline {baseline} in a worktree (its kernels compile first)")
        base = _Baseline(baseline, seg.params.path, {"R": R, "p": p, "twist": tw, "loads": loads})
    clock = time.perf_counter

    def wrench_cycle():
        out = np.empty(n_cycle)
        for i in range(n_cycle):
            t = clock()
            seg.wrench(R[i], p[i], tw[i])
            out[i] = clock() - t
        return out

    def equilibria(k, n):
        load = seg.load(loads[k, :3], loads[k, 3:])
        out = np.empty(n)
        for j in range(n):
            t = clock()
            solve_equilibrium(seg, load)
            out[j] = clock() - t
        return out

    wrench_cycle()
    n_rounds = max(rounds, -(-n_wrench // n_cycle))
    t_new, t_old = [], []
    eq_new, eq_old = [[], []], [[], []]
    n_eq = max(1, n_equilibrium // rounds)
    for r in range(n_rounds):
        t_new.append(wrench_cycle())
        if base is not None and base.proc is not None:
            t_old.append(np.array(base.ask(do="wrench") or []))
        if r < rounds:
            for k in range(len(loads)):
                eq_new[k].append(equilibria(k, n_eq))
                if base is not None and base.proc is not None:
                    eq_old[k].append(np.array(base.ask(do="equilibrium", load=k, n=n_eq) or []))
    t_new_a = np.concatenate(t_new)
    contact_mask = np.tile(in_contact == len(seg.facet_pairs), n_rounds)
    eq_ms = [np.concatenate(e) * 1e3 for e in eq_new]
    relaxations, t_relax = [], []
    for _ in range(n_relax):
        t = clock()
        relaxations.append(relax(seg, seg.load(loads[0, :3], loads[0, 3:]), np.zeros(6)))
        t_relax.append(clock() - t)
    rel = relaxations[-1]
    relax_ms = float(np.median(t_relax) * 1e3)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    w_all, w_contact = _stats_us(t_new_a), _stats_us(t_new_a[contact_mask]) if contact_mask.any() else None
    out: dict[str, Any] = {
        "wrench_us_median": w_all["median"], "wrench_us_p99": w_all["p99"], "wrench_calls": int(t_new_a.size),
        "wrench_contact_us_median": w_contact["median"] if w_contact else None,
        "wrench_contact_us_p99": w_contact["p99"] if w_contact else None,
        "cycle_poses": n_cycle, "cycle_facet_pairs_in_contact": {str(k): int(np.sum(in_contact == k))
                                                                for k in range(len(seg.facet_pairs) + 1)},
        "equilibrium_ms_median": float(np.median(eq_ms[0])), "equilibrium_ms_p99": float(np.percentile(eq_ms[0], 99)),
        "equilibrium_iterations": int(eqs[0].iterations), "equilibrium_load_steps": int(eqs[0].load_steps),
        "equilibrium_residual": float(eqs[0].residual),
        "equilibrium_extension_ms_median": float(np.median(eq_ms[1])),
        "equilibrium_extension_ms_p99": float(np.percentile(eq_ms[1], 99)),
        "equilibrium_extension_iterations": int(eqs[1].iterations),
        "relaxation_ms_median": relax_ms, "relaxation_simulated_s": float(rel.time_s),
        "relaxation_steps": int(rel.steps), "relaxation_pose_difference_max": float(np.abs(rel.q - eqs[0].q).max()),
        "speedup_vs_relaxation": relax_ms / float(np.median(eq_ms[0])),
        "peak_memory_MiB": peak_kib / 1024.0,
        "params": os.path.basename(seg.params.path),
        "targets": {"wrench_us_median": 25.0, "equilibrium_ms_median": 0.5, "speedup_wrench": 2.5},
        "load_average": list(os.getloadavg()),
        "machine": machine(),
    }
    if base is not None:
        b: dict[str, Any] = {"commit": baseline, "why": base.why}
        if base.why is None and t_old and all(len(t) for t in t_old):
            t_old_a = np.concatenate(t_old)
            old_eq_ms = [np.concatenate(e) * 1e3 for e in eq_old]
            old_values = np.array(base.first["values"])
            o_all = _stats_us(t_old_a)
            o_contact = _stats_us(t_old_a[contact_mask]) if contact_mask.any() else None
            b.update({
                "wrench_us_median": o_all["median"], "wrench_us_p99": o_all["p99"],
                "wrench_contact_us_median": o_contact["median"] if o_contact else None,
                "equilibrium_ms_median": float(np.median(old_eq_ms[0])),
                "equilibrium_extension_ms_median": float(np.median(old_eq_ms[1])),
                "speedup_wrench": o_all["median"] / w_all["median"],
                "speedup_wrench_contact": (o_contact["median"] / w_contact["median"]) if w_contact else None,
                "speedup_equilibrium": float(np.median(old_eq_ms[0]) / np.median(eq_ms[0])),
                "speedup_equilibrium_extension": float(np.median(old_eq_ms[1]) / np.median(eq_ms[1])),
                "wrench_difference_max": float(np.abs(old_values - values).max()),
                "equilibrium_difference_max": float(np.abs(np.array(base.first["equilibria"])
                                                           - np.array([e.q for e in eqs])).max()),
                "warmup_s": float(base.first["warmup_s"]),
            })
        elif base.why is None:
            b["why"] = "the old code gave no timings"
        base.close()
        out["baseline"] = b
    return out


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
                  progress: bool = True, calibration=None, lead_s: float | None = None) -> dict[str, Any]:
    """Every force-control scenario for both controllers on the truth plant (issue 4).

    models_by_actuator: the six identified ActuatorModels (actuator 1 drives the
    test-bed scenarios). Returns {"scenarios": {NAME: {"thesis": M, "improved": M}}, ...}
    with M from :func:`platform_ctrl.scenarios.metrics`, plus the thesis's own
    figures and the wall time of each run. ``calibration``, ``lead_s``: the controllers'
    sensor calibration and target preview (:func:`platform_ctrl.scenarios.run_scenario`).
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
            run = run_scenario(scn, ctrl, mods, effects, seed=seed, progress=progress, calibration=calibration,
                               lead_s=lead_s)
            out["scenarios"][name][ctrl] = metrics(scn, run, effects, seed)
            out["wall_s"][f"{name}/{ctrl}"] = time.perf_counter() - t0
            runs[(name, ctrl)] = run
        if plot_dir:
            from platform_ctrl.scenarios import plot_runs
            plot_runs(scn, runs[(name, "thesis")], runs[(name, "improved")], plot_dir)
    return out


def bench_stability(names: list[str] | None = None, scales=(1.0, 2.0, 4.0), progress: bool = True,
                    modes=("virtual", "implant", "wrench"), freqs=()) -> dict:
    """Each protocol of ``modes`` in lockstep (every plant effect on) with the stiffness
    the force loop works against scaled: in virtual and implant mode the virtual
    coupling's K_c (an implant protocol with the implant its file names; the rendered
    damper, sized for the series stiffness, scales with it), in wrench mode the
    specimen's K, its damper as it is (the shaft or spring the file names; thesis
    chapter 6: the environment's stiffness inside the force loop). Stable if the
    whole protocol runs without a safe state. The margin is the largest scale that
    stays stable (gain margin >= it and < the next scale).

    Rendering (virtual and implant mode): ``max_error_deg`` {motion: {frequency [Hz]: deg}},
    the largest |C5's rotation measured - the rendered statics| at the moment extremes
    (:mod:`spinehil.implant_run`) of the x1 run, as the file times it, and of one more x1 run
    per frequency of ``freqs`` [Hz] (the protocol's cycles retimed, :func:`~spinehil.implant_run.retimed`)."""
    from platform_ctrl.plant import LinearSpecimen
    from spinehil.implant_run import ExtremeTap, _instants, frequency_key, max_errors, merge_errors
    from spinehil.implant_run import implant_test, virtual_test
    from spinehil.hil.specimens import implant_name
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
    rendering: dict[str, dict] = {}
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
            tap = ExtremeTap(proto, ls) if proto.mode != "wrench" and sc == 1.0 and _instants(proto) else None
            ls.sup.arm()
            ls.sup.start(0.0)
            t0 = time.perf_counter()
            n = int(round((proto.duration + 0.5) / ls.dt))
            for _ in range(n):
                ls.tick()
                if tap is not None:
                    tap(ls)
                if ls.ctrl.guard.reason:
                    break
            stable = ls.ctrl.guard.reason is None
            if tap is not None and stable:
                rendered = (tap.virtual_rows() if proto.mode == "virtual"
                            else tap.implant_rows(implant_name(proto, None)))
                errors = [{"max_error_deg": max_errors(rendered, frequency_key(proto, None))}]
                for f in freqs:
                    run = (virtual_test if proto.mode == "virtual" else implant_test)(name, freq_hz=f)
                    errors.append(run)
                rendering[name] = merge_errors(errors)
            rows.append({"scale": sc, "stable": stable, "ran_s": ls.now, "reason": ls.ctrl.guard.reason,
                         "wall_s": time.perf_counter() - t0})
            if progress:
                say(f"{name} x{sc:g}: {'stable' if stable else 'UNSTABLE at %.2f s' % ls.now}")
            if not stable:
                break
        ok = [r["scale"] for r in rows if r["stable"]]
        out["protocols"][name] = {"mode": proto.mode, "scaled": "specimen K" if proto.mode == "wrench" else "K_c",
                                  "runs": rows, "margin": max(ok) if ok else 0.0,
                                  "stable_at_default": bool(rows and rows[0]["stable"])}
        if name in rendering:
            out["protocols"][name]["max_error_deg"] = rendering[name]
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

"""The ``spinehil`` command line.

Errors that name what is wrong (:class:`~spinehil.core.errors.SpinehilError`) are
printed as ``spinehil: error: ...`` with exit status 2; output files are
written only once everything they hold has been computed (atomic rename), so a
failed run leaves no partial file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from spinehil.core import progress
from spinehil.core.errors import InputError, SpinehilError
from spinehil.core.files import write_atomic, write_json  # noqa: F401  (re-exported)

# |--load| at most: far beyond any load on a cervical segment, well inside finite arithmetic
LOAD_BOUND = {"force": 1e4, "moment": 1e3}     # [N], [Nm]


def parse_load_arg(text: str) -> tuple[list[float], list[float]]:
    """``"Fx=0,Fy=0,Fz=-49,Mx=0,My=1.8,Mz=0"`` (N, Nm) -> (force, moment); names bad fields."""
    from spinehil.core.paramfile import suggest
    from spinehil.core.units import parse_finite
    from vertebra_model.validation import LOAD_KEYS

    F, M = [0.0] * 3, [0.0] * 3
    seen = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        if "=" not in part:
            raise InputError(f"--load: {part!r} is not NAME=VALUE (names: {', '.join(LOAD_KEYS)})")
        name, value = (s.strip() for s in part.split("=", 1))
        if name not in LOAD_KEYS:
            raise InputError(f"--load: unknown component {name!r}{suggest(name, LOAD_KEYS)}; "
                             f"expected {', '.join(LOAD_KEYS)} in N and Nm")
        if name in seen:
            raise InputError(f"--load: {name} given twice")
        seen.add(name)
        dim, i = LOAD_KEYS[name]
        x = parse_finite(value, f"--load: {name}", " (N or Nm, no unit suffix)", bound=LOAD_BOUND[dim])
        (F if dim == "force" else M)[i] = x
    if not seen:
        raise InputError("--load: no components given")
    return F, M


def _params(args) -> Any:
    from vertebra_model.parameters import load_params
    return load_params(args.params)


def _json_out(path: str | Path | None, data: Any, label: str | None = "json") -> None:
    """Write DATA as JSON to PATH (atomically) if a path is given, and say where (``label: path``)."""
    if path:
        write_json(path, data)
        if label:
            print(f"{label}: {path}")


def _machine(m: dict, python: bool = False) -> str:
    """The benchmarks' first line: ``machine: <processor>, <n> cpus[, Python <version>]``."""
    return f"machine: {m['processor']}, {m['cpus']} cpus" + (f", Python {m['python']}" if python else "")


# ------------------------------------------------------------------ commands

def cmd_validate(args) -> int:
    from vertebra_model.calibration import BIOFIDELIC_SET
    from vertebra_model.model import Segment
    from vertebra_model.parameters import THESIS_SET, load_params
    from vertebra_model.validation import (
        format_comparison,
        format_curves,
        format_table,
        moment_rotation_curves,
        plot,
        plot_curves,
        validate,
    )

    variants = [args.facets] if args.facets else ["cylinder", "hyperellipsoid"]
    params = _params(args)
    other = load_params(THESIS_SET if params.name != THESIS_SET else BIOFIDELIC_SET)
    results = {fm: validate(Segment(params, facets=fm)) for fm in variants}
    compare = {fm: validate(Segment(other, facets=fm)) for fm in variants}
    for fm in variants:
        print(format_table(results[fm]))
        un = results[fm]["unloaded_equilibrium"]
        print("unloaded equilibrium (no load): "
              + ", ".join(f"{k} = {v:+.3f}" for k, v in un["pose"].items())
              + f"; facets {un['elements']['facet_left']['force_N']:.1f} N each side")
        print()
    print(format_comparison({params.name: results, other.name: compare}, variants))
    curves = {}
    if not args.no_curves:
        seg_sets = {params.name: params, other.name: other}
        curves = {name: moment_rotation_curves(Segment(p, facets=variants[0])) for name, p in seg_sets.items()}
        for name, c in curves.items():
            print(f"\n{name} ({variants[0]} facets): " + format_curves(c))
    primary = dict(results[variants[0]])
    primary["variants"] = {fm: results[fm] for fm in variants}
    primary["compare"] = {"parameters": other.name, "variants": compare}
    primary["calibrated"] = {"parameters": params.name, "source": params.source}
    primary["curves"] = curves
    if args.plot:
        write_atomic(args.plot, lambda tmp: plot([results[fm] for fm in variants], tmp))
        print(f"plot: {args.plot}")
    if args.curves and curves:
        if Path(args.curves).suffix.lower() == ".png":
            write_atomic(args.curves, lambda tmp: plot_curves(curves, tmp))
            print(f"curves: {args.curves}")
        else:
            _json_out(args.curves, curves, "curves")
    _json_out(args.json, primary)
    return 0


def cmd_solve(args) -> int:
    import numpy as np

    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium
    from vertebra_model.validation import element_report, load_dict, pose_dict

    F, M = parse_load_arg(args.load)
    seg = Segment(_params(args), facets=args.facets)
    eq = solve_equilibrium(seg, seg.load(F, M, args.point))
    out = {
        "load": load_dict(np.array(F), np.array(M)), "point": args.point, "facets": args.facets,
        "pose": pose_dict(seg.displacement(eq.q)),
        "elements": element_report(seg, eq),
        "iterations": eq.iterations, "load_steps": eq.load_steps, "residual": eq.residual,
    }
    failed = [n for n, e in out["elements"].items() if e.get("failed")]
    if failed:
        out["warnings"] = [f"ligament {n} is past its failure strain (force held at F_max)" for n in failed]
    p = out["pose"]
    print("pose of K5 from neutral: " + ", ".join(f"{k} = {v:+.4f}" for k, v in p.items()))
    for name, e in out["elements"].items():
        if name == "disc":
            print("disc: " + ", ".join(f"{k} = {v:+.3f}" for k, v in e.items()))
        elif name.startswith("facet"):
            print(f"{name}: {e['force_N']:.2f} N, {e['state']}")
        else:
            print(f"{name}: {e['force_N']:.2f} N, strain {e['strain']:+.4f}" + (" FAILED" if e["failed"] else ""))
    print(f"{eq.iterations} Newton iterations, {eq.load_steps} load step(s), relative residual {eq.residual:.1e}")
    for w in out.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    _json_out(args.json, out)
    return 0


def cmd_bench(args) -> int:
    run = {"model": _bench_model, "platform": _bench_platform, "control": _bench_control,
           "loop": _bench_loop, "stability": _bench_stability, "faults": _bench_faults,
           "population": _bench_population, "residual": _bench_residual,
           "close-loop": _bench_close_loop}[args.target]
    return run(args)


def _bench_close_loop(args) -> int:
    """Act on what the residual analysis finds, before and after (spinehil.bench_closeloop)."""
    from spinehil.bench_closeloop import bench_close_loop, format_close_loop
    out = args.out or "runs/close_loop"
    res = bench_close_loop(out, short=args.short, progress=None if progress.quiet() else progress.say,
                           seed=args.seed, source=args.source)
    print(f"{_machine(res['machine'])}; output {out}/")
    print(format_close_loop(res))
    _json_out(args.json, res)
    return 0


def _bench_residual(args) -> int:
    """The residual analysis on its benchmark corpus (spinehil.bench_residual)."""
    from spinehil.bench_residual import bench_residual
    res = bench_residual(null_seeds=args.null_seeds, only=args.cases, progress=None if args.quiet else print,
                         rows_path=args.rows)
    f = lambda v, fmt: "-" if v is None else fmt.format(v)
    print(f"{res['cases']} records: named right {f(res['named_right_fraction'], '{:.0%}')}, null false claims "
          f"{f(res['null_false_claim_fraction'], '{:.1%}')} of {res['null_records']}, unexplained right "
          f"{f(res['unexplained_right_fraction'], '{:.0%}')}, median held-out reduction {f(res['median_reduction'], '{:.1f}')}x, "
          f"median {f(res['seconds_median'], '{:.1f}')} s per record")
    for m in res["missed"]:
        print(f"target missed: {m}")
    _json_out(args.json, res)
    return 0 if res["passed"] else 1


def _bench_population(args) -> int:
    """The population study on 1 and 2 local Dask workers (spinehil.bench_population)."""
    from spinehil.bench_population import bench_population, format_bench
    res = bench_population(n=args.n if args.n is not None else 8, protocol=args.protocol,
                           implant=args.implant, seed=args.seed)
    print(_machine(res["machine"], python=True))
    print(format_bench(res))
    _json_out(args.json, res)
    return 0


def cmd_population(args) -> int:
    """N virtual specimens from a spread file on Dask; table, corridors, plots (docs/population.md)."""
    from spinehil.population import format_study, population, write_outputs
    bar = progress.bar(total=args.n, desc="specimens", unit="specimen")
    try:
        study = population(args.protocol, args.n, args.implant, args.spread, args.seed, args.workers,
                           args.scheduler, args.effects, progress=lambda r: bar.update(1))
    finally:
        bar.close()
    print(format_study(study))
    for path in write_outputs(study, args.out):
        print(f"written: {path}")
    return 0


def _bench_faults(args) -> int:
    """Every fault and attack of docs/interfaces.md over Zenoh (spinehil.bench_faults)."""
    from spinehil.bench_faults import bench_faults
    res = bench_faults(None if not args.cases else [c.strip() for c in args.cases.split(";")],
                       deadline_ms=args.deadline_ms)
    n_pass = sum(bool(r.get("passed")) for r in res["cases"])
    print(f"{n_pass} of {len(res['cases'])} cases meet the targets (safe hold <= 20 ms, wrench within 5 N / "
          f"0.5 Nm for 10 s; attacks change nothing); {res['measured']} measured; deadline {res['deadline_ms']:g} ms")
    _json_out(args.json, res)
    return 0 if res["passed"] else 1


def _bench_stability(args) -> int:
    from spinehil.bench import bench_stability

    freqs = [] if args.freq_hz is None else [_positive(x, "--freq-hz") for x in args.freq_hz.split(",")]
    res = bench_stability(modes=tuple(args.modes.split(",")), freqs=freqs)
    print(f"virtual coupling K_c = {res['coupling_N_per_m_Nm_per_rad']} (N/m x3, Nm/rad x3), "
          f"{res['articulating_coupling_Nm_per_rad']:g} Nm/rad for an articulating implant; lockstep, all effects")
    for name, r in res["protocols"].items():
        runs = ", ".join(f"x{x['scale']:g} {'stable' if x['stable'] else 'unstable at %.2f s' % x['ran_s']}"
                         for x in r["runs"])
        print(f"  {name:24s} {r['mode']:8s} {r['scaled']:10s} margin >= {r['margin']:g}  ({runs})")
        if "max_error_deg" in r:
            print("      max |HIL - statics| [deg]: " + "; ".join(
                f"{a} " + ", ".join(f"{e:.2f} at {f} Hz" for f, e in by_f.items())
                for a, by_f in r["max_error_deg"].items()))
    _json_out(args.json, res)
    return 0


def _bench_model(args) -> int:
    from spinehil.bench import bench_model

    res = bench_model(n_wrench=args.n if args.n is not None else 5000)
    t = res["targets"]
    print(_machine(res["machine"], python=True))
    print(f"load average {res['load_average'][0]:.1f}; parameters {res['params']}")
    print(f"wrench(pose, twist) along a flexion-extension cycle ({res['cycle_poses']} poses, facet pairs in "
          f"contact: {res['cycle_facet_pairs_in_contact']}): median {res['wrench_us_median']:.1f} us, p99 "
          f"{res['wrench_us_p99']:.1f} us; both pairs in contact: median {res['wrench_contact_us_median'] or 0:.1f} us, "
          f"p99 {res['wrench_contact_us_p99'] or 0:.1f} us (target <= {t['wrench_us_median']:.0f} us median)")
    print(f"Newton equilibrium FLX 1.8 Nm + 49 N: median {res['equilibrium_ms_median']:.2f} ms, "
          f"p99 {res['equilibrium_ms_p99']:.2f} ms, {res['equilibrium_iterations']} iterations; EXT: median "
          f"{res['equilibrium_extension_ms_median']:.2f} ms, {res['equilibrium_extension_iterations']} iterations "
          f"(target <= {t['equilibrium_ms_median']} ms)")
    b = res.get("baseline")
    if b and b["why"]:
        print(f"speed-up against {b['commit']}: none ({b['why']})")
    elif b:
        print(f"speed-up against {b['commit']} (same poses, taking turns in this run): wrench "
              f"{b['speedup_wrench']:.2f}x ({b['wrench_us_median']:.1f} -> {res['wrench_us_median']:.1f} us), in "
              f"contact {b['speedup_wrench_contact'] or 0:.2f}x, Newton FLX {b['speedup_equilibrium']:.2f}x, EXT "
              f"{b['speedup_equilibrium_extension']:.2f}x (target >= {t['speedup_wrench']}x on wrench); "
              f"wrench difference {b['wrench_difference_max']:.1e} N/Nm, equilibria {b['equilibrium_difference_max']:.1e}")
    print(f"dynamic relaxation to rest: median {res['relaxation_ms_median']:.0f} ms "
          f"({res['relaxation_steps']} steps, {res['relaxation_simulated_s']:.2f} s simulated, "
          f"pose difference {res['relaxation_pose_difference_max']:.1e})")
    print(f"speedup Newton vs relaxation: {res['speedup_vs_relaxation']:.0f}x (thesis: ~250x vs MADYMO)")
    print(f"peak memory: {res['peak_memory_MiB']:.0f} MiB")
    _json_out(args.json, res)
    return 0


def _bench_platform(args) -> int:
    from spinehil.bench import bench_platform

    res = bench_platform()
    t = res["targets"]
    print(f"{_machine(res['machine'], python=True)}; layout {res['layout']}")
    print(f"IK + J_EE + J^T w per cycle: median {res['ik_jacobian_us_median']:.1f} us, "
          f"p99 {res['ik_jacobian_us_p99']:.1f} us (target <= {t['ik_jacobian_us_median']:.0f} us)")
    print(f"forward kinematics, warm start: median {res['fk_us_median']:.1f} us, p99 {res['fk_us_p99']:.1f} us, "
          f"{res['fk_iterations']} iterations, error {res['fk_error_m']:.1e} m (target <= {t['fk_us_median']:.0f} us)")
    _json_out(args.json, res)
    return 0


def _bench_loop(args) -> int:
    """60 s of the virtual-specimen loop at 1 kHz over Zenoh (rig, controller, model,
    supervisor, recorder as processes): latency, deadline misses, achieved rate."""
    import subprocess
    import tempfile

    from spinehil.bench import machine
    from spinehil.hil.launcher import run_hil

    out = args.out or tempfile.mkdtemp(prefix="spinehil_bench_loop_")
    # beside the run, a bare 1 kHz sleep loop: the misses this machine causes by itself
    floor = subprocess.Popen([sys.executable, "-m", "spinehil.bench", "floor", "50"],
                             stdout=subprocess.PIPE, text=True)
    res = run_hil("pure_moment_flexext", out, mode="virtual", progress=True, deadline_ms=100.0,
                  rt_priority=args.rt, router=args.router)
    try:
        floor_res = json.loads(floor.communicate(timeout=120)[0])
    except (subprocess.TimeoutExpired, ValueError):
        floor.kill()
        floor_res = None
    m = machine()
    bench = {"machine": m, "protocol": "pure_moment_flexext", "mode": "virtual", "router": args.router, "run": res,
             "latency_us_p50": res.get("latency_us_p50"), "latency_us_p99": res.get("latency_us_p99"),
             "deadline_miss_fraction": res.get("deadline_miss_fraction"),
             "rate_hz": (1e3 / res["loop_dt_ms_p50"]) if res.get("loop_dt_ms_p50") else None,
             "target_age_ms_p50": res.get("target_age_ms_p50"), "target_age_ms_p99": res.get("target_age_ms_p99"),
             "sample_to_valve_us_p50": res.get("sample_to_valve_us_p50"),
             "sample_to_valve_us_p99": res.get("sample_to_valve_us_p99"),
             "bare_1kHz_loop_beside_the_run": floor_res,
             "targets": {"latency_us_p50": 300, "latency_us_p99": 1000, "deadline_miss_fraction": 0.001}}
    print(f"{_machine(m)}; {out}")
    print(f"pose-to-valve latency: p50 {bench['latency_us_p50']:.0f} us (target <= 300), "
          f"p99 {bench['latency_us_p99']:.0f} us (target <= 1000)")
    print(f"control periods > 2 ms: {100 * bench['deadline_miss_fraction']:.2f} % (target <= 0.1 %); "
          f"rate {bench['rate_hz']:.0f} Hz (median period); safe state: {res.get('safe_state')}")
    if res.get("sample_to_valve_us_p50") is not None:
        print(f"sensor sample published to valve command published: p50 {res['sample_to_valve_us_p50']:.0f} us, "
              f"p99 {res['sample_to_valve_us_p99']:.0f} us")
    if res.get("target_age_ms_p50") is not None:
        print(f"age of the pose behind the target wrench at each control step: p50 "
              f"{res['target_age_ms_p50']:.2f} ms, p99 {res['target_age_ms_p99']:.2f} ms")
    if floor_res:
        print(f"a bare 1 kHz sleep loop beside the run: {100 * floor_res['miss_fraction']:.2f} % of periods "
              f"> 2 ms, {floor_res['gaps_over_10ms']} gaps > 10 ms, longest {floor_res['gap_ms_max']:.0f} ms")
    _json_out(args.json, bench)
    return 0


def _bench_control(args) -> int:
    from platform_ctrl.actuator_model import load_identified
    from platform_ctrl.scenarios import scenarios
    from spinehil.bench import bench_control

    names = None
    if args.scenarios:
        known = scenarios(True)
        names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
        for n in names:
            if n not in known:
                from spinehil.core.paramfile import suggest
                raise InputError(f"scenario {n!r} unknown" + suggest(n, known))
    models = load_identified(args.models)
    from platform_ctrl.calibration import load_for
    # the sensor calibration, the valves' dead bands and input delays of the models folder
    res = bench_control(models, names, short=args.short, effects_spec=args.effects, seed=args.seed,
                        plot_dir=args.plot, calibration=load_for(args.models, args.calibration))
    print(f"{_machine(res['machine'])}; truth-plant effects: "
          f"{res['effects']}; seed {res['seed']}{'; SHORT runs' if args.short else ''}")
    print(format_control(res))
    _json_out(args.json, res)
    if args.plot:
        print(f"plots: {args.plot}/")
    return 0


def format_control(res: dict) -> str:
    """The bench-control table: thesis controller, improved controller, thesis's own figures."""
    def f(x, unit=""):
        return "-" if x is None else f"{x:.3g}{unit}"
    lines = [f"{'scenario':26s} {'metric':22s} {'thesis ctrl':>12s} {'improved':>12s} {'thesis paper':>12s}"]
    keys = [("overshoot_N", "overshoot [N] (act. 1)"), ("overshoot_worst_N", "overshoot worst [N]"),
            ("settling_s", "settling [s] (act. 1)"), ("settling_worst_s", "settling worst [s]"),
            ("steady_state_error_N", "steady-state err [N]"), ("rms_error_N", "RMS error [N]"),
            ("max_error_N", "max |error| [N]"), ("true_max_error_N", "true max |err| [N]"),
            ("overshoot_percent", "overshoot [%]"), ("flow_limited_rise_s", "flow-limited rise [s]"),
            ("rise_ratio_to_flow_limit_median", "rise / flow limit")]
    for name, r in res["scenarios"].items():
        paper = res["thesis_figures"].get(name, {})
        first = True
        for k, label in keys:
            a, b = r["thesis"].get(k), r["improved"].get(k)
            if a is None and b is None:
                continue
            lines.append(f"{name if first else '':26s} {label:22s} {f(a):>12s} {f(b):>12s} {f(paper.get(k)):>12s}")
            first = False
        for c in ("thesis", "improved"):
            for ev in r[c].get("safe_state_events", []):
                lines.append(f"{'':26s} {c} SAFE STATE: {ev}")
    return "\n".join(lines)


def cmd_conformance(args) -> int:
    """Check a foreign rig, model or controller process against docs/interfaces.md over Zenoh:
    one PASS/FAIL line per check; exit 0 only if every check passes."""
    from spinehil.hil.conformance import conformance, format_results
    from spinehil.hil.messages import parse_run_id
    from spinehil.hil.transport import read_key

    res = conformance(args.target, read_key(args.key_file), parse_run_id(args.run_id) if args.run_id else None,
                      args.listen, args.connect, args.zenoh_mode, args.rig, args.deadline_ms, args.duration,
                      args.wait, args.fault, say=lambda msg: print(msg, flush=True))
    print(format_results(res))
    _json_out(args.json, res)
    return 0 if res["passed"] else 1


def cmd_implant_test(args) -> int:
    from platform_ctrl.actuator_model import load_identified
    from platform_ctrl.calibration import load_for
    from spinehil.implant_run import format_implant_test, implant_test, merge_errors
    opts = {"models": load_identified(args.models) if args.models else None,
            "calibration": load_for(args.models, args.calibration), "params": args.params}
    freqs = [None] if args.freq_hz is None else [_positive(x, "--freq-hz") for x in args.freq_hz.split(",")]
    runs = [implant_test(args.protocol, args.implant, args.effects, progress=True, hil_options=opts,
                         freq_hz=f, cycles=args.cycles) for f in freqs]
    for res in runs:
        print(format_implant_test(res))
    res = runs[0] if len(runs) == 1 else {"protocol": runs[0]["protocol"], "implant": runs[0]["implant"],
                                          "effects": args.effects, "runs": runs,
                                          "max_error_deg": merge_errors(runs)}
    _json_out(args.json, res, "JSON")
    return 0


def _positive(text: str, option: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (v > 0 and v < float("inf")):
        raise InputError(f"{option}: {text!r} is not a positive number")
    return v


def cmd_residual(args) -> int:
    from spinehil.residual.analysis import format_text, legacy_view, run
    from spinehil.residual.augmented import act_on
    from spinehil.residual.data import RecordingKey
    from spinehil.residual.report import plots

    if getattr(args, "table", None):
        return _residual_table(args)
    if not args.data:
        raise InputError("residual: give DATA (a CSV, recording or .mat file) or --table NAME")

    def say(msg):
        print(msg, flush=True)
    rep, res, base = run(args.data, args.model, args.models, RecordingKey(args.key_file, args.allow_unauthenticated),
                         args.facets, progress=say if not args.quiet else None)
    if args.report:
        legacy = legacy_view(res)          # the plots' and augmented model's view (docs/residual.md, "Result")
        rep["plots"] = plots(rep, legacy, base, args.report)
        if legacy["found"] or rep["effects"]:
            rep["augmented_model"] = act_on(legacy["found"], args.model, Path(args.report) / "augmented",
                                            base.model_files, str(args.data), report_effects=rep["effects"])
    print(format_text(rep))
    for k in ("plots", "augmented_model"):
        if rep.get(k):
            print(f"{k.replace('_', ' ')}: {', '.join(rep[k])}")
    _json_out(args.json, rep, "JSON")
    return 0


def _residual_table(args) -> int:
    """A measured static table against the actuator model (spinehil.residual.tables)."""
    from spinehil.residual import tables
    if args.data:
        raise InputError("residual: give DATA or --table, not both")
    if args.model != "actuator":
        raise InputError(f"residual --table {args.table}: a table of the actuator, not the {args.model} model")
    if args.table == "table_4_2":
        rep = tables.table_4_2(args.models)
        print(tables.format_table(rep))
    else:
        rep = tables.dmsp20_map(args.models)
        im = rep["identified_model"]
        print(f"{rep['table']}: {im['points']} points inside the identified model's range, RMS "
              f"{im['rms_N']:.3g} N against its muscle force (" + ", ".join(
                  f"{d['contraction_percent']:g} % {d['p_kPa']:g} kPa: {d['F_N']:.0f} vs {d['model_N']:.0f} N"
                  for d in im["points_detail"]) + ")")
        print(tables.format_table(rep["muscle_law"]))
        loc = rep["muscle_law"]["located"]
        print("  left, mean by contraction: " + ", ".join(f"{k} {v:+.1f} N" for k, v in
                                                       loc["mean_residual_by_contraction_N"].items()))
    _json_out(args.json, rep, "JSON")
    return 0


RT_HELP = ("controller and rig under SCHED_FIFO (Linux, needs CAP_SYS_NICE; for a PC with 4 or more cores: "
           "on 2 cores it starves the model, docs/hil.md)")


def cmd_demo(args) -> int:
    """The main job: the C5-C6 model in the loop over Zenoh on the simulated rig (virtual mode,
    protocols/demo.toml), then the range of motion beside the model's statics and Moroney 1988
    (spinehil/demo.py; docs/hil.md, "The demo")."""
    from spinehil import demo
    from spinehil.hil.launcher import run_hil
    from spinehil.hil.protocol import load_protocol

    proto = load_protocol("demo")
    out = args.out or f"runs/{proto.name}"
    print(f"spinehil demo: the C5-C6 model in the loop over Zenoh (virtual mode, simulated rig), protocol "
          f"{proto.name} ({proto.duration:.0f} s: {proto.description}), stream deadline {args.deadline_ms:g} ms, "
          f"output {out}/")
    if _live_port(args) is not None:
        print(f"live view: open ws://localhost:{_live_port(args)} in Foxglove (docs/recording.md)")
    res = run_hil(proto.name, out, mode="virtual", facets="cylinder", deadline_ms=args.deadline_ms,
                  progress=demo.Progress(proto.duration), report=demo.report(proto), live_port=_live_port(args))
    print(format_run(res))
    for n, r in res.get("processes", {}).items():
        if isinstance(r, dict) and r.get("safe_reason"):
            print(f"  the {n}'s safe state: {r['safe_reason']}")
    if "demo" in res:
        print(demo.format_table(res["demo"]))
    elif "demo_error" in res:
        print(f"no range of motion: {res['demo_error']}")
    for f in res.get("demo_plots", []):
        print(f"moment-rotation plot: {f}")
    return 0 if res["outcome"] == "done" else 1      # 1 unless the run ended "done" (the summary says why)


def _live_port(args) -> int | None:
    """The Foxglove live view's port of ``spinehil run/demo --live [--live-port N]``, else None."""
    if not getattr(args, "live", False):
        return None
    if not 0 < args.live_port < 65536:
        raise InputError(f"--live-port {args.live_port}: expected a TCP port 1..65535")
    return args.live_port


def cmd_run(args) -> int:
    from spinehil.hil.launcher import run_hil
    from spinehil.hil.protocol import load_protocol

    proto = load_protocol(args.protocol)            # a malformed protocol fails before anything starts
    out = args.out or f"runs/{proto.name}"
    mode = args.mode or proto.mode
    print(f"HIL run over Zenoh: protocol {proto.name} ({proto.duration:.0f} s), mode {mode}, "
          f"rig {'replay ' + args.replay if args.replay else 'simulated'}, output {out}/")
    if _live_port(args) is not None:
        print(f"live view: open ws://localhost:{_live_port(args)} in Foxglove (docs/recording.md)")
    res = run_hil(args.protocol, out, mode=mode, replay=args.replay, facets=args.facets,
                  deadline_ms=args.deadline_ms, implant=args.implant, rt_priority=args.rt,
                  models=getattr(args, "models", None), progress=not progress.quiet(),
                  calibration=getattr(args, "calibration", None), params=getattr(args, "params", None),
                  live_port=_live_port(args))
    print(format_run(res))
    return 0 if res["outcome"] == "done" else 1


def format_run(res: dict) -> str:
    lines = [f"wall time {res['wall_s']:.1f} s; recording {res.get('recording')}"]
    if "samples" in res:
        lines.append(f"controller samples {res['samples']}; target-vs-measured force RMS "
                     f"{res['force_rms_error_N']:.2f} N (max {res['force_max_error_N']:.1f} N), moment RMS "
                     f"{res['moment_rms_error_Nm']:.3f} Nm")
        lines.append(f"loop period p50 {res['loop_dt_ms_p50']:.2f} ms, p99 {res['loop_dt_ms_p99']:.2f} ms; "
                     f"deadline misses (> 2 ms) {100 * res['deadline_miss_fraction']:.2f} %; pose-to-valve "
                     f"latency p50 {res['latency_us_p50']:.0f} us, p99 {res['latency_us_p99']:.0f} us")
    if res["outcome"] != "done":
        lines.append("the run ended in the SAFE STATE: " + "; ".join(res["reasons"]))
        hint = starved_hint(res)
        if hint:
            lines.append(hint)
    else:
        lines.append("the protocol ran to its end without a safe state")
    for n, r in res.get("processes", {}).items():
        lines.append(f"  {n}: {json.dumps(r)[:200]}")
    for k in ("plot", "csv", "foxglove"):
        if k in res:
            lines.append(f"{k}: {res[k]}")
    return "\n".join(lines)


# What the safe reasons of a stream that came too late say (spinehil.hil.nodes): a deadline
# missed, a target answering an old pose, a process's heartbeat stalled, the valve commands gone
TIMING_REASONS = ("deadline", "answers a pose", "stalled (no heartbeat", "no valve command")


def starved_hint(res: dict) -> str | None:
    """A line for a run that ended safe on timing (:data:`TIMING_REASONS` in its reasons or
    a process's safe reason, or a process's liveliness lost while the process ran on): the
    machine's load, and what that means; None otherwise."""
    import os
    import re
    said = list(res.get("reasons", [])) + [str(r.get("safe_reason")) for r in res.get("processes", {}).values()
                                           if isinstance(r, dict) and r.get("safe_reason")]
    # a token lost while its process ran on (the launcher saw no exit): its lease ran out unheard
    lost = [m.group(1) for r in said for m in [re.search(r"process (\S+) is dead \(liveliness lost\)", r)] if m]
    if not any(k in r for r in said for k in TIMING_REASONS) and not any(n not in res.get("died", {}) for n in lost):
        return None
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"a stream came too late: the processes did not get the CPU their 1 kHz loops need (load "
            f"average {load:.1f} on {os.cpu_count()} cores). That is the rig's safety working, not a "
            "fault of the model; on a quiet machine the same run goes whole more often (docs/hil.md, "
            "\"The demo\"). On the simulated rig a longer deadline (--deadline-ms 100) tolerates longer "
            "stalls; a real rig keeps the lab's")


def cmd_platform(args) -> int:
    from platform_ctrl.check import check, format_report, plots, public

    res = check(args.layout, args.grid)
    print(format_report(res))
    if args.plot:
        for p in plots(res, args.plot):
            print(f"plot: {p}")
    if args.write_capability:
        from platform_ctrl.capability import CAPABILITY_FILE, capability_toml
        from spinehil.core.files import write_text
        layout = res["layout"]["name"]
        write_text(CAPABILITY_FILE, capability_toml(res["layouts"][layout]["wrench_capability"], layout))
        print(f"wrench capability (what protocols are checked against): {CAPABILITY_FILE}")
    _json_out(args.json, _jsonable(public(res)))
    return 0


def _jsonable(x: Any) -> Any:
    import numpy as np
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def cmd_calibrate(args) -> int:
    from vertebra_model.calibration import (
        BIOFIDELIC_FILE,
        calibrate,
        write_parameter_set,
    )

    res = calibrate()
    print(f"plate half-height (rule: touching at neutral) {res['half_height_mm']:.4f} mm; "
          f"fitted on {', '.join(res['fitted_on'])}: {res['values']}")
    print(f"rms weighted residual {res['rms_residual']:.3f} ({res['evaluations']} evaluations); "
          "residuals " + ", ".join(f"{k} {v:+.2f}" for k, v in res["residuals"].items()))
    ident = res["identifiability"]
    print(f"identifiability: condition number {ident['condition_number']:.2f}, standard errors "
          + ", ".join(f"{n} {e:.4f}" for n, e in zip(ident["parameters"], ident["standard_error"]))
          + f", correlation {ident['correlation']}")
    out = Path(args.out) if args.out else BIOFIDELIC_FILE
    write_parameter_set(res, out)
    print(f"written: {out}")
    _json_out(args.json, res)
    return 0


def cmd_sensitivity(args) -> int:
    from vertebra_model.calibration import sensitivity, sensitivity_markdown

    res = sensitivity(args.facets, args.params)
    md = sensitivity_markdown(res)
    print(md)
    _json_out(args.json, res, label=None)
    if args.markdown:
        write_atomic(args.markdown, lambda tmp: Path(tmp).write_text(md + "\n"))
    return 0


# ------------------------------------------------------------------ identify (thesis 4.3)

QUICK = {"strokes": 5, "hold_s": 0.6, "step_strokes": 3, "step_hold_s": 1.0, "reset_s": 0.3}


def _fit_rows(idents: dict) -> list[str]:
    rows = [f"{'actuator':>8s} {'points':>6s} {'max [N]':>8s} {'rms [N]':>8s} {'max [%]':>8s} "
            f"{'p_offs [bar]':>12s} {'dV/ds fit':>9s} {'V0 [cm^3]':>9s} {'rise [mbar]':>11s} "
            f"{'fall [mbar]':>11s} {'k2 spread':>9s} {'l2 spread':>9s}"]
    for i, ident in idents.items():
        r = ident.report
        f, b, v, st = r["force_polynomial"], r["buckling"], r["volume"], r["valve_steps"]
        rows.append(f"{i:8d} {f['points']:6d} {f['max_error_N']:8.2f} {f['rms_error_N']:8.2f} "
                    f"{f['max_error_percent']:8.2f} {min(b['p_offs_bar']):5.1f} - {max(b['p_offs_bar']):4.1f} "
                    f"{'order ' + str(v['dVds_order']):>9s} {v['V0_cm3']:9.1f} "
                    f"{st['rms_rise_median_mbar']:5.1f}/{st['rms_rise_max_mbar']:5.0f} "
                    f"{st['rms_fall_median_mbar']:5.1f}/{st['rms_fall_max_mbar']:5.0f} "
                    f"{st['k2_cv_median_percent']:8.0f}% {st['l2_cv_median_percent']:8.0f}%")
    return rows


def _truth_rows(comparisons: dict) -> list[str]:
    rows = [f"{'actuator':>8s} {'Q cold max/rms [N]':>18s} {'Q warm max/rms [N]':>18s} "
            f"{'dV/ds slope':>11s} {'dV/ds F_m/p':>11s} {'V(s)':>6s} {'V0 id/truth [cm^3]':>18s} "
            f"{'k1+k3 [mbar]':>12s} {'l3 [mbar]':>9s}"]
    for i, c in comparisons.items():
        rows.append(f"{i:8d} {c['force_vs_truth_max_N']:9.2f}/{c['force_vs_truth_rms_N']:<8.2f} "
                    f"{c['force_vs_warm_truth_max_N']:9.2f}/{c['force_vs_warm_truth_rms_N']:<8.2f} "
                    f"{c['dVds_slope_vs_truth_max_percent']:10.2f}% "
                    f"{c['dVds_thesis_Fm_over_p_vs_truth_max_percent']:10.1f}% "
                    f"{c['volume_vs_truth_max_percent']:5.1f}% "
                    f"{c['V0_identified_cm3']:8.1f}/{c['V0_truth_cm3']:<9.1f} "
                    f"{c['steady_rise_vs_truth_max_mbar']:12.1f} {c['steady_fall_vs_truth_max_mbar']:9.1f}")
    return rows


def _hysteresis_rows(idents: dict, comparisons: dict | None = None) -> list[str]:
    rows = [f"{'actuator':>8s} {'width [bar]':>11s} {'range [bar]':>13s} {'amplitude [N]':>13s} "
            f"{'by stroke [N]':>13s} {'rms without/with [N]':>20s}" + (f" {'truth a [N], w [bar]':>20s}"
                                                                    if comparisons else "")]
    for i, ident in idents.items():
        h = ident.report.get("pressure_hysteresis")
        if h is None:
            continue
        row = (f"{i:8d} {h['width_bar']:11.3f} {h['width_range_bar'][0]:6.3f}-{h['width_range_bar'][1]:<6.3f} "
               f"{h['amplitude_N']:13.2f} {min(h['amplitude_by_stroke_N']):6.2f}-{max(h['amplitude_by_stroke_N']):<6.2f} "
               f"{h['rms_without_N']:9.2f}/{h['rms_with_N']:<10.2f}")
        if comparisons:
            tr = comparisons[i]["pressure_hysteresis_truth"]
            row += f" {tr['amplitude_N']:9.2f}, {tr['width_bar']:<9.3f}"
        rows.append(row)
    return rows


HYSTERESIS_LEGEND = (
    "Pressure hysteresis (not in the thesis): Q = g(s, p) + a z, z the Dahl state of the pressure "
    "(width w), fitted to pressure ramps at fixed strokes; range: the widths within 1 % of the best rms; "
    "by stroke: a fitted on each stroke alone; rms of the force residual without and with the term.")
FIT_LEGEND = (
    "Fits (thesis 4.3; Figure 4.11 reports max 10 N, 1 %): eq. 4.28 residuals over the settled points "
    "(mean force per pressure step); p_offs: lowest pressure on the linear branch, per stroke (min - max); "
    "dV/ds: slope dQ/dp per stroke, polynomial order; V0 from V(+20 mm) = 93.5 cm^3 (assumed); "
    "rise/fall: rms residual of the eq. 4.31/4.33 fits, median/max; spread: coefficient of variation "
    "of k2/l2 across strokes, median over the voltages.")
TRUTH_LEGEND = (
    "Against the truth plant (report only): eq. 4.28 minus the truth eq. 4.27 over each stroke's "
    "p_offs..p_max (cold muscle; warm: threshold after full warm-up drift); dV/ds estimates and V(s) "
    "against -A(s) and V(s), max relative error; steady pressures against the valve's leak balance "
    "at the mid supply pressure, max error.")


def _identify_table_4_2() -> int:
    from platform_ctrl.identification import fit_force_polynomial, table_4_2

    s, p, Q = table_4_2()
    fit = fit_force_polynomial(s, p, Q, degree=1)
    a0, a1 = fit.coefficients
    print(f"Table 4.2 (thesis, measured at s = {s[0] * 1e3:g} mm, {len(Q)} settled means): "
          f"eq. 4.28 at one stroke, Q = {a0:.1f} N {a1 / 5:+.2f} N/bar p")
    print(f"max error {fit.max_error_N:.2f} N ({fit.max_error_percent:.2f} % of {abs(Q).max():.1f} N), "
          f"rms {fit.rms_error_N:.2f} N; dV/ds = dQ/dp = {a1 / 5e5 * 1e4:.2f} cm^2")
    for deg in (2, 3):
        f = fit_force_polynomial(s, p, Q, degree=deg)
        print(f"degree {deg}: max error {f.max_error_N:.2f} N, rms {f.rms_error_N:.2f} N")
    return 0


def _actuators_in(data) -> list[int]:
    return sorted(int(n[1:]) for n in data.data if len(n) == 2 and n[0] == "p" and n[1].isdigit())


def _identify_files(args) -> int:
    from platform_ctrl.identification import analyse_force, analyse_steps, build_model
    from spinehil.core.channels import read_csv

    psf_data = read_csv(args.data)
    steps_data = read_csv(args.steps_data) if args.steps_data else None
    hy_data = read_csv(args.hysteresis_data) if args.hysteresis_data else None
    present = _actuators_in(psf_data)
    actuators = present if args.all else [args.actuator or (present[0] if present else 1)]
    idents, out = {}, Path(args.out)
    for i in actuators:
        psf, hy = analyse_force(psf_data, i, hy_data)
        f = psf.force
        print(f"actuator {i} ({args.data}): eq. 4.28 degree {f.degree}, {len(f.exponents)} terms, "
              f"{int(psf.on_branch.sum())} settled points on {len(psf.strokes)} strokes: max error "
              f"{f.max_error_N:.2f} N ({f.max_error_percent:.2f} %), rms {f.rms_error_N:.2f} N; "
              f"V0 {psf.V0 * 1e6:.1f} cm^3")
        for ln in psf.strokes:
            print(f"  s = {ln.s * 1e3:+7.2f} mm: p_offs {ln.p_offs / 1e5:.2f} bar, dQ/dp {ln.slope * 1e4:7.2f} cm^2, "
                  f"thesis F_m/p {ln.dVds_thesis * 1e4:7.2f} cm^2, {ln.n_buckled} of {ln.n_points} points buckled")
        if steps_data is None:
            continue
        steps = analyse_steps(steps_data, i)
        model = build_model(psf, steps, f"actuator {i} ({Path(args.data).name})", hy)
        if hy is not None:
            print(f"  pressure hysteresis: width {hy.width_Pa / 1e5:.3f} bar, amplitude {hy.amplitude_N:.2f} N "
                  f"({min(hy.amplitude_by_stroke_N):.2f}-{max(hy.amplitude_by_stroke_N):.2f} by stroke), "
                  f"force residual rms {hy.rms_without_N:.2f} -> {hy.rms_with_N:.2f} N")
        path = out / f"actuator_{i}.toml"
        model.save(path)
        idents[i] = model.fit_report
        print(f"  valve steps: {len(steps.u_grid)} voltages, {len(steps.strokes)} strokes; written: {path}")
    if steps_data is None:
        print("no voltage-step record (--steps-data): force and volume fits only, no parameter file written")
    else:
        _json_out(args.json, _jsonable({"actuators": idents}))
    return 0


def cmd_identify(args) -> int:
    import time

    from platform_ctrl import identification as idn
    from platform_ctrl.plant import Effects, TestBed

    if args.table_4_2:
        return _identify_table_4_2()
    if args.steps_data and not args.data:
        raise InputError("--steps-data needs the p,s,F record as well (--data)")
    if args.hysteresis_data and not (args.data and args.steps_data):
        raise InputError("--hysteresis-data needs the p,s,F and voltage-step records as well (--data, --steps-data)")
    if args.hysteresis and args.data:
        raise InputError("--hysteresis simulates the experiment; with measured records give --hysteresis-data")
    if args.data:
        return _identify_files(args)
    if args.actuator is not None and not 1 <= args.actuator <= 6:
        raise InputError(f"--actuator: the rig has actuators 1..6, got {args.actuator}")
    opts = dict(QUICK) if args.quick else {"strokes": 21, "hold_s": 1.0, "step_strokes": 21,
                                            "step_hold_s": 1.5, "reset_s": 0.5}
    if args.strokes is not None:
        if args.strokes < 1:
            raise InputError(f"--strokes: need at least 1, got {args.strokes}")
        opts["strokes"] = opts["step_strokes"] = args.strokes
    for key, val in (("hold_s", args.hold_s), ("step_hold_s", args.step_hold_s)):
        if val is not None:
            if not val > 0:
                raise InputError(f"--{key.replace('_', '-')}: must be positive seconds, got {val}")
            opts[key] = val
    effects = Effects.parse(args.effects)
    actuators = list(range(1, 7)) if args.all else [args.actuator or 1]
    n = max(actuators)   # TestBed(n) builds the rig's first n actuators (seeded spread, in order)
    make_bed = lambda: TestBed(n=n, effects=effects, seed=args.seed)
    out = Path(args.out)
    start = time.perf_counter()
    say = progress.say      # on a terminal the experiments draw bars; their lines go to logs
    step = None if progress.on_terminal() else say
    save = args.save_data
    say(f"p,s,F measurement (Table 4.1): {opts['strokes']} strokes x 25 pressure steps x {opts['hold_s']:g} s, "
        f"{n} actuator(s) at once")
    psf = idn.psf_experiment(make_bed, idn.stroke_grid(opts["strokes"]), opts["hold_s"],
                             csv_path=out / "psf.csv" if save else None, progress=step)
    say(f"voltage steps (Table 4.3): {opts['step_strokes']} strokes x 2 x 16 steps x "
        f"({opts['reset_s']:g} + {opts['step_hold_s']:g}) s")
    steps = idn.voltage_step_experiment(make_bed, idn.stroke_grid(opts["step_strokes"]), opts["step_hold_s"],
                                        opts["reset_s"], csv_path=out / "steps.csv" if save else None,
                                        progress=step)
    t_sim = psf["t"][-1] + steps["t"][-1]
    hy = None
    if args.hysteresis:
        say(f"pressure hysteresis: {len(idn.HYSTERESIS_STROKES_M)} strokes x 2 cycles of "
            f"{idn.HYSTERESIS_P_PA[0] / 1e5:g} <-> {idn.HYSTERESIS_P_PA[1] / 1e5:g} bar ramps")
        hy = idn.hysteresis_experiment(make_bed, csv_path=out / "hysteresis.csv" if save else None, progress=step)
        t_sim += hy["t"][-1]
    idents, comps = {}, {}
    bed = make_bed()
    for i in actuators:
        say(f"fitting actuator {i}")
        idents[i] = idn.identify(psf, steps, i, name=f"actuator {i} (simulated rig, seed {args.seed})",
                                 hysteresis_data=hy)
        comps[i] = idn.truth_comparison(idents[i], bed, i)
    wall = time.perf_counter() - start
    paths = []
    for i, ident in idents.items():
        path = out / f"actuator_{i}.toml"
        ident.model.save(path)
        paths.append(path)
    print(f"identification on the simulated test bed (effects {args.effects}, seed {args.seed}): "
          f"{t_sim:.0f} s simulated in {wall:.0f} s wall")
    print(FIT_LEGEND)
    print("\n".join(_fit_rows(idents)))
    print(TRUTH_LEGEND)
    print("\n".join(_truth_rows(comps)))
    if hy is not None:
        print(HYSTERESIS_LEGEND)
        print("\n".join(_hysteresis_rows(idents, comps)))
    for p in paths:
        print(f"written: {p}")
    report = {"settings": {**opts, "effects": args.effects, "seed": args.seed, "actuators": actuators,
                           "simulated_s": t_sim, "wall_s": wall},
              "actuators": {str(i): {"fits": idents[i].report, "truth": comps[i]} for i in actuators}}
    report_path = Path(args.json) if args.json else out / "identification.json"
    _json_out(report_path, _jsonable(report), "report")
    return 0


def _live_options(p) -> None:
    p.add_argument("--live", action="store_true",
                   help="serve the run live over the Foxglove WebSocket protocol on 127.0.0.1 (docs/recording.md)")
    p.add_argument("--live-port", type=int, default=8765, help="port of the live view (default 8765)")


def build_parser() -> argparse.ArgumentParser:
    from vertebra_model.parameters import DEFAULT_SET, THESIS_SET

    p = argparse.ArgumentParser(prog="spinehil", description="C5-C6 hardware-in-the-loop spine simulator")
    sub = p.add_subparsers(dest="command", required=True)

    def model_opts(sp):
        sp.add_argument("--facets", choices=["cylinder", "hyperellipsoid"], default="cylinder",
                        help="facet contact model (thesis 2.3.2 cylinders or de Jager's hyperellipsoids)")
        sp.add_argument("--params", default=DEFAULT_SET,
                        help=f"parameter set name or TOML path (default {DEFAULT_SET}; the thesis's: {THESIS_SET})")

    v = sub.add_parser("validate", help="validate the vertebra model against published data")
    v.add_argument("dataset", choices=["moroney"])
    v.add_argument("--facets", choices=["cylinder", "hyperellipsoid"], default=None,
                   help="one facet model (default: both)")
    v.add_argument("--params", default=DEFAULT_SET,
                   help=f"parameter set name or TOML path (default {DEFAULT_SET}); the other of "
                        f"{DEFAULT_SET} / {THESIS_SET} is shown beside it")
    v.add_argument("--json", help="write the results as JSON")
    v.add_argument("--plot", help="write a Figure 2.17-style plot (PNG)")
    v.add_argument("--curves", help="write the cyclic moment-rotation curves (.png: plot, else JSON)")
    v.add_argument("--no-curves", action="store_true", help="skip the moment-rotation curves")
    v.set_defaults(func=cmd_validate)

    s = sub.add_parser("solve", help="static equilibrium of C5 under one load")
    s.add_argument("--load", required=True, help="e.g. Fx=0,Fy=0,Fz=-49,Mx=0,My=1.8,Mz=0 (N, Nm, K6 axes)")
    s.add_argument("--point", default="K5", choices=["K5", "D", "S5"], help="load point on C5")
    model_opts(s)
    s.add_argument("--json", help="write pose and element forces as JSON")
    s.set_defaults(func=cmd_solve)

    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("target", choices=["model", "platform", "control", "loop", "stability", "faults", "population",
                                      "residual", "close-loop"])
    b.add_argument("--null-seeds", type=int, default=50, help="residual: null records across seeds (default 50)")
    b.add_argument("--quiet", action="store_true", help="residual: no line per case")
    b.add_argument("--rows", help="residual: append each case's row to this JSON-lines file as it finishes")
    b.add_argument("--cases", help="faults: ';'-separated case names (default: every case); "
                                   "residual: the cases whose id contains this")
    b.add_argument("--deadline-ms", type=float, default=15.0, help="faults: the runs' stream deadline [ms]")
    b.add_argument("--out", help="loop: run folder (default a temporary one); close-loop: output folder "
                                 "(default runs/close_loop)")
    b.add_argument("--json")
    b.add_argument("-n", "--n", type=int, default=None,
                   help="model: wrench calls to time (5000); population: specimens (8)")
    b.add_argument("--models", help="control: folder of identified actuator_{1..6}.toml (default: shipped); "
                                    "a calibration.toml there is the controllers' sensor calibration")
    b.add_argument("--calibration", help="control: sensor calibration file (docs/interfaces.md)")
    b.add_argument("--scenarios", help="control: comma list of scenario names (default: all)")
    b.add_argument("--short", action="store_true", help="control, close-loop: the short versions of the "
                                                        "force-control scenarios (as the test suite)")
    b.add_argument("--effects", default="all", help="control: truth-plant effects, e.g. all, none, all,-drift")
    b.add_argument("--seed", type=int, default=0, help="control: seed of the plant's spread and noise")
    b.add_argument("--source", choices=["control", "implant"], default="control",
                   help="close-loop: the rig's recording the residual analysis reads (default control)")
    b.add_argument("--plot", help="control: folder for target-vs-measured plots")
    b.add_argument("--rt", action="store_true", help="loop: " + RT_HELP)
    b.add_argument("--router", action="store_true",
                   help="loop: every process in zenoh client mode through a router process (docs/interfaces.md)")
    b.add_argument("--freq-hz", help="stability: comma list of load-cycle frequencies [Hz] at which the rendering "
                                     "error is measured too (one more x1 run each; default: the files' own only)")
    b.add_argument("--protocol", help="population: each specimen also runs this protocol in lockstep "
                                      "(default: the Moroney statics only)")
    b.add_argument("--implant", choices=["elastomeric", "ball_socket"], help="population: the implant of --protocol")
    b.add_argument("--modes", default="virtual,implant,wrench",
                   help="stability: comma list of the protocol modes to run (default all three)")
    b.set_defaults(func=cmd_bench)

    dm = sub.add_parser("demo", help="the main job: the C5-C6 model in the loop over Zenoh on the simulated rig, range of motion beside its statics and Moroney 1988 (about a minute)")
    dm.add_argument("--out", help="run folder (default runs/demo)")
    dm.add_argument("--deadline-ms", type=float, default=15.0,
                    help="1 kHz stream deadline [ms] (safe hold within 20 ms, as a lab runs it); a shared or "
                         "loaded machine that stalls whole processes needs more (docs/hil.md, \"The demo\")")
    _live_options(dm)
    dm.set_defaults(func=cmd_demo)

    rn = sub.add_parser("run", help="a HIL run of a protocol over Zenoh")
    rn.add_argument("protocol", help="protocol name in protocols/ or a TOML file")
    rn.add_argument("--rig", choices=["sim", "replay"], default="sim")
    rn.add_argument("--replay", help="with --rig replay: the channel CSV to replay")
    rn.add_argument("--model", dest="facets", choices=["cylinder", "hyperellipsoid"], default="cylinder")
    rn.add_argument("--mode", choices=["virtual", "implant", "wrench"])
    rn.add_argument("--implant", choices=["elastomeric", "ball_socket"],
                    help="implant mode, simulated rig: the model implant mounted (default: the protocol's specimen)")
    rn.add_argument("--out", help="run folder (default runs/<protocol>)")
    rn.add_argument("--deadline-ms", type=float, default=15.0, help="1 kHz stream deadline [ms] (safe hold within 20 ms)")
    rn.add_argument("--rt", action="store_true", help=RT_HELP)
    rn.add_argument("--models", help="folder of identified actuator models the controller uses "
                                     "(spinehil identify --out DIR; default the shipped ones; a "
                                     "calibration.toml there is the controller's sensor calibration)")
    rn.add_argument("--calibration", help="sensor calibration file the controller applies (docs/interfaces.md)")
    rn.add_argument("--params", help="vertebra parameter set of the model node (name or TOML; default the "
                                     "shipped one; spinehil residual --report writes an augmented one)")
    _live_options(rn)
    rn.set_defaults(func=cmd_run)

    pl = sub.add_parser("platform", help="Stewart platform kinetostatics")
    pl.add_argument("action", choices=["check"])
    pl.add_argument("--layout", choices=["text_3_4", "table_3_5"], default=None,
                    help="offset-angle layout (open point 4, docs/open_points.md; default: the parameter file's)")
    pl.add_argument("--grid", type=int, default=7, help="grid points per pose axis (n^6 poses)")
    pl.add_argument("--json")
    pl.add_argument("--plot", help="folder for the workspace and manipulability plots")
    pl.add_argument("--write-capability", action="store_true",
                    help="rewrite platform_ctrl/params/wrench_capability.toml (the protocol loader's check)")
    pl.set_defaults(func=cmd_platform)

    c = sub.add_parser("calibrate", help="fit the open points (biofidelic set) on the Moroney cases")
    c.add_argument("dataset", choices=["moroney"])
    c.add_argument("--out", help="parameter set to write (default: the shipped biofidelic.toml)")
    c.add_argument("--json", help="write the fit, residuals and identifiability as JSON")
    c.set_defaults(func=cmd_calibrate)

    cf = sub.add_parser("conformance", help="check a foreign rig, model or controller process against the HIL "
                                            "contract (docs/interfaces.md) over Zenoh")
    cf.add_argument("target", choices=["rig", "model", "controller"])
    cf.add_argument("--key-file", help="the run key (required for authenticated runs; absent: no authentication)")
    cf.add_argument("--run-id", help="the run id, 16 hex digits (default a fresh one, printed: give it to the "
                                     "process, or let it adopt it from the kit's state messages)")
    cf.add_argument("--listen", action="append", help="zenoh endpoint(s) the kit listens on "
                                                      "(default tcp/127.0.0.1:7447 unless --connect is given)")
    cf.add_argument("--connect", action="append", help="zenoh endpoint(s) to connect to")
    cf.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer",
                    help="peer (default) or client: through a router given by --connect")
    cf.add_argument("--rig", default="sim", help="rig name in the key expressions")
    cf.add_argument("--deadline-ms", type=float, default=15.0,
                    help="the deadline the process under test was given [ms]: its hold or fault is due within "
                         "this + 5 ms; a model's latency p99 stays under it")
    cf.add_argument("--duration", type=float, default=2.0, help="seconds per phase (default 2)")
    cf.add_argument("--wait", type=float, default=120.0, help="seconds to wait for the process to answer")
    cf.add_argument("--fault", choices=["safe-flag", "sensors-stop"], default="safe-flag",
                    help="controller: the fault of the last phase (each latches: a fresh controller per fault)")
    cf.add_argument("--json", help="write the results as JSON")
    cf.set_defaults(func=cmd_conformance)

    it = sub.add_parser("implant-test", help="biofidelic implant test in lockstep: the implant's motion and "
                                             "load sharing against the intact and implanted models")
    it.add_argument("protocol", nargs="?", default="implant_siskey", help="an implant-mode protocol (name or TOML)")
    it.add_argument("--implant", choices=["elastomeric", "ball_socket"],
                    help="the model implant on the simulated rig (default: the protocol's specimen)")
    it.add_argument("--effects", default="all", help="plant effects (all, none, 'all,-drift', ...)")
    it.add_argument("--models", help="folder of identified actuator models the controller uses (default: the "
                                     "shipped ones; a calibration.toml there is its sensor calibration)")
    it.add_argument("--calibration", help="sensor calibration file the controller applies (docs/interfaces.md)")
    it.add_argument("--params", help="vertebra parameter set of the model node and the predictions "
                                     "(name or TOML; default the shipped one)")
    it.add_argument("--freq-hz", help="comma list of load-cycle frequencies [Hz], one run each (e.g. 0.5,0.1; "
                                      "default: the protocol's own); the loads stay the protocol's")
    it.add_argument("--cycles", type=int, help="cycles per load segment (default: the protocol's)")
    it.add_argument("--json", help="write the report here (max_error_deg: per motion and frequency)")
    it.set_defaults(func=cmd_implant_test)

    po = sub.add_parser("population", help="N virtual specimens from a parameter spread on Dask: Moroney "
                                           "statics each, a protocol in lockstep each, corridors")
    po.add_argument("protocol", nargs="?", default=None,
                    help="a virtual- or implant-mode protocol (name or TOML); none: the statics only")
    po.add_argument("--n", type=int, default=10, help="number of specimens (default 10)")
    po.add_argument("--implant", choices=["elastomeric", "ball_socket"],
                    help="run the protocol in implant mode with this implant (default: the protocol's mode and specimen)")
    po.add_argument("--spread", default="population_spread",
                    help="spread file (name in vertebra_model/params or TOML path)")
    po.add_argument("--scheduler", help="address of a Dask scheduler, tcp://host:port (default: a local cluster)")
    po.add_argument("--workers", type=int, default=2, help="local cluster: worker processes, 1 thread each (default 2)")
    po.add_argument("--seed", type=int, default=0, help="seed of the specimens' sample (and the rig's noise)")
    po.add_argument("--effects", default="all", help="plant effects of the simulated rig (all, none, ...)")
    po.add_argument("--out", default="runs/population", help="folder for the table, corridors and plots")
    po.set_defaults(func=cmd_population)

    rs = sub.add_parser("residual", help="find the residual between model and measured data, trace it to "
                                         "the effect the model lacks, add it, report before and after")
    rs.add_argument("data", nargs="?", help="channel CSV, MCAP recording of this project or MATLAB .mat file")
    rs.add_argument("--table", choices=["table_4_2", "dmsp20"],
                    help="instead of DATA, a measured static table against the actuator model: the thesis's "
                         "Table 4.2 or the DMSP-20 force map (docs/residual.md, Real measurements)")
    rs.add_argument("--model", required=True, choices=["actuator", "platform", "vertebra"])
    rs.add_argument("--models", help="actuator: folder of actuator_N.toml or one file (default: the "
                                     "identified models); any model: an augmented model written by --report")
    rs.add_argument("--facets", default="cylinder", choices=["cylinder", "hyperellipsoid"], help="vertebra model")
    rs.add_argument("--key-file", help="recording: the run key (default: run.key beside it)")
    rs.add_argument("--allow-unauthenticated", action="store_true",
                    help="recording without a run key: analyse its unauthenticated data anyway (the report says so)")
    rs.add_argument("--json", help="write the report here")
    rs.add_argument("--report", help="folder for plots and the augmented model")
    rs.add_argument("--quiet", action="store_true")
    rs.set_defaults(func=cmd_residual)

    se = sub.add_parser("sensitivity", help="how far each open point moves the validation")
    se.add_argument("--facets", choices=["cylinder", "hyperellipsoid"], default="cylinder")
    se.add_argument("--params", default=DEFAULT_SET, help="parameter set around which to vary")
    se.add_argument("--json")
    se.add_argument("--markdown")
    se.set_defaults(func=cmd_sensitivity)

    idf = sub.add_parser("identify", help="identify the actuators on the test bed (thesis 4.3)")
    which = idf.add_mutually_exclusive_group()
    which.add_argument("--actuator", type=int, default=None, help="actuator 1..6 (default 1)")
    which.add_argument("--all", action="store_true", help="all six actuators (simulated at once)")
    idf.add_argument("--out", default="identified", help="folder for actuator_N.toml and the report")
    idf.add_argument("--effects", default="all", help="truth-plant effects: all, none, or e.g. none,+sensors")
    idf.add_argument("--seed", type=int, default=0, help="seed of the rig's spread and noise")
    idf.add_argument("--hold-s", type=float, default=None, help="p,s,F: hold per pressure step [s] (1.0)")
    idf.add_argument("--step-hold-s", type=float, default=None, help="voltage steps: hold per step [s] (1.5)")
    idf.add_argument("--strokes", type=int, default=None, help="strokes from +20 to -20 mm (21: 2 mm apart)")
    idf.add_argument("--quick", action="store_true", help="short version: 5 / 3 strokes, short holds")
    idf.add_argument("--save-data", action="store_true", help="also write the records as psf.csv, steps.csv (and hysteresis.csv)")
    idf.add_argument("--data", help="fit a measured p,s,F record (channel CSV) instead of simulating")
    idf.add_argument("--steps-data", help="with --data: the voltage-step record; writes the parameter file")
    idf.add_argument("--hysteresis", action="store_true",
                     help="also the force's pressure hysteresis: pressure ramps at 4 strokes (100 s simulated), "
                          "the fit into each model file's [force_hysteresis] (the improved controller compensates it)")
    idf.add_argument("--hysteresis-data", help="with --data and --steps-data: a record of pressure ramps at fixed "
                                               "strokes, fitted as --hysteresis does")
    idf.add_argument("--table-4-2", action="store_true", help="fit the thesis's measured Table 4.2")
    idf.add_argument("--json", help="report file (default OUT/identification.json)")
    idf.set_defaults(func=cmd_identify)
    _common_options(sub)
    return p


# the --help examples of the main commands (argparse epilogs)
EXAMPLES = {
    "demo": ["spinehil demo", "spinehil demo --out runs/my_demo"],
    "run": ["spinehil run pure_moment_flexext --mode virtual",
            "spinehil run implant_siskey --implant elastomeric --out runs/siskey",
            "spinehil run demo_wrench --models identified/   # the lab's own identified actuators"],
    "validate": ["spinehil validate moroney", "spinehil validate moroney --facets cylinder --json moroney.json"],
    "solve": ["spinehil solve --load Fz=-49,My=1.8 --json flexion.json"],
    "bench": ["spinehil bench model", "spinehil bench control --short", "spinehil bench faults --json faults.json"],
    "identify": ["spinehil identify --quick", "spinehil identify --all --out identified/",
                 "spinehil identify --all --hysteresis --out identified/",
                 "spinehil identify --data psf.csv --steps-data steps.csv --out identified/"],
    "residual": ["spinehil residual runs/demo/run.mcap --model actuator --report report/",
                 "spinehil residual record.csv --model vertebra --json residual.json"],
    "implant-test": ["spinehil implant-test", "spinehil implant-test implant_ball_socket --json ball.json"],
    "population": ["spinehil population --n 20", "spinehil population implant_siskey --n 8 --implant elastomeric",
                   "spinehil population --n 1000 --scheduler tcp://10.0.0.5:8786 --out runs/pop1000"],
    "platform": ["spinehil platform check --json platform.json --plot plots/"],
    "conformance": ["spinehil conformance rig --key-file run.key --json rig_conformance.json"],
}


def _common_options(sub: argparse._SubParsersAction) -> None:
    """--quiet on every command, and the examples in each main command's --help."""
    for name, sp in sub.choices.items():
        try:
            sp.add_argument("--quiet", action="store_true",
                            help="no progress bars or progress lines (results are still printed)")
        except argparse.ArgumentError:
            pass                                  # the command declares its own --quiet
        if name in EXAMPLES:
            sp.formatter_class = argparse.RawDescriptionHelpFormatter
            sp.epilog = "examples:\n" + "\n".join(f"  {e}" for e in EXAMPLES[name])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress.set_quiet(getattr(args, "quiet", False))
    try:
        return args.func(args)
    except SpinehilError as exc:
        print(f"spinehil: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""``spinehil bench close-loop``: act on what the residual analysis finds, before and after.

The simulated rig is given errors the shipped identified models do not know
(:data:`RIG_ERRORS`: its load cells miscalibrated); the rig's own
recorded runs are analysed (``spinehil residual --model actuator``), the effects found
are written where they act (:func:`spinehil.residual.augmented.act_on`: the augmented
actuator models, the sensor calibration) and the same runs are repeated with those as
the controller's models (``--models DIR``). Reported, on the truth (not the
miscalibrated sensors):

- tracking: the true leg forces against their targets in a platform force-control
  scenario of ``spinehil bench control`` (RMS over the six legs and the scored time, N);
- the implant test (``spinehil implant-test``, implant mode, lockstep): C5's rotation
  from the measured pose against the implanted model's statics at the same load, the
  largest difference over the extremes (deg).

Rows: the rig as the models know it (no added errors), the rig with the errors and the
shipped models (before), and with the augmented models and calibration (after). Every run
is on a warmed-up rig (:func:`warm_rig`).
Results and the decisions: docs/residual.md "Acting on what is found".
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from spinehil.core.errors import InputError

# the rig's errors the shipped models do not know: every load cell's gain and offset
# (measured = gain * true + offset, per leg)
LOAD_CELL_GAIN = (1.03, 0.97, 1.02, 0.98, 1.03, 0.97)
LOAD_CELL_OFFSET_N = (2.0, -2.0, 1.5, -1.5, 2.5, -2.5)
RIG_TRUTH_OVERRIDES: dict = {}
RIG_ERRORS = {"load_cell_gain": LOAD_CELL_GAIN, "load_cell_offset [N]": LOAD_CELL_OFFSET_N,
              "truth_overrides": RIG_TRUTH_OVERRIDES, "every run": "a warmed-up rig (warm_rig)"}


def warm_rig() -> dict:
    """Truth-file overrides of a warmed-up rig: its muscles' threshold pressures at the warm
    temperature from the start (the drift's end state, eq. of ``platform_ctrl.plant``: p0 x
    (1 + p0_per_K (T_warm - T_cold))) and no drift left: the state the long identification
    saw most. On a cold rig the muscles' force offset would be taken for the load cells'
    (docs/residual.md, "Acting on what is found")."""
    from platform_ctrl.plant import load_truth
    t = load_truth()
    d = t["drift"]
    f = 1.0 + d["p0_per_K"] * (d["T_warm"] - d["T_cold"])
    return {**{f"muscle.{k} [bar]": t["muscle"][k] * f / 1e5 for k in ("p0_minus20", "p0_0", "p0_plus20")},
            "drift.p0_per_K": 0.0}
CONTROL_SCENARIO = "platform_steps_dT2"
SOURCE = "control"           # the recording the residual analysis reads: the force-control run


def rig_errors(on: bool = True):
    """(truth-plant parameters, the load cells' error as a Calibration) of the lab's rig."""
    from platform_ctrl.calibration import Calibration
    from platform_ctrl.plant import load_truth
    if not on:
        return load_truth(overrides=warm_rig()), Calibration.identity(6, "true sensors")
    chans = {f"Q{i + 1}": {"gain": g, "offset": o} for i, (g, o) in enumerate(zip(LOAD_CELL_GAIN,
                                                                                 LOAD_CELL_OFFSET_N))}
    return (load_truth(overrides={**warm_rig(), **RIG_TRUTH_OVERRIDES}),
            Calibration.from_channels(chans, 6, source="the rig's load-cell error (bench close-loop)"))


class Recording:
    """The rig's sensors as read (and the valve command of the interval ending there), a
    channel CSV (``spinehil.core.channels``) for ``spinehil residual``."""

    def __init__(self):
        self.rows: list[np.ndarray] = []

    def add(self, t: float, u: np.ndarray, meas) -> None:
        self.rows.append(np.concatenate([[t], u, meas.p, meas.s, meas.Q]))

    def write(self, path: str | Path) -> str:
        from spinehil.core.channels import write_csv
        a = np.array(self.rows)
        n = (a.shape[1] - 1) // 4
        ch = {"t": a[:, 0]}
        for j, q in enumerate("upsQ"):
            for i in range(n):
                ch[f"{q}{i + 1}"] = a[:, 1 + j * n + i]
        write_csv(ch, path)
        return str(path)


def run_control(models, calibration, lead_s, rig_on: bool, short: bool, record: Recording | None = None,
                seed: int = 0) -> dict:
    """The tracking scenario on the rig (improved controller); its true and measured RMS [N]."""
    from platform_ctrl.plant import Effects
    from platform_ctrl.scenarios import metrics, run_scenario, scenarios
    truth, err = rig_errors(rig_on)
    scn = scenarios(short)[CONTROL_SCENARIO]
    run = run_scenario(scn, "improved", models, Effects(), seed=seed, truth=truth, sensor_error=err,
                       calibration=calibration, lead_s=lead_s,
                       on_sample=None if record is None else record.add)
    m = metrics(scn, run, Effects(), seed)
    return {"scenario": scn.name, "true_rms_error_N": m["true_rms_error_N"], "true_max_error_N": m["true_max_error_N"],
            "measured_rms_error_N": m["rms_error_N"], "safe_state_events": m["safe_state_events"]}


def run_implant(models, calibration, rig_on: bool, record: Recording | None = None, seed: int = 0) -> dict:
    """The implant test (implant_siskey, lockstep) on the rig; its largest rotation error [deg]."""
    from spinehil.implant_run import implant_test
    truth, err = rig_errors(rig_on)

    def watch(ls):
        r = ls.rig.rig
        record.add(r.time, np.asarray(r.u_last, float), r.last)
    try:
        res = implant_test("implant_siskey", effects="all", seed=seed,
                           hil_options={"models": models, "calibration": calibration, "rig_truth": truth,
                                        "rig_sensor_error": err},
                           watch=None if record is None else watch)
    except InputError as exc:                       # the run ended in the safe state: that is the result
        return {"protocol": "implant_siskey", "rotation_error_deg_max": None, "safe_state": str(exc)}
    return {"protocol": res["protocol"], "rotation_error_deg_max": res["rotation_error_deg_max"], "safe_state": None}


def bench_close_loop(out: str | Path, short: bool = False, progress=None, seed: int = 0,
                     source: str = SOURCE) -> dict[str, Any]:
    """Before/after on the rig's own runs (module docstring); writes OUT/*.csv (the
    recordings), OUT/residual.json and OUT/augmented/ (the models the second runs use).
    ``source``: the recording the residual analysis reads, ``control`` or ``implant``."""
    if source not in ("control", "implant"):
        raise InputError(f"close-loop: source {source!r}, expected control or implant")
    from platform_ctrl.actuator_model import load_identified
    from platform_ctrl.calibration import load_for
    from spinehil.bench import machine
    from spinehil.core.files import write_json
    from spinehil.residual.analysis import legacy_view, run as residual_run
    from spinehil.residual.augmented import act_on

    say = progress or (lambda msg: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shipped = load_identified()
    res: dict[str, Any] = {"machine": machine(), "rig_errors": RIG_ERRORS, "short": short, "seed": seed,
                           "control_scenario": CONTROL_SCENARIO, "rows": {}, "wall_s": {}}

    def timed(key, fn):
        t0 = time.perf_counter()
        say(f"{key} ...")
        r = fn()
        res["wall_s"][key] = time.perf_counter() - t0
        return r

    rec_c, rec_i = Recording(), Recording()
    rows = res["rows"]
    rows["nominal rig, shipped models"] = {
        "control": timed("control, nominal rig", lambda: run_control(shipped, None, None, False, short, seed=seed)),
        "implant": timed("implant, nominal rig", lambda: run_implant(shipped, None, False, seed=seed))}
    rows["rig errors, shipped models (before)"] = {
        "control": timed("control, before", lambda: run_control(shipped, None, None, True, short, rec_c, seed)),
        "implant": timed("implant, before", lambda: run_implant(shipped, None, True, rec_i, seed))}
    files = {"control": rec_c.write(out / "control_before.csv"), "implant": rec_i.write(out / "implant_before.csv")}
    res["recordings"] = files
    # the residual analysis of the rig's own recording of the force-control run
    rep, raw, base = timed("residual analysis", lambda: residual_run(files[source], "actuator"))
    aug = out / "augmented"
    written = act_on(legacy_view(raw)["found"], "actuator", aug, base.model_files, files[source],
                     report_effects=rep["effects"])
    write_json(out / "residual.json", rep)
    res["residual"] = {"data": files[source], "verdict": rep["verdict"],
                       "effects": [{"description": e["description"], "level": e["level"], "kind": e["kind"],
                                    "terms": [{"target": t["target"], "parameters": t["parameters"]}
                                              for t in e["terms"]],
                                    "channels": e["channels"]} for e in rep["effects"]],
                       "written": written}
    models = load_identified(aug)
    cal = load_for(aug)                  # the sensor calibration, the valves' dead bands and delays
    res["after_uses"] = {"calibration": None if cal is None else cal.source,
                         "lead_s": 0.0 if cal is None else cal.lead_s,
                         "dead_bands_V": None if cal is None or cal.dead_band is None else
                         [None if not np.isfinite(c) else [float(c), float(w)] for c, w in cal.dead_band]}
    rows["rig errors, augmented models (after)"] = {
        "control": timed("control, after", lambda: run_control(models, cal, None, True, short, seed=seed)),
        "implant": timed("implant, after", lambda: run_implant(models, cal, True, seed=seed))}
    return res


def format_close_loop(res: dict) -> str:
    lines = [f"rig errors: load cells gain {list(LOAD_CELL_GAIN)}, offset {list(LOAD_CELL_OFFSET_N)} N; "
             f"truth {RIG_TRUTH_OVERRIDES}",
             f"residual on {res['residual']['data']}: {res['residual']['verdict']}: "
             + "; ".join(e["description"] for e in res["residual"]["effects"]),
             f"after: calibration {res['after_uses']['calibration']}, target preview {res['after_uses']['lead_s']:.4g} s, "
             f"dead bands {res['after_uses']['dead_bands_V']}",
             f"{'':40s} {'tracking true RMS [N]':>22s} {'(measured) [N]':>15s} {'implant rot. error [deg]':>25s}"]
    for name, r in res["rows"].items():
        c, i = r["control"], r["implant"]
        rot = (f"{i['rotation_error_deg_max']:25.3f}" if i["rotation_error_deg_max"] is not None
               else f"{'safe state':>25s}")
        lines.append(f"{name:40s} {c['true_rms_error_N']:22.3f} {c['measured_rms_error_N']:15.3f} {rot}")
        if i.get("safe_state"):
            lines.append(f"{'':40s} ({i['safe_state']})")
    lines.append(f"({res['control_scenario']}{' short' if res['short'] else ''}, improved controller; "
                 f"implant_siskey in lockstep)")
    return "\n".join(lines)

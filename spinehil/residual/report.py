"""``spinehil residual``: run the analysis on a data file and report it (JSON, text, plots).

JSON (other checks read it)::

    {"model": "actuator", "data": PATH, "samples": N, "sample_period_s": dt,
     "before": {"rms": ..., "unit": "N", "channel": "Q1", "channels": {CH: {"rms", "unit"}}},
     "after":  {"rms": ..., "unit": "N", "channel": "Q1", "channels": {...}},
     "effects": [{"name": "transport_delay", "parameters": {"delay_s": 0.012, ...},
                  "explained_fraction": 0.81, "confidence": 0.99, "channels": {CH: {...}}}],
     "held_out": {"start_s": ..., "end_s": ...}, "fit": {"start_s": ..., "end_s": ...},
     "verdict": "effect found" | "no missing effect" | "unexplained structure",
     "stop": "why the search stopped (which test)", "noise": {CH: {...}},
     "located": {CH: structure left after the effects found}, "located_before": {the same before},
     "unexplained_structure_remains": bool,
     "candidates": [[round 1 ranking], ...], "augmented_model": [files]}

``before``/``after`` are held-out RMS values in the report's units (N, Nm,
bar); the top-level figure is the channel whose residual carried most above
its noise before (``channel``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinehil.residual import analysis, baselines, data as rdata
from spinehil.residual.effects import EFFECTS


def run(path: str, model: str, models: str | None = None, key_file: str | None = None,
        facets: str = "cylinder", progress=None) -> tuple[dict, dict, baselines.Baseline]:
    """Load, check, predict and analyse DATA with ``model``; returns (report, raw analysis, baseline)."""
    ch = rdata.load(path, key_file)
    ds = rdata.check(ch, model)
    base = baselines.build(model, ds, models, facets)
    if progress:
        progress(f"{ds.source}: {len(ds.t)} samples at {ds.dt * 1e3:.3f} ms, model {model} "
                 f"({len(base.outputs)} output channels)")
    res = analysis.analyse(base, ds.ch, progress=progress)
    return summarise(res, base, model, ds), res, base


def _gain(c: dict) -> float:
    """How many times an effect lowered a channel's held-out RMS (its report entry)."""
    return c["rms_before"] / max(c["rms_after"], 1e-300)


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r ** 2)))


def summarise(res: dict, base: baselines.Baseline, model: str, ds) -> dict:
    ho, fit = res["held_out"], res["fit"]
    chans = res["chans"]
    sig = res["sigma"]
    bch = {k: {"rms": _rms(res["before"][k][ho]) * c.out.scale, "unit": c.out.unit} for k, c in chans.items()}
    ach = {k: {"rms": _rms(c.r[ho]) * c.out.scale, "unit": c.out.unit} for k, c in chans.items()}
    # the headline channel: largest excess over its noise before
    excess = {k: _rms(res["before"][k][ho]) / sig[k] for k in chans}
    top = max(excess, key=excess.get)
    if res["found"]:
        top = max(res["found"][0]["channels"].items(), key=lambda kv: _gain(kv[1]))[0]
    effects = []
    for f in res["found"]:
        params: dict = {}
        e = EFFECTS[f["name"]]
        for cn, c in sorted(f["channels"].items(), key=lambda kv: -_gain(kv[1])):
            if c.get("hyper_key"):
                key = c["hyper_key"].replace(" [", "_").replace("]", "").replace("/", "_per_")
                key = {"delay_s": "delay_s", "tau_s": "tau_s", "f_Hz": "f_Hz"}.get(key, key)
                params.setdefault(key, c["hyper"])
        params["coefficients"] = {cn: c["coefficients"] for cn, c in f["channels"].items()}
        main = max(f["channels"].values(), key=_gain)
        conf = main["confidence"]                 # on the channel it explains best (per channel below)
        effects.append({"name": f["name"], "parameters": params, "explained_fraction": f["explained_fraction"],
                        "confidence": conf, "score": f["score"], "explanatory": e.explanatory,
                        "channels": {cn: {k: v for k, v in c.items() if k != "coefficients_si"}
                                     for cn, c in f["channels"].items()}})
    if res["found"]:
        verdict = "effect found"
    elif not res["structured"]:
        verdict = "no missing effect"
    else:
        verdict = "unexplained structure"
    t = base.t
    return {
        "model": model, "data": ds.source, "samples": len(t), "sample_period_s": ds.dt,
        "model_files": base.model_files,
        "before": {"rms": bch[top]["rms"], "unit": bch[top]["unit"], "channel": top, "channels": bch},
        "after": {"rms": ach[top]["rms"], "unit": ach[top]["unit"], "channel": top, "channels": ach},
        "effects": effects,
        "held_out": {"start_s": float(t[ho.start]), "end_s": float(t[ho.stop - 1])},
        "fit": {"start_s": float(t[fit.start]), "end_s": float(t[fit.stop - 1])},
        "verdict": verdict, "stop": res["stop"],
        "noise": res["final_noise"], "noise_before": res["initial_noise"],
        "located": res["detectors"],
        "located_before": res["detectors_before"],
        "unexplained_structure_remains": bool(res["structured"]),
        "excluded_channels": res["excluded"],
        "candidates": res["rounds"],
    }


def format_text(rep: dict) -> str:
    L = [f"residual analysis: {rep['model']} model on {rep['data']} ({rep['samples']} samples, "
         f"{rep['sample_period_s'] * 1e3:.3g} ms)",
         f"fit block {rep['fit']['start_s']:.1f}-{rep['fit']['end_s']:.1f} s, held out "
         f"{rep['held_out']['start_s']:.1f}-{rep['held_out']['end_s']:.1f} s (in time, no shuffling)"]
    b, a = rep["before"], rep["after"]
    L.append(f"held-out RMS on {b['channel']}: before {b['rms']:.4g} {b['unit']}, after {a['rms']:.4g} "
             f"{a['unit']} ({b['rms'] / max(a['rms'], 1e-300):.1f}x)")
    for e in rep["effects"]:
        ps = {k: v for k, v in e["parameters"].items() if k != "coefficients"}
        L.append(f"  effect: {e['name']} {ps} explains {100 * e['explained_fraction']:.1f} % of its channels' "
                 f"held-out residual (confidence {e['confidence']:.3f}); channels "
                 + ", ".join(f"{cn} {c['rms_before']:.4g} -> {c['rms_after']:.4g} {c['unit']}"
                             for cn, c in e["channels"].items()))
    for cn, d in rep.get("excluded_channels", {}).items():
        L.append(f"  channel {cn} not searched: {d['reason']} ({d['prediction_noise']:.3g} against "
                 f"{d['sensor_noise']:.3g} {d['unit']})")
    L.append(f"verdict: {rep['verdict']}; search stopped: {rep['stop']}")
    for cn, d in rep["located"].items():
        lag = d["lagged"][0] if d["lagged"] else None
        reg = d["regime"][0] if d["regime"] else None
        L.append(f"  unexplained structure on {cn}: correlation time {d['correlation_time_s']:.3g} s"
                 + (f"; strongest lagged correlation {lag['corr']:+.2f} with {lag['signal']} at lag "
                    f"{lag['lag_s'] * 1e3:+.0f} ms" if lag else "")
                 + (f"; regime {reg['regime']} (F = {reg['F']:.0f}, mean {reg['mean_there']:+.3g} {reg['unit']})"
                    if reg else "")
                 + f"; correlation with time {d['time_corr']:+.2f}")
    return "\n".join(L)


def plots(rep: dict, res: dict, base: baselines.Baseline, out: str | Path) -> list[str]:
    """Residual against each effect's explanatory variable before and after, and time
    histories of measured, model and augmented model on the held-out block."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    ho = res["held_out"]
    chans = res["chans"]
    t = base.t
    step = max(1, (ho.stop - ho.start) // 3000)
    idx = np.arange(ho.start, ho.stop, step)
    prev = {k: v.copy() for k, v in res["before"].items()}
    for n, f in enumerate(res["found"], start=1):
        e = EFFECTS[f["name"]]
        fig, axes = plt.subplots(1, len(f["channels"]), figsize=(5 * len(f["channels"]), 4), squeeze=False)
        for ax, (cn, c) in zip(axes[0], f["channels"].items()):
            ch = chans[cn]
            xv = _explanatory(e.explanatory, ch, base)
            sc = ch.out.scale
            ax.plot(xv[idx], prev[cn][idx] * sc, ".", ms=2, alpha=0.5, label="before")
            ax.plot(xv[idx], ch.r[idx] * sc, ".", ms=2, alpha=0.5, label="after all effects")
            ax.set_xlabel(e.explanatory)
            ax.set_ylabel(f"residual {cn} [{ch.out.unit}]")
            ax.set_title(f"{f['name']} on {cn}")
            ax.legend()
        fig.tight_layout()
        p = out / f"effect_{n}_{f['name']}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(str(p))
    shown = list(rep["effects"][0]["channels"]) if rep["effects"] else [rep["before"]["channel"]]
    fig, axes = plt.subplots(len(shown), 1, figsize=(10, 3 * len(shown)), squeeze=False)
    for ax, cn in zip(axes[:, 0], shown):
        ch = chans[cn]
        sc = ch.out.scale
        ax.plot(t[idx], ch.out.y[idx] * sc, "k", lw=0.8, label="measured")
        ax.plot(t[idx], ch.out.yhat[idx] * sc, "C0", lw=0.8, label="model")
        ax.plot(t[idx], ch.yhat[idx] * sc, "C3--", lw=0.8, label="augmented model")
        ax.set_ylabel(f"{cn} [{ch.out.unit}]")
        ax.legend(loc="upper right")
    axes[-1, 0].set_xlabel("t [s] (held-out block)")
    fig.tight_layout()
    p = out / "time_history.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    files.append(str(p))
    return files


def _explanatory(what: str, ch, base) -> np.ndarray:
    o = ch.out
    if what == "time":
        return base.t
    if what == "model prediction":
        return o.yhat * o.scale
    if what in ("model rate", "valve input rate"):
        return baselines.smooth_derivative(o.yhat, base.dt) * o.scale
    if what == "velocity":
        return o.v
    if what == "compression x displacement":
        return (base.load if base.load is not None else 0.0) * o.x
    if what == "supply pressure":
        return base.signals.get("psup", base.t)
    return o.x

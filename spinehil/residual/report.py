"""``spinehil residual --report DIR``: the plots of an analysis (the report itself, its JSON
and text, are :func:`spinehil.residual.analysis.summarise` and ``format_text``; the files the
effects found change are :func:`spinehil.residual.augmented.act_on`'s).

:func:`plots` reads the first library's view of the raw result
(:func:`spinehil.residual.analysis.legacy_view`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinehil.residual import baselines
from spinehil.residual.effects import EFFECTS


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

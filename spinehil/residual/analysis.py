"""Find the residual, trace it to an effect the model lacks, add it, report before and after.

1. The current model runs on the measured inputs (:mod:`.baselines`); the
   residual r = y - yhat of each output channel.
2. The record is split in time: the first ``FIT_FRACTION`` fits, the rest is
   held out (no shuffling: the held-out block also tests extrapolation in time).
3. Every candidate effect of :mod:`.effects` is fitted to every channel it can
   act on (hyper-parameter on its grid, shared by the channels, chosen on the
   fitting block; coefficients by least squares on the fitting block) and
   scored on the held-out block: the drop of the held-out sum of squares in
   units of each channel's noise variance (a chi-square), minus a BIC penalty
   k ln(n_held_out) per channel it acts on. It acts on a channel only where
   that is positive.
4. The best effect is added if its score is positive and it explains at least
   ``MIN_EXPLAINED`` of the held-out residual of its channels; then the search
   repeats on what remains, up to ``MAX_EFFECTS``. It stops when no candidate
   passes, and says whether what remains is noise: per channel, the residual's
   RMS against the noise level (second differences) and the Ljung-Box test on
   its autocorrelation.
5. Generic detectors locate structure the library does not explain: residual
   autocorrelation, correlation with lagged inputs and states and with time,
   and per operating regime (quartiles of each signal, sign of each rate).

Noise variance of a channel: var(second difference of r) / 6 on the fitting
block (exact for white noise, blind to slow structure).
"""

from __future__ import annotations

import math

import numpy as np

from spinehil.residual.baselines import Baseline, Output
from spinehil.residual.effects import EFFECTS, Effect, applicable, hyper_unit

FIT_FRACTION = 0.7
MIN_EXPLAINED = 0.05        # an effect must explain >= 5 % of its channels' held-out residual
MAX_EFFECTS = 4
NOISE_RATIO = 1.3           # residual RMS within 1.3 x the noise level ...
LJUNG_BOX_P = 0.01          # ... and no autocorrelation at 1 %: noise
INPUT_EFFECTS = ("transport_delay", "valve_dynamics", "supply_variation")
EIV_RATIO = 2.0             # prediction noise > 2 x the sensor's own: errors in variables, not searched


def noise_sigma(r: np.ndarray) -> float:
    """Noise standard deviation from second differences: sqrt(var(d2 r) / 6)."""
    d2 = np.diff(r, 2)
    return float(math.sqrt(max(np.var(d2) / 6.0, 1e-300)))


def ljung_box(r: np.ndarray, lags: int = 20, max_n: int = 4000) -> tuple[float, float]:
    """Ljung-Box Q and its p-value on r decimated to at most ``max_n`` samples."""
    from scipy.stats import chi2
    step = max(1, len(r) // max_n)
    x = r[::step] - np.mean(r[::step])
    n = len(x)
    den = float(x @ x) or 1e-300
    acf = np.array([float(x[:-k] @ x[k:]) / den for k in range(1, lags + 1)])
    Q = n * (n + 2) * float(np.sum(acf ** 2 / (n - np.arange(1, lags + 1))))
    return Q, float(chi2.sf(Q, lags))


def _lag1(r: np.ndarray) -> float:
    x = r - r.mean()
    d = float(x @ x)
    return float(x[:-1] @ x[1:]) / d if d > 0 else 0.0


class _Channel:
    """One output channel during the search: its current prediction and noise level."""

    def __init__(self, out: Output, base: Baseline, data_channels: dict):
        self.out = out
        self.yhat = out.yhat.copy()
        self.inputs: list = []            # accepted input effects [(name, h)]
        self.outputs: list = []           # accepted output effects [(Effect, h, report entry)]
        self.cols: list = []              # their columns on the base: [(Effect, h, entry, X)]
        self.base_in = None               # prediction with the accepted input effects
        self.base = base
        self.data_channels = data_channels

    def base_ctx(self) -> dict:
        """The context on the prediction with the accepted input effects only (the base
        every output effect's columns are taken on: they are fitted jointly)."""
        o = self.out
        base_in = self.base_in if self.base_in is not None else o.yhat
        return dict(self.ctx(), yhat=base_in,
                    yfeat=base_in if o.yfeat is None else o.yfeat + (base_in - o.yhat))

    def joint(self, X_new: np.ndarray | None, fixed_new: bool, fit: slice) -> tuple[np.ndarray, np.ndarray]:
        """The prediction with the accepted output effects and a candidate's columns X_new,
        every free coefficient fitted jointly on the fitting block; (prediction, all free
        coefficients, the candidate's last)."""
        o = self.out
        base_in = self.base_in if self.base_in is not None else o.yhat
        pred = base_in.copy()
        free = []
        for e, h, c, X in self.cols:
            if e.coef_names:
                free.append(X)
            else:
                pred = pred + X @ np.ones(X.shape[1])
        if X_new is not None:
            if fixed_new:
                pred = pred + X_new @ np.ones(X_new.shape[1])
            else:
                free.append(X_new)
        coef = np.zeros(0)
        if free:
            A = np.hstack(free)
            coef = np.linalg.lstsq(A[fit], (o.y - pred)[fit], rcond=None)[0]
            pred = pred + A @ coef
        return pred, coef

    def has(self, name: str) -> bool:
        return any(n == name for n, _ in self.inputs) or any(e.name == name for e, _, _ in self.outputs)

    def ctx(self) -> dict:
        o = self.out
        def resim(extra, o=o, acc=tuple(self.inputs)):
            return o.resim(list(acc) + list(extra))
        yfeat = self.yhat if o.yfeat is None else o.yfeat + (self.yhat - o.yhat)
        return {"t": self.base.t, "dt": self.base.dt, "yhat": self.yhat, "yfeat": yfeat, "x": o.x, "v": o.v,
                "load": self.base.load if self.base.load is not None else np.zeros_like(o.x),
                "resim": resim if o.resim is not None else None, "channels": self.data_channels}

    @property
    def r(self) -> np.ndarray:
        return self.out.y - self.yhat


def _fit_effect(e: Effect, chans: dict[str, _Channel], fit: slice, ho: slice, sigma: dict, kind: str) -> dict | None:
    """Fit ``e`` to every channel it can act on; score it on the held-out block (module doc).
    The hyper-parameter is chosen per channel on the fitting block (a delay of the valve
    input must not be pulled toward zero by a force channel that has none)."""
    use = {n: c for n, c in chans.items() if applicable(e, c.out.group, kind, c.ctx()) and not c.has(e.name)}
    if not use:
        return None
    n_ho = ho.stop - ho.start
    pen = max(e.n_params, 1) * math.log(n_ho)
    channels, score, drop_sum, before_sum = {}, 0.0, 0.0, 0.0
    for n, c in use.items():
        ctx = c.base_ctx()
        grid = [None] if e.hyper is None else list(e.grid(ctx))
        y = c.out.y
        fixed = not e.coef_names

        def trial(h):
            X = e.features(ctx, h)
            pred, coef = c.joint(X, fixed, fit)
            return float(np.sum((y - pred)[fit] ** 2)) / sigma[n] ** 2, X, pred, coef

        trials, best = [], None
        for h in grid:
            sse_fit, X, pred, coef = trial(h)
            trials.append(sse_fit)
            if best is None or sse_fit < best[0]:
                best = (sse_fit, h, X, pred, coef, len(trials) - 1)
        _, h, X, pred, coef, h_idx = best
        if e.hyper is not None and len(grid) > 2:
            # refine between the neighbours of the best grid value (log scale, bounded)
            from scipy.optimize import minimize_scalar
            lo, hi = grid[max(h_idx - 1, 0)], grid[min(h_idx + 1, len(grid) - 1)]
            opt = minimize_scalar(lambda lh: trial(math.exp(lh))[0], bounds=(math.log(lo), math.log(hi)),
                                  method="bounded", options={"xatol": 1e-3})
            if opt.fun < best[0]:
                h = math.exp(opt.x)
                _, X, pred, coef = trial(h)
        k_new = 0 if fixed else X.shape[1]
        coef_new = coef[len(coef) - k_new:] if k_new else np.ones(X.shape[1])
        before = float(np.sum(c.r[ho] ** 2))
        after = float(np.sum((y - pred)[ho] ** 2))
        d_chi2 = (before - after) / sigma[n] ** 2
        if d_chi2 - pen <= 0:
            continue
        score += d_chi2 - pen
        drop_sum += d_chi2
        before_sum += before / sigma[n] ** 2
        channels[n] = _describe(e, c, h, X, coef_new, (y - pred)[fit], fit, ho, before, after, grid, trials, h_idx)
    if not channels:
        return {"name": e.name, "score": 0.0, "explained_fraction": 0.0, "channels": {}}
    return {"name": e.name, "score": score, "explained_fraction": drop_sum / before_sum, "channels": channels}


def _describe(e, ch: _Channel, h, X, coef, rf, fit, ho, before, after, grid, trials, h_idx) -> dict:
    """Parameters with standard errors (least squares on the candidate's own columns, inflated
    for the fit residual rf's autocorrelation), the hyper-parameter's interval on its grid,
    and the held-out F test."""
    from scipy.stats import f as fdist
    nf = fit.stop - fit.start
    rho = min(max(_lag1(rf), 0.0), 0.999)
    infl = (1 + rho) / (1 - rho)
    s2 = float(rf @ rf) / max(nf - X.shape[1], 1)
    k = max(e.n_params, 1)
    se = np.zeros(0)
    if e.coef_names:
        try:
            cov = s2 * infl * np.linalg.inv(X[fit].T @ X[fit])
            se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        except np.linalg.LinAlgError:
            se = np.full(len(coef), np.nan)
    n_ho = ho.stop - ho.start
    n_eff = max(n_ho / infl, k + 2)
    F = ((before - after) / k) / max(after / (n_eff - k), 1e-300)
    conf = float(fdist.cdf(F, k, n_eff - k)) if F > 0 else 0.0
    out = {"role": "input" if (e.name in INPUT_EFFECTS and ch.out.resim is not None) else "output",
           "coefficients": {nm: _report(nm, c, ch.out) for nm, c in zip(e.coef_names, coef)},
           "stderr": {nm: _report(nm, s, ch.out) for nm, s in zip(e.coef_names, se)},
           "coefficients_si": [float(c) for c in coef],
           "rms_before": math.sqrt(before / n_ho) * ch.out.scale,
           "rms_after": math.sqrt(after / n_ho) * ch.out.scale,
           "unit": ch.out.unit, "confidence": conf}
    if e.hyper:
        out["hyper_key"] = hyper_unit(e, ch.out.group)
        out["hyper"] = float(h)
        tr = np.asarray(trials)          # normalised fit SSE per grid value: the 2-sigma interval
        ok = np.flatnonzero(tr <= tr[h_idx] + 4.0 * infl)
        out["hyper_interval"] = [float(grid[ok.min()]), float(grid[ok.max()])]
    return out


def _report(name: str, value: float, out: Output) -> float:
    """Coefficients in SI; an offset (in the channel's unit) goes to the report's unit."""
    return float(value) * (out.scale if name in ("offset", "amplitude") and out.group == "pressure" else 1.0)


def _accept(e: Effect, res: dict, chans: dict[str, _Channel], fit: slice) -> None:
    """Add the effect to its channels, then refit the coefficients of every output effect of
    each such channel jointly on the fitting block (backfitting: two effects found one after
    the other would otherwise keep the first one's share of the second)."""
    for n, c in res["channels"].items():
        ch = chans[n]
        h = c.get("hyper")
        if c["role"] == "input":
            ch.inputs.append((e.name, h))
        else:
            ch.outputs.append((e, h, c))
        _rebuild(ch, fit)


def _rebuild(ch: _Channel, fit: slice) -> None:
    o = ch.out
    ch.base_in = o.resim(list(ch.inputs)) if ch.inputs else o.yhat
    ctx = ch.base_ctx()
    ch.cols = [(e, h, c, e.features(ctx, h)) for e, h, c in ch.outputs]
    ch.yhat, coef = ch.joint(None, False, fit)
    k = 0
    for e, h, c, X in ch.cols:
        if e.coef_names:
            cc = coef[k:k + X.shape[1]]
            k += X.shape[1]
            c["coefficients_si"] = [float(v) for v in cc]
            c["coefficients"] = {nm: _report(nm, v, o) for nm, v in zip(e.coef_names, cc)}


def _noise_test(chans: dict[str, _Channel], ho: slice, sigma: dict) -> dict:
    out = {}
    for n, c in chans.items():
        r = c.r[ho]
        rms = float(np.sqrt(np.mean(r ** 2)))
        Q, p = ljung_box(r)
        ratio = rms / sigma[n]
        out[n] = {"rms": rms * c.out.scale, "noise_rms": sigma[n] * c.out.scale, "unit": c.out.unit,
                  "ratio": ratio, "ljung_box_Q": Q, "ljung_box_p": p,
                  "noise": bool(ratio <= NOISE_RATIO and p > LJUNG_BOX_P)}
    return out


def detectors(base: Baseline, chans: dict[str, _Channel], ho: slice, only: list[str] | None = None) -> dict:
    """Generic structure detectors on the held-out residual of each channel (or ``only``)."""
    res = {}
    lag_max = int(round(0.2 / base.dt))
    lags = np.unique(np.linspace(-lag_max, lag_max, 41).astype(int))
    sig = dict(base.signals)
    for n, c in chans.items():
        if only is not None and n not in only:
            continue
        r = c.r[ho]
        r0 = r - r.mean()
        sr = float(np.sqrt(r0 @ r0)) or 1e-300
        x = r0
        acf = [float(x[:-k] @ x[k:]) / (sr ** 2) for k in range(1, min(len(x) // 4, 5 * lag_max))]
        below = [k for k, a in enumerate(acf, start=1) if a < 1 / math.e]
        corr_time = (below[0] if below else len(acf)) * base.dt
        best_lag = []
        n_all = len(base.t)
        idx = np.arange(ho.start, ho.stop)
        for name, s in {**sig, f"{n} model": c.yhat}.items():
            bestc, bestL = 0.0, 0
            for L in lags:
                j = np.clip(idx - L, 0, n_all - 1)
                v = s[j] - np.mean(s[j])
                sv = float(np.sqrt(v @ v))
                if sv == 0:
                    continue
                cc = float(r0 @ v) / (sr * sv)
                if abs(cc) > abs(bestc):
                    bestc, bestL = cc, L
            best_lag.append({"signal": name, "lag_s": float(bestL * base.dt), "corr": bestc})
        best_lag.sort(key=lambda d: -abs(d["corr"]))
        regimes = []
        for name, s in sig.items():
            if name == "t":
                continue
            sv = s[ho]
            if name.startswith("d") and "/dt" in name:
                labels = np.where(sv >= 0, 1, 0)
                names = [f"{name} < 0", f"{name} >= 0"]
            else:
                q = np.percentile(sv, [25, 50, 75])
                labels = np.searchsorted(q, sv)
                names = [f"{name} quartile {i + 1}" for i in range(4)]
            means = [float(r[labels == i].mean()) if np.any(labels == i) else 0.0 for i in range(len(names))]
            counts = [int(np.sum(labels == i)) for i in range(len(names))]
            between = sum(m_ ** 2 * k for m_, k in zip(means, counts)) - len(r) * float(r.mean()) ** 2
            within = float(np.sum((r - np.array(means)[labels]) ** 2))
            dfb, dfw = len(names) - 1, max(len(r) - len(names), 1)
            F = (between / dfb) / max(within / dfw, 1e-300)
            worst = int(np.argmax(np.abs(np.array(means) - r.mean())))
            regimes.append({"signal": name, "F": float(F), "regime": names[worst],
                            "mean_there": means[worst] * c.out.scale, "unit": c.out.unit})
        regimes.sort(key=lambda d: -d["F"])
        tt = base.t[ho]
        ct = float(np.corrcoef(r, tt)[0, 1]) if np.std(r) > 0 else 0.0
        res[n] = {"correlation_time_s": corr_time, "lagged": best_lag[:3], "regime": regimes[:2],
                  "time_corr": ct}
    return res


def analyse(base: Baseline, data_channels: dict, fit_fraction: float = FIT_FRACTION,
            max_effects: int = MAX_EFFECTS, progress=None) -> dict:
    """The whole search on one baseline; returns the report (see :mod:`spinehil.residual.report`)."""
    n = len(base.t)
    split = int(round(fit_fraction * n))
    fit, ho = slice(0, split), slice(split, n)
    chans = {k: _Channel(o, base, data_channels) for k, o in base.outputs.items()}
    sigma = {k: noise_sigma(c.r[fit]) for k, c in chans.items()}
    # Errors in variables: where the noise the prediction inherits from the measured inputs
    # (through a stiff model: ~1 N per micrometre of pose on the segment's forces) exceeds
    # the channel's own sensor noise EIV_RATIO times over, a nonlinear model's bias under
    # that noise (E W(x + n) != W(x): facets, ligament toe) is structure no effect of
    # the library has, and it mimics one; such channels are reported, not searched. (Only
    # for models nonlinear at the noise scale: the segment's contacts; the actuator's force
    # polynomial and the platform's J^T are smooth there, and the leave-one-out features
    # already keep linear input noise from looking like an effect.)
    excluded = {}
    for k, c in list(chans.items()) if base.eiv_sensitive else []:
        s_pred, s_meas = noise_sigma(c.out.yhat[fit]), noise_sigma(c.out.y[fit])
        if s_pred > EIV_RATIO * s_meas:
            excluded[k] = {"prediction_noise": s_pred * c.out.scale, "sensor_noise": s_meas * c.out.scale,
                           "unit": c.out.unit,
                           "reason": f"the prediction's noise from the measured inputs is {s_pred / s_meas:.1f} x "
                                     f"the sensor's own (errors in variables): not searched"}
            del chans[k]
    if not chans:
        from spinehil.core.errors import InputError
        raise InputError("every output channel's prediction is dominated by the noise of the measured "
                         "inputs (errors in variables); the data cannot support an answer")
    before = {k: c.r.copy() for k, c in chans.items()}
    initial_noise = _noise_test(chans, ho, sigma)
    structured0 = [k for k, v in initial_noise.items() if not v["noise"]]
    det_before = detectors(base, chans, ho, only=structured0) if structured0 else {}
    found, rounds = [], []
    stop = None
    for it in range(max_effects):
        cands = []
        for e in EFFECTS.values():              # (an effect found may still join more channels)
            res = _fit_effect(e, chans, fit, ho, sigma, base.kind)
            if res is not None:
                cands.append(res)
        cands.sort(key=lambda d: -d["score"])
        rounds.append([{"name": c["name"], "score": c["score"], "explained_fraction": c["explained_fraction"],
                        "channels": sorted(c["channels"])} for c in cands])
        if progress:
            progress(f"round {it + 1}: " + ", ".join(f"{c['name']} {c['score']:.0f}" for c in cands[:4]))
        if not cands or cands[0]["score"] <= 0:
            stop = "no candidate effect lowers the held-out residual by more than its BIC penalty"
            break
        best = cands[0]
        if best["explained_fraction"] < MIN_EXPLAINED:
            stop = (f"the best candidate ({best['name']}) explains only {100 * best['explained_fraction']:.1f} % "
                    f"of its channels' held-out residual (< {100 * MIN_EXPLAINED:.0f} %)")
            break
        _accept(EFFECTS[best["name"]], best, chans, fit)
        same = [f for f in found if f["name"] == best["name"]]
        if same:                                  # more channels for an effect already found
            same[0]["channels"].update(best["channels"])
            same[0]["score"] += best["score"]
        else:
            found.append(best)
        if all(v["noise"] for v in _noise_test(chans, ho, sigma).values()):
            stop = ("what remains is noise in every channel: RMS within "
                    f"{NOISE_RATIO} x the noise level and Ljung-Box p > {LJUNG_BOX_P}")
            break
    else:
        stop = f"stopped after {max_effects} effects"
    final_noise = _noise_test(chans, ho, sigma)
    structured = [k for k, v in final_noise.items() if not v["noise"]]
    det = detectors(base, chans, ho, only=structured or None) if structured else {}
    return {"fit": fit, "held_out": ho, "found": found, "rounds": rounds, "stop": stop,
            "initial_noise": initial_noise, "final_noise": final_noise, "structured": structured,
            "detectors": det, "detectors_before": det_before, "before": before, "chans": chans, "sigma": sigma, "excluded": excluded}

"""Find the residual, trace it to what the model lacks, refit jointly, report (docs/residual.md).

1. The current model runs on the measured inputs (:mod:`.baselines`): the residual
   r = y - yhat of each output channel, its noise level (second differences).
2. **No search** when every channel already passes the noise test (RMS within
   ``NOISE_RATIO`` x the noise level and Ljung-Box p > ``LJUNG_BOX_P``).
3. The hypothesis space (:mod:`.space`) is scored by **blocked cross-validation**: the
   record cut into ``N_BLOCKS`` contiguous blocks in time; each is held out once while the
   rest fits, so every phase and regime of the record (a hold, a ramp, a high-pressure
   stretch) is held out somewhere. Linear coefficients are refitted on each fold's training
   blocks (from per-block Gram matrices: no refit cost per fold); a term's hyper-parameter is
   chosen per fold on the training blocks among its grid values (and its refined full-record
   value). The score: the cross-validated drop of the chi-square (residual in units of each
   channel's noise) minus a BIC penalty per parameter.
4. A term is refused, not reported, when its fit breaks a physical bound
   (:meth:`space.Term.violations`). Among the passing groups that explain the record about
   equally well (``EQUAL_TOL``) the one with the fewest parameters is taken; the others are
   reported as "also consistent with".
5. After each acceptance every accepted term's parameters, hyper-parameters included, are
   refitted jointly (bounded; variable projection: the linear coefficients solved inside).
6. Verdict: ``effect found`` when the accepted terms explain at least ``MOST`` of the
   structure (cross-validated chi-square above the noise); ``unexplained structure`` when
   they do not (what is left located: channel, regime, correlated signal, time); ``no
   missing effect`` when every channel is noise.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from spinehil.residual.baselines import Baseline
from spinehil.residual.space import Term, hypotheses

N_BLOCKS = 5
MIN_EXPLAINED = 0.05        # a group must explain >= 5 % of its channels' remaining structure
MIN_SHARE = 0.0             # ... and this share of its channels' initial structure (1 % tried: docs)
MOST = 0.5                  # "effect found" needs >= 50 % of the structure explained
EQUAL_TOL = 0.02            # groups within 2 % of the best chi-square drop fit "about as well"
MAX_EFFECTS = 5
NOISE_RATIO = 1.3
LJUNG_BOX_P = 0.01
NEGLIGIBLE_RATIO = 1.05     # RMS within 5 % of the noise: any structure is < 1/3 of the noise, not worth a claim
EIV_RATIO = 2.0
MAX_ROWS = 15000            # rows per channel the regression sees (every m-th sample)
MAX_TRIES = 4               # groups tried per round when the best are refused


def noise_sigma(r: np.ndarray) -> float:
    """Noise standard deviation from second differences: sqrt(var(d2 r) / 6)."""
    d2 = np.diff(r, 2)
    return float(math.sqrt(max(np.var(d2) / 6.0, 1e-300)))


def ljung_box(r: np.ndarray, lags: int = 20, max_n: int = 4000) -> tuple[float, float]:
    """Ljung-Box Q and its p-value (statsmodels' acorr_ljungbox) on r decimated to <= max_n samples."""
    from statsmodels.stats.diagnostic import acorr_ljungbox
    step = max(1, len(r) // max_n)
    x = np.asarray(r[::step], float)
    if np.std(x) == 0:
        return 0.0, 1.0
    res = acorr_ljungbox(x, lags=[lags])
    return float(res["lb_stat"].iloc[0]), float(res["lb_pvalue"].iloc[0])


def _dot(a, b):
    """a . b without BLAS: OpenBLAS's threads on a loaded machine made these products 10x
    slower (measured: 100 s against 9.5 s for a 20 s record under load 16); numpy's own
    loops (einsum) are single-threaded and as fast for these shapes."""
    return np.einsum("i...,i...->...", a, b)


def _lag1(r: np.ndarray) -> float:
    x = r - r.mean()
    d = float(_dot(x, x))
    return float(_dot(x[:-1], x[1:])) / d if d > 0 else 0.0


class _View:
    """A channel as the detectors and plots see it: out (baselines.Output), yhat, r."""

    def __init__(self, out, yhat):
        self.out, self.yhat = out, yhat

    @property
    def r(self):
        return self.out.y - self.yhat


# ====================================================================== the fitting engine

@dataclass
class Fit:
    """A fitted set of terms on some channels."""
    terms: list
    hs: list                      # hyper values per term (np arrays)
    beta: np.ndarray              # all linear coefficients (full record)
    slices: list                  # per term: slice into beta
    cv: dict                      # channel -> cross-validated chi-square
    sse: dict                     # channel -> full-record chi-square
    pred: dict | None = None      # channel -> prediction (full record)
    cov: np.ndarray | None = None
    infl: float = 1.0


class Engine:
    """Predictions of term sets, their Gram matrices per time block, cross-validation."""

    def __init__(self, base: Baseline, chans: list[str], sigma: dict, n_blocks: int = N_BLOCKS):
        self.base = base
        self.chans = chans
        self.sigma = sigma
        # the regression sees every m-th sample (<= MAX_ROWS per channel): the columns are
        # computed at the full rate (dynamics, re-simulation), the white noise keeps the
        # chi-square comparisons fair on the thinned rows
        self.m = max(1, len(base.t) // MAX_ROWS)
        n = len(base.t[::self.m])
        self.n = n
        edges = np.linspace(0, n, n_blocks + 1).astype(int)
        self.blocks = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
        self._base_cache: dict = {}
        self._col_cache: dict = {}

    # ---------------------------------------------------------------- pieces
    def base_pred(self, c: str, transforms: tuple) -> np.ndarray:
        o = self.base.outputs[c]
        if not transforms:
            return o.yhat
        key = (c, transforms)
        if key not in self._base_cache:
            if len(self._base_cache) > 64:
                self._base_cache.clear()
            self._base_cache[key] = o.resim(list(transforms))
        return self._base_cache[key]

    def term_parts(self, t: Term, h: np.ndarray):
        key = (id(t), tuple(np.round(np.asarray(h, float), 12)))
        if key not in self._col_cache:
            if len(self._col_cache) > 400:
                self._col_cache.clear()
            cols = t.columns(h) if t.columns else {}
            off = t.offset(h) if t.offset else {}
            trs = t.transforms(h) if t.transforms else {}
            self._col_cache[key] = (cols, off, trs)
        return self._col_cache[key]

    def design(self, terms, hs, chans):
        """Per channel: (A (n, k) weighted, b (n,) weighted); slices of beta per term."""
        k, slices = 0, []
        for t in terms:
            slices.append(slice(k, k + len(t.coefs)))
            k += len(t.coefs)
        out = {}
        parts = [self.term_parts(t, h) for t, h in zip(terms, hs)]
        for c in chans:
            trs = []
            off = 0.0
            for (cols, of, tr) in parts:
                trs += tr.get(c, [])
                if c in of:
                    off = off + of[c]
            y0 = self.base_pred(c, tuple(trs))
            w = 1.0 / self.sigma[c]
            b = (self.base.outputs[c].y - y0 - off) * w
            A = np.zeros((len(b), k))
            for t, (cols, _, _), sl in zip(terms, parts, slices):
                if c in cols:
                    A[:, sl] = cols[c] * w
            out[c] = (A, b, y0 + off)
        return out, slices, k

    def grams(self, des, k):
        """Per channel and block: G = A'A, g = A'b, bb = b'b."""
        G = {}
        m = self.m
        for c, (A, b, _) in des.items():
            A, b = A[::m], b[::m]
            rows = []
            for sl in self.blocks:
                Ab, bb_ = A[sl], b[sl]
                rows.append((np.einsum("ij,ik->jk", Ab, Ab), np.einsum("ij,i->j", Ab, bb_), float(_dot(bb_, bb_))))
            G[c] = rows
        return G

    def cv(self, G, k, chans):
        """Cross-validated chi-square per channel, training chi-square per fold, full-record beta."""
        nb = len(self.blocks)
        Gb = [sum(G[c][j][0] for c in chans) if k else None for j in range(nb)]
        gb = [sum(G[c][j][1] for c in chans) if k else None for j in range(nb)]
        bbj = [sum(G[c][j][2] for c in chans) for j in range(nb)]
        bb_tot = sum(bbj)
        cvc = {c: 0.0 for c in chans}
        train = []
        if not k:
            for c in chans:
                cvc[c] = sum(G[c][j][2] for j in range(nb))
            return cvc, [bb_tot - bbj[j] for j in range(nb)], np.zeros(0), None
        Gt, gt = sum(Gb), sum(gb)
        ridge = 1e-10 * (np.trace(Gt) / k + 1e-300) * np.eye(k)
        heldout = []
        for j in range(nb):
            Gtr, gtr = Gt - Gb[j] + ridge, gt - gb[j]
            beta = np.linalg.solve(Gtr, gtr)
            train.append(bb_tot - bbj[j] - 2 * beta @ gtr + beta @ (Gtr - ridge) @ beta)
            per = {}
            for c in chans:
                Gc, gc, bc = G[c][j]
                per[c] = bc - 2 * beta @ gc + beta @ Gc @ beta
            heldout.append(per)
        for c in chans:
            cvc[c] = sum(h[c] for h in heldout)
        beta_all = np.linalg.solve(Gt + ridge, gt)
        self._heldout = heldout
        return cvc, train, beta_all, np.linalg.inv(Gt + ridge)

    def fit(self, terms, hs, chans, want_pred=False) -> Fit:
        des, slices, k = self.design(terms, hs, chans)
        G = self.grams(des, k)
        cvc, _, beta, Ginv = self.cv(G, k, chans)
        sse, pred = {}, {}
        for c, (A, b, y0) in des.items():
            Ab = np.einsum("ij,j->i", A, beta) if k else 0.0
            e = (b - Ab)[::self.m]
            sse[c] = float(_dot(e, e))
            if want_pred:
                pred[c] = y0 + Ab * self.sigma[c] if k else y0.copy()
        return Fit(list(terms), [np.asarray(h, float) for h in hs], beta, slices, cvc, sse,
                   pred if want_pred else None, Ginv)

    def fold_scores(self, terms, hs, chans):
        """(training chi-square per fold, held-out chi-square per fold and channel, full chi-square)."""
        des, slices, k = self.design(terms, hs, chans)
        G = self.grams(des, k)
        cvc, train, beta, _ = self.cv(G, k, chans)
        nb = len(self.blocks)
        if k:
            held = self._heldout
        else:
            held = [{c: G[c][j][2] for c in chans} for j in range(nb)]
        full = 0.0
        m = self.m
        for c, (A, b, _) in des.items():
            A, b = A[::m], b[::m]
            e = b - (np.einsum("ij,j->i", A, beta) if k else 0.0)
            full += float(_dot(e, e))
        return train, held, full, beta

    # ---------------------------------------------------------------- a candidate
    def candidate(self, acc_terms, acc_hs, t: Term, chans, worth: float | None = None):
        """Cross-validated chi-square of the accepted terms plus ``t`` on ``chans``, the term's
        hyper-parameter chosen per fold on the training blocks (module doc, item 3)."""
        terms = list(acc_terms) + [t]
        if not t.hypers:
            train, held, full, beta = self.fold_scores(terms, list(acc_hs) + [np.zeros(0)], chans)
            cv = {c: sum(h[c] for h in held) for c in chans}
            return {"h": np.zeros(0), "cv": cv, "full": full, "beta": beta}
        grid = _grid(t)
        evals = []
        for h in grid:
            evals.append((h, *self.fold_scores(terms, list(acc_hs) + [h], chans)))
        best = min(range(len(evals)), key=lambda i: evals[i][3])
        # refine only a term that can matter (its best grid value beats the full-record
        # chi-square ``worth``: the current one less its penalty)
        h_ref = None
        if worth is None or evals[best][3] < worth:
            h_ref = self.refine(terms, list(acc_hs), t, chans, evals[best][0], grid)
        if h_ref is not None:
            evals.append((h_ref, *self.fold_scores(terms, list(acc_hs) + [h_ref], chans)))
        nb = len(self.blocks)
        cv = {c: 0.0 for c in chans}
        for j in range(nb):
            i = min(range(len(evals)), key=lambda i: evals[i][1][j])     # training blocks choose h
            for c in chans:
                cv[c] += evals[i][2][j][c]
        ib = min(range(len(evals)), key=lambda i: evals[i][3])
        return {"h": evals[ib][0], "cv": cv, "full": evals[ib][3], "beta": evals[ib][4]}

    def refine(self, terms, acc_hs, t, chans, h0, grid):
        """Bounded refinement of a term's hyper-parameters on the full record (log scale)."""
        from scipy.optimize import minimize
        if len(t.hypers) == 1:
            from scipy.optimize import minimize_scalar
            hy = t.hypers[0]
            g = np.array([p[0] for p in grid])
            i = int(np.argmin(np.abs(g - h0[0])))
            lo, hi = g[max(i - 1, 0)], g[min(i + 1, len(g) - 1)]
            if lo == hi:
                return None
            tf = (math.log if hy.log else float)
            inv = (math.exp if hy.log else float)
            f = lambda z: self.fold_scores(terms, acc_hs + [np.array([inv(z)])], chans)[2]
            # to 2e-3 on the log scale, or of the bracket on a linear one (a hyper in metres
            # once had an absolute 2e-3 m, wider than its bracket, and was not refined at all)
            xatol = 2e-3 if hy.log else 2e-3 * (hi - lo)
            r = minimize_scalar(f, bounds=(tf(lo), tf(hi)), method="bounded", options={"xatol": xatol, "maxiter": 14})
            return np.array([inv(r.x)])
        lo = np.array([h.lo for h in t.hypers])
        hi = np.array([h.hi for h in t.hypers])
        r = minimize(lambda z: self.fold_scores(terms, acc_hs + [np.asarray(z)], chans)[2], h0,
                     method="Powell", bounds=list(zip(lo, hi)), options={"maxfev": 40, "xtol": 1e-3})
        return np.asarray(r.x, float)

    def joint_refit(self, terms, hs, chans):
        """Every hyper-parameter of the accepted terms refitted jointly (bounded, Powell on log
        scale), the linear coefficients solved inside (variable projection)."""
        from scipy.optimize import minimize
        idx = [(i, j) for i, t in enumerate(terms) for j in range(len(t.hypers))]
        if not idx:
            return [np.asarray(h, float) for h in hs]
        hy = [terms[i].hypers[j] for i, j in idx]
        to = lambda v, H: math.log(v) if H.log else v
        fr = lambda z, H: math.exp(z) if H.log else z
        z0 = np.array([to(float(hs[i][j]), H) for (i, j), H in zip(idx, hy)])
        bnds = [(to(H.lo, H), to(H.hi, H)) for H in hy]

        def unpack(z):
            out = [np.array(h, float) for h in hs]
            for (i, j), H, zz in zip(idx, hy, z):
                out[i][j] = fr(min(max(zz, bnds[idx.index((i, j))][0]), bnds[idx.index((i, j))][1]), H)
            return out
        f = lambda z: self.fold_scores(terms, unpack(z), chans)[2]
        r = minimize(f, z0, method="Powell", bounds=bnds, options={"maxfev": 30 * len(z0), "xtol": 1e-3})
        return unpack(r.x) if r.fun <= f(z0) else [np.asarray(h, float) for h in hs]

    def hyper_stderr(self, terms, hs, chans, infl):
        """1-sigma of each hyper-parameter from the curvature of the full-record chi-square."""
        out = []
        f0 = self.fold_scores(terms, hs, chans)[2]
        for i, t in enumerate(terms):
            se = []
            for j, H in enumerate(t.hypers):
                v = float(hs[i][j])
                d = 0.02 * (abs(v) if H.log or v else 1.0) or 1e-6
                vals = []
                for s in (-1, 1):
                    hh = [np.array(h, float) for h in hs]
                    hh[i][j] = v + s * d
                    vals.append(self.fold_scores(terms, hh, chans)[2])
                curv = (vals[0] - 2 * f0 + vals[1]) / d ** 2
                se.append(math.sqrt(2.0 * infl / curv) if curv > 0 else float("nan"))
            out.append(se)
        return out


def _grid(t: Term) -> list[np.ndarray]:
    if len(t.hypers) == 1:
        return [np.array([g]) for g in t.hypers[0].grid]
    import itertools
    return [np.array(p) for p in itertools.product(*[h.grid for h in t.hypers])]


# ====================================================================== the search

def lattice_step(y: np.ndarray) -> float | None:
    """The step q of a quantised channel (every sample a multiple of q, fewer distinct values than
    a fifth of the samples), else None. Quantisation's error is white: the noise test cannot see it."""
    u = np.unique(y)
    if len(u) > len(y) / 5 or len(u) < 3:
        return None
    d = np.diff(u)
    q = float(np.min(d))
    if q <= 1e-9 * (float(np.max(np.abs(u))) or 1.0):
        return None
    k = d / q
    return q if np.max(np.abs(k - np.round(k))) < 1e-3 else None


def _noise_test(views: dict, sigma: dict) -> dict:
    out = {}
    for n, c in views.items():
        r = c.r
        rms = float(np.sqrt(np.mean(r ** 2)))
        Q, p = ljung_box(r)
        ratio = rms / sigma[n]
        out[n] = {"rms": rms * c.out.scale, "noise_rms": sigma[n] * c.out.scale, "unit": c.out.unit,
                  "ratio": ratio, "ljung_box_Q": Q, "ljung_box_p": p,
                  "noise": bool((ratio <= NOISE_RATIO and p > LJUNG_BOX_P) or ratio <= NEGLIGIBLE_RATIO)}
    return out


def _quantised(base: Baseline, chans: list[str], sigma: dict, noise: dict) -> dict:
    """Channels whose readings lie on a lattice coarser than half the noise level: not noise
    to the gate (the quantisation term may explain their error)."""
    out = {}
    for c in chans:
        q = lattice_step(base.outputs[c].y)
        if q is not None and q > 0.5 * sigma[c]:
            out[c] = q
            noise[c]["noise"] = False
            noise[c]["quantised_step"] = q * base.outputs[c].scale
    return out


def _members(eng: Engine, acc, acc_hs, terms: list[Term], cur_cv: dict, cur_sse: dict, n_rows: int,
             cache: dict, progress=None):
    """Score every term against the accepted set: CV chi-square drop on its channels minus
    the BIC penalty; the full-record fit's parameters and their bound violations."""
    out = []
    for t in terms:
        chans = [c for c in t.channels if c in eng.chans]
        if not chans:
            continue
        # the accepted terms touching these channels (others are decoupled)
        at = [(a, h) for a, h in zip(acc, acc_hs) if set(a.channels) & set(chans)]
        rel = sorted(set(chans) | {c for a, _ in at for c in a.channels if c in eng.chans})
        sig = (id(t), tuple((id(a), tuple(np.round(h, 12))) for a, h in at))
        if sig in cache:                      # nothing it is fitted with has changed
            out.append(cache[sig])
            continue
        cur_full = sum(cur_sse[c] for c in rel)
        try:
            r = eng.candidate([a for a, _ in at], [h for _, h in at], t, rel,
                              worth=cur_full - t.n_params * math.log(n_rows))
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            continue
        before = sum(cur_cv[c] for c in rel)
        after = sum(r["cv"][c] for c in rel)
        drop = before - after
        pen = t.n_params * math.log(n_rows)
        k0 = sum(len(a.coefs) for a, _ in at)
        beta = r["beta"][k0:k0 + len(t.coefs)] if t.coefs else np.zeros(0)
        viol = t.violations(r["h"], beta) if drop - pen > 0 else []
        m = {"term": t, "h": r["h"], "beta": beta, "drop": drop, "score": drop - pen,
             "channels": rel, "cv": r["cv"], "violations": viol,
             "structure": sum(max(cur_cv[c] - eng.n, 0.0) for c in chans)}
        cache[sig] = m
        out.append(m)
    return out


def _groups(members: list[dict]) -> list[dict]:
    """Members with a positive score grouped by family: per channel the best of the group."""
    by: dict = {}
    for m in members:
        if m["score"] <= 0 or m["violations"]:
            continue
        t = m["term"]
        key = t.group
        slot = by.setdefault(key, {})
        ck = t.channels if len(t.channels) > 1 else t.channels[0]
        if ck not in slot or slot[ck]["score"] < m["score"]:
            slot[ck] = m
    out = []
    for key, slot in by.items():
        ms = list(slot.values())
        drop = sum(m["drop"] for m in ms)
        struct = sum(m["structure"] for m in ms)
        out.append({"group": key, "members": ms, "score": sum(m["score"] for m in ms), "drop": drop,
                    "n_params": sum(m["term"].n_params for m in ms),
                    "explained": min(drop / struct, 1.0) if struct > 0 else 0.0})
    out.sort(key=lambda g: -g["score"])
    return out


def _pick(groups: list[dict], structure0: dict | None = None) -> tuple[dict | None, list[dict]]:
    """The simplest of the groups that fit about as well as the best (EQUAL_TOL), and the others.
    A group must explain MIN_EXPLAINED of its channels' remaining structure and MIN_SHARE of
    their initial structure (``structure0``: channel -> chi-square above the noise; no trivia
    accepted after the main effects)."""
    s0 = structure0 or {}

    def initial(g):
        return sum(s0.get(c, 0.0) for c in {c for m in g["members"] for c in m["term"].channels})
    ok = [g for g in groups if g["explained"] >= MIN_EXPLAINED and g["drop"] >= MIN_SHARE * initial(g)]
    if not ok:
        return None, []
    best = max(ok, key=lambda g: g["drop"])
    equal = [g for g in ok if g["drop"] >= (1 - EQUAL_TOL) * best["drop"]]
    pick = min(equal, key=lambda g: (g["n_params"], -g["drop"]))
    return pick, [g for g in equal if g is not pick]


def analyse(base: Baseline, data_channels: dict, max_effects: int = MAX_EFFECTS, n_blocks: int = N_BLOCKS,
            progress=None) -> dict:
    """The whole search on one baseline (module doc); returns the raw result (see :func:`summarise`)."""
    t0 = _time.perf_counter()
    n = len(base.t)
    sigma = {k: noise_sigma(o.y - o.yhat) for k, o in base.outputs.items()}
    chans = list(base.outputs)
    excluded = {}
    if base.eiv_sensitive:
        for k in list(chans):
            o = base.outputs[k]
            s_pred, s_meas = noise_sigma(o.yhat), noise_sigma(o.y)
            if s_pred > EIV_RATIO * s_meas:
                excluded[k] = {"prediction_noise": s_pred * o.scale, "sensor_noise": s_meas * o.scale, "unit": o.unit,
                               "reason": f"the prediction's noise from the measured inputs is {s_pred / s_meas:.1f} x "
                                         f"the sensor's own (errors in variables): not searched"}
                chans.remove(k)
    if not chans:
        from spinehil.core.errors import InputError
        raise InputError("every output channel's prediction is dominated by the noise of the measured "
                         "inputs (errors in variables); the data cannot support an answer")
    eng = Engine(base, chans, sigma, n_blocks)
    views0 = {k: _View(base.outputs[k], base.outputs[k].yhat) for k in chans}
    initial_noise = _noise_test(views0, sigma)
    quantised = _quantised(base, chans, sigma, initial_noise)
    structured0 = [k for k, v in initial_noise.items() if not v["noise"]]
    f0 = eng.fit([], [], chans)
    cv0 = dict(f0.cv)
    acc: list[Term] = []
    acc_hs: list = []
    found: list[dict] = []
    refused: list[dict] = []
    rounds: list = []
    stop = None
    views = views0
    cur = f0
    if not structured0:
        stop = ("every channel passes the noise test before any search (RMS within "
                f"{NOISE_RATIO} x the noise level and Ljung-Box p > {LJUNG_BOX_P}, or RMS within "
                f"{NEGLIGIBLE_RATIO} x): nothing searched")
    else:
        space = hypotheses(base, chans, quantised)
        struct0 = {c: max(cv0[c] - eng.n, 0.0) for c in chans}
        member_cache: dict = {}
        for it in range(max_effects):
            members = _members(eng, acc, acc_hs, [t for t in space if t not in acc], cur.cv, cur.sse,
                               eng.n * len(chans), member_cache, progress)
            for m in members:
                if m["violations"] and m["score"] > 0:
                    refused.append({"term": m["term"].label, "round": it + 1, "violations": m["violations"],
                                    "score": m["score"]})
            groups = _groups(members)
            rounds.append([{"group": g["group"], "score": g["score"], "explained_fraction": g["explained"],
                            "n_params": g["n_params"], "channels": sorted({c for m in g["members"] for c in m["term"].channels})}
                           for g in groups[:12]])
            if progress:
                progress(f"round {it + 1}: " + ", ".join(f"{g['group']} {g['score']:.0f}" for g in groups[:4]))
            accepted = False
            tries = 0
            while groups and tries < MAX_TRIES:
                pick, also = _pick(groups, struct0)
                if pick is None:
                    break
                tries += 1
                new_terms = acc + [m["term"] for m in pick["members"]]
                new_hs = acc_hs + [m["h"] for m in pick["members"]]
                new_hs = eng.joint_refit(new_terms, new_hs, chans)
                fit = eng.fit(new_terms, new_hs, chans)
                viol = []
                for tt, hh, sl in zip(new_terms, new_hs, fit.slices):
                    viol += [f"{tt.label}: {v}" for v in tt.violations(hh, fit.beta[sl])]
                if viol:
                    refused.append({"term": pick["group"], "round": it + 1, "violations": viol,
                                    "score": pick["score"], "after": "joint refit"})
                    groups = [g for g in groups if g is not pick]
                    continue
                acc, acc_hs, cur = new_terms, new_hs, fit
                found.append({"group": pick["group"], "terms": [m["term"] for m in pick["members"]],
                              "round": it + 1, "score": pick["score"], "explained_fraction": pick["explained"],
                              "also": [{"group": g["group"], "n_params": g["n_params"], "explained_fraction": g["explained"],
                                        "drop_ratio": g["drop"] / pick["drop"] if pick["drop"] else 0.0,
                                        "text": g["members"][0]["term"].text(g["members"][0]["h"], g["members"][0]["beta"])}
                                       for g in also]})
                accepted = True
                break
            if not accepted:
                stop = ("no hypothesis lowers the cross-validated residual by more than its BIC penalty, "
                        f"explains >= {100 * MIN_EXPLAINED:.0f} % of its channels' structure and stays within its bounds")
                break
            full = eng.fit(acc, acc_hs, chans, want_pred=True)
            views = {k: _View(base.outputs[k], full.pred[k]) for k in chans}
            if all(v["noise"] for v in _noise_test(views, sigma).values()):
                stop = ("what remains is noise in every channel: RMS within "
                        f"{NOISE_RATIO} x the noise level and Ljung-Box p > {LJUNG_BOX_P}")
                break
        else:
            stop = f"stopped after {max_effects} effects"
    final = eng.fit(acc, acc_hs, chans, want_pred=True)
    views = {k: _View(base.outputs[k], final.pred[k]) for k in chans}
    final_noise = _noise_test(views, sigma)
    structured = [k for k, v in final_noise.items() if not v["noise"]]
    # uncertainty: least squares on the noise-weighted rows, inflated for the residual's
    # lag-1 autocorrelation (effective sample size); hyper-parameters from the curvature
    rho = max((_lag1(views[k].r) for k in chans), default=0.0)
    rho = min(max(rho, 0.0), 0.999)
    infl = (1 + rho) / (1 - rho)
    dof = max(eng.n * len(chans) - len(final.beta), 1)
    s2 = max(sum(final.sse.values()) / dof, 1.0)
    se_beta = np.sqrt(np.maximum(np.diag(final.cov), 0.0) * s2 * infl) if final.cov is not None else np.zeros(0)
    se_h = eng.hyper_stderr(acc, acc_hs, chans, infl * s2) if acc else []
    # each effect's share of the structure: the chi-square it removes from the final fit
    total_struct = sum(max(cv0[c] - eng.n, 0.0) for c in chans)
    explained_total = (min((sum(cv0.values()) - sum(final.cv.values())) / total_struct, 1.0)
                       if total_struct > 0 else 0.0)
    for f in found:
        others = [(t, h) for t, h in zip(acc, acc_hs) if t not in f["terms"]]
        wo = eng.fit([t for t, _ in others], [h for _, h in others], chans)
        f["share"] = (min(max((sum(wo.cv.values()) - sum(final.cv.values())) / total_struct, 0.0), 1.0)
                      if total_struct > 0 else 0.0)
        f["params"] = []
        for tt in f["terms"]:
            i = acc.index(tt)
            sl = final.slices[i]
            b, sb = final.beta[sl], se_beta[sl] if len(se_beta) else np.zeros(0)
            f["params"].append({"term": tt, "h": acc_hs[i], "beta": b, "se_beta": sb, "se_h": se_h[i] if se_h else []})
    return {"found": found, "refused": refused, "rounds": rounds, "stop": stop, "excluded": excluded,
            "initial_noise": initial_noise, "final_noise": final_noise, "structured": structured,
            "structured_before": structured0, "sigma": sigma, "chans": views, "views_before": views0,
            "cv_before": cv0, "cv_after": final.cv, "explained_total": explained_total,
            "structure_chi2": total_struct, "blocks": eng.blocks, "n": eng.n, "n_samples": n, "thin": eng.m,
            "detectors_before": detectors(base, views0, only=structured0) if structured0 else {},
            "detectors": detectors(base, views, only=structured) if structured else {},
            "seconds": _time.perf_counter() - t0}


def detectors(base: Baseline, chans: dict, only: list[str] | None = None) -> dict:
    """Where structure is left, per channel (or ``only``): its correlation time, its strongest
    correlation with each input, state and the model (lags -0.2..+0.2 s), the regime where its
    mean departs most (quartiles of each signal, sign of each rate; one-way F), and time."""
    ho = slice(0, len(base.t))
    res = {}
    lag_max = int(round(0.2 / base.dt))
    lags = np.unique(np.linspace(-lag_max, lag_max, 41).astype(int))
    sig = dict(base.signals)
    for n, c in chans.items():
        if only is not None and n not in only:
            continue
        r = c.r[ho]
        r0 = r - r.mean()
        sr = float(np.sqrt(_dot(r0, r0))) or 1e-300
        x = r0
        acf = [float(_dot(x[:-k], x[k:])) / (sr ** 2) for k in range(1, min(len(x) // 4, 5 * lag_max))]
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
                sv = float(np.sqrt(_dot(v, v)))
                if sv == 0:
                    continue
                cc = float(_dot(r0, v)) / (sr * sv)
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




# ====================================================================== the report

def _prop_stderr(t: Term, h, beta, se_h, se_b) -> dict:
    """Standard errors of a term's physical parameters by linear propagation (each
    parameter's own error, correlations neglected)."""
    p0 = t.phys(h, beta)
    var = {k: 0.0 for k in p0}
    for j, s in enumerate(se_h):
        if not math.isfinite(s) or s == 0:
            continue
        hh = np.array(h, float)
        hh[j] += s
        p1 = t.phys(hh, beta)
        for k in p0:
            var[k] += (p1[k] - p0[k]) ** 2
    for j, s in enumerate(se_b):
        bb = np.array(beta, float)
        bb[j] += s
        p1 = t.phys(h, bb)
        for k in p0:
            var[k] += (p1[k] - p0[k]) ** 2
    return {k: math.sqrt(v) for k, v in var.items()}


def _held_out_rms(res, c, which):
    cv = res["cv_before" if which == "before" else "cv_after"][c]
    return math.sqrt(max(cv, 0.0) / res["n"]) * res["sigma"][c]


def summarise(res: dict, base: Baseline, model: str, ds) -> dict:
    """The report (JSON; docs/residual.md, "Result")."""
    chans = res["chans"]
    def rmsd(c, which):
        o = base.outputs[c]
        return _held_out_rms(res, c, which) * o.scale
    bch = {k: {"rms": rmsd(k, "before"), "unit": base.outputs[k].unit} for k in chans}
    ach = {k: {"rms": rmsd(k, "after"), "unit": base.outputs[k].unit} for k in chans}
    effects = []
    for f in res["found"]:
        terms = []
        touched = []
        for p in f["params"]:
            t = p["term"]
            phys = t.phys(p["h"], p["beta"])
            se = _prop_stderr(t, p["h"], p["beta"], p["se_h"], p["se_beta"])
            touched += [c for c in t.channels if c in chans]
            terms.append({"name": t.name, "level": t.level, "kind": t.kind, "target": t.target,
                          "channels": [c for c in t.channels if c in chans],
                          "parameters": phys, "stderr": se,
                          "hyper": {H.key: float(v) for H, v in zip(t.hypers, p["h"])},
                          "coefficients_si": [float(v) for v in p["beta"]],
                          "coefficient_names": list(t.coefs),
                          "description": t.text(p["h"], p["beta"])})
        touched = sorted(set(touched), key=list(chans).index)
        name = f["terms"][0].name
        flat = {}
        for tm in terms:
            for k, v in tm["parameters"].items():
                flat.setdefault(k, v)
        effects.append({
            "name": name, "level": f["terms"][0].level, "kind": f["terms"][0].kind,
            "targets": [tm["target"] for tm in terms], "description": "; ".join(tm["description"] for tm in terms),
            "terms": terms, "parameters": flat,
            "explained_fraction": f["explained_fraction"], "share_of_structure": f["share"],
            "score": f["score"], "round": f["round"],
            "channels": {c: {"rms_before": rmsd(c, "before"), "rms_after": rmsd(c, "after"),
                             "unit": base.outputs[c].unit} for c in touched},
            "also_consistent_with": f["also"]})
    struct = {k: max(res["cv_before"][k] - res["n"], 0.0) for k in chans}
    top = max(struct, key=struct.get)
    if effects:
        top = max(effects[0]["channels"], key=lambda c: struct[c])
    explained = res["explained_total"]
    if not res["structured_before"] or (not effects and not res["structured"]):
        verdict = "no missing effect"
    elif effects and (explained >= MOST or not res["structured"]):
        verdict = "effect found"
    else:
        verdict = "unexplained structure"
    t = base.t
    return {
        "model": model, "data": ds.source, "samples": len(t), "sample_period_s": ds.dt,
        "model_files": base.model_files,
        "selection": {"blocks": len(res["blocks"]), "block_s": float(t[-1] - t[0]) / len(res["blocks"]), "thinned_to_every": res["thin"],
                      "score": "cross-validated chi-square drop minus k ln(n)"},
        "before": {"rms": bch[top]["rms"], "unit": bch[top]["unit"], "channel": top, "channels": bch},
        "after": {"rms": ach[top]["rms"], "unit": ach[top]["unit"], "channel": top, "channels": ach},
        "held_out_reduction": bch[top]["rms"] / max(ach[top]["rms"], 1e-300),
        "effects": effects, "refused": res["refused"],
        "explained_share": explained,
        "verdict": verdict, "stop": res["stop"],
        "noise": res["final_noise"], "noise_before": res["initial_noise"],
        "located": res["detectors"], "located_before": res["detectors_before"],
        "unexplained_structure_remains": bool(res["structured"]),
        "excluded_channels": res["excluded"],
        "candidates": res["rounds"], "seconds": res["seconds"],
    }


def run(path: str, model: str, models: str | None = None, key_file=None, facets: str = "cylinder",
        progress=None) -> tuple[dict, dict, Baseline]:
    """Load, check, predict and analyse DATA with ``model``; (report, raw result, baseline)."""
    from spinehil.residual import baselines, data as rdata
    ch = rdata.load(path, key_file)
    ds = rdata.check(ch, model)
    base = baselines.build(model, ds, models, facets)
    if progress:
        progress(f"{ds.source}: {len(ds.t)} samples at {ds.dt * 1e3:.3f} ms, model {model} "
                 f"({len(base.outputs)} output channels)")
    res = analyse(base, ds.ch, progress=progress)
    return summarise(res, base, model, ds), res, base


def analyse_channels(channels: dict, model: str, models=None, facets: str = "cylinder") -> tuple[dict, dict, Baseline]:
    """The same as :func:`run` on channels in memory (SI, as spinehil.core.channels reads them)."""
    from spinehil.core.channels import Channels
    from spinehil.residual import baselines, data as rdata
    ch = channels if isinstance(channels, Channels) else Channels({k: np.asarray(v, float) for k, v in channels.items()},
                                                                  source="channels in memory")
    ds = rdata.check(ch, model)
    base = baselines.build(model, ds, models, facets)
    res = analyse(base, ds.ch)
    return summarise(res, base, model, ds), res, base


def format_text(rep: dict) -> str:
    L = [f"residual analysis: {rep['model']} model on {rep['data']} ({rep['samples']} samples, "
         f"{rep['sample_period_s'] * 1e3:.3g} ms); blocked cross-validation over {rep['selection']['blocks']} "
         f"blocks of {rep['selection']['block_s']:.1f} s"]
    b, a = rep["before"], rep["after"]
    L.append(f"held-out RMS on {b['channel']}: before {b['rms']:.4g} {b['unit']}, after {a['rms']:.4g} "
             f"{a['unit']} ({b['rms'] / max(a['rms'], 1e-300):.1f}x)")
    for e in rep["effects"]:
        L.append(f"  {e['level']} ({e['kind']}): {e['description']}: {100 * e['share_of_structure']:.0f} % of the "
                 f"structure; channels " + ", ".join(f"{cn} {c['rms_before']:.4g} -> {c['rms_after']:.4g} {c['unit']}"
                                                    for cn, c in e["channels"].items()))
        for tm in e["terms"]:
            L.append("      " + tm["target"] + ": " + ", ".join(
                f"{k} = {v:.4g} +- {tm['stderr'].get(k, float('nan')):.2g}" for k, v in tm["parameters"].items()))
        if e["also_consistent_with"]:
            L.append("      also consistent with: " + "; ".join(
                f"{x['text']} ({x['n_params']} parameters)" for x in e["also_consistent_with"]))
    for r in rep["refused"][:6]:
        L.append(f"  refused {r['term']} (round {r['round']}): {'; '.join(r['violations'][:2])}")
    for cn, d in rep.get("excluded_channels", {}).items():
        L.append(f"  channel {cn} not searched: {d['reason']}")
    L.append(f"verdict: {rep['verdict']} ({100 * rep['explained_share']:.0f} % of the structure explained); "
             f"search stopped: {rep['stop']}")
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


def legacy_view(res: dict) -> dict:
    """The raw result as the first library's plots and augmented-model writer read it
    (``report.plots``, ``augmented.save_augmented``): the accepted members that are effects of
    :data:`spinehil.residual.effects.EFFECTS`, one entry per effect with its channels."""
    from spinehil.residual.effects import EFFECTS
    found = []
    for f in res["found"]:
        for p in f["params"]:
            t = p["term"]
            if t.name not in EFFECTS or len(t.channels) != 1:
                continue
            c = t.channels[0]
            e = EFFECTS[t.name]
            entry = {"role": "input" if t.transforms else "output",
                     "coefficients_si": [float(v) for v in p["beta"]] or [1.0],
                     "coefficients": {nm: float(v) for nm, v in zip(e.coef_names, p["beta"])}}
            if t.hypers:
                entry["hyper_key"], entry["hyper"] = t.hypers[0].key, float(p["h"][0])
            same = [x for x in found if x["name"] == t.name]
            if same:
                same[0]["channels"][c] = entry
            else:
                found.append({"name": t.name, "channels": {c: entry}})
    start = res["blocks"][-1].start * res["thin"]          # the last block, at the full rate
    return {**res, "found": found, "held_out": slice(start, res["n_samples"]), "fit": slice(0, start),
            "before": {k: v.r.copy() for k, v in res["views_before"].items()}}

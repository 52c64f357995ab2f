"""``spinehil bench residual``: the residual analysis on the corpus of
:mod:`spinehil.residual.corpus` (docs/residual.md, "Benchmark").

Per case: the record generated (its own seed), analysed as a file would be (the channels
only), judged: ``named_right`` (every expected effect named, the first of them with the
element it belongs to), ``false_claim`` (a null record with an effect named or structure
claimed), ``unexplained_right`` (an out-of-space case called ``unexplained structure`` with
what is left located on the channel that carries it), the held-out reduction (the
cross-validated RMS before / after on the headline channel) and the seconds the analysis took.
"""

from __future__ import annotations

import statistics
import time

TARGETS = {"named_right_fraction": 0.90, "null_false_claim_fraction": 0.02, "median_reduction": 10.0,
           "seconds_median": 15.0, "min_null_records": 50}
SEED0 = 20_000


def _matches(effect: dict, families: tuple, target: str | None) -> bool:
    if effect["name"] not in families:
        return False
    return target is None or any(target in tg for tg in effect["targets"])


def judge(case: dict, rep: dict) -> dict:
    eff = rep["effects"]
    row = {"id": case["id"], "kind": case["kind"], "class": case["class"], "style": case["style"],
           "verdict": rep["verdict"], "named": [e["description"] for e in eff],
           "explained_share": rep["explained_share"], "reduction": rep["held_out_reduction"],
           "seconds": rep["seconds"]}
    if case["class"] == "null":
        row["false_claim"] = rep["verdict"] != "no missing effect"
    elif case["outside"]:
        loc = set(rep["located"]) | set(rep["located_before"])
        row["unexplained_right"] = rep["verdict"] == "unexplained structure" and case["outside"] in loc
    else:
        row["named_right"] = rep["verdict"] == "effect found" and all(
            any(_matches(e, fam, tg) for e in eff) for fam, tg in case["expect"])
        row["expected"] = [f"{'/'.join(f)} [{tg or 'any'}]" for f, tg in case["expect"]]
    return row


def bench_residual(null_seeds: int = 50, only: str | None = None, duration_s: float = 60.0, progress=print,
                   rows_path: str | None = None) -> dict:
    """Run the corpus and ``null_seeds`` null records; ``rows_path``: each row appended there
    as a JSON line as it finishes (a long run's figures survive an interruption)."""
    import json
    from spinehil.residual import corpus
    from spinehil.residual.analysis import analyse_channels
    cs = corpus.cases()
    if only:
        cs = [c for c in cs if only in c["id"]]
    cs = cs + corpus.null_cases(null_seeds)
    if only:
        cs = [c for c in cs if only in c["id"]]
    rows = []
    for i, c in enumerate(cs):
        t0 = time.perf_counter()
        try:
            ch = corpus.record(c, SEED0 + i, duration_s)
            tg = time.perf_counter() - t0
            t1 = time.perf_counter()
            rep, _, _ = analyse_channels(ch, c["kind"])
        except Exception as exc:             # a case that fails counts against its target
            row = {"id": c["id"], "kind": c["kind"], "class": c["class"], "style": c["style"], "error": repr(exc),
                   "seconds": time.perf_counter() - t0, "named": [], "verdict": "error", "reduction": None}
            row.update({"false_claim": True} if c["class"] == "null" else
                       {"unexplained_right": False} if c["outside"] else {"named_right": False})
            rows.append(row)
            if progress:
                progress(f"[{i + 1}/{len(cs)}] {c['id']}: ERROR {exc!r}")
            continue
        row = judge(c, rep)
        row["seconds"] = time.perf_counter() - t1          # the model pass and the search
        row["generate_s"] = tg
        rows.append(row)
        if rows_path:
            with open(rows_path, "a") as fh:
                fh.write(json.dumps(row, default=float) + "\n")
        if progress:
            flag = {True: "ok", False: "MISS"}.get(row.get("named_right", row.get("unexplained_right",
                                                                                   not row.get("false_claim", False))))
            progress(f"[{i + 1}/{len(cs)}] {c['id']}: {flag} {rep['verdict']}; {'; '.join(row['named'])[:150]} "
                     f"({row['seconds']:.1f} s)")
    return summarise(rows, duration_s, check_nulls=not only)


def summarise(rows: list[dict], duration_s: float = 60.0, check_nulls: bool = True) -> dict:
    """The benchmark's figures from its rows, and the targets missed."""
    named = [r for r in rows if "named_right" in r]
    nulls = [r for r in rows if "false_claim" in r]
    outside = [r for r in rows if "unexplained_right" in r]
    red = [r["reduction"] for r in named if r["verdict"] == "effect found"]
    secs = [r["seconds"] for r in rows]
    out = {"cases": len(rows),
           "named_right_fraction": sum(r["named_right"] for r in named) / len(named) if named else None,
           "null_records": len(nulls),
           "null_false_claim_fraction": sum(r["false_claim"] for r in nulls) / len(nulls) if nulls else None,
           "unexplained_right_fraction": sum(r["unexplained_right"] for r in outside) / len(outside) if outside else None,
           "median_reduction": statistics.median(red) if red else None,
           "seconds_median": statistics.median(secs) if secs else None,
           "seconds_p99": sorted(secs)[min(len(secs) - 1, int(0.99 * len(secs)))] if secs else None,
           "record_s": duration_s, "targets": TARGETS, "rows": rows}
    missed = []
    if out["named_right_fraction"] is not None and out["named_right_fraction"] < TARGETS["named_right_fraction"]:
        missed.append(f"named right {100 * out['named_right_fraction']:.0f} % < 90 %")
    if out["null_false_claim_fraction"] is not None and out["null_false_claim_fraction"] > TARGETS["null_false_claim_fraction"]:
        missed.append(f"null false claims {100 * out['null_false_claim_fraction']:.1f} % > 2 %")
    if len(nulls) < TARGETS["min_null_records"] and check_nulls:
        missed.append(f"only {len(nulls)} null records (< 50)")
    if out["median_reduction"] is not None and out["median_reduction"] < TARGETS["median_reduction"]:
        missed.append(f"median held-out reduction {out['median_reduction']:.1f}x < 10x")
    if out["seconds_median"] is not None and out["seconds_median"] * 60.0 / duration_s > TARGETS["seconds_median"]:
        missed.append(f"median {out['seconds_median']:.1f} s per {duration_s:.0f} s record > 15 s per 60 s")
    out["missed"] = missed
    out["passed"] = not missed
    return out

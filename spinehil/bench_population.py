"""``spinehil bench population``: the population study on 1 and on 2 local Dask workers.

The same N specimens (same spread, same seed) run on a ``LocalCluster`` of 1, then of 2
worker processes (one thread each), each warmed up first (:func:`spinehil.population.warm_up`:
imports and numba kernels once per worker, outside the timing). Reported: the wall time of
each, their ratio (the speed-up; target >= 1.7 on 2 free cores), the cost per specimen (the
median of the tasks' own times and the 1-worker wall over N), the scheduler's cost per task
(empty tasks), the machine's load average before and after, the same ratio for a bare CPU
loop on the same workers (what the machine's cores give, whatever the model does), and the projection of N = 1000
on a cluster of W workers: N x cost / W + N x scheduler cost (the scheduler hands out tasks
one by one, so its cost does not divide by W).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from spinehil.population import SPREAD_FILE, client_for, population, scheduler_overhead

PROJECT_N = 1000
PROJECT_WORKERS = (16, 64, 256)
SPIN_ITERATIONS = 2_000_000          # a bare CPU-bound task: about 0.1 s on a free core


def spin(n: int = SPIN_ITERATIONS) -> int:
    """A bare CPU-bound Python loop (no model): what the machine's cores give the workers."""
    s = 0
    for i in range(n):
        s += i
    return s


def _bare_wall(client, n: int) -> float:
    from dask.distributed import wait
    t0 = time.perf_counter()
    wait(client.map(spin, [SPIN_ITERATIONS] * n, pure=False))
    return time.perf_counter() - t0


def bench_population(n: int = 8, protocol: str | None = None, implant: str | None = None,
                     workers: tuple[int, ...] = (1, 2), seed: int = 0, spread=SPREAD_FILE) -> dict[str, Any]:
    """Wall time of the same ``n`` specimens on each worker count of ``workers``; the ratio,
    the cost per specimen [s], the scheduler's overhead per task [s] and the projection."""
    from spinehil.bench import machine
    runs, load_before = {}, os.getloadavg()
    overhead = None
    for w in workers:
        client, cluster = client_for(None, w, processes=True)
        try:
            t0 = time.perf_counter()
            study = population(protocol, n, implant, spread, seed, client=client)
            total = time.perf_counter() - t0
            if overhead is None:
                overhead = scheduler_overhead(client)
            bare = _bare_wall(client, n)
        finally:
            client.close()
            cluster.close()
        times = [r["time_s"] for r in study["results"]]
        runs[str(w)] = {"workers": w, "wall_s": study["engine"]["wall_s"], "with_warm_up_s": total,
                        "warm_up_s": study["engine"]["warm_up_s"],
                        "task_s_median": float(np.median(times)), "task_s_p99": float(np.percentile(times, 99)),
                        "failed": sum(r["status"] != "ok" for r in study["results"]),
                        "bare_loop_wall_s": bare}
    load_after = os.getloadavg()
    w0, w1 = str(workers[0]), str(workers[-1])
    ratio = runs[w0]["wall_s"] / runs[w1]["wall_s"]
    cost = runs[w0]["wall_s"] / n
    proj = {str(W): PROJECT_N * cost / W + PROJECT_N * overhead for W in PROJECT_WORKERS}
    return {"machine": machine(), "n": n, "protocol": protocol, "implant": implant, "seed": seed,
            "runs": runs, "speedup": ratio, "speedup_target": 1.7,
            "bare_loop_speedup": runs[w0]["bare_loop_wall_s"] / runs[w1]["bare_loop_wall_s"],
            "cost_per_specimen_s": cost, "task_s_median": runs[w0]["task_s_median"],
            "scheduler_overhead_per_task_s": overhead,
            "load_average_before": list(load_before), "load_average_after": list(load_after),
            "projection": {"n": PROJECT_N, "formula": "n x cost_per_specimen / workers + n x scheduler_overhead",
                           "wall_s_by_workers": proj}}


def format_bench(res: dict) -> str:
    r = res["runs"]
    lines = [f"population benchmark: {res['n']} specimens, protocol {res['protocol'] or '(statics only)'}"
             + (f", implant {res['implant']}" if res["implant"] else ""),
             "load average (1, 5, 15 min) before " + ", ".join(f"{x:.2f}" for x in res["load_average_before"])
             + "; after " + ", ".join(f"{x:.2f}" for x in res["load_average_after"])]
    for v in r.values():
        lines.append(f"  {v['workers']} worker(s): {v['wall_s']:7.2f} s wall (warm-up excluded; "
                     f"{v['with_warm_up_s']:.1f} s with it), task median {v['task_s_median']:.3f} s, "
                     f"p99 {v['task_s_p99']:.3f} s, failed {v['failed']}")
    lines.append(f"speed-up {res['speedup']:.2f}x (target >= {res['speedup_target']}x on 2 free cores); "
                 f"a bare CPU loop on the same workers: {res['bare_loop_speedup']:.2f}x (what the machine gives)")
    lines.append(f"cost per specimen {res['cost_per_specimen_s']:.3f} s (1-worker wall / n); "
                 f"scheduler overhead {1e3 * res['scheduler_overhead_per_task_s']:.2f} ms per task")
    p = res["projection"]
    lines.append(f"projection N = {p['n']} ({p['formula']}): "
                 + ", ".join(f"{w} workers {s:.0f} s" for w, s in p["wall_s_by_workers"].items()))
    return "\n".join(lines)

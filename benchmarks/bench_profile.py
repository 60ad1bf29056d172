"""Where a run's time goes: task time per kind of task, from Dask's task stream.

    python benchmarks/bench_profile.py [--points 60] [--workers 2] [--repeats 2]
        [--methods nominal]

Runs the simulated furnace end to end ``--repeats`` times on one local cluster and, for every
run, sums the compute time of each kind of task (the key's prefix: ``index``, ``ingest``,
``circles``, ``sections`` writes, ``bin``, ``map``, ``pyramid``, ``regions``) with the span from
the first task's start to its last's end, and the CPU seconds of the driver process (the fits on
their sample, Dask's scheduler and client) and of each worker process. A stage whose task time
is more than its span times the workers ran beside another one. The first run also pays the
workers' imports and numba cache loads. Results go to
``benchmarks/results/profile-<methods>-<N>M.json``; this is a profile, not a speed benchmark:
``bench_run.py`` gives the medians.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # the repository

from common import WORK, clear_store, simulated, write_results  # noqa: E402


def _prefix(key: Any) -> str:
    name = key if isinstance(key, str) else str(key[0])
    return name.split("-")[0]


def task_times(stream: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per task prefix: tasks, compute seconds, and the span (seconds from the first start)."""
    if not stream:
        return {}
    t0 = min(s["start"] for x in stream for s in x["startstops"])
    out: dict[str, dict[str, float]] = collections.defaultdict(
        lambda: {"tasks": 0, "task_s": 0.0, "from_s": float("inf"), "to_s": 0.0})
    for x in stream:
        for s in x["startstops"]:
            if s["action"] != "compute":
                continue
            row = out[_prefix(x["key"])]
            row["tasks"] += 1
            row["task_s"] += s["stop"] - s["start"]
            row["from_s"] = min(row["from_s"], s["start"] - t0)
            row["to_s"] = max(row["to_s"], s["stop"] - t0)
    ordered = sorted(out.items(), key=lambda kv: kv[1]["from_s"])
    return {k: {n: round(v, 3) for n, v in row.items()} for k, row in ordered}


def main() -> None:
    from distributed import get_task_stream

    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.tuning import tune_driver

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=float, default=60, help="millions of simulated points")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--methods", default="nominal")
    args = ap.parse_args()
    points = int(args.points * 1_000_000)
    out = simulated(points)
    cfg = load_job(str(out / "job.toml"), env={})
    cfg = dataclasses.replace(cfg, store=str(WORK / f"profile-{points // 1_000_000}M.zarr"),
                              methods=tuple(args.methods.split(",")))
    runs = []
    tune_driver(None)  # as the command line does
    with Runner(None, workers=args.workers) as runner:
        cpu = runner.client.run(time.process_time)  # a worker's CPU seconds so far
        for r in range(args.repeats):
            clear_store(cfg.store)
            driver0 = time.process_time()
            with get_task_stream(runner.client) as ts:
                t0 = time.perf_counter()
                summary = run_job(cfg, runner, force=True)
                wall = time.perf_counter() - t0
            driver = time.process_time() - driver0
            now = runner.client.run(time.process_time)
            workers = {w: round(now[w] - cpu[w], 2) for w in now}
            cpu = now
            tasks = task_times(ts.data)
            row = {"run": r, "wall_s": round(wall, 3), "stage_s": summary.times_s,
                   "driver_cpu_s": round(driver, 2), "worker_cpu_s": workers,
                   "task_s_total": round(sum(t["task_s"] for t in tasks.values()), 2),
                   "tasks": tasks,
                   "points_per_s_per_core": round(summary.stats["grid_points"] / wall
                                                  / args.workers)}
            runs.append(row)
            print(f"run {r}: {wall:.2f} s, driver {driver:.2f} CPU-s, workers "
                  f"{sorted(workers.values())} CPU-s", file=sys.stderr)
            for name, t in tasks.items():
                print(f"  {name:10s} {t['tasks']:5d} tasks {t['task_s']:8.2f} s   "
                      f"{t['from_s']:7.2f} - {t['to_s']:7.2f} s", file=sys.stderr)
    write_results(f"profile-{args.methods.replace(',', '+')}-{points // 1_000_000}M",
                  {"points": points, "workers": args.workers, "methods": args.methods.split(","),
                   "runs": runs})


if __name__ == "__main__":
    main()

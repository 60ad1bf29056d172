"""End to end: ``furnace run --methods nominal`` from PTX to pyramid, beside CloudCompare loading
the same PTX files, in the same run.

    python benchmarks/bench_run.py [--points 20] [--repeats 3] [--workers 2] [--methods nominal]
        [--no-cloudcompare] [--cold]

Reports points per second per core of the whole run and per stage (medians), the ratio of our
whole run to CloudCompare's load time (``QT_QPA_PLATFORM=offscreen CloudCompare -SILENT -O FILE``
for every file; skipped with a note where CloudCompare is not installed), the map size and the
peak RSS of every worker. Results go to ``benchmarks/results/run-<methods>-<N>M.json``: the
latest run's numbers at the top level, and under ``by_workers`` the latest run of each worker
count (with its date), from which ``speedup_1_to_2`` is taken when both are there.

Beside the runs, before and after, ``machine_gauge`` records how fast the machine is at that
time (``common.machine_gauge``: one thread parsing fixed PTX text, ns a line, and the cost of a
fresh page of memory): the same code ran 2-3x slower in some hours of the benchmarks' VM than
in others, so two runs' figures compare only where their gauges agree.

Every repeat's time is kept (``run_s_each``): the first repeat also pays the workers' first
imports and numba cache loads (about 1-3 s), which the median of two repeats halves. With
``--cold`` the PTX files are dropped from the page cache before every run (as scans just copied
over from a scanner, or a job larger than the cache: the 446 M furnace's 16 GB of PTX and its
store do not both fit 24 GB), to ``run-<methods>-<N>M-cold.json``.

    python benchmarks/bench_run.py --each nominal,strips,bspline,robust [--repeats 3]

runs each method alone (the paper's Table 2 compares such runs: B-spline 2.06 x nominal), the
methods interleaved in every repeat on one cluster after a warm-up round, and writes each one's
median and its ratio to the nominal run of the same rounds to
``benchmarks/results/run-each-<N>M.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # the repository

from common import (  # noqa: E402
    WORK,
    clear_store,
    drop_from_page_cache,
    machine_gauge,
    median,
    simulated,
    worker_peak_rss_mb,
    write_results,
)


def cloudcompare_load(files: list[Path]) -> float | None:
    exe = shutil.which("CloudCompare") or shutil.which("cloudcompare")
    if exe is None:
        return None
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    t0 = time.perf_counter()
    for f in files:
        subprocess.run([exe, "-SILENT", "-O", str(f)], env=env, check=False,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=3600)
    return time.perf_counter() - t0


def main() -> None:
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.tuning import tune_driver

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=float, default=20, help="millions of simulated points")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--methods", default="nominal")
    ap.add_argument("--pixel-m", type=float, default=None, help="map pixel (default: auto)")
    ap.add_argument("--no-cloudcompare", action="store_true",
                    help="skip the CloudCompare load (quick iterations; the ratio is then null)")
    ap.add_argument("--cold", action="store_true",
                    help="drop the PTX files from the page cache before every run (results "
                         "named ...-cold)")
    ap.add_argument("--each", default=None,
                    help="comma-separated methods to run one at a time, against nominal")
    args = ap.parse_args()
    if args.each:
        return each_method(args)
    points = int(args.points * 1_000_000)
    out = simulated(points)
    cfg = load_job(str(out / "job.toml"), env={})
    raster = cfg.raster if args.pixel_m is None else dataclasses.replace(cfg.raster,
                                                                         pixel_m=args.pixel_m)
    cfg = dataclasses.replace(cfg, store=str(WORK / f"run-{points // 1_000_000}M.zarr"),
                              methods=tuple(args.methods.split(",")), raster=raster)
    files = [Path(s) for s in cfg.scans]
    totals: list[float] = []
    stage_times: list[dict[str, float]] = []
    stats: dict = {}
    gauge_before = machine_gauge()
    tune_driver(None)  # as the command line does
    with Runner(None, workers=args.workers) as runner:
        for _ in range(args.repeats):
            clear_store(cfg.store)
            if args.cold:
                drop_from_page_cache(files)
            t0 = time.perf_counter()
            summary = run_job(cfg, runner, force=True)
            totals.append(time.perf_counter() - t0)
            stage_times.append(summary.times_s)
            stats = summary.stats
        rss = worker_peak_rss_mb(runner.client)
    cc = None if args.no_cloudcompare else cloudcompare_load(files)
    gauge_after = machine_gauge()
    grid = stats["grid_points"]
    whole = median(totals)
    row = {
        "points": grid, "files": len(files), "workers": args.workers, "methods": cfg.methods,
        "run_s_median": round(whole, 3),
        "run_s_each": [round(t, 3) for t in totals],
        "run_points_per_s_per_core": round(grid / whole / args.workers),
        "stage_s_median": {k: round(median([t[k] for t in stage_times]), 3)
                           for k in stage_times[0]},
        "map": [stats.get("map_rows"), stats.get("map_cols")],
        "map_megapixels": round(stats.get("map_rows", 0) * stats.get("map_cols", 0) / 1e6, 1),
        "peak_rss_mb_per_worker": rss,
        "dask_tasks": stats.get("dask_tasks"),
        # ~2 ms of scheduling a task on a two-worker LocalCluster (benchmarks/README.md)
        "scheduling_share_estimate": round(stats.get("dask_tasks", 0) * 0.002 / whole, 4),
        "cloudcompare_load_s": None if cc is None else round(cc, 3),
        "run_over_cloudcompare_load": None if cc is None else round(whole / cc, 3),
        "repeats": args.repeats,
        "ptx_cold": args.cold,
        # the machine's speed beside the runs (common.machine_gauge): figures of two runs
        # compare only where these agree
        "machine_gauge": {"before": gauge_before, "after": gauge_after},
    }
    print(row, file=sys.stderr)
    name = f"run-{args.methods.replace(',', '+')}-{points // 1_000_000}M"
    if args.cold:
        name += "-cold"
    if args.pixel_m is not None:  # a map size of its own, not a worker count of the default
        name += f"-{round(row['map_megapixels'])}mpx"
    by_workers = previous_by_workers(name)
    by_workers[str(args.workers)] = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), **row}
    result = {**row, "by_workers": dict(sorted(by_workers.items()))}
    if "1" in by_workers and "2" in by_workers:
        result["speedup_1_to_2"] = round(by_workers["1"]["run_s_median"]
                                         / by_workers["2"]["run_s_median"], 3)
    write_results(name, result)


def each_method(args: argparse.Namespace) -> None:
    """Every method of ``--each`` alone, interleaved, with its ratio to nominal's run."""
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.tuning import tune_driver

    methods = list(dict.fromkeys(["nominal", *args.each.split(",")]))
    points = int(args.points * 1_000_000)
    out = simulated(points)
    base = load_job(str(out / "job.toml"), env={})
    base = dataclasses.replace(base, store=str(WORK / f"run-{points // 1_000_000}M.zarr"))
    times: dict[str, list[float]] = {m: [] for m in methods}
    stages: dict[str, list[dict[str, float]]] = {m: [] for m in methods}
    gauge_before = machine_gauge()
    tune_driver(None)  # as the command line does
    with Runner(None, workers=args.workers) as runner:
        for round_ in range(args.repeats + 1):   # round 0 warms the workers up, not counted
            for m in methods:
                cfg = dataclasses.replace(base, methods=(m,))
                clear_store(cfg.store)
                t0 = time.perf_counter()
                summary = run_job(cfg, runner, force=True)
                if round_:
                    times[m].append(time.perf_counter() - t0)
                    stages[m].append(summary.times_s)
    nominal = median(times["nominal"])
    row = {
        "points": points, "workers": args.workers, "repeats": args.repeats,
        "machine_gauge": {"before": gauge_before, "after": machine_gauge()},
        "methods": {m: {"run_s_median": round(median(times[m]), 3),
                        "run_s_each": [round(t, 3) for t in times[m]],
                        "over_nominal": round(median(times[m]) / nominal, 3),
                        "stage_s_median": {k: round(median([t[k] for t in stages[m]]), 3)
                                           for k in stages[m][0]}}
                    for m in methods},
    }
    print(row, file=sys.stderr)
    write_results(f"run-each-{points // 1_000_000}M", row)


def previous_by_workers(name: str) -> dict:
    """The ``by_workers`` entries of an earlier results file of the same benchmark."""
    import json

    from common import RESULTS

    path = RESULTS / f"{name}.json"
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return dict(old.get("by_workers", {}))


if __name__ == "__main__":
    main()

"""Ingest and slicing throughput on simulated furnaces, beside pandas' C parser on the same files.

    python benchmarks/bench_ingest.py [--sizes 20,60] [--repeats 3] [--workers 2]

Reports points per second per core (median of the repeats), the ratio to
``pandas.read_csv(engine="c")`` parsing the same PTX files in the same run, and the peak RSS of
every Dask worker. Results go to ``benchmarks/results/ingest.json``.

The ingest tasks slice their chunks while the points are in memory, so the ingest stage's time
includes the wireframe slicing and the sections stage's is the CSR layout and writes alone;
compare their sum with results from before that change.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # the repository

from common import WORK, clear_store, median, simulated, worker_peak_rss_mb, write_results  # noqa: E402


def pandas_parse(files: list[Path]) -> tuple[float, int]:
    """pandas' C parser on the files, in a fresh process: this one has the workers' malloc
    settings (``furnace_wall.pipeline.tuning.tune_driver``), which are not pandas'."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_pandas_parse, [str(f) for f in files]).result()


def _pandas_parse(files: list[str]) -> tuple[float, int]:
    import pandas as pd

    t0 = time.perf_counter()
    n = 0
    for f in files:
        df = pd.read_csv(f, sep=" ", header=None, skiprows=10, engine="c", dtype=np.float64)
        n += len(df)
    return time.perf_counter() - t0, n


def warm(files: list[Path]) -> None:
    for f in files:
        with open(f, "rb") as fh:
            while fh.read(1 << 24):
                pass


def slicing_kernel(store_url: str) -> float:
    """The slicing kernel alone on one thread: grid points per second."""
    import numba

    from furnace_wall.storage.store import FurnaceStore
    from furnace_wall.tasks.slicing import slice_grid

    numba.set_num_threads(1)
    store = FurnaceStore.open(store_url)
    columns, rows, _ = store.points.shape(0)
    # as the ingest tasks slice: the stored float32 offsets and their origin
    block, origin = store.points.read_offsets(0, 0, min(columns, 2000))
    slice_grid(block[:10], origin=origin)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        slice_grid(block, origin=origin)
        times.append(time.perf_counter() - t0)
    return block.shape[0] * block.shape[1] / median(times)


def run_size(points: int, repeats: int, workers: int) -> dict:
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.tuning import tune_driver

    out = simulated(points)
    cfg = load_job(str(out / "job.toml"), env={})
    cfg = dataclasses.replace(cfg, store=str(WORK / f"bench-{points // 1_000_000}M.zarr"))
    files = [Path(s) for s in cfg.scans]
    size_gb = sum(f.stat().st_size for f in files) / 1e9
    warm(files)
    base_t, base_n = pandas_parse(files)
    ingest_t, slice_t, rss = [], [], []
    stats = {}
    tune_driver(None)  # as the command line does
    with Runner(None, workers=workers) as runner:
        for _ in range(repeats):
            clear_store(cfg.store)
            summary = run_job(cfg, runner, force=True, until="sections")
            ingest_t.append(summary.times_s["ingest"])
            slice_t.append(summary.times_s["sections"])
            stats = summary.stats
        rss = worker_peak_rss_mb(runner.client)
    grid = stats["grid_points"]
    kernel = slicing_kernel(cfg.store)
    row = {
        "points": grid, "files": len(files), "ptx_gb": round(size_gb, 3), "workers": workers,
        "ingest_s_median": round(median(ingest_t), 3),
        "ingest_points_per_s_per_core": round(grid / median(ingest_t) / workers),
        "sections_s_median": round(median(slice_t), 3),
        "sections_points_per_s_per_core": round(grid / median(slice_t) / workers),
        "slicing_kernel_points_per_s_1_thread": round(kernel),
        "pandas_c_s": round(base_t, 3),
        "pandas_c_points_per_s_per_core": round(base_n / base_t),
        "ingest_vs_pandas_per_core": round((grid / median(ingest_t) / workers) / (base_n / base_t), 2),
        "peak_rss_mb_per_worker": rss,
        "section_points": stats.get("section_points"),
        "repeats": repeats,
    }
    print(row, file=sys.stderr)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,60", help="millions of points, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    rows = [run_size(int(float(s) * 1_000_000), args.repeats, args.workers)
            for s in args.sizes.split(",")]
    write_results("ingest", {"benchmark": "ingest+sections", "runs": rows})


if __name__ == "__main__":
    main()

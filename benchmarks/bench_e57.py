"""PTX beside structured E57: the same simulated furnace ingested and run end to end in one run.

    python benchmarks/bench_e57.py [--points 60] [--repeats 1] [--workers 2]

For each format: the ingest stage (with the slicing it does while the points are in memory) and
the whole job (every stage, methods nominal and robust), points per second per core (median of
the repeats), the peak RSS of every Dask worker; then scan 0 ingested on one core in this
process, PTX and E57 in turn (the fairest comparison on a machine shared with other work); and
a profile of one E57 scan's ingest task in this process (where its time goes: libE57's
decoding, the conversion to grid cells, the scatter kernel, the Zarr writes, the sections
tiles). Results go to ``benchmarks/results/e57.json``.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import os
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # the repository

from common import WORK, clear_store, machine, median, worker_peak_rss_mb, write_results  # noqa: E402

FORMATS = ("ptx", "e57")
METHODS = ("nominal", "robust")


def simulated(points: int, file_format: str, seed: int = 11) -> Path:
    """The furnace of about ``points`` points in ``file_format`` (made once, kept)."""
    from furnace_wall.pipeline.simulate import write_simulation

    out = WORK / f"furnace-{points / 1e6:g}M-s{seed}-{file_format}"
    if not (out / "job.toml").exists():
        t0 = time.perf_counter()
        write_simulation(out, preset="furnace", seed=seed, points=points,
                         file_format=file_format)
        print(f"simulated {points:,} points as {file_format} in "
              f"{time.perf_counter() - t0:.1f} s -> {out}", file=sys.stderr)
    return out


def warm(files: list[Path]) -> None:
    for f in files:
        with open(f, "rb") as fh:
            while fh.read(1 << 24):
                pass


def run_format(points: int, file_format: str, repeats: int, workers: int) -> dict:
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner

    out = simulated(points, file_format)
    cfg = load_job(str(out / "job.toml"), env={})
    cfg = dataclasses.replace(cfg, store=str(WORK / f"bench-e57-{file_format}.zarr"),
                              methods=METHODS)
    files = [Path(s) for s in cfg.scans]
    warm(files)
    ingest_t, total_t = [], []
    stats: dict = {}
    with Runner(None, workers=workers) as runner:
        # the workers load the numba kernels and libE57 once, untimed, as a long job does
        clear_store(cfg.store)
        run_job(cfg, runner, force=True, until="sections")
        for _ in range(repeats):
            clear_store(cfg.store)
            s = run_job(cfg, runner, force=True, until="sections")
            ingest_t.append(s.times_s["ingest"])
            clear_store(cfg.store)
            t0 = time.perf_counter()
            s = run_job(cfg, runner, force=True)
            total_t.append(time.perf_counter() - t0)
            stats = s.stats
        rss = worker_peak_rss_mb(runner.client)
    grid = int(stats["grid_points"])
    row = {
        "format": file_format, "files": len(files), "grid_points": grid,
        "file_mb": round(sum(f.stat().st_size for f in files) / 1e6, 1), "workers": workers,
        "ingest_s_median": round(median(ingest_t), 3),
        "ingest_points_per_s_per_core": round(grid / median(ingest_t) / workers),
        "run_s_median": round(median(total_t), 3),
        "run_points_per_s_per_core": round(grid / median(total_t) / workers),
        "peak_rss_mb_per_worker": rss, "repeats": repeats,
    }
    print(row, file=sys.stderr)
    return row


#: functions of the E57 ingest task the profile reports, by what they stand for
PROFILED = {
    "libE57 decoding (CompressedVectorReader.read)": "pye57\\.libe57\\.read",
    "grid cells of the records (_cells)": "ingest_e57.py:.*\\(_cells\\)",
    "scatter kernel (scatter_records)": "gridscatter.py:.*\\(scatter_records\\)",
    "Zarr writes of points (ScanPoints.write)": "points_store.py:.*\\(write\\)",
    "sections tiles (read back + slice + stage)": "sections.py:.*\\(stage_tile\\)",
    "read back for the tiles (ScanPoints.read_offsets)": "points_store.py:.*\\(read_offsets\\)",
}


def profile_e57_scan(points: int) -> dict:
    """One E57 scan's ingest task in this process under cProfile: seconds by part."""
    import re

    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import open_or_create
    from furnace_wall.pipeline.stages import ingest as ingest_stage
    from furnace_wall.pipeline.stages.ingest_e57 import (
        E57Job,
        block_records,
        index_e57,
        ingest_e57_scan,
    )
    from furnace_wall.pipeline.stages.staging import sections_origin

    out = simulated(points, "e57")
    cfg = load_job(str(out / "job.toml"), env={})
    cfg = dataclasses.replace(cfg, store=str(WORK / "bench-e57-profile.zarr"),
                              scans=cfg.scans[:1])
    clear_store(cfg.store)
    store, _ = open_or_create(cfg, force=True)
    (h,) = index_e57(cfg.scans[0])
    plan = ingest_stage.ScanPlan(0, ingest_stage.regroup(h, cfg.ingest.chunk_points))
    ingest_stage.create_point_arrays(store, [plan])
    slicing = ingest_stage.Slicing(cfg.sections.interval_m, cfg.sections.jump_factor)
    job = E57Job(0, plan.header, block_records(cfg.ingest.chunk_points), sections_origin(store))
    ingest_e57_scan(job, store.url, slicing)  # numba kernels loaded before the clock
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    ingest_e57_scan(job, store.url, slicing)
    prof.disable()
    wall = time.perf_counter() - t0
    st = pstats.Stats(prof)
    parts = {}
    for label, pattern in PROFILED.items():
        rx = re.compile(pattern)
        parts[label] = round(sum(v[3] for k, v in st.stats.items()  # type: ignore[attr-defined]
                                 if rx.search(f"{k[0]}:{k[1]}({k[2]})")), 3)
    clear_store(cfg.store)
    cells = h.columns * h.rows
    return {"scan_grid_points": cells, "task_s": round(wall, 3),
            "task_points_per_s_1_core": round(cells / wall), "seconds_by_part": parts}


def one_core_pair(points: int, repeats: int = 5) -> dict:
    """Scan 0 of the furnace ingested in this process, PTX and E57 in turn (``repeats`` times,
    interleaved, best kept: on a machine shared with other work the best is the least
    disturbed): index (PTX: its newline pass; E57: its metadata) and ingest tasks with their
    slicing, grid points per second on one core."""
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import open_or_create
    from furnace_wall.pipeline.stages import ingest as ingest_stage
    from furnace_wall.pipeline.stages.ingest_e57 import (
        E57Job,
        block_records,
        index_e57,
        ingest_e57_scan,
    )
    from furnace_wall.pipeline.stages.staging import sections_origin
    from furnace_wall.storage.ptx import index_ptx

    best: dict[str, list[float]] = {"ptx": [], "e57": []}
    cells = 0
    for rep in range(repeats + 1):  # the first round loads the kernels, untimed
        for fmt in FORMATS:
            cfg = load_job(str(simulated(points, fmt) / "job.toml"), env={})
            cfg = dataclasses.replace(cfg, store=str(WORK / f"bench-e57-one-{fmt}.zarr"),
                                      scans=cfg.scans[:1])
            clear_store(cfg.store)
            store, _ = open_or_create(cfg, force=True)
            slicing = ingest_stage.Slicing(cfg.sections.interval_m, cfg.sections.jump_factor)
            t0 = time.perf_counter()
            if fmt == "ptx":
                (h,) = index_ptx(cfg.scans[0], 1)
            else:
                (h,) = index_e57(cfg.scans[0])
            t_index = time.perf_counter() - t0
            plan = ingest_stage.ScanPlan(0, ingest_stage.regroup(h, cfg.ingest.chunk_points))
            ingest_stage.create_point_arrays(store, [plan])
            origin = sections_origin(store)
            t0 = time.perf_counter()
            if fmt == "ptx":
                for j in ingest_stage.chunk_jobs(plan, h, origin):
                    ingest_stage.ingest_chunk(j, store.url, slicing)
            else:
                ingest_e57_scan(E57Job(0, plan.header, block_records(cfg.ingest.chunk_points),
                                       origin), store.url, slicing)
            t_ingest = time.perf_counter() - t0
            cells = h.columns * h.rows
            clear_store(cfg.store)
            if rep:
                best[fmt].append(t_index + t_ingest)
    out = {f"{f}_points_per_s_1_core": round(cells / min(best[f])) for f in FORMATS}
    out["scan_grid_points"] = cells
    out["e57_over_ptx"] = round(min(best["ptx"]) / min(best["e57"]), 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=float, default=60, help="millions of points")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    points = int(args.points * 1_000_000)
    rows = [run_format(points, f, args.repeats, args.workers) for f in FORMATS]
    prof = profile_e57_scan(points)
    print(prof, file=sys.stderr)
    pair = one_core_pair(points)
    print(pair, file=sys.stderr)
    by = {r["format"]: r for r in rows}
    write_results("e57", {
        "benchmark": "ptx vs structured e57: ingest and whole run", "machine": machine(),
        "points": points, "runs": rows, "e57_scan_profile": prof, "one_core_scan_0": pair,
        "e57_over_ptx_ingest_per_core": round(by["e57"]["ingest_points_per_s_per_core"]
                                              / by["ptx"]["ingest_points_per_s_per_core"], 2),
        "e57_over_ptx_run_per_core": round(by["e57"]["run_points_per_s_per_core"]
                                           / by["ptx"]["run_points_per_s_per_core"], 2),
    })


if __name__ == "__main__":
    main()

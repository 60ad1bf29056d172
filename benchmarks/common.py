"""Shared pieces of the benchmarks: simulated inputs, timing, peak memory, JSON results."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
WORK = Path(os.environ.get("FURNACE_BENCH_WORK", HERE / "work"))
RESULTS = HERE / "results"


def simulated(points: int, *, seed: int = 11, scale: float = 1.0) -> Path:
    """A simulated furnace of about ``points`` points (made once, kept under benchmarks/work)."""
    from furnace_wall.pipeline.simulate import write_simulation

    out = WORK / f"furnace-{points // 1_000_000}M-s{seed}"
    if not (out / "job.toml").exists():
        t0 = time.perf_counter()
        write_simulation(out, preset="furnace", seed=seed, scale=scale, points=points)
        print(f"simulated {points:,} points in {time.perf_counter() - t0:.1f} s -> {out}",
              file=sys.stderr)
    return out


def worker_peak_rss_mb(client: Any) -> dict[str, float]:
    """Peak RSS of every worker process since it started (MB)."""
    def _peak() -> float:
        import resource as r

        return r.getrusage(r.RUSAGE_SELF).ru_maxrss / 1024.0

    return {k: round(v, 1) for k, v in client.run(_peak).items()}


def clear_store(url: str) -> None:
    """Delete a store a previous run left, before the clock starts: a timed ``run_job(...,
    force=True)`` then measures the job, not the deletion (0.1-0.5 s at 60 M points here)."""
    from furnace_wall.storage.store import remove_store, store_exists

    if store_exists(url):
        remove_store(url)


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def machine() -> dict[str, Any]:
    return {"cpus": os.cpu_count(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


#: lines of the gauge's PTX text (about 7.6 MB of it)
GAUGE_LINES = 200_000
#: fresh pages the gauge touches (MiB)
GAUGE_FRESH_MIB = 128


def machine_gauge(repeats: int = 5) -> dict[str, float]:
    """How fast this machine is now, on the two costs that move most with the hour on the
    benchmarks' VM (the same code ran 2-3x slower in some hours than in others): one thread
    parsing a fixed buffer of PTX point lines with the ingest kernel (ns a line, median of
    ``repeats``; the parse is a quarter of a run's worker time), and first touches of memory
    the process has not used before (us a 4 KiB page: the stores' writes take fresh pages of
    page cache). A run's figures compare with another's in the light of these, taken beside
    each; the workload is fixed, so the numbers move with the machine alone, except where the
    parse kernel itself changed: its bound-free digit loops (commit 3fe19d0) parse ~15 % faster,
    so gauges from before it read that much higher for the same hour."""
    import mmap

    import numpy as np

    from furnace_wall.tasks.textparse import format_line_bytes, format_point_lines, parse_point_lines

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-12.0, 12.0, size=(GAUGE_LINES, 3))
    inten = rng.uniform(0.0, 1.0, size=GAUGE_LINES)
    # the text as the PTX writer makes it (6 decimals), in a writable buffer as the ingest's are
    out = np.empty(GAUGE_LINES * format_line_bytes(6), dtype=np.uint8)
    done, nbytes = format_point_lines(xyz, inten, None, 0, 6, False, out)
    assert done == GAUGE_LINES
    buf = out[:nbytes]
    eye = np.eye(4)
    parse_point_lines(buf, GAUGE_LINES, 4, eye)  # compiled or loaded from the cache first
    per_line = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        parse_point_lines(buf, GAUGE_LINES, 4, eye)
        per_line.append((time.perf_counter() - t0) / GAUGE_LINES * 1e9)
    n = GAUGE_FRESH_MIB << 20
    touch = []
    for _ in range(repeats):
        m = mmap.mmap(-1, n)  # anonymous: pages the process has never had
        view = np.frombuffer(m, dtype=np.uint8)
        t0 = time.perf_counter()
        view[::mmap.PAGESIZE] = 1
        touch.append((time.perf_counter() - t0) / (n // mmap.PAGESIZE) * 1e6)
        del view
        m.close()
    return {"parse_ns_per_line_1_thread": round(median(per_line), 1),
            "fresh_page_us": round(median(touch), 2)}


def write_results(name: str, data: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **data}, indent=1))
    print(f"wrote {path}", file=sys.stderr)
    return path


def drop_from_page_cache(paths: list[Path]) -> None:
    """Drop the files' pages from the OS page cache (their clean pages: no root needed), so the
    next run reads them from the disk, as it would scans just copied over from a scanner."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


"""Shared pieces of the benchmarks: simulated inputs, timing, peak memory, JSON results."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
WORK = Path(os.environ.get("FURNACE_BENCH_WORK", HERE / "work"))
RESULTS = HERE / "results"


def simulated(points: int, *, seed: int = 11, scale: float = 1.0) -> Path:
    """A simulated furnace of about ``points`` points (made once, kept under benchmarks/work)."""
    from pipeline.simulate import write_simulation

    out = WORK / f"furnace-{points // 1_000_000}M-s{seed}"
    if not (out / "job.toml").exists():
        t0 = time.perf_counter()
        write_simulation(out, preset="furnace", seed=seed, scale=scale, points=points)
        print(f"simulated {points:,} points in {time.perf_counter() - t0:.1f} s -> {out}",
              file=sys.stderr)
    return out


def peak_rss_self_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker_peak_rss_mb(client: Any) -> dict[str, float]:
    """Peak RSS of every worker process since it started (MB)."""
    def _peak() -> float:
        import resource as r

        return r.getrusage(r.RUSAGE_SELF).ru_maxrss / 1024.0

    return {k: round(v, 1) for k, v in client.run(_peak).items()}


def clear_store(url: str) -> None:
    """Delete a store a previous run left, before the clock starts: a timed ``run_job(...,
    force=True)`` then measures the job, not the deletion (0.1-0.5 s at 60 M points here)."""
    from storage.store import remove_store, store_exists

    if store_exists(url):
        remove_store(url)


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def machine() -> dict[str, Any]:
    return {"cpus": os.cpu_count(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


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


def drop_page_cache_hint() -> None:
    """Reading the files once brings them into the OS cache, as PERFORMANCE.md measured."""
    subprocess.run(["sync"], check=False)

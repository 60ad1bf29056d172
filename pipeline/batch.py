"""``furnace batch``: many furnaces on one Dask cluster at once, each to its own store.

A manifest (TOML) lists the job files::

    [batch]
    summary = "summary.json"      # optional: where the summary table is written as JSON
    concurrency = 4               # optional: furnaces in flight at once (default 4)

    [[furnace]]
    job = "bf1/job.toml"          # relative to the manifest
    name = "bf1"                  # optional (default: the job's name)

Every furnace runs its stages in its own driver thread, all submitting to the same cluster, so
the cluster stays busy across furnaces. A furnace that fails (bad input, a store of another job)
stops alone: its error is in the summary and the others go on.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from furnace_wall.pipeline.config import JobConfig, load_job, read_toml
from furnace_wall.pipeline.inputs import normalise_location
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.storage.errors import FurnaceError, JobError


@dataclass(frozen=True, slots=True)
class BatchItem:
    name: str
    job: str


@dataclass
class BatchResult:
    name: str
    job: str
    store: str | None
    status: str                 # "ok" or "failed"
    points: int | None = None
    regions: int | None = None
    seconds: float = 0.0
    error: str | None = None


@dataclass(frozen=True, slots=True)
class Manifest:
    path: str
    items: tuple[BatchItem, ...]
    summary: str | None
    concurrency: int


def load_manifest(path: str) -> Manifest:
    data = read_toml(path, "manifest")
    base = Path(path).parent
    entries = data.get("furnace", [])
    if not isinstance(entries, list) or not entries:
        raise JobError(f"{path}: no [[furnace]] entries")
    items, seen = [], set()
    for i, e in enumerate(entries, 1):
        if not isinstance(e, dict) or not isinstance(e.get("job"), str):
            raise JobError(f"{path}: [[furnace]] #{i} needs job = \"path/to/job.toml\"")
        job = e["job"] if "://" in e["job"] or Path(e["job"]).is_absolute() else str(base / e["job"])
        name = str(e.get("name") or Path(job).parent.name or f"furnace-{i}")
        if name in seen:
            raise JobError(f"{path}: furnace name {name!r} is used twice")
        seen.add(name)
        items.append(BatchItem(name, job))
    meta = data.get("batch", {})
    if not isinstance(meta, dict):
        raise JobError(f"{path}: batch must be a table ([batch])")
    summary = meta.get("summary")
    if summary is not None and not isinstance(summary, str):
        raise JobError(f"{path}: [batch] summary must be a path (a string)")
    if summary is not None:
        summary = str(base / summary) if not Path(summary).is_absolute() else summary
    concurrency = meta.get("concurrency", 4)
    if isinstance(concurrency, bool) or not isinstance(concurrency, int) or concurrency < 1:
        raise JobError(f"{path}: [batch] concurrency must be an integer >= 1")
    return Manifest(str(path), tuple(items), summary, concurrency)


class _FurnaceProgress:
    """Adapts one furnace's stages to one row of a shared progress display."""

    def __init__(self, name: str, update: Callable[[str, str, int, int], None]) -> None:
        self.name = name
        self.update = update

    @contextlib.contextmanager
    def stage(self, label: str, total: int) -> Iterator[Callable[[], None]]:
        done = [0]
        lock = threading.Lock()
        self.update(self.name, label, 0, total)

        def advance() -> None:
            with lock:
                done[0] += 1
                self.update(self.name, label, done[0], total)

        yield advance


def _run_one(item: BatchItem, runner: Runner, force: bool,
             update: Callable[[str, str, int, int], None]) -> BatchResult:
    t0 = time.perf_counter()
    cfg: JobConfig | None = None
    try:
        cfg = load_job(item.job)
        sub = Runner.__new__(Runner)
        sub.__dict__.update(runner.__dict__)
        sub.progress = _FurnaceProgress(item.name, update)
        summary = run_job(cfg, sub, force=force)
        update(item.name, "done", 1, 1)
        stats = summary.stats
        n_regions = sum(v for k, v in stats.items() if k.startswith("regions_"))
        return BatchResult(item.name, item.job, cfg.store, "ok", stats.get("points"),
                           n_regions if any(k.startswith("regions_") for k in stats) else None,
                           time.perf_counter() - t0)
    except FurnaceError as exc:
        update(item.name, "failed", 1, 1)
        return BatchResult(item.name, item.job, cfg.store if cfg else None, "failed",
                           seconds=time.perf_counter() - t0, error=str(exc))
    except Exception as exc:  # a bug or a lost cluster must not hide the other furnaces
        update(item.name, "failed", 1, 1)
        return BatchResult(item.name, item.job, cfg.store if cfg else None, "failed",
                           seconds=time.perf_counter() - t0,
                           error=f"{type(exc).__name__}: {exc}")


def check_manifest(manifest: Manifest) -> list[JobConfig]:
    """Refuse a batch before any furnace starts: a job file that is missing or invalid, two
    furnaces writing the same store (paths and URLs normalised), or a summary that cannot be
    written. Returns the furnaces' jobs, in manifest order.

    Raises
    ------
    FurnaceError
        Naming the manifest and what is wrong.
    """
    jobs = []
    stores: dict[str, str] = {}
    for item in manifest.items:
        try:
            cfg = load_job(item.job)
        except FurnaceError as exc:
            raise JobError(f"{manifest.path}: furnace {item.name!r}: {exc}") from None
        key = normalise_location(cfg.store)
        if key in stores:
            raise JobError(f"{manifest.path}: furnaces {stores[key]!r} and {item.name!r} both "
                           f"write the store {cfg.store}")
        stores[key] = item.name
        jobs.append(cfg)
    if manifest.summary:
        check_summary_path(manifest.summary, where=manifest.path)
    return jobs


def check_summary_path(path: str, *, where: str) -> None:
    """Refuse a summary path that is a folder, under a file, in a folder the user may not write,
    or a file that is not a summary this command wrote (it is replaced only then)."""
    out = Path(path)
    if out.is_dir():
        raise JobError(f"{where}: summary {path}: is a folder")
    if out.exists():
        try:
            ours = "furnaces" in json.loads(out.read_text(encoding="utf-8"))
        except (OSError, ValueError, TypeError):
            ours = False
        if not ours:
            raise JobError(f"{where}: summary {path}: a file that is not a batch summary "
                           "exists there (it is never overwritten)")
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise JobError(f"{where}: summary {path}: is under {parent}, which is a file")
    if not os.access(parent if not out.exists() else out, os.W_OK):
        raise JobError(f"{where}: summary {path}: no permission to write in {parent}")


def run_batch(manifest: Manifest, runner: Runner, *, force: bool = False,
              update: Callable[[str, str, int, int], None] | None = None) -> list[BatchResult]:
    """Run every furnace of the manifest on ``runner``'s cluster; results in manifest order.

    The manifest is checked first (:func:`check_manifest`): a batch that cannot finish well
    does not start."""
    check_manifest(manifest)
    update = update or (lambda *a: None)
    with ThreadPoolExecutor(max_workers=manifest.concurrency, thread_name_prefix="furnace") as ex:
        futures = [ex.submit(_run_one, item, runner, force, update) for item in manifest.items]
        results = [f.result() for f in futures]
    if manifest.summary:
        write_summary(manifest.summary, results)
    return results


def write_summary(path: str, results: list[BatchResult]) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".partial")
    tmp.write_text(json.dumps({"furnaces": [asdict(r) for r in results],
                               "ok": all(r.status == "ok" for r in results)}, indent=1))
    tmp.replace(out)

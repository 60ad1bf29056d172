"""A whole job: every stage in order, skipping stages a previous run of the same job finished.

Stages run one after another, with two overlaps where the data allow: the ingest tasks also
slice their chunks for the sections stage (when the job goes on to it), and the raster stage's
pyramid and quicklook tasks run beside the regions stage (which needs only level 0). A stage is
marked complete only when all its tasks are done, in stage order.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import platform
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import fsspec

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.runner import Finishing, Runner
from furnace_wall.storage.consolidated import consolidate
from furnace_wall.storage.errors import FurnaceError, NoSpaceError, StoreError
from furnace_wall.storage.integrity import check_store
from furnace_wall.storage.store import FORMAT_VERSION, FurnaceStore, remove_store, store_exists

log = logging.getLogger(__name__)

STAGES = ("ingest", "sections", "fit", "raster", "regions")
#: seconds a failed job waits for the fit stage's warm-up thread (see ``_stop_warm_up``)
WARM_UP_WAIT_S = 2.0


def software_versions() -> dict[str, str]:
    import dask
    import numba
    import numpy
    import scipy
    import zarr

    from furnace_wall.pipeline import __name__ as _pkg  # noqa: F401

    return {"furnace-wall": _package_version(), "python": platform.python_version(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "numba": numba.__version__,
            "dask": dask.__version__, "zarr": zarr.__version__}


def _package_version() -> str:
    from furnace_wall.pipeline.version import package_version

    return package_version()


def fingerprint(cfg: JobConfig) -> str:
    """A hash of the parameters and of each scan file's name, size and modification time."""
    files = []
    for url in cfg.scans:
        fs, path = fsspec.core.url_to_fs(url)
        try:
            info = fs.info(path)
        except FileNotFoundError:
            raise FurnaceError(f"{url}: no such scan file") from None
        files.append([url, int(info.get("size") or 0), str(info.get("mtime") or info.get("LastModified") or "")])
    blob = json.dumps({"params": cfg.parameters(), "files": files}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class JobSummary:
    store: str
    stats: dict[str, Any] = field(default_factory=dict)
    times_s: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)


def open_or_create(cfg: JobConfig, *, force: bool) -> tuple[FurnaceStore, bool]:
    """The job's store: resumed when it is of the same job, else new. Returns (store, fresh).

    The inputs and ``--out`` are checked first (``furnace_wall.pipeline.inputs``): nothing is
    written for a job that would fail on them."""
    from furnace_wall.pipeline.inputs import check_job

    check_job(cfg, force=force)
    fp = fingerprint(cfg)
    if store_exists(cfg.store) and not force:
        store = FurnaceStore.open(cfg.store, mode="r+")
        check_store(store)  # a resumed stage reads what the complete ones wrote
        old = store.attrs.get("fingerprint")
        if store.format_version != FORMAT_VERSION:
            raise StoreError(
                f"{cfg.store}: the store is of format {store.format_version}, this version of the "
                f"software writes format {FORMAT_VERSION} and cannot resume it; use --force to "
                "replace it or choose another --out")
        if old != fp:
            raise StoreError(
                f"{cfg.store}: the store holds another job's results (different inputs or "
                "parameters); use --force to replace it or choose another --out")
        return store, False
    # with --force, create() replaces a furnace store's own entries (and nothing else)
    store = FurnaceStore.create(cfg.store, overwrite=force, attrs={
        "job": cfg.to_dict(), "software": software_versions(), "fingerprint": fp})
    return store, True


def run_job(
    cfg: JobConfig,
    runner: Runner,
    *,
    force: bool = False,
    until: str | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> JobSummary:
    """Run (or resume) every stage of ``cfg`` up to ``until`` (inclusive)."""
    from furnace_wall.pipeline.stages import ingest as ingest_stage
    from furnace_wall.pipeline.stages import sections as sections_stage

    store, fresh = open_or_create(cfg, force=force)
    runner.tasks = 0
    summary = JobSummary(store=cfg.store)
    wanted = STAGES if until is None else STAGES[: STAGES.index(until) + 1]
    # a stage whose last tasks still run while the next stages start (the sections stage's
    # writes, which nothing later reads, beside the fit and raster stages; the raster stage's
    # pyramid and quicklook tasks beside the regions): it is marked complete, before any later
    # stage, once they are done
    unfinished: list[tuple[str, dict[str, Any], Finishing]] = []
    writes = None  # the sections stage's, when it ran in this call
    warm = None  # the fit stage's driver code, loading while the workers ingest
    if runner.distributed and "fit" in wanted and not store.is_complete("fit"):
        warm = threading.Thread(target=_warm_up_fit, args=(cfg,), name="fit-warm-up",
                                daemon=True)
        warm.start()
    try:
        for stage in wanted:
            if store.is_complete(stage):
                summary.skipped.append(stage)
                summary.stats.update(store.stages()[stage])
                continue
            if on_stage:
                on_stage(stage)
            t0 = time.perf_counter()
            tail: Finishing | None = None
            if stage == "ingest":
                slicing = None
                if "sections" in wanted:
                    slicing = ingest_stage.Slicing(cfg.sections.interval_m,
                                                   cfg.sections.jump_factor)
                plans, results = ingest_stage.run_ingest(cfg, store, runner, slicing=slicing)
                info = {"scans": len(plans), "points": sum(r.points for r in results),
                        "missing": sum(r.missing for r in results),
                        "grid_points": sum(r.points + r.missing for r in results)}
            elif stage == "sections":
                # its writes run beside the fit stage's circle fits (sections_stage.Writes)
                s, writes = sections_stage.start_sections(cfg, store, runner)
                tail = writes
                info = {"section_points": s.n_points, "planes": s.n_planes}
            elif stage == "fit":
                from furnace_wall.pipeline.stages import fit as fit_stage

                if warm is not None:
                    warm.join()  # long done, unless the job is tiny
                info = fit_stage.run_fit(cfg, store, runner, staged=writes)
            elif stage == "raster":
                from furnace_wall.pipeline.stages import raster as raster_stage

                info, tail = raster_stage.start_raster(cfg, store, runner)
            elif stage == "regions":
                from furnace_wall.pipeline.stages import regions as regions_stage

                info = regions_stage.run_regions(cfg, store, runner)
            else:  # pragma: no cover - STAGES is closed
                raise AssertionError(stage)
            if stage != wanted[-1] and (tail is not None or unfinished):
                # its time stops here: its last tasks run in the next stage's time; a stage
                # done while an earlier one still finishes is marked complete after it
                summary.times_s[stage] = time.perf_counter() - t0
                unfinished.append((stage, info, tail or _DONE))
                continue
            if tail is not None:
                tail.wait()
            _finish_stages(store, summary, unfinished)
            summary.times_s[stage] = time.perf_counter() - t0
            _complete(store, summary, stage, info)
        _finish_stages(store, summary, unfinished)
    except FurnaceError:
        for *_, tail in unfinished:
            tail.cancel()
        _stop_warm_up(warm)
        if fresh and not store.stages():
            remove_store(cfg.store)  # bad input before anything finished: leave nothing behind
        raise
    except BaseException as exc:
        for *_, tail in unfinished:
            tail.cancel()
        _stop_warm_up(warm)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            # the store is kept for the resume: every stage it lists complete is whole
            raise NoSpaceError(
                f"{cfg.store}: no space left on its device (stages complete: "
                f"{', '.join(store.stages()) or 'none'}); free some and run the same command "
                "again to resume") from exc
        raise
    store.set_attrs(content_version=uuid.uuid4().hex[:12])
    consolidate(store.url)  # after the root's last attribute write, resumed runs too
    summary.stats["dask_tasks"] = runner.tasks
    return summary


def _stop_warm_up(warm: threading.Thread | None) -> None:
    """On a job's failure: wait for the fit stage's warm-up to end (loading its code from
    numba's cache is short), but not for long (on a fresh machine it compiles the kernels
    first): the error is not held up, and the thread, a daemon, only loads code."""
    if warm is not None:
        warm.join(timeout=WARM_UP_WAIT_S)


def _warm_up_fit(cfg: JobConfig) -> None:
    # the stage's module is imported here too, off the thread that starts the ingest
    from furnace_wall.pipeline.stages import fit as fit_stage

    fit_stage.warm_up(cfg)


class _Done:
    """The tail of a stage with nothing left running (:class:`furnace_wall.pipeline.runner.Finishing`)."""

    def wait(self) -> None:
        pass

    def cancel(self) -> None:
        pass


_DONE = _Done()


def _complete(store: FurnaceStore, summary: JobSummary, stage: str, info: dict[str, Any]) -> None:
    store.mark_complete(stage, info)
    store.ledger.clear(stage)
    # the last write of the stage, so outside readers see what it finished
    consolidate(store.url)
    summary.stats.update(info)


def _finish_stages(store: FurnaceStore, summary: JobSummary,
                   unfinished: list[tuple[str, dict[str, Any], Finishing]]) -> None:
    """Wait for the stages still finishing and mark them complete, in stage order."""
    while unfinished:
        stage, info, tail = unfinished[0]
        tail.wait()
        _complete(store, summary, stage, info)
        unfinished.pop(0)

"""The index and ingest stages: PTX text to ``points/<k>`` in whole Zarr chunks of whole columns.

Index: one task per file makes one pass over its bytes and finds the byte offset of every
column of every scan (``storage.ptx.index_ptx`` with one column per entry). The driver then
groups columns into chunks of about ``ingest.chunk_points`` points, so that an ingest task parses
one chunk of one scan and writes exactly one Zarr chunk of each array: peak memory per task
depends on the chunk size, never on the file size.

On a cluster the two overlap: scans are numbered in job order, so as soon as a file and every
file before it are indexed, the driver creates that file's point arrays and starts its ingest
tasks while the other files are still being indexed.

With ``slicing`` (every job that goes on to the sections stage), an ingest task also parses the
halo columns its tile needs (``tasks.slicing.tile_block_range``: one column before, two after),
slices its columns' wireframe while the points are in memory and stages the tile for the
sections stage (``pipeline.stages.sections.stage_tile``), which then never reads ``points/``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pipeline.config import JobConfig
from pipeline.plancheck import check_disjoint
from pipeline.runner import Runner
from pipeline.stages.sections import TileJob, sections_origin, stage_tile
from storage.errors import PTXFormatError
from storage.ptx import ScanHeader, index_ptx, read_columns
from storage.store import FurnaceStore, registration_origin
from tasks.slicing import tile_block_range

STAGE = "ingest"


@dataclass(frozen=True, slots=True)
class ScanPlan:
    """One scan of the job: its place in the store and its chunked header."""

    k: int
    header: ScanHeader

    @property
    def n_chunks(self) -> int:
        return self.header.n_chunks


@dataclass(frozen=True, slots=True)
class Slicing:
    """The sections stage's parameters, for ingest tasks that slice their chunk."""

    interval_m: float
    jump_factor: float


@dataclass(frozen=True, slots=True)
class ChunkJob:
    """One ingest task: chunk ``chunk`` of scan ``plan.k``, read as columns [lo, hi) (the chunk
    plus the slicing halo) from the byte offsets of columns lo..hi (``column_offsets``: the task
    parses them in pieces as they are read); with ``sections_origin`` (the store's,
    ``pipeline.stages.sections.sections_origin``), it also stages its sections tile."""

    plan: ScanPlan
    chunk: int
    lo: int
    hi: int
    column_offsets: tuple[int, ...]
    sections_origin: tuple[float, float, float] | None = None

    @property
    def start_byte(self) -> int:
        return self.column_offsets[0]

    @property
    def stop_byte(self) -> int:
        return self.column_offsets[-1]

    @property
    def key(self) -> str:
        return task_key(self.plan.k, self.chunk)


def _index_file(path: str) -> list[ScanHeader]:
    return index_ptx(path, 1)


def regroup(header: ScanHeader, chunk_points: int) -> ScanHeader:
    """The same scan indexed by one column per entry, regrouped into chunks of whole columns."""
    if header.chunk_columns != 1:
        raise ValueError("regroup needs a header indexed with one column per chunk")
    per = max(1, min(header.columns, math.ceil(chunk_points / max(header.rows, 1))))
    offsets = header.chunk_offsets
    grouped = tuple(offsets[i] for i in range(0, header.columns, per)) + (offsets[-1],)
    return dataclasses.replace(header, chunk_columns=per, chunk_offsets=grouped)


def chunk_jobs(plan: ScanPlan, columns_header: ScanHeader,
               sections_origin: tuple[float, float, float] | None = None) -> list[ChunkJob]:
    """The scan's ingest tasks; ``columns_header`` is its one-column-per-entry index. With
    ``sections_origin``, each also reads its tile's halo and stages the tile."""
    h = plan.header
    offsets = columns_header.chunk_offsets
    jobs = []
    for c in range(plan.n_chunks):
        c0, c1 = h.chunk_columns_range(c)
        lo, hi = tile_block_range(c0, c1, h.columns) if sections_origin else (c0, c1)
        jobs.append(ChunkJob(plan, c, lo, hi, tuple(int(o) for o in offsets[lo:hi + 1]),
                             sections_origin))
    return jobs


def create_point_arrays(store: FurnaceStore, plans: list[ScanPlan]) -> None:
    for p in plans:
        h = p.header
        store.create_points(
            p.k, columns=h.columns, rows=h.rows, chunk_columns=h.chunk_columns,
            has_rgb=h.n_values == 7, origin=registration_origin(h.matrix_array()),
            attrs={
                "source": h.path, "scan_index": h.index, "columns": h.columns, "rows": h.rows,
                "scanner_position": list(h.scanner_position),
                "scanner_axes": [list(a) for a in h.scanner_axes],
                "matrix": np.asarray(h.matrix_array()).tolist(),
            },
        )


@dataclass(frozen=True, slots=True)
class IngestResult:
    k: int
    chunk: int
    points: int  # valid (not missing) points
    missing: int


def task_key(k: int, chunk: int) -> str:
    return f"s{k}-c{chunk}"


def ingest_chunk(job: ChunkJob, store_url: str, slicing: Slicing | None) -> IngestResult:
    """Parse one chunk of one scan, write it to the store and, with ``slicing``, stage its
    sections tile (one Dask task)."""
    plan, chunk = job.plan, job.chunk
    h = plan.header
    c0, c1 = h.chunk_columns_range(chunk)
    origin = registration_origin(h.matrix_array())
    try:
        # the points as the store keeps them (float32 offsets from the scan's origin), and in
        # world metres as those make them again: a tile sliced here and one sliced from
        # points/ agree bit for bit
        data = read_columns(h, job.lo, job.hi, job.start_byte, job.stop_byte, origin,
                            column_offsets=job.column_offsets)
    except PTXFormatError as exc:
        raise PTXFormatError(exc.path, exc.line, f"{exc.message} (stage ingest: scan {plan.k}, "
                             f"chunk {chunk}, columns {c0}-{c1 - 1})") from None
    own = slice(c0 - job.lo, c1 - job.lo)
    stored = data.offsets
    assert stored is not None
    store = FurnaceStore.open(store_url, mode="r+")
    store.write_points(plan.k, c0, stored[own], data.intensity[own],
                       None if data.rgb is None else data.rgb[own])
    if slicing is not None:
        if job.sections_origin is None:
            raise ValueError(f"ingest task {job.key} stages a sections tile without the "
                             "sections' origin")
        stage_tile(store, TileJob(plan.k, chunk, c0, c1, h.columns), data.xyz, job.lo,
                   slicing.interval_m, slicing.jump_factor, job.sections_origin)
    missing = int(np.isnan(stored[own][..., 0]).sum())
    n_own = (c1 - c0) * h.rows
    result = IngestResult(plan.k, chunk, n_own - missing, missing)
    store.mark_task_done(STAGE, job.key, {"points": result.points, "missing": result.missing})
    return result


def _check_plan(p: ScanPlan) -> None:
    h = p.header
    check_disjoint(f"ingest scan {p.k}",
                   [((a, 0, 0), (b, h.rows, 3)) for a, b in
                    (h.chunk_columns_range(c) for c in range(p.n_chunks))],
                   (h.chunk_columns, h.rows, 3), (h.columns, h.rows, 3))


def run_ingest(cfg: JobConfig, store: FurnaceStore, runner: Runner, *,
               slicing: Slicing | None = None) -> tuple[list[ScanPlan], list[IngestResult]]:
    """Index every file and ingest every chunk; on a resumed run, only the chunks no earlier
    run finished. Returns the scans (in job order) and one result per chunk."""
    done = store.done_tasks(STAGE)
    index = runner.submit("index", _index_file, list(cfg.scans))
    ingest = runner.submit("ingest", ingest_chunk, [], store.url, slicing)
    try:
        per_file: dict[int, list[ScanHeader]] = {}
        plans: list[ScanPlan] = []
        chunk_order: list[ChunkJob] = []
        todo: list[ChunkJob] = []
        next_file = 0
        origin = None  # the sections' origin: scan 0's, once its arrays exist
        for i, headers in index.completed():
            per_file[i] = headers
            # scans are numbered in job order: go on only while the files before are indexed
            while next_file in per_file:
                for h in per_file.pop(next_file):
                    p = ScanPlan(len(plans), regroup(h, cfg.ingest.chunk_points))
                    _check_plan(p)
                    plans.append(p)
                    marker = f"arrays-s{p.k}"
                    fresh_arrays = marker not in done
                    if fresh_arrays:  # new (or torn) arrays: every chunk of the scan is written
                        create_point_arrays(store, [p])
                        store.mark_task_done(STAGE, marker, {})
                    if slicing is not None and origin is None:
                        origin = sections_origin(store)  # read once here, not in every task
                    jobs = chunk_jobs(p, h, origin)
                    chunk_order += jobs
                    if fresh_arrays:
                        for j in jobs:
                            done.pop(j.key, None)
                        todo += jobs
                    else:
                        todo += [j for j in jobs if j.key not in done]
                next_file += 1
            if runner.distributed:  # start them now, beside the files still being indexed
                ingest.extend(todo)
                todo = []
        ingest.extend(todo)
        fresh = iter(ingest.result())
    except BaseException:
        index.cancel()
        ingest.cancel()
        raise
    results = []
    for j in chunk_order:
        info = done.get(j.key)
        results.append(next(fresh) if info is None
                       else IngestResult(j.plan.k, j.chunk, int(info["points"]),
                                         int(info["missing"])))
    return plans, results

"""The index and ingest stages: PTX text to ``points/<k>`` in whole Zarr chunks of whole columns.

Index: one task per file makes one pass over its bytes and finds the byte offset of every
column of every scan (``furnace_wall.storage.ptx.index_ptx`` with one column per entry). The driver then
groups columns into chunks of about ``ingest.chunk_points`` points, so that an ingest task parses
one chunk of one scan and writes exactly one Zarr chunk of each array: peak memory per task
depends on the chunk size, never on the file size.

On a cluster the two overlap: scans are numbered in job order, so as soon as a file and every
file before it are indexed, the driver creates that file's point arrays and starts its ingest
tasks while the other files are still being indexed.

Read on, no index (:func:`ingest_link`): on a cluster, a fresh job of at least
:data:`LINKED_FILES_PER_WORKER` files a worker, each of which looks like one scan to a probe of
its first MiB (:func:`furnace_wall.storage.ptx.probe_ptx`), is not indexed at all. Each file's chunks run as
a chain of tasks, each parsing its columns from the byte where the task before found them to
start (its own parse finds where the next task's columns start), so every byte of PTX is read
once instead of twice; the chains of all files run side by side, chunk 0 of every file first.
The last task of a file checks that only whitespace follows its scan; where a file holds more
(another scan, or text the index pass reports as bad input), the job goes back to the index
pass from scratch once every task has ended, since every later scan's number changes.

E57 files (recognised by their signature, in any mix with PTX) are indexed and ingested by
:mod:`furnace_wall.pipeline.stages.ingest_e57`: one index task a file, one ingest task a scan,
the scans numbered in job order with the PTX ones.

With ``slicing`` (every job that goes on to the sections stage), an ingest task also parses the
halo columns its tile needs (``furnace_wall.tasks.slicing.tile_block_range``: one column before, two after),
slices its columns' wireframe while the points are in memory and stages the tile for the
sections stage (``furnace_wall.pipeline.stages.staging.stage_tile``), which then never reads ``points/``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.plancheck import check_disjoint
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.stages.ingest_e57 import (
    E57Job,
    E57ScanHeader,
    block_records,
    index_e57,
    ingest_e57_scan,
)
from furnace_wall.pipeline.stages.staging import TileJob, sections_origin, stage_tile
from furnace_wall.storage import ptx
from furnace_wall.storage.e57 import is_e57
from furnace_wall.storage.encoding import registration_origin
from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx import (
    FileProbe,
    ScanChunk,
    ScanHeader,
    TextAfterScan,
    TruncatedScan,
    index_ptx,
    probe_ptx,
    read_columns,
    read_columns_from,
)
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.slicing import tile_block_range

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
    ``furnace_wall.pipeline.stages.staging.sections_origin``), it also stages its sections tile."""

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
    # E57 by its signature, whatever the file's name (furnace_wall.pipeline.stages.ingest_e57)
    return list(index_e57(path)) if is_e57(path) else index_ptx(path, 1)


def _probe_file(path: str, block_bytes: int) -> FileProbe | None:
    """A PTX file's probe; None for an E57 file (read by record, never link after link)."""
    return None if is_e57(path) else probe_ptx(path, block_bytes)


def regroup(header: ScanHeader, chunk_points: int) -> ScanHeader:
    """The same scan indexed by one column per entry, regrouped into chunks of whole columns."""
    if header.chunk_columns != 1:
        raise ValueError("regroup needs a header indexed with one column per chunk")
    per = _chunk_columns(header, chunk_points)
    offsets = header.chunk_offsets
    grouped = tuple(offsets[i] for i in range(0, header.columns, per)) + (offsets[-1],)
    return dataclasses.replace(header, chunk_columns=per, chunk_offsets=grouped)


def _chunk_columns(h: ScanHeader, chunk_points: int) -> int:
    """Whole columns a chunk of about ``chunk_points`` points takes."""
    return max(1, min(h.columns, math.ceil(chunk_points / max(h.rows, 1))))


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
        store.points.create(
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
    try:
        # the points as the store keeps them (float32 offsets from the scan's origin), which
        # the slicing takes as they are: a tile sliced here and one sliced from points/ agree
        # bit for bit
        data = read_columns(h, job.lo, job.hi, job.start_byte, job.stop_byte,
                            registration_origin(h.matrix_array()),
                            column_offsets=job.column_offsets, world=False)
    except PTXFormatError as exc:
        raise _in_chunk(exc, plan.k, chunk, c0, c1) from None
    return _store_chunk(plan, chunk, job.lo, data, store_url, slicing, job.sections_origin)


def _in_chunk(exc: PTXFormatError, k: int, chunk: int, c0: int, c1: int) -> PTXFormatError:
    return PTXFormatError(exc.path, exc.line, f"{exc.message} (stage ingest: scan {k}, "
                          f"chunk {chunk}, columns {c0}-{c1 - 1})")


def _store_chunk(plan: ScanPlan, chunk: int, lo: int, data: ScanChunk, store_url: str,
                 slicing: Slicing | None,
                 origin: tuple[float, float, float] | None) -> IngestResult:
    """Write the chunk's own columns of ``data`` (columns from ``lo``) and, with ``slicing``,
    stage its sections tile; mark the task done."""
    h = plan.header
    c0, c1 = h.chunk_columns_range(chunk)
    own = slice(c0 - lo, c1 - lo)
    stored = data.offsets
    assert stored is not None
    store = FurnaceStore.open(store_url, mode="r+")
    store.points.write(plan.k, c0, stored[own], data.intensity[own],
                       None if data.rgb is None else data.rgb[own])
    if slicing is not None:
        if origin is None:
            raise ValueError(f"ingest task {task_key(plan.k, chunk)} stages a sections tile "
                             "without the sections' origin")
        stage_tile(store, TileJob(plan.k, chunk, c0, c1, h.columns), stored, lo,
                   slicing.interval_m, slicing.jump_factor, origin,
                   registration_origin(h.matrix_array()))
    missing = int(np.isnan(stored[own][..., 0]).sum())
    n_own = (c1 - c0) * h.rows
    result = IngestResult(plan.k, chunk, n_own - missing, missing)
    store.ledger.mark_done(STAGE, task_key(plan.k, chunk),
                           {"points": result.points, "missing": result.missing})
    return result


# --------------------------------------------------------------------------- read on, no index


@dataclass(frozen=True, slots=True)
class ChunkLink:
    """One ingest task of a scan read without an index: chunk ``chunk`` of scan ``plan.k``,
    columns [lo, hi) (the chunk and its slicing halo) parsed from where the task before it in
    the scan found column ``lo`` to start (the first: the scan's first point line); it finds
    where column ``next_lo`` (the next task's ``lo``) starts. ``plan.header.chunk_offsets``
    holds the scan's first point line's byte, then -1 for every chunk: not known yet."""

    plan: ScanPlan
    chunk: int
    lo: int
    hi: int
    next_lo: int | None
    line_bytes: float  # the probe's guess of a point line's bytes
    sections_origin: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class LinkResult:
    result: IngestResult
    chunk_start: int  # byte of the chunk's first column
    chunk_stop: int   # byte after its last column
    next_start: int | None  # byte of the next task's first column
    line_bytes: float  # bytes a point line took in this task's columns
    #: the file's last chunk only: the byte where text other than whitespace follows the scan
    text_after: int | None = None


def ingest_link(link: ChunkLink, before: LinkResult | None, store_url: str,
                slicing: Slicing | None) -> LinkResult:
    """:func:`ingest_chunk` for a scan read link after link (one Dask task): the columns are
    read from where ``before`` (the scan's task before, None for its first) found them to
    start, about as many bytes as its lines took there."""
    plan, chunk = link.plan, link.chunk
    h = plan.header
    c0, c1 = h.chunk_columns_range(chunk)
    if before is None:
        start, per = h.chunk_offsets[0], link.line_bytes
    else:
        assert before.next_start is not None
        start, per = before.next_start, before.line_bytes
    n_lines = (link.hi - link.lo) * h.rows
    marks = (c0, c1) if link.next_lo is None else (c0, c1, link.next_lo)
    origin = registration_origin(h.matrix_array())
    hint = int(n_lines * per * 1.02) + (64 << 10)
    after = None
    try:
        try:
            data, found = read_columns_from(h, link.lo, link.hi, start, origin, marks=marks,
                                            size_hint=hint, to_end=c1 == h.columns,
                                            world=False)
        except TextAfterScan as exc:
            # the columns are whole: the driver numbers the scans again once every task is
            # done (none is stopped half way)
            if exc.read is None:  # pragma: no cover - raised in this process, with its read
                raise
            data, found = exc.read
            after = exc.offset
    except TruncatedScan:
        raise  # as the index reports it: the file's scan, not this chunk
    except PTXFormatError as exc:
        raise _in_chunk(exc, plan.k, chunk, c0, c1) from None
    result = _store_chunk(plan, chunk, link.lo, data, store_url, slicing, link.sections_origin)
    return LinkResult(result, found[c0], found[c1],
                      None if link.next_lo is None else found[link.next_lo],
                      (found[link.hi] - start) / n_lines, after)


def _links(plans: list[ScanPlan], probes: list[FileProbe],
           origin: tuple[float, float, float] | None) -> tuple[list[ChunkLink], list[int | None]]:
    """Every scan's links, chunk after chunk across the scans (so the cluster reads the files
    side by side), and for each the index of the link before it in its scan."""
    links: list[ChunkLink] = []
    after: list[int | None] = []
    previous: dict[int, int] = {}
    for chunk in range(max(p.n_chunks for p in plans)):
        for p, probe in zip(plans, probes, strict=True):
            if chunk >= p.n_chunks:
                continue
            h = p.header
            ranges = [h.chunk_columns_range(c) for c in (chunk, chunk + 1) if c < p.n_chunks]
            if origin is not None:
                ranges = [tile_block_range(a, b, h.columns) for a, b in ranges]
            (lo, hi), nxt = ranges[0], (ranges[1][0] if len(ranges) > 1 else None)
            after.append(previous.get(p.k))
            previous[p.k] = len(links)
            links.append(ChunkLink(p, chunk, lo, hi, nxt, probe.line_bytes, origin))
    return links, after


def _unindexed(h: ScanHeader, chunk_points: int) -> ScanHeader:
    """The probe's header regrouped as :func:`regroup` would, its chunks' bytes not known."""
    per = _chunk_columns(h, chunk_points)
    n_chunks = -(-h.columns // per)
    return dataclasses.replace(h, chunk_columns=per,
                               chunk_offsets=(h.chunk_offsets[0],) + (-1,) * n_chunks)


def _run_linked(cfg: JobConfig, store: FurnaceStore, runner: Runner, probes: list[FileProbe],
                slicing: Slicing | None) -> tuple[list[ScanPlan], list[IngestResult]] | None:
    """Ingest files of one scan each without indexing them first: each scan's chunks are read
    one after another, each task from where the one before found it to start. None when a
    file holds more than its first scan (every task has ended) or a task found bad input."""
    plans = [ScanPlan(k, _unindexed(probe.header, cfg.ingest.chunk_points))
             for k, probe in enumerate(probes)]
    for p in plans:
        _check_plan(p)
        create_point_arrays(store, [p])
        store.ledger.mark_done(STAGE, f"arrays-s{p.k}", _arrays_info(p.header))
    origin = sections_origin(store) if slicing is not None else None
    links, after = _links(plans, probes, origin)
    ingest = runner.submit("ingest", ingest_link, [], store.url, slicing)
    try:
        ingest.extend(links, after)
        done = ingest.result()
    except PTXFormatError:
        # bad input: the index pass says what is wrong, so that a job says the same of the
        # same bytes whichever way it reads them (a blank line among the points shifts every
        # later line: the index sees a bad header where this read sees an empty line)
        ingest.cancel()
        return None
    except BaseException:
        ingest.cancel()
        raise
    if any(r.text_after is not None for r in done):
        return None
    starts: dict[int, list[int]] = {p.k: [-1] * (p.n_chunks + 1) for p in plans}
    by_chunk: dict[tuple[int, int], IngestResult] = {}
    for link, r in zip(links, done, strict=True):
        offsets = starts[link.plan.k]
        offsets[link.chunk], offsets[link.chunk + 1] = r.chunk_start, r.chunk_stop
        by_chunk[link.plan.k, link.chunk] = r.result
    plans = [ScanPlan(p.k, dataclasses.replace(p.header, chunk_offsets=tuple(starts[p.k])))
             for p in plans]
    return plans, [by_chunk[p.k, c] for p in plans for c in range(p.n_chunks)]


def _arrays_info(h: ScanHeader) -> dict[str, object]:
    """What a scan's arrays hold, in the ledger: a resumed run keeps them only for the same
    scan (a run that read files link by link numbered them one scan a file)."""
    return {"source": h.path, "scan_index": h.index}


def _check_plan(p: ScanPlan) -> None:
    h = p.header
    check_disjoint(f"ingest scan {p.k}",
                   [((a, 0, 0), (b, h.rows, 3)) for a, b in
                    (h.chunk_columns_range(c) for c in range(p.n_chunks))],
                   (h.chunk_columns, h.rows, 3), (h.columns, h.rows, 3))


#: files a worker at least for a job to be read without an index: each file's chunks are
#: read one after another, so fewer files than this would leave workers waiting
LINKED_FILES_PER_WORKER = 2


def run_ingest(cfg: JobConfig, store: FurnaceStore, runner: Runner, *,
               slicing: Slicing | None = None) -> tuple[list[ScanPlan], list[IngestResult]]:
    """Ingest every chunk of every scan; on a resumed run, only the chunks no earlier run
    finished. Returns the scans (in job order) and one result per chunk.

    On a cluster, a fresh job of enough files that each look like one scan
    (:meth:`furnace_wall.storage.ptx.FileProbe.one_scan_likely`) is read without an index pass: each task
    finds where the next one starts (:func:`ingest_link`), so every byte is read once. A file
    that turns out to hold more (:class:`furnace_wall.storage.ptx.TextAfterScan` at its scan's end) sends
    the job back to the index pass, from scratch.
    """
    done = store.ledger.done(STAGE)
    if runner.distributed and not done and \
            len(cfg.scans) >= LINKED_FILES_PER_WORKER * runner.n_workers:
        # read by the workers, as the index pass is: the driver may not see the scans' paths
        probes = runner.map("probe", _probe_file, list(cfg.scans), ptx.PROBE_BYTES)
        if all(p is not None and p.one_scan_likely() for p in probes):
            linked = _run_linked(cfg, store, runner, probes, slicing)
            if linked is not None:
                return linked
            # another scan (or text that is not one) after a file's first, or bad input: the
            # scans are numbered again, with the index, and every chunk read again
            store.ledger.clear(STAGE)
            store.staging.remove("sections")
            done = {}
    return _run_indexed(cfg, store, runner, done, slicing)


def _run_indexed(cfg: JobConfig, store: FurnaceStore, runner: Runner, done: dict[str, Any],
                 slicing: Slicing | None) -> tuple[list[ScanPlan], list[IngestResult]]:
    """Index every file, then ingest every chunk not in ``done``: on a cluster, a file's
    chunks start as soon as it and every file before it are indexed."""
    index = runner.submit("index", _index_file, list(cfg.scans))
    ingest = runner.submit("ingest", ingest_chunk, [], store.url, slicing)
    # an E57 scan is one task (libE57 reads a scan front to back), results one a chunk;
    # started with the first E57 scan
    ingest_e57 = None
    e57_block = block_records(cfg.ingest.chunk_points)
    try:
        per_file: dict[int, list[ScanHeader]] = {}
        plans: list[ScanPlan] = []
        todo: list[ChunkJob] = []
        todo_e57: list[E57Job] = []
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
                    # new (torn, or another scan's) arrays: every chunk of the scan is written
                    fresh_arrays = done.get(marker) not in ({}, _arrays_info(h))
                    if fresh_arrays:
                        create_point_arrays(store, [p])
                        store.ledger.mark_done(STAGE, marker, _arrays_info(h))
                    if slicing is not None and origin is None:
                        origin = sections_origin(store)  # read once here, not in every task
                    if isinstance(h, E57ScanHeader):
                        e57 = E57Job(p.k, p.header, e57_block, origin)  # type: ignore[arg-type]
                        if fresh_arrays or any(key not in done for key in e57.keys()):
                            for key in e57.keys():
                                done.pop(key, None)
                            todo_e57.append(e57)
                        continue
                    jobs = chunk_jobs(p, h, origin)
                    if fresh_arrays:
                        for j in jobs:
                            done.pop(j.key, None)
                        todo += jobs
                    else:
                        todo += [j for j in jobs if j.key not in done]
                next_file += 1
            if todo_e57 and ingest_e57 is None:
                ingest_e57 = runner.submit("ingest-e57", ingest_e57_scan, [], store.url,
                                           slicing)
            if runner.distributed:  # start them now, beside the files still being indexed
                ingest.extend(todo)
                todo = []
                if ingest_e57 is not None:
                    ingest_e57.extend(todo_e57)
                    todo_e57 = []
        ingest.extend(todo)
        e57_done = []
        if ingest_e57 is not None:
            ingest_e57.extend(todo_e57)
            e57_done = [r for rs in ingest_e57.result() for r in rs]
        fresh = {task_key(r.k, r.chunk): r for r in ingest.result() + e57_done}
    except BaseException:
        index.cancel()
        ingest.cancel()
        if ingest_e57 is not None:
            ingest_e57.cancel()
        raise
    results = []
    for p in plans:
        for c in range(p.n_chunks):
            key = task_key(p.k, c)
            info = done.get(key)
            results.append(fresh[key] if info is None
                           else IngestResult(p.k, c, int(info["points"]), int(info["missing"])))
    return plans, results

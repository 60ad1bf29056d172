"""The sections stage: wireframe slicing of ``points/`` into ``sections/`` (CSR by plane).

Two rounds of tasks, a shuffle through the store:

1. every tile of columns (a Zarr chunk of ``points/<k>`` with a small halo) is sliced, its
   section points sorted by plane and staged in ``_staging/sections``, as the float32 offsets
   from the sections' origin that ``sections/`` keeps, with their per-plane counts: by the
   ingest task that parsed the chunk (it has the points in memory), or, for a tile not staged
   so (a store ingested alone), by a task of this stage that reads the points;
2. the driver lays out the CSR arrays (plane-major, then scan, then tile order, so the result
   never depends on scheduling) and one task per output chunk gathers its pieces from the
   staged tiles and writes that chunk. In a whole job these writes run beside the later stages
   (:class:`Writes`): the circle fits gather the same rows from the staged tiles, and the stage
   is marked complete, and its scratch removed, once every chunk is written.

No process ever holds the whole section set.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.plancheck import check_disjoint
from furnace_wall.pipeline.runner import Pending, Runner
from furnace_wall.pipeline.stages.staging import (
    DST,
    N,
    Piece,
    Pieces,
    TileJob,
    TileResult,
    gather_rows,
    sections_origin,
    stage_tile,
)
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.slicing import tile_block_range

STAGE = "sections"


def plan_tiles(store: FurnaceStore) -> list[TileJob]:
    jobs = []
    for k in range(store.points.count()):
        columns, _rows, chunk = store.points.shape(k)
        for t, c0 in enumerate(range(0, columns, chunk)):
            jobs.append(TileJob(k, t, c0, min(c0 + chunk, columns), columns))
    return jobs


def slice_tile(job: TileJob, store_url: str, interval_m: float,
               jump_factor: float) -> TileResult:
    """Slice one tile of columns read from ``points/`` and stage it (a tile the ingest stage
    did not slice)."""
    store = FurnaceStore.open(store_url, mode="r+")
    lo, hi = tile_block_range(job.c0, job.c1, job.columns)
    block, block_origin = store.points.read_offsets(job.k, lo, hi)
    result = stage_tile(store, job, block, lo, interval_m, jump_factor, sections_origin(store),
                        block_origin)
    store.ledger.mark_done(STAGE, _slice_key(job), _tile_info(result))
    return result


def _slice_key(job: TileJob) -> str:
    return f"slice-s{job.k}-t{job.tile}"


def _tile_info(r: TileResult) -> dict[str, object]:
    return {"k_min": r.k_min, "counts": r.counts.tolist(), "grid_points": r.grid_points}


def staged_tiles(store: FurnaceStore, jobs: list[TileJob],
                 done: dict[str, object]) -> dict[str, TileResult]:
    """The tiles already staged, by key: from this stage's ledger, else complete staged pieces
    (the ingest stage's tasks slice while they parse). Adopted pieces go into the ledger."""
    out: dict[str, TileResult] = {}
    for j in jobs:
        info = done.get(_slice_key(j))
        if info is None:
            meta = store.staging.meta(j.key)
            if meta is None:
                continue
            info = {"k_min": int(meta["attrs"]["k_min"]), "counts": meta["counts"],
                    "grid_points": int(meta["attrs"]["grid_points"])}
            store.ledger.mark_done(STAGE, _slice_key(j), info)
        assert isinstance(info, dict)
        out[j.key] = TileResult(j.key, int(info["k_min"]),
                                np.asarray(info["counts"], dtype=np.int64),
                                int(info["grid_points"]))
    return out


def layout(results: list[TileResult], jobs: list[TileJob]) -> tuple[int, np.ndarray, Pieces]:
    """Global CSR layout: (k0, offsets over planes, pieces in output order)."""
    live = [(r, j) for r, j in zip(results, jobs, strict=True) if r.counts.sum() > 0]
    if not live:
        return 0, np.zeros(1, dtype=np.int64), Pieces((), np.zeros((0, 6), dtype=np.int64))
    k0 = min(r.k_min for r, _ in live)
    k1 = max(r.k_min + r.counts.size for r, _ in live)
    n_planes = k1 - k0
    table = np.zeros((n_planes, len(live)), dtype=np.int64)  # plane x tile counts
    for t, (r, _) in enumerate(live):
        table[r.k_min - k0: r.k_min - k0 + r.counts.size, t] = r.counts
    per_plane = table.sum(axis=1)
    offsets = np.concatenate([[0], np.cumsum(per_plane)]).astype(np.int64)
    # plane-major, then tile order: a piece starts after the plane's earlier tiles' points
    # (dst) and after the tile's earlier planes' points (src)
    dst = offsets[:-1, None] + (np.cumsum(table, axis=1) - table)
    src = np.cumsum(table, axis=0) - table
    planes, tiles = np.nonzero(table)
    scans = np.array([j.k for _, j in live], dtype=np.int64)
    rows = np.column_stack([tiles, src[planes, tiles], table[planes, tiles], dst[planes, tiles],
                            planes, scans[tiles]])
    return k0, offsets, Pieces([r.key for r, _ in live], rows)


def split_pieces(pieces: Pieces | Sequence[Piece], chunk_points: int,
                 n_points: int) -> list[tuple[int, Pieces]]:
    """Assign pieces to output chunks (a piece crossing a chunk border is split, an empty one
    dropped), each chunk's in the order of ``pieces``."""
    pieces = Pieces.of(pieces)
    t = pieces.table[pieces.table[:, N] > 0]
    starts = list(range(0, max(n_points, 0), chunk_points))
    first = t[:, DST] // chunk_points
    last = (t[:, DST] + t[:, N] - 1) // chunk_points
    # the common case, a piece inside one chunk, as it is; one crossing a border in parts
    inside = first == last
    rows, chunk_of, order = [t[inside]], [first[inside]], [np.flatnonzero(inside)]
    parts = []
    for i in np.flatnonzero(~inside).tolist():
        k, src, n, dst, plane, scan = t[i].tolist()
        a, b = dst, dst + n
        while a < b:
            c = a // chunk_points
            end = min(b, (c + 1) * chunk_points)
            parts.append(((k, src + (a - dst), end - a, a, plane, scan), c, i))
            a = end
    if parts:
        rows.append(np.array([p[0] for p in parts], dtype=np.int64))
        chunk_of.append(np.array([p[1] for p in parts], dtype=np.int64))
        order.append(np.array([p[2] for p in parts], dtype=np.int64))
    rows_a, chunk_a, order_a = (np.concatenate(rows), np.concatenate(chunk_of),
                                np.concatenate(order))
    # by chunk, then by the piece's place in the input (a split piece's parts in order)
    by = np.lexsort((np.arange(order_a.size), order_a, chunk_a))
    rows_a, chunk_a = rows_a[by], chunk_a[by]
    bounds = np.searchsorted(chunk_a, np.arange(len(starts) + 1))
    return [(c, Pieces(pieces.keys, rows_a[bounds[i]:bounds[i + 1]]))
            for i, c in enumerate(starts)]


def write_output_chunk(item: tuple[int, Pieces], store_url: str, chunk_points: int) -> int:
    """Gather one output chunk of the CSR arrays from the staged tiles and write it."""
    start, pieces = item
    pieces = Pieces.of(pieces)
    store = FurnaceStore.open(store_url, mode="r+")
    n_total = store.sections.layout().n_points
    n = min(chunk_points, n_total - start)
    xyz = gather_rows(store, pieces, start, n, store.sections.origin())
    plane = np.empty(n, dtype=np.int32)
    scan = np.empty(n, dtype=np.int16)
    for _k, _src, m, dst, p_plane, p_scan in pieces.table.tolist():
        a = dst - start
        plane[a:a + m] = p_plane
        scan[a:a + m] = p_scan
    store.sections.write(start, xyz, plane, scan)
    store.ledger.mark_done(STAGE, f"out-{start}", {"n": n})
    return n


@dataclass(frozen=True, slots=True)
class SectionSummary:
    n_points: int
    n_planes: int
    k0: int
    grid_points: int


class Writes:
    """The stage's output chunks, written beside the next stages: the fit stage's circle
    fits read the same rows from the staged tiles (``pieces``), and nothing later reads
    ``sections/``. ``start`` submits the writes at the lowest priority, so that a worker
    writes only when no other task is ready (while the driver fits the axis, segments and
    surfaces, at the stage borders); ``wait`` (and ``cancel``) as
    :class:`furnace_wall.pipeline.runner.Pending`'s, and once every chunk is written the staged tiles are
    removed."""

    def __init__(self, runner: Runner, store: FurnaceStore, outputs: list[tuple[int, Pieces]],
                 chunk: int, pieces: Pieces | Sequence[Piece]) -> None:
        self.runner = runner
        self.store = store
        self.outputs = outputs
        self.chunk = chunk
        self.pieces = Pieces.of(pieces)
        self._dst = self.pieces.table[:, DST]  # ascending: pieces are in output order
        self._pending: Pending | None = None

    def start(self) -> None:
        if self._pending is None:
            self._pending = self.runner.submit("sections", write_output_chunk, self.outputs,
                                               self.store.url, self.chunk, priority=-1)

    def wait(self) -> None:
        self.start()
        assert self._pending is not None
        self._pending.wait()
        self.store.staging.remove("sections")

    def cancel(self) -> None:
        if self._pending is not None:
            self._pending.cancel()

    def pieces_of(self, start: int, stop: int) -> Pieces:
        """The pieces of CSR rows [start, stop), which must be whole planes (a bisection: a
        446 M point job has ~10^5 pieces and ~50 plane groups)."""
        lo, hi = np.searchsorted(self._dst, [start, stop], side="left").tolist()
        return self.pieces[lo:hi]


def start_sections(cfg: JobConfig, store: FurnaceStore,
                   runner: Runner) -> tuple[SectionSummary, Writes]:
    """Slice what the ingest stage did not, lay out and create the CSR arrays; returns the
    stage's numbers and its output writes, not yet started (:class:`Writes`)."""
    jobs = plan_tiles(store)
    done = store.ledger.done(STAGE)
    have = staged_tiles(store, jobs, done)
    todo = [j for j in jobs if j.key not in have]
    for r in runner.map("slice", slice_tile, todo, store.url, cfg.sections.interval_m,
                        cfg.sections.jump_factor):
        have[r.key] = r
    results = [have[j.key] for j in jobs]
    k0, offsets, pieces = layout(results, jobs)
    n_points = int(offsets[-1])
    if "arrays" not in done:
        store.sections.create(n_points, offsets, interval_m=cfg.sections.interval_m, k0=k0,
                              chunk_points=cfg.sections.chunk_points, origin=sections_origin(store))
        store.ledger.mark_done(STAGE, "arrays", {"n_points": n_points})
    chunk = store.sections.chunk_points()
    plan = split_pieces(pieces, chunk, n_points)
    check_disjoint("sections", [((a,), (min(a + chunk, n_points),)) for a, _ in plan],
                   (store.sections.array_chunk(),), (max(n_points, 1),))
    outputs = [it for it in plan if f"out-{it[0]}" not in done]
    summary = SectionSummary(n_points, int(offsets.size - 1), k0,
                             int(sum(r.grid_points for r in results)))
    return summary, Writes(runner, store, outputs, chunk, pieces)

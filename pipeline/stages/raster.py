"""The raster stage: the second pass over ``points/`` into the chunked difference-map pyramid.

1. *bin*: one task per point tile (a Zarr chunk of ``points/<k>``) reads its points once, takes
   them to the map frame and stages each point's pixel (a flat index into its *band*, a
   full-height strip of whole chunks around theta, computed once in float64), grouped by band
   (``furnace_wall.tasks.raster.band_order``), and beside it, per method, the float32 difference to that
   method's reference surface, NaN past the threshold (``furnace_wall.tasks.raster.kept_differences``): the
   pixels are shared by all methods; the driver creates the map arrays while these run;
2. *band*: one task per band gathers that band's points from every staged tile, once for all
   methods, keeps each method's difference of smallest magnitude per pixel and counts the
   points per pixel, and stages the band (as columns);
   *fill*: one task per band fills the pixels between the points from its band and the edge
   columns of its neighbours (``furnace_wall.tasks.fill``: so the map does not depend on the
   band width), and writes the band's chunks of level 0 (difference and ``point_count``) and
   of every pyramid level at which the band still covers whole chunks, for every method;
3. *pyramid*: one task per method writes the remaining (small) levels from the last band level
   and the quicklook. Level 0 is complete before they start, so ``start_raster`` returns them
   running and the job starts the regions stage beside them. The staged tiles are deleted
   beside them too, by a thread of the driver, so that no worker waits for the deletion.

Each task owns whole output chunks; no two write the same chunk; no process holds the map.
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.plancheck import check_disjoint
from furnace_wall.pipeline.runner import Pending, Runner
from furnace_wall.storage import maps
from furnace_wall.storage.quicklook import quicklook_png
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.fill import count_points, fill_halo, fill_nearest
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts
from furnace_wall.tasks.pyramid import downsample2, pyramid_shapes
from furnace_wall.tasks.raster import (
    STRIP,
    MapGrid,
    band_order,
    band_strips,
    cylindrical_finite,
    kept_differences,
    pixel_from_spacing,
    plan_grid,
    rasterize_pixels_min_abs,
)
from furnace_wall.tasks.surfaces import surface_class

STAGE = "raster"
#: how the staged pixels index a band (``furnace_wall.tasks.raster.band_order``): a resumed stage reuses
#: staged tiles of this layout only
PIXEL_LAYOUT = f"strips-{STRIP}-filled"
QUICKLOOK_WIDTH = 2000
QUICKLOOK_MIN_WIDTH = 500


@dataclass(frozen=True, slots=True)
class RasterPlan:
    grid: MapGrid
    chunk: int
    band_chunks: int          # chunks per band (a power of two)
    shapes: tuple[tuple[int, int], ...]

    @property
    def band_cols(self) -> int:
        return self.chunk * self.band_chunks

    @property
    def n_bands(self) -> int:
        return math.ceil(self.grid.n_theta / self.band_cols)

    @property
    def band_levels(self) -> int:
        """Levels 0..band_levels are written by the band tasks."""
        return min(int(math.log2(self.band_chunks)), len(self.shapes) - 1)


#: a band task's map blocks (float32, every method) stay under this many bytes
BAND_BYTES = 400e6


def choose_band(n_chunk_cols: int, n_workers: int, bytes_per_chunk_col: int) -> int:
    """Band width in chunk columns: a power of two up to 8 whose blocks fit ``BAND_BYTES``,
    the widest of those whose bands spread over the workers within 5 % of the best spread
    (chunk columns on the busiest worker, each band going to the least busy one as Dask hands
    them out); then narrower while that leaves a worker fewer than two bands.

    Five bands of four chunk columns on two workers keep one worker busy for three bands while
    the other waits out the third (the idle worker shows in ``benchmarks/bench_profile.py``);
    ten bands of two finish together."""
    n_workers = max(int(n_workers), 1)
    fits = [b for b in (8, 4, 2, 1) if b == 1 or b * bytes_per_chunk_col <= BAND_BYTES]

    def busiest(b: int) -> int:
        loads = [0] * n_workers
        for c0 in range(0, n_chunk_cols, b):
            loads[loads.index(min(loads))] += min(b, n_chunk_cols - c0)
        return max(loads)

    # narrower bands cost more reads of every staged tile: take the widest within 5 % of the best
    spread = {b: busiest(b) for b in fits}
    best = min(spread.values())
    band = max(b for b in fits if spread[b] <= 1.05 * best)
    while band > 1 and math.ceil(n_chunk_cols / band) < 2 * n_workers:
        band //= 2
    return band


def plan_raster(cfg: JobConfig, store: FurnaceStore, n_workers: int,
                band_chunks: int | None = None) -> RasterPlan:
    """The map grid and its bands (``band_chunks`` given: as a resumed run recorded)."""
    segments = segments_from_dicts(store.attrs["segments"])
    z_min, z_max = segments[0].z_min, segments[-1].z_max
    zs = np.linspace(z_min, z_max, 64)
    radius, _ = profile_radius(segments, zs)
    mean_r = float(np.mean(radius))
    if cfg.raster.pixel_m is not None:
        pixel = float(cfg.raster.pixel_m)
    else:
        n_points = int(store.stages()["ingest"]["points"])
        pixel = pixel_from_spacing(max(n_points, 1), 2 * math.pi * mean_r * (z_max - z_min))
    grid = plan_grid(z_min, z_max, mean_r, pixel_m=pixel)
    chunk = cfg.raster.chunk
    n_chunk_cols = math.ceil(grid.n_theta / chunk)
    band = choose_band(n_chunk_cols, n_workers, grid.n_z * chunk * 4 * len(cfg.methods))
    if band_chunks is not None:
        band = int(band_chunks)
    shapes = tuple(pyramid_shapes((grid.n_z, grid.n_theta), maps.TILE))
    return RasterPlan(grid, chunk, band, shapes)


@dataclass(frozen=True, slots=True)
class BinJob:
    k: int
    tile: int
    c0: int
    c1: int

    @property
    def key(self) -> str:
        return f"raster/s{self.k}-t{self.tile}"

    @property
    def mark(self) -> str:
        return f"tile-s{self.k}-t{self.tile}"


def _diff_name(method: str) -> str:
    return f"diff-{method}"


def bin_tile(job: BinJob, store_url: str, references: dict[str, dict[str, Any]],
             axis: dict[str, Any], plan: RasterPlan, threshold_m: float) -> dict[str, Any]:
    """Stage one point tile by band: its points' pixels (read and taken to the map frame once)
    and each method's differences; returns the band counts."""
    store = FurnaceStore.open(store_url, mode="r+")
    offsets, origin = store.points.read_offsets(job.k, job.c0, job.c1)
    theta, z, r = cylindrical_finite(AxisFrame.from_dict(axis), offsets, np.asarray(origin))
    del offsets
    order = band_order(theta, z, grid=plan.grid, band_cols=plan.band_cols)
    arrays: dict[str, np.ndarray] = {"pixel": order.pixel}
    for method, params in references.items():
        diff = surface_class(method).from_params(params).difference(theta, z, r)
        # the band tasks count the points each method keeps (points_mapped_<method>)
        arrays[_diff_name(method)], _kept = kept_differences(diff, order,
                                                             threshold_m=threshold_m)
        del diff
    store.staging.write(job.key, arrays, order.counts)
    out = {"counts": order.counts.tolist()}
    store.ledger.mark_done(STAGE, job.mark, out)
    return out


def band_task(b: int, store_url: str, methods: list[str], plan: RasterPlan, keys: list[str],
              starts: list[int], counts: list[int]) -> dict[str, int]:
    """Rasterise band ``b`` of every method from the staged tiles (each tile's pixels read once)
    and stage its unfilled block and point counts for the fill tasks (``fill_task``); returns
    the points stored per method."""
    store = FurnaceStore.open(store_url, mode="r+")
    col0 = b * plan.band_cols
    width = min(plan.band_cols, plan.grid.n_theta - col0)
    blocks = {m: band_strips(plan.grid.n_z, width) for m in methods}
    tallies = {m: np.zeros(blocks[m].shape, dtype=np.uint16) for m in methods}
    stored = dict.fromkeys(methods, 0)
    names = ["pixel", *(_diff_name(m) for m in methods)]
    for key, start, n in zip(keys, starts, counts, strict=True):
        pts = store.staging.read(key, names, start, start + n)
        for m in methods:
            stored[m] += rasterize_pixels_min_abs(pts["pixel"], pts[_diff_name(m)], blocks[m])
            count_points(pts["pixel"], pts[_diff_name(m)], tallies[m])
        del pts
    staged: dict[str, np.ndarray] = {}
    for m in methods:
        staged[_diff_name(m)] = _strips_to_columns(blocks.pop(m), width)
        staged[_count_name(m)] = _strips_to_columns(tallies.pop(m), width)
    store.staging.write(_band_key(b), staged, np.array([width], dtype=np.int64))
    store.ledger.mark_done(STAGE, f"band-{b}", stored)
    return stored


def _band_key(b: int) -> str:
    return f"raster/band-{b}"


def _count_name(method: str) -> str:
    return f"count-{method}"


def _strips_to_columns(strips: np.ndarray, width: int) -> np.ndarray:
    """A band in strips (``band_strips``) as (width, n_z), one map column a row: the fill
    tasks read a neighbour's edge columns as a range of rows."""
    n_strips, n_z, strip = strips.shape
    return np.ascontiguousarray(strips.transpose(0, 2, 1).reshape(n_strips * strip, n_z)[:width])


def _read_columns(store: FurnaceStore, plan: RasterPlan, cols: np.ndarray,
                  names: list[str]) -> dict[str, np.ndarray]:
    """Staged map columns ``cols`` (in order, any bands) as (n_z, len(cols)) blocks."""
    out: dict[str, list[np.ndarray]] = {name: [] for name in names}
    bands = cols // plan.band_cols
    breaks = np.flatnonzero((np.diff(cols) != 1) | (np.diff(bands) != 0)) + 1
    for a, e in zip(np.r_[0, breaks], np.r_[breaks, cols.size], strict=True):
        bi = int(bands[a])
        lo = int(cols[a]) - bi * plan.band_cols
        got = store.staging.read(_band_key(bi), names, lo, lo + int(e - a))
        for name in names:
            out[name].append(got[name].T)
    return {name: np.ascontiguousarray(np.concatenate(parts, axis=1))
            for name, parts in out.items()}


def fill_task(b: int, store_url: str, methods: list[str], plan: RasterPlan) -> dict[str, int]:
    """Fill band ``b`` between its points from its staged block and ``fill_halo`` staged
    columns of each neighbour (periodic in theta), and write its chunks of level 0 (difference
    and point counts) and of levels 1..band_levels; returns the pixels with a value per
    method."""
    store = FurnaceStore.open(store_url, mode="r+")
    col0 = b * plan.band_cols
    width = min(plan.band_cols, plan.grid.n_theta - col0)
    halo = fill_halo()
    cols = np.arange(col0 - halo, col0 + width + halo, dtype=np.int64) % plan.grid.n_theta
    observed: dict[str, int] = {}
    for m in methods:
        got = _read_columns(store, plan, cols, [_diff_name(m), _count_name(m)])
        values, tally = got[_diff_name(m)], got[_count_name(m)]
        block = fill_nearest(values, tally, halo=halo)
        del values
        maps.write_block(store, m, 0, 0, col0, block)
        maps.write_counts(store, m, 0, col0, tally[:, halo:halo + width])
        observed[m] = int(np.isfinite(block).sum())
        for level in range(1, plan.band_levels + 1):
            block = downsample2(block)
            maps.write_block(store, m, level, 0, col0 >> level, block)
    store.ledger.mark_done(STAGE, f"fill-{b}", observed)
    return observed


def pyramid_rest(store: FurnaceStore, method: str, plan: RasterPlan) -> None:
    """Levels past the band levels, from the last band level (small: at most 1/64 of level 0)."""
    level = plan.band_levels
    block = maps.read_block(store, method, level, slice(None), slice(None))
    for nxt in range(level + 1, len(plan.shapes)):
        block = downsample2(block)
        maps.write_block(store, method, nxt, 0, 0, block)


def quicklook(store: FurnaceStore, method: str, plan: RasterPlan) -> str:
    """Write ``quicklook/<method>.png`` from the pyramid level that fits the picture."""
    # the largest level that fits the picture; a coarser one while sparse points leave most
    # pixels empty (the downsampling averages neighbours into a readable picture)
    level = next((lv for lv, (_h, w) in enumerate(plan.shapes) if w <= QUICKLOOK_WIDTH),
                 len(plan.shapes) - 1)
    img = maps.read_block(store, method, level, slice(None), slice(None))
    while (level + 1 < len(plan.shapes) and plan.shapes[level + 1][1] >= QUICKLOOK_MIN_WIDTH
           and np.isfinite(img).mean() < 0.5):
        level += 1
        img = maps.read_block(store, method, level, slice(None), slice(None))
    g = plan.grid
    data = quicklook_png(img, z_min_m=g.z_min_m, z_max_m=g.z_min_m + g.n_z * g.pixel_z_m,
                         title=f"{method} difference map ({plan.shapes[0][0]} x "
                               f"{plan.shapes[0][1]} px)")
    return store.write_file(f"quicklook/{method}.png", data)


def finish_map(method: str, store_url: str, plan: RasterPlan) -> None:
    """The pyramid levels past the band levels and the quicklook (one task per method)."""
    store = FurnaceStore.open(store_url, mode="r+")
    pyramid_rest(store, method, plan)
    quicklook(store, method, plan)


class Tail:
    """The stage's last work, running beside the next stage: the pyramid tasks, and the
    deletion of the staged tiles by a thread of the driver (every band is written, so nothing
    reads them). ``wait`` and ``cancel`` as :class:`Pending`'s; either one returns only once
    the deletion is over, so a finished or failed stage leaves no thread behind."""

    def __init__(self, pyramids: Pending, store: FurnaceStore) -> None:
        self.pyramids = pyramids
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="raster-cleanup")
        self._cleanup: Future[None] = self._pool.submit(store.staging.remove, "raster")

    def wait(self) -> None:
        try:
            self.pyramids.wait()
        finally:
            self._pool.shutdown(wait=True)
        self._cleanup.result()

    def cancel(self) -> None:
        self.pyramids.cancel()
        self._pool.shutdown(wait=True)


def start_raster(cfg: JobConfig, store: FurnaceStore,
                 runner: Runner) -> tuple[dict[str, Any], Tail]:
    """Level 0 and the band levels of every method's map; returns the stage's numbers and the
    still running tasks that finish the pyramids and quicklooks (level 0 is complete, so the
    regions stage can start beside them). The stage is complete when they are."""
    done = store.ledger.done(STAGE)
    if done.get("maps", {}).get("pixel_layout") != PIXEL_LAYOUT:
        # not started, or by a version that staged its pixels otherwise: from the start
        done = {}
    recorded = done.get("maps", {}).get("band_chunks")
    plan = plan_raster(cfg, store, runner.n_workers, band_chunks=recorded)
    axis = store.attrs["axis"]
    jobs = []
    for k in range(store.points.count()):
        columns, _rows, chunk = store.points.shape(k)
        jobs += [BinJob(k, t, c0, min(c0 + chunk, columns))
                 for t, c0 in enumerate(range(0, columns, chunk))]
    g = plan.grid
    info: dict[str, Any] = {"map_rows": g.n_z, "map_cols": g.n_theta,
                            "pixel_mm": round(g.pixel_z_m * 1000, 3),
                            "levels": len(plan.shapes)}
    for level in range(plan.band_levels + 1):
        h, w = plan.shapes[level]
        bw = plan.band_cols >> level
        check_disjoint(f"raster level {level}",
                       [((0, b * bw), (h, min((b + 1) * bw, w))) for b in range(plan.n_bands)],
                       (plan.chunk, plan.chunk), (h, w))
    references = {m: store.read_reference(m) for m in cfg.methods}
    # one pass over the points for every method; the maps are created while it runs (the
    # bin tasks only stage)
    todo = [j for j in jobs if j.mark not in done]
    bins = runner.submit("bin", bin_tile, todo, store.url, references, axis, plan,
                         cfg.raster.threshold_m)
    try:
        if "maps" not in done:
            levels = maps.level_geometry(plan.shapes, z_min_m=g.z_min_m, pixel_z_m=g.pixel_z_m,
                                         pixel_theta_rad=g.pixel_theta_rad)
            for method in cfg.methods:
                maps.create_map(store, method, levels, chunk=plan.chunk,
                                attrs={"threshold_m": cfg.raster.threshold_m,
                                       "grid": g.to_dict()})
            store.ledger.mark_done(STAGE, "maps", {**g.to_dict(),
                                                   "band_chunks": plan.band_chunks,
                                                   "pixel_layout": PIXEL_LAYOUT})
        fresh = iter(bins.result())
    except BaseException:
        bins.cancel()
        raise
    per_tile = []
    for j in jobs:
        mark = done.get(j.mark)
        per_tile.append(next(fresh) if mark is None else mark)
    counts = np.array([t["counts"] for t in per_tile], dtype=np.int64).reshape(len(jobs), -1)
    starts = np.cumsum(counts, axis=1) - counts
    items = []
    for b in range(plan.n_bands):
        if f"band-{b}" in done:
            continue
        has = np.flatnonzero(counts[:, b] > 0)
        items.append((b, [jobs[t].key for t in has], [int(starts[t, b]) for t in has],
                      [int(counts[t, b]) for t in has]))
    stored = runner.map("map", _band_item, items, store.url, list(cfg.methods), plan)
    # every band staged: each fill reads its neighbours' edges
    fills = [b for b in range(plan.n_bands) if f"fill-{b}" not in done]
    filled = runner.map("fill", fill_task, fills, store.url, list(cfg.methods), plan)
    observed = dict.fromkeys(cfg.methods, 0)
    for per_method in [*filled, *(v for k, v in done.items() if k.startswith("fill-"))]:
        for method, n in per_method.items():
            observed[method] += int(n)
    mapped = dict.fromkeys(cfg.methods, 0)
    for per_method in [*stored, *(v for k, v in done.items() if k.startswith("band-"))]:
        for method, n in per_method.items():
            mapped[method] += int(n)
    for method in cfg.methods:
        info[f"points_mapped_{method}"] = mapped[method]
        info[f"pixels_observed_{method}"] = observed[method]
    pyramids = runner.submit("pyramid", finish_map, list(cfg.methods), store.url, plan)
    return info, Tail(pyramids, store)


def _band_item(item: tuple[int, list[str], list[int], list[int]], store_url: str,
               methods: list[str], plan: RasterPlan) -> dict[str, int]:
    b, keys, starts, ns = item
    return band_task(b, store_url, methods, plan, keys, starts, ns)

"""The ingest stage for E57 scans: each ``data3D`` scan to ``points/<k>`` as a PTX scan would be.

Index (:func:`index_e57`, one task a file, beside the PTX files' index tasks): the scans'
metadata, and for an unstructured scan (no row/column indices) one pass over its records that
rebuilds its equal-angle grid (:mod:`furnace_wall.tasks.angular_grid`) from the directions of
its points in its own (scanner) frame. Each scan becomes an :class:`E57ScanHeader`: a PTX
:class:`~furnace_wall.storage.ptx.ScanHeader` (grid size, registration matrix from the pose,
scanner position and axes) that the rest of the stage, and every later stage, reads as it
reads a PTX scan's; it also carries what the E57 reader needs.

Ingest (:func:`ingest_e57_scan`, one task a scan): libE57 cannot seek inside a compressed
vector, so one reader goes through the scan's records front to back in blocks of bounded
size; each record goes to its cell of a column chunk (:func:`furnace_wall.tasks.gridscatter.
scatter_records`), the chunks kept in a small least-recently-used set and written to the store
when pushed out. Records in column order (a scanner's own export) fill each chunk once; in any
other order a chunk pushed out and needed again is read back and filled further, so memory
stays bounded whatever the order. The scan's chunks are marked done together at the end (a
rerun reads the scan again), then, with slicing, its sections tiles are staged from the
written points, exactly as the sections stage would slice them.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from furnace_wall.pipeline.stages.staging import TileJob, stage_tile
from furnace_wall.storage.e57 import BLOCK_RECORDS, E57Scan, read_blocks, read_e57_scans
from furnace_wall.storage.encoding import registration_origin
from furnace_wall.storage.errors import E57FormatError
from furnace_wall.storage.ptx import ScanHeader
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.angular_grid import (
    AngularGrid,
    NotAGrid,
    circle_lines,
    estimate_step,
    grid_cells,
    grid_from_extents,
    lattice_index,
    scanner_angles,
)
from furnace_wall.tasks.gridscatter import scatter_records
from furnace_wall.tasks.pose import registration_matrix
from furnace_wall.tasks.slicing import tile_block_range

__all__ = ["E57Job", "E57ScanHeader", "block_records", "index_e57", "ingest_e57_scan"]

log = logging.getLogger(__name__)

STAGE = "ingest"
#: valid points of an unstructured scan its grid steps are estimated from (its first ones)
SAMPLE_POINTS = 2_000_000
#: an unstructured scan's rebuilt grid may hold at most this many cells a point (more: the
#: steps are too fine for the cloud, which is then no scan's grid)
MAX_CELLS_PER_POINT = 8.0
#: share of an unstructured scan's points that may be dropped (off its grid, or a second
#: point in a cell) before it is refused
MAX_DROPPED = 0.01
#: column chunks an ingest task keeps in memory at once (records in column order need the
#: chunk being filled and the next)
OPEN_CHUNKS = 2
#: intensity stored for points of a scan without intensity (PTX's value for "none")
NO_INTENSITY = 0.5
_WHAT_WORKS = ("export each station as its own scan with its pose (structured, with row and "
               "column indices, where the software offers it), or as PTX")


@dataclass(frozen=True, slots=True)
class E57ScanHeader(ScanHeader):
    """A PTX scan header for an E57 scan (``chunk_offsets`` are placeholders: E57 is read by
    record, not by byte), with the E57 scan and, when unstructured, its rebuilt grid."""

    e57: E57Scan
    grid: AngularGrid | None


@dataclass(frozen=True, slots=True)
class E57Job:
    """The ingest task of scan ``k`` (``header`` regrouped into the store's column chunks);
    with ``sections_origin``, it stages the scan's sections tiles too."""

    k: int
    header: E57ScanHeader
    block_records: int
    sections_origin: tuple[float, float, float] | None = None

    def keys(self) -> list[str]:
        return [f"s{self.k}-c{c}" for c in range(self.header.n_chunks)]


def block_records(chunk_points: int) -> int:
    """Records an ingest task reads at a time: a quarter of a chunk (its buffers, ~50 bytes a
    record, stay below the chunk's own arrays), at least 64 Ki (libE57 reads smaller blocks
    more slowly: the decoding's share of an ingest task, ``benchmarks/bench_e57.py``), at most
    :data:`furnace_wall.storage.e57.BLOCK_RECORDS`."""
    return min(BLOCK_RECORDS, max(1 << 16, chunk_points // 4))


def index_e57(path: str) -> list[E57ScanHeader]:
    """Every scan of an E57 file as a header, its grid rebuilt where it has no indices.

    Raises
    ------
    E57FormatError
        As :func:`furnace_wall.storage.e57.read_e57_scans`, and an unstructured scan that
        cannot be gridded (why, and what would work).
    """
    out = []
    for scan in read_e57_scans(path):
        m = registration_matrix(scan.rotation, scan.translation)
        grid = None
        if scan.structured:
            assert scan.index_bounds is not None
            c_lo, c_hi, r_lo, r_hi = scan.index_bounds
            columns, rows = c_hi - c_lo + 1, r_hi - r_lo + 1
        else:
            grid = rebuild_grid(scan)
            columns, rows = grid.columns, grid.rows
        out.append(E57ScanHeader(
            path=path, index=scan.index, columns=columns, rows=rows,
            scanner_position=(float(m[3, 0]), float(m[3, 1]), float(m[3, 2])),
            scanner_axes=tuple(tuple(float(v) for v in m[i, :3]) for i in range(3)),
            matrix=tuple(float(v) for v in m.ravel()), header_line=0, data_line=0,
            n_values=7 if scan.has_rgb else 4, chunk_columns=1,
            chunk_offsets=(0,) * (columns + 1), e57=scan, grid=grid))
    return out


def _local_xyz(scan: E57Scan, block: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    """Scanner-frame cartesian coordinates of a block and which records are valid."""
    a, b, c = (block[f] for f in scan.coordinate_fields)
    valid = np.ones(a.shape[0], dtype=bool)
    if scan.invalid_field is not None:
        valid &= block[scan.invalid_field] == 0
    if scan.spherical:
        valid &= a != 0
        ce = np.cos(c)
        x, y, z = a * ce * np.cos(b), a * ce * np.sin(b), a * np.sin(c)
    else:
        x, y, z = a, b, c
        valid &= (x != 0) | (y != 0) | (z != 0)
    return x, y, z, valid


def rebuild_grid(scan: E57Scan, block_records: int = 1 << 20) -> AngularGrid:
    """An unstructured scan's equal-angle grid, from one pass over its points' directions.

    Raises
    ------
    E57FormatError
        The points do not lie on one equal-angle grid seen from the scan's origin.
    """
    fields = list(scan.coordinate_fields) + ([scan.invalid_field] if scan.invalid_field else [])
    try:
        return _rebuild(scan, fields, block_records)
    except NotAGrid as exc:
        seen = ("it has a pose, and its points seen from it are not one station's scan "
                "(several stations merged into one scan, or points already in world "
                "coordinates)") if scan.has_pose else \
            ("it has no pose, and seen from its frame's origin its points are not one "
             "station's scan (a merged or converted cloud)")
        raise E57FormatError(scan.path, f"{scan.label} has no row/column indices and cannot be "
                             f"gridded: {exc}; {seen}. What works: {_WHAT_WORKS}") from None


def _rebuild(scan: E57Scan, fields: list[str], block_records: int) -> AngularGrid:
    pending: list[tuple[np.ndarray, np.ndarray]] | None = []
    n_pending = 0
    steps: tuple[float, float, float, float] | None = None
    occ: np.ndarray | None = None
    row_lo, row_hi = np.iinfo(np.int64).max, np.iinfo(np.int64).min
    n_valid = n_off = 0

    def fit(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, float, float, float]:
        az = np.concatenate([p[0] for p in parts])
        el = np.concatenate([p[1] for p in parts])
        sa, pa = estimate_step(az, circular=True, what="azimuth")
        se, pe = estimate_step(el, circular=False, what="elevation")
        return sa, pa, se, pe

    def add(az: np.ndarray, el: np.ndarray) -> None:
        nonlocal row_lo, row_hi, n_valid, n_off
        assert steps is not None and occ is not None
        kc, off_c = lattice_index(az, steps[0], steps[1], circular=True)
        kr, off_r = lattice_index(el, steps[2], steps[3], circular=False)
        on = ~(off_c | off_r)
        occ[kc[on]] = True
        if on.any():
            row_lo, row_hi = min(row_lo, int(kr[on].min())), max(row_hi, int(kr[on].max()))
        n_valid += az.size
        n_off += int(az.size - on.sum())

    for block in read_blocks(scan, fields, block_records):
        x, y, z, valid = _local_xyz(scan, block)
        az, el = scanner_angles(x[valid], y[valid], z[valid])
        if pending is not None:
            pending.append((az, el))
            n_pending += az.size
            if n_pending < SAMPLE_POINTS:
                continue
            steps = fit(pending)
            occ = np.zeros(circle_lines(steps[0]), dtype=bool)
            for p in pending:
                add(*p)
            pending = None
        else:
            add(az, el)
    if pending is not None:
        if n_pending == 0:
            raise NotAGrid("it has no valid point")
        steps = fit(pending)
        occ = np.zeros(circle_lines(steps[0]), dtype=bool)
        for p in pending:
            add(*p)
    assert steps is not None and occ is not None
    if n_off > MAX_DROPPED * n_valid:
        raise NotAGrid(f"{n_off / n_valid:.1%} of its points lie off the grid fitted to its "
                       "first ones")
    grid = grid_from_extents(steps[0], steps[1], occ, steps[2], steps[3], row_lo, row_hi)
    if grid.columns * grid.rows > MAX_CELLS_PER_POINT * max(n_valid, 1):
        raise NotAGrid(f"its grid of {grid.columns} x {grid.rows} cells would hold "
                       f"{n_valid} points (steps {math.degrees(steps[0]):.4g} and "
                       f"{math.degrees(steps[2]):.4g} degrees)")
    return grid


# --------------------------------------------------------------------------- ingest


class _Chunks:
    """The scan's column chunks being filled: a few in memory, the rest written or not begun."""

    def __init__(self, store: FurnaceStore, k: int, h: ScanHeader) -> None:
        self.store, self.k, self.h = store, k, h
        self.open: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = \
            OrderedDict()
        self.written: set[int] = set()
        self.points: dict[int, int] = {}

    def get(self, chunk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        if chunk in self.open:
            self.open.move_to_end(chunk)
            return self.open[chunk]
        c0, c1 = self.h.chunk_columns_range(chunk)
        rgb: np.ndarray | None
        if chunk in self.written:  # pushed out before: read back and fill further
            g = self.store.points.group(self.k)
            xyz = np.asarray(g["xyz"][c0:c1])
            inten = np.asarray(g["intensity"][c0:c1])
            rgb = np.asarray(g["rgb"][c0:c1]) if "rgb" in g else None
        else:
            xyz = np.full((c1 - c0, self.h.rows, 3), np.nan, dtype=np.float32)
            inten = np.full((c1 - c0, self.h.rows), np.nan, dtype=np.float32)
            rgb = np.zeros((c1 - c0, self.h.rows, 3), np.uint8) if self.h.n_values == 7 \
                else None
        self.open[chunk] = (xyz, inten, rgb)
        while len(self.open) > OPEN_CHUNKS:
            self._write(*self.open.popitem(last=False))
        return self.open[chunk]

    def _write(self, chunk: int, arrays: tuple[np.ndarray, np.ndarray, np.ndarray | None]) -> None:
        xyz, inten, rgb = arrays
        self.store.points.write(self.k, self.h.chunk_columns_range(chunk)[0], xyz, inten, rgb)
        self.written.add(chunk)
        self.points[chunk] = int((~np.isnan(xyz[..., 0])).sum())

    def close(self) -> None:
        while self.open:
            self._write(*self.open.popitem(last=False))


def ingest_e57_scan(job: E57Job, store_url: str, slicing: object | None) -> list[object]:
    """Read one E57 scan in blocks into its ``points/<k>`` chunks and, with ``slicing`` (an
    ingest ``Slicing``), stage its sections tiles (one Dask task). Returns one
    ``IngestResult`` a chunk.

    Raises
    ------
    E57FormatError
        Records libE57 cannot decode, indices outside the scan's bounds, or (unstructured)
        too many points off the grid or sharing a cell.
    """
    from furnace_wall.pipeline.stages.ingest import IngestResult

    h, scan, k = job.header, job.header.e57, job.k
    store = FurnaceStore.open(store_url, mode="r+")
    m = h.matrix_array()
    origin = registration_origin(m)
    chunks = _Chunks(store, k, h)
    fields = list(scan.coordinate_fields) + \
        ([scan.invalid_field] if scan.invalid_field else []) + \
        (["intensity"] if scan.intensity_limits else []) + \
        (["colorRed", "colorGreen", "colorBlue"] if scan.has_rgb else []) + \
        (["columnIndex", "rowIndex"] if scan.structured else [])
    records = dropped = collisions = 0
    for block in read_blocks(scan, fields, job.block_records):
        n = block[fields[0]].shape[0]
        records += n
        col, row, keep, off = _cells(scan, h, block)
        invalid = np.zeros(n, np.int8) if scan.invalid_field is None else block[scan.invalid_field]
        dropped += off
        inten = _intensity(scan, block, n)
        rgb = _rgb(scan, block)
        ids = np.where(keep, col // h.chunk_columns, -1)
        coords = tuple(block[f] for f in scan.coordinate_fields)
        col = np.where(keep, col, -1)
        if n > 1 and np.any(ids[1:] < ids[:-1]):
            # records out of column order: each chunk's records together, in file order (the
            # first record of a cell is kept), so each chunk is visited once a block
            order = np.argsort(ids, kind="stable")
            ids, col, row, invalid, inten = (a[order] for a in (ids, col, row, invalid, inten))
            coords = tuple(a[order] for a in coords)
            rgb = None if rgb is None else rgb[order]
        chunk_ids, starts = np.unique(ids, return_index=True)
        ends = np.append(starts[1:], n)
        for chunk, a, b in zip(chunk_ids, starts, ends, strict=True):
            if chunk < 0:
                continue
            xyz_o, int_o, rgb_o = chunks.get(int(chunk))
            counts = scatter_records(
                tuple(v[a:b] for v in coords), spherical=scan.spherical,
                invalid=invalid[a:b], intensity=inten[a:b],
                rgb=None if rgb is None else rgb[a:b], column=col[a:b], row=row[a:b],
                matrix=m, origin=origin, c0=h.chunk_columns_range(int(chunk))[0],
                xyz_out=xyz_o, intensity_out=int_o, rgb_out=rgb_o)
            collisions += counts.collisions
    chunks.close()
    if scan.structured and dropped:
        raise E57FormatError(scan.path, f"{scan.label}: {dropped} records have row/column "
                             "indices outside its indexBounds")
    if not scan.structured and dropped + collisions > MAX_DROPPED * max(records, 1):
        raise E57FormatError(scan.path, f"{scan.label} cannot be gridded: {dropped} of its "
                             f"{records} points lie off its grid and {collisions} share a cell "
                             f"with another; What works: {_WHAT_WORKS}")
    if collisions:
        log.info("%s %s: %d points shared a grid cell with an earlier one and were dropped",
                 scan.path, scan.label, collisions)
    results = []
    for c in range(h.n_chunks):
        c0, c1 = h.chunk_columns_range(c)
        if slicing is not None:
            if job.sections_origin is None:
                raise ValueError(f"ingest task of scan {k} stages sections tiles without the "
                                 "sections' origin")
            lo, hi = tile_block_range(c0, c1, h.columns)
            block_xyz, block_origin = store.points.read_offsets(k, lo, hi)
            stage_tile(store, TileJob(k, c, c0, c1, h.columns), block_xyz, lo,
                       slicing.interval_m, slicing.jump_factor,  # type: ignore[attr-defined]
                       job.sections_origin, block_origin)
        points = chunks.points.get(c, 0)
        results.append(IngestResult(k, c, points, (c1 - c0) * h.rows - points))
    for r in results:
        store.ledger.mark_done(STAGE, f"s{k}-c{r.chunk}", {"points": r.points,
                                                           "missing": r.missing})
    return results


def _cells(scan: E57Scan, h: E57ScanHeader,
           block: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Column, row and whether the record goes to a cell of the grid, and how many valid
    records have no cell."""
    if scan.structured:
        assert scan.index_bounds is not None
        col = block["columnIndex"].astype(np.int64) - scan.index_bounds[0]
        row = block["rowIndex"].astype(np.int64) - scan.index_bounds[2]
        keep = (col >= 0) & (col < h.columns) & (row >= 0) & (row < h.rows)
        return np.where(keep, col, 0), np.where(keep, row, 0), keep, int((~keep).sum())
    assert h.grid is not None
    x, y, z, valid = _local_xyz(scan, block)
    az, el = scanner_angles(x, y, z)
    col, row, off = grid_cells(az, el, h.grid, circle_lines(h.grid.azimuth_step_rad))
    # a missing return has no direction: it is neither placed nor counted as dropped
    return np.where(off, 0, col), row, valid & ~off, int((valid & off).sum())


def _intensity(scan: E57Scan, block: dict[str, np.ndarray], n: int) -> np.ndarray:
    if scan.intensity_limits is None:
        return np.full(n, NO_INTENSITY, np.float32)
    lo, hi = scan.intensity_limits
    return np.clip((block["intensity"] - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


def _rgb(scan: E57Scan, block: dict[str, np.ndarray]) -> np.ndarray | None:
    if scan.colour_limits is None:
        return None
    out = np.empty((block["colorRed"].shape[0], 3), np.uint8)
    for j, (f, (lo, hi)) in enumerate(zip(("colorRed", "colorGreen", "colorBlue"),
                                          scan.colour_limits, strict=True)):
        out[:, j] = np.clip(np.rint((block[f] - lo) / (hi - lo) * 255.0), 0, 255)
    return out

"""Section tiles staged in the store (``_staging/sections``), shared by the stages: the ingest
stage slices and stages a tile while it has the points in memory (:func:`stage_tile`), the
sections stage lays the staged tiles out as CSR pieces (:class:`Pieces`) and writes
``sections/`` from them, and the fit stage's circle fits gather the same rows back
(:func:`gather_rows`) while those writes run.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol, overload

import numpy as np

from furnace_wall.storage.encoding import POINT_DTYPE, from_stored, to_stored
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.slicing import slice_grid, sort_offsets_by_plane


@dataclass(frozen=True, slots=True)
class TileJob:
    k: int          # scan
    tile: int       # chunk index of points/<k>
    c0: int
    c1: int
    columns: int

    @property
    def key(self) -> str:
        return f"sections/s{self.k}-t{self.tile}"


@dataclass(frozen=True, slots=True)
class TileResult:
    key: str
    k_min: int            # plane number of counts[0]
    counts: np.ndarray    # section points per plane k_min, k_min + 1, ...
    grid_points: int


def stage_tile(store: FurnaceStore, job: TileJob, block: np.ndarray, block_start: int,
               interval_m: float, jump_factor: float, origin: tuple[float, float, float],
               block_origin: Sequence[float]) -> TileResult:
    """Slice the tile's columns of ``block`` (grid columns from ``block_start``, covering
    ``tile_block_range``: float32 offsets from ``block_origin``, as its scan's points are
    stored) and stage its section points sorted by plane, as float32 offsets from ``origin``
    (:func:`sections_origin`), with their per-plane counts and the origin as the staged
    piece's meta (what a resumed or the next stage reads back)."""
    sec = slice_grid(block, interval_m=interval_m, jump_factor=jump_factor,
                     owned=(job.c0, job.c1), block_start=block_start, total_columns=job.columns,
                     origin=block_origin)
    offsets, counts, k_min = sort_offsets_by_plane(sec, origin)
    grid_points = int((job.c1 - job.c0) * block.shape[1])
    store.staging.write(job.key, {"xyz": offsets}, counts,
                        attrs={"k_min": int(k_min), "grid_points": grid_points,
                               "origin": [float(v) for v in origin]})
    return TileResult(job.key, int(k_min), counts, grid_points)


@dataclass(frozen=True, slots=True)
class Piece:
    key: str      # staged tile
    src: int      # first row in the staged arrays
    n: int
    dst: int      # first row in the output arrays
    plane: int    # plane index i (0-based) of these rows
    scan: int


#: the columns of a :class:`Pieces` table
KEY, SRC, N, DST, PLANE, SCAN = range(6)


class Pieces:
    """Pieces as one int64 table, a row ``(key, src, n, dst, plane, scan)`` each, ``key`` an
    index into ``keys`` (the staged tiles): a sequence of :class:`Piece` to read, one array to
    send. A large job has ~10^5 pieces, which go to the workers twice (the circle fits and the
    sections writes), and Dask sends one array far faster than as many small objects."""

    __slots__ = ("keys", "table")

    def __init__(self, keys: Sequence[str], table: np.ndarray) -> None:
        self.keys = tuple(keys)
        self.table = np.asarray(table, dtype=np.int64).reshape(-1, 6)

    @classmethod
    def of(cls, pieces: Pieces | Sequence[Piece]) -> Pieces:
        """The table of a sequence of pieces (a table as it is)."""
        if isinstance(pieces, Pieces):
            return pieces
        index: dict[str, int] = {}
        rows = [(index.setdefault(p.key, len(index)), p.src, p.n, p.dst, p.plane, p.scan)
                for p in pieces]
        return cls(list(index), np.array(rows, dtype=np.int64).reshape(-1, 6))

    def __len__(self) -> int:
        return int(self.table.shape[0])

    @overload
    def __getitem__(self, i: int) -> Piece: ...

    @overload
    def __getitem__(self, i: slice) -> Pieces: ...

    def __getitem__(self, i: int | slice) -> Piece | Pieces:
        if isinstance(i, slice):
            return Pieces(self.keys, self.table[i])
        k, src, n, dst, plane, scan = self.table[i].tolist()
        return Piece(self.keys[k], src, n, dst, plane, scan)

    def __iter__(self) -> Iterator[Piece]:
        keys = self.keys
        for k, src, n, dst, plane, scan in self.table.tolist():
            yield Piece(keys[k], src, n, dst, plane, scan)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, (Pieces, list, tuple)):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __reduce__(self) -> tuple[type[Pieces], tuple[tuple[str, ...], np.ndarray]]:
        return Pieces, (self.keys, self.table)

    def __repr__(self) -> str:
        return f"Pieces({len(self)} pieces of {len(self.keys)} tiles)"


def gather_rows(store: FurnaceStore, pieces: Pieces | Sequence[Piece], start: int, n: int,
                origin: tuple[float, ...]) -> np.ndarray:
    """Rows [start, start + n) of the CSR points from the staged tiles, as float32 offsets
    from ``origin`` (the sections' origin); ``pieces`` are the pieces of exactly those rows."""
    pieces = Pieces.of(pieces)
    t = pieces.table
    xyz = np.empty((n, 3), dtype=POINT_DTYPE)
    # one read per staged tile: its pieces in these rows are consecutive planes, so they lie
    # in one short range of its plane-sorted arrays
    # the pieces grouped by tile once (a pass over every piece per tile was quadratic)
    t = t[np.argsort(t[:, KEY], kind="stable")]
    bounds = np.flatnonzero(np.diff(t[:, KEY])) + 1
    for mine in np.split(t, bounds) if len(t) else []:
        k = int(mine[0, KEY])
        lo = int(mine[:, SRC].min())
        hi = int((mine[:, SRC] + mine[:, N]).max())
        key = pieces.keys[k]
        meta = store.staging.meta(key)
        if meta is None:
            raise StoreError(f"{store.url}: no staged piece {key!r}")
        rows = _staged_offsets(store.staging.read(key, ["xyz"], lo, hi, meta=meta)["xyz"],
                               meta["attrs"].get("origin"), origin)
        for _k, src, m, dst, _plane, _scan in mine.tolist():
            a = dst - start
            xyz[a:a + m] = rows[src - lo:src - lo + m]
    return xyz


def _staged_offsets(rows: np.ndarray, staged_origin: list[float] | None,
                    origin: tuple[float, ...]) -> np.ndarray:
    """Staged section points as offsets from ``origin``: as they are when staged so, else (a
    piece staged by an older run: float64 world metres, or from another origin) converted."""
    if staged_origin is not None and tuple(staged_origin) == tuple(origin):
        return rows
    world = rows if staged_origin is None else from_stored(rows, staged_origin)
    return to_stored(world, origin)


def sections_origin(store: FurnaceStore) -> tuple[float, float, float]:
    """The origin of the section points, staged and stored: the first scan's origin (its
    scanner stands inside the furnace, where a float32 offset is within 2 um of every wall
    point), which every ingest task knows, as it stages its tile's points, before the later
    files are indexed."""
    return store.points.origin(0)


class StagedSections(Protocol):
    """The sections stage's writes as the fit stage sees them: the CSR pieces of whole planes
    of rows, to gather from the staged tiles, and ``start`` to begin the writes once the fits
    that read the same tiles are submitted."""

    def pieces_of(self, start: int, stop: int) -> Pieces: ...

    def start(self) -> None: ...

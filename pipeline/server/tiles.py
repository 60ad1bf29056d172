"""Map tiles: the tile grid over a pyramid, a shared chunk cache, tile rendering and PNG encoding.

Tile scheme
-----------
Tiles are 256 x 256 pixels. Zoom ``z = 0`` is the whole map in one tile: the coarsest pyramid
level ``L`` (which fits in 256 x 256). Zoom ``z`` shows level ``L - z``, so the deepest zoom is
``L`` (full resolution); ``z > L`` is 404. Tile ``(x, y)`` covers the level's columns
``[256 x, 256 x + 256)`` (theta from 0, increasing to the right) and its rows counted from the
**top** (the highest z) of the zoom's extent, so ``y = 0`` is the top band and the image is the
right way up (up = higher along the axis).

The zoom's extent is the coarsest level's size doubled ``z`` times::

    rows(z) = n_z(L) * 2**z        cols(z) = n_theta(L) * 2**z

A level halves the one below it rounding up (``furnace_wall.storage.maps``), so ``n_z(L - z) <= rows(z)``;
the level's row 0 (the lowest z) sits on the extent's bottom edge and the up to ``2**z - 1``
rows above its top are padding. This is the lead's "rows counted from the top of the level"
with one change, made on purpose: counting from each level's own top would shift zoom levels
against each other by up to ``2**L - 1`` full-resolution pixels (96 on a 20,000-row map), because
the pyramid pairs rows from the bottom (``furnace_wall.tasks.pyramid``). On this extent every zoom level is
exactly twice the one above it, which is what a quadtree viewer (Leaflet) assumes, and
position <-> (theta, z) is one formula at every zoom (see ``TileGrid``). Without padding (sizes a
multiple of ``2**L``) the two readings agree.

Tiles with ``0 <= x < ceil(cols(z) / 256)`` and ``0 <= y < ceil(rows(z) / 256)`` exist; partial
edge tiles and padding are transparent, as is NaN (not observed). Anything else is 404.

A tile reads only the 512 x 512 chunks it touches (at most 2 x 2), through ``ChunkCache``, an
LRU of decoded chunks shared by all requests, bounded in bytes.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from furnace_wall.storage.maps import TILE, MapLevel
from furnace_wall.tasks.colormap import colorize

try:  # ISA-L deflate: faster than zlib at level 1, same format (the `serve` extra has it)
    from isal import isal_zlib as _deflate

    _DEFLATE_LEVEL = 1
except ImportError:  # pragma: no cover - depends on the environment
    _deflate = zlib  # type: ignore[assignment]
    _DEFLATE_LEVEL = 1

log = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi

__all__ = [
    "ChunkCache",
    "MapArray",
    "TileGrid",
    "TileWindow",
    "ValueSample",
    "encode_png",
    "read_window",
    "render_change_tile",
    "render_tile",
    "sample_value",
    "wrap_angle",
]


class MapArray(Protocol):
    """What the tile code needs of a level's ``difference`` array (a zarr array is one)."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def chunks(self) -> tuple[int, ...]: ...

    def __getitem__(self, key: Any) -> Any: ...


@dataclass(frozen=True, slots=True)
class TileWindow:
    """The part of one level a tile shows.

    Level rows ``[row_lo, row_hi)`` (row 0 = lowest z) and columns ``[col_lo, col_hi)``; level
    row ``row_hi - 1`` lands on tile row ``dst_row0`` (tile rows count from the top) and column
    ``col_lo`` on tile column 0. An empty window (``row_hi <= row_lo``) is an all-padding tile.
    """

    level: int
    row_lo: int
    row_hi: int
    col_lo: int
    col_hi: int
    dst_row0: int

    @property
    def empty(self) -> bool:
        return self.row_hi <= self.row_lo or self.col_hi <= self.col_lo


@dataclass(frozen=True, slots=True)
class TileGrid:
    """The tile grid of one pyramid (see the module docstring for the scheme).

    Viewer coordinates ("units") are pixels of the coarsest level: ``u`` = column (theta) and
    ``v`` = row counted down from the top of the zoom-0 extent. Then, at every zoom,

        theta_rad = u * pixel_theta_rad(L),   z_m = z_top_m - v * pixel_z_m(L)

    with ``z_top_m = z_min_m + n_z(L) * pixel_z_m(L)``.
    """

    levels: tuple[MapLevel, ...]

    @classmethod
    def from_levels(cls, levels: Sequence[MapLevel]) -> TileGrid:
        """Check that ``levels`` form a halving pyramid (level 0 first) and build its grid.

        Raises
        ------
        ValueError
            When the levels are not numbered 0..L, a level is larger than twice the next, or
            pixel sizes do not double.
        """
        lv = tuple(sorted(levels, key=lambda m: m.level))
        if not lv:
            raise ValueError("a map without levels")
        if [m.level for m in lv] != list(range(len(lv))):
            raise ValueError(f"pyramid levels {[m.level for m in lv]} are not 0..L")
        top = lv[-1]
        last = len(lv) - 1
        for m in lv:
            k = 2 ** (last - m.level)
            if m.n_z > top.n_z * k or m.n_theta > top.n_theta * k or m.n_z < 1 or m.n_theta < 1:
                raise ValueError(f"level {m.level} ({m.n_z} x {m.n_theta}) does not halve to "
                                 f"level {last} ({top.n_z} x {top.n_theta})")
            for got, want in ((m.pixel_z_m * k, top.pixel_z_m),
                              (m.pixel_theta_rad * k, top.pixel_theta_rad)):
                if not math.isclose(got, want, rel_tol=1e-6):
                    raise ValueError(f"level {m.level}: pixel sizes do not double per level")
        return cls(lv)

    @property
    def max_zoom(self) -> int:
        return len(self.levels) - 1

    @property
    def top(self) -> MapLevel:
        return self.levels[-1]

    @property
    def z_min_m(self) -> float:
        return self.levels[0].z_min_m

    @property
    def z_top_m(self) -> float:
        """Height (metres) of the top edge of every zoom's extent (padding included)."""
        return self.top.z_min_m + self.top.n_z * self.top.pixel_z_m

    @property
    def z_max_m(self) -> float:
        """Height (metres) of the top edge of the full-resolution map."""
        base = self.levels[0]
        return base.z_min_m + base.n_z * base.pixel_z_m

    def level_for_zoom(self, zoom: int) -> MapLevel:
        return self.levels[self.max_zoom - zoom]

    def extent_px(self, zoom: int) -> tuple[int, int]:
        """(rows, cols) of the zoom's extent in pixels."""
        return self.top.n_z << zoom, self.top.n_theta << zoom

    def tile_counts(self, zoom: int) -> tuple[int, int]:
        """(tiles down, tiles across) at ``zoom``."""
        rows, cols = self.extent_px(zoom)
        return -(-rows // TILE), -(-cols // TILE)

    def window(self, zoom: int, x: int, y: int) -> TileWindow | None:
        """The level window of tile ``(zoom, x, y)``, or None when there is no such tile."""
        if not 0 <= zoom <= self.max_zoom:
            return None
        ny, nx = self.tile_counts(zoom)
        if not (0 <= x < nx and 0 <= y < ny):
            return None
        lv = self.level_for_zoom(zoom)
        rows, _ = self.extent_px(zoom)
        # tile row i (from the top) shows level row rows - 1 - (TILE * y + i)
        row_hi = min(lv.n_z, rows - TILE * y)
        row_lo = max(0, rows - TILE * (y + 1))
        col_lo = TILE * x
        col_hi = min(lv.n_theta, col_lo + TILE)
        dst_row0 = rows - TILE * y - row_hi
        return TileWindow(lv.level, row_lo, max(row_lo, row_hi), col_lo, max(col_lo, col_hi),
                          dst_row0)


class ChunkCache:
    """A thread-safe LRU of decoded chunks, bounded by ``max_bytes``.

    Keys are any hashable (the tile code uses ``(source key, level, chunk row, chunk col)``);
    concurrent misses on one key load it once. Cached arrays are read-only.
    """

    def __init__(self, max_bytes: int = 256 * 2**20) -> None:
        self.max_bytes = int(max_bytes)
        self._lock = threading.Lock()
        self._items: OrderedDict[Hashable, np.ndarray] = OrderedDict()
        self._loading: dict[Hashable, Future[np.ndarray]] = {}
        self.nbytes = 0
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable, load: Callable[[], np.ndarray]) -> np.ndarray:
        """The cached array for ``key``, calling ``load()`` once on a miss."""
        with self._lock:
            arr = self._items.get(key)
            if arr is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return arr
            fut = self._loading.get(key)
            owner = fut is None
            if owner:
                fut = Future()
                self._loading[key] = fut
                self.misses += 1
        assert fut is not None
        if not owner:
            return fut.result()
        try:
            arr = np.asarray(load())
            arr.flags.writeable = False
        except BaseException as exc:
            with self._lock:
                del self._loading[key]
            fut.set_exception(exc)
            raise
        with self._lock:
            del self._loading[key]
            if arr.nbytes <= self.max_bytes:
                self._items[key] = arr
                self.nbytes += arr.nbytes
                while self.nbytes > self.max_bytes:
                    _, old = self._items.popitem(last=False)
                    self.nbytes -= old.nbytes
        fut.set_result(arr)
        return arr

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.nbytes = 0

    def __len__(self) -> int:
        return len(self._items)


def read_window(array: MapArray, cache: ChunkCache | None, key: Hashable, rows: tuple[int, int],
                cols: tuple[int, int]) -> np.ndarray:
    """Rows ``[r0, r1)`` and columns ``[c0, c1)`` of a level, read chunk by chunk.

    Parameters
    ----------
    array : MapArray
        The level's ``difference`` array (float32 metres). When it has a
        ``read_chunk(chunk_row, chunk_col)`` method (``furnace_wall.storage.map_chunks.LevelChunks``),
        chunks are read through it, so a chunk that cannot be read raises instead of reading
        as NaN; else by slicing.
    cache : ChunkCache or None
        Where decoded chunks are kept; None reads straight from the array (only the chunks the
        window touches, whole). A chunk that fails to load is not kept.
    key : hashable
        Names the array in the cache (must change when the array's content does).
    rows, cols : (int, int)
        The half-open window, inside the array.

    Returns
    -------
    ndarray
        ``(r1 - r0, c1 - c0)`` float32, a fresh array the caller may modify.

    Raises
    ------
    MapChunkError
        From ``read_chunk``, for a chunk that should exist and cannot be read.
    """
    r0, r1 = rows
    c0, c1 = cols
    ch, cw = int(array.chunks[0]), int(array.chunks[1])
    n_rows, n_cols = int(array.shape[0]), int(array.shape[1])
    out = np.empty((r1 - r0, c1 - c0), dtype=np.float32)
    read_chunk = getattr(array, "read_chunk", None)
    if cache is None and read_chunk is None:
        out[...] = array[r0:r1, c0:c1]
        return out
    for cr in range(r0 // ch, (r1 - 1) // ch + 1):
        for cc in range(c0 // cw, (c1 - 1) // cw + 1):
            def load(cr: int = cr, cc: int = cc) -> np.ndarray:
                if read_chunk is not None:
                    return np.asarray(read_chunk(cr, cc), dtype=np.float32)
                return np.asarray(array[cr * ch:min((cr + 1) * ch, n_rows),
                                        cc * cw:min((cc + 1) * cw, n_cols)], dtype=np.float32)

            chunk = load() if cache is None else cache.get((key, cr, cc), load)
            a0, a1 = max(r0, cr * ch), min(r1, (cr + 1) * ch)
            b0, b1 = max(c0, cc * cw), min(c1, (cc + 1) * cw)
            out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = chunk[a0 - cr * ch:a1 - cr * ch,
                                                          b0 - cc * cw:b1 - cc * cw]
    return out


def render_tile(array: MapArray, window: TileWindow, *, vmax_m: float,
                cache: ChunkCache | None = None, key: Hashable = None) -> np.ndarray:
    """The (256, 256, 4) uint8 RGBA image of one tile (padding and NaN transparent).

    Parameters
    ----------
    array : MapArray
        The difference array of ``window.level``.
    window : TileWindow
        From ``TileGrid.window``.
    vmax_m : float
        Difference (metres) of full red / full blue.
    cache, key
        As in ``read_window``.
    """
    diff = np.full((TILE, TILE), np.nan, dtype=np.float32)
    if not window.empty:
        block = read_window(array, cache, key, (window.row_lo, window.row_hi),
                            (window.col_lo, window.col_hi))
        h, w = block.shape
        diff[window.dst_row0:window.dst_row0 + h, :w] = block[::-1]
    return colorize(diff, vmax_m=vmax_m)


#: RGBA of a change cell observed by both campaigns whose change is within its level of
#: detection: a neutral grey, apart from the diverging colours of real change
NOT_SIGNIFICANT_RGBA = (140, 140, 140, 255)


def render_change_tile(change: MapArray, significant: MapArray, window: TileWindow, *,
                       vmax_m: float, cache: ChunkCache | None = None,
                       key: Hashable = None) -> np.ndarray:
    """The (256, 256, 4) RGBA tile of a change layer: the change in the diverging colours where
    it passes its level of detection, ``NOT_SIGNIFICANT_RGBA`` where it does not, transparent
    where a campaign saw too little (NaN) and in the padding.

    ``change`` and ``significant`` are the level's arrays (``storage.changes``); ``key`` names
    the change array in the cache (the significance is cached under ``(key, "significant")``).
    """
    diff = np.full((TILE, TILE), np.nan, dtype=np.float32)
    sig = np.zeros((TILE, TILE), dtype=bool)
    if not window.empty:
        rows, cols = (window.row_lo, window.row_hi), (window.col_lo, window.col_hi)
        block = read_window(change, cache, key, rows, cols)
        flags = read_window(significant, cache, (key, "significant"), rows, cols)
        h, w = block.shape
        diff[window.dst_row0:window.dst_row0 + h, :w] = block[::-1]
        sig[window.dst_row0:window.dst_row0 + h, :w] = flags[::-1] > 0
    rgba = colorize(diff, vmax_m=vmax_m)
    rgba[np.isfinite(diff) & ~sig] = NOT_SIGNIFICANT_RGBA
    return rgba


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + tag + data
            + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)) & 0xFFFFFFFF))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = _png_chunk(b"IEND", b"")


def encode_png(rgba: np.ndarray) -> bytes:
    """Encode an (h, w, 4) uint8 RGBA image as PNG (filter 0, fast deflate).

    A map tile is noisy (millimetre noise spans several colour levels), so PNG's prediction
    filters gain little and the deflate speed decides: ISA-L at level 1 when installed, else
    zlib level 1 (tiles per second: ``benchmarks/bench_tiles.py``).
    """
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"expected (h, w, 4) uint8 RGBA, got {rgba.shape} {rgba.dtype}")
    h, w, _ = rgba.shape
    raw = np.zeros((h, w * 4 + 1), dtype=np.uint8)  # a 0 filter byte before every row
    raw[:, 1:] = rgba.reshape(h, w * 4)
    header = struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)
    idat = _deflate.compress(raw.data, _DEFLATE_LEVEL)
    return b"".join((_PNG_SIGNATURE, _png_chunk(b"IHDR", header), _png_chunk(b"IDAT", idat),
                     _PNG_END))


@dataclass(frozen=True, slots=True)
class ValueSample:
    """The full-resolution pixel at a (theta, z): where it is and its difference."""

    theta_rad: float
    z_m: float
    row: int
    col: int
    difference_m: float | None  # None = not observed (NaN)


def wrap_angle(theta_rad: float) -> float:
    """``theta_rad`` wrapped to [0, 2 pi), radians, for any finite float (float32 or float64).

    ``math.fmod`` is exact, so the only rounding is the final ``+ 2 pi`` of a negative
    remainder: a remainder above ``-ulp(2 pi) / 2`` (``-1e-16``, say) rounds to 2 pi itself, which
    is the angle 0 and is returned as 0.0, so a tiny negative angle lands in the same column as 0.
    """
    theta = math.fmod(float(theta_rad), TWO_PI)
    if theta < 0.0:
        theta += TWO_PI
    if theta >= TWO_PI or theta == 0.0:  # 2 pi after rounding, or -0.0
        return 0.0
    return theta


def sample_value(grid: TileGrid, array0: MapArray, theta_rad: float, z_m: float, *,
                 cache: ChunkCache | None = None, key: Hashable = None) -> ValueSample | None:
    """The level-0 difference at ``(theta_rad, z_m)``, or None outside the map.

    Parameters
    ----------
    grid : TileGrid
        The map's grid (level 0 geometry).
    array0 : MapArray
        Level 0's difference array.
    theta_rad : float
        Angle, radians, any finite value (binned as the rasteriser bins a point;
        ``ValueSample.theta_rad`` is it wrapped to [0, 2 pi) by ``wrap_angle``).
    z_m : float
        Height along the axis, metres, any finite value.

    Raises
    ------
    ValueError
        For a non-finite ``theta_rad`` or ``z_m``.
    MapChunkError
        From ``read_window``, when the pixel's chunk cannot be read.
    """
    if not (math.isfinite(theta_rad) and math.isfinite(z_m)):
        raise ValueError("theta and z must be finite numbers")
    base = grid.levels[0]
    # the rasteriser's binning (furnace_wall.tasks.raster: column space, wrapped there), so a
    # probe lands on the pixel a point at the same (theta, z) went to; theta is first reduced
    # by the exact fmod so a far angle (1e308) stays finite in column space; compared as
    # floats before any int(), so a far z (1e308) is inf, not an OverflowError
    zr = (float(z_m) - base.z_min_m) * (1.0 / base.pixel_z_m)
    if not 0.0 <= zr < base.n_z:
        return None
    n = float(base.n_theta)
    if abs(base.n_theta * base.pixel_theta_rad - TWO_PI) < 0.5 * base.pixel_theta_rad:
        t = math.fmod(float(theta_rad), TWO_PI) * (base.n_theta / TWO_PI)
        if not 0.0 <= t < n:
            t -= n * math.floor(t / n)
            if t >= n:  # a tiny negative t: t + n rounds to n, which is column 0
                t -= n
            t = max(t, 0.0)  # a negative subnormal t, whose t / n is -0.0: column 0 too
    else:  # a map that does not go round (none the pipeline writes): no wrap past its edge
        t = wrap_angle(theta_rad) / base.pixel_theta_rad
        if t >= n:
            return None
    row, col = int(zr), int(t)
    v_m = float(read_window(array0, cache, key, (row, row + 1), (col, col + 1))[0, 0])
    return ValueSample(wrap_angle(theta_rad), float(z_m), row, col,
                       v_m if math.isfinite(v_m) else None)

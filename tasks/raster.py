"""The difference-map grid on the unrolled (theta, z) plane and the min-|difference| scatter kernel.

The map (docs/design.md, data flow; paper section 3.1) is a float32 raster of ``n_z`` rows by
``n_theta`` columns: row 0 is the lowest z, column ``i`` covers theta in
``[i, i + 1) * 2 pi / n_theta``. Every measured point is binned to its pixel and the pixel keeps
the signed difference of smallest magnitude; pixels that no point reaches stay NaN.

Binning is one formula shared by every kernel here (so ``chunk_ids`` and
``rasterize_min_abs`` always agree on a point's pixel), computed in float64 whatever the input
dtype::

    row = floor((z - z_min_m) * (1 / pixel_z_m))      # outside [0, n_z): not on the map
    col = floor(theta * (n_theta / (2 pi)))  (mod n_theta)

(multiplications by the two reciprocals, which are cheaper than divisions in the scatter loop;
``MapGrid.rows_per_m`` and ``MapGrid.cols_per_rad`` hold them).

theta is periodic: a value outside [0, 2 pi) (a float32 rounding of 2 pi, say) is wrapped rather
than dropped. A point with a non-finite theta or z is not on the map.

Order independence: the kept value is the minimum of the stored float32 values under the total
order (|d|, d), with -0.0 stored as +0.0, so a tie |a| == |b| keeps the negative one and the result
never depends on the order of the points (nor on how they are split into tiles and merged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.frame import AxisFrame

__all__ = [
    "STRIP",
    "BandOrder",
    "MapGrid",
    "band_order",
    "band_strips",
    "chunk_ids",
    "cylindrical_finite",
    "group_by_chunk",
    "kept_differences",
    "merge_min_abs",
    "pixel_from_spacing",
    "pixel_indices",
    "plan_grid",
    "rasterize_chunk",
    "rasterize_min_abs",
    "rasterize_pixels_min_abs",
    "strips_to_block",
]

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class MapGrid:
    """The pixel grid of a difference map.

    Attributes
    ----------
    n_theta : int
        Pixels around (columns); column ``i`` covers theta in ``[i, i + 1) * 2 pi / n_theta``.
    n_z : int
        Pixels along the axis (rows); row 0 is the lowest z.
    z_min_m : float
        Lower edge of row 0, metres along the axis.
    pixel_z_m : float
        Pixel height, metres.
    """

    n_theta: int
    n_z: int
    z_min_m: float
    pixel_z_m: float

    def __post_init__(self) -> None:
        for name in ("n_theta", "n_z"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"MapGrid.{name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not math.isfinite(self.z_min_m):
            raise ValueError(f"MapGrid.z_min_m must be finite, got {self.z_min_m!r}")
        if not (math.isfinite(self.pixel_z_m) and self.pixel_z_m > 0):
            raise ValueError(f"MapGrid.pixel_z_m must be positive, got {self.pixel_z_m!r}")
        object.__setattr__(self, "z_min_m", float(self.z_min_m))
        object.__setattr__(self, "pixel_z_m", float(self.pixel_z_m))

    @property
    def pixel_theta_rad(self) -> float:
        """Pixel width in radians, 2 pi / n_theta."""
        return TWO_PI / self.n_theta

    @property
    def rows_per_m(self) -> float:
        """1 / pixel_z_m: the factor that turns metres above z_min_m into rows."""
        return 1.0 / self.pixel_z_m

    @property
    def cols_per_rad(self) -> float:
        """n_theta / (2 pi): the factor that turns radians into columns."""
        return self.n_theta / TWO_PI

    @property
    def shape(self) -> tuple[int, int]:
        """(n_z, n_theta): the map array's shape, dimensions ("z", "theta")."""
        return (self.n_z, self.n_theta)

    @property
    def z_max_m(self) -> float:
        """Upper edge of the top row, metres."""
        return self.z_min_m + self.n_z * self.pixel_z_m

    def theta_centers(self) -> np.ndarray:
        """Pixel-centre theta of every column, (n_theta,) float64 radians."""
        return (np.arange(self.n_theta, dtype=np.float64) + 0.5) * self.pixel_theta_rad

    def z_centers(self) -> np.ndarray:
        """Pixel-centre z of every row, (n_z,) float64 metres (row 0 lowest)."""
        return self.z_min_m + (np.arange(self.n_z, dtype=np.float64) + 0.5) * self.pixel_z_m

    def chunk_counts(self, chunk_shape: tuple[int, int]) -> tuple[int, int]:
        """(row chunks, column chunks) of the map cut into ``chunk_shape`` = (rows, cols) blocks."""
        ch, cw = _check_chunk_shape(chunk_shape)
        return (-(-self.n_z // ch), -(-self.n_theta // cw))

    def chunk_slices(
        self, chunk: tuple[int, int], chunk_shape: tuple[int, int]
    ) -> tuple[slice, slice]:
        """(row slice, column slice) of chunk ``(row_chunk, col_chunk)``; edge chunks are cut short.

        Raises
        ------
        IndexError
            If the chunk is not on the map.
        """
        ch, cw = _check_chunk_shape(chunk_shape)
        nr, nc = self.chunk_counts(chunk_shape)
        i, j = int(chunk[0]), int(chunk[1])
        if not (0 <= i < nr and 0 <= j < nc):
            raise IndexError(f"chunk {tuple(chunk)!r} is outside the {nr} x {nc} chunk grid")
        return (
            slice(i * ch, min((i + 1) * ch, self.n_z)),
            slice(j * cw, min((j + 1) * cw, self.n_theta)),
        )

    def chunk_of_id(self, chunk_id: int, chunk_shape: tuple[int, int]) -> tuple[int, int]:
        """(row_chunk, col_chunk) of a chunk id as returned by ``chunk_ids``."""
        nr, nc = self.chunk_counts(chunk_shape)
        cid = int(chunk_id)
        if not 0 <= cid < nr * nc:
            raise IndexError(f"chunk id {chunk_id!r} is outside the {nr} x {nc} chunk grid")
        return divmod(cid, nc)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready mapping (store attributes)."""
        return {
            "n_theta": self.n_theta,
            "n_z": self.n_z,
            "z_min_m": self.z_min_m,
            "pixel_z_m": self.pixel_z_m,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MapGrid:
        """The inverse of ``to_dict``."""
        return cls(int(d["n_theta"]), int(d["n_z"]), float(d["z_min_m"]), float(d["pixel_z_m"]))


def _check_chunk_shape(chunk_shape: tuple[int, int]) -> tuple[int, int]:
    if len(chunk_shape) != 2 or min(int(chunk_shape[0]), int(chunk_shape[1])) < 1:
        raise ValueError(f"chunk_shape must be two positive integers, got {chunk_shape!r}")
    return int(chunk_shape[0]), int(chunk_shape[1])


def plan_grid(z_min_m: float, z_max_m: float, mean_radius_m: float, *, pixel_m: float) -> MapGrid:
    """A map grid of square-ish pixels covering ``[z_min_m, z_max_m]`` all the way round.

    Parameters
    ----------
    z_min_m, z_max_m : float
        Height range to cover, metres along the axis (``z_max_m > z_min_m``).
    mean_radius_m : float
        Mean wall radius, metres; the pixel width at this radius is about ``pixel_m``.
    pixel_m : float
        Target pixel size, metres.

    Returns
    -------
    MapGrid
        ``n_theta = ceil(2 pi mean_radius_m / pixel_m)``, ``n_z = ceil((z_max_m - z_min_m) /
        pixel_m)`` (a relative 1e-9 slack keeps 10 m / 1 cm at 1000 rows), pixel height
        ``pixel_m``, starting at ``z_min_m``.
    """
    if not (math.isfinite(z_min_m) and math.isfinite(z_max_m) and z_max_m > z_min_m):
        raise ValueError(f"z range [{z_min_m!r}, {z_max_m!r}] is empty or not finite")
    if not (math.isfinite(mean_radius_m) and mean_radius_m > 0):
        raise ValueError(f"mean_radius_m must be positive, got {mean_radius_m!r}")
    if not (math.isfinite(pixel_m) and pixel_m > 0):
        raise ValueError(f"pixel_m must be positive, got {pixel_m!r}")
    n_theta = max(1, math.ceil(TWO_PI * mean_radius_m / pixel_m * (1.0 - 1e-9)))
    n_z = max(1, math.ceil((z_max_m - z_min_m) / pixel_m * (1.0 - 1e-9)))
    return MapGrid(n_theta=n_theta, n_z=n_z, z_min_m=float(z_min_m), pixel_z_m=float(pixel_m))


def pixel_from_spacing(
    n_points: int,
    wall_area_m2: float,
    *,
    max_pixel_m: float = 0.0099,
    min_pixel_m: float = 0.001,
) -> float:
    """The map pixel size, metres, giving about one point a pixel: ``sqrt(area / n_points)``.

    Clipped to ``[min_pixel_m, max_pixel_m]`` (the paper keeps pixels under 1 cm).
    """
    if n_points < 1:
        raise ValueError(f"n_points must be at least 1, got {n_points!r}")
    if not (math.isfinite(wall_area_m2) and wall_area_m2 > 0):
        raise ValueError(f"wall_area_m2 must be positive, got {wall_area_m2!r}")
    if not (0 < min_pixel_m <= max_pixel_m):
        raise ValueError(f"need 0 < min_pixel_m <= max_pixel_m, got {min_pixel_m}, {max_pixel_m}")
    return float(min(max(math.sqrt(wall_area_m2 / n_points), min_pixel_m), max_pixel_m))


# --------------------------------------------------------------------------- binning


@ngjit
def _wrap_col(t, n_theta):  # pragma: no cover - compiled
    """A column coordinate outside [0, n_theta) wrapped into it (NaN stays NaN)."""
    t = t - n_theta * np.floor(t / n_theta)
    if t < 0.0:  # a subnormal negative t: t / n_theta underflowed to -0.0
        t += n_theta
    if t >= n_theta:  # rounding of a tiny negative t
        t -= n_theta
    return t


@ngjit
def _pixel_of(theta, z, n_theta, n_z, z_min_m, rows_per_m, cols_per_rad):  # pragma: no cover
    """(row, col) of one point, (-1, -1) when it is not on the map."""
    zr = (np.float64(z) - z_min_m) * rows_per_m
    if not (zr >= 0.0 and zr < n_z):  # NaN fails
        return -1, -1
    t = np.float64(theta) * cols_per_rad
    if not (t >= 0.0 and t < n_theta):
        t = _wrap_col(t, float(n_theta))
        if not (t >= 0.0 and t < n_theta):  # non-finite theta
            return -1, -1
    return int(zr), int(t)  # truncation = floor, both are >= 0


@ngjit
def _pixel_indices(
    theta, z, n_theta, n_z, z_min_m, rows_per_m, cols_per_rad, rows, cols
):  # pragma: no cover - compiled
    for i in range(theta.shape[0]):
        r, c = _pixel_of(theta[i], z[i], n_theta, n_z, z_min_m, rows_per_m, cols_per_rad)
        rows[i] = r
        cols[i] = c


@ngjit
def _rasterize_min_abs(
    theta, z, diff, out, n_theta, n_z, z_min_m, rows_per_m, cols_per_rad, row0, col0, threshold_m
):  # pragma: no cover - compiled
    # The same binning as _pixel_of, tested against the block's edges in float: for an integer k,
    # floor(x) >= k <=> x >= k and floor(x) < k <=> x < k. The keep rule is branch-free (a select
    # and an unconditional store): which point wins a pixel is unpredictable, a branch there
    # costs more than the store.
    h, w = out.shape
    r0 = float(row0)
    r1 = float(row0 + h)
    c0 = float(col0)
    c1 = float(col0 + w)
    nt = float(n_theta)
    zero = np.float32(0.0)
    stored = 0
    for i in range(theta.shape[0]):
        d = diff[i]
        zr = (np.float64(z[i]) - z_min_m) * rows_per_m
        t = np.float64(theta[i]) * cols_per_rad
        if not ((abs(d) <= threshold_m) & (zr >= r0) & (zr < r1)):  # NaN/inf d or z fail
            continue
        if not ((t >= c0) & (t < c1)):
            if (t >= 0.0) & (t < nt):
                continue  # on the map, outside the block
            t = _wrap_col(t, nt)
            if not ((t >= c0) & (t < c1)):
                continue
        r = int(zr) - row0
        c = int(t) - col0
        v = np.float32(d) + zero  # -0.0 -> +0.0
        cur = out[r, c]
        av = abs(v)
        ac = abs(cur)
        take = (av < ac) | (cur != cur) | ((av == ac) & (v < cur))
        out[r, c] = v if take else cur
        stored += 1
    return stored


@ngjit
def _merge_min_abs(out, other):  # pragma: no cover - compiled
    h, w = out.shape
    for r in range(h):
        for c in range(w):
            v = other[r, c]
            if v != v:
                continue
            v = v + np.float32(0.0)  # -0.0 -> +0.0
            cur = out[r, c]
            av = abs(v)
            ac = abs(cur)
            if (av < ac) | (cur != cur) | ((av == ac) & (v < cur)):
                out[r, c] = v


@ngjit
def _chunk_ids(
    theta, z, n_theta, n_z, z_min_m, rows_per_m, cols_per_rad, ch, cw, ncc, ids
):  # pragma: no cover - compiled
    for i in range(theta.shape[0]):
        r, c = _pixel_of(theta[i], z[i], n_theta, n_z, z_min_m, rows_per_m, cols_per_rad)
        if r < 0:
            ids[i] = -1
        else:
            ids[i] = (r // ch) * ncc + c // cw


@ngjit
def _counting_sort(ids, n_bins):  # pragma: no cover - compiled
    counts = np.zeros(n_bins + 1, dtype=np.int64)
    for i in range(ids.shape[0]):
        u = ids[i]
        if u >= 0:
            counts[u + 1] += 1
    for b in range(n_bins):
        counts[b + 1] += counts[b]
    order = np.empty(counts[n_bins], dtype=np.int64)
    pos = counts[:n_bins].copy()
    for i in range(ids.shape[0]):
        u = ids[i]
        if u >= 0:
            order[pos[u]] = i
            pos[u] += 1
    return order, counts


def _as_coord(a: Any, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype != np.float32 and a.dtype != np.float64:
        a = a.astype(np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    return a


def _coords(theta_rad: Any, z_m: Any) -> tuple[np.ndarray, np.ndarray]:
    theta = _as_coord(theta_rad, "theta_rad")
    z = _as_coord(z_m, "z_m")
    if theta.shape != z.shape:
        raise ValueError(f"theta_rad {theta.shape} and z_m {z.shape} differ in length")
    return theta, z


def _grid_args(grid: MapGrid) -> tuple[int, int, float, float, float]:
    return grid.n_theta, grid.n_z, grid.z_min_m, grid.rows_per_m, grid.cols_per_rad


def pixel_indices(
    theta_rad: np.ndarray, z_m: np.ndarray, *, grid: MapGrid
) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of every point on the map (module docstring's formula); -1, -1 off the map.

    Parameters
    ----------
    theta_rad, z_m : ndarray
        1-D float32 or float64 point coordinates, radians and metres.
    grid : MapGrid

    Returns
    -------
    rows, cols : ndarray
        int64, same length as the input.
    """
    theta, z = _coords(theta_rad, z_m)
    rows = np.empty(theta.shape[0], dtype=np.int64)
    cols = np.empty(theta.shape[0], dtype=np.int64)
    _pixel_indices(theta, z, *_grid_args(grid), rows, cols)
    return rows, cols


def rasterize_min_abs(
    theta_rad: np.ndarray,
    z_m: np.ndarray,
    diff_m: np.ndarray,
    out: np.ndarray,
    *,
    grid: MapGrid,
    row0: int,
    col0: int,
    threshold_m: float = 0.3,
) -> int:
    """Scatter points into a block of the map in place, each pixel keeping the min-|diff| value.

    Parameters
    ----------
    theta_rad, z_m, diff_m : ndarray
        1-D arrays of equal length (float32 or float64): the points' map coordinates (radians,
        metres) and signed differences (metres, positive = wearing).
    out : ndarray
        float32, 2-D, writable: rows ``row0 .. row0 + h`` and columns ``col0 .. col0 + w`` of the
        map (a chunk or any block inside the map; it may be a strided view). The caller
        initialises it (NaN for a fresh block); values already there take part in the minimum,
        so many point tiles can be scattered into the same block one after another.
    grid : MapGrid
    row0, col0 : int
        Position of ``out[0, 0]`` on the map.
    threshold_m : float
        Points with ``|diff| > threshold_m`` (or a non-finite diff) are not stored (paper 3.1).

    Returns
    -------
    int
        The number of points that fell in the block and passed the threshold (each took part in
        the minimum of its pixel; the count does not depend on point order).

    Raises
    ------
    ValueError
        On mismatched lengths, a wrong ``out`` dtype/shape or a block that leaves the map.
    """
    theta, z = _coords(theta_rad, z_m)
    diff = _as_coord(diff_m, "diff_m")
    if diff.shape != theta.shape:
        raise ValueError(f"diff_m {diff.shape} and theta_rad {theta.shape} differ in length")
    _check_block(out, grid, row0, col0)
    if not threshold_m >= 0:
        raise ValueError(f"threshold_m must be >= 0, got {threshold_m!r}")
    return int(
        _rasterize_min_abs(
            theta, z, diff, out, *_grid_args(grid), int(row0), int(col0), float(threshold_m)
        )
    )


def _check_block(out: np.ndarray, grid: MapGrid, row0: int, col0: int) -> None:
    if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.ndim != 2:
        raise ValueError("out must be a 2-D float32 numpy array")
    if not out.flags.writeable:
        raise ValueError("out is read-only")
    h, w = out.shape
    if not (0 <= row0 and row0 + h <= grid.n_z and 0 <= col0 and col0 + w <= grid.n_theta):
        raise ValueError(
            f"block rows [{row0}, {row0 + h}) x cols [{col0}, {col0 + w}) leaves the "
            f"{grid.n_z} x {grid.n_theta} map"
        )


def rasterize_chunk(
    theta_rad: np.ndarray,
    z_m: np.ndarray,
    diff_m: np.ndarray,
    *,
    grid: MapGrid,
    chunk: tuple[int, int],
    chunk_shape: tuple[int, int],
    threshold_m: float = 0.3,
) -> np.ndarray:
    """A fresh NaN float32 block for one output chunk with the points scattered into it.

    The same as allocating the chunk's block (``grid.chunk_slices``) and calling
    ``rasterize_min_abs``; points outside the chunk are ignored.
    """
    rs, cs = grid.chunk_slices(chunk, chunk_shape)
    out = np.full((rs.stop - rs.start, cs.stop - cs.start), np.nan, dtype=np.float32)
    rasterize_min_abs(
        theta_rad,
        z_m,
        diff_m,
        out,
        grid=grid,
        row0=rs.start,
        col0=cs.start,
        threshold_m=threshold_m,
    )
    return out


def merge_min_abs(out: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Combine two blocks of the same map region in place: ``out`` keeps the min-|d| per pixel.

    The same rule as ``rasterize_min_abs`` (NaN = empty, ties keep the negative value), so
    rasterising point tiles separately and merging gives the same block as rasterising them all
    into one. Both are float32 2-D arrays of one shape; returns ``out``.
    """
    if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.ndim != 2:
        raise ValueError("out must be a 2-D float32 numpy array")
    other = np.asarray(other)
    if other.dtype != np.float32 or other.shape != out.shape:
        raise ValueError(
            f"other must be float32 of shape {out.shape}, got {other.dtype} {other.shape}"
        )
    _merge_min_abs(out, other)
    return out


def chunk_ids(
    theta_rad: np.ndarray, z_m: np.ndarray, *, grid: MapGrid, chunk_shape: tuple[int, int]
) -> np.ndarray:
    """The output chunk of every point: ``row_chunk * n_col_chunks + col_chunk``, -1 off the map.

    Parameters
    ----------
    theta_rad, z_m : ndarray
        1-D point coordinates (radians, metres).
    grid : MapGrid
    chunk_shape : (int, int)
        Map chunk shape (rows, columns).

    Returns
    -------
    ndarray
        int64 chunk id per point (``grid.chunk_of_id`` turns one back into a chunk position).
    """
    theta, z = _coords(theta_rad, z_m)
    ch, cw = _check_chunk_shape(chunk_shape)
    _, ncc = grid.chunk_counts((ch, cw))
    ids = np.empty(theta.shape[0], dtype=np.int64)
    _chunk_ids(theta, z, *_grid_args(grid), ch, cw, ncc, ids)
    return ids


def group_by_chunk(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group points by chunk id (a stable counting sort; ids of -1 are left out).

    Parameters
    ----------
    ids : ndarray
        1-D integer chunk ids from ``chunk_ids``; negative = no chunk.

    Returns
    -------
    order : ndarray
        int64 point indices, grouped by chunk, ascending within a chunk.
    unique : ndarray
        int64 chunk ids present, ascending.
    offsets : ndarray
        int64, ``len(unique) + 1``: the points of chunk ``unique[j]`` are
        ``order[offsets[j]:offsets[j + 1]]``.
    """
    ids = np.asarray(ids)
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
    ids = ids.astype(np.int64, copy=False)
    if ids.size == 0 or ids.max() < 0:
        e = np.empty(0, dtype=np.int64)
        return e, e.copy(), np.zeros(1, dtype=np.int64)
    n_bins = int(ids.max()) + 1
    if n_bins > 4 * ids.size + (1 << 20):  # sparse huge ids: a sort beats a huge count array
        keep = np.flatnonzero(ids >= 0)
        order = keep[np.argsort(ids[keep], kind="stable")]
        unique, counts = np.unique(ids[order], return_counts=True)
        offsets = np.zeros(unique.size + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        return order.astype(np.int64, copy=False), unique.astype(np.int64), offsets
    order, starts = _counting_sort(ids, n_bins)
    sizes = np.diff(starts)
    unique = np.flatnonzero(sizes).astype(np.int64)
    offsets = np.empty(unique.size + 1, dtype=np.int64)
    offsets[:-1] = starts[unique]
    offsets[-1] = starts[-1]
    return order, unique, offsets


# --------------------------------------------------------------------------- the raster pass
# One point tile of the second pass: its finite points to the map frame (``cylindrical_finite``),
# then ``band_order``: each point's pixel, computed once in float64, as a flat index into its
# band's block, grouped by band; then per reference method its differences in that order with
# the ones past the threshold as NaN (``kept_differences``). A band task scatters them with
# ``rasterize_pixels_min_abs``. Equivalent to ``rasterize_min_abs`` on the float64 coordinates,
# band by band.


def cylindrical_finite(frame: AxisFrame, xyz: np.ndarray,
                       origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]:
    """Map-frame coordinates of the points whose x is finite (missing returns dropped).

    Parameters
    ----------
    frame : AxisFrame
        The map frame (docs/design.md, contracts).
    xyz : ndarray
        (..., 3) world points, metres, float64; or, with ``origin``, float32 (or float64)
        metres from ``origin`` (the store's points, read as stored); a point with a non-finite
        x is missing.
    origin : (3,) array, optional
        World metres the points are offsets from.

    Returns
    -------
    theta_rad, z_m, r_m : ndarray
        1-D float64, the finite points in input order; bit for bit
        ``frame.to_cylindrical(w[finite])`` of the world points w = ``origin + float64(xyz)``.
    """
    if origin is None:
        flat = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        o = np.zeros(3)
    else:
        arr = np.asarray(xyz)
        if arr.dtype not in (np.float32, np.float64):
            arr = arr.astype(np.float64)
        flat = arr.reshape(-1, 3)
        o = np.asarray(origin, dtype=np.float64).reshape(3)
    return frame.rows_to_cylindrical(flat, o, finite_only=True)


#: columns of a strip of a band's block as the band tasks fill it (see ``band_strips``)
STRIP = 16


@ngjit
def _band_order(theta, z, n_theta, n_z, z_min_m, rows_per_m, cols_per_rad, band_cols,
                band, pix, counts):  # pragma: no cover - compiled
    """band[i], pix[i] of every point (band -1 when off the map); counts per band."""
    n_bands = counts.shape[0]
    # bands are whole chunks of a power of two columns: a shift, not a 64-bit division by a
    # number the compiler cannot see, which would be half of this loop
    shift = 0
    while (1 << shift) < band_cols:
        shift += 1
    pow2 = (1 << shift) == band_cols
    for i in range(theta.shape[0]):
        r, c = _pixel_of(theta[i], z[i], n_theta, n_z, z_min_m, rows_per_m, cols_per_rad)
        if r < 0:
            band[i] = -1
            continue
        b = (c >> shift) if pow2 else c // band_cols
        cc = c - b * band_cols
        band[i] = b
        pix[i] = (cc // STRIP) * (n_z * STRIP) + r * STRIP + cc % STRIP
        counts[b] += 1
    starts = np.zeros(n_bands, dtype=np.int64)
    for b in range(1, n_bands):
        starts[b] = starts[b - 1] + counts[b - 1]
    return starts


@ngjit
def _scatter_order(band, pix, starts, out_index, out_pix):  # pragma: no cover - compiled
    pos = starts.copy()
    for i in range(band.shape[0]):
        b = band[i]
        if b < 0:
            continue
        k = pos[b]
        out_index[k] = i
        out_pix[k] = pix[i]
        pos[b] = k + 1


@ngjit
def _kept_differences(diff, index, threshold_m, out):  # pragma: no cover - compiled
    """out[k] = float32(diff[index[k]]), NaN past the threshold; returns the finite count."""
    n = 0
    for k in range(index.shape[0]):
        d = diff[index[k]]
        # the float32 that is stored must pass too (a float64 just under the threshold can
        # round up); NaN fails both
        if (abs(d) <= threshold_m) & (abs(np.float64(np.float32(d))) <= threshold_m):
            out[k] = np.float32(d)
            n += 1
        else:
            out[k] = np.nan
    return n


@dataclass(frozen=True, slots=True)
class BandOrder:
    """The on-map points of one tile grouped by map band (see ``band_order``).

    Attributes
    ----------
    pixel : ndarray
        int32 flat index into the point's band in strips (``band_strips``): with ``c = col -
        band * band_cols``, ``(c // STRIP) * n_z * STRIP + row * STRIP + c % STRIP``.
    index : ndarray
        int64 position of each of these points in the input arrays.
    counts : ndarray
        int64 points per band; band b's points are rows ``counts[:b].sum()`` on, in input order.
    """

    pixel: np.ndarray
    index: np.ndarray
    counts: np.ndarray


def band_order(theta_rad: np.ndarray, z_m: np.ndarray, *, grid: MapGrid,
               band_cols: int) -> BandOrder:
    """The pixel of every point on the map, grouped by band of ``band_cols`` columns.

    It depends on the points alone, so one order serves every reference method: each method's
    differences are then put in it by ``kept_differences``. The pixel is the module
    docstring's formula in float64.

    Parameters
    ----------
    theta_rad, z_m : ndarray
        1-D float64 (or float32) arrays of equal length: radians, metres.
    grid : MapGrid
    band_cols : int
        Columns per band (the last band may be narrower).

    Returns
    -------
    BandOrder
    """
    theta, z = _coords(theta_rad, z_m)
    band_cols = int(band_cols)
    if band_cols < 1:
        raise ValueError(f"band_cols must be >= 1, got {band_cols}")
    if grid.n_z * -(-band_cols // STRIP) * STRIP >= 2**31:
        raise ValueError(f"a band of {grid.n_z} x {band_cols} pixels overflows int32 indices")
    n_bands = -(-grid.n_theta // band_cols)
    n = theta.shape[0]
    band = np.empty(n, dtype=np.int32)
    pix = np.empty(n, dtype=np.int32)
    counts = np.zeros(n_bands, dtype=np.int64)
    starts = _band_order(theta, z, *_grid_args(grid), band_cols, band, pix, counts)
    total = int(counts.sum())
    out_index = np.empty(total, dtype=np.int64)
    out_pix = np.empty(total, dtype=np.int32)
    _scatter_order(band, pix, starts, out_index, out_pix)
    return BandOrder(out_pix, out_index, counts)


def kept_differences(diff_m: np.ndarray, order: BandOrder, *,
                     threshold_m: float) -> tuple[np.ndarray, int]:
    """One method's differences in a ``band_order``, as float32, NaN where not kept.

    A point is kept when ``|diff| <= threshold_m`` holds for its float64 and its float32 value
    (NaN fails); a NaN never changes a pixel in ``rasterize_pixels_min_abs``.

    Parameters
    ----------
    diff_m : ndarray
        1-D float64 (or float32) differences of the points ``band_order`` was given, metres.
    order : BandOrder
    threshold_m : float
        Largest |difference| kept, metres (>= 0).

    Returns
    -------
    (ndarray, int)
        float32 differences aligned with ``order.pixel``, and how many are kept.
    """
    diff = _as_coord(diff_m, "diff_m")
    if not threshold_m >= 0:
        raise ValueError(f"threshold_m must be >= 0, got {threshold_m!r}")
    index = order.index
    if index.size and int(index.max()) >= diff.shape[0]:
        raise ValueError(f"diff_m has {diff.shape[0]} values, the order indexes more")
    out = np.empty(index.shape[0], dtype=np.float32)
    kept = int(_kept_differences(diff, index, float(threshold_m), out))
    return out, kept


def band_strips(n_z: int, width: int) -> np.ndarray:
    """An empty (NaN) band of ``n_z`` x ``width`` pixels as ``band_order``'s pixels index it:
    strips of ``STRIP`` columns, each strip's rows one after another, shape (strips, n_z,
    STRIP) (the last strip padded).

    A scan's column climbs the wall, so the points of a tile come to a band a row apart at
    nearly one column: in a row-major block each lands on a page of its own, in strips 64
    bytes after the last one; going back to rows (``strips_to_block``) costs little beside
    that (the raster stage's time: ``benchmarks/bench_run.py``)."""
    return np.full((-(-int(width) // STRIP), int(n_z), STRIP), np.nan, dtype=np.float32)


def strips_to_block(strips: np.ndarray, width: int) -> np.ndarray:
    """A band filled in strips (``band_strips``) as its (n_z, width) block, C-contiguous."""
    n_strips, n_z, strip = strips.shape
    rows = strips.transpose(1, 0, 2).reshape(n_z, n_strips * strip)
    return np.ascontiguousarray(rows[:, :int(width)])


@ngjit
def _rasterize_pixels(pixel, diff, out):  # pragma: no cover - compiled
    # the keep rule of _rasterize_min_abs: min (|d|, d), -0.0 stored as +0.0; a NaN
    # difference (not kept) never replaces a value
    zero = np.float32(0.0)
    n = 0
    for i in range(pixel.shape[0]):
        k = pixel[i]
        v = diff[i] + zero
        if v != v:
            continue
        n += 1
        cur = out[k]
        av = abs(v)
        ac = abs(cur)
        take = (av < ac) | (cur != cur) | ((av == ac) & (v < cur))
        out[k] = v if take else cur
    return n


def rasterize_pixels_min_abs(pixel: np.ndarray, diff_m: np.ndarray, out: np.ndarray) -> int:
    """Scatter points in a ``band_order`` into their band, keeping min |diff|.

    Parameters
    ----------
    pixel : ndarray
        int32 flat indices into ``out`` (from ``BandOrder.pixel``).
    diff_m : ndarray
        float32 differences, metres, one per pixel index (from ``kept_differences``; NaN:
        not kept, skipped).
    out : ndarray
        The band as ``band_strips`` makes it (float32, C-contiguous and writable, NaN where
        still empty; any such array of as many pixels takes flat indices); updated in place
        (the same order-independent rule as ``rasterize_min_abs``).

    Returns
    -------
    int
        Points scattered (the finite differences).
    """
    pixel = np.asarray(pixel)
    diff = np.asarray(diff_m)
    if pixel.dtype != np.int32 or diff.dtype != np.float32 or pixel.shape != diff.shape:
        raise ValueError("pixel must be int32 and diff_m float32, of one length")
    if (not isinstance(out, np.ndarray) or out.dtype != np.float32
            or not out.flags.c_contiguous or not out.flags.writeable):
        raise ValueError("out must be a writable C-contiguous float32 array")
    flat = out.reshape(-1)
    if pixel.size and (int(pixel.min()) < 0 or int(pixel.max()) >= flat.size):
        raise ValueError(f"pixel indices outside the block of {flat.size} pixels")
    return int(_rasterize_pixels(pixel, diff, flat))

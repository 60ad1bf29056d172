"""Filling a difference map between its points: every pixel within the local point spacing of a
measured pixel takes the nearest one's difference; point counts per pixel.

Where the points are sparser than the pixels (the top of a furnace, a paper wall of 2 cm point
spacing on 1 cm pixels) most pixels of a min-|difference| raster are empty and the map reads as
dust. The rule, on a block of pixels (rows = z, columns = theta, square pixels):

- a pixel is **measured** when at least one point fell in it (its count > 0; its value is the
  min-|d| of those points, as the rasteriser keeps it);
- the **local spacing** ``s(p)`` of a measured pixel p is the Euclidean distance (pixels) to
  its ``NEIGHBOURS``-th nearest other measured pixel, when that is at most ``max_radius_px``;
  else p is isolated and fills nothing. The 4th nearest of a lattice of points is its larger
  step (a lattice sx x sz with sx <= sz has two at sx and two at sz), and every point of a
  lattice cell is within ``sqrt(sx^2 + sz^2) / 2 < sz`` of a corner: the wall between points
  is covered, a hole is entered by one spacing at most;
- an **unmeasured** pixel q takes the value of the measured pixel p with ``|q - p| <= s(p)``
  that is nearest (smallest ``|q - p|``), ties broken by the smaller ``|d|`` then the smaller
  ``d`` (the rasteriser's order), so the result does not depend on the order of the pixels;
- a pixel no measured pixel reaches stays NaN (not observed).

The rule is local: a pixel's value depends only on pixels within ``2 * max_radius_px`` of it
(``fill_halo``), so a map filled band by band, each band with that many columns of its
neighbours (periodic in theta), is the map filled whole.
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit

__all__ = ["COUNT_MAX", "MAX_RADIUS_PX", "NEIGHBOURS", "count_points", "fill_halo",
           "fill_nearest"]

#: the neighbour whose distance is a measured pixel's local spacing (see the module docstring)
NEIGHBOURS = 4
#: the farthest a pixel is filled from, pixels: spacings past it are isolated points
MAX_RADIUS_PX = 16
#: point counts are stored as uint16 and saturate here (a pixel next to a scanner holds
#: thousands of points; more than this tells a dashboard nothing more)
COUNT_MAX = np.iinfo(np.uint16).max


def fill_halo(max_radius_px: int = MAX_RADIUS_PX) -> int:
    """Columns of each neighbour a block needs to be filled as the whole map is, pixels."""
    return 2 * int(max_radius_px)


@ngjit
def _count_points(pixel, diff, out):  # pragma: no cover - compiled
    n = 0
    for i in range(pixel.shape[0]):
        v = diff[i]
        if v != v:
            continue
        k = pixel[i]
        if out[k] < COUNT_MAX:
            out[k] += 1
        n += 1
    return n


def count_points(pixel: np.ndarray, diff_m: np.ndarray, out: np.ndarray) -> int:
    """Add each point with a finite difference to its pixel's count (saturating at
    ``COUNT_MAX``).

    Parameters
    ----------
    pixel : ndarray
        int32 flat indices into ``out`` (as ``rasterize_pixels_min_abs`` takes them).
    diff_m : ndarray
        float32 differences, metres, one per index (NaN: not kept, not counted).
    out : ndarray
        uint16 counts, C-contiguous and writable, updated in place.

    Returns
    -------
    int
        Points counted.
    """
    pixel = np.asarray(pixel)
    diff = np.asarray(diff_m)
    if pixel.dtype != np.int32 or diff.dtype != np.float32 or pixel.shape != diff.shape:
        raise ValueError("pixel must be int32 and diff_m float32, of one length")
    if (not isinstance(out, np.ndarray) or out.dtype != np.uint16
            or not out.flags.c_contiguous or not out.flags.writeable):
        raise ValueError("out must be a writable C-contiguous uint16 array")
    flat = out.reshape(-1)
    if pixel.size and (int(pixel.min()) < 0 or int(pixel.max()) >= flat.size):
        raise ValueError(f"pixel indices outside the block of {flat.size} pixels")
    return int(_count_points(pixel, diff, flat))


@ngjit
def _spacing2(measured, j0, j1, k, radius, out):  # pragma: no cover - compiled
    """out[i, j] = squared distance to the k-th nearest other measured pixel (<= radius^2),
    0 when farther, for the measured pixels of columns [j0, j1)."""
    n_z, width = measured.shape
    big = np.int64(1) << 40
    best = np.empty(k, dtype=np.int64)
    r2max = radius * radius
    for i in range(n_z):
        for j in range(j0, j1):
            out[i, j] = 0
            if not measured[i, j]:
                continue
            best[:] = big
            for r in range(1, radius + 1):
                # the ring of Chebyshev distance r; the rest is at Euclidean distance >= r + 1
                for di in range(-r, r + 1):
                    ii = i + di
                    if ii < 0 or ii >= n_z:
                        continue
                    step = 1 if (di == -r or di == r) else 2 * r
                    for dj in range(-r, r + 1, step):
                        jj = j + dj
                        if jj < 0 or jj >= width or not measured[ii, jj]:
                            continue
                        d2 = di * di + dj * dj
                        if d2 < best[k - 1]:
                            m = k - 1
                            while m > 0 and best[m - 1] > d2:
                                best[m] = best[m - 1]
                                m -= 1
                            best[m] = d2
                if best[k - 1] <= (r + 1) * (r + 1):
                    break
            out[i, j] = best[k - 1] if best[k - 1] <= r2max else 0


@ngjit
def _splat(values, measured, s2, j0, j1, c0, c1, out, out_d2):  # pragma: no cover - compiled
    """Every measured pixel of columns [j0, j1) offers its value to the unmeasured pixels of
    columns [c0, c1) within its spacing; each keeps the least (d2, |v|, v)."""
    n_z = values.shape[0]
    for i in range(n_z):
        for j in range(j0, j1):
            q2 = s2[i, j]
            if q2 == 0:
                continue
            v = values[i, j]
            av = abs(v)
            rr = 0
            while (rr + 1) * (rr + 1) <= q2:
                rr += 1
            for di in range(-rr, rr + 1):
                ii = i + di
                if ii < 0 or ii >= n_z:
                    continue
                for dj in range(-rr, rr + 1):
                    d2 = di * di + dj * dj
                    jj = j + dj
                    if d2 > q2 or jj < c0 or jj >= c1 or measured[ii, jj]:
                        continue
                    o = jj - c0
                    cd = out_d2[ii, o]
                    if d2 < cd:
                        take = True
                    elif d2 == cd:
                        cur = out[ii, o]
                        ac = abs(cur)
                        take = (av < ac) | ((av == ac) & (v < cur))
                    else:
                        take = False
                    if take:
                        out[ii, o] = v
                        out_d2[ii, o] = d2


def fill_nearest(values: np.ndarray, counts: np.ndarray, *, halo: int,
                 max_radius_px: int = MAX_RADIUS_PX,
                 neighbours: int = NEIGHBOURS) -> np.ndarray:
    """Fill the unmeasured pixels of a block from the measured ones (the module's rule).

    Parameters
    ----------
    values : ndarray
        (n_z, width + 2 halo) float32 differences, metres: the block with ``halo`` columns of
        each neighbour (periodic in theta: the caller wraps them); the value of a measured
        pixel, NaN (or anything) elsewhere.
    counts : ndarray
        Points per pixel, same shape (any integer dtype); > 0 = measured.
    halo : int
        Columns of each side that are context only; at least ``fill_halo(max_radius_px)`` for
        the block to be filled as the whole map is (fewer: as if the map ended there).
    max_radius_px : int
        Largest spacing filled across, pixels (>= 1).
    neighbours : int
        Which nearest measured pixel sets the spacing (>= 1).

    Returns
    -------
    ndarray
        (n_z, width) float32: the measured pixels' values, the filled pixels' values, NaN for
        pixels no measured pixel reaches.
    """
    values = np.asarray(values)
    counts = np.asarray(counts)
    if values.ndim != 2 or values.dtype != np.float32 or counts.shape != values.shape:
        raise ValueError("values must be a 2-D float32 array and counts of its shape")
    if not np.issubdtype(counts.dtype, np.integer):
        raise ValueError(f"counts must be integers, not {counts.dtype}")
    halo, radius, k = int(halo), int(max_radius_px), int(neighbours)
    n_z, total = values.shape
    width = total - 2 * halo
    if halo < 0 or width < 0:
        raise ValueError(f"a halo of {halo} columns does not fit a block of {total}")
    if radius < 1 or k < 1:
        raise ValueError(f"max_radius_px and neighbours must be >= 1, got {radius}, {k}")
    measured = counts > 0
    # the pixels that can reach the output, and the columns their spacing looks at
    j0, j1 = max(0, halo - radius), min(total, halo + width + radius)
    s2 = np.zeros(values.shape, dtype=np.int64)
    _spacing2(measured, j0, j1, k, radius, s2)
    out = np.where(measured[:, halo:halo + width], values[:, halo:halo + width],
                   np.float32(np.nan)).astype(np.float32)
    out_d2 = np.full((n_z, width), np.iinfo(np.int64).max, dtype=np.int64)
    vals = np.ascontiguousarray(values) + np.float32(0.0)  # -0.0 as +0.0, the rasteriser's rule
    _splat(vals, measured, s2, j0, j1, halo, halo + width, out, out_d2)
    return out

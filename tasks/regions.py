"""Deterioration regions of a difference map: band-wise labelling, exact partial sums, merge.

A **region** (docs/design.md, data flow) is a connected set of observed pixels past the repair
depth, of one kind: *wearing* (difference ``d >= +min_depth_m``) or *scaffolding*
(``d <= -min_depth_m``); the two kinds are labelled separately.

The rules, per kind. ``M`` = observed pixels past the depth, ``H`` = observed *healthy* pixels
(the other observed ones), ``N`` = unobserved (NaN) pixels; ``dil`` / ``ero`` = dilation /
erosion by the (2 g + 1) x (2 g + 1) square (clipped at the map's top and bottom, periodic in
theta), ``g = gap_px``; ``dist_X`` = chessboard distance (pixels) to the nearest pixel of X.

- **connectivity** (holes between sparse points must not split a region): the components, with
  8-connectivity, of ``B = M | (N & dil(M))``, the mask bridged across unobserved pixels only (an
  observed healthy pixel never bridges): mask pixels up to 2 g + 1 pixels apart across NaN are
  joined; regions separated by observed healthy pixels, or by more than 2 g + 1 unobserved ones,
  stay apart. A component without a pixel of ``M`` is not a region.
- **filled footprint**: ``M`` plus three kinds of unobserved pixels, each belonging to the
  component of ``B`` it lies in or touches:

  1. the gaps between mask pixels: ``N & ero(dil(M))`` (the NaN pixels of the closing of ``M``),
     which fills NaN gaps up to 2 g pixels wide and ends at the outermost mask pixels;
  2. the rim: NaN pixels nearer the mask than the healthy wall, ``dist_M <= g`` and
     ``dist_M < dist_H <= 2 g``, so between a region's last sparse points and the first healthy
     ones the footprint ends half-way (the closing alone would end at the last points and
     under-report a sparse region by half a point spacing all round); next to a large
     unobserved area (no healthy pixel within 2 g) the footprint does not grow into it;
  3. the holes: each 4-connected set of the other NaN pixels that touches neither the top nor
     the bottom row of the map nor an observed healthy pixel and whose neighbours all belong to
     the footprint of one region (a NaN area of any size surrounded by the region).

  Observed healthy pixels are never part of a region.
- **pixel area** on the reference surface r = R(theta, z), at the pixel centre:
  ``R * pixel_theta_rad * pixel_z_m * sqrt(1 + R_z^2 + (R_theta / R)^2)`` (m^2).
- **numbers** (``Region``): ``area_m2`` = area of the filled footprint; ``mean_depth_m`` =
  area-weighted mean |d| of the observed pixels; ``volume_m3`` = sum of |d| x area over the
  observed pixels plus ``mean_depth_m`` x the filled pixels' area (= ``mean_depth_m * area_m2``:
  unobserved pixels count with the region's mean depth); ``max_depth_m`` = max |d| (depths are
  positive numbers, along the reference normal as the map is); ``n_pixels`` = observed pixels,
  ``n_filled`` = filled ones; the **centroid** is area-weighted over the filled footprint, in the
  unrolled (theta, z) plane, theta wrapped to [0, 2 pi); ``bbox`` = ``[theta_min_rad, z_min_m,
  theta_max_rad, z_max_m]`` of the footprint's pixel *edges*. A region that crosses theta = 0 is
  one region; its bbox then has ``theta_min_rad > theta_max_rad`` (it runs from theta_min up
  through 2 pi = 0 to theta_max). A region that closes round the whole wall (a ring) or spans
  all of it has theta bounds ``[0, 2 pi]``; a ring's centroid theta is the area-weighted
  circular mean. Regions with ``area_m2 < min_area_m2`` are dropped.

Bands and the exact merge
-------------------------
The map may be 400 megapixels, so it is never labelled whole. It is cut into bands of whole
columns (full height); each band is labelled on its own with ``halo = 2 g`` columns of each
neighbour (periodic in theta) around it, which makes every pixel class above the same in the band
as on the whole map (the closing and ``dist_H <= 2 g`` look at most 2 g columns away). A band's
components and holes that touch neither of its border columns are finished in the band; the
others (*partials*) go to :func:`merge_partials` with the labels of the band's two border
columns, which joins partials touching across each band border (8-connectivity for components,
4 for holes; the last band's right border touches the first band's left: theta is periodic)
with union-finds that also track each partial's column offset (0, or +- n_theta across the
wrap), which unrolls a region crossing theta = 0 and detects rings (a cycle with a non-zero
offset).

The partial sums are **exact**: every pixel's contributions (area, |d| x area, area x row,
area x column, area x cos/sin theta) are rounded once to integers in units of 2^-48 (m^2, m^3,
...) and summed in wide integers (two int64 words; Python ints in the merge), so the sums do
not depend on how the map is cut: :func:`regions_of_map` gives identical regions, bit for bit,
for any band width, including one band (the whole map). The one rounding per pixel is below
1e-8 of a 1 mm pixel's area.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from scipy import ndimage

from furnace_wall.tasks._jit import ngjit

__all__ = [
    "DEFAULT_GAP_M",
    "DEFAULT_MIN_AREA_M2",
    "DEFAULT_MIN_DEPTH_M",
    "KINDS",
    "BandLabels",
    "BandPartials",
    "Parts",
    "Region",
    "RegionGrid",
    "RegionRule",
    "accumulate_pixels",
    "active_row_runs",
    "band_layout",
    "band_partials",
    "chessboard_distance",
    "gap_pixels",
    "halo_columns",
    "label_band",
    "merge_partials",
    "number_regions",
    "pixel_area_m2",
    "regions_of_map",
    "square_filter",
]

DEFAULT_MIN_DEPTH_M = 0.05   # the inspectors' repair depth
DEFAULT_MIN_AREA_M2 = 0.01
DEFAULT_GAP_M = 0.025        # bridges NaN gaps up to ~5 cm (the sparse top of a furnace)

#: kind name -> sign of the difference
KINDS = {"wearing": 1, "scaffolding": -1}

#: fixed-point units per m^2 (areas) and per m^3 (volumes); also per m^2 x pixel (moments)
SCALE = 2.0**48
_SHIFT = 32                   # the low word of an exact sum holds 32 bits
_MAX_TERM = 2.0**62           # a pixel's largest fixed-point term (headroom for the carry)

# sum slots
_A_OBS, _A_FILL, _V_OBS, _S_ROW, _S_COL, _S_COS, _S_SIN = range(7)
N_SUMS = 7
# count / extent slots
_N_OBS, _N_FILL, _R_MIN, _R_MAX, _C_MIN, _C_MAX = range(6)
N_INTS = 6
_NONE = np.iinfo(np.int64).max

Evaluate = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


# ----------------------------------------------------------------------------- parameters
@dataclass(frozen=True, slots=True)
class RegionGrid:
    """The level-0 map grid: ``n_z`` rows (row 0 lowest z) by ``n_theta`` columns.

    Column ``c`` covers theta in ``[c, c + 1) * pixel_theta_rad``, row ``r`` covers z in
    ``z_min_m + [r, r + 1) * pixel_z_m`` (metres); ``n_theta * pixel_theta_rad`` = 2 pi.
    """

    n_z: int
    n_theta: int
    z_min_m: float
    pixel_z_m: float
    pixel_theta_rad: float

    def __post_init__(self) -> None:
        if self.n_z < 1 or self.n_theta < 1:
            raise ValueError(f"map grid {self.n_z} x {self.n_theta} is empty")
        if not (self.pixel_z_m > 0 and self.pixel_theta_rad > 0):
            raise ValueError("pixel sizes must be > 0")


@dataclass(frozen=True, slots=True)
class RegionRule:
    """What makes a region: depth threshold (m), NaN bridging (pixels), minimum area (m^2)."""

    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    gap_px: int = 1
    min_area_m2: float = DEFAULT_MIN_AREA_M2

    def __post_init__(self) -> None:
        if not self.min_depth_m > 0:
            raise ValueError(f"min_depth_m must be > 0, got {self.min_depth_m!r}")
        if int(self.gap_px) != self.gap_px or self.gap_px < 0:
            raise ValueError(f"gap_px must be an integer >= 0, got {self.gap_px!r}")
        if not self.min_area_m2 >= 0:
            raise ValueError(f"min_area_m2 must be >= 0, got {self.min_area_m2!r}")

    @property
    def halo(self) -> int:
        """Columns of each neighbour a band needs: 2 gap_px (how far the closing and the rim
        rule look), at least 1 (the holes' healthy neighbours)."""
        return max(1, 2 * int(self.gap_px))


def gap_pixels(gap_m: float, pixel_m: float) -> int:
    """The bridging distance ``gap_m`` (metres) in whole pixels of ``pixel_m``, rounded up (0
    only for ``gap_m`` = 0)."""
    if not (gap_m >= 0 and pixel_m > 0):
        raise ValueError(f"gap_m {gap_m!r} must be >= 0 and pixel_m {pixel_m!r} > 0")
    if gap_m == 0:
        return 0
    return max(1, math.ceil(gap_m / pixel_m - 1e-9))


def pixel_area_m2(radius_m: np.ndarray, d_theta: np.ndarray, d_z: np.ndarray,
                  pixel_theta_rad: float, pixel_z_m: float) -> np.ndarray:
    """Area (m^2) on the reference surface r = R(theta, z) of pixels centred where R was taken.

    Parameters
    ----------
    radius_m, d_theta, d_z : arrays
        R (metres), dR/dtheta (metres per radian) and dR/dz (unitless) at the pixel centres.
    pixel_theta_rad, pixel_z_m : float
        Pixel size in theta (radians) and z (metres).

    Returns
    -------
    ndarray
        ``R * pixel_theta_rad * pixel_z_m * sqrt(1 + R_z^2 + (R_theta / R)^2)``, float64.
    """
    r = np.asarray(radius_m, dtype=np.float64)
    rt = np.asarray(d_theta, dtype=np.float64)
    rz = np.asarray(d_z, dtype=np.float64)
    return r * (pixel_theta_rad * pixel_z_m) * np.sqrt(1.0 + rz * rz + (rt / r) ** 2)


# ----------------------------------------------------------------------------- bands
def band_layout(n_theta: int, band_cols: int) -> list[tuple[int, int]]:
    """Column ranges ``[c0, c1)`` of bands of ``band_cols`` columns (the last may be narrower)."""
    if band_cols < 1:
        raise ValueError(f"band_cols must be >= 1, got {band_cols}")
    return [(c0, min(c0 + band_cols, n_theta)) for c0 in range(0, n_theta, band_cols)]


def halo_columns(c0: int, c1: int, halo: int, n_theta: int) -> np.ndarray:
    """Map columns (mod ``n_theta``) of band ``[c0, c1)`` with ``halo`` columns on each side."""
    return np.arange(c0 - halo, c1 + halo, dtype=np.int64) % n_theta


# ----------------------------------------------------------------------------- labelling
@ngjit
def _window_rows(src, g, need_all, out):  # pragma: no cover - compiled
    """out[r, c] = any / all of src[r, c - g .. c + g] (window clipped to the row)."""
    h, w = src.shape
    for r in range(h):
        count = 0
        for c in range(min(g, w)):
            count += src[r, c]
        for c in range(w):
            hi = c + g
            if hi < w:
                count += src[r, hi]
            lo = c - g - 1
            if lo >= 0:
                count -= src[r, lo]
            if need_all:
                out[r, c] = count == min(hi, w - 1) - max(lo, -1)
            else:
                out[r, c] = count > 0


@ngjit
def _window_cols(src, g, need_all, out):  # pragma: no cover - compiled
    """out[r, c] = any / all of src[r - g .. r + g, c] (window clipped to the column)."""
    h, w = src.shape
    count = np.zeros(w, dtype=np.int32)
    for r in range(min(g, h)):
        for c in range(w):
            count[c] += src[r, c]
    for r in range(h):
        hi = r + g
        if hi < h:
            for c in range(w):
                count[c] += src[hi, c]
        lo = r - g - 1
        if lo >= 0:
            for c in range(w):
                count[c] -= src[lo, c]
        size = min(hi, h - 1) - max(lo, -1)
        if need_all:
            for c in range(w):
                out[r, c] = count[c] == size
        else:
            for c in range(w):
                out[r, c] = count[c] > 0


def square_filter(mask: np.ndarray, gap_px: int, *, erode: bool) -> np.ndarray:
    """Binary dilation (``erode`` False) or erosion by the (2 gap_px + 1)^2 square.

    The square is clipped to the array (outside pixels are ignored: a pixel near the edge is
    dilated from / eroded by the pixels that exist), the same as
    ``scipy.ndimage.maximum_filter(mode="constant", cval=0)`` for the dilation and
    ``minimum_filter(mode="nearest")`` for the erosion.

    Parameters
    ----------
    mask : ndarray
        2-D bool array.
    gap_px : int
        Half the square's side (pixels, >= 0).

    Returns
    -------
    ndarray
        2-D bool array of the same shape.
    """
    mask = np.ascontiguousarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    if gap_px < 0:
        raise ValueError(f"gap_px must be >= 0, got {gap_px}")
    if gap_px == 0:
        return mask.copy()
    tmp = np.empty(mask.shape, dtype=np.uint8)
    _window_rows(mask.view(np.uint8), int(gap_px), bool(erode), tmp)
    out = np.empty(mask.shape, dtype=np.uint8)
    _window_cols(tmp, int(gap_px), bool(erode), out)
    return out.view(bool)


class BandLabels(NamedTuple):
    """Pixel classes of one band and kind (all (n_z, width), the band's own columns)."""

    labels: np.ndarray      # int32 components of B, 1..n (0 = not in B)
    n: int
    observed: np.ndarray    # bool, M
    filled: np.ndarray      # bool, NaN pixels of the closing of M or of the rim
    holes: np.ndarray       # int32 4-connected components of the other NaN pixels, 1..n_holes
    n_holes: int
    hole_bad: np.ndarray    # (n_holes + 1,) bool: touches the top/bottom row or a healthy pixel
    #: (n_z,) uint8: 0 only on rows that hold neither a footprint pixel nor a pixel of a good
    #: hole, which the footprint and hole passes may skip (a nonzero row may hold neither);
    #: None: every row is scanned
    rows: np.ndarray | None = None


_EIGHT = np.ones((3, 3), dtype=bool)
_FOUR = ndimage.generate_binary_structure(2, 1)


def label_band(block: np.ndarray, *, halo: int, sign: int, min_depth_m: float,
               gap_px: int) -> BandLabels:
    """Classify and label one kind's pixels in a band (see the module docstring for the rules).

    Parameters
    ----------
    block : ndarray
        (n_z, width + 2 halo) differences (metres, NaN = not observed): the band's columns with
        ``halo`` columns of its neighbours on each side (periodic in theta).
    halo : int
        Columns on each side; at least max(1, 2 gap_px) for the result to equal the whole map's.
    sign : int
        +1 wearing (d >= min_depth_m), -1 scaffolding (d <= -min_depth_m).
    min_depth_m : float
        The depth threshold (metres, > 0).
    gap_px : int
        Half the side of the square that bridges and fills NaN gaps (pixels, >= 0).

    Returns
    -------
    BandLabels
    """
    block = np.asarray(block)
    if block.ndim != 2:
        raise ValueError(f"block must be 2-D, got shape {block.shape}")
    if sign not in (1, -1):
        raise ValueError(f"sign must be +1 or -1, got {sign!r}")
    if halo < max(1, 2 * gap_px):
        raise ValueError(f"halo {halo} is less than max(1, 2 * gap_px = {2 * gap_px})")
    width = block.shape[1] - 2 * halo
    if width < 1:
        raise ValueError(f"block of {block.shape[1]} columns has no core inside halo {halo}")
    mask = np.empty(block.shape, dtype=np.uint8)
    _threshold(block, float(sign), float(min_depth_m), mask)
    shape = (block.shape[0], width)
    if not mask.any():
        # nothing past the depth: no component, so no hole can belong to one
        zeros = np.zeros(shape, dtype=np.int32)
        return BandLabels(zeros, 0, np.zeros(shape, dtype=np.bool_),
                          np.zeros(shape, dtype=np.bool_), zeros, 0, np.ones(1, dtype=np.bool_),
                          np.zeros(shape[0], dtype=np.uint8))
    observed = np.empty(shape, dtype=np.bool_)
    filled = np.empty(shape, dtype=np.bool_)
    bridged = np.empty(shape, dtype=np.bool_)
    unfilled = np.empty(shape, dtype=np.bool_)
    # B lies in the active row runs (the whole band when gap_px is 0)
    runs = active_row_runs(mask, gap_px) if gap_px > 0 else [(0, block.shape[0])]
    if gap_px > 0:
        if sum(b - a for a, b in runs) < block.shape[0]:
            # the rows far from every past-depth pixel: no class but unfilled NaN
            observed[:] = False
            filled[:] = False
            bridged[:] = False
            np.logical_not(np.isfinite(block[:, halo:halo + width]), out=unfilled)
        for a, b in runs:
            _classify_rows(block[a:b], mask[a:b], gap_px, halo, observed[a:b], filled[a:b],
                           bridged[a:b], unfilled[a:b])
    else:
        _classify_no_gap(block, mask, halo, observed, filled, bridged, unfilled)
    labels, n = _label_runs(bridged, runs)
    del bridged
    # holes: the other unobserved pixels, 4-connected (see _label_holes)
    holes = np.zeros(shape, dtype=np.int32)
    candidate = np.empty(shape, dtype=np.uint8)
    foot = (observed | filled).view(np.uint8)
    edges = block[:, [halo - 1, halo + width]]
    edge_ok = ~(np.isfinite(edges) & (mask[:, [halo - 1, halo + width]] == 0))
    need = (foot.any(axis=1) | unfilled.all(axis=1)).view(np.uint8)
    count = int(_hole_candidates(unfilled.view(np.uint8), foot, edge_ok.view(np.uint8), need,
                                 candidate))
    del foot
    bad = np.ones(count + 2, dtype=np.bool_)
    n_holes = int(_label_holes(unfilled, candidate, count, holes, bad))
    del unfilled, candidate
    # a row without footprint pixels that is not unfilled from border to border has no
    # candidate (need = 0): its only hole labels are the bad one of the border columns
    return BandLabels(labels, n, observed, filled, holes, n_holes, bad[:n_holes + 1].copy(),
                      need)


def active_row_runs(mask: np.ndarray, gap_px: int) -> list[tuple[int, int]]:
    """Runs ``[a, b)`` of the rows within ``3 gap_px + 2`` of a row with a nonzero ``mask``
    pixel, merged where they touch (empty when the mask is).

    Outside them the classes are known without distances: a pixel there is more than 2 g + 1
    rows from every past-depth pixel (so not observed, filled or bridged), and inside them the
    distances that decide a class (dist_M <= g, and dist_H <= 2 g where dist_M <= g) only look
    at rows of the same run. So classifying each run as a block of its own gives the classes of
    the whole band, and a sparse map (most of its rows far from deterioration) skips most of the
    distance transforms."""
    margin = 3 * int(gap_px) + 2
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return []
    starts = np.maximum(rows - margin, 0)
    stops = np.minimum(rows + margin + 1, mask.shape[0])
    breaks = np.flatnonzero(starts[1:] > stops[:-1])
    firsts = np.concatenate([[0], breaks + 1])
    lasts = np.concatenate([breaks, [rows.size - 1]])
    return [(int(starts[i]), int(stops[j])) for i, j in zip(firsts, lasts, strict=True)]


def _label_runs(bridged: np.ndarray, runs: list[tuple[int, int]]) -> tuple[np.ndarray, int]:
    """8-connected labels of ``bridged`` (nonzero only inside ``runs``, which no component
    crosses), numbered in raster order as one labelling of the whole array numbers them."""
    labels = np.zeros(bridged.shape, dtype=np.int32)
    n = 0
    for a, b in runs:
        part = labels[a:b]
        k = int(ndimage.label(bridged[a:b], structure=_EIGHT, output=part))
        if n and k:
            part[part > 0] += n
        n += k
    return labels, n


def _classify_rows(block: np.ndarray, mask: np.ndarray, gap_px: int, halo: int,
                   observed: np.ndarray, filled: np.ndarray, bridged: np.ndarray,
                   unfilled: np.ndarray) -> None:
    """The pixel classes of a block of whole rows (``gap_px`` > 0), written into the views."""
    # dist_M (capped at 2 g + 1): dil(M) = dist_M <= g; the closing erodes that by g
    cap = 2 * gap_px + 1
    d_mask = _chebyshev(mask, cap)
    dil = d_mask <= gap_px
    closed = square_filter(dil, gap_px, erode=True).view(np.uint8)
    del dil
    healthy = np.empty(block.shape, dtype=np.uint8)
    _healthy(block, mask, healthy)
    d_healthy = _chebyshev(healthy, cap)
    del healthy
    _classify(block, mask, d_mask, d_healthy, closed, gap_px, halo, observed, filled,
              bridged, unfilled)


def _active_rows(bl: BandLabels) -> np.ndarray:
    return np.ones(bl.labels.shape[0], dtype=np.uint8) if bl.rows is None else bl.rows


def _hole_neighbours(bl: BandLabels) -> np.ndarray:
    """(k, 2) unique (hole, component) pairs: a candidate hole pixel 4-next to a footprint pixel
    of the component, inside the band."""
    rows = _active_rows(bl)
    count = _hole_pairs(bl.holes, bl.labels, bl.observed, bl.filled, bl.hole_bad, rows,
                        np.empty(0, dtype=np.int64), bl.n + 1)
    codes = np.empty(count, dtype=np.int64)
    _hole_pairs(bl.holes, bl.labels, bl.observed, bl.filled, bl.hole_bad, rows, codes, bl.n + 1)
    u = np.unique(codes)
    big = np.int64(bl.n + 1)
    return np.stack([u // big, u % big], axis=1)


@ngjit
def _threshold(block, sign, min_depth, out):  # pragma: no cover - compiled
    """out = 1 where the finite difference times sign is >= min_depth."""
    h, w = block.shape
    for r in range(h):
        for c in range(w):
            v = block[r, c]
            out[r, c] = 1 if (np.isfinite(v) and v * sign >= min_depth) else 0


@ngjit
def _healthy(block, mask, out):  # pragma: no cover - compiled
    """out = 1 on observed pixels that are not past the depth."""
    h, w = block.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = np.uint8(np.isfinite(block[r, c])) & np.uint8(mask[r, c] == 0)


@ngjit
def _classify(block, mask, d_mask, d_healthy, closed, g, halo, observed, filled, bridged,
              unfilled):  # pragma: no cover - compiled
    """Core pixel classes: M; NaN & (closing | nearer); M | (NaN & dil); the other NaN. With
    dil = dist_M <= g and nearer = dist_M <= g & dist_M < dist_H <= 2 g."""
    h, w = observed.shape
    g2 = 2 * g
    for r in range(h):
        b = block[r, halo:halo + w]
        m = mask[r, halo:halo + w]
        dm = d_mask[r, halo:halo + w]
        dh = d_healthy[r, halo:halo + w]
        cl = closed[r, halo:halo + w]
        ob = observed[r]
        fi = filled[r]
        br = bridged[r]
        un = unfilled[r]
        for c in range(w):
            nan = not np.isfinite(b[c])
            near_m = dm[c] <= g
            nearer = near_m & (dm[c] < dh[c]) & (dh[c] <= g2)
            fill = nan & ((cl[c] != 0) | nearer)
            mm = m[c] != 0
            ob[c] = mm
            fi[c] = fill
            br[c] = mm | (nan & near_m)
            un[c] = nan & (not fill)


@ngjit
def _classify_no_gap(block, mask, halo, observed, filled, bridged,
                     unfilled):  # pragma: no cover - compiled
    """The classes for gap 0: no filling or bridging."""
    h, w = observed.shape
    for r in range(h):
        for c in range(w):
            mm = mask[r, c + halo] != 0
            observed[r, c] = mm
            filled[r, c] = False
            bridged[r, c] = mm
            unfilled[r, c] = not np.isfinite(block[r, c + halo])


@ngjit
def _chebyshev_rows(src, cap, out):  # pragma: no cover - compiled
    """out[r, c] = min(cap, distance along row r to the nearest nonzero src pixel): two sweeps
    (faster here than any branch-free or windowed form measured)."""
    h, w = src.shape
    top = out.dtype.type(cap)
    for r in range(h):
        s = src[r]
        o = out[r]
        d = top
        for c in range(w):
            if s[c]:
                d = 0
            elif d < top:
                d += 1
            o[c] = d
        d = top
        for c in range(w - 1, -1, -1):
            if s[c]:
                d = 0
            elif d < top:
                d += 1
            if d < o[c]:
                o[c] = d


@ngjit
def _chebyshev_cols(hd, cap, out):  # pragma: no cover - compiled
    """out[r, c] = min over |j| < cap of max(|j|, hd[r + j, c]) (rows inside the array)."""
    h, w = hd.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = hd[r, c]
    for j in range(1, cap):
        jj = out.dtype.type(j)
        for r in range(h):
            o = out[r]
            if r - j >= 0:
                a = hd[r - j]
                for c in range(w):
                    o[c] = min(o[c], max(a[c], jj))
            if r + j < h:
                b = hd[r + j]
                for c in range(w):
                    o[c] = min(o[c], max(b[c], jj))


def _chebyshev(src: np.ndarray, cap: int) -> np.ndarray:
    """Capped chessboard distance to the nonzero pixels of a 2-D uint8 array (uint8 output when
    ``cap`` fits it, else uint16). Separable: the distance along each row, then the minimum over
    the rows within ``cap`` of max(row offset, that distance), which is exactly
    min over sources of max(|dr|, |dc|)."""
    dtype = np.uint8 if cap <= 254 else np.uint16
    along = np.empty(src.shape, dtype=dtype)
    _chebyshev_rows(src, cap, along)
    out = np.empty(src.shape, dtype=dtype)
    _chebyshev_cols(along, cap, out)
    return out


def chessboard_distance(mask: np.ndarray, cap: int) -> np.ndarray:
    """Chessboard (max(|dr|, |dc|)) distance of every pixel to the nearest True pixel, capped.

    Parameters
    ----------
    mask : ndarray
        2-D bool array (the sources).
    cap : int
        Distances above ``cap`` (pixels, 1..65534) are returned as ``cap``; so is every pixel
        when there is no source.

    Returns
    -------
    ndarray
        uint16 array of the same shape (pixels; the array's edges are not crossed).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    if not 1 <= cap <= 65534:
        raise ValueError(f"cap must be in 1..65534, got {cap}")
    return _chebyshev(np.ascontiguousarray(mask).view(np.uint8), int(cap)).astype(np.uint16)


# Holes. Most unobserved pixels of a sparse map form tiny NaN components next to observed
# healthy pixels: bad holes, which never count. A good hole's pixels all lie in C, the
# *candidates*: unobserved unfilled pixels whose runs of such pixels along their column end
# above and below at footprint pixels (not at a healthy pixel, not at the top or bottom row), and
# along their row at footprint pixels or at the band's border columns, past which the halo pixel
# is not healthy. (From a good hole's pixel, walking any way through the hole ends at one of its
# neighbours, which are all footprint.) So only C is labelled: a component of C next to an
# unfilled pixel outside C belongs to a component that is not all in C, a bad one; the others
# are exactly the good holes and the bad holes that lie in C. The unfilled pixels outside C on
# the border columns, which the merge needs to join holes across band borders, all get one more
# label, bad: joining a neighbour's hole to it marks that hole bad, as joining it to its own
# bad component would.


@ngjit
def _hole_candidates(unfilled, foot, edge_ok, need, cand):  # pragma: no cover - compiled
    """cand = the candidate pixels C (see above; uint8 0/1 inputs: unfilled, footprint, and per
    row whether the halo pixel past each border column is not healthy); returns how many.

    ``need[r]`` is 0 on rows with no footprint pixel that are not unfilled from border to
    border: a candidate's row runs end at footprint pixels or at the borders, so such a row
    has none, and only the column states pass through it."""
    h, w = unfilled.shape
    one = np.uint8(1)
    # down the rows: the run above ends at a footprint pixel (state of the pixel above), ...
    state = np.zeros(w, dtype=np.uint8)
    for r in range(h):
        u = unfilled[r]
        o = cand[r]
        if r > 0:
            up = unfilled[r - 1]
            fp = foot[r - 1]
            for c in range(w):
                state[c] = (up[c] & state[c]) | ((one - up[c]) & fp[c])
        if need[r] == 0:
            o[:] = 0
            continue
        for c in range(w):
            o[c] = u[c] & state[c]
        # ... along the row: the run on the left ends at a footprint pixel or the border
        ok = edge_ok[r, 0]
        for c in range(1, w):
            ok = (u[c - 1] & ok) | ((one - u[c - 1]) & foot[r, c - 1])
            o[c] &= ok
        o[0] &= edge_ok[r, 0]
    # up the rows: the run below; right to left: the run on the right
    state[:] = 0
    n = 0
    for r in range(h - 1, -1, -1):
        o = cand[r]
        u = unfilled[r]
        if r < h - 1:
            dn = unfilled[r + 1]
            fd = foot[r + 1]
            for c in range(w):
                state[c] = (dn[c] & state[c]) | ((one - dn[c]) & fd[c])
        if need[r] == 0:
            continue
        for c in range(w):
            o[c] &= state[c]
        ok = edge_ok[r, 1]
        o[w - 1] &= ok
        for c in range(w - 2, -1, -1):
            ok = (u[c + 1] & ok) | ((one - u[c + 1]) & foot[r, c + 1])
            o[c] &= ok
        for c in range(w):
            n += o[c]
    return n


@ngjit
def _label_holes(unfilled, cand, count, holes, bad):  # pragma: no cover - compiled
    """Label the components of C 1..k (4-connected, numbered in raster order of their first
    pixel), bad[k] when next to an unfilled pixel outside C; label k + 1 (bad) on the unfilled
    pixels outside C in the border columns, if any. Returns the number of labels."""
    h, w = unfilled.shape
    stack = np.empty(max(count, 1), dtype=np.int64)
    k = 0
    if count > 0:
        for r0 in range(h):
            for c0 in range(w):
                if cand[r0, c0] == 0 or holes[r0, c0] != 0:
                    continue
                k += 1
                bad[k] = False
                holes[r0, c0] = k
                top = 0
                stack[top] = r0 * w + c0
                top += 1
                while top > 0:
                    top -= 1
                    r = stack[top] // w
                    c = stack[top] % w
                    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                        rr = r + dr
                        cc = c + dc
                        if rr < 0 or rr >= h or cc < 0 or cc >= w or not unfilled[rr, cc]:
                            continue
                        if cand[rr, cc] == 0:
                            bad[k] = True
                        elif holes[rr, cc] == 0:
                            holes[rr, cc] = k
                            stack[top] = rr * w + cc
                            top += 1
    outside = k + 1
    used = False
    for r in range(h):
        for c in (0, w - 1):
            if unfilled[r, c] and cand[r, c] == 0:
                holes[r, c] = outside
                used = True
    if used:
        bad[outside] = True
        return outside
    return k


@ngjit
def _hole_pairs(holes, labels, observed, filled, bad, active, out,
                big):  # pragma: no cover - compiled
    """Codes hole * big + label of candidate-hole pixels 4-next to footprint pixels (inside the
    band), on the ``active`` rows only; returns how many (writes them when ``out`` is large
    enough)."""
    h, w = holes.shape
    n = 0
    for r in range(h):
        if active[r] == 0:
            continue
        for c in range(w):
            k = holes[r, c]
            if k == 0 or bad[k]:
                continue
            for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if 0 <= rr < h and 0 <= cc < w and (observed[rr, cc] or filled[rr, cc]):
                    if n < out.size:
                        out[n] = np.int64(k) * big + labels[rr, cc]
                    n += 1
    return n


@ngjit
def _select_pixels(labels, observed, filled, holes, target, active, r0, r1, rows, cols,
                   lab):  # pragma: no cover - compiled
    """Footprint pixels (and owned hole pixels) of the ``active`` rows of [r0, r1): row,
    column and accumulator label; returns how many (writes them when the outputs are large
    enough)."""
    w = labels.shape[1]
    n = 0
    for r in range(r0, r1):
        if active[r] == 0:
            continue
        for c in range(w):
            k = labels[r, c]
            if k > 0 and (observed[r, c] or filled[r, c]):
                t = np.int64(k)
            else:
                t = target[holes[r, c]]
            if t > 0:
                if n < rows.size:
                    rows[n] = r
                    cols[n] = c
                    lab[n] = t
                n += 1
    return n


# ----------------------------------------------------------------------------- accumulation
@ngjit
def _add_exact(sums, lab, slot, term):  # pragma: no cover - compiled
    """sums[lab, slot] (hi, lo words) += term, exactly (lo kept in [0, 2^32))."""
    lo = sums[lab, slot, 1] + term
    sums[lab, slot, 0] += lo >> 32
    sums[lab, slot, 1] = lo & 0xFFFFFFFF


@ngjit
def _accumulate(label, row, col, observed, depth_abs, area, theta, scale, sums, ints,
                dmax):  # pragma: no cover - compiled
    for i in range(label.size):
        lab = label[i]
        a = area[i]
        aq = np.int64(np.rint(a * scale))
        r = np.int64(row[i])
        c = np.int64(col[i])
        if observed[i]:
            _add_exact(sums, lab, 0, aq)
            _add_exact(sums, lab, 2, np.int64(np.rint(depth_abs[i] * a * scale)))
            ints[lab, 0] += 1
            if depth_abs[i] > dmax[lab]:
                dmax[lab] = depth_abs[i]
        else:
            _add_exact(sums, lab, 1, aq)
            ints[lab, 1] += 1
        _add_exact(sums, lab, 3, aq * r)
        _add_exact(sums, lab, 4, aq * c)
        _add_exact(sums, lab, 5, np.int64(np.rint(a * np.cos(theta[i]) * scale)))
        _add_exact(sums, lab, 6, np.int64(np.rint(a * np.sin(theta[i]) * scale)))
        if r < ints[lab, 2]:
            ints[lab, 2] = r
        if r > ints[lab, 3]:
            ints[lab, 3] = r
        if c < ints[lab, 4]:
            ints[lab, 4] = c
        if c > ints[lab, 5]:
            ints[lab, 5] = c


def _new_accumulators(n_labels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sums = np.zeros((n_labels + 1, N_SUMS, 2), dtype=np.int64)
    ints = np.zeros((n_labels + 1, N_INTS), dtype=np.int64)
    ints[:, _R_MIN] = _NONE
    ints[:, _C_MIN] = _NONE
    ints[:, _R_MAX] = -1
    ints[:, _C_MAX] = -1
    dmax = np.zeros(n_labels + 1, dtype=np.float64)
    return sums, ints, dmax


def accumulate_pixels(label: np.ndarray, row: np.ndarray, col: np.ndarray,
                      observed: np.ndarray, depth_abs_m: np.ndarray, area_m2: np.ndarray,
                      theta_rad: np.ndarray, accumulators: tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]) -> None:
    """Add footprint pixels to per-label exact sums, in place.

    Parameters
    ----------
    label : int array
        Label (1..n) of each pixel.
    row, col : int arrays
        Row and band-local column of each pixel (>= 0).
    observed : bool array
        True for a mask pixel, False for a filled hole.
    depth_abs_m : float array
        |d| (metres; ignored for holes).
    area_m2 : float array
        Pixel area on the reference surface (m^2, finite, >= 0).
    theta_rad : float array
        Pixel-centre theta (radians).
    accumulators : (sums, ints, dmax)
        ``sums`` (n + 1, 7, 2) int64 exact sums (hi, lo words) of a_q, a_q (holes), v_q,
        a_q row, a_q col, round(a cos theta), round(a sin theta), all in units of 2^-48;
        ``ints`` (n + 1, 6) int64: observed count, hole count, row min/max, column min/max;
        ``dmax`` (n + 1,) float64 max |d|. Made by ``_new_accumulators``.

    Raises
    ------
    ValueError
        When arrays disagree in length, an area is negative or not finite, or a pixel's
        fixed-point term could overflow (a pixel over ~16 m^2 per thousand rows).
    """
    sums, ints, dmax = accumulators
    n = np.asarray(label).size
    arrays = [np.asarray(a) for a in (row, col, observed, depth_abs_m, area_m2, theta_rad)]
    if any(a.size != n for a in arrays):
        raise ValueError("accumulate_pixels: arrays of different lengths")
    if n == 0:
        return
    area = np.ascontiguousarray(arrays[4], dtype=np.float64)
    if not np.all(np.isfinite(area)) or np.any(area < 0):
        raise ValueError("pixel areas must be finite and >= 0 (is the reference surface valid "
                         "over the map?)")
    r = np.ascontiguousarray(arrays[0], dtype=np.int64)
    c = np.ascontiguousarray(arrays[1], dtype=np.int64)
    reach = float(area.max()) * SCALE * max(float(r.max()) + 1.0, float(c.max()) + 1.0)
    depth = np.ascontiguousarray(arrays[3], dtype=np.float64)
    reach = max(reach, float(area.max()) * SCALE * max(1.0, float(np.max(depth))))
    if reach >= _MAX_TERM:
        raise ValueError("pixel area too large for the exact region sums")
    lab = np.ascontiguousarray(label, dtype=np.int64)
    if lab.min() < 1 or lab.max() >= ints.shape[0]:
        raise ValueError("labels outside 1..n")
    _accumulate(lab, r, c, np.ascontiguousarray(arrays[2], dtype=np.bool_), depth, area,
                np.ascontiguousarray(arrays[5], dtype=np.float64), SCALE, sums, ints, dmax)


# ----------------------------------------------------------------------------- records
@dataclass(frozen=True, slots=True)
class Region:
    """One finished region (before numbering). See the module docstring for the definitions."""

    kind: str
    area_m2: float
    mean_depth_m: float
    max_depth_m: float
    volume_m3: float
    centroid_theta_rad: float
    centroid_z_m: float
    bbox: tuple[float, float, float, float]
    n_pixels: int
    n_filled: int

    def sort_key(self) -> tuple[Any, ...]:
        """Volume descending, then a total order on the rest (deterministic numbering)."""
        return (-self.volume_m3, -self.area_m2, self.kind, self.centroid_z_m,
                self.centroid_theta_rad, self.bbox)

    def to_dict(self, region_id: int) -> dict[str, Any]:
        """The JSON-compatible record stored in ``regions/<method>``."""
        return {
            "id": int(region_id), "kind": self.kind, "area_m2": self.area_m2,
            "mean_depth_m": self.mean_depth_m, "max_depth_m": self.max_depth_m,
            "volume_m3": self.volume_m3, "centroid_theta_rad": self.centroid_theta_rad,
            "centroid_z_m": self.centroid_z_m, "bbox": list(self.bbox),
            "n_pixels": self.n_pixels, "n_filled": self.n_filled,
        }


@dataclass(frozen=True, slots=True)
class Parts:
    """Exact sums of m partial components (regions or holes) of one band.

    ``sums`` (m, 7) object array of Python ints in units of 2^-48: observed area, filled area,
    observed volume, row moment, column moment (about the band's first column), cos and sin
    moments; ``ints`` (m, 6) int64: observed and filled pixel counts, then the footprint's row
    min / max and *map* column min / max (min = int64 max, max = -1 when the part has no footprint
    pixel); ``dmax`` (m,) float64 max |d| (metres).
    """

    sums: np.ndarray
    ints: np.ndarray
    dmax: np.ndarray

    @property
    def size(self) -> int:
        return int(self.ints.shape[0])


@dataclass(frozen=True, slots=True)
class BandPartials:
    """One band's result for one kind: finished regions and what touches its border columns.

    ``parts`` are the components of ``B`` touching the band's first or last column; ``left`` /
    ``right`` (n_z,) int32 give, per row, 1 + the index of the part at the band's first / last
    column (0 = none). ``holes`` are the hole components (see the module docstring) touching a
    border column, with ``hole_bad`` (True: not a hole of a single region, from what the band
    sees), ``hole_adj`` (k, 2) int64 pairs (hole index, part index) of 4-neighbours inside the
    band, ``hole_left`` / ``hole_right`` as ``left`` / ``right``, and ``foot_left`` /
    ``foot_right`` as ``left`` / ``right`` but only where the pixel is in the footprint (a hole's
    neighbour across a border counts only then).
    """

    kind: str
    col0: int
    col1: int
    regions: tuple[Region, ...]
    parts: Parts
    left: np.ndarray
    right: np.ndarray
    holes: Parts
    hole_bad: np.ndarray
    hole_adj: np.ndarray
    hole_left: np.ndarray
    hole_right: np.ndarray
    foot_left: np.ndarray
    foot_right: np.ndarray


def _exact(sums: np.ndarray) -> np.ndarray:
    """Python-int totals (object array) of (hi, lo) word pairs."""
    hi = sums[..., 0].astype(object)
    lo = sums[..., 1].astype(object)
    return hi * (1 << _SHIFT) + lo


def _finish(kind: str, s: Sequence[int], n_obs: int, n_fill: int, r_min: int, r_max: int,
            c_min: int, c_max: int, dmax: float, ring: bool, grid: RegionGrid,
            rule: RegionRule) -> Region | None:
    """A region from exact sums (column moment and extent unrolled, c_min in [0, n_theta))."""
    a_obs, a_fill, v_obs, s_row, s_col, s_cos, s_sin = (int(v) for v in s)
    if n_obs <= 0 or a_obs <= 0:
        return None
    a_all = a_obs + a_fill
    area = a_all / (1 << 48)
    if area < rule.min_area_m2:
        return None
    two_pi = 2.0 * math.pi
    n = grid.n_theta
    if ring or c_max - c_min + 1 >= n:
        theta_lo, theta_hi = 0.0, two_pi
        if ring:
            centroid_theta = math.atan2(float(s_sin), float(s_cos)) % two_pi
        else:
            centroid_theta = ((s_col / a_all + 0.5) * grid.pixel_theta_rad) % two_pi
    else:
        theta_lo = c_min * grid.pixel_theta_rad
        end = c_max + 1
        theta_hi = (end - n if end > n else end) * grid.pixel_theta_rad
        centroid_theta = (s_col / a_all + 0.5) * grid.pixel_theta_rad
        if centroid_theta >= two_pi:
            centroid_theta -= two_pi
    centroid_z = grid.z_min_m + (s_row / a_all + 0.5) * grid.pixel_z_m
    bbox = (float(theta_lo), grid.z_min_m + r_min * grid.pixel_z_m, float(theta_hi),
            grid.z_min_m + (r_max + 1) * grid.pixel_z_m)
    return Region(
        kind=kind,
        area_m2=float(area),
        mean_depth_m=float(v_obs / a_obs),
        max_depth_m=float(dmax),
        volume_m3=float((v_obs * a_all) / (a_obs << 48)),
        centroid_theta_rad=float(centroid_theta),
        centroid_z_m=float(centroid_z),
        bbox=tuple(float(v) for v in bbox),  # type: ignore[arg-type]
        n_pixels=int(n_obs),
        n_filled=int(n_fill),
    )


# ----------------------------------------------------------------------------- one band
def _parts(acc: tuple[np.ndarray, np.ndarray, np.ndarray], rows: np.ndarray,
           col0: int) -> Parts:
    """The accumulator rows ``rows`` as Parts (Python-int sums, map column extents)."""
    sums, ints, dmax = acc
    ints = ints[rows].copy()
    has = ints[:, _C_MIN] != _NONE
    ints[has, _C_MIN] += col0
    ints[has, _C_MAX] += col0
    return Parts(_exact(sums[rows]).reshape(len(rows), N_SUMS), ints, dmax[rows].copy())


def band_partials(block: np.ndarray, *, col0: int, grid: RegionGrid, rule: RegionRule,
                  kind: str, evaluate: Evaluate, row_block: int = 1024) -> BandPartials:
    """Label one band for one kind and reduce it to finished regions plus border partials.

    Parameters
    ----------
    block : ndarray
        (n_z, width + 2 rule.halo) differences (metres, NaN = not observed) of map columns
        ``halo_columns(col0, col0 + width, rule.halo, grid.n_theta)``.
    col0 : int
        The band's first map column.
    grid : RegionGrid
        The level-0 map grid.
    rule : RegionRule
        Depth threshold, gap and minimum area.
    kind : str
        ``"wearing"`` or ``"scaffolding"``.
    evaluate : callable
        ``evaluate(theta_rad, z_m) -> (R, dR/dtheta, dR/dz)`` of the reference surface
        (``ReferenceSurface.evaluate``), called on the footprint's pixel centres only.
    row_block : int
        Rows per accumulation step (bounds the temporary pixel lists).

    Returns
    -------
    BandPartials
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    block = np.asarray(block)
    if block.ndim != 2 or block.shape[0] != grid.n_z:
        raise ValueError(f"block shape {block.shape} does not have the map's {grid.n_z} rows")
    halo = rule.halo
    width = block.shape[1] - 2 * halo
    if width < 1 or col0 < 0 or col0 + width > grid.n_theta:
        raise ValueError(f"band [{col0}, {col0 + width}) is not inside the map's "
                         f"{grid.n_theta} columns")
    bl = label_band(block, halo=halo, sign=KINDS[kind], min_depth_m=rule.min_depth_m,
                    gap_px=rule.gap_px)
    n = bl.n
    open_ids = np.union1d(bl.labels[:, 0], bl.labels[:, -1])
    open_ids = open_ids[open_ids > 0]
    is_open = np.zeros(n + 1, dtype=bool)
    is_open[open_ids] = True
    part_index = np.zeros(n + 1, dtype=np.int32)
    part_index[open_ids] = np.arange(1, open_ids.size + 1, dtype=np.int32)

    # holes: a closed one (off the border columns) is decided here; open ones go to the merge
    hole_bad = bl.hole_bad.copy()
    open_h = np.union1d(bl.holes[:, 0], bl.holes[:, -1])
    open_h = open_h[open_h > 0]
    h_open = np.zeros(bl.n_holes + 1, dtype=bool)
    h_open[open_h] = True
    pairs = _hole_neighbours(bl)
    ph, pl = pairs[:, 0], pairs[:, 1]
    hole_bad[ph[h_open[ph] & ~is_open[pl]]] = True   # an open hole next to a closed component
    n_adj = np.bincount(ph, minlength=bl.n_holes + 1)
    target = np.zeros(bl.n_holes + 1, dtype=np.int64)
    single = ~h_open[ph] & (n_adj[ph] == 1) & ~hole_bad[ph]
    target[ph[single]] = pl[single]
    keep_open = open_h[~hole_bad[open_h]]
    target[keep_open] = n + 1 + np.searchsorted(open_h, keep_open)
    adj_sel = h_open[ph] & ~hole_bad[ph]
    hole_adj = np.stack([np.searchsorted(open_h, ph[adj_sel]),
                         part_index[pl[adj_sel]].astype(np.int64) - 1], axis=1)

    acc = _new_accumulators(n + open_h.size)
    empty = np.empty(0, dtype=np.int64)
    active = _active_rows(bl)
    for r0 in range(0, grid.n_z, row_block):
        r1 = min(r0 + row_block, grid.n_z)
        if not active[r0:r1].any():
            continue
        k = _select_pixels(bl.labels, bl.observed, bl.filled, bl.holes, target, active, r0, r1,
                           empty, empty, empty)
        if k == 0:
            continue
        rows = np.empty(k, dtype=np.int64)
        cc = np.empty(k, dtype=np.int64)
        to = np.empty(k, dtype=np.int64)
        _select_pixels(bl.labels, bl.observed, bl.filled, bl.holes, target, active, r0, r1, rows,
                       cc, to)
        theta = (cc + (col0 + 0.5)) * grid.pixel_theta_rad
        z = grid.z_min_m + (rows + 0.5) * grid.pixel_z_m
        radius, d_theta, d_z = evaluate(theta, z)
        area = pixel_area_m2(radius, d_theta, d_z, grid.pixel_theta_rad, grid.pixel_z_m)
        depth = np.abs(block[rows, cc + halo].astype(np.float64))
        accumulate_pixels(to, rows, cc, bl.observed[rows, cc], depth, area, theta, acc)
    sums_w, ints, dmax = acc

    # finished here: components touching neither border column (they cannot join anything);
    # screened in float first (loose by far more than rounding), decided exactly by _finish
    approx = (sums_w[:n + 1, _A_OBS, 0] + sums_w[:n + 1, _A_FILL, 0]).astype(np.float64)
    approx = approx * 2.0**_SHIFT + (sums_w[:n + 1, _A_OBS, 1]
                                     + sums_w[:n + 1, _A_FILL, 1]).astype(np.float64)
    big = approx * (1.0 + 1e-9) + 2.0 >= rule.min_area_m2 * SCALE
    candidates = np.nonzero(~is_open & (ints[:n + 1, _N_OBS] > 0) & big)[0]
    done = _parts(acc, candidates, col0)
    regions = []
    for k in range(done.size):
        s = list(done.sums[k])
        s[_S_COL] += col0 * (s[_A_OBS] + s[_A_FILL])   # moment about map column 0
        it = done.ints[k]
        reg = _finish(kind, s, int(it[_N_OBS]), int(it[_N_FILL]), int(it[_R_MIN]),
                      int(it[_R_MAX]), int(it[_C_MIN]), int(it[_C_MAX]),
                      float(done.dmax[k]), False, grid, rule)
        if reg is not None:
            regions.append(reg)
    hole_index = np.zeros(bl.n_holes + 1, dtype=np.int32)
    hole_index[open_h] = np.arange(1, open_h.size + 1, dtype=np.int32)
    return BandPartials(
        kind=kind, col0=int(col0), col1=int(col0 + width), regions=tuple(regions),
        parts=_parts(acc, open_ids, col0),
        left=part_index[bl.labels[:, 0]], right=part_index[bl.labels[:, -1]],
        holes=_parts(acc, n + 1 + np.arange(open_h.size), col0),
        hole_bad=hole_bad[open_h], hole_adj=hole_adj,
        hole_left=hole_index[bl.holes[:, 0]], hole_right=hole_index[bl.holes[:, -1]],
        foot_left=np.where(bl.observed[:, 0] | bl.filled[:, 0], part_index[bl.labels[:, 0]], 0),
        foot_right=np.where(bl.observed[:, -1] | bl.filled[:, -1],
                            part_index[bl.labels[:, -1]], 0),
    )


# ----------------------------------------------------------------------------- merge
class _OffsetUnionFind:
    """Union-find whose nodes carry a column offset relative to their root (unrolling theta)."""

    def __init__(self, n: int) -> None:
        self.parent = list(range(n))
        self.offset = [0] * n          # column offset of a node relative to its parent
        self.ring = [False] * n

    def find(self, x: int) -> tuple[int, int]:
        path = []
        while self.parent[x] != x:
            path.append(x)
            x = self.parent[x]
        root, total = x, 0
        for node in reversed(path):        # from just below the root downwards
            total += self.offset[node]
            self.offset[node] = total
            self.parent[node] = root
        return root, (self.offset[path[0]] if path else 0)

    def union(self, i: int, j: int, delta: int) -> None:
        """Join i and j with pos(j) = pos(i) + delta (columns)."""
        ri, oi = self.find(i)
        rj, oj = self.find(j)
        if ri == rj:
            if oj - oi != delta:
                self.ring[ri] = True
            return
        self.parent[rj] = ri
        self.offset[rj] = oi + delta - oj
        self.ring[ri] = self.ring[ri] or self.ring[rj]


def _border_pairs(right: np.ndarray, left: np.ndarray, *, diagonal: bool) -> np.ndarray:
    """(k, 2) unique 0-based pairs (i, j): entry i of ``right`` next to entry j of ``left``
    across a border (same row, and the rows above / below when ``diagonal``)."""
    pairs = []
    n = right.size
    for dr in ((-1, 0, 1) if diagonal else (0,)):
        a = right[max(0, -dr):n - max(0, dr)]
        b = left[max(0, dr):n - max(0, -dr)]
        both = (a > 0) & (b > 0)
        pairs.append(np.stack([a[both], b[both]], axis=1))
    allp = np.concatenate(pairs).astype(np.int64) - 1
    return np.unique(allp, axis=0) if allp.size else allp.reshape(0, 2)


class _Total:
    """Running exact totals of one region while its parts are gathered."""

    __slots__ = ("s", "n_obs", "n_fill", "r_min", "r_max", "c_min", "c_max", "dmax")

    def __init__(self) -> None:
        self.s = [0] * N_SUMS
        self.n_obs = self.n_fill = 0
        self.r_min, self.r_max, self.c_min, self.c_max = _NONE, -1, _NONE, -_NONE
        self.dmax = 0.0

    def add(self, parts: Parts, i: int, col0: int, off: int) -> None:
        """Add part i of a band starting at map column col0, unrolled by ``off`` columns."""
        row = parts.sums[i]
        it = parts.ints[i]
        for q in range(N_SUMS):
            self.s[q] += int(row[q])
        self.s[_S_COL] += (col0 + off) * (int(row[_A_OBS]) + int(row[_A_FILL]))
        self.n_obs += int(it[_N_OBS])
        self.n_fill += int(it[_N_FILL])
        if it[_N_OBS] + it[_N_FILL] > 0:
            self.r_min = min(self.r_min, int(it[_R_MIN]))
            self.r_max = max(self.r_max, int(it[_R_MAX]))
            self.c_min = min(self.c_min, int(it[_C_MIN]) + off)
            self.c_max = max(self.c_max, int(it[_C_MAX]) + off)
        self.dmax = max(self.dmax, float(parts.dmax[i]))


def merge_partials(bands: Sequence[BandPartials], grid: RegionGrid,
                   rule: RegionRule) -> list[Region]:
    """Join one kind's band partials across band borders (and theta = 0) into regions.

    Parameters
    ----------
    bands : sequence of BandPartials
        One kind's results of every band, in column order, covering ``[0, grid.n_theta)``.
    grid, rule
        As given to :func:`band_partials`.

    Returns
    -------
    list of Region
        The bands' finished regions and the merged ones (unordered: see
        :func:`number_regions`).
    """
    if not bands:
        return []
    kinds = {b.kind for b in bands}
    if len(kinds) != 1:
        raise ValueError(f"merge_partials got several kinds: {sorted(kinds)}")
    kind = kinds.pop()
    c = 0
    for b in bands:
        if b.col0 != c:
            raise ValueError(f"bands do not tile the map: a band starts at {b.col0}, not {c}")
        c = b.col1
    if c != grid.n_theta:
        raise ValueError(f"bands end at column {c}, the map has {grid.n_theta}")
    regions = [r for b in bands for r in b.regions]
    nb = len(bands)
    base = np.cumsum([0] + [b.parts.size for b in bands])
    hbase = np.cumsum([0] + [b.holes.size for b in bands])
    if base[-1] == 0:
        return regions
    uf = _OffsetUnionFind(int(base[-1]))
    hf = _OffsetUnionFind(int(hbase[-1]))
    # (hole, part, delta): pos(part) = pos(hole) + delta
    adjacency = [(int(hbase[k] + h), int(base[k] + p), 0)
                 for k, b in enumerate(bands) for h, p in b.hole_adj]
    for k in range(nb):
        nxt = (k + 1) % nb
        delta = grid.n_theta if nxt == 0 else 0
        a, b = bands[k], bands[nxt]
        for i, j in _border_pairs(a.right, b.left, diagonal=True):
            uf.union(int(base[k] + i), int(base[nxt] + j), delta)
        for i, j in _border_pairs(a.hole_right, b.hole_left, diagonal=False):
            hf.union(int(hbase[k] + i), int(hbase[nxt] + j), delta)
        adjacency += [(int(hbase[k] + i), int(base[nxt] + j), delta)
                      for i, j in _border_pairs(a.hole_right, b.foot_left, diagonal=False)]
        adjacency += [(int(hbase[nxt] + j), int(base[k] + i), -delta)
                      for i, j in _border_pairs(a.foot_right, b.hole_left, diagonal=False)]
    totals: dict[int, _Total] = {}
    for k, b in enumerate(bands):
        for i in range(b.parts.size):
            root, off = uf.find(int(base[k] + i))
            totals.setdefault(root, _Total()).add(b.parts, i, b.col0, off)
    # holes: valid when no member is bad and every neighbour is in one region
    hole_bad: dict[int, bool] = {}
    for k, b in enumerate(bands):
        for i in range(b.holes.size):
            root, _ = hf.find(int(hbase[k] + i))
            hole_bad[root] = hole_bad.get(root, False) or bool(b.hole_bad[i])
    owner: dict[int, tuple[int, int] | None] = {}
    for h, p, delta in adjacency:
        hroot, hoff = hf.find(h)
        proot, poff = uf.find(p)
        # pos(hole root) - pos(region root), from this neighbour pair
        rel = poff - delta - hoff
        if hroot not in owner:
            owner[hroot] = (proot, rel)
        elif owner[hroot] is not None and owner[hroot][0] != proot:  # type: ignore[index]
            owner[hroot] = None
    for k, b in enumerate(bands):
        for i in range(b.holes.size):
            hroot, hoff = hf.find(int(hbase[k] + i))
            got = owner.get(hroot)
            if got is None or hole_bad[hroot]:
                continue
            proot, rel = got
            totals[proot].add(b.holes, i, b.col0, hoff + rel)
    for root, t in totals.items():
        if t.n_obs == 0:
            continue
        shift = -(t.c_min // grid.n_theta) * grid.n_theta      # c_min into [0, n_theta)
        t.s[_S_COL] += shift * (t.s[_A_OBS] + t.s[_A_FILL])
        reg = _finish(kind, t.s, t.n_obs, t.n_fill, t.r_min, t.r_max, t.c_min + shift,
                      t.c_max + shift, t.dmax, uf.ring[root], grid, rule)
        if reg is not None:
            regions.append(reg)
    return regions


def number_regions(regions: Sequence[Region]) -> list[dict[str, Any]]:
    """Region records sorted by volume (largest first), numbered 1, 2, ..."""
    ordered = sorted(regions, key=Region.sort_key)
    return [r.to_dict(i + 1) for i, r in enumerate(ordered)]


# ----------------------------------------------------------------------------- in memory
def regions_of_map(diff: np.ndarray, grid: RegionGrid, rule: RegionRule, evaluate: Evaluate,
                   *, band_cols: int | None = None,
                   kinds: Sequence[str] = tuple(KINDS)) -> list[dict[str, Any]]:
    """The numbered regions of a whole map held in memory, labelled band by band.

    Parameters
    ----------
    diff : ndarray
        (n_z, n_theta) level-0 differences (metres, NaN = not observed).
    grid, rule, evaluate
        As for :func:`band_partials`.
    band_cols : int, optional
        Band width in columns (default: the whole map as one band). The result does not depend
        on it.
    kinds : sequence of str
        Which kinds to extract (default both).

    Returns
    -------
    list of dict
        :meth:`Region.to_dict` records, largest volume first, ids 1, 2, ...
    """
    diff = np.asarray(diff)
    if diff.shape != (grid.n_z, grid.n_theta):
        raise ValueError(f"map shape {diff.shape} is not the grid's {(grid.n_z, grid.n_theta)}")
    layout = band_layout(grid.n_theta, band_cols or grid.n_theta)
    found: list[Region] = []
    for kind in kinds:
        bands = [band_partials(diff[:, halo_columns(c0, c1, rule.halo, grid.n_theta)],
                               col0=c0, grid=grid, rule=rule, kind=kind, evaluate=evaluate)
                 for c0, c1 in layout]
        found += merge_partials(bands, grid, rule)
    return number_regions(found)

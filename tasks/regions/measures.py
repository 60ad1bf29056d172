"""Measures of regions: each pixel's contributions summed exactly (integers in units of 2^-48,
:func:`accumulate_pixels`), the records (:class:`Region`, :class:`Parts`,
:class:`BandPartials`), and one band's finished regions and border partials
(:func:`band_partials`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.regions.grid import KINDS, Evaluate, RegionGrid, RegionRule, pixel_area_m2
from furnace_wall.tasks.regions.labelling import _active_rows, _hole_neighbours, _select_pixels, label_band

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

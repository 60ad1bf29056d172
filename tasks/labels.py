"""A label image of the regions: each pixel of a region's filled footprint holds its id.

The regions stage finds the regions band by band and keeps only their numbers (area, depths,
box, ...), never a whole-map label image (docs/design.md, data flow: no process holds the whole
map). A label image of a band is made again from the map afterwards: the band is labelled with
``furnace_wall.tasks.regions``'s rule (``label_band``) on a *window* reaching ``reach`` columns
past it on each side, wide enough to hold every region that touches the band whole, and each
component of the window is given the id of the region with the same kind, observed pixel count
and pixel box. A component that touches the window's edge, or matches no region (one dropped as
too small), is left 0.

The footprint a label covers is the region's: its observed pixels past the depth, the
unobserved pixels of its gaps and rim, and its holes (unobserved pixels it encloses, not next
to an observed healthy pixel), so each id covers ``n_pixels + n_filled`` pixels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import ndimage

from furnace_wall.tasks.regions import KINDS, RegionGrid, RegionRule, label_band

__all__ = ["region_key", "region_labels", "region_reach"]

_FOUR = ndimage.generate_binary_structure(2, 1)


def region_key(record: Mapping[str, Any], grid: RegionGrid) -> tuple[str, int, int, int, int, int]:
    """(kind, observed pixels, first row, end row, first column, end column mod n_theta) of a
    region record, its box back in pixels."""
    t0, z0, t1, z1 = record["bbox"]
    r0 = round((z0 - grid.z_min_m) / grid.pixel_z_m)
    r1 = round((z1 - grid.z_min_m) / grid.pixel_z_m)
    c0 = round(t0 / grid.pixel_theta_rad) % grid.n_theta
    c1 = round(t1 / grid.pixel_theta_rad) % grid.n_theta
    return (str(record["kind"]), int(record["n_pixels"]), r0, r1, c0, c1)


def region_reach(records: Sequence[Mapping[str, Any]], grid: RegionGrid, rule: RegionRule) -> int:
    """Columns a band's window reaches past the band: the widest region, plus the rule's gap."""
    widest = 0
    for r in records:
        _k, _n, _r0, _r1, c0, c1 = region_key(r, grid)
        widest = max(widest, (c1 - c0) % grid.n_theta or grid.n_theta)
    return min(widest + 2 * rule.gap_px + 2, grid.n_theta)


def region_labels(block: np.ndarray, *, col0: int, reach: int, grid: RegionGrid,
                  rule: RegionRule, records: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """The region ids of a band's pixels.

    Parameters
    ----------
    block : ndarray
        (n_z, width + 2 (reach + rule.halo)) differences, metres (NaN = not observed): map
        columns ``col0 - reach - rule.halo`` to ``col0 + width + reach + rule.halo``, periodic
        in theta.
    col0 : int
        The band's first map column.
    reach : int
        Columns of the window past the band on each side (``region_reach``).
    grid : RegionGrid
    rule : RegionRule
        The rule the regions were found with.
    records : sequence of mapping
        The regions (``id``, ``kind``, ``n_pixels``, ``bbox``), as the regions stage stores them.

    Returns
    -------
    ndarray
        (n_z, width) int32 region ids, 0 outside every region.
    """
    block = np.asarray(block)
    halo = rule.halo
    width = block.shape[1] - 2 * (reach + halo)
    if width < 1:
        raise ValueError(f"a block of {block.shape[1]} columns has no band inside reach "
                         f"{reach} and halo {halo}")
    ids = {region_key(r, grid): int(r["id"]) for r in records}
    win0 = col0 - reach
    core = block[:, halo:block.shape[1] - halo]
    out = np.zeros((block.shape[0], width + 2 * reach), dtype=np.int32)
    for kind, sign in KINDS.items():
        bl = label_band(block, halo=halo, sign=sign, min_depth_m=rule.min_depth_m,
                        gap_px=rule.gap_px)
        foot_all = bl.observed | bl.filled
        for c, sl in enumerate(ndimage.find_objects(bl.labels), start=1):
            if sl is None:
                continue
            rows, cols = sl
            if cols.start == 0 or cols.stop == out.shape[1]:
                continue  # reaches the window's edge: not seen whole
            comp = bl.labels[sl] == c
            observed = comp & bl.observed[sl]
            foot = comp & foot_all[sl]
            if not foot.any():
                continue
            fr = np.flatnonzero(foot.any(axis=1))
            fc = np.flatnonzero(foot.any(axis=0))
            key = (kind, int(observed.sum()), rows.start + int(fr[0]), rows.start + int(fr[-1]) + 1,
                   (win0 + cols.start + int(fc[0])) % grid.n_theta,
                   (win0 + cols.start + int(fc[-1]) + 1) % grid.n_theta)
            rid = ids.get(key)
            if rid is None:
                continue
            region = foot | _holes(foot, core[sl], rows.start, grid.n_z)
            out[sl][region] = rid
    return out[:, reach:reach + width]


def _holes(foot: np.ndarray, values: np.ndarray, row0: int, n_z: int) -> np.ndarray:
    """The unobserved pixels ``foot`` encloses whose 4-connected set touches no observed
    pixel outside the footprint nor the map's top or bottom row."""
    inside = ndimage.binary_fill_holes(foot) & ~foot
    if not inside.any():
        return inside
    nan = inside & ~np.isfinite(values)
    lab, n = ndimage.label(nan, structure=_FOUR)
    if n == 0:
        return nan
    bad = np.zeros(n + 1, dtype=bool)
    other = inside & np.isfinite(values)  # observed, enclosed, not of the footprint
    grown = ndimage.binary_dilation(other, structure=_FOUR)
    bad[np.unique(lab[grown & nan])] = True
    if row0 == 0:
        bad[np.unique(lab[0])] = True
    if row0 + foot.shape[0] == n_z:
        bad[np.unique(lab[-1])] = True
    bad[0] = True
    return ~bad[lab] & nan


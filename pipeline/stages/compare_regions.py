"""Regions across two campaigns for ``furnace compare``: the stores' label images read (one
level, whole, in the driver: a few million pixels), the current one carried into the baseline's
frame by the compare's transform, matched and measured on the change map
(``furnace_wall.tasks.region_change``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from furnace_wall.storage import maps
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.change import ChangeGrid
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.region_change import (
    GROWTH_SIGN,
    MIN_SHARE,
    LabelGrid,
    bbox_pixels,
    footprint_stats,
    labelled_pixels,
    match_record,
    match_regions,
    overlaps,
    summary_counts,
    to_baseline,
)
from furnace_wall.tasks.surfaces import surface_class

#: the label level read is the finest whose image holds at most this many pixels
LABEL_PIXELS = 16_000_000


def region_records(store: FurnaceStore, method: str) -> list[dict[str, Any]] | None:
    try:
        g = store.root[f"regions/{method}"]
    except KeyError:
        return None
    return [dict(r) for r in g.attrs.get("regions", [])]


def read_label_level(store: FurnaceStore, method: str) -> tuple[np.ndarray, LabelGrid] | None:
    """The finest label level of at most ``LABEL_PIXELS`` pixels and its pixel centres; None
    without a label image."""
    try:
        levels = maps.map_levels(store, method)
        lg = store.root[f"maps/{method}/labels/{maps.LABELS}"]
    except (KeyError, ValueError, StoreError):
        return None
    base = levels[0]
    pick = next((lv for lv in levels if lv.n_z * lv.n_theta <= LABEL_PIXELS), levels[-1])
    try:
        arr = lg[f"{pick.level}/{maps.LABEL_ARRAY}"]
    except KeyError:
        return None
    grid = LabelGrid(pick.n_z, pick.n_theta, base.z_min_m + 0.5 * base.pixel_z_m, pick.pixel_z_m,
                     0.5 * base.pixel_theta_rad, pick.pixel_theta_rad)
    return np.asarray(arr[...], dtype=np.int64), grid


def footprints(records: list[dict[str, Any]], labels: np.ndarray, grid: LabelGrid
                ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """(theta, z) of every region's pixels in its own frame (its box for a region the label
    image holds no ids of)."""
    ids, theta, z = labelled_pixels(labels, grid)
    order = np.argsort(ids, kind="stable")
    ids, theta, z = ids[order], theta[order], z[order]
    out = {}
    for r in records:
        rid = int(r["id"])
        a, b = np.searchsorted(ids, [rid, rid + 1])
        out[rid] = (theta[a:b], z[a:b]) if b > a else bbox_pixels(r, grid)
    return out


def region_changes(base: FurnaceStore, cur: FurnaceStore, method: str, transform: np.ndarray,
                   grid: ChangeGrid, change: np.ndarray, noise_var: np.ndarray,
                   registration: np.ndarray, cell_area: np.ndarray
                   ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The region-change rows of a pair and a summary (counts per status, settings), or no
    rows and the reason when a store has no regions or label image of ``method``."""
    records = {}
    labels = {}
    for what, store in (("baseline", base), ("current", cur)):
        recs = region_records(store, method)
        lab = read_label_level(store, method)
        if recs is None or lab is None:
            return [], {"skipped": f"the {what} store has no {method!r} regions or labels "
                        "(run its regions stage)"}
        records[what], labels[what] = recs, lab
    (lab_b, grid_b), (lab_c, grid_c) = labels["baseline"], labels["current"]
    frame_b = AxisFrame.from_dict(base.attrs["axis"])
    frame_c = AxisFrame.from_dict(cur.attrs["axis"])
    surface_c = surface_class(method).from_params(cur.read_reference(method))
    # pixels of the current grid per pixel of the baseline's (the same pixel size when the
    # jobs agree)
    ratio = (grid_c.dz_m * grid_c.dtheta_rad) / (grid_b.dz_m * grid_b.dtheta_rad)

    foot_b = footprints(records["baseline"], lab_b, grid_b)
    foot_c = {}
    for rid, (th, z) in footprints(records["current"], lab_c, grid_c).items():
        radius = surface_c.evaluate(th, z)[0] if th.size else np.zeros(0)
        foot_c[rid] = to_baseline(th, z, radius, frame_c, transform, frame_b)
    pix_b = {rid: int(th.size) for rid, (th, _z) in foot_b.items()}
    pix_c = {rid: th.size * ratio for rid, (th, _z) in foot_c.items()}
    cur_ids = np.concatenate([np.full(th.size, rid, dtype=np.int64)
                              for rid, (th, _z) in foot_c.items()] or [np.zeros(0, np.int64)])
    cur_th = np.concatenate([th for th, _z in foot_c.values()] or [np.zeros(0)])
    cur_z = np.concatenate([z for _th, z in foot_c.values()] or [np.zeros(0)])
    over = {k: v * ratio for k, v in
            overlaps(cur_ids, grid_b.lookup(lab_b, cur_th, cur_z)).items()}
    pairs = match_regions(records["baseline"], records["current"], over, pix_c, pix_b)

    by_b = {int(r["id"]): r for r in records["baseline"]}
    by_c = {int(r["id"]): r for r in records["current"]}
    rows = []
    for number, (b, c) in enumerate(pairs, start=1):
        rb, rc = by_b.get(b), by_c.get(c)
        cells = []
        if rb is not None:
            cells.append(grid.cell_index(*foot_b[b]))
        if rc is not None:
            cells.append(grid.cell_index(*foot_c[c]))
        kind = str((rc or rb or {}).get("kind", "wearing"))
        stats = footprint_stats(np.concatenate(cells), change, noise_var, registration,
                                cell_area, GROWTH_SIGN.get(kind, 1.0))
        if rc is not None:
            th, z = to_baseline(np.array([rc["centroid_theta_rad"]]), np.array([rc["centroid_z_m"]]),
                                surface_c.evaluate(np.array([rc["centroid_theta_rad"]]),
                                                   np.array([rc["centroid_z_m"]]))[0],
                                frame_c, transform, frame_b)
            centroid = (float(th[0]), float(z[0]))
        else:
            centroid = (float(rb["centroid_theta_rad"]), float(rb["centroid_z_m"]))
        share = math.nan
        if rb is not None and rc is not None:
            share = float(over.get((c, b), 0.0) / max(1.0, min(pix_c[c], pix_b[b])))
        rows.append(match_record(number, rb, rc, stats, centroid, share))
    summary = {"counts": summary_counts(rows), "method": method, "min_share": MIN_SHARE,
               "label_pixel_m": [grid_b.dz_m, grid_c.dz_m],
               "baseline_regions": len(records["baseline"]),
               "current_regions": len(records["current"])}
    return rows, summary


def cell_areas(surface: Any, grid: ChangeGrid) -> np.ndarray:
    """Each change cell's area on the reference (metres^2, flat): radius x dtheta x dz."""
    th, zz = np.meshgrid(grid.theta_centers(), grid.z_centers())
    radius = surface.evaluate(th.reshape(-1), zz.reshape(-1))[0]
    return np.asarray(radius) * grid.cell_theta_rad * grid.cell_z_m


#: points of each campaign a cell needs to count in a region's change
REGION_MIN_POINTS = 2


def region_cells(moments_b: np.ndarray, moments_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell the change and its noise variance for the regions' sums: every cell with
    ``REGION_MIN_POINTS`` points of each campaign (a region's mean pools many cells; the change
    map's cells need 4 of each, which the sparse upper wall of a small furnace seldom has). The
    variance is s_b^2 / n_b + s_c^2 / n_c with each campaign's median cell variance for s^2
    (a cell's own, of two or three points, is too rough to weigh by)."""
    from furnace_wall.tasks.change import mean_var

    out = []
    for m in (moments_b, moments_c):
        n = m[0]
        enough = n >= REGION_MIN_POINTS
        mean = np.where(enough, m[1] / np.maximum(n, 1.0), np.nan)
        _mean, var, _n = mean_var(m)
        s2 = float(np.nanmedian(var)) if np.any(np.isfinite(var)) else 0.0
        out.append((mean, np.where(enough, s2 / np.maximum(n, 1.0), np.nan)))
    (mb, ub), (mc, uc) = out
    return mc - mb, ub + uc


def counts_line(summary: Mapping[str, Any]) -> str:
    """'3 grown, 5 stable, 2 new, 1 repaired' (the statuses present)."""
    counts = summary.get("counts", {})
    parts = [f"{n} {s}" for s, n in counts.items() if n]
    return ", ".join(parts) or "none"


def _mm(v: Any) -> str:
    return "-" if v is None or not math.isfinite(float(v)) else f"{1000 * float(v):+.1f}"


def row_line(row: Mapping[str, Any]) -> str:
    """One row of the region-change table as a line of ``furnace compare``'s output: status,
    kind, ids (baseline -> current), centroid, area change, growth past its level of detection
    and the volume it made (litres)."""
    ids = f"{row['baseline_id'] or '-'}->{row['current_id'] or '-'}"
    area = row.get("area_change_m2")
    area_s = "-" if area is None or not math.isfinite(area) else f"{area:+.3f} m2"
    lod = row.get("growth_lod_m")
    lod_s = "" if lod is None or not math.isfinite(lod) else f" (lod {1000 * lod:.1f})"
    return (f"  {row['match']:>3} {row['status']:<10} {row['kind']:<11} {ids:<8} at "
            f"{math.degrees(row['centroid_theta_rad']):5.1f} deg {row['centroid_z_m']:6.2f} m"
            f"  area {area_s:<10} growth {_mm(row['growth_mean_m'])} mm{lod_s:<11} volume "
            f"{_mm(row['growth_volume_m3'])} l")

"""Regions across campaigns: each region of the current campaign matched to the baseline's, in
the baseline's map frame, and what happened to it.

The footprints are the label images of the two stores (``maps/<method>/labels/regions``, one
region id a pixel). The current campaign's labelled pixels are carried into the baseline's frame
(map coordinates -> the current world on its reference -> the transform ``compare`` found ->
the baseline's map coordinates) and looked up in the baseline's label image: the pixel counts
of every (current id, baseline id) pair are the overlaps. A current region is matched to the
baseline region of its kind it overlaps most, when that overlap holds at least ``MIN_SHARE`` of
the smaller of the two footprints; several current regions may share one baseline region (a
region that split), and a baseline region no current one matches is *repaired*, a current one
with no match *new*.

Whether a matched region *grew*, stayed *stable* or *shrank* is read from the change map over
the union of the two footprints, not from the two tables (each store measures its regions
against its own reference): growth = the mean change of the footprint's cells (stray cells
trimmed), signed so that + is deeper wear or thicker scaffolding, against the region's level of
detection: 1.96 times the mean's standard error (the larger of the cells' noise and their
spread) + the registration term (its median over the cells: the registration's error is shared
by neighbouring cells and does not average out). A footprint with no cell observed by both
campaigns is *unmeasured*.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks.align import apply
from furnace_wall.tasks.frame import AxisFrame

#: the least overlap, as a share of the smaller footprint, that makes two regions one
MIN_SHARE = 0.1
LOD_Z = 1.96
#: cells of a footprint farther than this many robust sigmas from its median change are strays
TRIM = 4.0
STATUSES = ("new", "grown", "stable", "shrunk", "repaired", "unmeasured")
#: + = growth for each kind (change is + away from the axis)
GROWTH_SIGN = {"wearing": 1.0, "scaffolding": -1.0}


@dataclass(frozen=True, slots=True)
class LabelGrid:
    """Pixel centres of a label image: row i at ``z0_m + i dz_m``, column j at
    ``theta0_rad + j dtheta_rad`` (periodic)."""

    n_z: int
    n_theta: int
    z0_m: float
    dz_m: float
    theta0_rad: float
    dtheta_rad: float

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(z of the rows, theta of the columns)."""
        return (self.z0_m + np.arange(self.n_z) * self.dz_m,
                self.theta0_rad + np.arange(self.n_theta) * self.dtheta_rad)

    def lookup(self, labels: np.ndarray, theta_rad: np.ndarray, z_m: np.ndarray) -> np.ndarray:
        """The id of the nearest pixel to each map point (0 outside the image)."""
        i = np.rint((np.asarray(z_m) - self.z0_m) / self.dz_m)
        j = np.rint((np.mod(theta_rad, 2 * math.pi) - self.theta0_rad) / self.dtheta_rad)
        ok = np.isfinite(i) & np.isfinite(j) & (i >= 0) & (i < self.n_z)
        ii = np.where(ok, i, 0).astype(np.int64)
        jj = np.mod(np.where(ok, j, 0), self.n_theta).astype(np.int64)
        return np.where(ok, labels[ii, jj], 0)


def labelled_pixels(labels: np.ndarray, grid: LabelGrid
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, theta_rad, z_m) of the labelled pixels of a label image."""
    rows, cols = np.nonzero(labels > 0)
    zc, tc = grid.centres()
    return labels[rows, cols].astype(np.int64), tc[cols], zc[rows]


def bbox_pixels(record: Mapping[str, Any], grid: LabelGrid) -> tuple[np.ndarray, np.ndarray]:
    """(theta_rad, z_m) of the label pixels inside a region's bounding box (for a region its
    label image left without ids); the box may cross theta = 0."""
    t0, z0, t1, z1 = (float(v) for v in record["bbox"])
    zc, tc = grid.centres()
    z = zc[(zc >= z0) & (zc <= z1)]
    width = np.mod(t1 - t0, 2 * math.pi)
    t = tc[np.mod(tc - t0, 2 * math.pi) <= width]
    tt, zz = np.meshgrid(t, z)
    return tt.reshape(-1), zz.reshape(-1)


def to_baseline(theta_rad: np.ndarray, z_m: np.ndarray, radius_m: np.ndarray,
                frame_current: AxisFrame, transform: np.ndarray, frame_baseline: AxisFrame
                ) -> tuple[np.ndarray, np.ndarray]:
    """Map points of the current campaign (on its wall, ``radius_m``) in the baseline's map
    coordinates: world of the current, moved by ``transform`` (x_b = R x_c + t)."""
    xyz = frame_current.to_world(theta_rad, z_m, radius_m).reshape(-1, 3)
    theta, z, _ = frame_baseline.to_cylindrical(apply(transform, xyz))
    return np.mod(theta, 2 * math.pi), z


def overlaps(current_ids: np.ndarray, baseline_ids: np.ndarray) -> dict[tuple[int, int], int]:
    """Pixel counts of every (current id, baseline id) pair with both > 0."""
    ok = (current_ids > 0) & (baseline_ids > 0)
    if not np.any(ok):
        return {}
    pairs, counts = np.unique(np.stack([current_ids[ok], baseline_ids[ok]]), axis=1,
                              return_counts=True)
    return {(int(c), int(b)): int(n) for (c, b), n in zip(pairs.T, counts, strict=True)}


def match_regions(baseline: Sequence[Mapping[str, Any]], current: Sequence[Mapping[str, Any]],
                  overlap: Mapping[tuple[int, int], int], pixels_current: Mapping[int, int],
                  pixels_baseline: Mapping[int, int], min_share: float = MIN_SHARE
                  ) -> list[tuple[int, int]]:
    """(baseline id, current id) pairs, 0 for none: every current region once (matched to the
    baseline region of its kind it overlaps most, or new), then every baseline region no
    current region matched (repaired).

    ``pixels_current`` and ``pixels_baseline`` are each region's footprint in pixels of the
    baseline's label grid (the current ones as carried there), the denominators of the share.
    """
    kind_b = {int(r["id"]): str(r["kind"]) for r in baseline}
    out = []
    used = set()
    for r in current:
        c = int(r["id"])
        best, best_n = 0, 0
        for (cc, b), n in overlap.items():
            if cc != c or kind_b.get(b) != str(r["kind"]):
                continue
            smaller = max(1, min(pixels_current.get(c, 0), pixels_baseline.get(b, 0)))
            if n >= min_share * smaller and (n > best_n or (n == best_n and b < best)):
                best, best_n = b, n
        out.append((best, c))
        if best:
            used.add(best)
    out += [(int(r["id"]), 0) for r in baseline if int(r["id"]) not in used]
    return out


def footprint_stats(cells: np.ndarray, change_m: np.ndarray, noise_var_m2: np.ndarray,
                    registration_m: np.ndarray, cell_area_m2: np.ndarray, sign: float
                    ) -> dict[str, float | int]:
    """The change over a footprint's change cells (flat indices), signed by ``sign`` (+ =
    growth): mean, largest, volume (sum of change x cell area, m^3) and the level of
    detection of the mean; NaN without an observed cell.

    Cells farther than ``TRIM`` robust sigmas from the footprint's median change are left out
    (a stray point of a pipe or the platform in a cell of two points). The mean's standard
    error is the larger of the cells' noise, sqrt(sum var) / n, and their spread, sd / sqrt(n)
    (what the noise model misses: relief sampled at other points, an as-built step); the
    level of detection is 1.96 times it plus the registration term's median over the cells.
    """
    cells = np.unique(np.asarray(cells, dtype=np.int64))
    cells = cells[cells >= 0]
    c = change_m[cells]
    ok = np.isfinite(c)
    if np.count_nonzero(ok) > 3:
        med = float(np.median(c[ok]))
        mad = 1.4826 * float(np.median(np.abs(c[ok] - med)))
        ok &= np.abs(c - med) <= TRIM * max(mad, math.sqrt(float(np.median(
            noise_var_m2[cells][ok]))))
    n = int(np.count_nonzero(ok))
    if n == 0:
        return {"cells": 0, "growth_mean_m": math.nan, "growth_max_m": math.nan,
                "growth_volume_m3": math.nan, "growth_lod_m": math.nan}
    g = sign * c[ok]
    se = math.sqrt(float(np.nansum(noise_var_m2[cells][ok]))) / n
    se = max(se, float(np.std(g, ddof=1)) / math.sqrt(n) if n > 1 else math.inf)
    lod = LOD_Z * se + float(np.median(np.broadcast_to(registration_m,
                                                        change_m.shape)[cells][ok]))
    return {"cells": n, "growth_mean_m": float(g.mean()), "growth_max_m": float(g.max()),
            "growth_volume_m3": float(np.sum(g * cell_area_m2[cells][ok])),
            "growth_lod_m": float(lod)}


def status_of(baseline_id: int, current_id: int, growth_mean_m: float, lod_m: float) -> str:
    """new, repaired, or (matched) grown / shrunk past the level of detection, stable within
    it, unmeasured when no cell of the footprint has points of both campaigns."""
    if not baseline_id:
        return "new"
    if not current_id:
        return "repaired"
    if not math.isfinite(growth_mean_m):
        return "unmeasured"
    if abs(growth_mean_m) <= lod_m:
        return "stable"
    return "grown" if growth_mean_m > 0 else "shrunk"


def _num(record: Mapping[str, Any] | None, key: str) -> float:
    if record is None or record.get(key) is None:
        return math.nan
    return float(record[key])


def match_record(number: int, baseline: Mapping[str, Any] | None,
                 current: Mapping[str, Any] | None, stats: Mapping[str, Any],
                 centroid: tuple[float, float], share: float) -> dict[str, Any]:
    """One row of the region-change table (``storage.tables.MATCH_COLUMNS``)."""
    b_id = int(baseline["id"]) if baseline else 0
    c_id = int(current["id"]) if current else 0
    kind = str((current or baseline or {}).get("kind", ""))
    row: dict[str, Any] = {
        "match": number, "status": status_of(b_id, c_id, float(stats["growth_mean_m"]),
                                             float(stats["growth_lod_m"])),
        "kind": kind, "baseline_id": b_id, "current_id": c_id,
        "centroid_theta_rad": centroid[0], "centroid_z_m": centroid[1], "overlap": share,
    }
    for key in ("area_m2", "max_depth_m", "mean_depth_m", "volume_m3"):
        vb, vc = _num(baseline, key), _num(current, key)
        # a side with no region has none of it: the change is all of the other side's
        d = (np.nan_to_num(vc) - np.nan_to_num(vb)) if (baseline or current) else math.nan
        stem = key[:-3] if key.endswith("_m2") or key.endswith("_m3") else key[:-2]
        unit = key[len(stem):]
        row[f"{stem}_baseline{unit}"] = vb
        row[f"{stem}_current{unit}"] = vc
        row[f"{stem}_change{unit}"] = float(d)
    row.update(stats)
    return row


def summary_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many rows of each status (every status, 0 when none)."""
    return {s: sum(1 for r in rows if r["status"] == s) for s in STATUSES}


def paint(grid: LabelGrid, theta_rad: np.ndarray, z_m: np.ndarray, ids: np.ndarray
          ) -> np.ndarray:
    """A label image on ``grid`` of map points carried there (each pixel the id of a point
    nearest its centre; later points win where two land on one pixel)."""
    img = np.zeros((grid.n_z, grid.n_theta), dtype=np.int64)
    i = np.rint((np.asarray(z_m) - grid.z0_m) / grid.dz_m)
    j = np.rint((np.mod(theta_rad, 2 * math.pi) - grid.theta0_rad) / grid.dtheta_rad)
    ok = np.isfinite(i) & np.isfinite(j) & (i >= 0) & (i < grid.n_z)
    img[i[ok].astype(np.int64), np.mod(j[ok], grid.n_theta).astype(np.int64)] = ids[ok]
    return img


@dataclass(frozen=True, slots=True)
class Epoch:
    """One campaign's regions in the baseline's frame: its records and every region's
    footprint (theta, z) there."""

    records: Sequence[Mapping[str, Any]]
    footprints: Mapping[int, tuple[np.ndarray, np.ndarray]]


def track_regions(epochs: Sequence[Epoch], grid: LabelGrid, min_share: float = MIN_SHARE
                  ) -> list[dict[int, int]]:
    """Per epoch, region id -> track number: a region continues the track of the region of
    the previous epoch it matches (``match_regions`` on the footprints, all in the baseline's
    frame on ``grid``); of several matching one, the one overlapping most continues it and the
    others start tracks of their own, as does every unmatched region. Tracks are numbered in
    order of appearance (epoch, then the epoch's table order)."""
    out: list[dict[int, int]] = []
    next_track = 1
    prev: Epoch | None = None
    prev_img = None
    for ep in epochs:
        tracks: dict[int, int] = {}
        img = paint(grid, *_stack(ep))
        if prev is None:
            pairs = [(0, int(r["id"])) for r in ep.records]
            over: dict[tuple[int, int], int] = {}
        else:
            # both painted on the baseline's grid: overlaps and footprints in its pixels
            over = overlaps(img.reshape(-1), prev_img.reshape(-1))
            pix_c = _pixel_counts(img)
            pix_b = _pixel_counts(prev_img)
            pairs = [p for p in match_regions(prev.records, ep.records, over, pix_c, pix_b,
                                              min_share) if p[1]]
        taken: dict[int, tuple[int, int]] = {}  # previous id -> (overlap, current id)
        for b, c in pairs:
            if b and (b not in taken or over[(c, b)] > taken[b][0]):
                taken[b] = (over[(c, b)], c)
        heirs = {c: b for b, (_n, c) in taken.items()}
        for _b, c in pairs:
            if c in heirs:
                tracks[c] = out[-1][heirs[c]]
            else:
                tracks[c] = next_track
                next_track += 1
        out.append(tracks)
        prev, prev_img = ep, img
    return out


def _pixel_counts(img: np.ndarray) -> dict[int, int]:
    ids, counts = np.unique(img[img > 0], return_counts=True)
    return {int(i): int(n) for i, n in zip(ids, counts, strict=True)}


def _stack_ids(ep: Epoch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids = [np.full(f[0].size, rid, dtype=np.int64) for rid, f in ep.footprints.items()]
    th = [f[0] for f in ep.footprints.values()]
    z = [f[1] for f in ep.footprints.values()]
    if not ids:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return np.concatenate(ids), np.concatenate(th), np.concatenate(z)


def _stack(ep: Epoch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, th, z = _stack_ids(ep)
    return th, z, ids

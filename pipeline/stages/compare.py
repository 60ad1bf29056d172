"""The compare stage: the change between two campaigns' stores of one furnace.

1. *align*: one task per point tile of the current store draws every n-th point (a bounded
   sample, about ``sample_points``); the driver moves it by the transform of the two axes
   (``furnace_wall.tasks.align.axis_transform``) and refines it on the baseline's reference
   surface (``robust_align``: the as-built distortion fixes the turn about the axis and the
   height; Tukey weights keep changed wall from pulling);
2. *cells*: one task per point tile of either store measures its points against the baseline's
   reference in the baseline's frame (the current points moved by the transform) and returns
   the per-cell moments of the change grid; the driver adds them in task order (the same sums
   on any number of workers);
3. the driver computes change, level of detection and significance (``tasks/change.py``, small:
   cells of centimetres) and writes ``changes/<pair>`` and its quicklook into a new store;
4. the driver matches the two campaigns' regions in the baseline's frame and measures what
   happened to each on the change map (``compare_regions``), the table ``regions/<pair>``.

The change store is written under a temporary name beside ``--out`` and moved there when
complete, so a failed compare leaves no half-written store and the old one stands.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.pipeline.runner import Runner
from furnace_wall.storage.changes import (
    check_out,
    path_exists,
    publish_store,
    write_change,
    write_region_changes,
)
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.maps import TILE, MapLevel
from furnace_wall.storage.quicklook import quicklook_png
from furnace_wall.storage.store import FurnaceStore, remove_store, store_exists
from furnace_wall.tasks.align import (
    Alignment,
    MeasuredSurface,
    apply,
    axis_transform,
    robust_align,
    stable_points,
    surface_normals,
)
from furnace_wall.tasks.change import (
    LOD_Z,
    ChangeGrid,
    cell_moments,
    change_from_moments,
    excess_spread,
    mean_var,
    years_between,
)
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts
from furnace_wall.tasks.pyramid import downsample2, pyramid_shapes
from furnace_wall.tasks.raster import cylindrical_finite
from furnace_wall.tasks.surfaces import surface_class

STAGE = "compare"
CELL_M = 0.05
SAMPLE_POINTS = 400_000
#: points farther than this from the baseline's reference are not wall (as the raster stage)
GATE_M = 0.3
QUICKLOOK_VMAX_M = 0.05
#: alignments on the cells that did not change (``stable_points``), after the first
STABLE_PASSES = 3
CLEAN_SPREAD = 2.5


@dataclass(frozen=True, slots=True)
class TileJob:
    k: int
    c0: int
    c1: int


def tile_jobs(store: FurnaceStore) -> list[TileJob]:
    """One job per Zarr chunk of grid columns of every scan."""
    jobs = []
    for k in range(store.points.count()):
        columns, _rows, chunk = store.points.shape(k)
        jobs += [TileJob(k, c0, min(c0 + chunk, columns)) for c0 in range(0, columns, chunk)]
    return jobs


def sample_tile(job: TileJob, store_url: str, stride: int) -> np.ndarray:
    """Every ``stride``-th finite point of a tile, (n, 3) float64 world metres."""
    store = FurnaceStore.open(store_url)
    offsets, origin = store.points.read_offsets(job.k, job.c0, job.c1)
    flat = offsets.reshape(-1, 3)
    flat = flat[np.isfinite(flat[:, 0])][::stride]
    return np.asarray(origin, dtype=np.float64) + flat.astype(np.float64)


def moments_tile(job: TileJob, store_url: str, transform: np.ndarray, axis: dict[str, Any],
                 method: str, params: dict[str, Any], grid: ChangeGrid) -> np.ndarray:
    """The change-grid moments of a tile's points moved by ``transform`` and measured against
    the reference ``params`` in the frame of ``axis``."""
    store = FurnaceStore.open(store_url)
    offsets, origin = store.points.read_offsets(job.k, job.c0, job.c1)
    flat = offsets.reshape(-1, 3)
    flat = flat[np.isfinite(flat[:, 0])]
    world = apply(transform, np.asarray(origin, dtype=np.float64) + flat.astype(np.float64))
    del flat, offsets
    theta, z, r = cylindrical_finite(AxisFrame.from_dict(axis), world)
    diff = surface_class(method).from_params(params).difference(theta, z, r)
    return cell_moments(grid.cell_index(theta, z), diff, grid.n_cells, GATE_M)


def _open_input(url: str, method: str | None, what: str) -> FurnaceStore:
    store = FurnaceStore.open(url)
    if not store.is_complete("fit"):
        raise StoreError(f"{url}: the {what} store has no fitted axis and references yet "
                         "(run `furnace run` on its job first)")
    if method is not None and method not in store.methods():
        raise StoreError(f"{url}: the {what} store has no {method!r} reference (it has: "
                         f"{', '.join(store.methods()) or 'none'}); choose one with --method")
    return store


def pair_name(baseline: FurnaceStore, current: FurnaceStore) -> str:
    """``<baseline job>--<current job>``, in characters safe for a path."""
    names = [str(s.attrs.get("job", {}).get("name", "furnace")) for s in (baseline, current)]
    return "--".join(re.sub(r"[^A-Za-z0-9._-]", "_", n) for n in names)


def _sum_in_order(pending: Any, n: int) -> np.ndarray:
    """Add the tasks' results in task order as they arrive (the same float sums on any
    cluster)."""
    total: np.ndarray | None = None
    waiting: dict[int, np.ndarray] = {}
    nxt = 0
    for i, part in pending.completed():
        waiting[i] = part
        while nxt in waiting:
            p = waiting.pop(nxt)
            total = p.copy() if total is None else total + p
            nxt += 1
    if nxt != n or total is None:
        raise StoreError("a store has no points to compare")
    return total


def _clean_mean(moments: np.ndarray) -> np.ndarray:
    """The baseline's mean distance per cell, NaN where the cell's spread passes
    ``CLEAN_SPREAD`` times the median spread (floor, platform or pipe points mixed in, which
    the other campaign sees from elsewhere: they biased the height by millimetres)."""
    mean, var, _n = mean_var(moments)
    spread = np.sqrt(var)
    return np.where(spread <= CLEAN_SPREAD * np.nanmedian(spread), mean, np.nan)


def _registration_sigma(alignment: Alignment, surface: Any, frame: AxisFrame,
                        grid: ChangeGrid) -> np.ndarray:
    """Per cell, the standard error along the normal of where the transform puts the wall."""
    th, zz = np.meshgrid(grid.theta_centers(), grid.z_centers())
    th, zz = th.reshape(-1), zz.reshape(-1)
    radius, _, _ = surface.evaluate(th, zz)
    e1, e2, d = frame.basis()
    p = np.asarray(frame.point)
    origin = p - (p[2] / d[2]) * d
    xyz = (origin + np.outer(radius * np.cos(th), e1) + np.outer(radius * np.sin(th), e2)
           + np.outer(zz, d))
    return alignment.normal_sigma(xyz, surface_normals(surface, frame, th, zz))


def _levels(level0: dict[str, np.ndarray], grid: ChangeGrid
            ) -> tuple[list[MapLevel], list[dict[str, np.ndarray]]]:
    shapes = pyramid_shapes((grid.n_z, grid.n_theta), TILE)
    levels = [MapLevel(i, h, w, grid.z_min_m, grid.cell_z_m * 2**i, grid.cell_theta_rad * 2**i)
              for i, (h, w) in enumerate(shapes)]
    out = [level0]
    for _ in shapes[1:]:
        prev = out[-1]
        nxt = {k: downsample2(v) for k, v in prev.items() if k != "significant"}
        nxt["significant"] = (np.abs(np.nan_to_num(nxt["change"]))
                              > np.nan_to_num(nxt["lod"], nan=np.inf)).astype(np.uint8)
        out.append(nxt)
    return levels, out


def run_compare(baseline_url: str, current_url: str, out_url: str, runner: Runner, *,
                method: str = "robust", cell_m: float = CELL_M,
                sample_points: int = SAMPLE_POINTS, registration_m: float | None = None,
                student: bool = True, force: bool = False) -> dict[str, Any]:
    """Align the current campaign to the baseline's frame and write the change store.

    Parameters
    ----------
    baseline_url, current_url : str
        Two furnace stores of one furnace (``fit`` complete; the baseline with the ``method``
        reference).
    out_url : str
        The change store to write.
    runner : Runner
        Where the tasks run.
    method : str
        The baseline's reference both campaigns are measured against.
    cell_m : float
        Side of a change cell, metres.
    sample_points : int
        About how many current points the alignment uses.
    registration_m : float, optional
        The registration's uncertainty along the normal (metres) in the level of detection;
        default 1.96 times the alignment's own standard error per cell.
    student : bool
        The level of detection's quantile from Student's t for each cell's degrees of freedom
        (else M3C2's 1.96, ``tasks/change.py``).
    force : bool
        Replace a furnace store at ``out_url``.

    Returns
    -------
    dict
        The stage's numbers (transform, residual, cells, significant share), as stored in the
        change store's ``change`` attribute.

    Raises
    ------
    StoreError
        A store that is missing, not fitted, lacks the reference, or an ``--out`` that is not
        a furnace store (or is one without ``force``).
    """
    if not cell_m > 0 or not cell_m < 1.0:
        raise StoreError(f"--cell {cell_m} m is not in (0, 1) metres")
    if registration_m is not None and registration_m < 0:
        raise StoreError(f"--registration {registration_m} m must be >= 0")
    paths = {str(baseline_url).rstrip("/"), str(current_url).rstrip("/")}
    if str(out_url).rstrip("/") in paths:
        raise StoreError(f"{out_url}: --out must not be one of the compared stores")
    base = _open_input(baseline_url, method, "baseline")
    cur = _open_input(current_url, None, "current")
    check_out(out_url, force=force)
    frame_b = AxisFrame.from_dict(base.attrs["axis"])
    frame_c = AxisFrame.from_dict(cur.attrs["axis"])
    params = base.read_reference(method)
    surface = surface_class(method).from_params(params)
    segments = segments_from_dicts(base.attrs["segments"])
    z_range = (segments[0].z_min, segments[-1].z_max)

    zs = np.linspace(z_range[0], z_range[1], 64)
    mean_r = float(np.mean(profile_radius(segments, zs)[0]))
    grid = ChangeGrid.plan(z_range[0], z_range[1], mean_r, cell_m)
    axis_b = base.attrs["axis"]
    jobs_b, jobs_c = tile_jobs(base), tile_jobs(cur)

    # the baseline's cells need no transform: they run while the current epoch is sampled
    pending_b = runner.submit("change", _moments_item, [(base.url, j, np.eye(4)) for j in jobs_b],
                              axis_b, method, params, grid)
    try:
        initial = axis_transform(frame_c, frame_b)
        n_points = int(cur.stages().get("ingest", {}).get("points", 0)) or sample_points
        stride = max(1, n_points // max(sample_points, 1))
        samples = runner.map("align", sample_tile, jobs_c, cur.url, stride)
        moments_b = _sum_in_order(pending_b, len(jobs_b))
    except BaseException:
        pending_b.cancel()
        raise
    xyz = apply(initial, np.concatenate([s for s in samples if s.size] or [np.zeros((0, 3))]))
    measured = MeasuredSurface(surface, _clean_mean(moments_b).reshape(grid.n_z, grid.n_theta),
                               grid.z_min_m, grid.cell_z_m, grid.cell_theta_rad)
    try:
        # the reference fixes tilt, offset and height; its distortion is too weak for the turn
        coarse = robust_align(xyz, surface, frame_b, z_range, free_turn=False)
        xyz = apply(coarse.transform, xyz)
        fine = robust_align(xyz, measured, frame_b, z_range)
        for _ in range(STABLE_PASSES):
            keep = stable_points(apply(fine.transform, xyz), measured, frame_b, grid,
                                 fine.sigma_m)
            fine = robust_align(xyz[keep], measured, frame_b, z_range)
    except ValueError as exc:
        raise StoreError(f"{current_url}: cannot align to {baseline_url}: {exc}") from None
    alignment = fine
    transform = fine.transform @ coarse.transform @ initial

    pending_c = runner.submit("change", _moments_item, [(cur.url, j, transform) for j in jobs_c],
                              axis_b, method, params, grid)
    moments_c = _sum_in_order(pending_c, len(jobs_c))

    # 3. change, level of detection, rate
    sigma = _registration_sigma(alignment, surface, frame_b, grid)
    excess = excess_spread(moments_b, moments_c)
    reg = (LOD_Z * np.maximum(sigma, excess) if registration_m is None
           else np.full(sigma.shape, float(registration_m)))
    change, lod, significant = change_from_moments(moments_b, moments_c, reg, student=student)
    shape = (grid.n_z, grid.n_theta)
    level0: dict[str, np.ndarray] = {"change": change.reshape(shape).astype(np.float32),
                                     "lod": lod.reshape(shape).astype(np.float32),
                                     "significant": significant.reshape(shape).astype(np.uint8)}
    dates = [s.attrs.get("job", {}).get("date") for s in (base, cur)]
    years = years_between(dates[0], dates[1]) if all(dates) else None
    if years is not None and years > 0:
        level0["rate"] = (change / years).reshape(shape).astype(np.float32)
    observed = np.isfinite(change)
    pair = pair_name(base, cur)

    # 4. regions across the two campaigns
    from furnace_wall.pipeline.stages.compare_regions import (
        cell_areas,
        region_cells,
        region_changes,
    )

    rows, regions_summary = region_changes(
        base, cur, method, transform, grid, *region_cells(moments_b, moments_c),
        np.broadcast_to(reg, change.shape), cell_areas(surface, grid))
    info: dict[str, Any] = {
        "pair": pair, "baseline": str(baseline_url), "current": str(current_url),
        "method": method, "cell_m": cell_m, "grid": grid.to_dict(),
        "dates": dates, "years": years,
        "transform": transform_summary(transform, frame_b),
        "axis_transform": transform_summary(initial, frame_b),
        "reference_alignment": {"sigma_m": coarse.sigma_m, "iterations": coarse.iterations,
                                "transform": transform_summary(coarse.transform @ initial,
                                                               frame_b)},
        "alignment": {"sigma_m": alignment.sigma_m, "rms_m": alignment.rms_m,
                      "points": alignment.n_points, "weighted_points": alignment.n_weighted,
                      "iterations": alignment.iterations,
                      "standard_error": np.sqrt(np.diag(alignment.covariance)).tolist(),
                      "standard_error_order": "rotation vector (rad) x, y, z; translation (m) "
                                              "x, y, z, about the sample's centre",
                      "centre": alignment.centre.tolist()},
        "registration_m": ("1.96 x the larger of the alignment's standard error along the "
                           "normal per cell and the change's spread past the points' noise"
                           if registration_m is None else float(registration_m)),
        "excess_spread_m": excess,
        "lod_quantile": "student-t (Welch)" if student else "normal (1.96)",
        "registration_median_m": float(np.median(np.broadcast_to(reg, change.shape))),
        "cells_observed": int(observed.sum()),
        "cells_significant": int(significant.sum()),
        "significant_share": float(significant.sum() / max(int(observed.sum()), 1)),
        "points_baseline": int(moments_b[0].sum()), "points_current": int(moments_c[0].sum()),
        "regions": regions_summary,
    }
    levels, arrays = _levels(level0, grid)
    _write(out_url, pair, levels, arrays, info, force, rows)
    return info


def _moments_item(item: tuple[str, TileJob, np.ndarray], axis: dict[str, Any], method: str,
                  params: dict[str, Any], grid: ChangeGrid) -> np.ndarray:
    url, job, transform = item
    return moments_tile(job, url, transform, axis, method, params, grid)


def _write(out_url: str, pair: str, levels: list[MapLevel], arrays: list[dict[str, np.ndarray]],
           info: dict[str, Any], force: bool, rows: list[dict[str, Any]] | None = None) -> None:
    """Write the change store beside ``out_url`` and put it in place when complete."""
    from furnace_wall.pipeline.job import software_versions

    tmp = str(out_url).rstrip("/") + ".partial"
    if path_exists(tmp):
        remove_store(tmp)
    store = FurnaceStore.create(tmp, attrs={"software": software_versions(), "change": info})
    write_change(store, pair, levels, arrays, {"method": info["method"], "pair": pair})
    if "skipped" not in info.get("regions", {}):
        write_region_changes(store, pair, rows or [], info["regions"])
    # the quicklook shows change past its level of detection only (the rest as unchanged)
    ql = levels[min(len(levels) - 1, next((i for i, lv in enumerate(levels)
                                           if lv.n_theta <= 2000), len(levels) - 1))]
    a = arrays[ql.level]
    shown = np.where(a["significant"] > 0, a["change"], np.where(np.isfinite(a["change"]), 0.0,
                                                                 np.nan))
    years = info.get("years")
    title = f"change {pair}" + (f" ({years:.1f} years)" if years else "")
    store.write_file(f"quicklook/{pair}.png", quicklook_png(
        shown.astype(np.float32), z_min_m=ql.z_min_m, z_max_m=ql.z_min_m + ql.n_z * ql.pixel_z_m,
        vmax_m=QUICKLOOK_VMAX_M, title=title))
    store.mark_complete(STAGE, {"pair": pair})
    if store_exists(out_url):
        if not force:  # pragma: no cover - checked before the work
            raise StoreError(f"{out_url}: a store exists already (use --force to replace it)")
        remove_store(out_url)
    publish_store(tmp, out_url)


def transform_summary(transform: np.ndarray, frame_b: AxisFrame) -> dict[str, Any]:
    """A transform's rotation angle (degrees), its turn about the baseline's axis (degrees) and
    the displacement of the axis point (metres)."""
    rot = transform[:3, :3]
    skew = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    angle = math.degrees(math.asin(min(float(np.linalg.norm(skew)) / 2.0, 1.0)))
    d = np.asarray(frame_b.direction)
    p = np.asarray(frame_b.point)
    return {"matrix": transform.tolist(), "rotation_deg": angle,
            "turn_about_axis_deg": math.degrees(float(skew @ d) / 2.0),
            "shift_at_axis_m": (apply(transform, p[None, :])[0] - p).tolist()}

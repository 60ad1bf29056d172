"""The fit stage: section circles, the centre line (axis), segments and the reference surfaces.

Tasks work on groups of consecutive planes, read from ``sections/`` or, on a fresh run, gathered
from the sections stage's staged tiles while that stage writes ``sections/`` (the same float32
offsets either way, so the same fits); only small results (one circle per plane, a deterministic
subsample of the section points in the map frame) come back to the driver, which fits the axis,
segments the radius profile and fits each method's surface.

Every method is fitted in memory to that one sample: at most ``SAMPLE_POINTS`` section points,
every k-th by global index (all of them on small jobs), so the sections are read once for the
whole stage, where passes of partial sums over all section points (robust's IRLS passes,
bspline's two) read them again and again; the sample moves the references far less than the
scans' noise (the stage's time: ``benchmarks/bench_profile.py``).
The fits are independent and run two at a time on the client (their kernels release the GIL).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.stages.staging import Pieces, StagedSections, gather_rows
from furnace_wall.storage.encoding import from_stored
from furnace_wall.storage.errors import FurnaceError
from furnace_wall.storage.sections_store import SectionLayout
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.axis import fit_axis
from furnace_wall.tasks.circles import fit_circles
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import Segment, segments_from_dicts
from furnace_wall.tasks.surfaces import surface_class

#: section points a fit task reads at most (whole planes). A staged task reads a range of
#: every staged tile, at a cost a tile whatever its size, so groups are large (the circles
#: tasks' time: ``benchmarks/bench_profile.py``)
GROUP_POINTS = 1_000_000
#: section points the surface fits see at most (a deterministic stride over all of them)
SAMPLE_POINTS = 1_200_000
#: threads that fit the methods on the client, and the order they are started in (slowest
#: first, so that the threads end together: each method's time, ``benchmarks/bench_run.py
#: --each``)
FIT_THREADS = 2
FIT_ORDER = ("robust", "strips", "nominal", "bspline")


@dataclass(frozen=True, slots=True)
class PlaneGroup:
    p0: int      # first plane index
    p1: int      # one past the last
    start: int   # first section point
    stop: int


def plane_groups(offsets: np.ndarray, target_points: int = GROUP_POINTS,
                 min_groups: int = 1) -> list[PlaneGroup]:
    """Consecutive planes in groups of about ``target_points`` section points."""
    n_planes = offsets.size - 1
    total = int(offsets[-1])
    if n_planes <= 0:
        return []
    target = max(1, min(target_points, math.ceil(total / max(min_groups, 1))))
    groups, p0 = [], 0
    while p0 < n_planes:
        p1 = p0 + 1
        while p1 < n_planes and offsets[p1 + 1] - offsets[p0] <= target:
            p1 += 1
        groups.append(PlaneGroup(p0, p1, int(offsets[p0]), int(offsets[p1])))
        p0 = p1
    return groups


def circles_task(group: PlaneGroup, store_url: str, lay: SectionLayout, params: dict[str, Any],
                 seed: int, stride: int) -> tuple[Any, np.ndarray]:
    """Fit the group's plane circles; also return every ``stride``-th section point (by global
    index, world coordinates), the sample every surface fit sees, so the sections
    are read once for both."""
    store = FurnaceStore.open(store_url)
    # the stored float32 offsets as they are (converting the groups' points to float64 world
    # metres and copying out x, y was a large part of the circle tasks' time); each plane is
    # fitted relative to its own mean point
    offsets, origin = store.sections.read_offsets(group.start, group.stop)
    return _fit_group(group, lay, offsets, origin, params, seed, stride)


def circles_task_staged(item: tuple[PlaneGroup, Pieces], store_url: str, lay: SectionLayout,
                        origin: tuple[float, ...], params: dict[str, Any], seed: int,
                        stride: int) -> tuple[Any, np.ndarray]:
    """:func:`circles_task` on the group's rows gathered from the sections stage's staged
    tiles while that stage writes them (the same float32 offsets, so the same fits);
    ``origin`` is the sections' (``store.sections.origin()``)."""
    group, pieces = item
    store = FurnaceStore.open(store_url)
    offsets = gather_rows(store, pieces, group.start, group.stop - group.start, origin)
    return _fit_group(group, lay, offsets, origin, params, seed, stride)


def _fit_group(group: PlaneGroup, lay: SectionLayout, offsets: np.ndarray,
               origin: tuple[float, ...], params: dict[str, Any], seed: int,
               stride: int) -> tuple[Any, np.ndarray]:
    # the layout comes from the driver (a Zarr read of its offsets in every task costs more)
    local = lay.offsets[group.p0:group.p1 + 1] - group.start
    z = lay.plane_z()[group.p0:group.p1]
    fits = fit_circles(offsets, local, z, seed=seed, origin=origin[:2],
                       plane_ids=np.arange(group.p0, group.p1, dtype=np.int64), **params)
    first = (-group.start) % stride
    return fits, from_stored(offsets[first::stride], origin)


def method_params(method: str, p: Any) -> dict[str, Any]:
    """The job's parameters of one reference method, as its fit's keyword arguments."""
    if method == "strips":
        return {"strips": p.strips, "weight": p.strip_weight}
    if method == "bspline":
        return {"n_theta_spans": p.bspline_spans, "n_z_spans": p.bspline_spans,
                "lam": p.bspline_lambda}
    if method == "robust":
        return {"max_feature_m": p.max_feature_m, "lam": p.bspline_lambda}
    return {}


def fit_reference(method: str, sample: tuple[np.ndarray, np.ndarray, np.ndarray],
                  segments: list[Segment], params: Any) -> dict[str, Any]:
    """Fit one method to the deterministic sample of section points (map frame)."""
    return surface_class(method).fit(*sample, segments, **method_params(method, params)).to_params()


def run_fit(cfg: JobConfig, store: FurnaceStore, runner: Runner,
            staged: StagedSections | None = None) -> dict[str, Any]:
    """The stage; ``staged``: the sections stage's writes, not yet done (a fresh run), whose
    staged tiles the circle tasks read, started once the circle tasks are."""
    lay = store.sections.layout()
    if lay.n_points == 0:
        raise FurnaceError(f"{store.url}: the scans gave no section points (is the wall in "
                           "the scans, and the slice interval right?)")
    # fixed by the data, never by the worker count, so sums are taken in the same order
    groups = plane_groups(lay.offsets)
    c = cfg.circles
    params = {"band_m": c.band_m, "iterations": c.iterations, "min_inliers": c.min_inliers,
              "min_inlier_fraction": c.min_inlier_fraction}
    stride = max(1, math.ceil(lay.n_points / SAMPLE_POINTS))
    if staged is None:
        circles = runner.submit("circles", circles_task, groups, store.url, lay, params,
                                cfg.seed, stride)
    else:
        circles = runner.submit("circles", circles_task_staged,
                                [(g, staged.pieces_of(g.start, g.stop)) for g in groups],
                                store.url, lay, store.sections.origin(), params, cfg.seed,
                                stride)
    try:
        if staged is not None:
            staged.start()
        # imported here, while the circle tasks run (or already by warm_up), not at the top:
        # the workers import this module for circles_task, and scipy.optimize (the profile's
        # fits) would slow down each of them in a cold run's circle fits
        from furnace_wall.tasks.segments import segment_profile
    except BaseException:
        circles.cancel()
        raise
    results = circles.result()
    fits = [f for f, _ in results]
    plane = np.concatenate([f.plane for f in fits])
    ok = np.concatenate([f.ok for f in fits])
    center = np.concatenate([f.center for f in fits])
    radius = np.concatenate([f.radius_m for f in fits])
    z_plane = np.concatenate([f.z_m for f in fits])
    if ok.sum() < 3:
        raise FurnaceError(f"{store.url}: only {int(ok.sum())} planes gave a wall circle; "
                           "need at least 3 to find the axis")
    centers = np.column_stack([center[ok], z_plane[ok]])
    point, direction, inl = fit_axis(centers, band_m=cfg.axis.band_m, seed=cfg.seed)
    frame = AxisFrame.from_arrays(point, direction)
    # R(z): the plane circles' radii at their centres' heights along the axis
    _t, z_axis, _r = frame.to_cylindrical(centers[inl])
    segments = segment_profile(z_axis, radius[ok][inl], tolerance_m=cfg.segments.tolerance_m,
                               min_length_m=cfg.segments.min_length_m)
    dropped = plane[~ok]
    store.set_attrs(
        axis=frame.to_dict(),
        segments=[s.to_dict() for s in segments],
        circles={"planes": int(plane.size), "fitted": int(ok.sum()),
                 "dropped": int(dropped.size), "axis_inliers": int(inl.sum()),
                 "dropped_z_m": [round(float(v), 3) for v in z_plane[~ok][:200]]},
    )
    theta, z, r = frame.to_cylindrical(np.concatenate([xyz for _, xyz in results]))
    segs = segments_from_dicts([s.to_dict() for s in segments])
    sample = (theta, z, r)
    # the methods' fits are independent: two at a time on the client while the workers wait
    # (their numba kernels release the GIL), slowest first; each is deterministic alone
    order = sorted(cfg.methods, key=lambda m: FIT_ORDER.index(m) if m in FIT_ORDER else -1)
    with ThreadPoolExecutor(max_workers=min(FIT_THREADS, len(order))) as pool:
        futures = {m: pool.submit(fit_reference, m, sample, segs, cfg.surfaces) for m in order}
        fitted = {m: f.result() for m, f in futures.items()}
    for method in cfg.methods:
        store.write_reference(method, fitted[method])
    return {"planes_fitted": int(ok.sum()), "planes_dropped": int(dropped.size),
            "segments": len(segments), "fit_sample_points": int(theta.size)}


def warm_up(cfg: JobConfig) -> None:
    """Load what the stage runs on the driver: the segmentation's module (scipy.optimize,
    slow to import) and, from numba's cache, the kernels of the map frame, the
    segmentation and each method's fit, run on a small synthetic furnace wall. The job calls
    it in a thread while the workers ingest (the driver only waits then): in a fresh process
    (every ``furnace run``) the loading would otherwise come after the circle fits, with the
    raster pass waiting. Nothing it computes is kept; a failure leaves the loading to the
    stage itself."""
    try:
        from furnace_wall.tasks.segments import segment_profile

        # a cylinder of radius 5 m with a fillet curving in above 1.5 m, 2 mm of noise
        rng = np.random.default_rng(0)
        zp = np.arange(0.0, 2.3, 0.05)
        fillet = np.clip(zp - 1.5, 0.0, None)
        rp = 4.0 + np.sqrt(1.0 - fillet**2) + rng.normal(0.0, 0.002, zp.size)
        t = np.linspace(-np.pi, np.pi, 64, endpoint=False)
        xyz = np.stack([np.outer(rp, np.cos(t)), np.outer(rp, np.sin(t)),
                        np.broadcast_to(zp[:, None], (zp.size, t.size))], axis=-1)
        frame = AxisFrame.from_arrays(np.zeros(3), np.array([0.0, 0.0, 1.0]))
        sample = frame.to_cylindrical(xyz.reshape(-1, 3))
        segments = segment_profile(zp, rp, tolerance_m=cfg.segments.tolerance_m,
                                   min_length_m=cfg.segments.min_length_m)
        segs = segments_from_dicts([s.to_dict() for s in segments])
    except Exception:  # noqa: BLE001 - only a warm-up: the stage loads (and reports) itself
        return
    for method in cfg.methods:
        try:
            fit_reference(method, sample, segs, cfg.surfaces)
        except Exception:  # noqa: BLE001 - as above
            continue

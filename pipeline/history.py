"""``furnace history STORE...``: the regions of N campaigns of one furnace followed through
time, a table of one row per region and campaign.

The campaigns are put in date order and each is moved into the first one's frame as
``furnace compare`` starts (the two axes, then a bounded sample of its points onto the first
campaign's reference with the turn about the axis held: centimetres of survey error become
millimetres, which is plenty to overlay regions of decimetres). Each campaign's regions (its
own ``regions/<method>`` table and label image) are carried there and matched to the previous
campaign's (``furnace_wall.tasks.region_change.track_regions``): a region continues the track
of the one it overlaps, or starts one. A track's row at the first campaign that no longer has
it says ``repaired``. Depths, areas and volumes are each campaign's own table's (measured
against its own reference); ``furnace compare`` measures a pair's change on one reference with
its level of detection.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.stages.compare import sample_tile, tile_jobs
from furnace_wall.pipeline.stages.compare_regions import footprints, read_label_level, region_records
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.align import apply, axis_transform, robust_align
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts
from furnace_wall.tasks.region_change import Epoch, to_baseline, track_regions
from furnace_wall.tasks.surfaces import surface_class

#: current points drawn for the alignment of a campaign
SAMPLE_POINTS = 100_000
#: two campaigns whose walls' mean radii differ by more than this share are not one furnace
RADIUS_TOLERANCE = 0.05
#: nor whose walls' heights differ by more than this share
HEIGHT_TOLERANCE = 0.10
#: nor one whose points sit farther than this (robust sigma) from the first's reference
RESIDUAL_LIMIT_M = 0.02

#: the history table's columns, in order (name, unit, meaning)
HISTORY_COLUMNS = (
    ("track", None, "the region's number through the campaigns"),
    ("epoch", None, "the campaign's place in date order, 0 = the first"),
    ("date", None, "the campaign's date"),
    ("store", None, "the campaign's store"),
    ("region_id", None, "the region's id in the campaign's table, 0 = none (repaired)"),
    ("kind", None, "wearing or scaffolding"),
    ("status", None, "first (in the first campaign), new, seen or repaired"),
    ("area_m2", "m2", "area (the campaign's table)"),
    ("mean_depth_m", "m", "mean depth"),
    ("max_depth_m", "m", "largest depth"),
    ("volume_m3", "m3", "volume"),
    ("depth_change_m", "m", "largest depth minus the track's at the previous campaign"),
    ("centroid_theta_rad", "rad", "centroid in the first campaign's frame"),
    ("centroid_z_m", "m", "centroid height in the first campaign's frame"),
)
COLUMN_NAMES = tuple(c[0] for c in HISTORY_COLUMNS)


def _shape(store: FurnaceStore) -> tuple[float, float]:
    """(mean radius, height) of a store's fitted wall (metres)."""
    segments = segments_from_dicts(store.attrs["segments"])
    zs = np.linspace(segments[0].z_min, segments[-1].z_max, 64)
    return float(np.mean(profile_radius(segments, zs)[0])), segments[-1].z_max - segments[0].z_min


def open_campaigns(urls: Sequence[str], method: str) -> list[FurnaceStore]:
    """The stores in date order, each checked: fitted, dated, with ``method``'s regions, and of
    one furnace (``[job] furnace`` where set, the wall's size always).

    Raises
    ------
    StoreError
        One line naming the store at fault.
    """
    if not urls:
        raise StoreError("history: no stores given")
    stores = []
    for url in urls:
        store = FurnaceStore.open(url)
        if not store.is_complete("fit"):
            raise StoreError(f"{url}: has no fitted axis and references yet (run `furnace run` "
                             "on its job first)")
        if not store.attrs.get("job", {}).get("date"):
            raise StoreError(f"{url}: the campaign has no date (set [job] date in its job file "
                             "and run it again: a date does not rerun the stages)")
        if method not in store.methods():
            raise StoreError(f"{url}: has no {method!r} reference (it has: "
                             f"{', '.join(store.methods()) or 'none'}); choose one with --method")
        if region_records(store, method) is None or read_label_level(store, method) is None:
            raise StoreError(f"{url}: has no {method!r} regions yet (run its regions stage)")
        stores.append(store)
    stores.sort(key=lambda s: s.attrs["job"]["date"])
    first = stores[0]
    r0, h0 = _shape(first)
    f0 = first.attrs.get("job", {}).get("furnace")
    seen: dict[str, str] = {}
    for s in stores:
        date = s.attrs["job"]["date"]
        if date in seen:
            raise StoreError(f"{s.url}: dated {date} as {seen[date]}: two campaigns of one "
                             "date")
        seen[date] = s.url
        if s is first:
            continue
        f = s.attrs.get("job", {}).get("furnace")
        if f and f0 and f != f0:
            raise StoreError(f"{s.url}: is furnace {f!r}, {first.url} is {f0!r}")
        r, h = _shape(s)
        if abs(r - r0) > RADIUS_TOLERANCE * r0 or abs(h - h0) > HEIGHT_TOLERANCE * h0:
            raise StoreError(f"{s.url}: not the furnace of {first.url} (wall of mean radius "
                             f"{r:.2f} m and height {h:.2f} m, there {r0:.2f} m and {h0:.2f} m)")
    return stores


def coarse_transform(base: FurnaceStore, cur: FurnaceStore, runner: Runner, method: str,
                     sample_points: int = SAMPLE_POINTS) -> tuple[np.ndarray, float]:
    """The current campaign's world onto the baseline's (axes, then its reference with the turn
    held) and the alignment's robust residual (metres)."""
    frame_b = AxisFrame.from_dict(base.attrs["axis"])
    frame_c = AxisFrame.from_dict(cur.attrs["axis"])
    surface = surface_class(method).from_params(base.read_reference(method))
    segments = segments_from_dicts(base.attrs["segments"])
    initial = axis_transform(frame_c, frame_b)
    n_points = int(cur.stages().get("ingest", {}).get("points", 0)) or sample_points
    stride = max(1, n_points // max(sample_points, 1))
    samples = runner.map("align", sample_tile, tile_jobs(cur), cur.url, stride)
    xyz = apply(initial, np.concatenate([s for s in samples if s.size] or [np.zeros((0, 3))]))
    try:
        fit = robust_align(xyz, surface, frame_b, (segments[0].z_min, segments[-1].z_max),
                           free_turn=False)
    except ValueError as exc:
        raise StoreError(f"{cur.url}: does not align onto {base.url}: {exc}") from None
    return fit.transform @ initial, fit.sigma_m


def region_history(urls: Sequence[str], runner: Runner, *, method: str = "robust",
                   sample_points: int = SAMPLE_POINTS) -> tuple[list[dict[str, Any]],
                                                                  dict[str, Any]]:
    """The table of ``HISTORY_COLUMNS`` (track, then epoch order) and what was done (stores,
    dates, each campaign's transform residual)."""
    stores = open_campaigns(urls, method)
    base = stores[0]
    frame_b = AxisFrame.from_dict(base.attrs["axis"])
    epochs = []
    residuals = [0.0]
    grid_b = None
    for k, s in enumerate(stores):
        records = region_records(s, method) or []
        labels, grid = read_label_level(s, method)  # type: ignore[misc]
        foot = footprints(records, labels, grid)
        if k == 0:
            grid_b = grid
            epochs.append(Epoch(records, foot))
            continue
        transform, sigma = coarse_transform(base, s, runner, method, sample_points)
        if sigma > RESIDUAL_LIMIT_M:
            raise StoreError(f"{s.url}: its points sit {sigma * 1000:.0f} mm (robust sigma) from "
                             f"{base.url}'s wall: not the same furnace?")
        residuals.append(sigma)
        frame = AxisFrame.from_dict(s.attrs["axis"])
        surface = surface_class(method).from_params(s.read_reference(method))
        moved = {}
        for rid, (th, z) in foot.items():
            radius = surface.evaluate(th, z)[0] if th.size else np.zeros(0)
            moved[rid] = to_baseline(th, z, radius, frame, transform, frame_b)
        # centroids carried the same way
        recs = []
        for r in records:
            th = np.array([float(r["centroid_theta_rad"])])
            z = np.array([float(r["centroid_z_m"])])
            t2, z2 = to_baseline(th, z, surface.evaluate(th, z)[0], frame, transform, frame_b)
            recs.append({**r, "centroid_theta_rad": float(t2[0]), "centroid_z_m": float(z2[0])})
        epochs.append(Epoch(recs, moved))
    tracks = track_regions(epochs, grid_b)  # type: ignore[arg-type]
    rows = _rows(stores, epochs, tracks)
    info = {"stores": [s.url for s in stores], "dates": [s.attrs["job"]["date"] for s in stores],
            "method": method, "residual_m": residuals,
            "tracks": len({r["track"] for r in rows})}
    return rows, info


def _rows(stores: Sequence[FurnaceStore], epochs: Sequence[Epoch],
          tracks: Sequence[Mapping[int, int]]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    last: dict[int, dict[str, Any]] = {}   # track -> its latest row
    for k, (s, ep, tr) in enumerate(zip(stores, epochs, tracks, strict=True)):
        date = s.attrs["job"]["date"]
        present = set()
        for r in ep.records:
            t = tr[int(r["id"])]
            present.add(t)
            prev = last.get(t)
            depth = float(r["max_depth_m"])
            status = "first" if k == 0 else ("seen" if prev else "new")
            row = {"track": t, "epoch": k, "date": date, "store": s.url, "region_id": int(r["id"]),
                   "kind": str(r["kind"]), "status": status, "area_m2": float(r["area_m2"]),
                   "mean_depth_m": float(r["mean_depth_m"]), "max_depth_m": depth,
                   "volume_m3": float(r["volume_m3"]),
                   "depth_change_m": depth - prev["max_depth_m"] if prev else math.nan,
                   "centroid_theta_rad": float(r["centroid_theta_rad"]),
                   "centroid_z_m": float(r["centroid_z_m"])}
            rows.append(row)
            last[t] = row
        for t, prev in list(last.items()):
            if t in present:
                continue
            rows.append({**prev, "epoch": k, "date": date, "store": s.url, "region_id": 0,
                         "status": "repaired", "area_m2": math.nan, "mean_depth_m": math.nan,
                         "max_depth_m": math.nan, "volume_m3": math.nan,
                         "depth_change_m": math.nan})
            del last[t]
    rows.sort(key=lambda r: (r["track"], r["epoch"]))
    return rows


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def format_history(rows: Sequence[Mapping[str, Any]], fmt: str) -> str:
    """The table as CSV (a header row) or JSON records (``pandas.read_json(...,
    orient="records")``)."""
    if fmt == "json":
        return json.dumps([{c: _json_value(r[c]) for c in COLUMN_NAMES} for r in rows],
                          indent=1, allow_nan=False) + "\n"
    if fmt != "csv":
        raise ValueError(f"unknown format {fmt!r} (csv or json)")
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(COLUMN_NAMES)
    for r in rows:
        w.writerow(["" if isinstance(r[c], float) and not math.isfinite(r[c]) else
                    (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c]) for c in COLUMN_NAMES])
    return out.getvalue()

"""``furnace evaluate``: score a store's maps against the simulator's truth (docs/design.md, quality bars).

Each map pixel (theta, z in the fitted frame) is put on the fitted reference surface, taken to
world coordinates and then to the *true* axis frame, where the truth says which patch it lies in
and how deep. Per method:

- a patch is *found* when at least half of its observed core pixels have the right sign and at
  least half of its depth (the depth along the normal of the true undeteriorated wall W:
  radial depth / sqrt(1 + (W_theta / W)^2 + W_z^2), as the maps measure it);
- *false alarm*: the fraction of observed healthy pixels (outside every patch footprint) with
  |difference| > 1 cm;
- *false red at the top* (the paper's Fig. 9 failure, where the points thin out): the fraction of
  observed healthy pixels in the top quarter of the fitted profile's height that read wearing
  past 1 cm (``false_red_top``), beside the same fraction below it (``false_red_below``);
- *depth error*: the median over all observed core pixels of |difference - true depth|;
- verdict ``Detected`` when every patch is found and false alarms stay under 1 % (docs/design.md,
  quality bars); ``paper_verdict`` is the paper's own criterion (Table 3: "detected when all
  scaffolding and wearing regions could be detected"), every patch found whatever the false
  alarms;
- *regions* (when the store has ``regions/<method>``): each patch deeper than the regions'
  repair depth is matched to the region of its kind that holds its centre (the centre put on
  the true wall and taken to the fitted frame), and the region's area and volume are compared
  with the truth's part of the patch past that depth along the normal of the distorted wall
  (``furnace_wall.tasks.simulate.wall.patch_area_volume``):
  relative errors per patch and their medians, patches without a region and regions over no
  patch.

The map is read in bands of rows, never whole.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from furnace_wall.storage import maps
from furnace_wall.storage.errors import FurnaceError, JobError
from furnace_wall.storage.integrity import check_store
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts
from furnace_wall.tasks.simulate.wall import (
    as_model,
    distortion_radius,
    patch_area_volume,
    patch_masks,
    true_deterioration,
    wall_radius,
)
from furnace_wall.tasks.surfaces import surface_class

HEALTHY_LIMIT_M = 0.01
FALSE_ALARM_LIMIT = 0.01
ROWS_PER_BLOCK = 256


def load_truth(path: str) -> dict[str, Any]:
    """A simulator truth file, every entry checked: a file that cannot be read, is not JSON or
    lacks what the scoring reads is a JobError naming the file (and the line, or the entry)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise JobError(f"{path}: no such truth file") from None
    except IsADirectoryError:
        raise JobError(f"{path}: is a folder, not a truth file") from None
    except PermissionError:
        raise JobError(f"{path}: no permission to read the truth file") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise JobError(f"{path}:{line}: not UTF-8 text (a binary file?)") from None
    try:
        truth = json.loads(text)
    except json.JSONDecodeError as exc:
        raise JobError(f"{path}:{exc.lineno}: not valid JSON: {exc.msg}") from None
    except RecursionError:
        raise JobError(f"{path}: not a simulator truth file (nested too deeply)") from None
    if not isinstance(truth, dict):
        raise JobError(f"{path}: not a simulator truth file (not a JSON object)")
    for key in ("axis", "segments", "patches"):
        if key not in truth:
            raise JobError(f"{path}: not a simulator truth file (no {key!r})")
    _check_truth_entries(path, truth)
    return truth


def _entry_error(path: str, where: str, exc: BaseException) -> JobError:
    why = f"no {exc.args[0]!r}" if isinstance(exc, KeyError) else str(exc) or type(exc).__name__
    return JobError(f"{path}: {where}: {why}")


def _check_truth_entries(path: str, truth: Mapping[str, Any]) -> None:
    """Parse every entry the scoring reads, as it reads it, and refuse a value that is not
    finite: the error names the entry (``patches[3]``)."""
    from furnace_wall.tasks.profile import Segment
    from furnace_wall.tasks.simulate.wall import Distortion, Patch

    bad = (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError)
    try:
        frame = AxisFrame.from_dict(truth["axis"])
        if len(frame.point) != 3 or len(frame.direction) != 3:
            raise ValueError("point and direction need 3 coordinates each")
        if not (np.all(np.isfinite(frame.point)) and np.all(np.isfinite(frame.direction))):
            raise ValueError("not finite")
    except bad as exc:
        raise _entry_error(path, "axis", exc) from None
    for name, parse in (("segments", Segment.from_dict), ("patches", Patch.from_dict)):
        entries = truth[name]
        if not isinstance(entries, list) or (name == "segments" and not entries):
            raise JobError(f"{path}: {name}: a non-empty list expected")
        for i, e in enumerate(entries):
            try:
                if not isinstance(e, dict):
                    raise TypeError("not a JSON object")
                parse(e)
                for key in ("kind", "depth_m") if name == "patches" else ():
                    if key not in e:
                        raise KeyError(key)
                values = [v for v in e.values() if isinstance(v, int | float)]
                if not all(np.isfinite(values)):
                    raise ValueError("a value that is not finite")
            except bad as exc:
                raise _entry_error(path, f"{name}[{i}]", exc) from None
    try:
        dist = truth.get("distortion", {})
        if not isinstance(dist, dict):
            raise TypeError("not a JSON object")
        Distortion.from_dict(dist)
    except bad as exc:
        raise _entry_error(path, "distortion", exc) from None


def _normal_factor(theta: np.ndarray, z: np.ndarray, segments, model) -> np.ndarray:  # noqa: ANN001
    """sqrt(1 + (W_theta / W)^2 + W_z^2) of the undeteriorated true wall W = R(z) + distortion:
    a radial depth D reads D / factor along the wall's normal."""
    def wall(t: np.ndarray, zz: np.ndarray) -> np.ndarray:
        return profile_radius(segments, zz)[0] + distortion_radius(t, zz, model.distortion)

    ht, hz = 1e-5, 1e-4
    w = wall(theta, z)
    w_t = (wall(theta + ht, z) - wall(theta - ht, z)) / (2 * ht)
    w_z = (wall(theta, z + hz) - wall(theta, z - hz)) / (2 * hz)
    return np.sqrt(1.0 + (w_t / w) ** 2 + w_z**2)


def evaluate_method(store: FurnaceStore, method: str, truth: Mapping[str, Any], *,
                    measured_only: bool = False) -> dict[str, Any]:
    """Scores of one method's map against the truth. ``measured_only`` scores the pixels that
    points fell in (``point_count`` > 0), the map before it was filled between the points."""
    fitted = AxisFrame.from_dict(store.attrs["axis"])
    true_frame = AxisFrame.from_dict(truth["axis"])
    true_segments = segments_from_dicts(truth["segments"])
    model = as_model(truth)
    surface = surface_class(method).from_params(store.read_reference(method))
    level = maps.map_levels(store, method)[0]
    arr = maps.difference_array(store, method, 0)
    patches = truth["patches"]
    n_p = len(patches)
    core_obs = np.zeros(n_p, np.int64)
    core_hit = np.zeros(n_p, np.int64)
    errors: list[list[np.ndarray]] = [[] for _ in range(n_p)]
    measured: list[list[np.ndarray]] = [[] for _ in range(n_p)]
    healthy_obs = healthy_bad = observed = 0
    fitted_segments = store.attrs.get("segments") or truth["segments"]
    z_lo = min(float(g["z_min"]) for g in fitted_segments)
    z_hi = max(float(g["z_max"]) for g in fitted_segments)
    z_top = z_lo + 0.75 * (z_hi - z_lo)
    red = np.zeros((2, 2), np.int64)        # [below, top] x [healthy observed, red past 1 cm]
    theta_c = level.theta_centers()
    z_all = level.z_centers()
    for r0 in range(0, level.n_z, ROWS_PER_BLOCK):
        r1 = min(level.n_z, r0 + ROWS_PER_BLOCK)
        if measured_only:
            d = maps.read_measured_block(store, method, slice(r0, r1), slice(None))
            d = d.astype(np.float64)
        else:
            d = np.asarray(arr[r0:r1, :], dtype=np.float64)
        obs = np.isfinite(d)
        if not obs.any():
            continue
        rows, cols = np.nonzero(obs)
        dv = d[rows, cols]
        th, zz = theta_c[cols], z_all[r0 + rows]
        radius, _, _ = surface.evaluate(th, zz)
        world = fitted.to_world(th, zz, radius)
        t_t, z_t, _ = true_frame.to_cylindrical(world)
        index, core = patch_masks(t_t, z_t, truth)
        depth = true_deterioration(t_t, z_t, truth)
        depth_n = depth / _normal_factor(t_t, z_t, true_segments, model)
        observed += dv.size
        healthy = index < 0
        healthy_obs += int(healthy.sum())
        healthy_bad += int((np.abs(dv[healthy]) > HEALTHY_LIMIT_M).sum())
        top = zz[healthy] >= z_top
        is_red = dv[healthy] > HEALTHY_LIMIT_M
        for part, sel in enumerate((~top, top)):
            red[part, 0] += int(sel.sum())
            red[part, 1] += int((is_red & sel).sum())
        in_core = np.flatnonzero(core & (index >= 0))
        for k in np.unique(index[in_core]):
            sel = in_core[index[in_core] == k]
            expect = depth_n[sel]
            got = dv[sel]
            core_obs[k] += sel.size
            core_hit[k] += int(((np.sign(got) == np.sign(expect))
                                & (np.abs(got) >= 0.5 * np.abs(expect))).sum())
            errors[k].append(np.abs(got - expect))
            measured[k].append(got)
    per_patch = []
    for k, p in enumerate(patches):
        err = np.concatenate(errors[k]) if errors[k] else np.empty(0)
        got = np.concatenate(measured[k]) if measured[k] else np.empty(0)
        frac = float(core_hit[k] / core_obs[k]) if core_obs[k] else 0.0
        per_patch.append({
            "id": p.get("id", k), "kind": p["kind"], "depth_m": p["depth_m"],
            "core_pixels": int(core_obs[k]), "hit_fraction": round(frac, 4),
            "found": bool(core_obs[k] > 0 and frac >= 0.5),
            "measured_depth_m": round(float(np.median(np.abs(got))), 5) if got.size else None,
            "depth_error_m": round(float(np.median(err)), 5) if err.size else None,
        })
    all_err = [np.concatenate(e) for e in errors if e]
    depth_error = float(np.median(np.concatenate(all_err))) if all_err else float("nan")
    false_alarm = healthy_bad / healthy_obs if healthy_obs else 0.0
    found = sum(p["found"] for p in per_patch)
    recall = found / n_p if n_p else 1.0
    verdict = "Detected" if found == n_p and false_alarm < FALSE_ALARM_LIMIT else "Failed"
    below, top_share = (round(float(red[i, 1] / red[i, 0]), 5) if red[i, 0] else None
                        for i in (0, 1))
    out = {"recall": round(recall, 4), "found": found, "patches": n_p,
           "false_alarm": round(false_alarm, 5), "depth_error_m": round(depth_error, 5),
           "false_red_top": top_share, "false_red_below": below,
           "verdict": verdict, "paper_verdict": "Detected" if found == n_p else "Failed",
           "observed_pixels": observed, "per_patch": per_patch}
    if f"regions/{method}" in store.root:
        out["regions"] = compare_regions(dict(store.root[f"regions/{method}"].attrs), truth, fitted)
    return out


def _in_box(theta: float, z: float, bbox: Sequence[float]) -> bool:
    t0, z0, t1, z1 = bbox
    if not z0 <= z <= z1:
        return False
    return t0 <= theta <= t1 if t0 <= t1 else (theta >= t0 or theta <= t1)


def compare_regions(table: Mapping[str, Any], truth: Mapping[str, Any],
                    fitted: AxisFrame) -> dict[str, Any]:
    """Regions against the truth's patches past the same repair depth (module docstring)."""
    model = as_model(truth)
    true_frame = AxisFrame.from_dict(truth["axis"])
    min_depth = float(table["min_depth_m"])
    regions = list(table["regions"])
    used: set[int] = set()
    rows = []
    for p in model.patches:
        r = wall_radius(np.array([p.theta_rad]), np.array([p.z_m]), model)
        world = true_frame.to_world(np.array([p.theta_rad]), np.array([p.z_m]), r)
        th, zz, _ = fitted.to_cylindrical(world)
        hits = [i for i, reg in enumerate(regions)
                if reg["kind"] == p.kind and _in_box(float(th[0]), float(zz[0]), reg["bbox"])]
        area, volume = patch_area_volume(p, model.segments, min_depth, model.distortion)
        if area <= 0.0:
            # a patch at or under the depth: a region over it (noise past the depth) is no
            # false region, but there is no truth to compare its size with
            used.update(hits)
            continue
        row: dict[str, Any] = {"id": p.id, "kind": p.kind, "depth_m": p.depth_m,
                               "true_area_m2": round(area, 4), "true_volume_m3": round(volume, 5),
                               "region": None}
        if hits:
            best = max(hits, key=lambda i: regions[i]["area_m2"])
            used.update(hits)
            reg = regions[best]
            row.update(region=reg["id"], area_m2=round(reg["area_m2"], 4),
                       volume_m3=round(reg["volume_m3"], 5),
                       area_error=round(reg["area_m2"] / area - 1.0, 4),
                       volume_error=round(reg["volume_m3"] / volume - 1.0, 4))
        rows.append(row)
    matched = [r for r in rows if r["region"] is not None]

    def med(key: str) -> float | None:
        return round(float(np.median([abs(r[key]) for r in matched])), 4) if matched else None

    return {"min_depth_m": min_depth, "patches_past_depth": len(rows), "matched": len(matched),
            "unmatched_regions": len(regions) - len(used),
            "area_error_median": med("area_error"), "volume_error_median": med("volume_error"),
            "per_patch": rows}


def evaluate_store(url: str, truth_path: str, methods: Sequence[str] | None = None, *,
                   measured_only: bool = False) -> dict[str, Any]:
    store = FurnaceStore.open(url)
    truth = load_truth(truth_path)
    available = store.methods()
    if not available:
        raise FurnaceError(f"{url}: the store has no maps yet (run `furnace run` first)")
    chosen = list(methods) if methods else available
    missing = [m for m in chosen if m not in available]
    if missing:
        raise FurnaceError(f"{url}: no map for method(s) {missing} (maps: {available})")
    check_store(store, chosen)
    return {"store": url, "truth": truth_path, "preset": truth.get("preset"),
            "measured_only": measured_only,
            "methods": {m: evaluate_method(store, m, truth, measured_only=measured_only)
                        for m in chosen}}

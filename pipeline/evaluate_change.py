"""Score a change store against the simulator's change truth (docs/change.md, quality against
the truth).

The change store's cells are in the baseline's *fitted* frame; the truth's walls are in the
baseline's *true* frame. Each cell centre is put on the baseline's reference, taken to world
coordinates and to the true frame (as ``furnace evaluate`` does), where the true change is the
current wall's deterioration minus the baseline's, averaged over 4 x 4 points of the cell and
taken along the true wall's normal (radial / sqrt(1 + (W_theta / W)^2 + W_z^2)). Then:

- ``recall_1cm``: of the observed cells whose true change is 1 cm or more, the share marked
  significant with the right sign; ``patches_found``: true changes (patch ids) of 1 cm or more
  whose such cells are at least half found so;
- ``false_significant``: the share of observed cells of unchanged wall (no change at any of
  their 16 points) marked significant;
- ``median_error_m``: median |change - true change| over observed cells (all, and those of
  1 cm or more);
- ``transform``: the largest displacement over the wall between the transform found and the
  true one (metres) and the angle between their rotations (degrees).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from furnace_wall.storage.changes import change_pairs, read_change
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.align import transform_error
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.simulate.epochs import true_change
from furnace_wall.tasks.simulate.wall import WallModel, wall_radius_jit
from furnace_wall.tasks.surfaces import surface_class

SUB = 4
FOUND_M = 0.01


def _cell_world(theta: np.ndarray, z: np.ndarray, surface: Any, frame: AxisFrame) -> np.ndarray:
    radius = surface.evaluate(theta, z)[0]
    e1, e2, d = frame.basis()
    p = np.asarray(frame.point)
    origin = p - (p[2] / d[2]) * d
    return (origin + np.outer(radius * np.cos(theta), e1) + np.outer(radius * np.sin(theta), e2)
            + np.outer(z, d))


def score_change(change_url: str, baseline_url: str, change_truth: Mapping[str, Any],
                 baseline_truth: Mapping[str, Any], pair_index: int = 0) -> dict[str, Any]:
    """Quality figures of one pair of a change store against the truth (see the module doc)."""
    store = FurnaceStore.open(change_url)
    info = store.attrs["change"]
    arrays = read_change(store, change_pairs(store)[0])
    base = FurnaceStore.open(baseline_url)
    fitted = AxisFrame.from_dict(base.attrs["axis"])
    true_frame = AxisFrame.from_dict(baseline_truth["axis"])
    surface = surface_class(info["method"]).from_params(base.read_reference(info["method"]))
    pair = change_truth["pairs"][pair_index]
    g = info["grid"]
    n_t = int(g["n_theta"])
    dz, dt = float(g["cell_z_m"]), float(g["cell_theta_rad"])
    change = arrays["change"].astype(np.float64).reshape(-1)
    significant = arrays["significant"].reshape(-1) > 0
    observed = np.isfinite(change)
    rows, cols = np.divmod(np.flatnonzero(observed), n_t)
    offs = (np.arange(SUB) + 0.5) / SUB
    truth_sum = np.zeros(rows.size)
    touched = np.zeros(rows.size, dtype=bool)
    wall = WallModel.from_truth(pair["baseline_wall"])
    for a in offs:
        for b in offs:
            th = (cols + a) * dt
            zz = float(g["z_min_m"]) + (rows + b) * dz
            world = _cell_world(th, zz, surface, fitted)
            tt, tz, _ = true_frame.to_cylindrical(world)
            radial = true_change(tt, tz, pair)
            r, r_t, r_z, _ = wall_radius_jit(tt, tz, wall)
            truth_sum += radial / np.sqrt(1.0 + (r_t / r) ** 2 + r_z**2)
            touched |= radial != 0.0
    true = truth_sum / SUB**2
    got = change[observed]
    sig = significant[observed]
    big = np.abs(true) >= FOUND_M
    hit = sig & (np.sign(got) == np.sign(true))
    unchanged = ~touched
    # a true change is found when half its cells of 1 cm or more are
    found = []
    for p in pair["patches"]:
        if abs(p["change_m"]) < FOUND_M:
            continue
        cells = big & _in_patch(p["id"], pair, cols, rows, g, surface, fitted, true_frame)
        n = int(cells.sum())
        found.append({"id": p["id"], "status": p["status"], "change_m": p["change_m"],
                      "cells": n, "found": bool(n and hit[cells].mean() >= 0.5)})
    t_true = np.asarray(pair["transform"])
    t_got = np.asarray(info["transform"]["matrix"])
    at = _cell_world((cols[::50] + 0.5) * dt, float(g["z_min_m"]) + (rows[::50] + 0.5) * dz,
                     surface, fitted)
    dist_m, angle_deg = transform_error(t_got, t_true, at)
    return {
        "cells_observed": int(observed.sum()),
        "cells_changed_1cm": int(big.sum()),
        "recall_1cm": float(hit[big].mean()) if big.any() else float("nan"),
        "patches_1cm": len(found),
        "patches_found": sum(f["found"] for f in found),
        "patches": found,
        "false_significant": float(sig[unchanged].mean()) if unchanged.any() else float("nan"),
        "median_error_m": float(np.median(np.abs(got - true))),
        "median_error_changed_m": (float(np.median(np.abs(got[big] - true[big])))
                                   if big.any() else float("nan")),
        "transform_error_m": dist_m,
        "transform_error_deg": angle_deg,
        "alignment": info["alignment"],
    }


def _in_patch(pid: int, pair: Mapping[str, Any], cols: np.ndarray, rows: np.ndarray,
              g: Mapping[str, Any], surface: Any, fitted: AxisFrame,
              true_frame: AxisFrame) -> np.ndarray:
    """Cells whose centre falls in the footprint of patch ``pid`` (either wall)."""
    th = (cols + 0.5) * float(g["cell_theta_rad"])
    zz = float(g["z_min_m"]) + (rows + 0.5) * float(g["cell_z_m"])
    tt, tz, _ = true_frame.to_cylindrical(_cell_world(th, zz, surface, fitted))
    out = np.zeros(cols.size, dtype=bool)
    for key in ("current_wall", "baseline_wall"):
        for p in pair[key]["patches"]:
            if p["id"] != pid:
                continue
            r_c = float(np.hypot(*_cell_world(np.array([p["theta_rad"]]), np.array([p["z_m"]]),
                                              surface, true_frame)[0, :2]
                                 - np.asarray(true_frame.point)[:2]))
            dth = np.angle(np.exp(1j * (tt - p["theta_rad"])))
            out |= (np.abs(dth) * r_c < 0.5 * p["width_m"]) & (np.abs(tz - p["z_m"])
                                                                < 0.5 * p["height_m"])
    return out


#: a patch is expected to be a region in a campaign when its core depth is this many times the
#: repair depth (its edges taper; the map's noise makes a patch at the depth flicker)
ELIGIBLE_FACTOR = 1.3


def score_regions(change_url: str, baseline_url: str, change_truth: Mapping[str, Any],
                  baseline_truth: Mapping[str, Any], pair_index: int = 0) -> dict[str, Any]:
    """The region-change table of a change store against the truth's patches: each true patch
    is given the row of its kind whose centroid is nearest its centre (within half its smaller
    side, or 10 cm), and its status compared with the truth's (grown, stable, new, repaired).

    ``eligible`` patches are those deep enough (``ELIGIBLE_FACTOR`` times the baseline's repair
    depth) in every campaign the truth has them in, so that both tables should hold them; a
    shallower patch may rightly come out as ``new`` (it passed the depth only now)."""
    from furnace_wall.storage.changes import read_region_changes

    store = FurnaceStore.open(change_url)
    info = store.attrs["change"]
    pair_name = change_pairs(store)[0]
    rows = read_region_changes(store, pair_name)
    base = FurnaceStore.open(baseline_url)
    fitted = AxisFrame.from_dict(base.attrs["axis"])
    true_frame = AxisFrame.from_dict(baseline_truth["axis"])
    surface = surface_class(info["method"]).from_params(base.read_reference(info["method"]))
    min_depth = float(base.root[f"regions/{info['method']}"].attrs["min_depth_m"])
    pair = change_truth["pairs"][pair_index]
    geometry = {p["id"]: p for key in ("baseline_wall", "current_wall")
                for p in pair[key]["patches"]}
    out = []
    for p in pair["patches"]:
        g = geometry[p["id"]]
        # the patch centre in the fitted frame
        world = _cell_world(np.array([g["theta_rad"]]), np.array([g["z_m"]]), surface,
                            true_frame)
        th, z, _ = fitted.to_cylindrical(world)
        radius = float(surface.evaluate(th, z)[0][0])
        reach = max(0.5 * min(g["width_m"], g["height_m"]), 0.1)
        best, best_d = None, np.inf
        for r in rows:
            if r["kind"] != g["kind"]:
                continue
            d = math.hypot(radius * _wrap(r["centroid_theta_rad"] - float(th[0])),
                           r["centroid_z_m"] - float(z[0]))
            if d < reach and d < best_d:
                best, best_d = r, d
        depths = [abs(p[k]) for k in ("depth_baseline_m", "depth_current_m") if p[k] != 0.0]
        eligible = bool(depths) and min(depths) >= ELIGIBLE_FACTOR * min_depth
        out.append({"id": p["id"], "status": p["status"], "kind": g["kind"],
                    "depth_baseline_m": p["depth_baseline_m"],
                    "depth_current_m": p["depth_current_m"], "eligible": eligible,
                    "found": best is not None, "found_status": best["status"] if best else None,
                    "row": best["match"] if best else None})
    el = [o for o in out if o["eligible"]]
    matched_rows = {o["row"] for o in out if o["row"] is not None}
    return {
        "patches": out,
        "eligible": len(el),
        "eligible_found": sum(o["found"] for o in el),
        "status_agree": sum(o["found_status"] == o["status"] for o in el),
        "rows": len(rows),
        "rows_without_patch": len(rows) - len(matched_rows),
        "min_depth_m": min_depth,
    }


def _wrap(a: float) -> float:
    return float((a + math.pi) % (2 * math.pi) - math.pi)

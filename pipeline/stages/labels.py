"""The regions' label images: ``maps/<method>/labels/regions``, one task per band of every
method, after the regions are numbered (``furnace_wall.tasks.labels``).

Each task reads its band's columns of level 0 with a window reaching the widest region (plus
the region rule's halo) past it on each side, labels them, and writes its columns of every
level (level l takes every 2^l-th pixel of level 0, whole chunks: ``maps.label_chunks``). So
napari and other OME-Zarr viewers overlay the regions on the map, and a dashboard finds a
pixel's region by its id in the ``regions/<method>`` table. A region the window cannot hold
whole (wider than ``WINDOW_PIXELS`` allows, or a ring all the way round the wall) gets no ids.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.stages.regions import BAND_PIXELS, RegionsPlan, read_band
from furnace_wall.storage import maps
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.labels import region_labels, region_reach

#: pixels a label task's window holds at most (band and reach; ~20 bytes each at the peak, as
#: the regions stage's bands): a region wider than the window allows gets no ids
WINDOW_PIXELS = 2 * BAND_PIXELS

#: RGBA of each kind's ids in viewers (wearing red, scaffolding blue, half transparent)
KIND_RGBA = {"wearing": (230, 50, 40, 160), "scaffolding": (40, 90, 230, 160)}


def label_task(item: tuple[str, tuple[int, int]], store_url: str,
               plans: Mapping[str, RegionsPlan], tables: Mapping[str, Sequence[Mapping[str, Any]]],
               reach: Mapping[str, int]) -> int:
    """Label one band of one method and write it at every level; returns its labelled
    pixels."""
    method, (c0, c1) = item
    plan = plans[method]
    store = FurnaceStore.open(store_url, mode="r+")
    block = read_band(store, method, c0, c1, reach[method] + plan.rule.halo, plan.grid.n_theta)
    labels = region_labels(block, col0=c0, reach=reach[method], grid=plan.grid, rule=plan.rule,
                           records=tables[method])
    del block
    for level in range(len(maps.map_levels(store, method))):
        step = 1 << level
        start = -(-c0 // step)  # the first column of level l at or after c0
        maps.write_labels(store, method, level, start, labels[::step, start * step - c0::step])
    return int((labels > 0).sum())


def run_labels(store: FurnaceStore, runner: Runner, plans: Mapping[str, RegionsPlan],
               tables: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, int]:
    """Every method's label image; returns the labelled pixels of level 0 per method."""
    reach = {}
    for method, plan in plans.items():
        levels = maps.map_levels(store, method)
        chunk = int(maps.map_info(store, method).get("chunk", maps.MAP_CHUNK))
        colours = {int(r["id"]): KIND_RGBA[str(r["kind"])] for r in tables[method]}
        maps.create_labels(store, method, levels, chunk=chunk, colours=colours)
        widest_band = max(c1 - c0 for c0, c1 in plan.bands)
        room = (WINDOW_PIXELS // max(plan.grid.n_z, 1) - widest_band) // 2 - plan.rule.halo
        reach[method] = max(0, min(region_reach(tables[method], plan.grid, plan.rule), room))
    items = [(m, band) for m in plans for band in plans[m].bands]
    done = runner.map("labels", label_task, items, store.url, dict(plans), dict(tables), reach)
    out = dict.fromkeys(plans, 0)
    for (m, _band), n in zip(items, done, strict=True):
        out[m] += n
    return {f"labelled_pixels_{m}": n for m, n in out.items()}

"""Region outlines as GeoJSON: each stored region's footprint (its ids in the label image
``maps/<method>/labels/regions``) traced along the pixel edges (``furnace_wall.tasks.outlines``).

The coordinates are the map's own, not geographic: ``[theta_rad, z_m]`` (x = radians round
the axis, y = metres along it, the map frame of docs/design.md, contracts), with no CRS. A region
crossing theta = 0 is unrolled: its outline runs on past 2 pi (subtract 2 pi where a plot wants
[0, 2 pi)). Each feature's properties are the region's row of the regions table.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from furnace_wall.storage import maps
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.storage.tables import flat_region
from furnace_wall.tasks.outlines import mask_polygons
from furnace_wall.tasks.regions import RegionGrid


def _columns(grid: RegionGrid, record: dict[str, Any]) -> tuple[int, int]:
    """The region's first map column and its width in columns (unrolled across theta = 0)."""
    t0, _z0, t1, _z1 = record["bbox"]
    c0 = round(t0 / grid.pixel_theta_rad) % grid.n_theta
    c1 = round(t1 / grid.pixel_theta_rad)
    width = (c1 - c0) % grid.n_theta or grid.n_theta
    return c0, width


def region_feature(store: FurnaceStore, method: str, grid: RegionGrid,
                   record: dict[str, Any]) -> dict[str, Any]:
    """One region as a GeoJSON Feature (a Polygon, or a MultiPolygon of several parts; no
    geometry for a region without ids in the label image)."""
    _t0, z0, _t1, z1 = record["bbox"]
    r0 = round((z0 - grid.z_min_m) / grid.pixel_z_m)
    r1 = round((z1 - grid.z_min_m) / grid.pixel_z_m)
    c0, width = _columns(grid, record)
    cols = (c0 + np.arange(width)) % grid.n_theta
    labels = maps.read_labels(store, method, slice(r0, r1), cols)
    polygons = mask_polygons(labels == int(record["id"]))
    coords = [[[[(c0 + x) * grid.pixel_theta_rad, grid.z_min_m + (r0 + y) * grid.pixel_z_m]
                for x, y in ring] for ring in poly] for poly in polygons]
    # no ids: a region the label image could not hold whole (``stages.labels``)
    geometry = (None if not coords else {"type": "Polygon", "coordinates": coords[0]}
                if len(coords) == 1 else {"type": "MultiPolygon", "coordinates": coords})
    props = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in flat_region(record).items()}
    return {"type": "Feature", "id": int(record["id"]), "geometry": geometry,
            "properties": props}


def regions_geojson(store: FurnaceStore, method: str,
                    regions: list[dict[str, Any]]) -> dict[str, Any]:
    """The stored regions of ``method`` as a GeoJSON FeatureCollection of their outlines.

    Raises
    ------
    StoreError
        When the store has no label image for the method (a store made before it existed:
        run the regions stage again).
    """
    if "labels" not in store.root[f"maps/{method}"]:
        raise StoreError(f"{store.url}: maps/{method} has no label image of its regions (run "
                         "`furnace run` again to make it)")
    lv = maps.map_levels(store, method)[0]
    grid = RegionGrid(lv.n_z, lv.n_theta, lv.z_min_m, lv.pixel_z_m, lv.pixel_theta_rad)
    return {
        "type": "FeatureCollection",
        "name": f"regions/{method}",
        "coordinates": "map frame: [theta_rad, z_m], theta unrolled past 2 pi across theta = 0",
        "features": [region_feature(store, method, grid, r) for r in regions],
    }

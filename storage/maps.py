"""Difference-map pyramids in the store: ``maps/<method>`` as OME-Zarr 0.5 multiscales.

Each level ``l`` is a group ``maps/<method>/<l>`` holding ``difference`` (float32 metres, NaN =
not observed, dims ``("z", "theta")``, row 0 the lowest z) and the 1-D coordinates ``z``
(metres along the axis, pixel centres) and ``theta`` (radians, pixel centres), so
``xarray.open_zarr(store, group="maps/<method>/<l>")`` works as it is. Level l + 1 halves level l
(rounding up) until both sizes fit one 256 x 256 tile.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, BloscShuffle

from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore

MAP_CHUNK = 512
TILE = 256

#: the maps' codec: lz4 on the float32 bytes as they are. A map is about half NaN (pixels no
#: point fell in), whose runs lz4 finds as repeats of 4 bytes; the byte shuffle of the other bulk
#: arrays (``furnace_wall.storage.store.BULK_CODECS``) splits each NaN into 4 bytes of 4 planes and the noisy
#: low bytes of the differences in between break the runs: smaller chunks, decoded faster
#: (the tile server's reads: ``benchmarks/bench_tiles.py``)
MAP_CODECS = (BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.noshuffle),)


@dataclass(frozen=True, slots=True)
class MapLevel:
    """Geometry of one pyramid level (pixel sizes in metres along z, radians along theta)."""

    level: int
    n_z: int
    n_theta: int
    z_min_m: float
    pixel_z_m: float
    pixel_theta_rad: float

    def z_centers(self) -> np.ndarray:
        return self.z_min_m + (np.arange(self.n_z) + 0.5) * self.pixel_z_m

    def theta_centers(self) -> np.ndarray:
        return (np.arange(self.n_theta) + 0.5) * self.pixel_theta_rad


def level_geometry(
    shapes: Sequence[tuple[int, int]], *, z_min_m: float, pixel_z_m: float, pixel_theta_rad: float
) -> list[MapLevel]:
    return [
        MapLevel(lvl, int(nz), int(nt), float(z_min_m), pixel_z_m * 2**lvl,
                 pixel_theta_rad * 2**lvl)
        for lvl, (nz, nt) in enumerate(shapes)
    ]


def create_map(
    store: FurnaceStore,
    method: str,
    levels: Sequence[MapLevel],
    *,
    chunk: int = MAP_CHUNK,
    attrs: dict[str, Any] | None = None,
) -> None:
    """Create an empty pyramid (NaN everywhere) with coordinates and OME-Zarr metadata."""
    g = store.root.require_group(f"maps/{method}", overwrite=True)
    datasets = []
    for lv in levels:
        lg = g.require_group(str(lv.level))
        lg.create_array(
            "difference", shape=(lv.n_z, lv.n_theta), chunks=(chunk, chunk), dtype="f4",
            fill_value=np.nan, compressors=MAP_CODECS, dimension_names=("z", "theta"),
            attributes={"units": "m", "long_name": "difference along the reference normal",
                        "positive": "wearing (away from the axis)"},
        )
        z = lg.create_array("z", shape=(lv.n_z,), chunks=(lv.n_z,), dtype="f8",
                            dimension_names=("z",), attributes={"units": "m"})
        z[:] = lv.z_centers()
        t = lg.create_array("theta", shape=(lv.n_theta,), chunks=(lv.n_theta,), dtype="f8",
                            dimension_names=("theta",), attributes={"units": "rad"})
        t[:] = lv.theta_centers()
        datasets.append({
            "path": f"{lv.level}/difference",
            "coordinateTransformations": [
                {"type": "scale", "scale": [lv.pixel_z_m, lv.pixel_theta_rad]},
                {"type": "translation",
                 "translation": [lv.z_min_m + 0.5 * lv.pixel_z_m, 0.5 * lv.pixel_theta_rad]},
            ],
        })
    g.attrs.update({
        "ome": {
            "version": "0.5",
            "multiscales": [{
                "name": method,
                "axes": [{"name": "z", "type": "space", "unit": "meter"},
                         {"name": "theta", "type": "space"}],
                "datasets": datasets,
                "type": "nan-aware 2x2 mean",
            }],
        },
        "furnace_map": {
            "method": method,
            "levels": [{"level": lv.level, "shape": [lv.n_z, lv.n_theta],
                        "pixel_z_m": lv.pixel_z_m, "pixel_theta_rad": lv.pixel_theta_rad}
                       for lv in levels],
            "z_min_m": levels[0].z_min_m,
            "chunk": chunk,
            "tile": TILE,
            **(attrs or {}),
        },
    })


def map_info(store: FurnaceStore, method: str) -> dict[str, Any]:
    try:
        g = store.root[f"maps/{method}"]
    except KeyError as exc:
        raise StoreError(f"{store.url}: no map for method {method!r}") from exc
    return dict(g.attrs["furnace_map"])


def map_levels(store: FurnaceStore, method: str) -> list[MapLevel]:
    info = map_info(store, method)
    return [MapLevel(int(d["level"]), int(d["shape"][0]), int(d["shape"][1]),
                     float(info["z_min_m"]), float(d["pixel_z_m"]), float(d["pixel_theta_rad"]))
            for d in info["levels"]]


def difference_array(store: FurnaceStore, method: str, level: int) -> zarr.Array:
    try:
        return store.root[f"maps/{method}/{level}/difference"]  # type: ignore[return-value]
    except KeyError as exc:
        raise StoreError(f"{store.url}: no level {level} in maps/{method}") from exc


def write_block(store: FurnaceStore, method: str, level: int, row0: int, col0: int,
                block: np.ndarray) -> None:
    """Write a chunk-aligned block of a level (whole chunks, or up to the map's edge)."""
    arr = difference_array(store, method, level)
    # no copy of a float32 block (a band's level 0 is 14-34 MB: its copy was a fifth of a band
    # task)
    arr[row0:row0 + block.shape[0], col0:col0 + block.shape[1]] = np.asarray(block,
                                                                             dtype=np.float32)


def read_block(store: FurnaceStore, method: str, level: int, rows: slice,
               cols: slice) -> np.ndarray:
    return np.asarray(difference_array(store, method, level)[rows, cols])

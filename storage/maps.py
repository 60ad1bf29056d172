"""Difference-map pyramids in the store: ``maps/<method>`` as OME-Zarr 0.5 multiscales.

Each level ``l`` is a group ``maps/<method>/<l>`` holding ``difference`` (float32 metres, NaN =
not observed, dims ``("z", "theta")``, row 0 the lowest z; at level 0 filled between the
points, ``furnace_wall.tasks.fill``), at level 0 ``point_count`` (uint16 points per pixel, 0
where the difference is filled or NaN) and the 1-D coordinates ``z``
(metres along the axis, pixel centres) and ``theta`` (radians, pixel centres), so
``xarray.open_zarr(store, group="maps/<method>/<l>")`` works as it is. Level l + 1 halves level l
(rounding up) until both sizes fit one 256 x 256 tile.

Every chunk of ``difference`` is written, all-NaN ones included, and the map's ``furnace_map``
attribute says so (``every_chunk_written``): a chunk missing from a complete map is then lost
data, which readers (the tile server, ``furnace_wall.storage.map_chunks``) report as an error
instead of reading Zarr's fill value as "not observed". An all-NaN 512 x 512 chunk compresses
to well under 1 % of its raw MiB, so it costs little more than a file, and a map has few.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, BloscShuffle

from furnace_wall.storage.encoding import DENSE
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore

MAP_CHUNK = 512
TILE = 256
#: level 0's points per pixel (uint16, saturating), beside ``difference``
COUNT_ARRAY = "point_count"

#: the maps' codec: lz4 on the float32 bytes as they are. A map is about half NaN (pixels no
#: point fell in), whose runs lz4 finds as repeats of 4 bytes; the byte shuffle of the other bulk
#: arrays (``furnace_wall.storage.encoding.BULK_CODECS``) splits each NaN into 4 bytes of 4
#: planes and the noisy low bytes of the differences in between break the runs: smaller chunks,
#: decoded faster (the tile server's reads: ``benchmarks/bench_tiles.py``)
MAP_CODECS = (BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.noshuffle),)

#: ``furnace_map`` attribute of a map whose writer stores every chunk (see the module docstring)
EVERY_CHUNK_WRITTEN = "every_chunk_written"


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
        if lv.level == 0:
            lg.create_array(
                COUNT_ARRAY, shape=(lv.n_z, lv.n_theta), chunks=(chunk, chunk), dtype="u2",
                fill_value=0, compressors=MAP_CODECS, dimension_names=("z", "theta"),
                attributes={"units": "1", "long_name": "points measured in the pixel (0: its "
                            "difference is filled from the nearest measured pixel, or NaN)",
                            "valid_max": 65535},
            )
        write_coordinates(lg, lv)
        datasets.append(level_dataset(lv, "difference"))
    g.attrs.update({
        "ome": ome_multiscales(method, datasets, "nan-aware 2x2 mean"),
        "furnace_map": {
            "method": method,
            "levels": [{"level": lv.level, "shape": [lv.n_z, lv.n_theta],
                        "pixel_z_m": lv.pixel_z_m, "pixel_theta_rad": lv.pixel_theta_rad}
                       for lv in levels],
            "z_min_m": levels[0].z_min_m,
            "chunk": chunk,
            "tile": TILE,
            EVERY_CHUNK_WRITTEN: True,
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
    """Write a chunk-aligned block of a level (whole chunks, or up to the map's edge), all-NaN
    chunks included (``EVERY_CHUNK_WRITTEN``)."""
    arr = difference_array(store, method, level).with_config(DENSE)
    # no copy of a float32 block (a band's level 0 is tens of MB, and its copy a large part of
    # a band task: the map tasks in ``benchmarks/bench_profile.py``)
    arr[row0:row0 + block.shape[0], col0:col0 + block.shape[1]] = np.asarray(block,
                                                                             dtype=np.float32)


def write_counts(store: FurnaceStore, method: str, row0: int, col0: int,
                 block: np.ndarray) -> None:
    """Write a chunk-aligned block of level 0's point counts (uint16)."""
    try:
        arr = store.root[f"maps/{method}/0/{COUNT_ARRAY}"]
    except KeyError as exc:
        raise StoreError(f"{store.url}: no point counts in maps/{method}/0") from exc
    arr[row0:row0 + block.shape[0], col0:col0 + block.shape[1]] = np.asarray(block,
                                                                             dtype=np.uint16)


def read_measured_block(store: FurnaceStore, method: str, rows: slice,
                        cols: slice) -> np.ndarray:
    """A block of level 0 with NaN where no point was measured (``point_count`` 0): the map
    as rasterised, before it was filled between the points. A map written before point counts
    existed is returned as it is."""
    block = read_block(store, method, 0, rows, cols)
    try:
        counts = store.root[f"maps/{method}/0/{COUNT_ARRAY}"]
    except KeyError:
        return block
    return np.where(np.asarray(counts[rows, cols]) > 0, block, np.float32(np.nan))


def read_block(store: FurnaceStore, method: str, level: int, rows: slice,
               cols: slice) -> np.ndarray:
    return np.asarray(difference_array(store, method, level)[rows, cols])



def write_coordinates(lg: Any, lv: MapLevel) -> None:
    """The level group's pixel-centre coordinates: ``z`` (metres) and ``theta`` (radians)."""
    z = lg.create_array("z", shape=(lv.n_z,), chunks=(lv.n_z,), dtype="f8",
                        dimension_names=("z",), attributes={"units": "m"})
    z[:] = lv.z_centers()
    t = lg.create_array("theta", shape=(lv.n_theta,), chunks=(lv.n_theta,), dtype="f8",
                        dimension_names=("theta",), attributes={"units": "rad"})
    t[:] = lv.theta_centers()


def level_dataset(lv: MapLevel, array: str) -> dict[str, Any]:
    """A level's OME-Zarr multiscales dataset entry: its array and pixel-centre transform."""
    return {
        "path": f"{lv.level}/{array}",
        "coordinateTransformations": [
            {"type": "scale", "scale": [lv.pixel_z_m, lv.pixel_theta_rad]},
            {"type": "translation",
             "translation": [lv.z_min_m + 0.5 * lv.pixel_z_m, 0.5 * lv.pixel_theta_rad]},
        ],
    }


def ome_multiscales(name: str, datasets: list[dict[str, Any]], kind: str) -> dict[str, Any]:
    """The ``ome`` attribute of a multiscale image in the map frame (z metres, theta)."""
    return {
        "version": "0.5",
        "multiscales": [{
            "name": name,
            "axes": [{"name": "z", "type": "space", "unit": "meter"},
                     {"name": "theta", "type": "space"}],
            "datasets": datasets,
            "type": kind,
        }],
    }

# ---------------------------------------------------------------------------- label images
#: the OME-Zarr label image of the regions' ids beside each map (``maps/<method>/labels/``)
LABELS = "regions"
LABEL_ARRAY = "region_id"


def label_chunks(level: int, chunk: int) -> tuple[int, int]:
    """Chunk shape of label level ``level``: a band of whole level-0 chunk columns is whole
    chunks at every level (level l takes every 2^l-th pixel)."""
    return (chunk, max(1, chunk >> level))


def create_labels(store: FurnaceStore, method: str, levels: Sequence[MapLevel], *,
                  chunk: int, colours: dict[int, tuple[int, int, int, int]]) -> None:
    """Create ``maps/<method>/labels/regions`` (OME-Zarr 0.5 ``labels`` and ``image-label``)
    with the map's levels, int32 ids, 0 = no region; ``colours`` maps id -> RGBA.

    Level l is the array ``<l>/region_id`` (every 2^l-th pixel of level 0), a group a level as
    the map's ``<l>/difference``: arrays of one group with one dimension name of two sizes are
    no xarray Dataset, so ``xarray.open_datatree`` of the store would fail on a group of
    levels."""
    g = store.root.require_group(f"maps/{method}/labels", overwrite=True)
    g.attrs["ome"] = {"version": "0.5", "labels": [LABELS]}
    lg = g.require_group(LABELS)
    datasets = []
    base = levels[0]
    for lv in levels:
        sub = lg.require_group(str(lv.level))
        sub.create_array(LABEL_ARRAY, shape=(lv.n_z, lv.n_theta),
                         chunks=label_chunks(lv.level, chunk), dtype="i4", fill_value=0,
                         compressors=MAP_CODECS, dimension_names=("z", "theta"),
                         attributes={"long_name": "region id (the regions/<method> table), "
                                     "0 = none"})
        # every 2^l-th pixel of level 0: its pixel centres are level 0's
        datasets.append({
            "path": f"{lv.level}/{LABEL_ARRAY}",
            "coordinateTransformations": [
                {"type": "scale", "scale": [lv.pixel_z_m, lv.pixel_theta_rad]},
                {"type": "translation",
                 "translation": [base.z_min_m + 0.5 * base.pixel_z_m,
                                 0.5 * base.pixel_theta_rad]},
            ],
        })
    lg.attrs["ome"] = {
        **ome_multiscales(LABELS, datasets, "every 2^l-th pixel"),
        "image-label": {
            "version": "0.5",
            "colors": [{"label-value": int(k), "rgba": [int(c) for c in v]}
                       for k, v in sorted(colours.items())],
            "source": {"image": "../../"},
        },
    }


def write_labels(store: FurnaceStore, method: str, level: int, col0: int,
                 block: np.ndarray) -> None:
    """Write a full-height block of label level ``level`` from column ``col0`` (whole chunks,
    ``label_chunks``)."""
    try:
        arr = store.root[f"maps/{method}/labels/{LABELS}/{level}/{LABEL_ARRAY}"]
    except KeyError as exc:
        raise StoreError(f"{store.url}: no label level {level} in maps/{method}") from exc
    arr[:, col0:col0 + block.shape[1]] = np.asarray(block, dtype=np.int32)


def read_labels(store: FurnaceStore, method: str, rows: slice, cols: np.ndarray) -> np.ndarray:
    """Level 0 of the label image at ``rows`` and the map columns ``cols`` (in order, runs of
    consecutive columns read as blocks)."""
    try:
        arr = store.root[f"maps/{method}/labels/{LABELS}/0/{LABEL_ARRAY}"]
    except KeyError as exc:
        raise StoreError(f"{store.url}: no label image in maps/{method}") from exc
    cols = np.asarray(cols, dtype=np.int64)
    if cols.size == 0:
        return np.zeros((rows.stop - rows.start, 0), dtype=np.int32)
    breaks = np.flatnonzero(np.diff(cols) != 1) + 1
    parts = [np.asarray(arr[rows, int(cols[a]):int(cols[e - 1]) + 1])
             for a, e in zip(np.r_[0, breaks], np.r_[breaks, cols.size], strict=True)]
    return np.concatenate(parts, axis=1)

"""Change stores: ``changes/<pair>`` OME-Zarr 0.5 multiscales of the change between campaigns.

A change store is a furnace store (it carries the same marker, ``format_version``) whose root
attribute ``change`` says which campaigns it compares. Each level ``l`` of ``changes/<pair>`` is
a group holding, with dims ``("z", "theta")`` and the 1-D coordinates ``z`` (metres) and
``theta`` (radians) of the cell centres in the baseline's map frame, as the maps:

- ``change`` float32 metres, current minus baseline along the reference normal, + = the wall
  moved away from the axis (wearing); NaN where a campaign has too few points;
- ``lod`` float32 metres, the level of detection;
- ``significant`` uint8, 1 where |change| > lod;
- ``rate`` float32 metres per year, when both campaigns are dated.

Level l + 1 halves level l (NaN-aware 2 x 2 mean of change, lod and rate; significance
recomputed from them) until both sizes fit one 256 x 256 tile.

``regions/<pair>`` is the table of regions across the two campaigns (one 1-D array a column of
``storage.tables.MATCH_COLUMNS`` along ``match``; ``xarray.open_zarr(store,
group="regions/<pair>").to_dataframe()`` is the table), its attribute ``matches`` the same rows
as records and ``settings`` how they were matched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from furnace_wall.storage.encoding import DENSE, fs_and_path
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.maps import (
    MAP_CODECS,
    TILE,
    MapLevel,
    level_dataset,
    ome_multiscales,
    write_coordinates,
)
from furnace_wall.storage.store import FurnaceStore, store_exists
from furnace_wall.storage.tables import MATCH_COLUMNS, MATCH_DIM, read_table, write_table

CHANGE_CHUNK = 512
_ARRAYS = {
    "change": ("f4", np.nan, {"units": "m", "long_name": "change along the reference normal",
                              "positive": "wearing (the wall moved away from the axis)"}),
    "lod": ("f4", np.nan, {"units": "m", "long_name": "level of detection (95 %)"}),
    "significant": ("u1", 0, {"long_name": "1 where |change| > lod"}),
    "rate": ("f4", np.nan, {"units": "m/year", "long_name": "change per year"}),
}


def write_change(store: FurnaceStore, pair: str, levels: Sequence[MapLevel],
                 arrays: Sequence[Mapping[str, np.ndarray]], attrs: Mapping[str, Any]) -> None:
    """Write ``changes/<pair>``: one mapping of arrays (``change``, ``lod``, ``significant``
    and, optionally, ``rate``; shaped as the level) per level, and the pair's attributes."""
    g = store.root.require_group(f"changes/{pair}", overwrite=True)
    datasets = []
    for lv, level_arrays in zip(levels, arrays, strict=True):
        lg = g.require_group(str(lv.level))
        for name, values in level_arrays.items():
            dtype, fill, meta = _ARRAYS[name]
            a = lg.create_array(name, shape=(lv.n_z, lv.n_theta),
                                chunks=(CHANGE_CHUNK, CHANGE_CHUNK), dtype=dtype,
                                fill_value=fill, compressors=MAP_CODECS,
                                dimension_names=("z", "theta"), attributes=meta)
            a.with_config(DENSE)[:, :] = np.asarray(values, dtype=dtype)
        write_coordinates(lg, lv)
        datasets.append(level_dataset(lv, "change"))
    g.attrs.update({
        "ome": ome_multiscales(pair, datasets, "nan-aware 2x2 mean"),
        "furnace_change": {
            "levels": [{"level": lv.level, "shape": [lv.n_z, lv.n_theta],
                        "pixel_z_m": lv.pixel_z_m, "pixel_theta_rad": lv.pixel_theta_rad}
                       for lv in levels],
            "z_min_m": levels[0].z_min_m, "tile": TILE, **dict(attrs)},
    })


def read_change(store: FurnaceStore, pair: str, level: int = 0) -> dict[str, np.ndarray]:
    """The arrays of one level of ``changes/<pair>`` (NumPy, whole)."""
    g = store.root[f"changes/{pair}/{level}"]
    return {name: np.asarray(g[name][...]) for name in g.array_keys()}  # type: ignore[union-attr]


def write_region_changes(store: FurnaceStore, pair: str, rows: Sequence[Mapping[str, Any]],
                         settings: Mapping[str, Any]) -> None:
    """Write the table of regions across the pair, ``regions/<pair>``."""
    g = store.root.require_group(f"regions/{pair}", overwrite=True)
    write_table(g, MATCH_COLUMNS, rows, MATCH_DIM)
    g.attrs.update({"matches": [_json_row(r) for r in rows], "settings": dict(settings)})


def read_region_changes(store: FurnaceStore, pair: str) -> list[dict[str, Any]]:
    """The rows of ``regions/<pair>`` (:data:`~furnace_wall.storage.tables.MATCH_COLUMNS`).

    Raises
    ------
    StoreError
        When the change store has no region table for the pair (compared without regions).
    """
    try:
        g = store.root[f"regions/{pair}"]
    except KeyError:
        raise StoreError(f"{store.url}: no region table for {pair} (a store compared before "
                         "regions were matched, or without the regions stage)") from None
    return read_table(g, MATCH_COLUMNS)  # type: ignore[arg-type]


def _json_row(row: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for c in MATCH_COLUMNS:
        v = row.get(c.name)
        if isinstance(v, float | np.floating):
            v = float(v) if np.isfinite(v) else None
        elif isinstance(v, np.integer):
            v = int(v)
        out[c.name] = v
    return out


def change_pairs(store: FurnaceStore) -> list[str]:
    """The pairs a change store holds."""
    if "changes" not in store.root:
        return []
    return sorted(store.root["changes"].group_keys())  # type: ignore[union-attr]


def path_exists(url: str) -> bool:
    """Whether anything (a store, a file, a folder) is at ``url``."""
    fs, path = fs_and_path(url)
    return bool(fs.exists(path))


def check_out(url: str, *, force: bool) -> None:
    """Refuse an ``--out`` that holds something other than a furnace store, or a furnace
    store without ``force`` (the service replaces only its own stores)."""
    if not path_exists(url):
        return
    if not store_exists(url):
        raise StoreError(f"{url}: exists and is not a furnace store; refusing to replace it")
    FurnaceStore.open(url)  # raises when it is a Zarr group of something else
    if not force:
        raise StoreError(f"{url}: a store exists already (use --force to replace it)")


def publish_store(src: str, dst: str) -> None:
    """Move a complete store from its temporary place to ``dst`` (absent)."""
    fs, a = fs_and_path(src)
    _, b = fs_and_path(dst)
    fs.mv(a, b, recursive=True)

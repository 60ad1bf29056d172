"""The furnaces a tile server serves: ids, read-only store handles, map sources and versions.

The registry is built once from the store paths or URLs given on the command line. A furnace id is
the store folder's name without ``.zarr`` (``/data/bf7-2026.zarr`` -> ``bf7-2026``), with any
character outside ``[A-Za-z0-9._-]`` replaced by ``-``; a repeated id gets ``-2``, ``-3``, ... in
the order given. Requests name furnaces and methods only by these ids, looked up in dictionaries:
no request text ever becomes a path.

Each furnace's content version is the root attribute ``content_version`` (set by the pipeline
when a run finishes), or else a hash of the root attributes and the maps' metadata. A furnace
re-reads its root attributes at most every ``refresh_s`` seconds when asked for; a new version
re-reads its maps, and since cache keys and ETags carry the version, nothing stale is served.
"""

from __future__ import annotations

import hashlib
import json
import logging
import posixpath
import re
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from furnace_wall.pipeline.server.tiles import MapArray, TileGrid
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.maps import difference_array, map_info, map_levels
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts

log = logging.getLogger(__name__)

__all__ = ["Furnace", "FurnaceRegistry", "MapSource", "furnace_ids"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _base_id(url: str) -> str:
    path = str(url).split("://", 1)[-1].rstrip("/\\")
    name = posixpath.basename(path.replace("\\", "/"))
    if name.lower().endswith(".zarr"):
        name = name[: -len(".zarr")]
    name = _UNSAFE.sub("-", name).strip("-.")
    return name or "furnace"


def furnace_ids(urls: Sequence[str]) -> list[str]:
    """The furnace id of each store, in order (duplicates suffixed ``-2``, ``-3``, ...)."""
    seen: set[str] = set()
    out = []
    for url in urls:
        base = _base_id(url)
        fid, n = base, 1
        while fid in seen:
            n += 1
            fid = f"{base}-{n}"
        seen.add(fid)
        out.append(fid)
    return out


@dataclass(frozen=True, slots=True)
class MapSource:
    """One method's pyramid in one furnace store, as of one content version."""

    furnace_id: str
    method: str
    version: str
    grid: TileGrid
    arrays: tuple[MapArray, ...] = field(repr=False)  # per level, level 0 first
    regions: tuple[dict[str, Any], ...] = field(repr=False)
    attrs: dict[str, Any] = field(repr=False)

    def cache_key(self, level: int) -> tuple[str, str, str, int]:
        return (self.furnace_id, self.method, self.version, level)

    def describe(self) -> dict[str, Any]:
        """The map's geometry and tile grid, as the API and the viewer see them."""
        g = self.grid
        base, top = g.levels[0], g.top
        return {
            "method": self.method,
            "shape": [base.n_z, base.n_theta],
            "pixel_z_m": base.pixel_z_m,
            "pixel_theta_rad": base.pixel_theta_rad,
            "z_min_m": g.z_min_m,
            "z_max_m": g.z_max_m,
            "theta_max_rad": base.n_theta * base.pixel_theta_rad,
            "levels": [{"level": m.level, "shape": [m.n_z, m.n_theta],
                        "pixel_z_m": m.pixel_z_m, "pixel_theta_rad": m.pixel_theta_rad}
                       for m in g.levels],
            "tiles": {
                "size": 256,
                "max_zoom": g.max_zoom,
                "zoom0_rows": top.n_z,
                "zoom0_cols": top.n_theta,
                "z_top_m": g.z_top_m,
                "unit_z_m": top.pixel_z_m,
                "unit_theta_rad": top.pixel_theta_rad,
            },
            "n_regions": len(self.regions),
        }


def _content_version(store: FurnaceStore, methods: Sequence[str]) -> str:
    attrs = store.attrs
    version = attrs.get("content_version")
    if version is not None:
        return str(version)
    h = hashlib.sha256(json.dumps(attrs, sort_keys=True, default=str).encode())
    for method in methods:
        h.update(json.dumps(dict(store.root[f"maps/{method}"].attrs), sort_keys=True,
                            default=str).encode())
    return "h-" + h.hexdigest()[:24]


def _mean_radius(segments: Any) -> float | None:
    try:
        segs = segments_from_dicts(segments)
    except (TypeError, ValueError, KeyError):
        return None
    z = np.linspace(segs[0].z_min, segs[-1].z_max, 257)
    r, _ = profile_radius(segs, z)
    return float(np.mean(r))


@dataclass(frozen=True, slots=True)
class _Snapshot:
    version: str
    maps: dict[str, MapSource]
    frame: dict[str, Any]


class Furnace:
    """One served store: its id, read-only handle and current maps (refreshed when it changes)."""

    def __init__(self, furnace_id: str, url: str, *, refresh_s: float = 10.0) -> None:
        self.id = furnace_id
        self.url = str(url)
        self.refresh_s = float(refresh_s)
        self._lock = threading.Lock()
        self._checked = time.monotonic()
        self._snap = self._load(FurnaceStore.open(self.url, mode="r"))

    def _load(self, store: FurnaceStore) -> _Snapshot:
        if store.writable:  # pragma: no cover - FurnaceStore.open(mode="r") guarantees it
            raise StoreError(f"{self.url}: the tile server opens stores read-only")
        methods = store.methods()
        version = _content_version(store, methods)
        maps: dict[str, MapSource] = {}
        for method in methods:
            try:
                grid = TileGrid.from_levels(map_levels(store, method))
            except ValueError as exc:
                raise StoreError(f"{self.url}: maps/{method}: {exc}") from exc
            arrays = tuple(difference_array(store, method, m.level) for m in grid.levels)
            for m, a in zip(grid.levels, arrays, strict=True):
                if tuple(a.shape) != (m.n_z, m.n_theta):
                    raise StoreError(f"{self.url}: maps/{method}/{m.level}: shape {a.shape} "
                                     f"is not the recorded {(m.n_z, m.n_theta)}")
            regions: list[dict[str, Any]] = []
            if f"regions/{method}" in store.root:
                regions = list(store.root[f"regions/{method}"].attrs.get("regions", []))
            maps[method] = MapSource(self.id, method, version, grid, arrays, tuple(regions),
                                     map_info(store, method))
        attrs = store.attrs
        frame = {
            "axis": attrs.get("axis"),
            "segments": attrs.get("segments", []),
            "radius_m": _mean_radius(attrs.get("segments", [])),
        }
        return _Snapshot(version, maps, frame)

    def _refresh_if_due(self) -> None:
        now = time.monotonic()
        if now - self._checked < self.refresh_s:
            return
        with self._lock:
            if now - self._checked < self.refresh_s:
                return
            self._checked = now
            try:
                store = FurnaceStore.open(self.url, mode="r")
                if _content_version(store, store.methods()) != self._snap.version:
                    self._snap = self._load(store)
                    log.info("furnace %s: new content version %s", self.id, self._snap.version)
            except Exception:  # keep serving the version we have; say why once per check
                log.warning("furnace %s: cannot re-read %s", self.id, self.url, exc_info=True)

    def snapshot(self) -> _Snapshot:
        """The current version, maps and frame (re-read when due and changed)."""
        self._refresh_if_due()
        return self._snap

    def describe(self) -> dict[str, Any]:
        snap = self.snapshot()
        return {
            "id": self.id,
            "content_version": snap.version,
            "methods": sorted(snap.maps),
            "maps": {m: src.describe() for m, src in sorted(snap.maps.items())},
            "frame": snap.frame,
        }


class FurnaceRegistry:
    """The furnaces a server was started with, by id.

    Parameters
    ----------
    stores : sequence of str
        Store paths or fsspec URLs, opened read-only now (a missing or broken store raises
        ``StoreError`` at start-up, not at the first request).
    refresh_s : float
        How often (seconds) a furnace re-checks its content version when asked for.
    """

    def __init__(self, stores: Sequence[str], *, refresh_s: float = 10.0) -> None:
        ids = furnace_ids(stores)
        self._furnaces = {fid: Furnace(fid, url, refresh_s=refresh_s)
                          for fid, url in zip(ids, stores, strict=True)}

    def ids(self) -> list[str]:
        return list(self._furnaces)

    def get(self, furnace_id: str) -> Furnace | None:
        """The furnace with this id, or None (ids are dictionary keys, never paths)."""
        return self._furnaces.get(furnace_id)

    def __len__(self) -> int:
        return len(self._furnaces)

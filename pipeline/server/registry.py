"""The furnaces a tile server serves: ids, read-only store handles, map sources and versions.

The registry is built once from the store paths or URLs given on the command line. A furnace id is
the store folder's name without ``.zarr`` (``/data/bf7-2026.zarr`` -> ``bf7-2026``), with any
character outside ``[A-Za-z0-9._-]`` replaced by ``-``; a repeated id gets ``-2``, ``-3``, ... in
the order given. Requests name furnaces and methods only by these ids, looked up in dictionaries:
no request text ever becomes a path.

Each furnace's content version is the root attribute ``content_version`` (a run id the
pipeline writes when a run finishes), or else a hash of the root attributes and the maps'
metadata: it names the run whose maps are served, and ETags carry it. A map is served once its
store records the ``raster`` stage complete (so a run in progress, a ``--force`` rerun say, is
never served half-written).

A furnace re-reads its root attributes at most every ``refresh_s`` seconds when asked for (at
once after a chunk read failed):

- a new version re-reads its maps;
- a store that is gone makes the furnace unavailable (the API answers 404 for it), and a store
  that cannot be read makes it unavailable too (503), until a later check reads it again;
- every (re)load gets a new ``load_id`` in the chunk cache's keys, so a store that comes back
  (restored, or replaced by another run) never gets a chunk cached from before.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import math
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
from furnace_wall.storage.map_chunks import LevelChunks
from furnace_wall.storage.maps import map_info, map_levels
from furnace_wall.storage.metadata_check import broken_metadata
from furnace_wall.storage.store import FurnaceStore, store_exists
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts

log = logging.getLogger(__name__)

__all__ = ["Furnace", "FurnaceRegistry", "MapSource", "furnace_ids"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")

#: the stage after which a store's maps are complete (``furnace_wall.pipeline.job.STAGES``)
MAPS_STAGE = "raster"

_LOADS = itertools.count(1)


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
    load_id: int = 0  # which load of the store this is (cache keys only, never ETags)
    #: "difference" (a run's map) or "change" (a change store's change between campaigns)
    layer: str = "difference"
    #: per level, the change layer's ``significant`` arrays (empty for a difference map)
    significant: tuple[MapArray, ...] = field(default=(), repr=False)

    def cache_key(self, level: int) -> tuple[str, str, str, int, int]:
        return (self.furnace_id, self.method, self.version, self.load_id, level)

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
            "layer": self.layer,
            **({"change": {k: self.attrs.get(k) for k in ("pair", "baseline", "current",
                                                          "dates", "years")}}
               if self.layer == "change" else {}),
        }


#: the stage that completes a change store (``furnace compare``), and the method name its
#: change layer is served under
CHANGE_STAGE = "compare"
CHANGE_METHOD = "change"


def served_methods(store: FurnaceStore) -> list[str]:
    """The methods whose maps are complete (none while the maps stage has not finished); a
    complete change store has the one ``change`` layer."""
    if "change" in store.attrs:
        return [CHANGE_METHOD] if store.is_complete(CHANGE_STAGE) else []
    return store.methods() if store.is_complete(MAPS_STAGE) else []


def _change_source(store: FurnaceStore, furnace_id: str, version: str, load_id: int,
                   url: str) -> MapSource:
    """The change layer of a change store: its pair's pyramid of ``change`` and
    ``significant``."""
    from furnace_wall.storage.changes import change_pairs
    from furnace_wall.storage.maps import MapLevel

    pairs = change_pairs(store)
    if not pairs:
        raise StoreError(f"{url}: a change store without changes/")
    pair = pairs[0]
    g = store.root[f"changes/{pair}"]
    meta = dict(g.attrs.get("furnace_change", {}))
    z_min = float(meta.get("z_min_m", 0.0))
    try:
        levels = [MapLevel(int(lv["level"]), int(lv["shape"][0]), int(lv["shape"][1]), z_min,
                           float(lv["pixel_z_m"]), float(lv["pixel_theta_rad"]))
                  for lv in meta.get("levels", [])]
        grid = TileGrid.from_levels(levels)
    except (KeyError, TypeError, ValueError) as exc:
        raise StoreError(f"{url}: changes/{pair}: {exc}") from exc
    change = tuple(g[f"{m.level}/change"] for m in grid.levels)
    significant = tuple(g[f"{m.level}/significant"] for m in grid.levels)
    for m, a in zip(grid.levels, change, strict=True):
        if tuple(a.shape) != (m.n_z, m.n_theta):
            raise StoreError(f"{url}: changes/{pair}/{m.level}: shape {a.shape} is not the "
                             f"recorded {(m.n_z, m.n_theta)}")
    info = dict(store.attrs.get("change", {}))
    return MapSource(furnace_id, CHANGE_METHOD, version, grid, change, (), info, load_id,
                     layer="change", significant=significant)


def _content_version(store: FurnaceStore, methods: Sequence[str]) -> str:
    attrs = store.attrs
    version = attrs.get("content_version")
    if version is not None:
        return str(version)
    h = hashlib.sha256(json.dumps(attrs, sort_keys=True, default=str).encode())
    for method in methods:
        if method == CHANGE_METHOD and "change" in attrs:
            continue  # a change store: its root attributes name the change it holds
        h.update(json.dumps(dict(store.root[f"maps/{method}"].attrs), sort_keys=True,
                            default=str).encode())
    return "h-" + h.hexdigest()[:24]


def _unreadable(url: str, exc: BaseException) -> StoreError:
    """A ``StoreError`` for a store whose metadata failed to load, naming the broken file when
    one is (Zarr reports a cut inner ``zarr.json`` as a bare JSON error)."""
    found = broken_metadata(url)
    if found is not None:
        return StoreError(f"{found[0]}: {found[1]}")
    if isinstance(exc, StoreError):
        return exc
    return StoreError(f"{url}: cannot read the store: {type(exc).__name__}: {exc}")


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


#: why a furnace is not served: its store is gone (404), or cannot be read (503)
GONE = "gone"
UNREADABLE = "unreadable"


class Furnace:
    """One served store: its id, read-only handle and current maps (refreshed when it changes).

    Raises
    ------
    StoreError
        At construction, when the store is missing or its metadata cannot be read (naming the
        file).
    """

    def __init__(self, furnace_id: str, url: str, *, refresh_s: float = 10.0) -> None:
        self.id = furnace_id
        self.url = str(url)
        self.refresh_s = float(refresh_s)
        self._lock = threading.Lock()
        self._checked = time.monotonic()
        self._problem: str | None = None
        self._snap: _Snapshot | None = self._open_and_load()

    def _open_and_load(self) -> _Snapshot:
        try:
            return self._load(FurnaceStore.open(self.url, mode="r"))
        except Exception as exc:
            if not store_exists(self.url):
                raise StoreError(f"{self.url}: no furnace store there") from exc
            raise _unreadable(self.url, exc) from exc

    def _load(self, store: FurnaceStore) -> _Snapshot:
        if store.writable:  # pragma: no cover - FurnaceStore.open(mode="r") guarantees it
            raise StoreError(f"{self.url}: the tile server opens stores read-only")
        methods = served_methods(store)
        version = _content_version(store, methods)
        load_id = next(_LOADS)
        maps: dict[str, MapSource] = {}
        if methods == [CHANGE_METHOD] and "change" in store.attrs:
            maps[CHANGE_METHOD] = _change_source(store, self.id, version, load_id, self.url)
            methods = []
        for method in methods:
            try:
                grid = TileGrid.from_levels(map_levels(store, method))
            except ValueError as exc:
                raise StoreError(f"{self.url}: maps/{method}: {exc}") from exc
            arrays = tuple(LevelChunks(store, method, m.level) for m in grid.levels)
            for m, a in zip(grid.levels, arrays, strict=True):
                if tuple(a.shape) != (m.n_z, m.n_theta):
                    raise StoreError(f"{self.url}: maps/{method}/{m.level}: shape {a.shape} "
                                     f"is not the recorded {(m.n_z, m.n_theta)}")
            regions: list[dict[str, Any]] = []
            if f"regions/{method}" in store.root:
                regions = list(store.root[f"regions/{method}"].attrs.get("regions", []))
            maps[method] = MapSource(self.id, method, version, grid, arrays, tuple(regions),
                                     map_info(store, method), load_id)
        attrs = store.attrs
        frame = {
            "axis": attrs.get("axis"),
            "segments": attrs.get("segments", []),
            "radius_m": _mean_radius(attrs.get("segments", [])),
        }
        if "change" in attrs and frame["radius_m"] is None:
            # a change store: the baseline's mean radius, as its change grid was planned
            g = attrs["change"].get("grid", {})
            with contextlib.suppress(KeyError, TypeError, ValueError):
                frame["radius_m"] = float(g["cell_z_m"]) * int(g["n_theta"]) / (2 * math.pi)
        return _Snapshot(version, maps, frame)

    def _refresh_if_due(self) -> None:
        now = time.monotonic()
        if now - self._checked < self.refresh_s:
            return
        with self._lock:
            if now - self._checked < self.refresh_s:
                return
            self._checked = now
            self._refresh()

    def _refresh(self) -> None:
        if not store_exists(self.url):
            if self._problem != GONE:
                log.error("furnace %s: the store %s is gone; answering 404 until it is back",
                          self.id, self.url)
            self._snap, self._problem = None, GONE
            return
        try:
            store = FurnaceStore.open(self.url, mode="r")
            version = _content_version(store, served_methods(store))
            if self._snap is None or version != self._snap.version:
                self._snap = self._load(store)
                log.info("furnace %s: serving content version %s", self.id, version)
            self._problem = None
        except Exception as exc:  # a store being replaced, or damaged: not served meanwhile
            if self._problem != UNREADABLE:
                log.error("furnace %s: cannot read %s (%s); answering 503 until it can be read",
                          self.id, self.url, _unreadable(self.url, exc))
            self._snap, self._problem = None, UNREADABLE

    def recheck(self) -> None:
        """Re-read the store at the next request (after a chunk of it could not be read)."""
        self._checked = -math.inf

    def snapshot(self) -> _Snapshot | None:
        """The current version, maps and frame (re-read when due and changed), or None while
        the store is gone or unreadable (``problem`` says which)."""
        self._refresh_if_due()
        return self._snap

    @property
    def problem(self) -> str | None:
        """``GONE``, ``UNREADABLE`` or None (served)."""
        return self._problem

    @property
    def available(self) -> bool:
        """Whether the furnace is served, as of its last check (no I/O)."""
        return self._snap is not None

    def describe(self, snap: _Snapshot) -> dict[str, Any]:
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

    def available(self) -> int:
        """How many furnaces are served, as of their last checks (no I/O)."""
        return sum(1 for f in self._furnaces.values() if f.available)

    def __len__(self) -> int:
        return len(self._furnaces)

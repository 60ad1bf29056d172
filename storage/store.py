"""The furnace store: one Zarr v3 hierarchy per furnace and campaign (docs/design.md, contracts).

Layout::

    /                      attrs: job, software, axis, segments, stages, fingerprint
    points/<k>/xyz         (columns, rows, 3) float32 metres from the group's ``origin``
                           attribute (world = origin + xyz in float64), NaN = missing return
    points/<k>/intensity   (columns, rows) float32
    points/<k>/rgb         (columns, rows, 3) uint8, when the scan has colours
    sections/xyz           (n, 3) float32 metres from the group's ``origin`` attribute (as
                           points/), CSR by plane (see ``offsets``)
    sections/plane         (n,) int32 plane index i; the plane's height is (k0 + i) * interval_m
    sections/scan          (n,) int16 scan index k
    sections/offsets       (planes + 1,) int64
    references/<method>    attrs: the fitted parameters
    maps/<method>/<level>  OME-Zarr 0.5 multiscales (``furnace_wall.storage.maps``)
    _staging/<key>/        scratch of the shuffles between stages (raw arrays + meta.json, not
                           Zarr), removed when the stage that reads them ends

Every array is written in whole chunks, each by exactly one task. The root ``stages``
attribute is written by the driver only, after every task of a stage has finished, so a store
whose stage is not listed there is never read as complete.
"""

from __future__ import annotations

import json
import logging
import math
import os
import posixpath
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import fsspec
import numpy as np
import zarr
from zarr.codecs import BloscCodec, BloscShuffle

from furnace_wall.storage.errors import StoreError

log = logging.getLogger(__name__)

#: 2: points/<k>/xyz as float32 offsets from the scan's origin (1: float64 world metres)
FORMAT_VERSION = 2

#: fast codecs for bulk float data (the v3 default zstd is 3-6x slower: benchmarks/README.md)
BULK_CODECS = (BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.shuffle),)
#: the stored points: float32 offsets from a per-scan origin, the scan's registration translation
#: to the millimetre (a scanner sees at most tens of metres, where a float32 offset is within 2 um
#: of the parsed float64; PTX text holds 1 um). lz4 does little for noisy float64 mantissas: a
#: 1.7 M point chunk of float64 world metres was 20.1 MB, written in 83 ms and read in 153 ms
#: (one codec thread); as float32 offsets it is 15.0 MB, 42 ms and 20 ms.
POINT_DTYPE = np.float32


def registration_origin(matrix: np.ndarray) -> tuple[float, float, float]:
    """The origin of a scan's stored points: the translation of its registration matrix
    (world = [x y z 1] . M), rounded to the millimetre."""
    t = np.round(np.asarray(matrix, dtype=np.float64).reshape(4, 4)[3, :3], 3)
    return (float(t[0]), float(t[1]), float(t[2]))


def to_stored(xyz: np.ndarray, origin: Sequence[float]) -> np.ndarray:
    """World points (..., 3) float64 as ``points/<k>/xyz`` stores them (the float64 difference
    rounded to float32, in one pass)."""
    out = np.empty(np.shape(xyz), dtype=POINT_DTYPE)
    np.subtract(xyz, np.asarray(origin, dtype=np.float64), out=out, dtype=np.float64,
                casting="unsafe")
    return out


def from_stored(offsets: np.ndarray, origin: Sequence[float]) -> np.ndarray:
    """Stored points back to world metres, float64 (exactly what every reader of the store
    sees, and what the PTX parser gives with an origin, so points sliced at ingest and points
    read back agree bit for bit)."""
    return np.add(offsets, np.asarray(origin, dtype=np.float64), dtype=np.float64)


#: the bulk arrays' chunks are written whatever they hold: Zarr's check for a chunk of nothing
#: but the fill value (to leave it out) is one more pass over every chunk (8 of 37 ms writing a
#: 20 MB chunk of points); a chunk of missing returns written as NaN reads as one left out
DENSE = {"write_empty_chunks": True}
#: largest Zarr chunk of the sections arrays, points (a task writes several)
SECTION_READ_POINTS = 262144


def _dense(a: Any) -> zarr.Array:
    """``a`` with :data:`DENSE`'s config: the runtime config given at creation is not kept in the
    metadata, so a reopened array would test every chunk it writes again."""
    return a.with_config(DENSE)


def _fs_and_path(url: str) -> tuple[fsspec.AbstractFileSystem, str]:
    fs, path = fsspec.core.url_to_fs(str(url))
    return fs, path


def store_exists(url: str) -> bool:
    """Whether a Zarr group exists at ``url``."""
    fs, path = _fs_and_path(url)
    return bool(fs.exists(posixpath.join(path, "zarr.json")))


def remove_store(url: str) -> None:
    """Delete a furnace store's own entries (``furnace_wall.storage.ownership.remove_owned``):
    never a file or folder the service did not write."""
    from furnace_wall.storage.ownership import remove_owned

    remove_owned(url)


def _inner_chunk(unit: int, most: int) -> int:
    """The largest divisor of ``unit`` that is at most ``most`` (and not under most / 16; else
    ``unit`` itself)."""
    if unit <= most:
        return unit
    for k in range(-(-unit // most), 16 * (-(-unit // most)) + 1):
        if unit % k == 0:
            return unit // k
    return unit


def _is_local(fs: fsspec.AbstractFileSystem) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return isinstance(fs, LocalFileSystem)


def _write_raw(fs: fsspec.AbstractFileSystem, path: str, a: np.ndarray) -> None:
    """An array's bytes (C order) as one file (one put on an object store)."""
    data = memoryview(a.reshape(-1)).cast("B") if a.size else b""
    if _is_local(fs):
        with open(path, "wb") as f:
            f.write(data)
    else:
        fs.pipe_file(path, bytes(data))


def _read_raw(fs: fsspec.AbstractFileSystem, path: str, dtype: np.dtype, first: int,
              count: int) -> np.ndarray:
    """``count`` items of ``dtype`` from item ``first`` of a raw file (a range read)."""
    if count <= 0:
        return np.empty(0, dtype=dtype)
    if _is_local(fs):
        out = _pread(path, dtype, first, count)
    else:
        data = fs.cat_file(path, start=first * dtype.itemsize,
                           end=(first + count) * dtype.itemsize)
        out = np.frombuffer(data, dtype=dtype).copy()
    if out.size != count:
        raise StoreError(f"{path}: staged file holds {out.size} of the {count} items asked for "
                         "(torn or changed)")
    return out


def _pread(path: str, dtype: np.dtype, first: int, count: int) -> np.ndarray:
    """At most ``count`` items from item ``first`` of a local file, read into the array
    (``np.fromfile`` where the OS has no ``preadv``)."""
    if not hasattr(os, "preadv"):
        return np.fromfile(path, dtype=dtype, count=count, offset=first * dtype.itemsize)
    out = np.empty(count, dtype=dtype)
    view = memoryview(out).cast("B")
    fd = os.open(path, os.O_RDONLY)
    try:
        done, pos = 0, first * dtype.itemsize
        while done < view.nbytes:
            got = os.preadv(fd, [view[done:]], pos + done)
            if got == 0:
                break
            done += got
    finally:
        os.close(fd)
    return out[:done // dtype.itemsize]


#: parsed staged metas by their bytes: a fit or sections task reads the meta of every staged
#: tile (228 on the 446 M point furnace, ~460 plane counts each), and so every such task did
#: the same JSON parse again (70 of its 250 us a tile, for ~110 tasks). A job with more tiles
#: than the cache holds reads them in the same order each task and so misses every time: as
#: slow as without the cache, never wrong
_META_CACHE: OrderedDict[bytes, dict[str, Any]] = OrderedDict()
_META_CACHE_SIZE = 2048
_META_LOCK = threading.Lock()


def _parse_meta(raw: bytes) -> dict[str, Any]:
    """``json.loads(raw)``, shared by every reader of the same bytes (do not change it)."""
    with _META_LOCK:
        got = _META_CACHE.get(raw)
        if got is not None:
            _META_CACHE.move_to_end(raw)
            return got
    got = dict(json.loads(raw))
    with _META_LOCK:
        _META_CACHE[raw] = got
        while len(_META_CACHE) > _META_CACHE_SIZE:
            _META_CACHE.popitem(last=False)
    return got


@dataclass(frozen=True, slots=True)
class SectionLayout:
    """Where plane i of the section arrays lies: heights and CSR offsets."""

    interval_m: float
    k0: int
    offsets: np.ndarray

    @property
    def n_planes(self) -> int:
        return int(self.offsets.size - 1)

    @property
    def n_points(self) -> int:
        return int(self.offsets[-1])

    def plane_z(self) -> np.ndarray:
        """World height (metres) of every plane."""
        return (self.k0 + np.arange(self.n_planes)) * self.interval_m


class FurnaceStore:
    """A handle on one furnace store (local path or fsspec URL)."""

    def __init__(self, url: str, group: zarr.Group, *, writable: bool) -> None:
        self.url = str(url)
        self.root = group
        self.writable = writable
        self._fs_path: tuple[fsspec.AbstractFileSystem, str] | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, url: str, *, attrs: Mapping[str, Any], overwrite: bool = False) -> FurnaceStore:
        """Create a new, empty store with the given root attributes.

        Only at a new path, an empty folder or (with ``overwrite``) a furnace store, whose own
        entries are replaced (``furnace_wall.storage.ownership``); the marker is written first.
        """
        import uuid

        from furnace_wall.storage import ownership

        kind = ownership.check_out(url, force=overwrite)
        created = kind is ownership.OutKind.absent
        if kind is ownership.OutKind.furnace:
            if store_exists(url) and not overwrite:
                raise StoreError(f"{url}: a store exists already (use --force to replace it)")
            if not overwrite and ownership.holds_more_than_marker(url):
                raise StoreError(f"{url}: a furnace store without its root metadata (zarr.json): "
                                 "damaged, it cannot be resumed; use --force to replace it")
            created = bool((ownership.read_marker(url) or {}).get("created_folder"))
            ownership.remove_owned(url)
        made = ownership.prepare_folder(url)
        store_id = uuid.uuid4().hex
        ownership.write_marker(url, created_folder=created or made, store_id=store_id)
        base = {"format_version": FORMAT_VERSION, "stages": {}, **ownership.marker_attr(store_id)}
        group = zarr.create_group(str(url), zarr_format=3, attributes={**base, **dict(attrs)})
        return cls(url, group, writable=True)

    @classmethod
    def open(cls, url: str, *, mode: str = "r") -> FurnaceStore:
        """Open an existing store, ``mode`` ``"r"`` (read-only) or ``"r+"``."""
        if not store_exists(url):
            raise StoreError(f"{url}: no furnace store there")
        try:
            # not through the consolidated metadata: it is the view of the last finished stage,
            # and a running one creates nodes after it (furnace_wall.storage.consolidated)
            group = zarr.open_group(str(url), mode=mode, zarr_format=3, use_consolidated=False)
        except Exception as exc:  # a corrupt zarr.json, a permission problem
            raise StoreError(f"{url}: cannot open the store: {exc}") from exc
        if "format_version" not in group.attrs:
            raise StoreError(f"{url}: a Zarr group, but not a furnace store")
        return cls(url, group, writable=mode != "r")

    def reopen(self) -> FurnaceStore:
        """A fresh handle (attributes re-read), in the same mode."""
        return FurnaceStore.open(self.url, mode="r+" if self.writable else "r")

    # ------------------------------------------------------------------ attributes
    @property
    def format_version(self) -> int:
        return int(self.root.attrs.get("format_version", 0))

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.root.attrs)

    def set_attrs(self, **values: Any) -> None:
        self.root.attrs.update(values)

    def stages(self) -> dict[str, Any]:
        return dict(self.root.attrs.get("stages", {}))

    def is_complete(self, stage: str) -> bool:
        return stage in self.stages()

    def mark_complete(self, stage: str, info: Mapping[str, Any] | None = None) -> None:
        stages = self.stages()
        stages[stage] = dict(info or {})
        self.root.attrs["stages"] = stages

    # ------------------------------------------------------------------ points
    def create_points(
        self,
        k: int,
        *,
        columns: int,
        rows: int,
        chunk_columns: int,
        has_rgb: bool,
        origin: Sequence[float],
        attrs: Mapping[str, Any],
    ) -> None:
        """Create ``points/<k>`` with its arrays (no data written yet; an old one is replaced);
        ``origin`` (world metres) is what its stored points are offsets from."""
        # the attributes go with the group's creation: one metadata write, not two
        g = self.root.create_group(f"points/{k}", overwrite=True, attributes={
            **dict(attrs), "origin": [float(v) for v in origin]})
        g.create_array(
            "xyz", shape=(columns, rows, 3), chunks=(chunk_columns, rows, 3), dtype=POINT_DTYPE,
            fill_value=np.nan, compressors=BULK_CODECS, config=DENSE,
            dimension_names=("column", "row", "xyz"),
            overwrite=True,
        )
        g.create_array(
            "intensity", shape=(columns, rows), chunks=(chunk_columns, rows), dtype="f4",
            fill_value=np.nan, compressors=BULK_CODECS, config=DENSE,
            dimension_names=("column", "row"),
            overwrite=True,
        )
        if has_rgb:
            g.create_array(
                "rgb", shape=(columns, rows, 3), chunks=(chunk_columns, rows, 3), dtype="u1",
                fill_value=0, compressors=BULK_CODECS, config=DENSE,
                dimension_names=("column", "row", "rgb"),
                overwrite=True,
            )

    def scan_count(self) -> int:
        if "points" not in self.root:
            return 0
        return len(list(self.root["points"].group_keys()))

    def scan_group(self, k: int) -> zarr.Group:
        try:
            return self.root[f"points/{k}"]  # type: ignore[return-value]
        except KeyError as exc:
            raise StoreError(f"{self.url}: no scan points/{k}") from exc

    def write_points(
        self,
        k: int,
        c0: int,
        xyz: np.ndarray,
        intensity: np.ndarray,
        rgb: np.ndarray | None,
    ) -> None:
        """Write whole chunks of columns starting at column ``c0`` (chunk-aligned); ``xyz`` as
        :func:`to_stored` gives it for the scan's origin."""
        if xyz.dtype != POINT_DTYPE:
            raise ValueError(f"points are stored as {np.dtype(POINT_DTYPE)} offsets (to_stored), "
                             f"not {xyz.dtype}")
        g = self.scan_group(k)
        c1 = c0 + xyz.shape[0]
        _dense(g["xyz"])[c0:c1] = xyz
        _dense(g["intensity"])[c0:c1] = intensity
        if rgb is not None and "rgb" in g:
            _dense(g["rgb"])[c0:c1] = rgb

    def read_xyz(self, k: int, c0: int, c1: int) -> np.ndarray:
        """World coordinates of columns [c0, c1) of scan k, (c1 - c0, rows, 3) float64."""
        g = self.scan_group(k)
        return from_stored(g["xyz"][c0:c1], self.point_origin(k, g))

    def read_point_offsets(self, k: int, c0: int, c1: int) -> tuple[np.ndarray, tuple[float, ...]]:
        """Columns [c0, c1) of scan k as stored (float32 offsets, (c1 - c0, rows, 3)) and their
        origin: for readers that take the points to a frame of their own anyway (the
        rasteriser), without a float64 copy of every point."""
        g = self.scan_group(k)
        return np.asarray(g["xyz"][c0:c1]), self.point_origin(k, g)

    def point_origin(self, k: int, group: zarr.Group | None = None) -> tuple[float, float, float]:
        """The world origin of scan k's stored points."""
        g = self.scan_group(k) if group is None else group
        o = g.attrs["origin"]
        return (float(o[0]), float(o[1]), float(o[2]))

    def scan_shape(self, k: int) -> tuple[int, int, int]:
        """(columns, rows, chunk_columns) of scan k."""
        a = self.scan_group(k)["xyz"]
        return int(a.shape[0]), int(a.shape[1]), int(a.chunks[0])

    # ------------------------------------------------------------------ sections
    def create_sections(self, n_points: int, offsets: np.ndarray, *, interval_m: float, k0: int,
                        chunk_points: int, origin: Sequence[float]) -> None:
        """Create ``sections/``; ``origin`` (world metres) is what its points are offsets from
        (float32, as ``points/``: the circle tasks' 21 groups of the 20 M point furnace's 9.8 M
        section points took 1.43 s in one process reading float64 world metres, 1.03 s reading
        the float32 offsets as they are)."""
        chunk = max(1, min(chunk_points, max(n_points, 1)))
        g = self.root.create_group("sections", overwrite=True, attributes={
            "interval_m": float(interval_m), "k0": int(k0), "chunk_points": int(chunk),
            "origin": [float(v) for v in origin]})
        # a task writes one chunk_points unit; readers (the fit's plane groups, ~0.5 M points)
        # read ranges that straddle units, so a unit is several Zarr chunks of at most
        # SECTION_READ_POINTS and a range read decodes little more than it needs (shards of
        # small chunks measured no faster to read and slower to write)
        inner = _inner_chunk(chunk, SECTION_READ_POINTS)
        g.create_array("xyz", shape=(n_points, 3), chunks=(inner, 3), dtype=POINT_DTYPE,
                       compressors=BULK_CODECS, config=DENSE, dimension_names=("point", "xyz"))
        g.create_array("plane", shape=(n_points,), chunks=(inner,), dtype="i4",
                       compressors=BULK_CODECS, config=DENSE, dimension_names=("point",))
        g.create_array("scan", shape=(n_points,), chunks=(inner,), dtype="i2",
                       compressors=BULK_CODECS, config=DENSE, dimension_names=("point",))
        off = g.create_array("offsets", shape=offsets.shape, chunks=offsets.shape, dtype="i8",
                             dimension_names=("plane_edge",))
        off[:] = offsets

    def section_layout(self) -> SectionLayout:
        try:
            g = self.root["sections"]
        except KeyError as exc:
            raise StoreError(f"{self.url}: no sections (run the sections stage first)") from exc
        return SectionLayout(float(g.attrs["interval_m"]), int(g.attrs["k0"]),
                             np.asarray(g["offsets"][:]))

    def section_chunk_points(self) -> int:
        """Points a task writes (whole Zarr chunks of the sections arrays)."""
        return int(self.root["sections"].attrs["chunk_points"])

    def section_array_chunk(self) -> int:
        """Points per Zarr chunk of the sections arrays (divides ``section_chunk_points``)."""
        return int(self.root["sections/xyz"].chunks[0])

    def write_sections(self, start: int, offsets: np.ndarray, plane: np.ndarray,
                       scan: np.ndarray) -> None:
        """Section points [start, start + len(offsets)), as :func:`to_stored` gives them for
        ``section_origin``."""
        if offsets.dtype != POINT_DTYPE:
            raise ValueError(f"section points are stored as {np.dtype(POINT_DTYPE)} offsets "
                             f"(to_stored), not {offsets.dtype}")
        g = self.root["sections"]
        stop = start + offsets.shape[0]
        _dense(g["xyz"])[start:stop] = offsets
        _dense(g["plane"])[start:stop] = plane
        _dense(g["scan"])[start:stop] = scan

    def section_origin(self) -> tuple[float, ...]:
        """The world origin of the stored section points."""
        return tuple(float(v) for v in self.root["sections"].attrs["origin"])

    def read_section_offsets(self, start: int, stop: int) -> tuple[np.ndarray, tuple[float, ...]]:
        """Section points [start, stop) as stored (float32 offsets, (n, 3)) and their origin:
        for readers that work relative to a point of their own anyway (the circle fits)."""
        g = self.root["sections"]
        o = g.attrs["origin"]
        if stop <= start:
            return np.empty((0, 3), dtype=POINT_DTYPE), tuple(float(v) for v in o)
        return np.asarray(g["xyz"][start:stop]), tuple(float(v) for v in o)

    def read_sections(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xyz in world metres, float64; plane; scan) of section points [start, stop)."""
        g = self.root["sections"]
        if stop <= start:
            return np.empty((0, 3)), np.empty(0, np.int32), np.empty(0, np.int16)
        return (from_stored(g["xyz"][start:stop], g.attrs["origin"]),
                np.asarray(g["plane"][start:stop]), np.asarray(g["scan"][start:stop]))

    # ------------------------------------------------------------------ staging (shuffles)
    # A staged piece is scratch that one task writes and a few tasks of the next round read by
    # row ranges, then the driver deletes. It is stored as plain files, not Zarr: one raw
    # C-order file per array plus ``meta.json`` (dtypes, shapes, bucket counts, attributes),
    # written last and atomically, so a piece is complete exactly when its meta exists. Zarr's
    # chunking, codec pipeline and event loop cost 3-5x the bytes' own read and write here.

    def _staged_dir(self, key: str) -> tuple[fsspec.AbstractFileSystem, str]:
        # resolving the URL took 33 us, a tenth of a staged read; a handle is one task's (a
        # file system without fsspec's per-thread instances would be shared by its threads)
        if self._fs_path is None:
            self._fs_path = _fs_and_path(self.url)
        fs, path = self._fs_path
        return fs, posixpath.join(path, "_staging", key)

    def write_staged(self, key: str, arrays: Mapping[str, np.ndarray], counts: np.ndarray,
                     *, attrs: Mapping[str, Any] | None = None) -> None:
        """One task's share of a shuffle: ``arrays`` sorted by bucket, ``counts`` per bucket.

        ``attrs`` (JSON-compatible) are kept with the piece (``staged_meta``). Rewriting a key
        first removes its meta, so a piece torn by a kill is never read as complete.
        """
        fs, folder = self._staged_dir(key)
        counts = np.asarray(counts, dtype=np.int64)
        n = int(counts.sum())
        meta_path = posixpath.join(folder, "meta.json")
        if fs.exists(meta_path):
            fs.rm(meta_path)
        fs.makedirs(folder, exist_ok=True)
        specs = {}
        for name, a in arrays.items():
            if a.shape[0] != n:
                raise ValueError(f"staged array {name} has {a.shape[0]} rows, counts say {n}")
            a = np.ascontiguousarray(a)
            specs[name] = {"dtype": a.dtype.str, "shape": list(a.shape)}
            _write_raw(fs, posixpath.join(folder, f"{name}.bin"), a)
        meta = {"counts": counts.tolist(), "arrays": specs, "attrs": dict(attrs or {})}
        tmp = posixpath.join(folder, "meta.partial")
        with fs.open(tmp, "wb") as f:
            f.write(json.dumps(meta).encode())
        fs.mv(tmp, meta_path)

    def staged_meta(self, key: str) -> dict[str, Any] | None:
        """The meta of a complete staged piece (``counts``, ``arrays``, ``attrs``), else None.

        The mapping is shared by the readers of the same meta in this process: read it, do not
        change it."""
        fs, folder = self._staged_dir(key)
        path = posixpath.join(folder, "meta.json")
        opener = open if _is_local(fs) else fs.open  # a local file past fsspec's layers
        try:
            with opener(path, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            return None
        return _parse_meta(raw)

    def staged_counts(self, key: str) -> np.ndarray:
        meta = self.staged_meta(key)
        if meta is None:
            raise StoreError(f"{self.url}: no staged piece {key!r}")
        return np.asarray(meta["counts"], dtype=np.int64)

    def read_staged(self, key: str, names: Sequence[str], start: int, stop: int, *,
                    meta: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
        """Rows [start, stop) of staged arrays (``meta`` from ``staged_meta`` saves a read)."""
        if meta is None:
            meta = self.staged_meta(key)
            if meta is None:
                raise StoreError(f"{self.url}: no staged piece {key!r}")
        fs, folder = self._staged_dir(key)
        out = {}
        for name in names:
            spec = meta["arrays"][name]
            dtype = np.dtype(spec["dtype"])
            shape = tuple(spec["shape"])
            lo, hi = max(0, int(start)), min(int(stop), shape[0])
            rows = max(0, hi - lo)
            row_items = math.prod(shape[1:])
            out[name] = _read_raw(fs, posixpath.join(folder, f"{name}.bin"), dtype,
                                  lo * row_items, rows * row_items).reshape((rows, *shape[1:]))
        return out

    def remove_staging(self, prefix: str) -> None:
        fs, path = _fs_and_path(self.url)
        target = posixpath.join(path, "_staging", prefix)
        if fs.exists(target):
            fs.rm(target, recursive=True)
        parent = posixpath.join(path, "_staging")
        if fs.exists(parent):
            left = [posixpath.basename(str(p).rstrip("/")) for p in fs.ls(parent, detail=False)]
            if all(name == "zarr.json" for name in left):
                fs.rm(parent, recursive=True)

    # ------------------------------------------------------------------ references
    def write_reference(self, method: str, params: Mapping[str, Any]) -> None:
        g = self.root.require_group(f"references/{method}", overwrite=True)
        g.attrs.update({"method": method, "params": dict(params)})

    def read_reference(self, method: str) -> dict[str, Any]:
        try:
            g = self.root[f"references/{method}"]
        except KeyError as exc:
            raise StoreError(f"{self.url}: no reference surface for method {method!r}") from exc
        return dict(g.attrs["params"])

    def methods(self) -> list[str]:
        if "maps" not in self.root:
            return []
        return sorted(self.root["maps"].group_keys())

    # ------------------------------------------------------------------ task ledger (resume)
    def _ledger_dir(self, stage: str) -> tuple[fsspec.AbstractFileSystem, str]:
        fs, path = _fs_and_path(self.url)
        return fs, posixpath.join(path, "_done", stage)

    def done_tasks(self, stage: str) -> dict[str, Any]:
        """The tasks of ``stage`` that finished (their chunks written), with what they returned."""
        import json

        fs, folder = self._ledger_dir(stage)
        if not fs.exists(folder):
            return {}
        out: dict[str, Any] = {}
        for p in fs.ls(folder, detail=False):
            name = posixpath.basename(str(p).rstrip("/"))
            if not name.endswith(".json"):
                continue  # a marker being written
            with fs.open(p, "rb") as f:
                out[name[:-5]] = json.loads(f.read())
        return out

    def mark_task_done(self, stage: str, key: str, info: Any) -> None:
        """Record that a task wrote all its chunks (called by the task, after its writes)."""
        import json

        fs, folder = self._ledger_dir(stage)
        fs.makedirs(folder, exist_ok=True)
        target = posixpath.join(folder, f"{key}.json")
        tmp = posixpath.join(folder, f"{key}.partial")
        with fs.open(tmp, "wb") as f:
            f.write(json.dumps(info).encode())
        fs.mv(tmp, target)

    def clear_ledger(self, stage: str) -> None:
        fs, folder = self._ledger_dir(stage)
        if fs.exists(folder):
            fs.rm(folder, recursive=True)
        parent = posixpath.dirname(folder)
        if fs.exists(parent) and not fs.ls(parent, detail=False):
            fs.rm(parent, recursive=True)

    # ------------------------------------------------------------------ side files
    def write_file(self, relpath: str, data: bytes) -> str:
        """Write a plain file inside the store folder (quicklooks); atomic where the fs allows."""
        fs, path = _fs_and_path(self.url)
        target = posixpath.join(path, relpath)
        fs.makedirs(posixpath.dirname(target), exist_ok=True)
        tmp = target + ".partial"
        with fs.open(tmp, "wb") as f:
            f.write(data)
        fs.mv(tmp, target)
        return target

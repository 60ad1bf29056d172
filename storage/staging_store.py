"""Scratch of the shuffles between stages: ``_staging/<key>/`` (``FurnaceStore.staging``).

A staged piece is scratch that one task writes and a few tasks of the next round read by row
ranges, then the driver deletes. It is stored as plain files, not Zarr: one raw C-order file per
array plus ``meta.json`` (dtypes, shapes, bucket counts, attributes), written last and
atomically, so a piece is complete exactly when its meta exists. Zarr's chunking, codec pipeline
and event loop would cost several times the bytes' own read and write here (benchmarks/README.md,
"Costs that shaped the design", the store).
"""

from __future__ import annotations

import json
import math
import os
import posixpath
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any

import fsspec
import numpy as np

from furnace_wall.storage.encoding import fs_and_path, is_local
from furnace_wall.storage.errors import StoreError


def _write_raw(fs: fsspec.AbstractFileSystem, path: str, a: np.ndarray) -> None:
    """An array's bytes (C order) as one file (one put on an object store)."""
    data = memoryview(a.reshape(-1)).cast("B") if a.size else b""
    if is_local(fs):
        with open(path, "wb") as f:
            f.write(data)
    else:
        fs.pipe_file(path, bytes(data))


def _read_raw(fs: fsspec.AbstractFileSystem, path: str, dtype: np.dtype, first: int,
              count: int) -> np.ndarray:
    """``count`` items of ``dtype`` from item ``first`` of a raw file (a range read)."""
    if count <= 0:
        return np.empty(0, dtype=dtype)
    if is_local(fs):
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
#: tile, so every such task would parse the same JSON again, a large part of its read of a tile
#: (benchmarks/README.md, "Costs that shaped the design", the store). A job with more tiles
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


class Staging:
    """The ``_staging/`` scratch of one store handle."""

    def __init__(self, url: str) -> None:
        self.url = url
        self._fs_path: tuple[fsspec.AbstractFileSystem, str] | None = None

    def _dir(self, key: str) -> tuple[fsspec.AbstractFileSystem, str]:
        # the URL is resolved once a handle, as it is a noticeable part of a staged read
        # (benchmarks/README.md, the store); a handle is one task's (a file system without
        # fsspec's per-thread instances would be shared by its threads)
        if self._fs_path is None:
            self._fs_path = fs_and_path(self.url)
        fs, path = self._fs_path
        return fs, posixpath.join(path, "_staging", key)

    def write(self, key: str, arrays: Mapping[str, np.ndarray], counts: np.ndarray,
              *, attrs: Mapping[str, Any] | None = None) -> None:
        """One task's share of a shuffle: ``arrays`` sorted by bucket, ``counts`` per bucket.

        ``attrs`` (JSON-compatible) are kept with the piece (:meth:`meta`). Rewriting a key
        first removes its meta, so a piece torn by a kill is never read as complete.
        """
        fs, folder = self._dir(key)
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

    def meta(self, key: str) -> dict[str, Any] | None:
        """The meta of a complete staged piece (``counts``, ``arrays``, ``attrs``), else None.

        The mapping is shared by the readers of the same meta in this process: read it, do not
        change it."""
        fs, folder = self._dir(key)
        path = posixpath.join(folder, "meta.json")
        opener = open if is_local(fs) else fs.open  # a local file past fsspec's layers
        try:
            with opener(path, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            return None
        return _parse_meta(raw)

    def counts(self, key: str) -> np.ndarray:
        """The bucket counts of a complete staged piece."""
        meta = self.meta(key)
        if meta is None:
            raise StoreError(f"{self.url}: no staged piece {key!r}")
        return np.asarray(meta["counts"], dtype=np.int64)

    def read(self, key: str, names: Sequence[str], start: int, stop: int, *,
             meta: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
        """Rows [start, stop) of staged arrays (``meta`` from :meth:`meta` saves a read)."""
        if meta is None:
            meta = self.meta(key)
            if meta is None:
                raise StoreError(f"{self.url}: no staged piece {key!r}")
        fs, folder = self._dir(key)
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

    def remove(self, prefix: str) -> None:
        """Delete the staged pieces under ``prefix`` (and ``_staging/`` once it is empty)."""
        fs, path = fs_and_path(self.url)
        target = posixpath.join(path, "_staging", prefix)
        if fs.exists(target):
            fs.rm(target, recursive=True)
        parent = posixpath.join(path, "_staging")
        if fs.exists(parent):
            left = [posixpath.basename(str(p).rstrip("/")) for p in fs.ls(parent, detail=False)]
            if all(name == "zarr.json" for name in left):
                fs.rm(parent, recursive=True)

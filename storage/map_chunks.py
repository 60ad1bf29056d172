"""Whole chunks of a map level, read so that data that cannot be read is an error, never NaN.

Zarr reads a chunk whose object is missing as the fill value (NaN for the maps), which on a
difference map means "not observed": a deleted chunk, or a whole store deleted under a reader,
would quietly look like wall no scan saw. :class:`LevelChunks` reads one chunk at a time and,
when the chunk comes back all NaN (the only way a missing chunk can look), asks the store
whether the chunk's object exists:

- on a map that records every chunk as written (``furnace_wall.storage.maps.EVERY_CHUNK_WRITTEN``)
  a missing chunk is :class:`MapChunkError`;
- on an older map (whose writer left all-NaN chunks out) a missing chunk is NaN, as written,
  unless the store itself is gone (then :class:`MapChunkError` too).

A chunk that exists but does not decode (torn, wrong codec) is :class:`MapChunkError` on any map.
The existence check costs one stat (one HEAD on an object store) per all-NaN chunk read.
"""

from __future__ import annotations

import posixpath
from typing import Any

import fsspec
import numpy as np
import zarr

from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.maps import EVERY_CHUNK_WRITTEN, difference_array, map_info
from furnace_wall.storage.store import FurnaceStore

__all__ = ["LevelChunks", "MapChunkError"]


class MapChunkError(StoreError):
    """A map chunk that should exist and cannot be read (missing, torn, or its store gone)."""


class LevelChunks:
    """One level's ``difference`` array, read whole chunk by whole chunk (see the module).

    Parameters
    ----------
    store : FurnaceStore
        The furnace store (any mode; nothing is written).
    method : str
        The map's reference method.
    level : int
        The pyramid level.
    """

    def __init__(self, store: FurnaceStore, method: str, level: int) -> None:
        self.url = store.url
        self.array: zarr.Array = difference_array(store, method, level)
        self.every_chunk_written = bool(map_info(store, method).get(EVERY_CHUNK_WRITTEN, False))
        self.where = f"{store.url}/maps/{method}/{level}/difference"
        self._fs, root = fsspec.core.url_to_fs(store.url)
        self._root = str(root)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.array.shape)

    @property
    def chunks(self) -> tuple[int, ...]:
        return tuple(self.array.chunks)

    def __getitem__(self, key: Any) -> Any:
        """A plain Zarr read (no check: for windows that are not whole chunks)."""
        return self.array[key]

    def chunk_exists(self, cr: int, cc: int) -> bool:
        """Whether the object of chunk ``(cr, cc)`` is in the store."""
        key = self.array.metadata.encode_chunk_key((cr, cc))
        return bool(self._fs.exists(posixpath.join(self._root, self.array.path, key)))

    def read_chunk(self, cr: int, cc: int) -> np.ndarray:
        """Chunk ``(cr, cc)`` as float32 metres (clipped at the level's edge).

        Raises
        ------
        MapChunkError
            When the chunk does not decode, is missing from a map that records every chunk as
            written, or the store is gone.
        """
        ch, cw = self.chunks
        n_rows, n_cols = self.shape
        where = f"{self.where}: chunk ({cr}, {cc})"
        try:
            block = np.asarray(self.array[cr * ch:min((cr + 1) * ch, n_rows),
                                          cc * cw:min((cc + 1) * cw, n_cols)], dtype=np.float32)
        except Exception as exc:  # a torn or foreign object: zarr's codecs raise many types
            raise MapChunkError(f"{where}: cannot be read: {exc}") from exc
        if not np.isnan(block).all() or self.chunk_exists(cr, cc):
            return block
        if not self._fs.exists(posixpath.join(self._root, "zarr.json")):
            raise MapChunkError(f"{self.url}: the store is gone")
        if self.every_chunk_written:
            raise MapChunkError(f"{where}: missing (the map records every chunk as written)")
        return block  # an older map: an all-NaN chunk was left out on purpose

"""Large objects of a local store written and read past the page cache (``O_DIRECT``).

A buffered write of a new file makes the kernel take a fresh page of cache for every 4 KiB and
copy the bytes into it. Where fresh pages are dear that copy is most of a run's writing: on the
machine of the benchmarks (a VM that hands its free memory back to the host, so every page it
takes again is faulted in) new files are written at 0.3-0.45 GB/s through the cache and at
2.2-3.2 GB/s with ``O_DIRECT`` from a reused buffer (512 MiB files, one process; overwriting
cached pages runs at 7.8 GB/s: it is the fresh pages that cost). A 60 M point run writes 1.6 GB
(the points, the staged tiles, the sections and the map).

So objects of at least :data:`DIRECT_MIN_BYTES` are copied into an aligned buffer, written with
``O_DIRECT`` to a temporary file that is cut to their length and renamed into place (as Zarr's
own writes: a reader never sees half an object), and read back whole with
:class:`~storage.localread.RangeReader` (the page cache for what it holds, the disk past it).
The furnace store does this for its point chunks alone (``points/``: 42 % of a run's writes,
written once, read once whole by the raster stage); objects read again and again or in many
small pieces (the map, the staged tiles: the regions stage, the tile server, the gathers of the
fit) stay in the page cache, as do small objects and anything where ``O_DIRECT`` is refused; the
bytes in the files are the same either way.
"""

from __future__ import annotations

import asyncio
import errno
import os
import threading
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from zarr.abc.store import ByteRequest
from zarr.core.buffer import Buffer, BufferPrototype, default_buffer_prototype
from zarr.storage import LocalStore

from storage.localread import _O_DIRECT, ALIGN, RangeReader, aligned_buffer

__all__ = ["DIRECT_MIN_BYTES", "DirectLocalStore", "read_file", "write_file"]

#: objects of at least this many bytes are written and read directly
DIRECT_MIN_BYTES = 256 << 10

_UNSUPPORTED = {errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP}
#: the aligned buffer of each thread's direct writes (reused: fresh pages are what cost)
_local = threading.local()


def _staging_buffer(n: int) -> np.ndarray:
    buf = getattr(_local, "buf", None)
    if buf is None or buf.size < n:
        buf = aligned_buffer(max(n, 1 << 20), 0)
        _local.buf = buf
    return buf


def write_file(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` (any buffer) as the whole file ``path``, by way of a temporary file
    renamed into place; directly where it is large and ``O_DIRECT`` is supported."""
    path = Path(path)
    view = memoryview(data).cast("B")
    n = view.nbytes
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex}.partial")
    try:
        if not (n >= DIRECT_MIN_BYTES and _O_DIRECT is not None and _write_direct(tmp, view)):
            with open(tmp, "wb") as f:
                f.write(view)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_direct(tmp: Path, view: memoryview) -> bool:
    """False where the file system refuses ``O_DIRECT`` (nothing is left behind then)."""
    n = view.nbytes
    whole = -(-n // ALIGN) * ALIGN
    buf = _staging_buffer(whole)
    buf[:n] = np.frombuffer(view, dtype=np.uint8)
    buf[n:whole] = 0
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_DIRECT, 0o644)
    except OSError as e:
        if e.errno in _UNSUPPORTED:
            return False
        raise
    try:
        out = memoryview(buf).cast("B")[:whole]
        done = 0
        while done < whole:
            done += os.pwrite(fd, out[done:], done)
        os.ftruncate(fd, n)
    except OSError as e:
        if e.errno not in _UNSUPPORTED:
            raise
        os.close(fd)
        fd = -1
        tmp.unlink(missing_ok=True)
        return False
    finally:
        if fd >= 0:
            os.close(fd)
    return True


def read_file(path: str | os.PathLike[str], first: int = 0, count: int | None = None) -> np.ndarray:
    """Bytes ``[first, first + count)`` of the file (to its end when ``count`` is None), as a
    uint8 array: from the page cache where it holds them, from the disk directly past it."""
    size = os.path.getsize(path)
    first = min(int(first), size)
    n = size - first if count is None else max(0, min(int(count), size - first))
    out = aligned_buffer(n, first)
    with RangeReader(str(path)) as reader:
        got = reader.readinto(out, first)
    return out[:got]


class DirectLocalStore(LocalStore):
    """Zarr's local store, with the large objects under ``direct_prefix`` (all of them by
    default) written and read directly (module docstring)."""

    def __init__(self, root: Path | str, *, read_only: bool = False,
                 direct_prefix: str = "") -> None:
        super().__init__(root, read_only=read_only)
        self.direct_prefix = direct_prefix

    def with_read_only(self, read_only: bool = False) -> DirectLocalStore:
        return type(self)(self.root, read_only=read_only, direct_prefix=self.direct_prefix)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, DirectLocalStore) and self.root == other.root
                and self.direct_prefix == other.direct_prefix)

    __hash__ = None  # type: ignore[assignment]

    async def _set(self, key: str, value: Buffer, exclusive: bool = False) -> None:
        if exclusive or len(value) < DIRECT_MIN_BYTES or not key.startswith(self.direct_prefix):
            return await super()._set(key, value, exclusive=exclusive)
        if not self._is_open:
            await self._open()
        self._check_writable()
        path = self.root / key
        path.parent.mkdir(parents=True, exist_ok=True)
        await asyncio.to_thread(write_file, path, value.as_buffer_like())

    async def get(self, key: str, prototype: BufferPrototype | None = None,
                  byte_range: ByteRequest | None = None) -> Buffer | None:
        if byte_range is not None or not key.startswith(self.direct_prefix):
            return await super().get(key, prototype, byte_range)
        if prototype is None:
            prototype = default_buffer_prototype()
        if not self._is_open:
            await self._open()
        path = self.root / key
        try:
            if path.stat().st_size < DIRECT_MIN_BYTES:
                return await super().get(key, prototype, byte_range)
            data = await asyncio.to_thread(read_file, path)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            return None
        return prototype.buffer.from_array_like(data)

"""Reading a PTX file's bytes in blocks (local files through :mod:`furnace_wall.storage.localread`,
others through fsspec) and a cursor over its lines, for the index pass, the header parser and
the probe.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import fsspec
import numpy as np
from fsspec.implementations.local import LocalFileSystem

from furnace_wall.storage.localread import RangeReader, aligned_buffer, readinto_at
from furnace_wall.tasks.textparse import (
    find_byte,
    skip_whitespace,
)

#: longest header or first point line accepted, bytes (a longer one is not PTX)
MAX_LINE_BYTES = 1 << 16


class _Done:
    """A read that is complete (fsspec's files are read at once)."""

    def __init__(self, got: int) -> None:
        self.got = got

    def wait(self, n: int) -> int:
        return self.got

    def stop(self) -> None:
        pass


class _FsspecRanges:
    def __init__(self, f: Any) -> None:
        self._f = f

    def start(self, out: np.ndarray, offset: int) -> _Done:
        mv = memoryview(out).cast("B") if out.size else memoryview(b"")
        return _Done(readinto_at(self._f, mv, offset))


@contextlib.contextmanager
def _ranges(path: str) -> Iterator[Any]:
    """Range reads of ``path``, ``start(out, offset)`` -> a read to ``wait(n)`` for: a
    :class:`~furnace_wall.storage.localread.RangeReader` for a local file (the page cache where it holds the
    bytes, the disk directly past it, in a thread beside the parse), else the fsspec file."""
    fs, local_path = fsspec.core.url_to_fs(path)
    if isinstance(fs, LocalFileSystem):
        with RangeReader(local_path) as reader:
            yield reader
        return
    with fs.open(local_path, "rb") as f:
        yield _FsspecRanges(f)


class _Cursor:
    """Reads a file forward in blocks, the next one while this one is used, counting lines."""

    def __init__(self, ranges: Any, block_bytes: int) -> None:
        self._ranges = ranges
        # two buffers: the next block is read into one while the other is indexed; placed for
        # direct reads (blocks of a multiple of 4 KiB start at aligned offsets)
        self._bufs = (aligned_buffer(block_bytes, 0), aligned_buffer(block_bytes, 0))
        self._next: tuple[Any, int] | None = None  # the read of the next block, its buffer
        self.buf = self._bufs[0]
        self.base = 0  # file offset of buf[0]
        self.pos = 0
        self.end = 0
        self.eof = False
        self.line = 1  # 1-based number of the line the cursor is in
        self.last_byte = -1  # the byte before the cursor (-1 at the start of the file)

    @property
    def offset(self) -> int:
        return self.base + self.pos

    def refill(self) -> bool:
        """Read the next block once the current one is used up; False at end of file."""
        if self.pos < self.end:
            return True
        if self.eof:
            return False
        self.base += self.end
        self.pos = self.end = 0
        size = self.buf.size
        if self._next is None:  # the first block
            self._next = (self._ranges.start(self._bufs[0], self.base), 0)
        pending, which = self._next
        n = pending.wait(size)
        self.buf = self._bufs[which]
        self.eof = n < size
        self.end = n
        self._next = None if self.eof else \
            (self._ranges.start(self._bufs[1 - which], self.base + size), 1 - which)
        return n > 0

    def consumed_to(self, pos: int) -> None:
        if pos > self.pos:
            self.last_byte = int(self.buf[pos - 1])
        self.pos = pos

    def readline(self) -> tuple[bytes, bool] | None:
        """The next line without its LF (None at end of file) and whether it was cut short."""
        pieces: list[bytes] = []
        total = 0
        while True:
            if not self.refill():
                if pieces:
                    self.line += 1
                    return b"".join(pieces), False
                return None
            limit = min(self.end, self.pos + MAX_LINE_BYTES + 1 - total)
            j = find_byte(self.buf, self.pos, limit, 10)
            stop = limit if j < 0 else j
            pieces.append(bytes(self.buf[self.pos:stop]))
            total += stop - self.pos
            if j >= 0:
                self.consumed_to(j + 1)
                self.line += 1
                return b"".join(pieces), False
            self.consumed_to(stop)
            if total > MAX_LINE_BYTES:
                return b"".join(pieces), True

    def skip_whitespace(self) -> bool:
        """Skip whitespace (counting lines); False when the file ends first."""
        while self.refill():
            pos, nl = skip_whitespace(self.buf, self.pos, self.end)
            self.line += nl
            self.consumed_to(pos)
            if pos < self.end:
                return True
        return False

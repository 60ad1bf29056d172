"""Byte ranges of local files: what the page cache holds from it, the rest from the disk past it.

A buffered read of bytes the page cache does not hold makes the kernel take a fresh page of
cache for every 4 KiB, fill it from the disk and copy it again into the reader's buffer. Where
fresh pages are dear that is most of the read's cost: on a VM that hands its free memory back
to the host (every page it takes again is faulted in), text that is not cached reads several
times faster straight from the disk into the reader's own (reused) buffer with ``O_DIRECT``
than buffered (``benchmarks/bench_run.py --cold``). A large job's PTX do not fit the cache
beside its store, so most of them come from the disk on every run.

:class:`RangeReader` therefore reads a range in runs of pages that are all cached or all not,
at most :data:`DIRECT_BLOCK` bytes each, found with ``mincore`` (which only looks: a
non-blocking read that misses, ``RWF_NOWAIT``, starts the kernel's read-ahead of the pages it
missed, slower than the direct reads): a cached run of at least
:data:`MIN_CACHED_RUN` bytes is copied from the cache, the rest is read with ``O_DIRECT`` in
whole aligned blocks into the caller's buffer (no second copy, no page of cache). The short
cached runs go with the direct reads: a file the kernel has partly evicted, page by page, keeps
a page here and there, and reading around each of them takes requests of a few KiB (cold
reads: ``benchmarks/bench_run.py --cold``). A direct read needs the buffer's address congruent to the file
offset modulo :data:`ALIGN`, with ``ALIGN`` bytes of slack on both sides; :func:`aligned_buffer`
makes such buffers. Where any of this is missing (not Linux, a file system without
``O_DIRECT``, a buffer not placed for it) the range is read buffered, as any file is, with the
kernel's read-ahead: the bytes are the same in every case.
"""

from __future__ import annotations

import ctypes
import errno
import mmap
import os
import sys
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["ALIGN", "DIRECT_BLOCK", "PendingRead", "RangeReader", "aligned_buffer", "readinto_at"]

#: alignment of direct reads (offset, length and buffer address), bytes
ALIGN = 4096
#: bytes read at most in one run of cached or uncached pages
DIRECT_BLOCK = 8 << 20
#: bytes of the first run a range is read in (the caller waits for them before it can start)
FIRST_BLOCK = 1 << 20
#: cached runs shorter than this are read directly with the pages around them
MIN_CACHED_RUN = 1 << 20

_O_DIRECT = getattr(os, "O_DIRECT", None)
#: errors that mean "not supported here" (the read goes on buffered)
_UNSUPPORTED = {errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS}
_PAGE = mmap.PAGESIZE


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux") or _O_DIRECT is None:
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.mmap.restype = ctypes.c_void_p
        libc.mmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int,
                              ctypes.c_int, ctypes.c_long)
        libc.munmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t)
        libc.mincore.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p)
    except (OSError, AttributeError):
        return None
    return libc


_LIBC = _libc()
_MAP_FAILED = ctypes.c_void_p(-1).value


def aligned_buffer(n: int, offset: int) -> np.ndarray:
    """``n`` bytes (uint8, uninitialised) placed so that file offset ``offset`` can be read
    into them directly: their address is congruent to ``offset`` modulo :data:`ALIGN`, with at
    least ``ALIGN`` bytes of the same allocation before and after them."""
    raw = np.empty(int(n) + 3 * ALIGN, dtype=np.uint8)
    pad = ALIGN + (int(offset) - raw.ctypes.data) % ALIGN
    return raw[pad:pad + int(n)]


def _slack(out: np.ndarray, offset: int) -> bool:
    """Whether direct reads of ``offset`` can land in ``out`` (see :func:`aligned_buffer`)."""
    base = out.base
    if not (isinstance(base, np.ndarray) and base.dtype == np.uint8 and base.ndim == 1
            and base.flags.c_contiguous and out.flags.c_contiguous):
        return False
    head = out.ctypes.data - base.ctypes.data
    tail = base.size - head - out.size
    return head >= ALIGN and tail >= ALIGN and (out.ctypes.data - offset) % ALIGN == 0


class RangeReader:
    """Reads byte ranges of one local file (see the module docstring); a context manager."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._f = open(path, "rb", buffering=0)  # noqa: SIM115 - closed by close()
        self._fd = self._f.fileno()
        self._dfd: int | None = None
        self._pending: PendingRead | None = None
        self._direct = False
        if _LIBC is not None:
            # the cached runs are copied as they are: no read-ahead into the runs past them
            # (those are read directly)
            os.posix_fadvise(self._fd, 0, 0, os.POSIX_FADV_RANDOM)
            self._direct = True
        #: bytes copied from the page cache, read from the disk directly, read buffered
        self.cached = self.direct = self.buffered = 0
        self.direct_reads = 0  #: read requests past the cache

    def close(self) -> None:
        """Stop the read in progress (if any) and close the file."""
        if self._pending is not None:
            self._pending.stop()
            self._pending = None
        if self._dfd is not None:
            os.close(self._dfd)
            self._dfd = None
        self._f.close()

    def _no_direct(self) -> None:
        """Read buffered from here on, with the kernel's read-ahead."""
        if self._direct:
            self._direct = False
            os.posix_fadvise(self._fd, 0, 0, os.POSIX_FADV_NORMAL)

    def __enter__(self) -> RangeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, out: np.ndarray, offset: int) -> PendingRead:
        """:meth:`readinto` in a thread of its own: the caller goes on with the bytes that have
        come (:meth:`PendingRead.wait`) while the rest are read. One read at a time."""
        if self._pending is not None:
            self._pending.stop()
        self._pending = PendingRead(self, out, offset)
        return self._pending

    def readinto(self, out: np.ndarray, offset: int,
                 progress: Callable[[int], bool] | None = None) -> int:
        """Fill ``out`` (1-D uint8) with the bytes from ``offset`` on; returns how many were read
        (fewer than ``out.size`` only where the file ends). ``progress(got)`` is called as the
        bytes come, in order; it returns False to stop the read there."""
        n = out.size
        if n == 0:
            return 0
        mv = memoryview(out).cast("B")
        if not (self._direct and _slack(out, offset)):
            return self._buffered(mv, 0, n, offset, progress)
        got = 0
        while got < n:
            pos = offset + got
            # a short first block: the parse of a range starts as soon as its first bytes come
            stop = min(offset + n, pos + (FIRST_BLOCK if got == 0 else DIRECT_BLOCK))
            cached, stop = self._run(pos, stop)
            if cached is None:  # no residency here: the rest as any file is read
                return got + self._buffered(mv, got, n, offset, progress)
            if cached:
                k = self._copy(mv, got, stop - offset, offset)
                self.cached += k
            else:
                k = self._from_disk(out, got, stop, offset)
                if k is None:
                    return got + self._buffered(mv, got, n, offset, progress)
            if k == 0:  # the end of the file
                return got
            got += k
            if progress is not None and not progress(got):
                return got
        return got

    # ------------------------------------------------------------------ the parts
    def _run(self, pos: int, stop: int) -> tuple[bool | None, int]:
        """Whether the page of byte ``pos`` is cached, and where the run of pages like it ends
        (at most ``stop``); (None, stop) where ``mincore`` cannot tell."""
        assert _LIBC is not None
        p0 = pos - pos % _PAGE
        length = stop - p0
        addr = _LIBC.mmap(None, length, mmap.PROT_READ, mmap.MAP_SHARED, self._fd, p0)
        if addr is None or addr == _MAP_FAILED:
            self._no_direct()
            return None, stop
        try:
            vec = np.zeros(-(-length // _PAGE), dtype=np.uint8)
            if _LIBC.mincore(addr, length, vec.ctypes.data) != 0:
                self._no_direct()
                return None, stop
        finally:
            _LIBC.munmap(addr, length)
        # runs of cached pages: [starts, ends) in pages from p0
        edges = np.diff(np.concatenate(([0], vec & 1, [0])).astype(np.int8))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        long = -(-MIN_CACHED_RUN // _PAGE)
        if starts.size and starts[0] == 0 and (ends[0] >= long or ends[0] == vec.size):
            return True, min(stop, p0 + int(ends[0]) * _PAGE)
        # past the cache to the next long cached run: the short ones between (pages the kernel
        # kept here and there) are read directly with the rest, not in requests of a page
        later = starts[(ends - starts >= long) & (starts > 0)]
        if later.size:
            stop = min(stop, p0 + int(later[0]) * _PAGE)
        return False, stop

    def _from_disk(self, out: np.ndarray, got: int, stop: int, offset: int) -> int | None:
        """Bytes ``[offset + got, stop)`` of the range read past the cache, in whole aligned
        blocks into ``out``'s allocation (its slack takes what lies outside the range): how
        many of them came (0: the end of the file), or None where direct reads fail."""
        if self._dfd is None:
            try:
                self._dfd = os.open(self.path, os.O_RDONLY | _O_DIRECT)  # type: ignore[operator]
            except OSError as e:
                if e.errno not in _UNSUPPORTED:
                    raise
                self._no_direct()
                return None
        pos = offset + got
        a0 = pos - pos % ALIGN
        a1 = -(-stop // ALIGN) * ALIGN
        head = out.ctypes.data - out.base.ctypes.data
        block = memoryview(out.base).cast("B")[head + a0 - offset:head + a1 - offset]
        try:
            k = os.preadv(self._dfd, [block], a0)
        except OSError as e:
            if e.errno not in _UNSUPPORTED:
                raise
            self._no_direct()
            return None
        new = max(0, min(a0 + k, stop) - pos)
        self.direct += new
        self.direct_reads += 1
        return new

    def _buffered(self, mv: memoryview, got: int, stop: int, offset: int,
                  progress: Callable[[int], bool] | None = None) -> int:
        """Bytes ``[got, stop)`` of the range through the page cache, as any file is read (in
        pieces of :data:`DIRECT_BLOCK` where ``progress`` is told)."""
        start = got
        while got < stop:
            end = stop if progress is None else min(stop, got + DIRECT_BLOCK)
            k = self._copy(mv, got, end, offset)
            if not k:
                break
            got += k
            if progress is not None and not progress(got):
                break
        self.buffered += got - start
        return got - start

    def _copy(self, mv: memoryview, got: int, stop: int, offset: int) -> int:
        """Bytes ``[got, stop)`` of the range read through the page cache: how many came."""
        return readinto_at(self._f, mv[got:stop], offset + got)


def readinto_at(f: Any, mv: memoryview, offset: int) -> int:
    """Fill ``mv`` from ``offset`` of the open file ``f`` (any file object with ``seek`` and
    ``readinto``); how many bytes came (fewer only where the file ends)."""
    f.seek(offset)
    n = 0
    while n < len(mv):
        got = f.readinto(mv[n:])
        if not got:
            break
        n += got
    return n


class PendingRead:
    """A :meth:`RangeReader.readinto` running in a thread (:meth:`RangeReader.start`)."""

    def __init__(self, reader: RangeReader, out: np.ndarray, offset: int) -> None:
        self._cond = threading.Condition()
        self._got = 0
        self._done = False
        self._stop = False
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(reader, out, offset),
                                        name="range-read", daemon=True)
        self._thread.start()

    def _run(self, reader: RangeReader, out: np.ndarray, offset: int) -> None:
        got = None
        try:
            got = reader.readinto(out, offset, self._progress)
        except BaseException as e:  # raised in the waiting thread
            self._error = e
        finally:
            with self._cond:
                if got is not None:
                    self._got = got
                self._done = True
                self._cond.notify_all()

    def _progress(self, got: int) -> bool:
        with self._cond:
            self._got = got
            self._cond.notify_all()
            return not self._stop

    def wait(self, n: int) -> int:
        """Wait until the first ``n`` bytes have come (or the read has ended); how many have."""
        with self._cond:
            while self._got < n and not self._done:
                self._cond.wait()
            if self._error is not None:
                raise self._error
            return self._got

    def stop(self) -> None:
        """Stop the read after its current block and wait for the thread."""
        with self._cond:
            self._stop = True
        self._thread.join()

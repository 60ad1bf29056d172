"""Range reads of local files: the page cache where it holds the bytes, O_DIRECT past it."""

from __future__ import annotations

import errno
import os

import fsspec
import numpy as np
import pytest

import furnace_wall.storage.localread as lr
from furnace_wall.storage.localread import ALIGN, RangeReader, aligned_buffer
from furnace_wall.storage.ptx import index_ptx, read_chunk, write_ptx
from tests.helpers.ptxscans import random_scan

SIZE = 3 * lr.DIRECT_BLOCK + 12_345


def _direct_works(path: str) -> bool:
    if lr._LIBC is None:
        return False
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECT)
    except OSError:
        return False
    os.close(fd)
    return True


def _uncache(path: str) -> None:
    """Write back and drop the file's pages from the page cache."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


@pytest.fixture
def data_file(tmp_path):
    data = np.random.default_rng(7).integers(0, 256, SIZE, dtype=np.uint8).tobytes()
    path = tmp_path / "data.bin"
    path.write_bytes(data)
    return str(path), data


# ranges: unaligned starts and ends, one inside a page, across the end of the file, at it
RANGES = [(0, SIZE), (1, 4095), (4095, 2), (12_345, 2 * lr.DIRECT_BLOCK + 7),
          (lr.DIRECT_BLOCK - 100, 300), (SIZE - 5000, 9000), (SIZE, 10), (SIZE - 1, 1), (0, 0)]


def test_aligned_buffer_is_placed_for_direct_reads():
    for offset in (0, 1, 4095, 4096, 12_345, 10**9 + 3):
        b = aligned_buffer(10_000, offset)
        assert b.size == 10_000 and b.dtype == np.uint8
        assert (b.ctypes.data - offset) % ALIGN == 0
        assert lr._slack(b, offset)
        assert not lr._slack(b, offset + 1)
    b = aligned_buffer(10_000, 0)
    assert lr._slack(b[4096:], 4096)  # a view of it is placed for its own offset
    raw = b.base
    i = ALIGN + (-raw.ctypes.data) % ALIGN  # placed for offset 0
    assert lr._slack(raw[i:raw.size - ALIGN], 0)
    assert not lr._slack(raw[i:raw.size - ALIGN + 1], 0)  # too little room after it
    assert not lr._slack(raw[i - ALIGN:raw.size - ALIGN], 0)  # none before it
    assert not lr._slack(np.empty(10_000, np.uint8), 0)  # an array of its own: no room around it


def test_ranges_are_the_files_bytes_with_part_of_it_cached(data_file):
    path, data = data_file
    _uncache(path)
    # cache a few pieces (a plain buffered read of them), leave the rest on the disk
    with open(path, "rb", buffering=0) as f:
        os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_RANDOM)
        for a in (0, lr.DIRECT_BLOCK + 3 * ALIGN, 2 * lr.DIRECT_BLOCK + 100):
            f.seek(a)
            f.read(2 * lr.MIN_CACHED_RUN)
    with RangeReader(path) as r:
        for offset, n in RANGES:
            out = aligned_buffer(n, offset)
            got = r.readinto(out, offset)
            want = data[offset:offset + n]
            assert got == len(want), (offset, n)
            assert out[:got].tobytes() == want, (offset, n)
        if _direct_works(path):
            assert r.direct > 0 and r.cached > 0, (r.direct, r.cached)
            assert r.buffered == 0
        else:
            assert r.buffered > 0


def test_a_direct_read_leaves_the_page_cache_as_it_was(data_file):
    path, data = data_file
    if not _direct_works(path):
        pytest.skip("no O_DIRECT on this file system")
    _uncache(path)
    with RangeReader(path) as r:
        out = aligned_buffer(SIZE, 0)
        assert r.readinto(out, 0) == SIZE
        assert out.tobytes() == data
        assert r.direct == SIZE and r.cached == 0
        # nothing was cached by the read: a second read goes to the disk again
        again = aligned_buffer(SIZE - 1, 1)
        assert r.readinto(again, 1) == SIZE - 1
        assert r.direct == 2 * SIZE - 1


def test_buffers_not_placed_for_direct_reads_are_read_buffered(data_file):
    path, data = data_file
    _uncache(path)
    with RangeReader(path) as r:
        out = aligned_buffer(70_000, 0)[1:]  # placed for offset 1, read from 0
        assert r.readinto(out, 0) == out.size
        assert out.tobytes() == data[:out.size]
        assert r.direct == 0 and r.buffered + r.cached == out.size


@pytest.mark.parametrize("how", ["no O_DIRECT", "no mincore", "direct read refused"])
def test_the_same_bytes_where_direct_reads_are_not_supported(data_file, monkeypatch, how):
    path, data = data_file
    _uncache(path)
    if how == "no mincore":
        monkeypatch.setattr(lr, "_LIBC", None)
    elif how == "no O_DIRECT":
        real_open = os.open

        def refusing_open(p, flags, *a, **k):
            if flags & getattr(os, "O_DIRECT", 0):
                raise OSError(errno.EINVAL, "Invalid argument")
            return real_open(p, flags, *a, **k)

        monkeypatch.setattr(lr.os, "open", refusing_open)
    else:
        real_preadv = os.preadv

        def refusing_preadv(fd, buffers, offset, *a):
            raise OSError(errno.EINVAL, "Invalid argument")

        monkeypatch.setattr(lr.os, "preadv", refusing_preadv)
        del real_preadv
    with RangeReader(path) as r:
        for offset, n in RANGES:
            out = aligned_buffer(n, offset)
            got = r.readinto(out, offset)
            assert out[:got].tobytes() == data[offset:offset + n], (how, offset, n)
        assert r.direct == 0
        assert r.buffered > 0


def test_ptx_reads_are_the_same_from_a_local_file_and_from_fsspec(tmp_path):
    """The index and the chunks of an uncached local PTX file (read directly) equal those of
    the same bytes on fsspec's memory file system (read through its file object)."""
    local = str(tmp_path / "scan.ptx")
    rng = np.random.default_rng(5)
    write_ptx(local, [random_scan(rng, 300, 700, False), random_scan(rng, 50, 300, True)])
    mem_url = "memory://scans/copy.ptx"
    with fsspec.open(mem_url, "wb") as f, open(local, "rb") as g:
        f.write(g.read())
    _uncache(local)
    a = index_ptx(local, 7, block_bytes=1 << 16)
    b = index_ptx(mem_url, 7, block_bytes=1 << 16)
    assert len(a) == 2 and [h.chunk_offsets for h in a] == [h.chunk_offsets for h in b]
    _uncache(local)
    for ha, hb in zip(a, b, strict=True):
        for c in range(ha.n_chunks):
            x, y = read_chunk(ha, c), read_chunk(hb, c)
            np.testing.assert_array_equal(x.xyz, y.xyz)
            np.testing.assert_array_equal(x.intensity, y.intensity)
            if x.rgb is not None:
                np.testing.assert_array_equal(x.rgb, y.rgb)


def test_a_read_in_a_thread_gives_its_bytes_as_they_come(data_file):
    path, data = data_file
    _uncache(path)
    with RangeReader(path) as r:
        out = aligned_buffer(SIZE, 0)
        pending = r.start(out, 0)
        seen = [pending.wait(k) for k in (1, lr.DIRECT_BLOCK, 2 * lr.DIRECT_BLOCK + 1, SIZE)]
        assert all(a >= k for a, k in zip(seen, (1, lr.DIRECT_BLOCK, 2 * lr.DIRECT_BLOCK + 1,
                                                   SIZE), strict=True))
        assert seen == sorted(seen) and seen[-1] == SIZE
        assert out.tobytes() == data
        # past the end of the file: the read ends with what there is
        tail = aligned_buffer(10_000, SIZE - 100)
        assert r.start(tail, SIZE - 100).wait(10_000) == 100
        assert tail[:100].tobytes() == data[-100:]
        # a read still running when the reader closes is stopped first
        _uncache(path)
        r.start(aligned_buffer(SIZE, 0), 0)
    assert r._pending is None


def test_a_failed_read_raises_in_the_waiting_thread(data_file, monkeypatch):
    path, _ = data_file

    def failing(self, *a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(RangeReader, "readinto", failing)
    with RangeReader(path) as r:
        pending = r.start(aligned_buffer(100, 0), 0)
        with pytest.raises(OSError, match="Input/output error"):
            pending.wait(100)


def test_pages_cached_here_and_there_are_read_with_the_rest(data_file):
    """A file the kernel kept every fifth page of is read in a few large direct requests, not
    one around every cached page; a long cached run is still copied from the cache."""
    path, data = data_file
    if not _direct_works(path):
        pytest.skip("no O_DIRECT on this file system")
    _uncache(path)
    with open(path, "rb", buffering=0) as f:
        os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_RANDOM)
        for page in range(0, SIZE // ALIGN, 5):
            f.seek(page * ALIGN)
            f.read(1)
        f.seek(2 * lr.DIRECT_BLOCK)
        f.read(2 * lr.MIN_CACHED_RUN)  # one long cached run
    with RangeReader(path) as r:
        out = aligned_buffer(SIZE, 0)
        assert r.readinto(out, 0) == SIZE
        assert out.tobytes() == data
        assert r.cached >= 2 * lr.MIN_CACHED_RUN - 2 * ALIGN
        assert r.direct_reads <= 8, r.direct_reads

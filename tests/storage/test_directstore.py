"""Large store objects written and read past the page cache: the same bytes, never half a file."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import zarr

import storage.directstore as ds
import storage.localread as lr
from storage.directstore import DIRECT_MIN_BYTES, DirectLocalStore, read_file, write_file
from storage.localread import RangeReader

SIZES = [0, 1, 4095, 4096, DIRECT_MIN_BYTES - 1, DIRECT_MIN_BYTES, DIRECT_MIN_BYTES + 1,
         3 * (1 << 20) + 17]


def _direct_works(folder: Path) -> bool:
    if lr._LIBC is None:
        return False
    probe = folder / "probe"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_DIRECT, 0o644)
    except OSError:
        return False
    os.close(fd)
    probe.unlink()
    return True


def _cached_fraction(path: Path) -> float:
    """The share of the file's pages in the page cache (mincore)."""
    size = path.stat().st_size
    with RangeReader(str(path)) as r:
        pos, cached = 0, 0
        while pos < size:
            is_cached, stop = r._run(pos, min(size, pos + lr.DIRECT_BLOCK))
            if is_cached is None:
                pytest.skip("mincore is not available")
            cached += (stop - pos) if is_cached else 0
            pos = stop
    return cached / size


@pytest.mark.parametrize("n", SIZES)
def test_a_file_written_and_read_back_is_its_bytes(tmp_path, n):
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    path = tmp_path / "obj"
    write_file(path, data)
    assert path.read_bytes() == data
    assert read_file(path).tobytes() == data
    assert read_file(path, 3, 1000).tobytes() == data[3:1003]
    assert read_file(path, n + 5).size == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["obj"]  # no temporary file left
    write_file(path, data[::-1])  # replaced whole
    assert path.read_bytes() == data[::-1]


def test_a_large_object_is_not_left_in_the_page_cache(tmp_path):
    if not _direct_works(tmp_path):
        pytest.skip("no O_DIRECT on this file system")
    big, small = tmp_path / "big", tmp_path / "small"
    write_file(big, np.ones(4 << 20, np.uint8))
    write_file(small, np.ones(DIRECT_MIN_BYTES // 2, np.uint8))
    assert _cached_fraction(big) < 0.05
    assert _cached_fraction(small) == 1.0  # written through the cache


def test_where_o_direct_is_refused_the_file_is_written_as_any_file(tmp_path, monkeypatch):
    real_open = os.open

    def refusing_open(p, flags, *a, **k):
        if flags & getattr(os, "O_DIRECT", 0):
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_open(p, flags, *a, **k)

    monkeypatch.setattr(ds.os, "open", refusing_open)
    monkeypatch.setattr(lr.os, "open", refusing_open)
    data = np.arange(1 << 20, dtype=np.uint32).tobytes()
    write_file(tmp_path / "obj", data)
    assert (tmp_path / "obj").read_bytes() == data
    assert read_file(tmp_path / "obj").tobytes() == data


def test_a_failed_write_leaves_no_file(tmp_path, monkeypatch):
    if not _direct_works(tmp_path):
        pytest.skip("no O_DIRECT on this file system")
    path = tmp_path / "obj"
    write_file(path, b"old")

    def failing(*a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(ds.os, "pwrite", failing)
    with pytest.raises(OSError, match="Input/output error"):
        write_file(path, np.ones(1 << 20, np.uint8))
    assert path.read_bytes() == b"old"  # the old object, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["obj"]


def test_a_zarr_array_through_it_is_the_same_files_and_values(tmp_path):
    """The point chunks written directly are the files Zarr's own store writes, and read back
    as the same values; keys outside the prefix go through the page cache."""
    rng = np.random.default_rng(4)
    values = rng.normal(size=(64, 1000, 3)).astype(np.float32)
    roots = {}
    for name, store in (("plain", zarr.storage.LocalStore(tmp_path / "plain")),
                        ("direct", DirectLocalStore(tmp_path / "direct", direct_prefix="points/"))):
        g = zarr.open_group(store, mode="w", zarr_format=3)
        for array in ("points/xyz", "maps/difference"):
            a = g.create_array(array, shape=values.shape, chunks=(32, 1000, 3), dtype="float32",
                               compressors=None)
            a[:] = values
        roots[name] = tmp_path / name
        g2 = zarr.open_group(store.with_read_only(True), mode="r", zarr_format=3)
        np.testing.assert_array_equal(g2["points/xyz"][:], values)
        np.testing.assert_array_equal(g2["maps/difference"][:], values)
    if _direct_works(tmp_path):  # (before the comparison below reads them through the cache)
        assert _cached_fraction(roots["direct"] / "points/xyz/c/0/0/0") < 0.05
        assert _cached_fraction(roots["direct"] / "maps/difference/c/0/0/0") == 1.0
    for key in ("points/xyz/c/0/0/0", "points/xyz/c/1/0/0", "maps/difference/c/1/0/0"):
        assert (roots["plain"] / key).read_bytes() == (roots["direct"] / key).read_bytes()

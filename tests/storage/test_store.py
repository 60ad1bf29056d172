"""Tests of the furnace store's scratch staging and its section arrays, on a local folder and on
an fsspec object store (``memory://``)."""

from __future__ import annotations

import uuid

import fsspec
import numpy as np
import pytest

from furnace_wall.storage.encoding import from_stored, to_stored
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.sections_store import inner_chunk
from furnace_wall.storage.store import FurnaceStore


@pytest.fixture(params=["local", "memory"])
def store(request, tmp_path):
    if request.param == "local":
        url = str(tmp_path / "s.zarr")
    else:
        url = f"memory://store-test-{uuid.uuid4().hex}/s.zarr"
    s = FurnaceStore.create(url, attrs={"job": {}})
    yield s
    if request.param == "memory":
        fsspec.filesystem("memory").rm(url.removeprefix("memory://").split("/")[0],
                                       recursive=True)


def test_staged_arrays_read_back_by_row_ranges(store):
    rng = np.random.default_rng(1)
    counts = np.array([3, 0, 5, 2], dtype=np.int64)
    xyz = rng.normal(size=(10, 3))
    pix = rng.integers(0, 1000, 10).astype(np.int32)
    store.staging.write("raster-x/s0-t1", {"xyz": xyz, "pixel": pix}, counts,
                        attrs={"k_min": -4})
    meta = store.staging.meta("raster-x/s0-t1")
    assert meta["counts"] == [3, 0, 5, 2]
    assert meta["attrs"] == {"k_min": -4}
    np.testing.assert_array_equal(store.staging.counts("raster-x/s0-t1"), counts)
    for lo, hi in [(0, 10), (3, 8), (8, 10), (4, 4), (9, 30)]:
        got = store.staging.read("raster-x/s0-t1", ["xyz", "pixel"], lo, hi, meta=meta)
        np.testing.assert_array_equal(got["xyz"], xyz[lo:hi])
        np.testing.assert_array_equal(got["pixel"], pix[lo:hi])
        assert got["xyz"].dtype == np.float64 and got["pixel"].dtype == np.int32
    empty = store.staging.read("raster-x/s0-t1", ["xyz"], 5, 5)["xyz"]
    assert empty.shape == (0, 3)


def test_a_rewritten_staged_piece_reads_back_new(store):
    """Metas are parsed once per content in a process: a rewrite (same size, other counts and
    values) must read back as written, through this handle and a fresh one."""
    key = "sections/s2-t0"
    for k in range(3):
        counts = np.array([k, 4 - k], dtype=np.int64)
        xyz = np.full((4, 3), float(k), dtype=np.float32)
        store.staging.write(key, {"xyz": xyz}, counts, attrs={"round": k})
        for handle in (store, FurnaceStore.open(store.url, mode="r")):
            meta = handle.staging.meta(key)
            assert meta["counts"] == counts.tolist() and meta["attrs"] == {"round": k}
            np.testing.assert_array_equal(handle.staging.read(key, ["xyz"], 0, 4)["xyz"], xyz)


def test_staged_piece_without_meta_is_not_there(store):
    assert store.staging.meta("sections/s0-t0") is None
    with pytest.raises(StoreError, match="no staged piece"):
        store.staging.read("sections/s0-t0", ["xyz"], 0, 1)
    with pytest.raises(ValueError, match="counts say"):
        store.staging.write("sections/s0-t0", {"xyz": np.zeros((2, 3))}, np.array([3]))
    # a rewrite that fails half-way leaves no meta: the torn piece is never read as complete
    store.staging.write("sections/s0-t0", {"xyz": np.ones((2, 3))}, np.array([2]))
    assert store.staging.meta("sections/s0-t0") is not None
    with pytest.raises(ValueError, match="counts say"):
        store.staging.write("sections/s0-t0", {"a": np.ones(1), "xyz": np.ones((3, 3))},
                            np.array([1]))
    assert store.staging.meta("sections/s0-t0") is None


def test_empty_staged_piece_and_removal(store):
    store.staging.write("sections/s1-t0", {"xyz": np.empty((0, 3))}, np.zeros(0, np.int64))
    assert store.staging.meta("sections/s1-t0")["counts"] == []
    assert store.staging.read("sections/s1-t0", ["xyz"], 0, 0)["xyz"].shape == (0, 3)
    store.staging.write("raster-a/s0-t0", {"d": np.ones(2, np.float32)}, np.array([2]))
    store.staging.remove("sections")
    assert store.staging.meta("sections/s1-t0") is None
    assert store.staging.meta("raster-a/s0-t0") is not None
    store.staging.remove("raster-a")
    fs, path = fsspec.core.url_to_fs(store.url)
    assert not fs.exists(path + "/_staging")
    # the store itself is untouched and still opens
    assert FurnaceStore.open(store.url).attrs["job"] == {}


@pytest.mark.parametrize(("unit", "most", "want"),
                         [(1_000_000, 65536, 62_500), (65536, 65536, 65536), (100, 65536, 100),
                          (999_983, 65536, 999_983), (2 ** 20, 65536, 65536)])
def testinner_chunk(unit, most, want):
    got = inner_chunk(unit, most)
    assert got == want
    assert unit % got == 0


def test_sections_written_by_units_of_small_chunks_read_any_range(store):
    rng = np.random.default_rng(4)
    n, chunk = 600_001, 560_000           # units of 560 000 points, Zarr chunks of 140 000
    offsets = np.array([0, 100_000, n], dtype=np.int64)
    origin = (100.0, -20.5, 3.25)  # a site frame away from 0: float32 offsets keep 2 um
    store.sections.create(n, offsets, interval_m=0.05, k0=3, chunk_points=chunk, origin=origin)
    assert store.sections.chunk_points() == chunk
    assert store.sections.array_chunk() == 140_000
    xyz = np.asarray(origin) + rng.normal(scale=8.0, size=(n, 3))
    plane = (np.arange(n) >= 100_000).astype(np.int32)
    scan = rng.integers(0, 12, n).astype(np.int16)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        store.sections.write(start, to_stored(xyz[start:stop], origin), plane[start:stop],
                             scan[start:stop])
    with pytest.raises(ValueError, match="float32 offsets"):
        store.sections.write(0, xyz[:10], plane[:10], scan[:10])
    lay = store.sections.layout()
    assert lay.n_points == n and lay.k0 == 3
    for a, b in [(0, n), (559_999, 560_001), (70_000, 250_000), (n - 1, n)]:
        gx, gp, gs = store.sections.read(a, b)
        assert gx.dtype == np.float64
        np.testing.assert_array_equal(gx, from_stored(to_stored(xyz[a:b], origin), origin))
        assert np.abs(gx - xyz[a:b]).max() <= 2e-6
        np.testing.assert_array_equal(gp, plane[a:b])
        np.testing.assert_array_equal(gs, scan[a:b])


def test_a_short_staged_file_is_an_error_not_fewer_rows(tmp_path):
    store = FurnaceStore.create(str(tmp_path / "s.zarr"), attrs={})
    store.staging.write("a/b", {"x": np.arange(10.0)}, np.array([10]))
    with open(tmp_path / "s.zarr" / "_staging" / "a" / "b" / "x.bin", "r+b") as f:
        f.truncate(40)
    with pytest.raises(StoreError, match="holds 5 of the 10"):
        store.staging.read("a/b", ["x"], 0, 10)
    np.testing.assert_array_equal(store.staging.read("a/b", ["x"], 1, 4)["x"], [1.0, 2.0, 3.0])


def test_points_of_only_missing_returns_are_written_by_a_reopened_store(tmp_path):
    """A chunk of nothing but NaN (a column range of missing returns) is a chunk file like any
    other, also when a task reopens the store (the creation's ``write_empty_chunks`` is not kept
    in the metadata), so a reader cannot tell it from a chunk no task wrote."""
    url = str(tmp_path / "s.zarr")
    FurnaceStore.create(url, attrs={}).points.create(
        0, columns=6, rows=4, chunk_columns=3, has_rgb=False, origin=(1.0, 2.0, 3.0), attrs={})
    task = FurnaceStore.open(url, mode="r+")
    nan = np.full((3, 4, 3), np.nan, dtype=np.float32)
    task.points.write(0, 0, nan, np.full((3, 4), np.nan, dtype=np.float32), None)
    pts = np.arange(36, dtype=np.float32).reshape(3, 4, 3)
    task.points.write(0, 3, pts, np.ones((3, 4), dtype=np.float32), None)
    g = FurnaceStore.open(url).points.group(0)
    for name in ("xyz", "intensity"):
        assert g[name].nchunks_initialized == 2, name
    np.testing.assert_array_equal(g["xyz"][3:6], pts)
    assert np.isnan(g["xyz"][0:3]).all()


def test_the_ledger_keeps_what_each_finished_task_returned_until_its_stage_is_cleared(store):
    fs, path = fsspec.core.url_to_fs(store.url)
    assert store.ledger.done("ingest") == {}
    store.ledger.mark_done("ingest", "s0-c0", {"points": 12, "missing": [1, 2]})
    store.ledger.mark_done("ingest", "s0-c1", None)
    store.ledger.mark_done("raster", "band-0", {"n": 3})
    # a record cut by a kill before its move into place is not a finished task
    with fs.open(path + "/_done/ingest/s1-c0.partial", "wb") as f:
        f.write(b'{"points": ')
    # what a fresh handle (a resumed job) reads back
    again = FurnaceStore.open(store.url, mode="r+")
    assert again.ledger.done("ingest") == {"s0-c0": {"points": 12, "missing": [1, 2]},
                                           "s0-c1": None}
    again.ledger.clear("ingest")
    assert again.ledger.done("ingest") == {}
    assert again.ledger.done("raster") == {"band-0": {"n": 3}}
    again.ledger.clear("raster")
    assert not fs.exists(path + "/_done")
    assert FurnaceStore.open(store.url).attrs["job"] == {}

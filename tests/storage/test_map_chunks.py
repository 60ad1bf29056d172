"""Map chunks: every chunk written, and a chunk that cannot be read is an error, never NaN."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from furnace_wall.storage.map_chunks import LevelChunks, MapChunkError
from furnace_wall.storage.maps import (
    EVERY_CHUNK_WRITTEN,
    create_map,
    difference_array,
    level_geometry,
    write_block,
)
from furnace_wall.storage.metadata_check import broken_metadata
from furnace_wall.storage.store import FurnaceStore

SHAPE = (300, 700)  # chunks of 128 do not divide it: edge chunks are cut short
CHUNK = 128


def make_map(path, data: np.ndarray) -> FurnaceStore:
    store = FurnaceStore.create(str(path), attrs={})
    lv = level_geometry([data.shape], z_min_m=0.0, pixel_z_m=0.01,
                        pixel_theta_rad=2 * math.pi / data.shape[1])
    create_map(store, "nominal", lv, chunk=CHUNK)
    for r in range(0, data.shape[0], CHUNK):
        for c in range(0, data.shape[1], CHUNK):
            write_block(store, "nominal", 0, r, c, data[r:r + CHUNK, c:c + CHUNK])
    return store


def field() -> np.ndarray:
    rng = np.random.default_rng(3)
    data = rng.normal(0.0, 0.01, SHAPE).astype(np.float32)
    data[:CHUNK, :CHUNK] = np.nan  # chunk (0, 0): nothing observed
    data[CHUNK:, 3 * CHUNK:] = np.nan  # and a whole block of chunks
    return data


def chunk_file(path, cr: int, cc: int):
    return path / "maps" / "nominal" / "0" / "difference" / "c" / str(cr) / str(cc)


def test_every_chunk_is_written_all_nan_ones_too(tmp_path):
    path = tmp_path / "s.zarr"
    store = make_map(path, field())
    n_r, n_c = math.ceil(SHAPE[0] / CHUNK), math.ceil(SHAPE[1] / CHUNK)
    for cr in range(n_r):
        for cc in range(n_c):
            assert chunk_file(path, cr, cc).is_file(), (cr, cc)
    assert store.root["maps/nominal"].attrs["furnace_map"][EVERY_CHUNK_WRITTEN] is True


def test_chunks_read_as_written(tmp_path):
    data = field()
    reader = LevelChunks(make_map(tmp_path / "s.zarr", data), "nominal", 0)
    for cr in range(math.ceil(SHAPE[0] / CHUNK)):
        for cc in range(math.ceil(SHAPE[1] / CHUNK)):
            np.testing.assert_array_equal(
                reader.read_chunk(cr, cc),
                data[cr * CHUNK:(cr + 1) * CHUNK, cc * CHUNK:(cc + 1) * CHUNK])


@pytest.mark.parametrize("chunk", [(0, 0), (1, 1), (2, 5)])
def test_a_missing_chunk_is_an_error(tmp_path, chunk):
    path = tmp_path / "s.zarr"
    reader = LevelChunks(make_map(path, field()), "nominal", 0)
    chunk_file(path, *chunk).unlink()
    with pytest.raises(MapChunkError, match=rf"chunk \({chunk[0]}, {chunk[1]}\): missing"):
        reader.read_chunk(*chunk)


def test_a_store_gone_is_an_error_on_any_map(tmp_path):
    path = tmp_path / "s.zarr"
    store = make_map(path, field())
    legacy = store.root["maps/nominal"].attrs["furnace_map"]
    del legacy[EVERY_CHUNK_WRITTEN]
    store.root["maps/nominal"].attrs["furnace_map"] = legacy
    reader = LevelChunks(FurnaceStore.open(str(path)), "nominal", 0)
    assert not reader.every_chunk_written
    # an older map left all-NaN chunks out: a missing chunk there is NaN, as written
    chunk_file(path, 0, 0).unlink()
    assert np.isnan(reader.read_chunk(0, 0)).all()
    shutil.rmtree(path)
    with pytest.raises(MapChunkError, match="the store is gone"):
        reader.read_chunk(1, 1)


def test_a_torn_chunk_is_an_error(tmp_path):
    path = tmp_path / "s.zarr"
    data = field()
    data[:, ::2] = np.nan  # NaN runs: the chunk compresses, as a real map's does
    reader = LevelChunks(make_map(path, data), "nominal", 0)
    f = chunk_file(path, 1, 1)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(MapChunkError, match=r"chunk \(1, 1\): cannot be read"):
        reader.read_chunk(1, 1)


def test_plain_reads_still_work(tmp_path):
    data = field()
    store = make_map(tmp_path / "s.zarr", data)
    reader = LevelChunks(store, "nominal", 0)
    np.testing.assert_array_equal(reader[5:200, 100:650], data[5:200, 100:650])
    np.testing.assert_array_equal(difference_array(store, "nominal", 0)[:], data)


def test_broken_metadata_names_the_cut_file(tmp_path):
    path = tmp_path / "s.zarr"
    make_map(path, field())
    assert broken_metadata(str(path)) is None
    meta = path / "maps" / "nominal" / "0" / "difference" / "zarr.json"
    meta.write_bytes(meta.read_bytes()[:40])
    where, why = broken_metadata(str(path))
    assert where == str(meta)
    assert why.startswith("not JSON")
    (path / "zarr.json").unlink()
    assert broken_metadata(str(path)) == (str(path / "zarr.json"), "missing")

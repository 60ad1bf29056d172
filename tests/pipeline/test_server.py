"""Tests of the tile server (pipeline/server): tile geometry, values, errors, caching, safety.

The server runs for real (uvicorn on a free loopback port in a thread) and is spoken to over
HTTP with httpx, or with raw sockets where the request line itself is the test (path traversal).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from PIL import Image

from furnace_wall.pipeline.server import ServerConfig, create_app
from furnace_wall.pipeline.server.auth import TokenTable
from furnace_wall.pipeline.server.registry import furnace_ids
from furnace_wall.pipeline.server.tiles import ChunkCache, TileGrid, encode_png, read_window
from furnace_wall.storage.errors import JobError, StoreError
from furnace_wall.storage.maps import MAP_CHUNK, create_map, difference_array, level_geometry, write_block
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.colormap import colorize
from furnace_wall.tasks.pyramid import downsample2, pyramid_shapes

REPO = Path(__file__).resolve().parents[2]
SHAPE = (700, 1900)  # rows (z) x columns (theta): no size divides 256 or 512
PIXEL_Z_M = 0.01
Z_MIN_M = 1.5
REGIONS = [
    {"id": 1, "kind": "wearing", "area_m2": 0.35, "mean_depth_m": 0.021, "max_depth_m": 0.05,
     "volume_m3": 0.0074, "centroid_theta_rad": 1.65, "centroid_z_m": 3.5,
     "bbox": [1.45, 2.9, 1.85, 4.1], "n_pixels": 3500},
    {"id": 2, "kind": "scaffolding", "area_m2": 0.8, "mean_depth_m": -0.02,
     "max_depth_m": float("nan"), "volume_m3": 0.016, "centroid_theta_rad": 6.2,
     "centroid_z_m": 6.5, "bbox": [6.0, 6.0, 0.2, 7.0], "n_pixels": 8000},
]


# ---------------------------------------------------------------------- test stores
def difference_field(shape: tuple[int, int] = SHAPE) -> np.ndarray:
    """Two Gaussian bumps of +-5 cm, a fine ripple (1-pixel shifts change colours), NaN holes."""
    nz, nt = shape
    r, c = np.mgrid[0:nz, 0:nt].astype(np.float64)
    d = (0.05 * np.exp(-((r - 200) ** 2 + (c - 500) ** 2) / (2 * 40.0**2))
         - 0.05 * np.exp(-((r - 500) ** 2 + (c - 1400) ** 2) / (2 * 60.0**2))
         + 0.003 * np.sin(0.9 * r) * np.cos(1.7 * c))
    d[300:340, 900:1000] = np.nan
    d[nz - 3:, :40] = np.nan
    d[::97, ::89] = np.nan
    return d.astype(np.float32)


def write_pyramid(store: FurnaceStore, method: str, level0: np.ndarray) -> list[np.ndarray]:
    shapes = pyramid_shapes(level0.shape)
    lv = level_geometry(shapes, z_min_m=Z_MIN_M, pixel_z_m=PIXEL_Z_M,
                        pixel_theta_rad=2 * math.pi / level0.shape[1])
    create_map(store, method, lv)
    levels = [level0]
    for _ in shapes[1:]:
        levels.append(downsample2(levels[-1]))
    for i, a in enumerate(levels):
        for r in range(0, a.shape[0], MAP_CHUNK):
            for c in range(0, a.shape[1], MAP_CHUNK):
                write_block(store, method, i, r, c, a[r:r + MAP_CHUNK, c:c + MAP_CHUNK])
    return levels


def build_store(path: Path, *, version: str | None = "run-1", regions: bool = True,
                shape: tuple[int, int] = SHAPE, sign: float = 1.0, overwrite: bool = False,
                maps_complete: bool = True) -> list[np.ndarray]:
    """A furnace store with ``nominal`` (``sign`` times the test field) and ``robust`` maps;
    ``overwrite`` replaces a store as ``--force`` does, ``maps_complete=False`` leaves the
    raster stage unrecorded (a run in progress)."""
    attrs = {"axis": {"point": [0.0, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]},
             "segments": [{"type": "cylinder", "z_min": Z_MIN_M, "z_max": 8.5, "radius": 3.0}],
             "job": {"name": path.stem}, "stages": {"raster": {}} if maps_complete else {}}
    if version is not None:
        attrs["content_version"] = version
    store = FurnaceStore.create(str(path), attrs=attrs, overwrite=overwrite)
    field = sign * difference_field(shape)
    levels = write_pyramid(store, "nominal", field)
    write_pyramid(store, "robust", -field)
    if regions:
        store.root.require_group("regions/nominal").attrs["regions"] = REGIONS
    return levels


@contextlib.contextmanager
def running(app) -> Iterator[str]:
    """Serve ``app`` with uvicorn on a free loopback port in a thread; yield its base URL."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


def raw_get(base: str, target: str) -> tuple[int, bytes]:
    """Send ``GET target`` exactly as written (no client-side normalisation)."""
    host, port = base.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("stores")
    (root / "a").mkdir()
    (root / "b").mkdir()
    levels = build_store(root / "a" / "bf1.zarr")
    build_store(root / "b" / "bf1.zarr", version=None, regions=False)  # same name: bf1-2
    build_store(root / "b" / "other.zarr", shape=(300, 100))
    build_store(root / "evil.zarr")  # exists on disk, never registered
    return {"root": root, "levels": levels,
            "urls": [str(root / "a" / "bf1.zarr"), str(root / "b" / "bf1.zarr"),
                     str(root / "b" / "other.zarr")]}


@pytest.fixture(scope="module")
def base(stores) -> Iterator[str]:
    with running(create_app(stores["urls"])) as url:
        yield url


@pytest.fixture(scope="module")
def client(base) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=base, timeout=30) as c:
        yield c


def decode_png(body: bytes) -> np.ndarray:
    im = Image.open(io.BytesIO(body))
    assert im.mode == "RGBA"
    return np.asarray(im)


def reference_tile(level: np.ndarray, rows_extent: int, x: int, y: int) -> np.ndarray:
    """Naive tile (NaN padded): flip the level so row 0 is the top, pad it on top to the zoom's
    extent and on the right to the tile, and cut the 256 x 256 window."""
    flipped = level[::-1]
    pad_top = rows_extent - level.shape[0]
    full = np.full((rows_extent + 256, level.shape[1] + 256), np.nan, np.float32)
    full[pad_top:pad_top + level.shape[0], :level.shape[1]] = flipped
    return full[256 * y:256 * y + 256, 256 * x:256 * x + 256]


# ---------------------------------------------------------------------- ids and grid
def test_furnace_ids_come_from_folder_names_and_are_unique():
    ids = furnace_ids(["/data/bf1.zarr", "/other/bf1.zarr/", "s3://bucket/camp/bf1.zarr",
                       "/x/we ird/../name.ZARR", "/d/.zarr", "rel/bf2"])
    assert ids == ["bf1", "bf1-2", "bf1-3", "name", "furnace", "bf2"]


def test_tile_grid_extent_and_counts():
    shapes = pyramid_shapes(SHAPE)
    grid = TileGrid.from_levels(level_geometry(shapes, z_min_m=0.0, pixel_z_m=0.01,
                                               pixel_theta_rad=0.001))
    assert grid.max_zoom == 3
    assert [grid.extent_px(z) for z in range(4)] == [(88, 238), (176, 476), (352, 952),
                                                      (704, 1904)]
    assert grid.tile_counts(3) == (3, 8)
    # the top band at full resolution: 4 padding rows, then level rows 699 down to 448
    w = grid.window(3, 7, 0)
    assert (w.level, w.row_lo, w.row_hi, w.col_lo, w.col_hi, w.dst_row0) == (0, 448, 700,
                                                                              1792, 1900, 4)
    w = grid.window(3, 0, 2)  # bottom band: rows 0..191 at tile rows 0..191
    assert (w.row_lo, w.row_hi, w.dst_row0) == (0, 192, 0)
    assert grid.window(3, 8, 0) is None
    assert grid.window(3, 0, 3) is None
    assert grid.window(4, 0, 0) is None
    assert grid.window(-1, 0, 0) is None
    assert grid.window(0, 0, -1) is None
    # viewer units: the top edge is the same at every zoom, row 0's bottom edge is z_min
    assert math.isclose(grid.z_top_m, 0.0 + 88 * 0.08)


def test_tile_grid_rejects_a_pyramid_that_does_not_halve():
    lv = level_geometry([(700, 1900), (300, 950)], z_min_m=0.0, pixel_z_m=0.01,
                        pixel_theta_rad=0.001)
    with pytest.raises(ValueError, match="does not halve"):
        TileGrid.from_levels(lv)


# ---------------------------------------------------------------------- chunk cache
class CountingArray:
    """A 2-D array that records every slice it is asked for (like a zarr array)."""

    def __init__(self, data: np.ndarray, chunks: tuple[int, int]) -> None:
        self.data, self.chunks, self.shape = data, chunks, data.shape
        self.reads: list[tuple[slice, slice]] = []

    def __getitem__(self, key):
        self.reads.append(key)
        return self.data[key]


def test_read_window_reads_exactly_the_chunks_it_touches():
    rng = np.random.default_rng(1)
    data = rng.normal(size=(700, 1900)).astype(np.float32)
    arr = CountingArray(data, (512, 512))
    cache = ChunkCache(64 * 2**20)
    out = read_window(arr, cache, "k", (300, 556), (500, 756))
    np.testing.assert_array_equal(out, data[300:556, 500:756])
    touched = {(k[0].start // 512, k[1].start // 512) for k in arr.reads}
    assert touched == {(0, 0), (0, 1), (1, 0), (1, 1)}
    for rows, cols in arr.reads:  # whole chunks (clipped at the array's edge)
        assert rows.start % 512 == 0
        assert cols.start % 512 == 0
        assert rows.stop == min(rows.start + 512, 700)
        assert cols.stop == min(cols.start + 512,
                                                                           1900)
    arr.reads.clear()
    read_window(arr, cache, "k", (0, 10), (0, 10))  # warm: no read
    assert arr.reads == []
    assert cache.hits == 1
    out = read_window(arr, None, "k", (650, 700), (1890, 1900))  # no cache: one slice
    np.testing.assert_array_equal(out, data[650:700, 1890:1900])
    assert len(arr.reads) == 1


def test_chunk_cache_is_bounded_and_loads_once_under_contention():
    cache = ChunkCache(max_bytes=3 * 4096)
    calls = []

    def loader(i):
        def load():
            calls.append(i)
            time.sleep(0.01)
            return np.full(1024, i, np.float32)  # 4096 bytes
        return load

    threads = [threading.Thread(target=cache.get, args=("same", loader(0))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [0]
    for i in range(1, 6):
        cache.get(i, loader(i))
    assert cache.nbytes <= 3 * 4096
    assert len(cache) == 3
    assert cache.get(5, loader(99))[0] == 5  # the newest stayed
    with pytest.raises(ValueError, match="read-only"):
        cache.get(5, loader(99))[0] = 1


def test_encode_png_round_trips():
    rng = np.random.default_rng(2)
    for shape in [(3, 5, 4), (256, 256, 4), (1, 1, 4)]:
        rgba = rng.integers(0, 256, size=shape, dtype=np.uint8)
        np.testing.assert_array_equal(decode_png(encode_png(rgba)), rgba)
    with pytest.raises(ValueError, match="RGBA"):
        encode_png(np.zeros((4, 4, 3), np.uint8))


# ---------------------------------------------------------------------- tiles over HTTP
def test_every_tile_matches_the_naive_reference(stores, client):
    levels = stores["levels"]
    top = levels[-1]
    n_tiles = 0
    for zoom in range(len(levels)):
        level = levels[len(levels) - 1 - zoom]
        rows_extent, cols_extent = top.shape[0] << zoom, top.shape[1] << zoom
        for y in range(-(-rows_extent // 256)):
            for x in range(-(-cols_extent // 256)):
                r = client.get(f"/furnaces/bf1/nominal/tiles/{zoom}/{x}/{y}.png")
                assert r.status_code == 200, (zoom, x, y)
                assert r.headers["content-type"] == "image/png"
                want = colorize(reference_tile(level, rows_extent, x, y), vmax_m=0.05)
                np.testing.assert_array_equal(decode_png(r.content), want,
                                              err_msg=f"tile {zoom}/{x}/{y}")
                n_tiles += 1
    assert n_tiles == 1 + 2 + 8 + 24


def test_tile_shows_wearing_red_on_top_and_vmax_changes_colours(stores, client):
    # zoom 0, the wearing bump at level-0 (row 200, col 500) is level-3 (25, 62): tile row
    # 88 - 1 - 25 = 62 from the top
    img = decode_png(client.get("/furnaces/bf1/nominal/tiles/0/0/0.png").content)
    assert img.shape == (256, 256, 4)
    r, g, b, a = img[62, 62]
    assert a == 255
    assert r > 200
    assert g < 120
    assert b < 60
    assert (img[88:, :, 3] == 0).all()
    assert (img[:, 238:, 3] == 0).all()
    blue = decode_png(client.get("/furnaces/bf1/robust/tiles/0/0/0.png").content)[62, 62]
    assert blue[2] > 200
    assert blue[0] < 60
    wide = decode_png(client.get("/furnaces/bf1/nominal/tiles/0/0/0.png?vmax=1").content)
    np.testing.assert_array_equal(wide, colorize(
        reference_tile(stores["levels"][-1], 88, 0, 0), vmax_m=1.0))


@pytest.mark.parametrize("target", [
    "/furnaces/bf1/nominal/tiles/4/0/0.png",        # beyond zoom L
    "/furnaces/bf1/nominal/tiles/3/8/0.png",        # beyond the columns
    "/furnaces/bf1/nominal/tiles/3/0/3.png",        # beyond the rows
    "/furnaces/bf1/nominal/tiles/0/-1/0.png",
    "/furnaces/bf1/nominal/tiles/-1/0/0.png",
    "/furnaces/bf1/nominal/tiles/99999999999999999999/0/0.png",
    "/furnaces/nope/nominal/tiles/0/0/0.png",       # unknown furnace
    "/furnaces/bf1/nope/tiles/0/0/0.png",           # unknown method
    "/furnaces/bf1-2/nominal/regions/extra",
    "/furnaces/bf1/nominal/value?theta=1&z=100",    # outside the map
    "/furnaces/bf1/nominal/value?theta=1&z=1.49",
    "/static/nope.js",
])
def test_not_found(client, target):
    assert client.get(target).status_code == 404


@pytest.mark.parametrize(("target", "status"), [
    ("/furnaces/bf1/nominal/tiles/a/0/0.png", 422),
    ("/furnaces/bf1/nominal/tiles/0/0.5/0.png", 422),
    ("/furnaces/bf1/nominal/tiles/0/0/0.png?vmax=abc", 422),
    ("/furnaces/bf1/nominal/tiles/0/0/0.png?vmax=0", 400),
    ("/furnaces/bf1/nominal/tiles/0/0/0.png?vmax=-0.05", 400),
    ("/furnaces/bf1/nominal/tiles/0/0/0.png?vmax=nan", 400),
    ("/furnaces/bf1/nominal/tiles/0/0/0.png?vmax=inf", 400),
    ("/furnaces/bf1/nominal/value?theta=nan&z=3", 400),
    ("/furnaces/bf1/nominal/value?theta=1&z=-inf", 400),
    ("/furnaces/bf1/nominal/value?theta=1", 422),
    ("/furnaces/bf1/nominal/value?theta=x&z=3", 422),
])
def test_malformed_numbers(client, target, status):
    assert client.get(target).status_code == status


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH", "OPTIONS"])
def test_get_and_head_only(client, method):
    r = client.request(method, "/furnaces/bf1/nominal/tiles/0/0/0.png")
    assert r.status_code == 405
    assert r.headers["allow"] == "GET, HEAD"
    assert r.headers["x-content-type-options"] == "nosniff"


# ---------------------------------------------------------------------- values, regions, metadata
def test_value_is_the_full_resolution_pixel(stores, client):
    level0 = stores["levels"][0]
    pt = 2 * math.pi / SHAPE[1]
    for row, col in [(200, 500), (0, 0), (699, 1899), (333, 17), (320, 950), (0, 89)]:
        theta, z = (col + 0.3) * pt, Z_MIN_M + (row + 0.6) * PIXEL_Z_M
        r = client.get("/furnaces/bf1/nominal/value", params={"theta": theta, "z": z})
        assert r.status_code == 200
        v = r.json()
        assert (v["row"], v["col"]) == (row, col)
        if np.isnan(level0[row, col]):
            assert v["difference_m"] is None
            assert v["observed"] is False
        else:
            assert v["difference_m"] == pytest.approx(float(level0[row, col]), abs=1e-9)
        assert v["arc_m"] == pytest.approx(3.0 * theta)
        wrapped = client.get("/furnaces/bf1/nominal/value",
                             params={"theta": theta - 4 * math.pi, "z": z}).json()
        assert (wrapped["row"], wrapped["col"]) == (row, col)


def test_regions_table_with_nan_as_null(client):
    data = client.get("/furnaces/bf1/nominal/regions").json()
    assert [r["id"] for r in data["regions"]] == [1, 2]
    assert data["regions"][0]["bbox"] == REGIONS[0]["bbox"]
    assert data["regions"][1]["max_depth_m"] is None
    assert client.get("/furnaces/bf1/robust/regions").json()["regions"] == []
    assert client.get("/furnaces/bf1-2/nominal/regions").json()["regions"] == []


def test_listing_and_metadata(client):
    listing = client.get("/furnaces").json()["furnaces"]
    assert [f["id"] for f in listing] == ["bf1", "bf1-2", "other"]
    bf1 = listing[0]
    assert bf1["methods"] == ["nominal", "robust"]
    m = bf1["maps"]["nominal"]
    assert m["shape"] == list(SHAPE)
    assert [lv["shape"] for lv in m["levels"]] == [list(s) for s in pyramid_shapes(SHAPE)]
    assert m["tiles"]["max_zoom"] == 3
    assert m["tiles"]["zoom0_rows"] == 88
    assert m["z_min_m"] == pytest.approx(Z_MIN_M)
    assert m["z_max_m"] == pytest.approx(Z_MIN_M + 700 * PIXEL_Z_M)
    assert bf1["frame"]["axis"]["direction"] == [0.0, 0.0, 1.0]
    assert bf1["frame"]["radius_m"] == pytest.approx(3.0)
    assert m["n_regions"] == 2
    assert client.get("/furnaces/bf1").json() == bf1
    assert "job" not in bf1  # job files hold server paths


# ---------------------------------------------------------------------- HTTP caching and CORS
def test_strong_etag_and_304(client):
    url = "/furnaces/bf1/nominal/tiles/1/1/0.png"
    r = client.get(url)
    etag = r.headers["etag"]
    assert etag.startswith('"')
    assert not etag.startswith("W/")
    assert "max-age" in r.headers["cache-control"]
    for inm in [etag, f'"nope", {etag}', f"W/{etag}", "*"]:
        r304 = client.get(url, headers={"If-None-Match": inm})
        assert r304.status_code == 304
        assert r304.content == b""
        assert r304.headers["etag"] == etag
    assert client.get(url, headers={"If-None-Match": '"nope"'}).status_code == 200
    assert client.get(url + "?vmax=0.1").headers["etag"] != etag
    assert client.get("/furnaces/bf1/robust/tiles/1/1/0.png").headers["etag"] != etag
    assert client.get("/furnaces/bf1-2/nominal/tiles/1/1/0.png").headers["etag"] != etag
    reg = client.get("/furnaces/bf1/nominal/regions")
    assert client.get("/furnaces/bf1/nominal/regions",
                      headers={"If-None-Match": reg.headers["etag"]}).status_code == 304




def test_new_content_version_changes_etag_and_tiles(tmp_path):
    path = tmp_path / "bf9.zarr"
    build_store(path, version="run-1", regions=False)
    app = create_app([str(path)], config=ServerConfig(refresh_s=0.0))
    with running(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        before = c.get("/furnaces/bf9/nominal/tiles/0/0/0.png")
        store = FurnaceStore.open(str(path), mode="r+")
        lv0 = np.full(SHAPE, -0.05, np.float32)
        write_pyramid(store, "nominal", lv0)
        store.set_attrs(content_version="run-2")
        after = c.get("/furnaces/bf9/nominal/tiles/0/0/0.png",
                      headers={"If-None-Match": before.headers["etag"]})
        assert after.status_code == 200
        assert after.headers["etag"] != before.headers["etag"]
        img = decode_png(after.content)
        assert (img[:88, :238, 2] > 200).all()  # all scaffolding blue now
        assert c.get("/furnaces/bf9").json()["content_version"] == "run-2"


def test_version_without_content_version_is_stable_and_follows_attrs(tmp_path):
    for name in ("p", "q"):
        build_store(tmp_path / f"{name}.zarr", version=None, regions=False)
    FurnaceStore.open(str(tmp_path / "q.zarr"), mode="r+").set_attrs(stages={"pyramid": {"t": 1}})
    urls = [str(tmp_path / "p.zarr"), str(tmp_path / "q.zarr")]
    a = create_app(urls).state.furnace.registry
    b = create_app(urls).state.furnace.registry
    versions = [a.get(i).snapshot().version for i in ("p", "q")]
    assert versions == [b.get(i).snapshot().version for i in ("p", "q")]
    assert versions[0] != versions[1]


# ---------------------------------------------------------------------- safety
@pytest.mark.parametrize("target", [
    "/furnaces/../../etc/passwd",
    "/furnaces/%2e%2e/%2e%2e/etc/passwd",
    "/furnaces/%2e%2e%2f%2e%2e%2fetc%2fpasswd/nominal/regions",
    "/furnaces/..%2fevil/nominal/regions",
    "/furnaces/..%2Fb%2Fother/nominal/tiles/0/0/0.png",
    "/furnaces/evil/nominal/regions",
    "/furnaces/evil.zarr/nominal/tiles/0/0/0.png",
    "/furnaces/%2Fetc%2Fpasswd/nominal/regions",
    "/furnaces//etc/passwd/nominal/regions",
    "/furnaces/bf1/..%2F..%2Fevil/regions",
    "/static/../app.py",
    "/static/%2e%2e/app.py",
    "/static/..%2fapp.py",
    "/static//etc/passwd",
    "/static/%2Fetc%2Fpasswd",
    "/static/vendor/../../registry.py",
])
def test_hostile_paths_never_reach_the_filesystem(stores, base, target):
    status, body = raw_get(base, target)
    assert status == 404, target
    assert b"root:" not in body
    assert b"import" not in body
    assert b"zarr_format" not in body
    # the store "evil.zarr" exists beside the served ones but was never registered
    assert (stores["root"] / "evil.zarr" / "zarr.json").exists()


def test_absolute_store_path_as_id_is_not_found(stores, base, client):
    for url in stores["urls"]:
        assert client.get(f"/furnaces/{url}/nominal/regions").status_code == 404
        quoted = url.replace("/", "%2F")
        status, _ = raw_get(base, f"/furnaces/{quoted}/nominal/regions")
        assert status == 404


def test_stores_are_opened_read_only(stores):
    registry = create_app(stores["urls"]).state.furnace.registry
    src = registry.get("bf1").snapshot().maps["nominal"]
    with pytest.raises(ValueError, match="read-only"):
        src.arrays[0].array[1:2, 1:2] = 1.0
    level0 = difference_array(FurnaceStore.open(stores["urls"][0]), "nominal", 0)
    assert level0[1, 1] == stores["levels"][0][1, 1]


def _tree(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_serves_a_store_it_cannot_write(tmp_path):
    """The server in a child process that cannot write the store (a read-only bind mount in a
    private mount namespace when root; file modes otherwise)."""
    path = tmp_path / "ro.zarr"
    build_store(path, regions=True)
    before = _tree(path)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    serve = (f"from furnace_wall.pipeline.server import serve; serve([{str(path)!r}], port={port}, "
             f"log_level='warning')")
    probe = f"touch {path}/probe 2>/dev/null && exit 97"
    if os.geteuid() == 0:
        if shutil.which("unshare") is None or subprocess.run(
                ["unshare", "-m", "true"], capture_output=True).returncode != 0:
            pytest.skip("root without mount namespaces: cannot make a store unwritable")
        cmd = ["unshare", "-m", "--propagation", "private", "sh", "-c",
               f"mount --bind {path} {path} && mount -o remount,ro,bind {path} && {probe}; "
               f"exec {sys.executable} -c \"{serve}\""]
    else:
        for p in [path, *path.rglob("*")]:
            p.chmod(0o555 if p.is_dir() else 0o444)
        cmd = ["sh", "-c", f"{probe}; exec {sys.executable} -c \"{serve}\""]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                out, err = proc.communicate()
                pytest.fail(f"server exited {proc.returncode}: {err.decode()[-2000:]}")
            try:
                httpx.get(url + "/furnaces", timeout=2)
                break
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    pytest.fail("server did not start")
                time.sleep(0.1)
        with httpx.Client(base_url=url, timeout=30) as c:
            assert c.get("/furnaces/ro").json()["methods"] == ["nominal", "robust"]
            for z in range(4):
                assert c.get(f"/furnaces/ro/nominal/tiles/{z}/0/0.png").status_code == 200
            assert c.get("/furnaces/ro/nominal/value?theta=1.65&z=3.5").status_code == 200
            assert len(c.get("/furnaces/ro/nominal/regions").json()["regions"]) == 2
    finally:
        proc.terminate()
        proc.wait(10)
        if os.geteuid() != 0:
            for p in [path, *path.rglob("*")]:
                p.chmod(0o755 if p.is_dir() else 0o644)
    assert _tree(path) == before


def test_bounded_concurrency_answers_503_past_the_queue(stores, monkeypatch):
    import furnace_wall.pipeline.server.app as server_app

    gate = threading.Event()
    real = server_app.render_tile

    def slow_render(*args, **kwargs):
        gate.wait(20)
        return real(*args, **kwargs)

    monkeypatch.setattr(server_app, "render_tile", slow_render)
    app = create_app(stores["urls"], config=ServerConfig(render_threads=1, max_pending=2))
    with running(app) as url:
        results: list[tuple[int, str | None]] = []
        lock = threading.Lock()

        def fetch(i):
            r = httpx.get(f"{url}/furnaces/bf1/nominal/tiles/3/{i}/0.png", timeout=30)
            with lock:
                results.append((r.status_code, r.headers.get("retry-after")))

        threads = [threading.Thread(target=fetch, args=(i,)) for i in range(6)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while sum(1 for s, _ in results if s == 503) < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        gate.set()
        for t in threads:
            t.join(30)
    assert sorted(s for s, _ in results) == [200, 200, 503, 503, 503, 503]
    assert all(ra == "1" for s, ra in results if s == 503)


# ---------------------------------------------------------------------- tokens
@pytest.fixture(scope="module")
def tokens_base(stores, tmp_path_factory) -> Iterator[str]:
    f = tmp_path_factory.mktemp("tokens") / "tokens.toml"
    digest = hashlib.sha256(b"hashed-token-for-other-0001").hexdigest()
    f.write_text(f'[tokens]\n"tenant-a-token-0001" = ["bf1"]\n"admin-token-0001" = ["*"]\n'
                 f'"sha256:{digest}" = ["other"]\n')
    with running(create_app(stores["urls"], str(f))) as url:
        yield url


def test_tokens_scope_furnaces(tokens_base):
    def get(path, token=None):
        h = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.get(tokens_base + path, headers=h, timeout=30)

    r = get("/furnaces/bf1/nominal/tiles/0/0/0.png")
    assert r.status_code == 401
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert get("/furnaces", "wrong-token").status_code == 401
    assert get("/furnaces/bf1/nominal/tiles/0/0/0.png", "tenant-a-token-000").status_code == 401
    a = "tenant-a-token-0001"
    ok = get("/furnaces/bf1/nominal/tiles/0/0/0.png", a)
    assert ok.status_code == 200
    assert ok.headers["cache-control"].startswith("private")
    assert "authorization" in ok.headers["vary"].lower()
    assert [f["id"] for f in get("/furnaces", a).json()["furnaces"]] == ["bf1"]
    foreign = get("/furnaces/other/nominal/tiles/0/0/0.png", a)
    unknown = get("/furnaces/nobody/nominal/tiles/0/0/0.png", a)
    assert foreign.status_code == unknown.status_code == 404
    assert foreign.content == unknown.content.replace(b"nobody", b"other")
    assert get("/furnaces/other", a).status_code == 404
    assert get("/furnaces/other/nominal/value?theta=1&z=2", a).status_code == 404
    assert [f["id"] for f in get("/furnaces", "admin-token-0001").json()["furnaces"]] == [
        "bf1", "bf1-2", "other"]
    h = "hashed-token-for-other-0001"
    assert get("/furnaces/other/nominal/regions", h).status_code == 200
    assert get("/furnaces/bf1/nominal/regions", h).status_code == 404
    assert get("/", None).status_code == 200  # the viewer page itself holds no data


def test_tokens_file_errors(tmp_path):
    bad = tmp_path / "t.toml"
    for text, match in [("[tokens\n", "not TOML"), ("x = 1\n", "no \\[tokens\\]"),
                        ('[tokens]\n"a" = "bf1"\n', "list of furnace ids"),
                        ('[tokens]\n"sha256:xyz" = ["a"]\n', "SHA-256"),
                        ('[tokens]\n" a" = ["a"]\n', "without spaces")]:
        bad.write_text(text)
        with pytest.raises(JobError, match=match):
            TokenTable.load(bad)
    with pytest.raises(JobError, match="cannot read"):
        TokenTable.load(tmp_path / "missing.toml")
    table = TokenTable.from_mapping({"tok-1": ["a", "b"]})
    assert table.allowed("Bearer tok-1") == {"a", "b"}
    assert table.allowed("bearer tok-1") == {"a", "b"}
    assert table.allowed("Basic tok-1") is None
    assert table.allowed(None) is None
    assert table.check_ids(["a"]) == ["b"]


# ---------------------------------------------------------------------- start-up errors, static
def test_start_up_errors(tmp_path, stores):
    with pytest.raises(StoreError, match="no furnace store"):
        create_app([str(tmp_path / "missing.zarr")])
    path = tmp_path / "bad.zarr"
    store = FurnaceStore.create(str(path), attrs={"stages": {"raster": {}}})
    lv = level_geometry([(700, 1900), (300, 950)], z_min_m=0.0, pixel_z_m=0.01,
                        pixel_theta_rad=0.001)
    create_map(store, "nominal", lv)
    with pytest.raises(StoreError, match="does not halve"):
        create_app([str(path)])


def test_viewer_page_and_bundled_files(client):
    page = client.get("/")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert page.headers["x-content-type-options"] == "nosniff"
    for src in ["static/vendor/leaflet.js", "static/vendor/leaflet.css", "static/viewer.js",
                "static/viewer.css"]:
        assert src in page.text
        assert client.get("/" + src).status_code == 200
    assert client.get("/static/vendor/images/layers.png").headers["content-type"] == "image/png"
    assert "BSD" in client.get("/static/vendor/LEAFLET-LICENSE.txt").text
    legend = decode_png(client.get("/colormap.png").content)
    assert legend[0, 0, 2] > 200
    assert legend[0, -1, 0] > 200

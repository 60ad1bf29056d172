"""The tile server never serves what it cannot read, and answers every request the same way.

Chunks and stores deleted, torn, restored or replaced under a running server; value probes at
any finite number; the headers of 500 answers; HEAD on every GET route; ``Vary`` with tokens;
TileJSON; CORS; ``/healthz``; ``furnace serve`` on bad tokens files and cut stores; and a
fuzzed tokens file. The server runs for real (uvicorn in a thread, ``test_server.running``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

try:
    from tests.pipeline.test_server import (
        PIXEL_Z_M,
        SHAPE,
        Z_MIN_M,
        build_store,
        decode_png,
        reference_tile,
        running,
    )
except ImportError:  # pytest's rootdir-less import mode
    from test_server import (  # type: ignore[no-redef]
        PIXEL_Z_M,
        SHAPE,
        Z_MIN_M,
        build_store,
        decode_png,
        reference_tile,
        running,
    )

from furnace_wall.pipeline.server import ServerConfig, create_app
from furnace_wall.pipeline.server.auth import TokenTable
from furnace_wall.storage.errors import JobError
from furnace_wall.storage.maps import write_block
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.colormap import colorize
from furnace_wall.tasks.raster import MapGrid, pixel_indices

TWO_PI = 2 * math.pi
CHUNK0 = Path("maps/nominal/0/difference/c/0/0")  # level 0 rows 0-511, columns 0-511


def tile_over_chunk0(levels: list[np.ndarray]) -> str:
    """A full-resolution tile that shows level 0's chunk (0, 0) (its bottom-left band)."""
    max_zoom = len(levels) - 1
    rows_extent = levels[-1].shape[0] << max_zoom
    return f"/furnaces/bf1/nominal/tiles/{max_zoom}/0/{(rows_extent - 1) // 256}.png"


def wait_until(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


# ---------------------------------------------------------------------- data that cannot be read
@pytest.mark.parametrize("damage", ["deleted", "torn"])
def test_a_chunk_that_cannot_be_read_is_a_logged_500_never_a_blank_tile(tmp_path, caplog, damage):
    path = tmp_path / "bf1.zarr"
    levels = build_store(path)
    chunk = path / CHUNK0
    if damage == "deleted":
        chunk.unlink()
    else:  # half its bytes: a map chunk with NaN runs, which lz4 compresses as real maps are
        block = levels[0][:512, :512].copy()
        block[:, ::2] = np.nan
        write_block(FurnaceStore.open(str(path), mode="r+"), "nominal", 0, 0, 0, block)
        chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    app = create_app([str(path)], config=ServerConfig(refresh_s=3600))
    caplog.set_level(logging.ERROR)
    with running(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        r = c.get(tile_over_chunk0(levels))
        assert r.status_code == 500
        assert "etag" not in r.headers
        assert r.headers["cache-control"] == "no-store"
        assert r.headers["x-content-type-options"] == "nosniff"
        # the value probe inside the chunk, and once more (a failed chunk is never cached)
        probe = {"theta": 10.5 * TWO_PI / SHAPE[1], "z": Z_MIN_M + 10.5 * PIXEL_Z_M}
        for _ in range(2):
            assert c.get("/furnaces/bf1/nominal/value", params=probe).status_code == 500
        # the rest of the map is served as it is
        max_zoom = len(levels) - 1
        ok = c.get(f"/furnaces/bf1/nominal/tiles/{max_zoom}/7/0.png")
        assert ok.status_code == 200
        np.testing.assert_array_equal(decode_png(ok.content), colorize(
            reference_tile(levels[0], levels[-1].shape[0] << max_zoom, 7, 0), vmax_m=0.05))
    assert any("chunk (0, 0)" in rec.getMessage() for rec in caplog.records
               if rec.levelno >= logging.ERROR)


def test_a_store_deleted_then_restored_is_404_then_served_afresh(tmp_path):
    path = tmp_path / "bf1.zarr"
    levels = build_store(path)
    build_store(tmp_path / "other.zarr", shape=(300, 100))
    max_zoom = len(levels) - 1
    rows_extent = levels[-1].shape[0] << max_zoom
    warm = f"/furnaces/bf1/nominal/tiles/{max_zoom}/7/0.png"
    cold = tile_over_chunk0(levels)
    app = create_app([str(path), str(tmp_path / "other.zarr")],
                     config=ServerConfig(refresh_s=0.5))
    with running(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        first = c.get(warm)
        assert first.status_code == 200
        assert c.get("/healthz").json() == {"status": "ok", "furnaces": 2}
        moved = tmp_path / "elsewhere"
        shutil.move(path, moved)
        # a chunk never read before: an error, not NaN (and the furnace re-checks at once)
        assert c.get(cold).status_code in (404, 500)
        assert wait_until(lambda: c.get(warm).status_code == 404)
        for target in ["/furnaces/bf1", "/furnaces/bf1/nominal/regions",
                       "/furnaces/bf1/nominal/tilejson.json",
                       "/furnaces/bf1/nominal/value?theta=1&z=3"]:
            assert c.get(target).status_code == 404, target
        assert [f["id"] for f in c.get("/furnaces").json()["furnaces"]] == ["other"]
        assert c.get("/healthz").json() == {"status": "ok", "furnaces": 1}
        shutil.move(moved, path)
        assert wait_until(lambda: c.get(cold).status_code == 200)
        for target, x, y in [(cold, 0, (rows_extent - 1) // 256), (warm, 7, 0)]:
            r = c.get(target)
            np.testing.assert_array_equal(decode_png(r.content), colorize(
                reference_tile(levels[0], rows_extent, x, y), vmax_m=0.05), err_msg=target)
        # the same run restored: the same bytes, so the same strong ETag is right
        assert c.get(warm).headers["etag"] == first.headers["etag"]
        assert c.get("/healthz").json()["furnaces"] == 2


def test_a_store_that_cannot_be_read_is_503_until_it_can(tmp_path, caplog):
    path = tmp_path / "bf1.zarr"
    build_store(path, regions=False)
    meta = path / "zarr.json"
    good = meta.read_bytes()
    app = create_app([str(path)], config=ServerConfig(refresh_s=0.2))
    caplog.set_level(logging.ERROR)
    with running(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        assert c.get("/furnaces/bf1/nominal/tiles/0/0/0.png").status_code == 200
        meta.write_bytes(good[: len(good) // 2])
        assert wait_until(lambda: c.get("/furnaces/bf1").status_code == 503)
        r = c.get("/furnaces/bf1/nominal/tiles/0/0/0.png")
        assert r.status_code == 503
        assert int(r.headers["retry-after"]) >= 1
        assert c.get("/healthz").json() == {"status": "ok", "furnaces": 0}
        meta.write_bytes(good)
        assert wait_until(lambda: c.get("/furnaces/bf1/nominal/tiles/0/0/0.png").status_code
                          == 200)
    assert any(f"{meta}: not JSON" in rec.getMessage() for rec in caplog.records)


def test_a_forced_rerun_is_not_served_half_written_and_gets_new_etags(tmp_path):
    path = tmp_path / "bf1.zarr"
    levels = build_store(path, version="run-1")
    max_zoom = len(levels) - 1
    rows_extent = levels[-1].shape[0] << max_zoom
    target = f"/furnaces/bf1/nominal/tiles/{max_zoom}/1/1.png"
    app = create_app([str(path)], config=ServerConfig(refresh_s=0.2))
    with running(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        before = c.get(target)
        assert before.status_code == 200
        # `--force`: the store is created afresh; its maps exist before the raster stage ends
        build_store(path, version=None, sign=-1.0, overwrite=True, maps_complete=False)
        assert wait_until(lambda: c.get(target).status_code == 404)
        assert c.get("/furnaces/bf1").json()["methods"] == []
        # the run completes: its own run id
        FurnaceStore.open(str(path), mode="r+").set_attrs(stages={"raster": {}},
                                                          content_version="run-2")
        assert wait_until(lambda: c.get(target).status_code == 200)
        after = c.get(target, headers={"If-None-Match": before.headers["etag"]})
        assert after.status_code == 200
        assert after.headers["etag"] != before.headers["etag"]
        np.testing.assert_array_equal(decode_png(after.content), colorize(
            reference_tile(-levels[0], rows_extent, 1, 1), vmax_m=0.05))
        assert c.get("/furnaces/bf1").json()["content_version"] == "run-2"


# ---------------------------------------------------------------------- value probes
@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("safety")
    levels = build_store(root / "bf1.zarr")
    build_store(root / "other.zarr", shape=(300, 100))
    urls = [str(root / "bf1.zarr"), str(root / "other.zarr")]
    with running(create_app(urls)) as url, httpx.Client(base_url=url, timeout=30) as c:
        yield {"urls": urls, "levels": levels, "client": c, "url": url}


@pytest.mark.parametrize(("theta", "z", "status"), [
    ("1", "1e308", 404), ("1", "-1e308", 404), ("1", "1.7976931348623157e308", 404),
    ("1e308", "3", 200), ("-1e308", "3", 200), ("1.7976931348623157e308", "3", 200),
    ("5e-324", "3", 200), ("-5e-324", "3", 200), ("1", "5e-324", 404),
    ("1", "nan", 400), ("inf", "3", 400), ("-inf", "3", 400), ("1", "1e309", 400),
])
def test_value_probes_at_any_finite_number_are_200_or_404(served, theta, z, status):
    r = served["client"].get(f"/furnaces/bf1/nominal/value?theta={theta}&z={z}")
    assert r.status_code == status, r.text
    assert r.headers["x-content-type-options"] == "nosniff"


def _angles() -> list[float]:
    pt = TWO_PI / SHAPE[1]
    f32 = [np.float32(v) for v in (-1e-16, -1e-30, -1e-7, TWO_PI, -TWO_PI * 0.5, 3.0, pt)]
    return [-1e-16, -1e-30, -0.0, 0.0, np.nextafter(TWO_PI, 0.0), TWO_PI * (1 - 1e-12),
            -np.nextafter(TWO_PI, 0.0), -pt, pt, 1e-300, -1e-300, 3.0, -3.0, 6.2,
            *(float(v) for v in f32)]


def test_angles_wrap_as_the_rasteriser_bins_them(served):
    """Oracle: the rasteriser's own binning (a numba kernel) of a point at the same (theta, z),
    in float64 and from float32 angles (the server gets their exact decimal text)."""
    c = served["client"]
    grid = MapGrid(n_theta=SHAPE[1], n_z=SHAPE[0], z_min_m=Z_MIN_M, pixel_z_m=PIXEL_Z_M)
    z = Z_MIN_M + 123.5 * PIXEL_Z_M
    col0 = c.get("/furnaces/bf1/nominal/value", params={"theta": 0.0, "z": z}).json()["col"]
    assert col0 == 0
    for theta in _angles():
        rows, cols = pixel_indices(np.array([theta]), np.array([z]), grid=grid)
        got = c.get("/furnaces/bf1/nominal/value", params={"theta": repr(float(theta)), "z": z})
        assert got.status_code == 200, theta
        assert (got.json()["row"], got.json()["col"]) == (rows[0], cols[0]), theta
        assert 0.0 <= got.json()["theta_rad"] < TWO_PI
    for theta in (np.float32(-1e-16), np.float32(-1e-30)):
        rows, cols = pixel_indices(np.array([theta], np.float32), np.array([z], np.float32),
                                   grid=grid)
        assert cols[0] == 0
        got = c.get("/furnaces/bf1/nominal/value", params={"theta": repr(float(theta)), "z": z})
        assert got.json()["col"] == 0
    # -1e-16 is the angle 0, in the same column as 0 (the probe); so are the negative
    # subnormals, which the rasteriser's column-space wrap leaves negative and drops
    zero = c.get("/furnaces/bf1/nominal/value?theta=0&z=3").json()
    for tiny_text in ("-1e-16", "-5e-324", "-2.2250738585072014e-308"):
        tiny = c.get(f"/furnaces/bf1/nominal/value?theta={tiny_text}&z=3").json()
        assert (tiny["row"], tiny["col"]) == (zero["row"], zero["col"]), tiny_text
        assert tiny["difference_m"] == zero["difference_m"]


def test_far_angles_wrap_to_the_column_of_their_exact_remainder(served):
    c = served["client"]
    grid = MapGrid(n_theta=SHAPE[1], n_z=SHAPE[0], z_min_m=Z_MIN_M, pixel_z_m=PIXEL_Z_M)
    z = 3.0
    for theta in (1e308, -1e308, 123456.789, -98765.4321, 4 * TWO_PI + 0.3):
        exact = math.fmod(theta, TWO_PI)  # exact in floating point: the oracle's reduction
        _, cols = pixel_indices(np.array([exact]), np.array([z]), grid=grid)
        assert c.get("/furnaces/bf1/nominal/value",
                     params={"theta": repr(float(theta)), "z": z}).json()["col"] == cols[0], theta


# ---------------------------------------------------------------------- headers on every answer
def test_500_answers_carry_the_headers_every_answer_carries(tmp_path, monkeypatch):
    import furnace_wall.pipeline.server.app as server_app

    path = tmp_path / "bf1.zarr"
    build_store(path, regions=False)
    tokens = tmp_path / "tokens.toml"
    tokens.write_text('[tokens]\n"tok-0001" = ["*"]\n')

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the renderer")

    monkeypatch.setattr(server_app, "render_tile", broken)
    origin = "https://dash.example"
    app = create_app([str(path)], str(tokens), config=ServerConfig(cors_origins=(origin,)))
    auth = {"Authorization": "Bearer tok-0001", "Origin": origin}
    with running(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        ok = c.get("/furnaces/bf1/nominal/regions", headers=auth)
        bad = c.get("/furnaces/bf1/nominal/tiles/0/0/0.png", headers=auth)
        head = c.head("/furnaces/bf1/nominal/tiles/0/0/0.png", headers=auth)
    assert ok.status_code == 200
    assert bad.status_code == head.status_code == 500
    assert bad.json() == {"detail": "internal error"}
    assert head.content == b""
    for name in ("x-content-type-options", "access-control-allow-origin", "vary"):
        assert bad.headers.get(name) == ok.headers.get(name), name
    assert "authorization" in bad.headers["vary"].lower()
    assert bad.headers["access-control-allow-origin"] == origin
    assert bad.headers["cache-control"] == "no-store"


def _get_routes(app) -> list[str]:
    """Every GET route of the app as a concrete URL (path parameters filled in)."""
    fill = {"{fid}": "bf1", "{method}": "nominal", "{z}": "1", "{x}": "1", "{y}": "0",
            "{name:path}": "viewer.js"}
    query = {"/furnaces/{fid}/{method}/value": "?theta=1.65&z=3.5",
             "/furnaces/{fid}/{method}/tiles/{z}/{x}/{y}.png": "?vmax=0.1"}
    urls = []
    for route in app.routes:
        if "GET" not in getattr(route, "methods", ()):
            continue
        path = route.path
        url = path
        for key, value in fill.items():
            url = url.replace(key, value)
        assert "{" not in url, f"a route this test does not know how to fill: {path}"
        urls.append(url + query.get(path, ""))
    return urls


def test_head_works_on_every_get_route(served):
    c = served["client"]
    app = create_app(served["urls"])
    urls = _get_routes(app)
    assert {"/", "/healthz", "/furnaces", "/furnaces/bf1", "/colormap.png",
            "/furnaces/bf1/nominal/tilejson.json", "/furnaces/bf1/nominal/regions"} <= set(urls)
    for url in urls:
        get = c.get(url)
        head = c.head(url)
        assert get.status_code == 200, url
        assert head.status_code == 200, url
        assert head.content == b"", url
        assert int(head.headers["content-length"]) == len(get.content), url
        same = {k: v for k, v in get.headers.items() if k != "date"}
        assert {k: v for k, v in head.headers.items() if k != "date"} == same, url
        if "etag" in get.headers:
            cond = c.head(url, headers={"If-None-Match": get.headers["etag"]})
            assert cond.status_code == 304, url
    # and the errors: the same status and headers, no body
    for url in ["/furnaces/nope", "/furnaces/bf1/nominal/tiles/9/0/0.png",
                "/furnaces/bf1/nominal/value?theta=nan&z=3"]:
        get, head = c.get(url), c.head(url)
        assert head.status_code == get.status_code, url
        assert head.content == b""


def test_with_tokens_401_and_404_vary_on_authorization(served, tmp_path):
    tokens = tmp_path / "tokens.toml"
    tokens.write_text('[tokens]\n"tenant-a-0001" = ["bf1"]\n')
    with running(create_app(served["urls"], str(tokens))) as url, \
            httpx.Client(base_url=url, timeout=30) as c:
        a = {"Authorization": "Bearer tenant-a-0001"}
        answers = {
            "no token": c.get("/furnaces/bf1/nominal/tiles/0/0/0.png"),
            "bad token": c.get("/furnaces", headers={"Authorization": "Bearer nope"}),
            "foreign": c.get("/furnaces/other/nominal/regions", headers=a),
            "unknown": c.get("/furnaces/nobody", headers=a),
            "no tile": c.get("/furnaces/bf1/nominal/tiles/9/0/0.png", headers=a),
            "ok": c.get("/furnaces/bf1/nominal/tiles/0/0/0.png", headers=a),
        }
        health = c.get("/healthz")
    assert [r.status_code for r in answers.values()] == [401, 401, 404, 404, 404, 200]
    for what, r in answers.items():
        assert "authorization" in r.headers.get("vary", "").lower(), what
    assert health.status_code == 200  # no token needed
    assert health.json() == {"status": "ok", "furnaces": 2}


# ---------------------------------------------------------------------- TileJSON and CORS
def test_tilejson_describes_the_tiles_in_map_units(served):
    c = served["client"]
    levels = served["levels"]
    doc = c.get("/furnaces/bf1/nominal/tilejson.json").json()
    assert doc["tilejson"] == "3.0.0"
    assert (doc["minzoom"], doc["maxzoom"]) == (0, len(levels) - 1)
    assert doc["scheme"] == "xyz"
    assert doc["bounds"] == pytest.approx([0.0, Z_MIN_M, TWO_PI, Z_MIN_M + SHAPE[0] * PIXEL_Z_M])
    west, south, east, north = doc["bounds"]
    lon, lat, zoom = doc["center"]
    assert west <= lon <= east
    assert south <= lat <= north
    assert doc["minzoom"] <= zoom <= doc["maxzoom"]
    assert doc["units"]["bounds"] == ["rad", "m", "rad", "m"]
    assert "WGS84" in doc["description"]
    scale = doc["color_scale"]
    assert (scale["vmin_m"], scale["vmax_m"]) == (-0.05, 0.05)
    for stop in scale["stops"]:  # each stop is the colour a tile shows for its value
        rgb = colorize(np.array([[stop["value_m"]]], np.float32), vmax_m=0.05)[0, 0, :3]
        assert stop["color"] == "#" + bytes(rgb).hex()
    assert c.get(scale["legend_url"]).headers["content-type"] == "image/png"
    # the template resolves to the tiles themselves, at every zoom's corner tile
    (template,) = doc["tiles"]
    assert template.startswith(served["url"] + "/")
    rows_extent = levels[-1].shape[0]
    for zoom in range(doc["maxzoom"] + 1):
        level = levels[len(levels) - 1 - zoom]
        r = c.get(template.format(z=zoom, x=0, y=0))
        assert r.status_code == 200
        np.testing.assert_array_equal(decode_png(r.content), colorize(
            reference_tile(level, rows_extent << zoom, 0, 0), vmax_m=0.05))
    # tile_grid's formula: the top edge of tile (0, 0) at every zoom is z_top_m
    g = doc["tile_grid"]
    assert g["z_top_m"] - g["zoom0_rows"] * g["unit_z_m"] == pytest.approx(Z_MIN_M)
    # vmax is carried into the template, and the value template answers
    wide = c.get("/furnaces/bf1/nominal/tilejson.json?vmax=0.2").json()
    assert wide["tiles"][0].endswith(".png?vmax=0.2")
    assert wide["color_scale"]["vmax_m"] == 0.2
    r = c.get(wide["tiles"][0].format(z=0, x=0, y=0))
    np.testing.assert_array_equal(decode_png(r.content), colorize(
        reference_tile(levels[-1], rows_extent, 0, 0), vmax_m=0.2))
    probe = c.get(doc["value_url"].format(theta_rad=1.65, z_m=3.5))
    assert probe.status_code == 200
    assert c.get(doc["regions_url"]).status_code == 200
    for bad, status in [("/furnaces/bf1/nope/tilejson.json", 404),
                        ("/furnaces/nope/nominal/tilejson.json", 404),
                        ("/furnaces/bf1/nominal/tilejson.json?vmax=0", 400)]:
        assert c.get(bad).status_code == status, bad
    etag = c.get("/furnaces/bf1/nominal/tilejson.json").headers["etag"]
    assert c.get("/furnaces/bf1/nominal/tilejson.json",
                 headers={"If-None-Match": etag}).status_code == 304


def test_no_cors_headers_by_default(served):
    c = served["client"]
    r = c.get("/furnaces/bf1/nominal/tiles/0/0/0.png", headers={"Origin": "https://x.example"})
    assert r.status_code == 200
    assert not any(k.startswith("access-control-") for k in r.headers)
    pre = c.options("/furnaces/bf1/nominal/tiles/0/0/0.png", headers={
        "Origin": "https://x.example", "Access-Control-Request-Method": "GET"})
    assert pre.status_code == 405
    assert "access-control-allow-origin" not in pre.headers


def test_cors_origins_preflight_and_simple_requests(served):
    dash = "https://dash.example:8443"
    config = ServerConfig(cors_origins=(dash, "http://localhost:3000"))
    with running(create_app(served["urls"], config=config)) as url, \
            httpx.Client(base_url=url, timeout=30) as c:
        tile = "/furnaces/bf1/nominal/tiles/0/0/0.png"
        simple = c.get(tile, headers={"Origin": dash})
        assert simple.headers["access-control-allow-origin"] == dash
        assert "etag" in simple.headers["access-control-expose-headers"].lower()
        assert "origin" in simple.headers["vary"].lower()
        missing = c.get("/furnaces/nope", headers={"Origin": dash})
        assert missing.status_code == 404
        assert missing.headers["access-control-allow-origin"] == dash
        other = c.get(tile, headers={"Origin": "https://evil.example"})
        assert other.status_code == 200
        assert "access-control-allow-origin" not in other.headers
        pre = c.options(tile, headers={"Origin": dash, "Access-Control-Request-Method": "GET",
                                       "Access-Control-Request-Headers": "authorization"})
        assert pre.status_code == 200
        assert pre.headers["access-control-allow-origin"] == dash
        assert "GET" in pre.headers["access-control-allow-methods"]
        assert "authorization" in pre.headers["access-control-allow-headers"].lower()
        for headers in [{"Origin": "https://evil.example", "Access-Control-Request-Method": "GET"},
                        {"Origin": dash, "Access-Control-Request-Method": "DELETE"}]:
            assert c.options(tile, headers=headers).status_code == 400
        assert c.request("DELETE", tile, headers={"Origin": dash}).status_code == 405


@pytest.mark.parametrize("origin", ["dash.example", "https://dash.example/", "https://a/b",
                                    "ftp://dash.example", ""])
def test_a_cors_origin_that_is_not_one_is_refused(served, origin):
    with pytest.raises(JobError, match="--cors-origin"):
        create_app(served["urls"], config=ServerConfig(cors_origins=(origin,)))


# ---------------------------------------------------------------------- furnace serve: bad input
def _serve_cli(monkeypatch, capsys, *args: str) -> tuple[int, str]:
    """Run ``furnace serve ARGS`` in this process up to where it would listen; (exit, stderr)."""
    import furnace_wall.pipeline.server.app as server_app
    from furnace_wall.pipeline import cli

    monkeypatch.setattr(server_app, "run_app", lambda *a, **k: None, raising=False)
    monkeypatch.setattr(sys, "argv", ["furnace", "serve", *args])
    try:
        cli.main()
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


@pytest.fixture
def store_copy(served, tmp_path):
    path = tmp_path / "bf1.zarr"
    shutil.copytree(served["urls"][0], path)
    return path


@pytest.mark.parametrize(("content", "says"), [
    (b'[tokens]\n"caf\xe9-token" = ["bf1"]\n', ":2: not UTF-8 text"),
    (b"\xff\xfe[\x00t\x00o\x00", ":1: not UTF-8 text"),
    (b'[tokens\n"a" = ["bf1"]\n', "not TOML"),
    (b'[tokens]\n"a" = ["bf1"\n', "not TOML"),
    (b'[tokens.a]\nbf1 = 1\n', "list of furnace ids"),
    (b'tokens = 3\n', "no [tokens] table"),
])
def test_serve_with_a_bad_tokens_file_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path,
                                                             store_copy, content, says):
    tokens = tmp_path / "tokens.toml"
    tokens.write_bytes(content)
    code, err = _serve_cli(monkeypatch, capsys, str(store_copy), "--tokens", str(tokens))
    assert code == 2
    assert err.count("\n") == 1, err
    assert err.startswith(f"error: {tokens}")
    assert says in err
    assert "Traceback" not in err


@pytest.mark.parametrize("node", ["zarr.json", "maps/zarr.json", "maps/nominal/zarr.json",
                                  "maps/nominal/0/difference/zarr.json",
                                  "regions/nominal/zarr.json"])
def test_serve_on_a_store_with_a_cut_zarr_json_names_it(monkeypatch, capsys, store_copy, node):
    meta = store_copy / node
    meta.write_bytes(meta.read_bytes()[: meta.stat().st_size // 2])
    code, err = _serve_cli(monkeypatch, capsys, str(store_copy))
    assert code == 2
    assert err.count("\n") == 1, err
    assert err.startswith(f"error: {meta}: not JSON"), err
    assert "Traceback" not in err


def test_serve_refuses_a_bad_cors_origin(monkeypatch, capsys, store_copy):
    code, err = _serve_cli(monkeypatch, capsys, str(store_copy), "--cors-origin",
                           "https://ok.example", "--cors-origin", "not an origin")
    assert code == 2
    assert err == "error: --cors-origin: 'not an origin' is not an origin (* or " \
                  "scheme://host[:port], no path)\n"


# ---------------------------------------------------------------------- fuzzed tokens files
VALID_TOKENS = (b'# tokens\n[tokens]\n"plant-a-3f0c9e1d" = ["bf1", "bf2"]\n'
                b'"sha256:2c26b46b68ffc68ff99b453c1d30413413422d706483bfa0f98a5e886266e7ae" = '
                b'["bf3"]\n"inspector-9d8e" = ["*"]\n')


@st.composite
def mutated_tokens_files(draw) -> bytes:
    data = bytearray(VALID_TOKENS)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["cut", "insert", "flip", "bom", "crlf", "dup", "blank"]))
        at = draw(st.integers(0, len(data)))
        if kind == "cut":
            del data[at:]
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=6))
        elif kind == "flip" and at < len(data):
            data[at] = draw(st.integers(0, 255))
        elif kind == "bom":
            data[0:0] = b"\xef\xbb\xbf"
        elif kind == "crlf":
            data = bytearray(bytes(data).replace(b"\n", b"\r\n", draw(st.integers(1, 3))))
        elif kind == "dup":
            lines = bytes(data).split(b"\n")
            i = draw(st.integers(0, max(0, len(lines) - 1)))
            lines.insert(i, lines[i] if lines else b"")
            data = bytearray(b"\n".join(lines))
        elif kind == "blank":
            data[at:at] = b"\n\n"
    return bytes(data)


_toml_values = st.recursive(
    st.one_of(st.text(max_size=8), st.integers(-5, 5), st.booleans()),
    lambda inner: st.lists(inner, max_size=3), max_leaves=6)


@st.composite
def generated_tokens_files(draw) -> bytes:
    lines = ["[tokens]"]
    for _ in range(draw(st.integers(0, 4))):
        key = draw(st.one_of(st.text(max_size=12), st.just("sha256:" + "ab" * 32),
                             st.just("sha256:xyz")))
        value = draw(_toml_values)
        lines.append(f"{json.dumps(key)} = {json.dumps(value)}")  # JSON scalars are TOML's
    return "\n".join(lines).encode("utf-8")


def _oracle_grants(raw: bytes) -> dict[str, set[str]] | None:
    """An independent reading: the TOML's [tokens] table, when it is one of lists of strings."""
    try:
        data = tomllib.loads(raw.decode("utf-8").removeprefix("\ufeff"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    tokens = data.get("tokens")
    if not isinstance(tokens, dict):
        return None
    for key, ids in tokens.items():
        if not key.strip() or key != key.strip() or not isinstance(ids, list) or not all(
                isinstance(i, str) for i in ids):
            return None
        if key.startswith("sha256:") and not re.fullmatch("[0-9a-fA-F]{64}", key[7:]):
            return None
    return {key: set(ids) for key, ids in tokens.items()}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=st.one_of(mutated_tokens_files(), generated_tokens_files()))
def test_fuzzed_tokens_files_are_a_clear_error_or_a_valid_table(raw):
    import hashlib

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "tokens.toml")
        with open(path, "wb") as f:
            f.write(raw)
        want = _oracle_grants(raw)
        try:
            table = TokenTable.load(path)
        except JobError as exc:
            message = str(exc)
            assert message.startswith(path)
            assert "\n" not in message
            assert want is None, message
            return
    assert want is not None
    for key, ids in want.items():
        if key.startswith("sha256:"):
            assert table.grants[key[7:].lower()] >= ids
        else:
            assert table.allowed(f"Bearer {key}") >= ids
            assert hashlib.sha256(key.encode()).hexdigest() in table.grants
    assert all(len(d) == 64 for d in table.grants)

"""Tile server benchmark: tiles/s per core (direct calls and HTTP, warm and cold chunk cache)
and a bounded load test on loopback. Results go to ``benchmarks/results/tiles.json``.

    python benchmarks/bench_tiles.py [--rows 4000 --cols 10000] [--requests 5000]
                                     [--concurrency 32] [--keep STORE]

- *direct*: ``render_tile`` + ``encode_png`` on one thread over every full-resolution tile;
  *warm* = every chunk already decoded in the ``ChunkCache``, *cold* = the cache emptied before
  each tile (each tile decodes the up to 2 x 2 chunks it touches; the files are in the OS cache).
- *http*: the server in a child process (``furnace_wall.pipeline.server.serve``), every full-resolution tile
  fetched by an httpx client at concurrency 8; per core = requests / the server's CPU seconds
  (user + system), so the client's own CPU use on the same 2 cores does not count.
- *load*: ``--requests`` random tiles of every zoom (the viewer's mix) at ``--concurrency``,
  bounded in count and time, loopback only: errors, p50 / p99 latency, the server's peak RSS
  (VmHWM).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from furnace_wall.pipeline.server.registry import FurnaceRegistry  # noqa: E402
from furnace_wall.pipeline.server.tiles import ChunkCache, encode_png, render_tile  # noqa: E402
from furnace_wall.storage.maps import MAP_CHUNK, create_map, level_geometry, write_block  # noqa: E402
from furnace_wall.storage.store import FurnaceStore  # noqa: E402
from furnace_wall.tasks.pyramid import downsample2, pyramid_shapes  # noqa: E402

RESULTS = REPO / "benchmarks" / "results" / "tiles.json"


def build_store(path: Path, rows: int, cols: int, seed: int = 0) -> None:
    """A realistic map: smooth metre-scale distortion residue, +-5 cm patches, 2 mm noise,
    4% NaN (occlusions and sparse rows high up)."""
    rng = np.random.default_rng(seed)
    store = FurnaceStore.create(str(path), attrs={
        "axis": {"point": [0, 0, 0], "direction": [0, 0, 1]},
        "segments": [{"type": "cylinder", "z_min": 0.0, "z_max": rows * 0.005, "radius": 6.0}],
        "job": {"name": "bench"}, "content_version": "bench-1",
        "stages": {"raster": {}}})  # the server serves maps of a finished raster stage only
    r = np.arange(rows, dtype=np.float32)[:, None]
    c = np.arange(cols, dtype=np.float32)[None, :]
    d = 0.004 * np.sin(r / 700.0) * np.cos(c / 900.0)
    for _ in range(40):
        r0, c0 = rng.uniform(0, rows), rng.uniform(0, cols)
        s = rng.uniform(30, 200)
        d = d + rng.choice([-1, 1]) * rng.uniform(0.01, 0.08) * np.exp(
            -((r - r0) ** 2 + (c - c0) ** 2) / (2 * s * s))
    d = (d + rng.normal(0, 0.002, size=(rows, cols))).astype(np.float32)
    d[rng.random((rows, cols)) < 0.02] = np.nan
    d[int(rows * 0.9):, ::3] = np.nan
    shapes = pyramid_shapes((rows, cols))
    levels = level_geometry(shapes, z_min_m=0.0, pixel_z_m=0.005,
                            pixel_theta_rad=2 * math.pi / cols)
    create_map(store, "robust", levels)
    a = d
    for lv in range(len(shapes)):
        for i in range(0, a.shape[0], MAP_CHUNK):
            for j in range(0, a.shape[1], MAP_CHUNK):
                write_block(store, "robust", lv, i, j, a[i:i + MAP_CHUNK, j:j + MAP_CHUNK])
        if lv + 1 < len(shapes):
            a = downsample2(a)


def full_res_tiles(grid) -> list[tuple[int, int, int]]:
    z = grid.max_zoom
    ny, nx = grid.tile_counts(z)
    return [(z, x, y) for y in range(ny) for x in range(nx)]


def all_tiles(grid) -> list[tuple[int, int, int]]:
    out = []
    for z in range(grid.max_zoom + 1):
        ny, nx = grid.tile_counts(z)
        out += [(z, x, y) for y in range(ny) for x in range(nx)]
    return out


def bench_direct(store_path: Path) -> dict:
    src = FurnaceRegistry([str(store_path)]).get(store_path.stem).snapshot().maps["robust"]
    tiles = full_res_tiles(src.grid)

    def run(cache: ChunkCache, clear_each: bool) -> tuple[float, float, int]:
        """(tiles per CPU second, tiles per wall second, mean PNG bytes)."""
        nbytes = 0
        c0, t0 = time.process_time(), time.perf_counter()
        for z, x, y in tiles:
            if clear_each:
                cache.clear()
            w = src.grid.window(z, x, y)
            png = encode_png(render_tile(src.arrays[w.level], w, vmax_m=0.05, cache=cache,
                                         key=src.cache_key(w.level)))
            nbytes += len(png)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        return len(tiles) / cpu, len(tiles) / wall, nbytes // len(tiles)

    warm_cache = ChunkCache(2**31)
    run(warm_cache, False)  # JIT, page cache and chunk cache warm-up
    warm = [run(warm_cache, False) for _ in range(3)]
    cold_cache = ChunkCache(2**31)
    cold = [run(cold_cache, True) for _ in range(3)]
    # the parts of a warm tile, for the record
    z, x, y = tiles[len(tiles) // 2]
    w = src.grid.window(z, x, y)
    rgba = render_tile(src.arrays[w.level], w, vmax_m=0.05, cache=warm_cache,
                       key=src.cache_key(w.level))
    n = 200
    t0 = time.process_time()
    for _ in range(n):
        render_tile(src.arrays[w.level], w, vmax_m=0.05, cache=warm_cache,
                    key=src.cache_key(w.level))
    t_render = (time.process_time() - t0) / n
    t0 = time.process_time()
    for _ in range(n):
        encode_png(rgba)
    t_png = (time.process_time() - t0) / n
    return {
        "tiles": len(tiles),
        "warm_tiles_per_s_per_core": float(np.median([r[0] for r in warm])),
        "cold_tiles_per_s_per_core": float(np.median([r[0] for r in cold])),
        "warm_tiles_per_wall_s": float(np.median([r[1] for r in warm])),
        "cold_tiles_per_wall_s": float(np.median([r[1] for r in cold])),
        "warm_read_and_colour_ms": t_render * 1e3,
        "png_encode_ms": t_png * 1e3,
        "mean_png_bytes": warm[0][2],
    }


class Server:
    """``furnace_wall.pipeline.server.serve`` in a child process on a free loopback port."""

    def __init__(self, store_path: Path, cache_bytes: int) -> None:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        self.port = s.getsockname()[1]
        s.close()
        code = ("from furnace_wall.pipeline.server import serve, ServerConfig; "
                f"serve([{str(store_path)!r}], port={self.port}, log_level='warning', "
                f"config=ServerConfig(cache_bytes={cache_bytes}))")
        self.proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(REPO),
                                     env={**os.environ, "PYTHONPATH": str(REPO)})
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(self.url + "/furnaces", timeout=2).raise_for_status()
                return
            except httpx.TransportError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("the server did not start") from None
                time.sleep(0.1)

    def cpu_s(self) -> float:
        with open(f"/proc/{self.proc.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def peak_rss_mb(self) -> float:
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(20)


async def fetch_all(url: str, paths: list[str], concurrency: int,
                    time_limit_s: float = 300.0, etags: dict[str, str] | None = None) -> dict:
    """GET every path with at most ``concurrency`` in flight; latencies and errors."""
    latencies: list[float] = []
    errors: dict[str, int] = {}
    queue = list(reversed(paths))
    deadline = time.monotonic() + time_limit_s
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60) as client:
        async def worker() -> None:
            while queue and time.monotonic() < deadline:
                path = queue.pop()
                t0 = time.perf_counter()
                try:
                    if etags is None:
                        r = await client.get(path)
                        ok = r.status_code == 200 and r.content[:4] == b"\x89PNG"
                    else:
                        r = await client.get(path, headers={"If-None-Match": etags[path]})
                        ok = r.status_code == 304
                    key = None if ok else f"HTTP {r.status_code}"
                except httpx.HTTPError as exc:
                    key = type(exc).__name__
                latencies.append(time.perf_counter() - t0)
                if key:
                    errors[key] = errors.get(key, 0) + 1

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1e3
    return {"requests": len(latencies), "not_sent": len(queue), "errors": errors,
            "wall_s": wall, "requests_per_s": len(latencies) / wall,
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max())}


def bench_http(store_path: Path, n_requests: int, concurrency: int, seed: int = 1) -> dict:
    src = FurnaceRegistry([str(store_path)]).get(store_path.stem).snapshot().maps["robust"]
    fid = store_path.stem
    tile_paths = [f"/furnaces/{fid}/robust/tiles/{z}/{x}/{y}.png"
                  for z, x, y in full_res_tiles(src.grid)]
    out: dict = {}
    for name, cache_bytes in (("warm", 2**30), ("cold", 0)):
        server = Server(store_path, cache_bytes)
        try:
            asyncio.run(fetch_all(server.url, tile_paths, 8))  # warm-up (JIT, chunks, sockets)
            cpu0 = server.cpu_s()
            res = asyncio.run(fetch_all(server.url, tile_paths, 8))
            cpu = server.cpu_s() - cpu0
            res["server_cpu_s"] = cpu
            res["tiles_per_s_per_core"] = res["requests"] / cpu
            out[name] = res
            if name == "warm":  # what HTTP alone costs: 304 answers, no chunk read or PNG
                etags = {p: httpx.get(server.url + p).headers["etag"] for p in tile_paths}
                cpu0 = server.cpu_s()
                r304 = asyncio.run(fetch_all(server.url, tile_paths * 3, 8, etags=etags))
                r304["server_cpu_ms_per_request"] = (server.cpu_s() - cpu0) / r304[
                    "requests"] * 1e3
                out["not_modified_304"] = r304
        finally:
            server.stop()
    # the load test: a viewer-like mix of every zoom, random order, warm cache
    rng = np.random.default_rng(seed)
    every = all_tiles(src.grid)
    picks = rng.integers(0, len(every), size=n_requests)
    paths = [f"/furnaces/{fid}/robust/tiles/{every[i][0]}/{every[i][1]}/{every[i][2]}.png"
             for i in picks]
    server = Server(store_path, 256 * 2**20)
    try:
        cpu0 = server.cpu_s()
        res = asyncio.run(fetch_all(server.url, paths, concurrency))
        res["server_cpu_s"] = server.cpu_s() - cpu0
        res["tiles_per_s_per_core"] = res["requests"] / res["server_cpu_s"]
        res["concurrency"] = concurrency
        res["server_peak_rss_mb"] = server.peak_rss_mb()
        out["load"] = res
    finally:
        server.stop()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=4000)
    ap.add_argument("--cols", type=int, default=10000)
    ap.add_argument("--requests", type=int, default=5000)
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--keep", type=Path, default=None, help="build (or reuse) the store here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "bench.zarr"
        if not (path / "zarr.json").exists():
            t0 = time.perf_counter()
            build_store(path, args.rows, args.cols)
            print(f"built {path} ({args.rows} x {args.cols}) in {time.perf_counter() - t0:.1f} s")
        direct = bench_direct(path)
        print("direct", json.dumps(direct, indent=1))
        http = bench_http(path, args.requests, args.concurrency)
        print("http", json.dumps(http, indent=1))
    try:
        from isal import isal_zlib  # noqa: F401
        deflate = "isal"
    except ImportError:
        deflate = "zlib"
    result = {
        "benchmark": "tiles",
        "map_shape": [args.rows, args.cols],
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
        "deflate": deflate,
        "target_warm_tiles_per_s_per_core": 200,
        "direct": direct,
        "http": http,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()

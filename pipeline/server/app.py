"""The tile server: a FastAPI app over the registry's furnaces, and ``serve`` to run it on uvicorn.

Endpoints (GET and HEAD only; anything else is 405; the full reference is ``docs/tile-api.md``):

- ``/``: the viewer (``static/index.html``), ``/static/...``: its bundled files (a fixed table
  read at start-up; request text is never a path), ``/colormap.png``: the colour bar.
- ``/healthz``: ``{"status": "ok", "furnaces": N}`` (no token needed), for health checks.
- ``/furnaces``: the furnaces this client may see: id, methods, levels, map size, frame.
- ``/furnaces/{id}``: one furnace's metadata (the same record).
- ``/furnaces/{id}/{method}/tilejson.json?vmax=0.05``: a TileJSON 3.0.0 document of the tiles
  (bounds in map units: theta radians, z metres; the colour scale).
- ``/furnaces/{id}/{method}/tiles/{z}/{x}/{y}.png?vmax=0.05``: a 256 x 256 RGBA PNG tile (the
  scheme is in ``furnace_wall.pipeline.server.tiles``), colours of ``furnace_wall.tasks.colormap``
  with ``vmax`` metres (default 5 cm) of full red / blue, NaN and padding transparent.
- ``/furnaces/{id}/{method}/value?theta=&z=``: the full-resolution difference at (theta radians,
  z metres along the axis), 404 outside the map, ``difference_m`` null where not observed.
- ``/furnaces/{id}/{method}/regions``: the regions table of ``regions/<method>`` (empty when
  absent), non-finite numbers as null.

Answers: 404 for an unknown (or, with tokens, another tenant's) furnace or method, a furnace
whose store is gone, and a tile outside the grid; 422 for a number that does not parse, 400 for
one out of range (NaN, inf, ``vmax <= 0``); 401 without a valid bearer token when the server has
a tokens file; 500 (logged) for map data that should exist and cannot be read, never a blank
tile; 503 while a store cannot be read or the queue is full. Data answers carry a strong ETag
(from the furnace's content version, i.e. its run, the method, the request's parameters and the
renderer's version) and ``Cache-Control``; ``If-None-Match`` gets 304 before any chunk is read.
Every answer, errors included, carries ``X-Content-Type-Options: nosniff``, ``Vary:
Authorization`` when tokens are on, and the CORS headers of ``cors_origins`` (none by default).

Concurrency is bounded: data requests run on at most ``render_threads`` threads (numpy, the
chunk codec and deflate release the GIL), at most ``max_pending`` wait or run at once and the
next gets 503 with ``Retry-After``. Stores are opened read-only.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import anyio
import anyio.to_thread
import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import Response
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from furnace_wall.pipeline.server.auth import ALL_FURNACES, TokenTable
from furnace_wall.pipeline.server.registry import GONE, Furnace, FurnaceRegistry, MapSource
from furnace_wall.pipeline.server.tilejson import tilejson
from furnace_wall.pipeline.server.tiles import (
    ChunkCache,
    encode_png,
    render_change_tile,
    render_tile,
    sample_value,
)
from furnace_wall.storage.errors import JobError
from furnace_wall.storage.map_chunks import MapChunkError
from furnace_wall.tasks.colormap import colorize, lookup_table

log = logging.getLogger(__name__)

__all__ = ["RENDER_VERSION", "ServerConfig", "check_origins", "create_app", "run_app", "serve"]

#: part of every tile ETag: the tile code's version and a digest of the colour table, so tiles
#: of the same data get a new ETag when they would look different
RENDER_VERSION = "tiles-1-" + hashlib.sha256(lookup_table().tobytes()).hexdigest()[:12]

STATIC_DIR = Path(__file__).with_name("static")
_MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".txt": "text/plain; charset=utf-8",
}
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
        "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class ServerConfig:
    """Tuning of the tile server (defaults suit a 2-core machine)."""

    cache_bytes: int = 256 * 2**20  # decoded chunks kept (1 MiB per 512 x 512 chunk)
    render_threads: int = max(2, os.cpu_count() or 1)
    max_pending: int = 512  # data requests waiting or running before 503
    refresh_s: float = 10.0  # how often a furnace re-checks its store and content version
    max_age_s: int = 300  # Cache-Control max-age of tiles, values and regions
    cors_origins: tuple[str, ...] = ()  # origins allowed to read the API ("*": any); none: no CORS


_ORIGIN = re.compile(r"https?://[A-Za-z0-9.-]+(:[0-9]{1,5})?|https?://\[[0-9A-Fa-f:.]+\](:[0-9]{1,5})?")


def check_origins(origins: Sequence[str]) -> tuple[str, ...]:
    """CORS origins as given to ``--cors-origin``: ``*`` or ``scheme://host[:port]``.

    Raises
    ------
    JobError
        For anything else (a path, a trailing slash, a missing scheme), quoting it.
    """
    out = []
    for origin in origins:
        if origin != "*" and not _ORIGIN.fullmatch(origin):
            raise JobError(f"--cors-origin: {origin!r} is not an origin (* or "
                           "scheme://host[:port], no path)")
        out.append(origin)
    return tuple(dict.fromkeys(out))


@dataclass(frozen=True, slots=True)
class _Static:
    body: bytes
    media_type: str
    etag: str


def _etag(*parts: object) -> str:
    return '"' + hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:32] + '"'


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    """RFC 9110 weak comparison of an ``If-None-Match`` list with our ETag."""
    if not if_none_match:
        return False
    for item in if_none_match.split(","):
        tag = item.strip()
        if tag == "*":
            return True
        if tag.startswith("W/"):
            tag = tag[2:]
        if tag == etag:
            return True
    return False


def _load_static(root: Path) -> dict[str, _Static]:
    files: dict[str, _Static] = {}
    for path in sorted(root.rglob("*")):
        media = _MEDIA_TYPES.get(path.suffix)
        if not path.is_file() or media is None:
            continue
        body = path.read_bytes()
        rel = path.relative_to(root).as_posix()
        files[rel] = _Static(body, media, '"' + hashlib.sha256(body).hexdigest()[:32] + '"')
    return files


def _finite(x: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (browsers reject NaN in JSON)."""
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple | np.ndarray):
        return [_finite(v) for v in x]
    return x


def _json(data: Any) -> bytes:
    return json.dumps(_finite(data), allow_nan=False, separators=(",", ":")).encode()


class _Guard:
    """ASGI middleware: GET and HEAD only (405 else); the headers every answer carries.

    HEAD is answered as GET with the body dropped (RFC 9110 section 9.3.2: the same headers,
    ``Content-Length`` included). Every answer gets ``nosniff`` and, with tokens, ``Vary:
    Authorization`` (401 and 404 depend on the header too). An exception that escapes a handler
    is logged and answered 500 here, inside the CORS middleware, so the 500 carries the same
    headers as every other answer (Starlette's own handler answers outside every middleware).
    """

    def __init__(self, app: ASGIApp, vary_authorization: bool = False) -> None:
        self.app = app
        self.vary_authorization = vary_authorization

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        head = scope["method"] == "HEAD"
        started = False

        async def send_with_headers(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                headers = MutableHeaders(scope=message)
                headers["X-Content-Type-Options"] = "nosniff"
                if self.vary_authorization:
                    headers.add_vary_header("Authorization")
            elif message["type"] == "http.response.body" and head:
                message = {**message, "body": b""}
            await send(message)

        if scope["method"] not in ("GET", "HEAD"):
            response = Response("method not allowed\n", status_code=405,
                                headers={"Allow": "GET, HEAD"}, media_type="text/plain")
            await response(scope, receive, send_with_headers)
            return
        inner = {**scope, "method": "GET"} if head else scope
        try:
            await self.app(inner, receive, send_with_headers)
        except Exception:
            log.exception("internal error answering %s %s", scope["method"], scope.get("path"))
            if started:
                raise
            response = Response(_json({"detail": "internal error"}), status_code=500,
                                media_type="application/json",
                                headers={"Cache-Control": "no-store"})
            await response(scope, receive, send_with_headers)


class _State:
    """What the request handlers share: registry, tokens, cache, limits."""

    def __init__(self, registry: FurnaceRegistry, tokens: TokenTable | None,
                 config: ServerConfig) -> None:
        self.registry = registry
        self.tokens = tokens
        self.config = config
        self.cache = ChunkCache(config.cache_bytes)
        self.limiter = anyio.CapacityLimiter(config.render_threads)
        self.pending = 0
        scope = "private" if tokens is not None else "public"
        self.cache_control = f"{scope}, max-age={config.max_age_s}"

    # ------------------------------------------------------------------ access
    def grant(self, request: Request) -> frozenset[str] | None:
        """The ids this request may see (None = all); 401 when tokens are on and it has none."""
        if self.tokens is None:
            return None
        ids = self.tokens.allowed(request.headers.get("authorization"))
        if ids is None:
            raise HTTPException(401, "a valid bearer token is required",
                                headers={"WWW-Authenticate": 'Bearer realm="furnace"'})
        return None if ALL_FURNACES in ids else ids

    def furnace(self, grant: frozenset[str] | None, fid: str) -> tuple[Furnace, Any]:
        """The furnace and its current snapshot; 404 when unknown, not granted or gone, 503
        while its store cannot be read."""
        f = self.registry.get(fid) if grant is None or fid in grant else None
        snap = f.snapshot() if f is not None else None
        if f is None or (snap is None and f.problem == GONE):
            raise HTTPException(404, "no such furnace")
        if snap is None:
            raise HTTPException(503, "the furnace's store cannot be read now, retry",
                                headers={"Retry-After": str(max(1, math.ceil(
                                    self.config.refresh_s)))})
        return f, snap

    def source(self, grant: frozenset[str] | None, fid: str, method: str) -> MapSource:
        src = self.furnace(grant, fid)[1].maps.get(method)
        if src is None:
            raise HTTPException(404, "no such method for this furnace")
        return src

    @contextmanager
    def reading(self, fid: str) -> Iterator[None]:
        """Map data that cannot be read is a 500 (logged), and the furnace re-reads its store
        at the next request (so a store that is gone turns into 404 at once)."""
        try:
            yield
        except MapChunkError as exc:
            log.error("furnace %s: %s", fid, exc)
            furnace = self.registry.get(fid)
            if furnace is not None:
                furnace.recheck()
            raise HTTPException(500, "map data cannot be read",
                                headers={"Cache-Control": "no-store"}) from exc

    async def offload(self, fn: Callable[..., T], *args: Any) -> T:
        """Run blocking work on the bounded thread pool; 503 when too much is queued."""
        if self.pending >= self.config.max_pending:
            raise HTTPException(503, "busy, retry", headers={"Retry-After": "1"})
        self.pending += 1
        try:
            return await anyio.to_thread.run_sync(fn, *args, limiter=self.limiter)
        finally:
            self.pending -= 1

    # ------------------------------------------------------------------ responses
    def cached(self, etag: str, request: Request, body: Callable[[], bytes], media_type: str,
               cache_control: str | None = None) -> Response:
        headers = {"ETag": etag, "Cache-Control": cache_control or self.cache_control}
        if _etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers=headers)
        return Response(body(), media_type=media_type, headers=headers)


def _check_finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise HTTPException(400, f"{name} must be a finite number")
    return value


def create_app(stores: Sequence[str], tokens_file: str | None = None, *,
               config: ServerConfig | None = None) -> FastAPI:
    """The tile server's FastAPI app over ``stores``.

    Parameters
    ----------
    stores : sequence of str
        Furnace store paths or fsspec URLs; opened read-only now. Furnace ids are the folder
        names without ``.zarr`` (``furnace_wall.pipeline.server.registry``).
    tokens_file : str, optional
        A TOML tokens file (``furnace_wall.pipeline.server.auth``); without one every furnace is
        public.
    config : ServerConfig, optional
        Cache size, thread and queue bounds, CORS origins.

    Raises
    ------
    StoreError
        When a store is missing or cannot be read (naming the file), or its maps are
        inconsistent.
    JobError
        When the tokens file cannot be read or is malformed, or a CORS origin is not one.
    """
    config = config or ServerConfig()
    origins = check_origins(config.cors_origins)
    tokens = TokenTable.load(tokens_file) if tokens_file else None
    registry = FurnaceRegistry(list(stores), refresh_s=config.refresh_s)
    if tokens is not None:
        tokens.check_ids(registry.ids())
    state = _State(registry, tokens, config)
    static = _load_static(STATIC_DIR)
    legend = encode_png(colorize(np.repeat(np.linspace(-1.0, 1.0, 256)[None, :], 8, axis=0),
                                 vmax_m=1.0))

    app = FastAPI(title="furnace tile server", docs_url=None, redoc_url=None,
                  openapi_url="/openapi.json")
    app.state.furnace = state
    app.add_middleware(_Guard, vary_authorization=tokens is not None)
    if origins:  # outside _Guard: preflights are answered before the GET-only rule
        app.add_middleware(CORSMiddleware, allow_origins=list(origins),
                           allow_methods=["GET", "HEAD"],
                           allow_headers=["Authorization", "If-None-Match"],
                           expose_headers=["ETag", "Retry-After"], max_age=600)

    def static_response(name: str, request: Request) -> Response:
        item = static.get(name)
        if item is None:
            raise HTTPException(404, "not found")
        long_lived = name.startswith("vendor/")
        headers = {"ETag": item.etag,
                   "Cache-Control": "public, max-age=86400" if long_lived else "no-cache"}
        if name == "index.html":
            headers["Content-Security-Policy"] = _CSP
            headers["X-Frame-Options"] = "DENY"
        if _etag_matches(request.headers.get("if-none-match"), item.etag):
            return Response(status_code=304, headers=headers)
        return Response(item.body, media_type=item.media_type, headers=headers)

    def check_vmax(vmax: float) -> None:
        _check_finite("vmax", vmax)
        if not 1e-4 <= vmax <= 10.0:
            raise HTTPException(400, "vmax must be between 0.0001 and 10 metres")

    @app.get("/", include_in_schema=False)
    async def index(request: Request) -> Response:
        return static_response("index.html", request)

    @app.get("/static/{name:path}", include_in_schema=False)
    async def static_file(name: str, request: Request) -> Response:
        return static_response(name, request)

    @app.get("/colormap.png", include_in_schema=False)
    async def colormap(request: Request) -> Response:
        return state.cached(_etag(RENDER_VERSION, "legend"), request, lambda: legend,
                            "image/png", "public, max-age=86400")

    @app.get("/healthz")
    async def healthz() -> Response:
        """Liveness for health checks: no token, no store read (counts as of the last checks)."""
        return Response(_json({"status": "ok", "furnaces": registry.available()}),
                        media_type="application/json", headers={"Cache-Control": "no-store"})

    @app.get("/furnaces")
    async def list_furnaces(request: Request) -> Response:
        """Every furnace this client may see, with methods, levels, map size and frame."""
        grant = state.grant(request)

        def work() -> Response:
            items = []
            for i in registry.ids():
                if grant is not None and i not in grant:
                    continue
                f = registry.get(i)
                snap = f.snapshot() if f is not None else None
                if f is not None and snap is not None:  # gone or unreadable: not listed
                    items.append(f.describe(snap))
            data = _json({"furnaces": items})
            return state.cached(_etag("list", data), request, lambda: data,
                                "application/json", "no-cache")

        return await state.offload(work)

    @app.get("/furnaces/{fid}")
    async def furnace_meta(fid: str, request: Request) -> Response:
        """One furnace's metadata."""
        grant = state.grant(request)

        def work() -> Response:
            f, snap = state.furnace(grant, fid)
            data = _json(f.describe(snap))
            return state.cached(_etag("meta", data), request, lambda: data,
                                "application/json", "no-cache")

        return await state.offload(work)

    @app.get("/furnaces/{fid}/{method}/tilejson.json")
    async def tile_json(fid: str, method: str, request: Request,
                        vmax: float = Query(0.05, description="metres of full red / blue")
                        ) -> Response:
        """The TileJSON 3.0.0 document of one map's tiles (bounds in map units)."""
        grant = state.grant(request)
        check_vmax(vmax)
        explicit = "vmax" in request.query_params

        def work() -> Response:
            src = state.source(grant, fid, method)
            base = str(request.base_url)
            data = _json(tilejson(src, base_url=base, vmax_m=vmax, vmax_in_url=explicit,
                                  render_version=RENDER_VERSION))
            return state.cached(_etag("tilejson", data), request, lambda: data,
                                "application/json", "no-cache")

        return await state.offload(work)

    @app.get("/furnaces/{fid}/{method}/tiles/{z}/{x}/{y}.png")
    async def tile(fid: str, method: str, z: int, x: int, y: int, request: Request,
                   vmax: float = Query(0.05, description="metres of full red / blue")) -> Response:
        """One 256 x 256 PNG tile (z = 0 is the whole map)."""
        grant = state.grant(request)
        check_vmax(vmax)

        def work() -> Response:
            src = state.source(grant, fid, method)
            window = src.grid.window(z, x, y)
            if window is None:
                raise HTTPException(404, "no such tile")
            etag = _etag(RENDER_VERSION, fid, src.version, method, z, x, y, repr(vmax))

            def body() -> bytes:
                with state.reading(fid):
                    if src.layer == "change":
                        rgba = render_change_tile(
                            src.arrays[window.level], src.significant[window.level], window,
                            vmax_m=vmax, cache=state.cache, key=src.cache_key(window.level))
                    else:
                        rgba = render_tile(src.arrays[window.level], window, vmax_m=vmax,
                                           cache=state.cache, key=src.cache_key(window.level))
                return encode_png(rgba)

            return state.cached(etag, request, body, "image/png")

        return await state.offload(work)

    @app.get("/furnaces/{fid}/{method}/value")
    async def value(fid: str, method: str, request: Request,
                    theta: float = Query(..., description="radians"),
                    z: float = Query(..., description="metres along the axis")) -> Response:
        """The full-resolution difference at (theta, z)."""
        grant = state.grant(request)
        _check_finite("theta", theta)
        _check_finite("z", z)

        def work() -> Response:
            _, snap = state.furnace(grant, fid)
            src = state.source(grant, fid, method)
            with state.reading(fid):
                sample = sample_value(src.grid, src.arrays[0], theta, z, cache=state.cache,
                                      key=src.cache_key(0))
            if sample is None:
                raise HTTPException(404, "outside the map")
            radius = snap.frame.get("radius_m")
            data = _json({
                "furnace": fid, "method": method,
                "theta_rad": sample.theta_rad, "theta_deg": math.degrees(sample.theta_rad),
                "z_m": sample.z_m, "row": sample.row, "col": sample.col,
                "difference_m": sample.difference_m,
                "observed": sample.difference_m is not None,
                "radius_m": radius,
                "arc_m": None if radius is None else radius * sample.theta_rad,
            })
            return state.cached(_etag("value", src.version, data), request, lambda: data,
                                "application/json")

        return await state.offload(work)

    @app.get("/furnaces/{fid}/{method}/regions")
    async def regions(fid: str, method: str, request: Request) -> Response:
        """The regions table of the method (an empty list when there is none)."""
        grant = state.grant(request)

        def work() -> Response:
            src = state.source(grant, fid, method)
            etag = _etag("regions", fid, src.version, method)
            return state.cached(etag, request, lambda: _json(
                {"furnace": fid, "method": method, "regions": list(src.regions)}),
                "application/json")

        return await state.offload(work)

    return app


def run_app(app: FastAPI, host: str = "127.0.0.1", port: int = 8000, *,
            config: ServerConfig | None = None, log_level: str = "info") -> None:
    """Run an app of ``create_app`` on uvicorn until interrupted."""
    import uvicorn

    cfg = config or ServerConfig()
    uvicorn.run(app, host=host, port=port, log_level=log_level, server_header=False,
                limit_concurrency=cfg.max_pending + 64, timeout_keep_alive=30)


def serve(stores: Sequence[str], host: str = "127.0.0.1", port: int = 8000,
          tokens_file: str | None = None, *, config: ServerConfig | None = None,
          log_level: str = "info") -> None:
    """Run the tile server on uvicorn until interrupted (``furnace serve``).

    Parameters
    ----------
    stores : sequence of str
        Furnace stores to serve (read-only).
    host, port : str, int
        Where to listen; the default is loopback only.
    tokens_file : str, optional
        TOML bearer tokens per furnace (``furnace_wall.pipeline.server.auth``).
    config : ServerConfig, optional
        Tuning and CORS origins.
    """
    run_app(create_app(stores, tokens_file, config=config), host, port, config=config,
            log_level=log_level)

"""Whether a furnace store holds what its root attributes say is complete: the arrays of every
finished stage. A store whose arrays were deleted or whose metadata is cut is a
:class:`~furnace_wall.storage.errors.StoreError` naming the first node missing, before a command
reads it (never a traceback half way, never an account of nothing)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore

_SECTION_ARRAYS = ("xyz", "plane", "scan", "offsets")


def _expected(store: FurnaceStore, methods: Sequence[str]) -> Iterator[tuple[str, str]]:
    """(node path, kind) of every node the complete stages promise: kind "array" or "group"."""
    stages = store.stages()
    if "ingest" in stages:
        n = int(dict(stages["ingest"]).get("scans", 0))
        for k in range(n):
            yield f"points/{k}", "group"
            yield f"points/{k}/xyz", "array"
            yield f"points/{k}/intensity", "array"
    if "sections" in stages:
        for name in _SECTION_ARRAYS:
            yield f"sections/{name}", "array"
    if "fit" in stages:
        for m in methods:
            yield f"references/{m}", "group"
    if "raster" in stages:
        for m in methods:
            yield f"maps/{m}", "group"
    if "regions" in stages:
        for m in methods:
            yield f"regions/{m}", "group"


def _node(store: FurnaceStore, path: str, kind: str) -> object:
    import zarr

    try:
        node = store.root[path]
    except KeyError:
        raise StoreError(f"{store.url}: {path} is missing (the store says its stage is "
                         "complete); run the job again with --force to rebuild it") from None
    except Exception as exc:  # a node whose zarr.json is cut or not JSON
        raise StoreError(f"{store.url}: {path} cannot be read: {exc}") from None
    want = zarr.Array if kind == "array" else zarr.Group
    if not isinstance(node, want):
        raise StoreError(f"{store.url}: {path} is not a Zarr {kind}")
    return node


def check_store(store: FurnaceStore, methods: Sequence[str] | None = None) -> None:
    """Check that every node the store's complete stages promise is there and readable.

    Parameters
    ----------
    store : FurnaceStore
        An open store.
    methods : sequence of str, optional
        The reference methods to check (default: the job's, from the root attributes).

    Raises
    ------
    StoreError
        Naming the store and the first node missing or unreadable.
    """
    job = store.attrs.get("job")
    if methods is None:
        methods = list(job.get("methods", [])) if isinstance(job, dict) else []
    if not isinstance(store.attrs.get("stages", {}), dict):
        raise StoreError(f"{store.url}: the root attribute 'stages' is not a table")
    for path, kind in _expected(store, methods):
        _node(store, path, kind)
    if "raster" in store.stages():
        from furnace_wall.storage import maps

        for m in methods:
            try:
                levels = maps.map_levels(store, m)
            except (KeyError, TypeError, ValueError):
                raise StoreError(f"{store.url}: maps/{m} has no readable map description "
                                 "(attribute furnace_map)") from None
            for lv in levels:
                for name in ("difference", "z", "theta"):
                    _node(store, f"maps/{m}/{lv.level}/{name}", "array")

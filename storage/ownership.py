"""Which paths a furnace store owns: the marker that says the service made a store, the check of
an ``--out`` before any work, and removal of only what the service wrote.

A furnace store is a folder (or an object-store prefix) that holds :data:`MARKER`, a small JSON
object written *before* anything else when the store is created, and whose root ``zarr.json``
carries the :data:`MARKER_ATTR` attribute. Stores written before the marker existed are known by
their root attributes (``format_version`` and ``fingerprint``, which only this service writes).

What ``--out`` may be:

- nothing (the folder is created, and the marker says so);
- an empty folder (accepted: ``mkdir out`` before a run is common; the marker records that the
  folder was there, so removing the store leaves the folder);
- a furnace store (resumed, or replaced with ``--force``).

Anything else (a file, a folder holding anything, even hidden files, that is not a furnace
store, a path under a file, a folder the user cannot write) is refused before any work.

Removing a store (a failed first run, ``--force``) deletes only the store's own entries: the
marker, ``zarr.json``, the Zarr groups and arrays under it (entries holding a ``zarr.json``) and
the service's scratch folders (:data:`SCRATCH`); the folder itself only when a run created it and
nothing else is left in it. A file a user put inside a store is never deleted.
"""

from __future__ import annotations

import json
import os
import posixpath
import re
import time
from collections.abc import Mapping
from enum import StrEnum
from typing import Any

import fsspec

from furnace_wall.storage.errors import StoreError

#: the marker object at the root of every furnace store
MARKER = ".furnace-store.json"
#: the root attribute that repeats the marker inside the Zarr metadata
MARKER_ATTR = "furnace_store"
#: folders of the store that are not Zarr nodes (scratch and side files)
SCRATCH = ("_staging", "_done", "quicklook")
_SOFTWARE = "furnace-wall"
#: a root metadata write that a kill cut short (zarr writes ``zarr.<uuid>.partial``, then renames)
_ZARR_PARTIAL = re.compile(r"zarr\.[0-9a-f]{32}\.partial")


class OutKind(StrEnum):
    """What is at an ``--out`` path."""

    absent = "absent"
    empty = "empty"        # an empty folder
    furnace = "furnace"    # a furnace store (marker, or a store of an earlier version)
    other = "other"        # anything else: never written, never deleted


def _fs_path(url: str) -> tuple[fsspec.AbstractFileSystem, str]:
    fs, path = fsspec.core.url_to_fs(str(url))
    return fs, str(path).rstrip("/") or "/"


def _is_local(fs: fsspec.AbstractFileSystem) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return isinstance(fs, LocalFileSystem)


def _read_json(fs: fsspec.AbstractFileSystem, path: str) -> Any:
    try:
        with fs.open(path, "rb") as f:
            return json.loads(f.read())
    except (OSError, ValueError):
        return None


def read_marker(url: str) -> dict[str, Any] | None:
    """The marker of the store at ``url`` (a dict), or None where there is none."""
    fs, path = _fs_path(url)
    got = _read_json(fs, posixpath.join(path, MARKER))
    return got if isinstance(got, dict) and got.get("software") == _SOFTWARE else None


def _legacy_store(fs: fsspec.AbstractFileSystem, path: str) -> bool:
    """A store written before the marker: its root attributes are the service's own."""
    meta = _read_json(fs, posixpath.join(path, "zarr.json"))
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    return isinstance(attrs, dict) and "format_version" in attrs and "fingerprint" in attrs


def out_kind(url: str) -> OutKind:
    """What is at ``url`` (see :class:`OutKind`)."""
    fs, path = _fs_path(url)
    try:
        if fs.isfile(path):
            return OutKind.other
        if not fs.isdir(path):
            return OutKind.other if fs.exists(path) else OutKind.absent
        entries = fs.ls(path, detail=False)
    except (FileNotFoundError, NotADirectoryError):
        return OutKind.absent
    except OSError as exc:
        raise StoreError(f"{url}: cannot look at it: {exc.strerror or exc}") from None
    if not entries:
        return OutKind.empty
    if read_marker(url) is not None or _legacy_store(fs, path):
        return OutKind.furnace
    return OutKind.other


def check_out(url: str, *, force: bool = False) -> OutKind:
    """Refuse an ``--out`` the service may not write, before any work.

    Parameters
    ----------
    url : str
        The store's path or fsspec URL.
    force : bool
        ``--force``: a furnace store there will be replaced (still only a furnace store).

    Returns
    -------
    OutKind
        What is there now.

    Raises
    ------
    StoreError
        A file, a folder that is neither empty nor a furnace store, a path under a file, or a
        local folder the user may not write (or create).
    """
    kind = out_kind(url)
    fs, path = _fs_path(url)
    if kind is OutKind.other:
        what = "a file" if fs.isfile(path) else "a folder that is not a furnace store"
        hint = " (--force replaces only furnace stores)" if force else ""
        raise StoreError(f"{url}: is {what}; the service writes only a new path, an empty "
                         f"folder or a furnace store{hint}; choose another --out")
    if _is_local(fs):
        _check_local_writable(url, path, kind)
    return kind


def _check_local_writable(url: str, path: str, kind: OutKind) -> None:
    target = path if kind is not OutKind.absent else None
    if target is None:
        # the nearest folder that exists is where the store's folders will be made
        parent = os.path.dirname(path) or "."
        while not os.path.exists(parent):
            up = os.path.dirname(parent)
            if up == parent:
                break
            parent = up
        if not os.path.isdir(parent):
            raise StoreError(f"{url}: is under {parent}, which is a file, not a folder")
        target = parent
    if not os.access(target, os.W_OK | os.X_OK):
        raise StoreError(f"{url}: no permission to write in {target}")


def write_marker(url: str, *, created_folder: bool, store_id: str) -> None:
    """Write the store's marker (the first thing a new store holds)."""
    fs, path = _fs_path(url)
    body = {"software": _SOFTWARE, "store_id": store_id, "created_folder": bool(created_folder),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    fs.pipe_file(posixpath.join(path, MARKER), json.dumps(body).encode())


def marker_attr(store_id: str) -> Mapping[str, Any]:
    """The root attribute that repeats the marker."""
    return {MARKER_ATTR: {"software": _SOFTWARE, "store_id": store_id}}


def prepare_folder(url: str) -> bool:
    """Make the store's folder where there is none. Returns whether this call made it."""
    fs, path = _fs_path(url)
    if not _is_local(fs):
        return not fs.exists(path)  # an object store has no folders: a prefix of nothing
    if os.path.isdir(path):
        return False
    try:
        os.makedirs(path)
    except FileExistsError:
        return False
    except OSError as exc:
        raise StoreError(f"{url}: cannot create the store's folder: {exc.strerror or exc}") from None
    return True


def _owned(fs: fsspec.AbstractFileSystem, path: str, entry: str) -> bool:
    name = posixpath.basename(entry.rstrip("/"))
    if name in SCRATCH or name == MARKER or name.startswith("zarr.json") \
            or _ZARR_PARTIAL.fullmatch(name):
        return True
    return fs.isdir(entry) and fs.exists(posixpath.join(entry, "zarr.json"))


def holds_more_than_marker(url: str) -> bool:
    """Whether a furnace store holds any entry of its own besides the marker (a store killed
    right after its marker was written holds nothing else)."""
    fs, path = _fs_path(url)
    return any(posixpath.basename(str(e).rstrip("/")) != MARKER and _owned(fs, path, str(e))
               for e in fs.ls(path, detail=False))


def remove_owned(url: str) -> None:
    """Delete a furnace store's own entries, and its folder when a run made it and nothing else
    is left there. A path that is not a furnace store is left as it is (StoreError)."""
    fs, path = _fs_path(url)
    kind = out_kind(url)
    if kind is OutKind.absent:
        return
    if kind is OutKind.other:
        raise StoreError(f"{url}: not a furnace store; nothing there is removed")
    marker = read_marker(url) or {}
    for entry in fs.ls(path, detail=False):
        name = posixpath.basename(str(entry).rstrip("/"))
        if name != MARKER and _owned(fs, path, str(entry)):
            fs.rm(str(entry), recursive=True)
    # the marker goes last: a removal cut short still leaves a store the service knows as its own
    marker_path = posixpath.join(path, MARKER)
    if fs.exists(marker_path):
        fs.rm(marker_path)
    if marker.get("created_folder") and _is_local(fs) and os.path.isdir(path) \
            and not os.listdir(path):
        os.rmdir(path)

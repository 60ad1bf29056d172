"""Checks of a job's inputs before any work: the scans exist, are files and are not given twice,
and the store may be written (``furnace_wall.storage.ownership``).

Two scan paths are the same scan when they name the same file (after resolving symbolic links)
or when the files have the same size and the same bytes in their first and last MiB (a copy:
comparing whole files would read every byte of every scan once more before the job starts).
"""

from __future__ import annotations

import hashlib
import os
import posixpath
from collections.abc import Sequence

import fsspec

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.storage.errors import JobError
from furnace_wall.storage.ownership import check_out

#: bytes hashed at each end of a scan to tell copies apart
PROBE_BYTES = 1 << 20


def normalise_location(url: str) -> str:
    """One spelling of a path or URL: absolute, symbolic links resolved for local paths; the
    protocol and the path without trailing slashes for URLs (``s3://b/x/`` is ``s3://b/x``)."""
    fs, path = fsspec.core.url_to_fs(str(url))
    protocol = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    if protocol in ("file", "local"):
        return os.path.realpath(os.path.abspath(path))
    return f"{protocol}://{posixpath.normpath(str(path)).strip('/')}"


def _scan_identity(url: str) -> tuple[int, bytes]:
    """(size in bytes, sha256 of the first and last :data:`PROBE_BYTES`) of a scan file."""
    fs, path = fsspec.core.url_to_fs(url)
    size = int(fs.info(path).get("size") or 0)
    h = hashlib.sha256()
    with fs.open(path, "rb") as f:
        h.update(f.read(PROBE_BYTES))
        if size > PROBE_BYTES:
            f.seek(max(PROBE_BYTES, size - PROBE_BYTES))
            h.update(f.read(PROBE_BYTES))
    return size, h.digest()


def check_scans(scans: Sequence[str], where: str = "job") -> None:
    """Refuse scans that are missing, folders, or the same file twice (naming both).

    Raises
    ------
    JobError
        Naming the scan (and for a duplicate, both paths).
    """
    for url in scans:
        fs, path = fsspec.core.url_to_fs(url)
        try:
            if fs.isdir(path):
                raise JobError(f"{url}: is a folder, not a scan file")
            if not fs.isfile(path):
                raise JobError(f"{url}: no such scan file")
        except PermissionError:
            raise JobError(f"{url}: no permission to read the scan file") from None
    seen: dict[str, str] = {}
    for url in scans:
        key = normalise_location(url)
        if key in seen:
            raise JobError(f"{url}: the same scan file as {seen[key]}, given twice in the {where}")
        seen[key] = url
    sizes = {}
    for url in seen.values():
        fs, path = fsspec.core.url_to_fs(url)
        sizes[url] = int(fs.info(path).get("size") or 0)
    digests: dict[tuple[int, bytes], str] = {}
    for url in seen.values():
        if list(sizes.values()).count(sizes[url]) < 2:
            continue  # no other scan of its size: no copy
        try:
            ident = _scan_identity(url)
        except PermissionError:
            raise JobError(f"{url}: no permission to read the scan file") from None
        if ident in digests:
            raise JobError(f"{url}: holds the same bytes as {digests[ident]} (a copy of the "
                           f"same scan?), given twice in the {where}")
        digests[ident] = url


def check_job(cfg: JobConfig, *, force: bool = False) -> None:
    """Every check a job passes before its store is opened or created.

    Raises
    ------
    JobError
        A scan that is missing, a folder, given twice, or inside the store.
    StoreError
        A store path the service may not write (``furnace_wall.storage.ownership.check_out``).
    """
    check_scans(cfg.scans)
    store = normalise_location(cfg.store)
    for url in cfg.scans:
        if normalise_location(url).startswith(store.rstrip("/") + "/"):
            # replacing the store (--force) could take the scan with it
            raise JobError(f"{url}: the scan is inside the store {cfg.store}; move it out first")
    check_out(cfg.store, force=force)


def check_simulation_out(out: os.PathLike[str] | str) -> None:
    """Refuse to simulate into anything but a new or empty folder or an earlier simulation's
    (whose ``truth.json`` says so): the simulation writes ``scans/``, ``truth.json`` and
    ``job.toml`` there, over whatever has those names.

    Raises
    ------
    JobError
        Naming the folder.
    """
    import json

    path = os.fspath(out)
    if not os.path.exists(path):
        parent = os.path.dirname(os.path.abspath(path))
        while not os.path.exists(parent):
            parent = os.path.dirname(parent)
        if not os.path.isdir(parent):
            raise JobError(f"{path}: is under {parent}, which is a file, not a folder")
        return
    if not os.path.isdir(path):
        raise JobError(f"{path}: is a file; a simulation is written to a folder")
    if not os.listdir(path):
        return
    try:
        with open(os.path.join(path, "truth.json"), "rb") as f:
            truth = json.loads(f.read())
        ours = isinstance(truth, dict) and "preset" in truth and "patches" in truth
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise JobError(f"{path}: a folder that holds files and no simulation of this service "
                       "(no simulator truth.json); choose a new or empty folder")

"""The work ledger of a furnace store: which tasks of a running stage are done, for a resumed
job (``FurnaceStore.ledger``).

A task that has written all its chunks records it as ``_done/<stage>/<key>.json`` (what it
returned), written under another name and moved into place, so a record is there whole or not
at all. A stage that finishes is listed in the root ``stages`` attribute by the driver, which
then clears the stage's ledger; a killed job resumes by running only the tasks without a record.
"""

from __future__ import annotations

import json
import posixpath
from typing import Any

import fsspec

from furnace_wall.storage.encoding import fs_and_path


class Ledger:
    """The ``_done/`` records of one store handle."""

    def __init__(self, url: str) -> None:
        self.url = url

    def _dir(self, stage: str) -> tuple[fsspec.AbstractFileSystem, str]:
        fs, path = fs_and_path(self.url)
        return fs, posixpath.join(path, "_done", stage)

    def done(self, stage: str) -> dict[str, Any]:
        """The tasks of ``stage`` that finished (their chunks written), with what they returned."""
        fs, folder = self._dir(stage)
        if not fs.exists(folder):
            return {}
        out: dict[str, Any] = {}
        for p in fs.ls(folder, detail=False):
            name = posixpath.basename(str(p).rstrip("/"))
            if not name.endswith(".json"):
                continue  # a record being written
            with fs.open(p, "rb") as f:
                out[name[:-5]] = json.loads(f.read())
        return out

    def mark_done(self, stage: str, key: str, info: Any) -> None:
        """Record that a task wrote all its chunks (called by the task, after its writes)."""
        fs, folder = self._dir(stage)
        fs.makedirs(folder, exist_ok=True)
        target = posixpath.join(folder, f"{key}.json")
        tmp = posixpath.join(folder, f"{key}.partial")
        with fs.open(tmp, "wb") as f:
            f.write(json.dumps(info).encode())
        fs.mv(tmp, target)

    def clear(self, stage: str) -> None:
        """Delete the records of ``stage`` (and ``_done/`` once it is empty)."""
        fs, folder = self._dir(stage)
        if fs.exists(folder):
            fs.rm(folder, recursive=True)
        parent = posixpath.dirname(folder)
        if fs.exists(parent) and not fs.ls(parent, detail=False):
            fs.rm(parent, recursive=True)

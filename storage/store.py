"""The furnace store: one Zarr v3 hierarchy per furnace and campaign (docs/design.md, contracts).

Layout::

    /                      attrs: job, software, axis, segments, stages, fingerprint
    points/<k>/xyz         (columns, rows, 3) float32 metres from the group's ``origin``
                           attribute (world = origin + xyz in float64), NaN = missing return
    points/<k>/intensity   (columns, rows) float32
    points/<k>/rgb         (columns, rows, 3) uint8, when the scan has colours
    sections/xyz           (n, 3) float32 metres from the group's ``origin`` attribute (as
                           points/), CSR by plane (see ``offsets``)
    sections/plane         (n,) int32 plane index i; the plane's height is (k0 + i) * interval_m
    sections/scan          (n,) int16 scan index k
    sections/offsets       (planes + 1,) int64
    references/<method>    attrs: the fitted parameters
    maps/<method>/<level>  OME-Zarr 0.5 multiscales (``furnace_wall.storage.maps``)
    _staging/<key>/        scratch of the shuffles between stages (raw arrays + meta.json, not
                           Zarr), removed when the stage that reads them ends
    _done/<stage>/<key>.json  the work ledger: a running stage's finished tasks, for a resumed
                           job; removed when the stage is listed in ``stages``

Every array is written in whole chunks, each by exactly one task. The root ``stages``
attribute is written by the driver only, after every task of a stage has finished, so a store
whose stage is not listed there is never read as complete.

A :class:`FurnaceStore` opens, creates and describes a store (its attributes, stages,
references, side files); what it holds is read and written through its parts, each in a module
of its own: ``store.points`` (``points_store``), ``store.sections`` (``sections_store``),
``store.staging`` (``staging_store``) and ``store.ledger`` (``ledger``). How the bulk arrays are
encoded (float32 offsets from an origin, the codecs) is ``encoding``.
"""

from __future__ import annotations

import posixpath
from collections.abc import Mapping
from typing import Any

import zarr

from furnace_wall.storage.encoding import fs_and_path
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.ledger import Ledger
from furnace_wall.storage.points_store import ScanPoints
from furnace_wall.storage.sections_store import SectionArrays
from furnace_wall.storage.staging_store import Staging

#: 2: points/<k>/xyz as float32 offsets from the scan's origin (1: float64 world metres)
FORMAT_VERSION = 2


def store_exists(url: str) -> bool:
    """Whether a Zarr group exists at ``url``."""
    fs, path = fs_and_path(url)
    return bool(fs.exists(posixpath.join(path, "zarr.json")))


def remove_store(url: str) -> None:
    """Delete a furnace store's own entries (``furnace_wall.storage.ownership.remove_owned``):
    never a file or folder the service did not write."""
    from furnace_wall.storage.ownership import remove_owned

    remove_owned(url)


class FurnaceStore:
    """A handle on one furnace store (local path or fsspec URL)."""

    def __init__(self, url: str, group: zarr.Group, *, writable: bool) -> None:
        self.url = str(url)
        self.root = group
        self.writable = writable
        #: the scans' points, ``points/<k>/``
        self.points = ScanPoints(self.url, group)
        #: the section points, ``sections/``
        self.sections = SectionArrays(self.url, group)
        #: the shuffles' scratch, ``_staging/``
        self.staging = Staging(self.url)
        #: which tasks of a running stage are done, ``_done/``
        self.ledger = Ledger(self.url)

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, url: str, *, attrs: Mapping[str, Any], overwrite: bool = False) -> FurnaceStore:
        """Create a new, empty store with the given root attributes.

        Only at a new path, an empty folder or (with ``overwrite``) a furnace store, whose own
        entries are replaced (``furnace_wall.storage.ownership``); the marker is written first.
        """
        import uuid

        from furnace_wall.storage import ownership

        kind = ownership.check_out(url, force=overwrite)
        created = kind is ownership.OutKind.absent
        if kind is ownership.OutKind.furnace:
            if store_exists(url) and not overwrite:
                raise StoreError(f"{url}: a store exists already (use --force to replace it)")
            if not overwrite and ownership.holds_more_than_marker(url):
                raise StoreError(f"{url}: a furnace store without its root metadata (zarr.json): "
                                 "damaged, it cannot be resumed; use --force to replace it")
            created = bool((ownership.read_marker(url) or {}).get("created_folder"))
            ownership.remove_owned(url)
        made = ownership.prepare_folder(url)
        store_id = uuid.uuid4().hex
        ownership.write_marker(url, created_folder=created or made, store_id=store_id)
        base = {"format_version": FORMAT_VERSION, "stages": {}, **ownership.marker_attr(store_id)}
        group = zarr.create_group(str(url), zarr_format=3, attributes={**base, **dict(attrs)})
        return cls(url, group, writable=True)

    @classmethod
    def open(cls, url: str, *, mode: str = "r") -> FurnaceStore:
        """Open an existing store, ``mode`` ``"r"`` (read-only) or ``"r+"``."""
        if not store_exists(url):
            raise StoreError(f"{url}: no furnace store there")
        try:
            # not through the consolidated metadata: it is the view of the last finished stage,
            # and a running one creates nodes after it (furnace_wall.storage.consolidated)
            group = zarr.open_group(str(url), mode=mode, zarr_format=3, use_consolidated=False)
        except Exception as exc:  # a corrupt zarr.json, a permission problem
            raise StoreError(f"{url}: cannot open the store: {exc}") from exc
        if "format_version" not in group.attrs:
            raise StoreError(f"{url}: a Zarr group, but not a furnace store")
        return cls(url, group, writable=mode != "r")

    def reopen(self) -> FurnaceStore:
        """A fresh handle (attributes re-read), in the same mode."""
        return FurnaceStore.open(self.url, mode="r+" if self.writable else "r")

    # ------------------------------------------------------------------ attributes
    @property
    def format_version(self) -> int:
        return int(self.root.attrs.get("format_version", 0))

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.root.attrs)

    def set_attrs(self, **values: Any) -> None:
        self.root.attrs.update(values)

    def stages(self) -> dict[str, Any]:
        return dict(self.root.attrs.get("stages", {}))

    def is_complete(self, stage: str) -> bool:
        return stage in self.stages()

    def mark_complete(self, stage: str, info: Mapping[str, Any] | None = None) -> None:
        stages = self.stages()
        stages[stage] = dict(info or {})
        self.root.attrs["stages"] = stages

    # ------------------------------------------------------------------ references
    def write_reference(self, method: str, params: Mapping[str, Any]) -> None:
        g = self.root.require_group(f"references/{method}", overwrite=True)
        g.attrs.update({"method": method, "params": dict(params)})

    def read_reference(self, method: str) -> dict[str, Any]:
        try:
            g = self.root[f"references/{method}"]
        except KeyError as exc:
            raise StoreError(f"{self.url}: no reference surface for method {method!r}") from exc
        return dict(g.attrs["params"])

    def methods(self) -> list[str]:
        """The methods with a map in the store."""
        if "maps" not in self.root:
            return []
        return sorted(self.root["maps"].group_keys())

    # ------------------------------------------------------------------ side files
    def write_file(self, relpath: str, data: bytes) -> str:
        """Write a plain file inside the store folder (quicklooks); atomic where the fs allows."""
        fs, path = fs_and_path(self.url)
        target = posixpath.join(path, relpath)
        fs.makedirs(posixpath.dirname(target), exist_ok=True)
        tmp = target + ".partial"
        with fs.open(tmp, "wb") as f:
            f.write(data)
        fs.mv(tmp, target)
        return target

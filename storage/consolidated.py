"""Consolidated metadata: every node's metadata gathered into the root ``zarr.json``.

Readers that know nothing of this project (``xarray.open_zarr``, ``xarray.open_datatree``,
napari's OME-Zarr reader) open a store with one metadata read and no warning when the root
holds the consolidated metadata; without it xarray warns on every open. A writer calls
:func:`consolidate` as its last write (the end of every stage and of a run), so the
consolidated view is always the hierarchy a finished stage left.

The service itself never reads through it: ``FurnaceStore.open`` opens with
``use_consolidated=False``, because a stage that creates groups after the last consolidation
(a resumed run, say) must see them.
"""

from __future__ import annotations

import warnings

import zarr
from zarr.errors import ZarrUserWarning

__all__ = ["consolidate"]


def consolidate(url: str) -> None:
    """Write the consolidated metadata of the store at ``url`` (local path or fsspec URL).

    Parameters
    ----------
    url : str
        The store's root.
    """
    with warnings.catch_warnings():
        # zarr says consolidated metadata is not yet in the v3 specification (xarray and
        # zarr-python read it), and names the side files of the store folder (quicklook PNGs,
        # the task ledger) that are no Zarr nodes: both are expected here
        warnings.filterwarnings("ignore", category=ZarrUserWarning)
        zarr.consolidate_metadata(str(url), zarr_format=3)

"""The regions stage: deterioration regions of each method's level-0 map, band by band.

1. *band*: one task per band of whole chunk columns (full height) reads its columns of level 0
   plus ``halo`` columns of each neighbour (periodic in theta), rebuilds the method's reference
   surface for the pixel areas, and reduces each kind (wearing, scaffolding) to its finished
   regions plus the partial sums of the components touching its border columns
   (``furnace_wall.tasks.regions.band_partials``);
2. *merge* (driver, small): partials are joined across band borders and theta = 0, regions
   smaller than the minimum area dropped, the rest numbered by volume
   (``furnace_wall.tasks.regions.merge_partials``, ``number_regions``);
3. the table is written to the group ``regions/<method>``: attributes ``regions`` (the list of
   region records), ``min_depth_m``, ``min_area_m2``, ``gap_px`` and ``gap_m``.

The region rules (bridging NaN gaps, filled holes, areas on the reference surface) are in
``furnace_wall.tasks.regions``. The result does not depend on the band width or the number of workers.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.runner import Runner
from furnace_wall.storage import maps
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.storage.tables import REGION_COLUMNS, flat_region, write_region_table
from furnace_wall.tasks.regions import (
    DEFAULT_GAP_M,
    DEFAULT_MIN_AREA_M2,
    DEFAULT_MIN_DEPTH_M,
    KINDS,
    BandPartials,
    RegionGrid,
    RegionRule,
    band_layout,
    band_partials,
    gap_pixels,
    halo_columns,
    merge_partials,
    number_regions,
)
from furnace_wall.tasks.surfaces import surface_class

#: pixels (height x width incl. halo) a band task holds at most (~20 bytes each at the peak).
#: A band decodes its neighbours' whole chunk columns for its halo, so narrow bands decode
#: more; wider ones trade a worker's memory for that (stage time and peak RSS a worker:
#: ``benchmarks/bench_run.py``)
BAND_PIXELS = 40_000_000
#: bands per worker when memory allows: enough that the last tasks (and the raster stage's
#: pyramid tasks, which run beside these) leave little idle time, each still worth a task on
#: a small map; the halo adds 2 x 2 gap_px columns per band
BANDS_PER_WORKER = 3

#: columns of the CSV and JSON outputs, in order (``bbox`` is split into its four numbers),
#: those of the stored table (``furnace_wall.storage.tables.REGION_COLUMNS``)
CSV_COLUMNS = tuple(c.name for c in REGION_COLUMNS)


@dataclass(frozen=True, slots=True)
class RegionsPlan:
    """What the band tasks of one method do: the grid, the rule and the bands' columns."""

    method: str
    grid: RegionGrid
    rule: RegionRule
    gap_m: float
    bands: tuple[tuple[int, int], ...]


def plan_regions(
    store: FurnaceStore,
    method: str,
    *,
    min_depth_m: float = DEFAULT_MIN_DEPTH_M,
    min_area_m2: float = DEFAULT_MIN_AREA_M2,
    gap_m: float = DEFAULT_GAP_M,
    gap_px: int | None = None,
    band_cols: int | None = None,
    n_workers: int = 1,
) -> RegionsPlan:
    """Plan the regions of ``maps/<method>``.

    Parameters
    ----------
    store : FurnaceStore
        A store with the method's map.
    method : str
        The reference method.
    min_depth_m, min_area_m2 : float
        Depth threshold (metres) and smallest region kept (m^2).
    gap_m : float
        NaN gaps bridged and filled (metres; converted to pixels of the map's z size).
    gap_px : int, optional
        The same in pixels (overrides ``gap_m``).
    band_cols : int, optional
        Band width in columns (default: whole chunks, as wide as memory allows while giving
        every worker ``BANDS_PER_WORKER`` bands).
    n_workers : int
        Workers that will run the bands.
    """
    lv = maps.map_levels(store, method)[0]
    chunk = int(maps.map_info(store, method).get("chunk", maps.MAP_CHUNK))
    grid = RegionGrid(lv.n_z, lv.n_theta, lv.z_min_m, lv.pixel_z_m, lv.pixel_theta_rad)
    g = gap_pixels(gap_m, lv.pixel_z_m) if gap_px is None else int(gap_px)
    rule = RegionRule(min_depth_m=float(min_depth_m), gap_px=g, min_area_m2=float(min_area_m2))
    if band_cols is None:
        n_chunks = math.ceil(lv.n_theta / chunk)
        fit = max(1, (BAND_PIXELS // max(lv.n_z, 1) - 2 * rule.halo) // chunk)
        per = max(1, math.ceil(n_chunks / (BANDS_PER_WORKER * max(1, n_workers))))
        band_cols = chunk * max(1, min(fit, per))
    return RegionsPlan(method, grid, rule, float(gap_m) if gap_px is None else g * lv.pixel_z_m,
                       tuple(band_layout(lv.n_theta, int(band_cols))))


def _column_runs(columns: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs ``[start, stop)`` of a column index list (in order)."""
    breaks = np.nonzero(np.diff(columns) != 1)[0] + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [columns.size]])
    return [(int(columns[a]), int(columns[b - 1]) + 1) for a, b in zip(starts, stops, strict=True)]


def read_band(store: FurnaceStore, method: str, c0: int, c1: int, halo: int,
              n_theta: int) -> np.ndarray:
    """Level-0 columns [c0 - halo, c1 + halo) of the map, periodic in theta (float32 metres),
    NaN where no point was measured."""
    cols = halo_columns(c0, c1, halo, n_theta)
    # the measured pixels only: the region rules bridge and fill the gaps between points
    # themselves, and the map's filled pixels (copies of their nearest point's) would read as
    # healthy wall between a patch's sparse past-depth points and split it
    parts = [maps.read_measured_block(store, method, slice(None), slice(a, b))
             for a, b in _column_runs(cols)]
    return np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]


def band_task(band: tuple[int, int], store_url: str, plan: RegionsPlan,
              params: dict[str, Any]) -> list[BandPartials]:
    """One band's finished regions and border partials, per kind (``KINDS`` order)."""
    store = FurnaceStore.open(store_url, mode="r")
    c0, c1 = band
    block = read_band(store, plan.method, c0, c1, plan.rule.halo, plan.grid.n_theta)
    surface = surface_class(plan.method).from_params(params)
    return [band_partials(block, col0=c0, grid=plan.grid, rule=plan.rule, kind=kind,
                          evaluate=surface.evaluate)
            for kind in KINDS]


def compute_regions(
    store: FurnaceStore,
    method: str,
    runner: Runner,
    min_depth_m: float = DEFAULT_MIN_DEPTH_M,
    *,
    min_area_m2: float = DEFAULT_MIN_AREA_M2,
    gap_m: float = DEFAULT_GAP_M,
    gap_px: int | None = None,
    band_cols: int | None = None,
) -> list[dict[str, Any]]:
    """The numbered regions of ``maps/<method>`` (largest volume first), computed from the map.

    Parameters are those of :func:`plan_regions`; the bands run on ``runner``. Raises
    :class:`~furnace_wall.storage.errors.StoreError` when the store has no such map or reference surface.
    """
    regions, _plan = _compute(store, method, runner, min_depth_m=min_depth_m,
                              min_area_m2=min_area_m2, gap_m=gap_m, gap_px=gap_px,
                              band_cols=band_cols)
    return regions


def _compute(store: FurnaceStore, method: str, runner: Runner,
             **kwargs: Any) -> tuple[list[dict[str, Any]], RegionsPlan]:
    plan = plan_regions(store, method, n_workers=runner.n_workers, **kwargs)
    params = store.read_reference(method)
    results = runner.map(f"regions {method}", band_task, list(plan.bands), store.url, plan,
                         params)
    return _merge(results, plan), plan


def _merge(results: Sequence[list[BandPartials]], plan: RegionsPlan) -> list[dict[str, Any]]:
    """The numbered regions from every band's partials (``band_task`` results, in band order)."""
    found = []
    for k in range(len(KINDS)):
        found += merge_partials([r[k] for r in results], plan.grid, plan.rule)
    return number_regions(found)


def write_regions(store: FurnaceStore, method: str, regions: Sequence[Mapping[str, Any]],
                  plan: RegionsPlan) -> None:
    """Write the table to ``regions/<method>`` (replacing what was there)."""
    g = store.root.require_group(f"regions/{method}", overwrite=True)
    # the same records as a table of arrays along ``region``, for xarray and pandas
    write_region_table(g, regions)
    g.attrs.update({
        "regions": [dict(r) for r in regions],
        "min_depth_m": plan.rule.min_depth_m,
        "min_area_m2": plan.rule.min_area_m2,
        "gap_px": plan.rule.gap_px,
        "gap_m": plan.gap_m,
    })


def run_regions(cfg: JobConfig, store: FurnaceStore, runner: Runner) -> dict[str, Any]:
    """The stage: every method's regions into ``regions/<method>``; counts for ``stages``."""
    rp = cfg.regions
    options = {
        "min_depth_m": float(getattr(rp, "min_depth_m", DEFAULT_MIN_DEPTH_M)),
        "min_area_m2": float(getattr(rp, "min_area_m2", DEFAULT_MIN_AREA_M2)),
        "gap_m": float(getattr(rp, "gap_m", DEFAULT_GAP_M)),
        "gap_px": getattr(rp, "gap_px", None),
    }
    # every method's bands in one round of tasks: one tail of uneven last tasks, not one per
    # method with the workers idle while the driver merges each
    plans = {m: plan_regions(store, m, n_workers=runner.n_workers, **options)
             for m in cfg.methods}
    params = {m: store.read_reference(m) for m in cfg.methods}
    items = [(m, band) for m in cfg.methods for band in plans[m].bands]
    results = runner.map("regions", _band_item, items, store.url, plans, params)
    info: dict[str, Any] = {}
    tables = {}
    for method in cfg.methods:
        mine = [r for (m, _b), r in zip(items, results, strict=True) if m == method]
        regions = _merge(mine, plans[method])
        write_regions(store, method, regions, plans[method])
        info[f"regions_{method}"] = len(regions)
        tables[method] = regions
    # the label images beside the maps, for OME-Zarr viewers (napari)
    from furnace_wall.pipeline.stages.labels import run_labels

    info.update(run_labels(store, runner, plans, tables))
    return info


def _band_item(item: tuple[str, tuple[int, int]], store_url: str,
               plans: Mapping[str, RegionsPlan],
               params: Mapping[str, dict[str, Any]]) -> list[BandPartials]:
    method, band = item
    return band_task(band, store_url, plans[method], params[method])


def regions_table(store: FurnaceStore, method: str) -> list[dict[str, Any]]:
    """The stored regions of a method (largest volume first)."""
    try:
        g = store.root[f"regions/{method}"]
    except KeyError:
        raise StoreError(f"{store.url}: no regions for method {method!r} (run the regions "
                         "stage first)") from None
    return [dict(r) for r in g.attrs.get("regions", [])]


def regions_settings(store: FurnaceStore, method: str) -> dict[str, Any]:
    """The parameters the stored regions of a method were computed with."""
    try:
        g = store.root[f"regions/{method}"]
    except KeyError:
        raise StoreError(f"{store.url}: no regions for method {method!r}") from None
    return {k: g.attrs.get(k) for k in ("min_depth_m", "min_area_m2", "gap_px", "gap_m")}


def format_regions(regions: Sequence[Mapping[str, Any]], fmt: str) -> str:
    """The table as text: ``"csv"`` (a header row, ``bbox`` as four columns) or ``"json"``
    (a list of records with the CSV's columns, which ``pandas.read_json(..., orient="records")``
    reads as the table)."""
    if fmt == "json":
        return json.dumps([_finite(flat_region(r)) for r in regions], indent=1,
                          allow_nan=False) + "\n"
    if fmt != "csv":
        raise ValueError(f"unknown format {fmt!r} (csv or json)")
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in regions:
        row = flat_region(r)
        w.writerow([_cell(row.get(c)) for c in CSV_COLUMNS])
    return out.getvalue()


def _finite(v: Any) -> Any:
    """JSON-safe copy: non-finite floats as None."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)

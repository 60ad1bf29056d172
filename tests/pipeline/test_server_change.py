"""The tile server's change layer: a change store served beside a run's store, its tiles in
the maps' diverging colours where the change passes its level of detection, grey where it does
not, transparent where a campaign saw too little."""

from __future__ import annotations

import io
import math

import httpx
import numpy as np
from PIL import Image

from furnace_wall.pipeline.server import create_app
from furnace_wall.pipeline.server.tiles import NOT_SIGNIFICANT_RGBA
from furnace_wall.pipeline.stages.compare import _levels
from furnace_wall.storage.changes import write_change
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.change import ChangeGrid
from furnace_wall.tasks.colormap import colorize
from tests.pipeline.test_server import running

N_Z, N_T = 300, 600  # two zoom levels (600 columns: 3 tiles across at full resolution)


def change_store(path) -> tuple[str, dict[str, np.ndarray]]:
    grid = ChangeGrid(10.0, N_Z, N_T, 0.05, 2 * math.pi / N_T)
    r, c = np.mgrid[0:N_Z, 0:N_T]
    change = (0.03 * np.sin(c / 40.0) * np.cos(r / 30.0)).astype(np.float32)
    lod = np.full(change.shape, 0.01, dtype=np.float32)
    change[:20, :50] = np.nan
    lod[:20, :50] = np.nan
    sig = (np.abs(np.nan_to_num(change)) > np.nan_to_num(lod, nan=np.inf)).astype(np.uint8)
    level0 = {"change": change, "lod": lod, "significant": sig}
    levels, arrays = _levels(level0, grid)
    pair = "bf-2024--bf-2026"
    store = FurnaceStore.create(str(path), attrs={"change": {
        "pair": pair, "baseline": "bf-2024.zarr", "current": "bf-2026.zarr",
        "dates": ["2024-05-01", "2026-05-01"], "years": 2.0, "grid": grid.to_dict()}})
    write_change(store, pair, levels, arrays, {"method": "robust", "pair": pair})
    store.mark_complete("compare", {"pair": pair})
    return str(path), level0


def test_change_layer_tiles_show_significance(tmp_path):
    url, level0 = change_store(tmp_path / "change-0-1.zarr")
    app = create_app([url])
    with running(app) as base:
        rec = httpx.get(f"{base}/furnaces/change-0-1").json()
        assert rec["methods"] == ["change"]
        meta = rec["maps"]["change"]
        assert meta["layer"] == "change" and meta["change"]["years"] == 2.0
        assert meta["shape"] == [N_Z, N_T]
        assert rec["frame"]["radius_m"] == np.float64(0.05 * N_T / (2 * math.pi)).item()
        zoom = meta["tiles"]["max_zoom"]
        rows = meta["tiles"]["zoom0_rows"] << zoom
        # the full-resolution tile (1, bottom row of tiles): level rows from its window
        y = (rows - 1) // 256
        resp = httpx.get(f"{base}/furnaces/change-0-1/change/tiles/{zoom}/0/{y}.png?vmax=0.03")
        assert resp.status_code == 200
        img = np.asarray(Image.open(io.BytesIO(resp.content)).convert("RGBA"))
        # tile row i shows level row rows - 1 - (256 y + i)
        lo = rows - 256 * (y + 1)
        want_rows = [rows - 1 - (256 * y + i) for i in range(256)]
        ch, sig = level0["change"], level0["significant"] > 0
        naive = np.zeros((256, 256, 4), dtype=np.uint8)
        for i, lr in enumerate(want_rows):
            if not 0 <= lr < N_Z:
                continue
            row = ch[lr, :256]
            colour = colorize(row[None, :], vmax_m=0.03)[0]
            colour[np.isfinite(row) & ~sig[lr, :256]] = NOT_SIGNIFICANT_RGBA
            naive[i] = colour
        assert lo < N_Z
        np.testing.assert_array_equal(img, naive)
        # the three kinds of pixel are all there
        grey = np.all(img == np.array(NOT_SIGNIFICANT_RGBA, dtype=np.uint8), axis=-1)
        assert grey.any() and (img[..., 3] == 0).any() and (~grey & (img[..., 3] > 0)).any()
        # the value probe reads the change
        v = httpx.get(f"{base}/furnaces/change-0-1/change/value",
                      params={"theta": 100.5 * 2 * math.pi / N_T, "z": 10.0 + 150.5 * 0.05})
        assert v.status_code == 200
        assert v.json()["difference_m"] == np.float32(ch[150, 100]).item()


def test_info_describes_a_change_store(tmp_path):
    from furnace_wall.pipeline.report import store_info
    from furnace_wall.storage.changes import write_region_changes
    from furnace_wall.tasks.region_change import match_record, summary_counts

    url, _level0 = change_store(tmp_path / "change.zarr")
    stats = {"cells": 9, "growth_mean_m": 0.005, "growth_max_m": 0.01,
             "growth_volume_m3": 0.002, "growth_lod_m": 0.001}
    rows = [match_record(1, {"id": 1, "kind": "wearing"}, {"id": 2, "kind": "wearing"}, stats,
                         (1.0, 11.0), 0.9),
            match_record(2, {"id": 3, "kind": "scaffolding"}, None, stats, (2.0, 12.0),
                         math.nan)]
    st = FurnaceStore.open(url, mode="r+")
    write_region_changes(st, "bf-2024--bf-2026", rows, {"counts": summary_counts(rows)})
    lines = [str(x) for x in store_info(url)]
    assert any(s.startswith("  change bf-2024--bf-2026:") for s in lines)
    assert "  regions bf-2024--bf-2026: 2 rows (1 grown, 1 repaired)" in lines

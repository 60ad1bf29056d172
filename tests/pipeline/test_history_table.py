"""``furnace history``'s table from tracks (statuses, depth changes, repaired rows), its CSV and
JSON forms and the plot, on hand-made campaigns (no pipeline run)."""

from __future__ import annotations

import csv
import io
import math
import sys
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from furnace_wall.pipeline.demo_epochs import history_grid
from furnace_wall.pipeline.history import COLUMN_NAMES, _rows, format_history
from furnace_wall.storage.errors import StoreError
from furnace_wall.tasks.region_change import Epoch


def _rec(rid, depth, kind="wearing"):
    return {"id": rid, "kind": kind, "area_m2": 0.1 * rid, "mean_depth_m": depth / 2,
            "max_depth_m": depth, "volume_m3": 0.001 * rid, "centroid_theta_rad": 0.5 * rid,
            "centroid_z_m": 2.0 + rid}


def _store(k):
    return SimpleNamespace(url=f"c{k}.zarr", attrs={"job": {"date": f"202{2 + 2 * k}-05-01"}})


def history_rows():
    epochs = [Epoch([_rec(1, 0.03), _rec(2, 0.05, "scaffolding")], {}),
              Epoch([_rec(5, 0.034)], {}),                    # 2 is gone: repaired
              Epoch([_rec(1, 0.04), _rec(2, 0.02)], {})]      # 1 continues, a new one
    tracks = [{1: 1, 2: 2}, {5: 1}, {1: 1, 2: 3}]
    return _rows([_store(k) for k in range(3)], epochs, tracks)


def test_rows_follow_the_tracks():
    rows = history_rows()
    got = [(r["track"], r["epoch"], r["region_id"], r["status"]) for r in rows]
    assert got == [(1, 0, 1, "first"), (1, 1, 5, "seen"), (1, 2, 1, "seen"),
                   (2, 0, 2, "first"), (2, 1, 0, "repaired"), (3, 2, 2, "new")]
    t1 = [r for r in rows if r["track"] == 1]
    assert math.isnan(t1[0]["depth_change_m"])
    assert t1[1]["depth_change_m"] == pytest.approx(0.004)
    assert t1[2]["depth_change_m"] == pytest.approx(0.006)
    rep = rows[4]
    assert rep["kind"] == "scaffolding" and math.isnan(rep["max_depth_m"])
    assert rep["date"] == "2024-05-01" and rep["store"] == "c1.zarr"


def test_csv_and_json_are_the_table():
    rows = history_rows()
    text = format_history(rows, "csv")
    back = list(csv.DictReader(io.StringIO(text)))
    assert tuple(back[0]) == COLUMN_NAMES and len(back) == len(rows)
    for r, b in zip(rows, back, strict=True):
        assert int(b["track"]) == r["track"] and b["status"] == r["status"]
        if math.isfinite(r["max_depth_m"]):
            assert float(b["max_depth_m"]) == pytest.approx(r["max_depth_m"], rel=1e-5)
        else:
            assert b["max_depth_m"] == ""
    df = pd.read_json(io.StringIO(format_history(rows, "json")), orient="records")
    assert list(df.columns) == list(COLUMN_NAMES)
    np.testing.assert_allclose(df["max_depth_m"].to_numpy(dtype=float),
                               [r["max_depth_m"] for r in rows], equal_nan=True)
    with pytest.raises(ValueError, match="csv or json"):
        format_history(rows, "xml")


def test_history_grid_one_line_a_track():
    header, lines = history_grid(history_rows())
    assert header == ["track", "kind", "2022-05-01", "2024-05-01", "2026-05-01"]
    assert lines == [["1", "wearing", "30.0", "34.0", "40.0"],
                     ["2", "scaffolding", "50.0", "repaired", "-"],
                     ["3", "wearing", "-", "-", "20.0"]]


def test_plot_is_a_png_and_says_when_matplotlib_is_missing(monkeypatch):
    from furnace_wall.storage.plots import history_png

    png = history_png(history_rows())
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(StoreError, match="needs matplotlib"):
        history_png(history_rows())

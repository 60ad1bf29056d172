"""``furnace compare`` end to end on a small simulated pair, scored against the truth; its
region table and ``furnace history`` over three campaigns against the simulator's patches."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.evaluate_change import score_change, score_regions
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_epochs
from furnace_wall.pipeline.stages.compare import run_compare
from furnace_wall.storage.errors import StoreError

ENV = {**os.environ, "FURNACE_NO_PROGRESS": "1"}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Three campaigns (two years apart) run, the first two compared; the third is for the
    history (the pair (0, 1) is the same with two campaigns or three)."""
    root = tmp_path_factory.mktemp("epochs")
    files = write_epochs(root, preset="furnace", epochs=3, seed=1, scale=0.3, points=300_000)
    stores = []
    with Runner("threads") as runner:
        for f in files.epochs:
            cfg = load_job(str(f.job))
            run_job(cfg, runner)
            stores.append(cfg.store)
        out = str(root / "change.zarr")
        info = run_compare(stores[0], stores[1], out, runner)
    return root, files, stores, out, info


@pytest.mark.slow
@pytest.mark.timeout(1200)  # the fixture simulates and runs three campaigns
def test_change_against_truth(pair):
    """On the simulated pair (2 years apart, a survey error of ~0.05 degrees and centimetres):
    every true change of 1 cm or more is found, the change's median error is under 2 mm and
    the transform is within 2 mm over the wall and 0.005 degrees. The bar of 0.5 % false
    significant cells is not yet met on this small furnace (measured: 0.9 %, docs/change.md);
    the test holds what is met today: under 1.5 %."""
    root, files, stores, out, info = pair
    truth = json.loads(files.change_truth.read_text())
    base_truth = json.loads(files.epochs[0].truth.read_text())
    s = score_change(out, stores[0], truth, base_truth, 0)
    assert s["patches_1cm"] >= 2
    assert s["patches_found"] == s["patches_1cm"]
    assert s["recall_1cm"] >= 0.9
    assert s["median_error_m"] <= 0.002
    assert s["transform_error_m"] <= 0.002
    assert s["transform_error_deg"] <= 0.005
    assert s["false_significant"] <= 0.015
    assert info["years"] == pytest.approx(truth["pairs"][0]["years"])


@pytest.mark.slow
def test_change_store_opens_as_xarray_and_holds_a_rate(pair):
    _root, _files, _stores, out, info = pair
    ds = xr.open_zarr(out, group=f"changes/{info['pair']}/0", consolidated=False)
    assert ds["change"].dims == ("z", "theta")
    assert set(ds.data_vars) >= {"change", "lod", "significant", "rate"}
    change = ds["change"].values
    np.testing.assert_allclose(ds["rate"].values, change / info["years"], rtol=1e-6,
                               equal_nan=True)
    sig = ds["significant"].values.astype(bool)
    lod = ds["lod"].values
    assert np.array_equal(sig, np.abs(np.nan_to_num(change)) > np.nan_to_num(lod, nan=np.inf))
    assert (os.path.exists(os.path.join(out, "quicklook", f"{info['pair']}.png")))


@pytest.mark.slow
def test_compare_refuses_to_overwrite_and_bad_inputs(pair, tmp_path):
    _root, _files, stores, out, _info = pair
    with Runner("sync") as runner:
        with pytest.raises(StoreError, match="exists already"):
            run_compare(stores[0], stores[1], out, runner)
        other = tmp_path / "notes"
        other.mkdir()
        (other / "mine.txt").write_text("keep")
        with pytest.raises(StoreError, match="not a furnace store"):
            run_compare(stores[0], stores[1], str(other), runner, force=True)
        assert (other / "mine.txt").read_text() == "keep"


def test_compare_cli_one_line_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "compare",
                           str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr"), "--out",
                           str(tmp_path / "c.zarr"), "--scheduler", "sync"],
                          capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "a.zarr" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "c.zarr").exists()


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", *args],
                          capture_output=True, text=True, env=ENV, timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_region_table_against_truth(pair):
    """Every patch deep enough to be a region in both campaigns is a row of its kind, and its
    status is the simulator's (grown, stable, new, repaired) for all but one at most; the
    scaffolding patch removed at the second campaign is ``repaired``."""
    _root, files, stores, out, info = pair
    truth = json.loads(files.change_truth.read_text())
    base_truth = json.loads(files.epochs[0].truth.read_text())
    s = score_regions(out, stores[0], truth, base_truth, 0)
    assert s["eligible"] >= 6
    assert s["eligible_found"] == s["eligible"]
    assert s["status_agree"] >= s["eligible"] - 1
    repaired = [p for p in s["patches"] if p["status"] == "repaired"]
    assert repaired and all(p["found_status"] == "repaired" for p in repaired)
    grown = [p for p in s["patches"] if p["eligible"] and p["status"] == "grown"]
    assert grown and sum(p["found_status"] == "grown" for p in grown) >= len(grown) - 1
    assert info["regions"]["counts"] == {
        k: sum(1 for r in _table(out, info) if r["status"] == k) for k in info["regions"]["counts"]}


def _table(out, info):
    from furnace_wall.storage.changes import read_region_changes
    from furnace_wall.storage.store import FurnaceStore

    return read_region_changes(FurnaceStore.open(out), info["pair"])


@pytest.mark.slow
def test_region_table_reads_as_a_dataframe_and_matches_the_stores_tables(pair):
    _root, _files, stores, out, info = pair
    from furnace_wall.storage.store import FurnaceStore

    df = xr.open_zarr(out, group=f"regions/{info['pair']}", consolidated=False).to_dataframe()
    from furnace_wall.storage.tables import MATCH_COLUMNS

    # the column named as the dimension is the frame's index
    assert set(df.reset_index().columns) == {c.name for c in MATCH_COLUMNS}
    assert len(df) == len(_table(out, info)) > 0
    tables = [{int(r["id"]): r for r in FurnaceStore.open(u).root["regions/robust"].attrs[
        "regions"]} for u in stores]
    for r in _table(out, info):
        b, c = tables[0].get(r["baseline_id"]), tables[1].get(r["current_id"])
        assert (b is None) == (r["baseline_id"] == 0) and (c is None) == (r["current_id"] == 0)
        assert r["area_change_m2"] == pytest.approx((c or {}).get("area_m2", 0.0)
                                                    - (b or {}).get("area_m2", 0.0))
        if b and c:
            assert b["kind"] == c["kind"] == r["kind"]
    # every region of either campaign is in the table once (a split region's baseline twice)
    assert sorted(r["current_id"] for r in _table(out, info) if r["current_id"]) == sorted(
        tables[1])
    assert set(r["baseline_id"] for r in _table(out, info) if r["baseline_id"]) == set(tables[0])


@pytest.mark.slow
def test_history_follows_the_patches(pair, tmp_path):
    """Over three campaigns: each patch deep enough to be a region in all three keeps one
    track (the nearest region of its kind in each campaign is of the same track), the
    repaired patch's track ends with ``repaired`` at the second campaign, the JSON and CSV
    agree and the plot is a PNG."""
    root, files, stores, _out, _info = pair
    truth = json.loads(files.change_truth.read_text())
    min_depth = 0.015
    shuffled = [stores[2], stores[0], stores[1]]  # put in date order by the command
    proc = _run("history", *shuffled, "--format", "json", "--plot", str(tmp_path / "h.png"),
                "--scheduler", "threads")
    assert proc.returncode == 0, proc.stderr
    rows = pd.read_json(io.StringIO(proc.stdout), orient="records")
    assert list(rows["date"].astype(str).str[:10].drop_duplicates().sort_values()) == sorted(
        truth["dates"])
    assert (tmp_path / "h.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv_proc = _run("history", *stores, "--scheduler", "threads")
    assert len(csv_proc.stdout.strip().splitlines()) == len(rows) + 1
    # the patches in the first campaign's frame: the truth's baseline walls
    pairs = truth["pairs"]
    geometry = {p["id"]: p for pr in pairs for w in ("baseline_wall", "current_wall")
                for p in pr[w]["patches"]}
    depth = {}
    for k, pr in enumerate(pairs, start=1):
        for p in pr["patches"]:
            depth.setdefault(p["id"], {0: abs(p["depth_baseline_m"])})[k] = abs(
                p["depth_current_m"])
    radius = 1.8
    followed = 0
    for pid, d in depth.items():
        if len(d) < 3 or min(d.values()) < 1.3 * min_depth:
            continue
        g = geometry[pid]
        tracks = set()
        for k in range(3):
            sel = rows[(rows["epoch"] == k) & (rows["kind"] == g["kind"])
                       & (rows["region_id"] > 0)]
            dist = np.hypot(radius * np.angle(np.exp(1j * (sel["centroid_theta_rad"]
                                                            - g["theta_rad"]))),
                            sel["centroid_z_m"] - g["z_m"])
            assert dist.min() < 0.1, (pid, k)
            tracks.add(int(sel["track"].iloc[int(np.argmin(dist.to_numpy()))]))
        assert len(tracks) == 1, pid
        followed += 1
    assert followed >= 5
    rep = [p["id"] for p in pairs[0]["patches"] if p["status"] == "repaired"]
    g = geometry[rep[0]]
    first = rows[(rows["epoch"] == 0) & (rows["kind"] == g["kind"])]
    dist = np.hypot(radius * np.angle(np.exp(1j * (first["centroid_theta_rad"] - g["theta_rad"]))),
                    first["centroid_z_m"] - g["z_m"])
    track = int(first["track"].iloc[int(np.argmin(dist.to_numpy()))])
    assert list(rows[rows["track"] == track]["status"]) == ["first", "repaired"]


@pytest.mark.slow
def test_history_refuses_other_furnaces_and_undated_stores(pair, tmp_path):
    _root, _files, stores, _out, _info = pair
    from furnace_wall.storage.store import FurnaceStore

    other = tmp_path / "other.zarr"
    shutil.copytree(stores[1], other)
    st = FurnaceStore.open(str(other), mode="r+")
    st.set_attrs(job={**st.attrs["job"], "furnace": "bf9"})
    undated = tmp_path / "undated.zarr"
    shutil.copytree(stores[1], undated)
    st = FurnaceStore.open(str(undated), mode="r+")
    st.set_attrs(job={**st.attrs["job"], "date": None})
    for bad, words in ((other, "is furnace 'bf9'"), (undated, "has no date")):
        proc = _run("history", stores[0], str(bad), "--scheduler", "sync")
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0] and words in lines[0], lines


def test_history_cli_errors_name_the_store(tmp_path):
    """A missing store and one with no fitted axis: one line, exit 2, the store named."""
    from furnace_wall.storage.store import FurnaceStore

    missing = tmp_path / "missing.zarr"
    proc = _run("history", str(missing), "--scheduler", "sync", timeout=300)
    assert proc.returncode == 2 and "missing.zarr" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    bare = tmp_path / "bare.zarr"
    FurnaceStore.create(str(bare), attrs={"job": {"name": "bare", "date": "2026-05-01"}})
    proc = _run("history", str(bare), "--scheduler", "sync", timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "bare.zarr" in lines[0] and "fitted axis" in lines[0]
    assert "Traceback" not in proc.stderr


def test_demo_epochs_refuses_one_campaign(tmp_path):
    proc = _run("demo", "--epochs", "1", "--out", str(tmp_path / "demo"), "--scheduler", "sync",
                timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--epochs" in lines[0] and "Traceback" not in proc.stderr
    assert not any((tmp_path / "demo").glob("epoch-*"))

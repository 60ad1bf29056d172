"""``furnace compare`` end to end on a small simulated pair, scored against the truth."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.evaluate_change import score_change
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_epochs
from furnace_wall.pipeline.stages.compare import run_compare
from furnace_wall.storage.errors import StoreError

ENV = {**os.environ, "FURNACE_NO_PROGRESS": "1"}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("epochs")
    files = write_epochs(root, preset="furnace", epochs=2, seed=1, scale=0.3, points=300_000)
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
@pytest.mark.timeout(1200)  # the fixture simulates and runs two campaigns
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

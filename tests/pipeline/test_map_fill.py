"""The filled level 0 of a whole job: a wall where the scan saw one, the same on 1 and 2
workers, and banded filling equal to filling the whole map at once."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.storage import maps
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.fill import fill_halo, fill_nearest

POINTS = 40_000  # 5 cm apart on the paper's 10 m x 10 m wall: 1 in 25 of the 1 cm pixels


def run_on(runner: Runner, cfg, url: str) -> FurnaceStore:  # noqa: ANN001
    with runner:
        run_job(dataclasses.replace(cfg, store=url), runner)
    return FurnaceStore.open(url)


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("fill")
    files = write_simulation(out, preset="paper-small", seed=2, points=POINTS)
    cfg = load_job(str(files.job), env={})
    # chunks of 128 columns: several bands, so fills read their neighbours' edges
    cfg = dataclasses.replace(cfg, methods=("nominal", "robust"),
                              raster=dataclasses.replace(cfg.raster, chunk=128))
    return cfg, run_on(Runner("sync"), cfg, str(out / "one.zarr"))


@pytest.fixture(scope="module")
def jobs(job):
    return {"one": job[1]}


def level0(store: FurnaceStore, method: str) -> tuple[np.ndarray, np.ndarray]:
    g = store.root[f"maps/{method}/0"]
    return np.asarray(g["difference"][:]), np.asarray(g[maps.COUNT_ARRAY][:])


@pytest.mark.parametrize("method", ["nominal", "robust"])
def test_the_paper_wall_is_a_wall_not_dust(jobs, method):
    values, counts = level0(jobs["one"], method)
    measured = counts > 0
    assert measured.mean() < 0.1                  # most pixels hold no point
    assert np.isfinite(values[measured]).all()
    # the simulated scan saw all of the wall: every pixel gets a value
    assert np.isfinite(values).mean() > 0.99
    assert int(counts.sum()) == jobs["one"].stages()["raster"][f"points_mapped_{method}"]


@pytest.mark.parametrize("method", ["nominal", "robust"])
def test_bands_fill_as_the_whole_map(jobs, method):
    values, counts = level0(jobs["one"], method)
    n_theta = values.shape[1]
    h = fill_halo()
    cols = np.arange(-h, n_theta + h) % n_theta
    raw = np.where(counts > 0, values, np.float32(np.nan)).astype(np.float32)
    whole = fill_nearest(raw[:, cols], counts[:, cols], halo=h)
    np.testing.assert_array_equal(values, whole)
    # the pyramid is made from the filled level 0
    l1 = np.asarray(jobs["one"].root[f"maps/{method}/1/difference"][:16, :16])
    blocks = values[:32, :32].astype(np.float64).reshape(16, 2, 16, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(l1, blocks, rtol=1e-6)


@pytest.mark.slow
def test_the_same_map_on_one_and_two_workers(job, tmp_path):
    cfg, a = job
    b = run_on(Runner(None, workers=2), cfg, str(tmp_path / "two.zarr"))
    for method in ("nominal", "robust"):
        for lv in maps.map_levels(a, method):
            np.testing.assert_array_equal(maps.difference_array(a, method, lv.level)[:],
                                          maps.difference_array(b, method, lv.level)[:])
        np.testing.assert_array_equal(level0(a, method)[1], level0(b, method)[1])


def test_evaluate_scores_the_measured_pixels_alone_when_asked(jobs):
    from pathlib import Path

    from furnace_wall.pipeline.evaluate import evaluate_method, load_truth

    store = jobs["one"]
    truth = load_truth(str(Path(store.url).parent / "truth.json"))
    values, counts = level0(store, "robust")
    filled = evaluate_method(store, "robust", truth)
    measured = evaluate_method(store, "robust", truth, measured_only=True)
    assert filled["observed_pixels"] == int(np.isfinite(values).sum())
    assert measured["observed_pixels"] == int((counts > 0).sum())
    assert measured["observed_pixels"] < 0.1 * filled["observed_pixels"]

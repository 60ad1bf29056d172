"""The ingest stage's slicing: tiles sliced by the ingest tasks (with their halo columns parsed
from the PTX) give the same sections as tiles sliced from ``points/`` by the sections stage."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.storage.store import FurnaceStore


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("ingest")
    files = write_simulation(out, preset="paper-small", seed=5, points=30_000)
    cfg = load_job(str(files.job), env={})
    # chunks of 23 columns of a 173-column grid: every tile but the last has halo columns
    return cfg.replace(ingest=cfg.ingest.__class__(chunk_points=23 * 173))


def sections(url: str) -> tuple[np.ndarray, ...]:
    store = FurnaceStore.open(url)
    lay = store.sections.layout()
    return (*store.sections.read(0, lay.n_points), lay.offsets)


def ingested_with_staged_tiles(cfg, runner) -> FurnaceStore:
    """A store whose ingest stage finished, slicing as it parsed (the staged tiles kept), as a
    run stopped right after ingest leaves it."""
    from furnace_wall.pipeline.job import open_or_create
    from furnace_wall.pipeline.stages import ingest as ingest_stage

    store, _ = open_or_create(cfg, force=False)
    slicing = ingest_stage.Slicing(cfg.sections.interval_m, cfg.sections.jump_factor)
    _plans, results = ingest_stage.run_ingest(cfg, store, runner, slicing=slicing)
    store.mark_complete("ingest", {"points": sum(r.points for r in results)})
    store.ledger.clear("ingest")
    return store


def assert_same_sections(a_url: str, b_url: str) -> None:
    for a, b in zip(sections(a_url), sections(b_url), strict=True):
        assert a.tobytes() == b.tobytes()


def test_sliced_while_ingesting_equals_sliced_from_the_store(job, tmp_path):
    fused = dataclasses.replace(job, store=str(tmp_path / "fused.zarr"))
    apart = dataclasses.replace(job, store=str(tmp_path / "apart.zarr"))
    with Runner("sync") as runner:
        run_job(fused, runner, until="sections")
        run_job(apart, runner, until="ingest")
        store = FurnaceStore.open(apart.store)
        columns, _rows, chunk = store.points.shape(0)
        assert columns > 3 * chunk   # several tiles, so the halo matters
        assert store.staging.meta("sections/s0-t0") is None  # nothing staged without slicing
        summary = run_job(apart, runner, until="sections")
    assert summary.skipped == ["ingest"]
    assert_same_sections(fused.store, apart.store)
    assert not (tmp_path / "fused.zarr" / "_staging").exists()


def test_a_lost_staged_tile_is_sliced_again(job, tmp_path):
    """A store whose ingest finished but lost one staged tile (say, a scratch clean-up): the
    sections stage slices that tile from ``points/`` and the sections are the same."""
    ref = dataclasses.replace(job, store=str(tmp_path / "ref.zarr"))
    cfg = dataclasses.replace(job, store=str(tmp_path / "lost.zarr"))
    with Runner("sync") as runner:
        run_job(ref, runner, until="sections")
        store = ingested_with_staged_tiles(cfg, runner)
        assert store.staging.meta("sections/s0-t2") is not None
        shutil.rmtree(tmp_path / "lost.zarr" / "_staging" / "sections" / "s0-t2")
        summary = run_job(cfg, runner, until="sections")
    assert summary.skipped == ["ingest"]
    assert_same_sections(ref.store, cfg.store)


def test_tiles_staged_by_an_older_run_are_read_as_offsets(job, tmp_path):
    """A piece staged as float64 world metres (the previous staging, left by an interrupted
    run) gives the same sections bit for bit; one staged from another origin is converted."""
    from furnace_wall.pipeline.stages.staging import _staged_offsets, sections_origin
    from furnace_wall.storage.encoding import from_stored, to_stored

    ref = dataclasses.replace(job, store=str(tmp_path / "ref.zarr"))
    cfg = dataclasses.replace(job, store=str(tmp_path / "old.zarr"))
    with Runner("sync") as runner:
        run_job(ref, runner, until="sections")
        store = ingested_with_staged_tiles(cfg, runner)
        origin = sections_origin(store)
        meta = store.staging.meta("sections/s0-t1")
        off = store.staging.read("sections/s0-t1", ["xyz"], 0, int(np.sum(meta["counts"])))["xyz"]
        assert off.dtype == np.float32 and meta["attrs"]["origin"] == list(origin)
        attrs = {k: v for k, v in meta["attrs"].items() if k != "origin"}
        store.staging.write("sections/s0-t1", {"xyz": from_stored(off, origin)}, meta["counts"],
                            attrs=attrs)
        summary = run_job(cfg, runner, until="sections")
    assert summary.skipped == ["ingest"]
    assert_same_sections(ref.store, cfg.store)
    other = (origin[0] + 3.0, origin[1] - 2.0, origin[2] + 0.5)
    moved = to_stored(from_stored(off, origin), other)
    back = _staged_offsets(moved, list(other), origin)
    assert back.dtype == np.float32
    assert np.abs(back.astype(np.float64) - off).max() <= 2e-6
    assert _staged_offsets(off, list(origin), origin) is off

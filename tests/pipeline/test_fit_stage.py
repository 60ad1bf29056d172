"""The fit stage: every method fitted to the one deterministic sample of section points."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.pipeline.stages import fit as fit_stage
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import segments_from_dicts
from furnace_wall.tasks.surfaces import surface_class

METHODS = ("nominal", "strips", "bspline", "robust")


@pytest.fixture(scope="module")
def paper_job(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    return write_simulation(out, preset="paper-small", seed=5, points=60_000)


def fit_only(paper_job, tmp_path, scheduler: str) -> FurnaceStore:
    cfg = load_job(str(paper_job.job), env={})
    cfg = dataclasses.replace(cfg, store=str(tmp_path / f"{scheduler}.zarr"), methods=METHODS)
    with Runner(scheduler) as runner:
        run_job(cfg, runner, until="fit")
    return FurnaceStore.open(cfg.store)


def surface_params(paper_job):
    return load_job(str(paper_job.job), env={}).surfaces


def references(store: FurnaceStore) -> dict[str, str]:
    return {m: json.dumps(store.read_reference(m), sort_keys=True) for m in METHODS}


def alone_on_the_sample(store: FurnaceStore, stride: int, params) -> dict[str, str]:
    """Each method fitted by itself, in this thread, to every ``stride``-th section point."""
    lay = store.sections.layout()
    xyz, _plane, _scan = store.sections.read(0, lay.n_points)
    theta, z, r = AxisFrame.from_dict(store.attrs["axis"]).to_cylindrical(xyz[::stride])
    segs = segments_from_dicts(store.attrs["segments"])
    return {m: json.dumps(surface_class(m).fit(theta, z, r, segs,
                                               **fit_stage.method_params(m, params)).to_params(),
                          sort_keys=True)
            for m in METHODS}


def test_threaded_fits_are_the_methods_fitted_alone(paper_job, tmp_path):
    """Two fits at a time on the client give exactly what each method gives alone, on any
    scheduler (so the map does not depend on the worker count)."""
    sync = fit_only(paper_job, tmp_path, "sync")
    threads = fit_only(paper_job, tmp_path, "threads")
    got = references(sync)
    assert got == references(threads)
    assert sync.stages()["fit"]["fit_sample_points"] == sync.sections.layout().n_points
    assert got == alone_on_the_sample(sync, 1, surface_params(paper_job))


def test_large_jobs_fit_a_strided_sample(paper_job, tmp_path, monkeypatch):
    """Past ``SAMPLE_POINTS`` the fits see every k-th section point by global index (the
    groups' strides line up across their borders), the same sample on any scheduler."""
    n = fit_only(paper_job, tmp_path / "full", "sync").sections.layout().n_points
    cap = n // 3 + 17
    monkeypatch.setattr(fit_stage, "SAMPLE_POINTS", cap)
    stride = math.ceil(n / cap)
    assert stride > 1
    store = fit_only(paper_job, tmp_path, "sync")
    assert store.stages()["fit"]["fit_sample_points"] == len(range(0, n, stride))
    assert references(store) == alone_on_the_sample(store, stride, surface_params(paper_job))
    assert references(store) == references(fit_only(paper_job, tmp_path, "threads"))
    # and it is not the full sample's fit
    assert references(store)["robust"] != alone_on_the_sample(store, 1, surface_params(paper_job))[
        "robust"]


def test_the_workers_circle_tasks_do_not_import_the_profile_fits():
    # a worker imports this module for circles_task; scipy.optimize (the driver's profile
    # segmentation) cost each worker ~0.4 s of a cold run
    import subprocess
    import sys

    code = ("import sys, furnace_wall.pipeline.stages.fit; "
            "sys.exit(int('scipy.optimize' in sys.modules or 'furnace_wall.tasks.segments' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


@pytest.mark.parametrize("scheduler", ["sync", "threads"])
def test_circles_from_the_staged_tiles_are_those_from_the_sections_arrays(paper_job, tmp_path,
                                                                          scheduler):
    """A fresh run fits the circles from the sections stage's staged tiles while that stage
    writes ``sections/``; a resumed fit stage reads ``sections/``: the same axis, circles,
    segments and references, bit for bit."""
    store = fit_only(paper_job, tmp_path, scheduler)
    # the writes finished, and then the scratch went
    assert store.is_complete("sections")
    assert not (Path(store.url) / "_staging" / "sections").exists()
    fresh = {k: json.dumps(store.attrs[k], sort_keys=True) for k in ("axis", "segments",
                                                                    "circles")}
    refs = references(store)
    cfg = dataclasses.replace(load_job(str(paper_job.job), env={}), store=store.url,
                              methods=METHODS)
    with Runner(scheduler) as runner:
        fit_stage.run_fit(cfg, FurnaceStore.open(store.url, mode="r+"), runner)
    again = store.reopen()
    assert {k: json.dumps(again.attrs[k], sort_keys=True) for k in fresh} == fresh
    assert references(again) == refs


def test_warm_up_loads_every_kernel_the_driver_fits_with(tmp_path):
    """In a fresh process, the warm-up leaves compiled (loaded) the kernels of the map frame,
    the segmentation's tangent fits and every method's fit, and imported the segmentation:
    what the stage's driver part would otherwise load after the circle fits."""
    import subprocess
    import sys

    code = """
import json, sys
from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.stages import fit
assert "furnace_wall.tasks.segments" not in sys.modules
assert "furnace_wall.tasks.segment_fits" not in sys.modules
cfg = JobConfig(scans=(), store="unused", methods=("nominal", "strips", "bspline", "robust"))
fit.warm_up(cfg)
import furnace_wall.tasks.frame, furnace_wall.tasks.segment_breaks, furnace_wall.tasks.segment_fits
import furnace_wall.tasks.surfaces.nominal, furnace_wall.tasks.surfaces.robust
kernels = [furnace_wall.tasks.frame.axis_components, furnace_wall.tasks.frame.polar_in_place,
           furnace_wall.tasks.segment_fits._line_kernel, furnace_wall.tasks.segment_fits._tube_kernel,
           furnace_wall.tasks.segment_breaks._window_medians,
           furnace_wall.tasks.surfaces.nominal._lm_fit, furnace_wall.tasks.surfaces.robust._robust_pass]
print(json.dumps({k.py_func.__qualname__: len(k.signatures) for k in kernels}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], check=False)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert all(n >= 1 for n in loaded.values()), loaded

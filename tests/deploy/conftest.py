"""Fixtures of the deploy recipes' tests: small simulated furnaces, their maps from a local run (the
oracle every recipe's batch is held to, bit for bit), and a real one-node Slurm cluster."""

from __future__ import annotations

import importlib.util
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import zarr

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from tests.deploy import slurm_node

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
#: three furnaces of a batch: small (30 k points, one scan) and cut into 5 ingest tasks each, so
#: that a batch has tasks in flight on every worker for a while
SEEDS = (1, 2, 3)
POINTS = 30_000
CHUNK_POINTS = 6_000


def load_recipe(relpath: str, name: str) -> ModuleType:
    """A recipe script of deploy/ imported as a module (they are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, DEPLOY / relpath)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@dataclass(frozen=True)
class Furnace:
    name: str
    scans: tuple[Path, ...]
    folder: Path
    seed: int

    def job_text(self, store: str) -> str:
        """A job file of this furnace writing to ``store``, scans by absolute path."""
        scans = ", ".join(f'"{p}"' for p in self.scans)
        return (f'[job]\nname = "{self.name}"\nscans = [{scans}]\nstore = "{store}"\n'
                f'methods = ["nominal"]\nseed = {self.seed}\n\n[ingest]\nchunk_points = {CHUNK_POINTS}\n')


def write_manifest(folder: Path, furnaces: list[Furnace], *, concurrency: int | None = None) -> Path:
    """A manifest and one job file per furnace under ``folder``, stores in ``folder/stores``."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["[batch]", f'summary = "{folder / "summary.json"}"']
    if concurrency:
        lines.append(f"concurrency = {concurrency}")
    for f in furnaces:
        job = folder / f"{f.name}.toml"
        job.write_text(f.job_text(str(folder / "stores" / f"{f.name}.zarr")))
        lines += ["", "[[furnace]]", f'name = "{f.name}"', f'job = "{job.name}"']
    path = folder / "manifest.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def store_maps(url: str) -> dict[str, np.ndarray]:
    """Every array under ``maps/`` of a store (all methods, levels, coordinates), by path."""
    root = zarr.open_group(url, mode="r")
    out: dict[str, np.ndarray] = {}

    def walk(group: zarr.Group, prefix: str) -> None:
        for name, node in group.members():
            if isinstance(node, zarr.Group):
                walk(node, f"{prefix}/{name}")
            else:
                out[f"{prefix}/{name}"] = np.asarray(node[...])

    walk(root["maps"], "maps")
    return out


def assert_same_maps(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    """Bit for bit: the same arrays, dtypes and bytes (NaN where NaN)."""
    assert sorted(got) == sorted(want)
    for key in want:
        assert got[key].dtype == want[key].dtype, key
        assert got[key].shape == want[key].shape, key
        assert got[key].tobytes() == want[key].tobytes(), f"{key} differs from the local run"


def stages_of(store: Path) -> dict:
    """The completed stages a store's root attributes list ({} before the store exists)."""
    try:
        return json.loads((store / "zarr.json").read_text())["attributes"].get("stages", {})
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return {}


@pytest.fixture(scope="session")
def furnaces(tmp_path_factory) -> list[Furnace]:
    out = tmp_path_factory.mktemp("furnaces")
    found = []
    for seed in SEEDS:
        files = write_simulation(out / f"bf{seed}", preset="paper-small", seed=seed, points=POINTS)
        found.append(Furnace(f"bf{seed}", tuple(Path(p) for p in files.scans), out / f"bf{seed}", seed))
    return found


@pytest.fixture(scope="session")
def local_maps(furnaces, tmp_path_factory) -> dict[str, dict[str, np.ndarray]]:
    """Each furnace run alone with Dask's synchronous scheduler: the oracle of every batch."""
    out = tmp_path_factory.mktemp("local")
    maps = {}
    for f in furnaces:
        job = out / f"{f.name}.toml"
        job.write_text(f.job_text(str(out / f"{f.name}.zarr")))
        cfg = load_job(str(job), env={})
        with Runner("sync") as runner:
            run_job(cfg, runner)
        maps[f.name] = store_maps(cfg.store)
        assert np.isfinite(maps[f.name]["maps/nominal/0/difference"]).sum() > 0.5 * POINTS
    return maps


@pytest.fixture(scope="session")
def slurm(tmp_path_factory) -> Iterator[slurm_node.SlurmNode]:
    """A one-node Slurm cluster (2 CPUs) on loopback for the session; its jobs' environment
    (``SLURM_CONF``) is set for the commands the tests start."""
    why = slurm_node.unavailable()
    if why:
        pytest.skip(why)
    node = slurm_node.start(tmp_path_factory.mktemp("slurm"))
    try:
        yield node
    finally:
        node.stop()


@pytest.fixture
def slurm_env(slurm) -> dict[str, str]:
    """The environment of a Slurm client command (and so of the worker jobs it submits)."""
    return {**os.environ, **slurm.env, "FURNACE_NO_PROGRESS": "1"}

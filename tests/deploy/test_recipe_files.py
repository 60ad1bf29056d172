"""Every file the recipes name exists in the repository, and every write of the compose batch
goes to a volume its services mount writable."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path, PurePosixPath

import yaml

from tests.deploy.conftest import DEPLOY, REPO

COMPOSE = DEPLOY / "docker" / "compose.yaml"


def test_dockerfile_copies_files_that_exist():
    text = (DEPLOY / "docker" / "Dockerfile").read_text()
    sources = [s for line in re.findall(r"^COPY (.+)$", text, re.M) for s in shlex.split(line)[:-1]]
    assert "deploy/constraints.txt" in sources
    for s in sources:
        assert (REPO / s).exists(), f"the Dockerfile copies {s}, which is not in the repository"
    assert re.search(r"pip install .*-c deploy/constraints\.txt", text), "the image installs unpinned"
    assert re.search(r"^HEALTHCHECK .*/healthz", text.replace("\\\n", " "), re.M)


def test_constraints_pin_every_dependency_exactly():
    lines = [ln for ln in (DEPLOY / "constraints.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert lines and all(re.fullmatch(r"[A-Za-z0-9._-]+==[A-Za-z0-9.+!_-]+", ln) for ln in lines), lines
    names = {ln.split("==")[0] for ln in lines}
    for needed in ("dask", "distributed", "numba", "zarr", "fastapi", "dask-jobqueue"):
        assert needed in names
    assert "-c deploy/constraints.txt" in (REPO / ".ci" / "run").read_text()


class Mounts:
    """A compose service's container paths and where they come from."""

    def __init__(self, svc: dict) -> None:
        self.items = []
        for v in svc.get("volumes", []):
            parts = v.split(":")
            self.items.append((parts[0], PurePosixPath(parts[1]), len(parts) > 2 and "ro" in parts[2]))

    def find(self, path: str) -> tuple[str, PurePosixPath, bool] | None:
        p = PurePosixPath(path)
        hits = [m for m in self.items if p == m[1] or m[1] in p.parents]
        return max(hits, key=lambda m: len(m[1].parts), default=None)

    def local(self, path: str) -> Path:
        """The file on this repository behind a container path of a bind mount."""
        src, target, _ = self.find(path)
        assert src.startswith("."), f"{path} is on the named volume {src}, not in the repository"
        return (COMPOSE.parent / src / PurePosixPath(path).relative_to(target)).resolve()


def test_compose_names_files_that_exist_and_writes_only_to_writable_volumes():
    compose = yaml.safe_load(COMPOSE.read_text())
    build = compose["x-image"]["build"]
    assert (COMPOSE.parent / build["context"] / build["dockerfile"]).is_file()
    services = compose["services"]
    cli, worker, tiles = services["cli"], services["worker"], services["tiles"]
    cm, wm, tm = Mounts(cli), Mounts(worker), Mounts(tiles)
    manifest_path = cli["command"][1]
    assert cm.find(manifest_path)[2], "the job files should be mounted read-only"
    manifest_file = cm.local(manifest_path)
    assert manifest_file.is_file()
    manifest = tomllib.loads(manifest_file.read_text())
    summary = manifest["batch"]["summary"]
    # the summary: the driver writes it, to a writable volume
    sm = cm.find(summary)
    assert sm is not None and not sm[2], f"the summary {summary} is not on a writable volume of the driver"
    stores = []
    for f in manifest["furnace"]:
        job_file = cm.local(str(PurePosixPath(manifest_path).parent / f["job"]))
        assert job_file.is_file(), f"the manifest names {f['job']}, which is not in deploy/docker/jobs"
        store = tomllib.loads(job_file.read_text())["job"]["store"]
        stores.append(store)
        for who, mounts in (("the driver", cm), ("the workers", wm)):
            m = mounts.find(store)
            assert m is not None and not m[2], f"{store} is not on a writable volume of {who}"
            assert m[0] == sm[0], "the stores and the summary should share the stores volume"
    # the tile server reads the stores from the same volume
    for arg in tiles["command"][1:]:
        if arg.startswith("/"):
            assert arg in stores and tm.find(arg)[0] == sm[0]


def test_slurm_recipe_names_files_that_exist():
    sbatch = (DEPLOY / "slurm" / "furnace.sbatch").read_text()
    for path in re.findall(r"deploy/[\w/.-]+", sbatch):
        assert (REPO / path).exists(), path
    assert (DEPLOY / "dask" / "furnace.yaml").is_file()


def test_docs_name_files_that_exist():
    for doc in DEPLOY.rglob("*.md"):
        for path in re.findall(r"(?<![\w/])deploy/[\w/.-]*\w", doc.read_text()):
            assert (REPO / path).exists(), f"{doc.relative_to(REPO)} names {path}"

"""The deploy recipes parse, agree on one image, and call real `furnace` commands and options."""

from __future__ import annotations

import ast
import re
import shlex
from pathlib import Path

import pytest
import typer
import yaml

from furnace_wall.pipeline.cli import app

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
COMMAND = typer.main.get_command(app)


def check_furnace_args(args: list[str]) -> None:
    """args after `furnace`: a subcommand and options that it (or the group) accepts."""
    assert args, "no subcommand"
    assert hasattr(COMMAND, "commands")
    sub = COMMAND.commands.get(args[0])
    assert sub is not None, f"furnace has no subcommand {args[0]!r}"
    known = {opt for p in sub.params for opt in getattr(p, "opts", [])}
    for a in args[1:]:
        if a.startswith("--"):
            assert a.split("=")[0] in known, f"furnace {args[0]} has no option {a}"


def images(obj) -> list[str]:
    found = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == "image" and isinstance(v, str):
                found.append(v)
            else:
                found += images(v)
    elif isinstance(obj, list):
        for v in obj:
            found += images(v)
    return found


def dockerfile_image_tag() -> str:
    text = (DEPLOY / "docker" / "Dockerfile").read_text()
    assert re.search(r"^FROM python:\d+\.\d+\.\d+-slim-\w+$", text, re.M), "base image not pinned"
    assert re.search(r"^USER (?!root)\w+", text, re.M), "image must not run as root"
    assert 'ENTRYPOINT ["furnace"]' in text
    return "furnace-wall:0.1.0"


def test_compose_parses_and_calls_real_commands():
    compose = yaml.safe_load((DEPLOY / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"scheduler", "worker", "tiles", "objects"} <= set(services)
    ours = [s for name, s in services.items() if name != "objects"]
    assert {s["image"] for s in ours} == {dockerfile_image_tag()}
    assert services["worker"]["deploy"]["replicas"] == 2
    for name, svc in services.items():
        if name == "objects" or "entrypoint" in svc:
            continue
        check_furnace_args(svc["command"])


@pytest.mark.parametrize("name", ["daskcluster.yaml", "daskjob.yaml"])
def test_kubernetes_manifests(name):
    doc = yaml.safe_load((DEPLOY / "kubernetes" / name).read_text())
    assert doc["apiVersion"] == "kubernetes.dask.org/v1"
    assert doc["kind"] in ("DaskCluster", "DaskJob")
    assert set(images(doc)) == {dockerfile_image_tag()}
    if doc["kind"] == "DaskJob":
        (job,) = doc["spec"]["job"]["spec"]["containers"]
        check_furnace_args(job["args"])


def test_slurm_recipe_calls_furnace_batch_with_real_options():
    source = (DEPLOY / "slurm" / "furnace_batch.py").read_text()
    tree = ast.parse(source)
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.List)
             and n.elts and isinstance(n.elts[0], ast.Constant) and n.elts[0].value == "furnace"]
    assert calls, "no furnace command line"
    args = [e.value if isinstance(e, ast.Constant) else "VALUE" for e in calls[0].elts[1:]]
    check_furnace_args(args)
    assert "--lifetime-stagger" in source and ".adapt(" in source and "SLURMCluster" in source
    sbatch = (DEPLOY / "slurm" / "furnace.sbatch").read_text()
    assert sbatch.startswith("#!/bin/bash") and "#SBATCH" in sbatch
    shlex.split(sbatch.splitlines()[-1])


def test_check_catches_a_wrong_option():
    with pytest.raises(AssertionError):
        check_furnace_args(["batch", "m.toml", "--no-such-option"])
    with pytest.raises(AssertionError):
        check_furnace_args(["frobnicate"])


def test_deployed_workers_get_the_local_clusters_malloc_thresholds():
    from furnace_wall.pipeline.tuning import WORKER_MALLOC

    cfg = yaml.safe_load((DEPLOY / "dask" / "furnace.yaml").read_text())
    env = cfg["distributed"]["nanny"]["pre-spawn-environ"]
    assert {k: str(v) for k, v in env.items()} == WORKER_MALLOC
    assert "COPY deploy/dask/furnace.yaml /etc/dask/" in (DEPLOY / "docker" / "Dockerfile").read_text()
    assert "DASK_CONFIG" in (DEPLOY / "slurm" / "furnace_batch.py").read_text()

"""deploy/docker/compose.yaml run as written: each service's entrypoint, command, environment and
volumes as local processes (tests/deploy/compose_pod.py), moto's S3 server in place of MinIO. The
batch driver runs the compose manifest to a written summary, the maps equal a local run's, and
the tile server serves them from the stores volume."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import sys
import time
from pathlib import Path

import pytest
import yaml

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from tests.deploy import compose_pod
from tests.deploy.conftest import DEPLOY, assert_same_maps, store_maps

COMPOSE = DEPLOY / "docker" / "compose.yaml"
DOCKERFILE = DEPLOY / "docker" / "Dockerfile"
PY = sys.executable
TILE = "/furnaces/bf2/nominal/tiles/0/0/0.png"
#: a whole furnace through five services: a minute, several on a loaded machine
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def image_env() -> dict[str, str]:
    """The Dockerfile's ENV, less paths inside the image (its numba cache folder)."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    env = {}
    for line in text.splitlines():
        if line.startswith("ENV "):
            for item in shlex.split(line[4:]):
                k, _, v = item.partition("=")
                env[k] = v
    return {k: v for k, v in env.items() if not v.startswith("/")}


def image_entrypoint() -> list[str]:
    m = re.search(r"^ENTRYPOINT (\[.*\])$", DOCKERFILE.read_text(), re.M)
    assert m
    return json.loads(m.group(1))


def local_argv(svc: dict) -> list[str]:
    """The service's entrypoint and command, with the image's programs run from this Python."""
    argv = list(svc.get("entrypoint") or image_entrypoint()) + list(svc.get("command") or [])
    programs = {"furnace": [PY, "-m", "furnace_wall.pipeline.cli"], "dask": [PY, "-m", "dask"]}
    assert argv[0] in programs, f"the image has no program {argv[0]!r}"
    return programs[argv[0]] + argv[1:]


def service_env(svc: dict) -> dict[str, str]:
    env = {**os.environ, **image_env(), "FURNACE_NO_PROGRESS": "1"}
    extra = svc.get("environment") or {}
    if isinstance(extra, list):
        extra = dict(e.split("=", 1) for e in extra)
    env.update({k: str(v) for k, v in extra.items()})
    return env


def pod_python(pod, code: str, env: dict, timeout_s: float = 120) -> str:
    """Python code run inside the pod (its network and host names), with the host's files."""
    res = pod.run([PY, "-c", code], env, [], timeout_s, private_tmp=False)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


WAIT_HTTP = """
import sys, time, urllib.request
url = sys.argv[1] if len(sys.argv) > 1 else {url!r}
deadline = time.monotonic() + {timeout}
while True:
    try:
        urllib.request.urlopen(url, timeout=5).read()
        break
    except Exception as exc:
        if time.monotonic() > deadline:
            raise SystemExit(f"{{url}}: {{exc}}")
        time.sleep(0.3)
"""


@pytest.fixture(scope="module")
def compose_run(tmp_path_factory):
    """Everything of the compose recipe, once: the stores volume, the served tile, the logs."""
    why = compose_pod.unavailable()
    if why:
        pytest.skip(why)
    pytest.importorskip("moto.server")
    pytest.importorskip("s3fs")
    tmp = tmp_path_factory.mktemp("compose")
    compose = yaml.safe_load(COMPOSE.read_text())
    services = compose["services"]
    named = tmp / "volumes"

    def mounts(svc: dict) -> list[compose_pod.Mount]:
        return [compose_pod.parse_volume(v, COMPOSE.parent, named) for v in svc.get("volumes", [])]

    # the furnace of the compose job, simulated, and its map from a local run of the same job
    job_file = DEPLOY / "docker" / "jobs" / "bf2" / "job.toml"
    sim = write_simulation(tmp / "sim", preset="furnace", seed=5, scale=0.2, points=40_000)
    cfg = load_job(str(job_file), env={})
    assert [Path(s).name for s in cfg.scans] == [p.name for p in sim.scans], "job and scans disagree"
    ref = dataclasses.replace(cfg, scans=tuple(str(p) for p in sim.scans), store=str(tmp / "ref" / "bf2.zarr"))
    with Runner("sync") as runner:
        run_job(ref, runner)

    jobs_dir = COMPOSE.parent / "jobs"
    jobs_before = sorted((str(p), p.stat().st_mtime_ns) for p in jobs_dir.rglob("*"))
    pod = compose_pod.Pod(tmp / "pod", tuple(services)).start()
    out: dict = {"tmp": tmp, "named": named, "ref": ref.store, "pod": pod}
    try:
        objects = services["objects"]
        port = int(objects["ports"][0].split(":")[-1])
        pod.spawn("objects", [PY, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                  service_env({}), [])
        cli = services["cli"]
        cli_env = service_env(cli)
        pod_python(pod, WAIT_HTTP.format(url=f"http://objects:{port}/", timeout=60), cli_env)
        # the operator's upload of the scans to the bucket the job names
        scans = list(cfg.scans)
        bucket = scans[0].split("/")[2]
        pod_python(pod, "import s3fs, sys\nfs = s3fs.S3FileSystem()\n"
                   f"fs.mkdir({bucket!r})\n"
                   + "".join(f"fs.put({str(p)!r}, {s!r})\n" for p, s in zip(sim.scans, scans, strict=True)),
                   cli_env)
        pod.spawn("scheduler", local_argv(services["scheduler"]), service_env(services["scheduler"]),
                  mounts(services["scheduler"]))
        worker = services["worker"]
        for i in range(worker.get("deploy", {}).get("replicas", 1)):
            pod.spawn(f"worker-{i + 1}", local_argv(worker), service_env(worker), mounts(worker))
        n = worker.get("deploy", {}).get("replicas", 1)
        pod_python(pod, "from distributed import Client\n"
                   f"with Client({cli_env['DASK_SCHEDULER_ADDRESS']!r}, timeout=120) as c:\n"
                   f"    c.wait_for_workers({n}, timeout=240)\n", cli_env, timeout_s=300)
        t0 = time.monotonic()
        res = pod.run(local_argv(cli), cli_env, mounts(cli), 600)
        out["batch"] = res
        out["batch_s"] = time.monotonic() - t0
        tiles = services["tiles"]
        pod.spawn("tiles", local_argv(tiles), service_env(tiles), mounts(tiles))
        tport = int(tiles["ports"][0].split(":")[-1])
        pod_python(pod, WAIT_HTTP.format(url=f"http://tiles:{tport}/furnaces", timeout=120), cli_env)
        fetched = tmp / "tile.png"
        pod_python(pod, "import urllib.request, json\n"
                   f"r = urllib.request.urlopen('http://tiles:{tport}{TILE}', timeout=30)\n"
                   f"open({str(fetched)!r}, 'wb').write(r.read())\n"
                   f"open({str(tmp / 'furnaces.json')!r}, 'wb').write("
                   f"urllib.request.urlopen('http://tiles:{tport}/furnaces', timeout=30).read())\n", cli_env)
        out["tile"] = fetched.read_bytes()
        out["furnaces"] = json.loads((tmp / "furnaces.json").read_text())
        out["tiles_svc"] = tiles
        out["jobs_after"] = sorted((str(p), p.stat().st_mtime_ns) for p in jobs_dir.rglob("*"))
        out["jobs_before"] = jobs_before
        yield out
    finally:
        pod.stop()


def test_compose_batch_writes_its_summary_to_the_stores_volume(compose_run):
    res = compose_run["batch"]
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    summary = json.loads((compose_run["named"] / "stores" / "summary.json").read_text())
    assert summary["ok"] and [r["name"] for r in summary["furnaces"]] == ["bf2"]
    assert summary["furnaces"][0]["store"] == "/srv/stores/bf2.zarr"
    # the read-only job files are as they were: nothing was written beside them
    assert compose_run["jobs_after"] == compose_run["jobs_before"]


def test_compose_maps_equal_a_local_run(compose_run):
    assert compose_run["batch"].returncode == 0
    got = store_maps(str(compose_run["named"] / "stores" / "bf2.zarr"))
    assert_same_maps(got, store_maps(compose_run["ref"]))


def test_compose_tile_server_serves_the_stores(compose_run):
    import asyncio

    import httpx

    from furnace_wall.pipeline.server import create_app

    assert [f["id"] for f in compose_run["furnaces"]["furnaces"]] == ["bf2"]
    async def local_tile() -> httpx.Response:
        transport = httpx.ASGITransport(app=create_app([compose_run["ref"]]))
        async with httpx.AsyncClient(transport=transport, base_url="http://local") as client:
            return await client.get(TILE)

    want = asyncio.run(local_tile())
    assert want.status_code == 200
    assert compose_run["tile"] == want.content


def test_compose_tile_server_health_check(compose_run):
    from furnace_wall.pipeline.server import create_app

    paths = {getattr(r, "path", None) for r in create_app([compose_run["ref"]]).routes}
    if "/healthz" not in paths:
        pytest.skip("the tile server has no GET /healthz yet")
    test = compose_run["tiles_svc"]["healthcheck"]["test"]
    assert test[0] == "CMD"
    argv = [PY if a == "python" else a for a in test[1:]]
    res = compose_run["pod"].run(argv, service_env({}), [], 60, private_tmp=False)
    assert res.returncode == 0, res.stderr

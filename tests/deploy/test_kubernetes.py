"""The Kubernetes manifests against the Dask operator's own CRDs and the pods' core fields.

The ``DaskCluster``/``DaskJob`` CRDs are read from the installed ``dask-kubernetes`` package (its
Helm chart's ``crds/``, never imported as code); each manifest is validated against the CRD's
``openAPIV3Schema`` with jsonschema, and, as the API server would silently prune them, fields the
schema does not know are refused too. The CRDs embed Kubernetes' PodSpec, which also checks the
tile server's Deployment. Then what the schema cannot say: the images, the user, the mounts, that
the batch writes only to writable volumes, and that the job files are mounted with their paths.
"""

from __future__ import annotations

import copy
import functools
import re
import shlex
import tomllib
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.deploy.conftest import DEPLOY
from tests.pipeline.test_deploy import check_furnace_args

K8S = DEPLOY / "kubernetes"
CRDS = "dask_kubernetes/operator/deployment/helm/dask-kubernetes-operator/crds"
IMAGE = "furnace-wall:0.1.0"


def crd_schema(kind: str) -> dict[str, Any]:
    """The openAPIV3Schema of the operator's CRD of ``kind``, as the installed package ships it."""
    try:
        dist = metadata.distribution("dask-kubernetes")
    except metadata.PackageNotFoundError:
        pytest.skip("dask-kubernetes is not installed (the test extra installs it)")
    return _load_crd(str(dist.locate_file(f"{CRDS}/{kind.lower()}.yaml")), kind)


@functools.cache
def _load_crd(path: str, kind: str) -> dict[str, Any]:
    doc = yaml.load(Path(path).read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    assert doc["kind"] == "CustomResourceDefinition" and doc["spec"]["names"]["kind"] == kind
    (version,) = [v for v in doc["spec"]["versions"] if v["name"] == "v1"]
    return _int_or_string(version["schema"]["openAPIV3Schema"])


def _int_or_string(schema: Any) -> Any:
    """OpenAPI's ``format: int-or-string`` (a port, a quantity) as JSON Schema: an integer or a string."""
    if isinstance(schema, dict):
        out = {k: _int_or_string(v) for k, v in schema.items()}
        if out.get("format") == "int-or-string" or out.get("x-kubernetes-int-or-string"):
            out.pop("type", None)
            out.pop("format", None)
            out["anyOf"] = [{"type": "integer"}, {"type": "string"}]
        return out
    if isinstance(schema, list):
        return [_int_or_string(v) for v in schema]
    return schema


def unknown_fields(doc: Any, schema: dict[str, Any], where: str = "") -> list[str]:
    """Paths of ``doc`` that ``schema`` does not declare (the API server would drop them)."""
    found = []
    if isinstance(doc, dict) and schema.get("type", "object") == "object":
        props = schema.get("properties")
        extra = schema.get("additionalProperties")
        if props is None and (extra is not None or schema.get("x-kubernetes-preserve-unknown-fields")):
            if isinstance(extra, dict):
                for k, v in doc.items():
                    found += unknown_fields(v, extra, f"{where}.{k}")
            return found
        for k, v in doc.items():
            if props is None or k not in props:
                if not schema.get("x-kubernetes-preserve-unknown-fields"):
                    found.append(f"{where}.{k}")
            else:
                found += unknown_fields(v, props[k], f"{where}.{k}")
    elif isinstance(doc, list) and "items" in schema:
        for i, v in enumerate(doc):
            found += unknown_fields(v, schema["items"], f"{where}[{i}]")
    return found


def schema_errors(doc: dict[str, Any], schema: dict[str, Any]) -> list[str]:
    import jsonschema

    validator = jsonschema.Draft7Validator(schema)
    errors = [f"{'.'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(doc)]
    # the API server itself takes every object's apiVersion, kind and metadata
    body = {k: v for k, v in doc.items() if k not in ("apiVersion", "kind", "metadata")}
    return errors + [f"{p}: not in the schema" for p in unknown_fields(body, schema)]


def manifest(name: str) -> dict[str, Any]:
    return yaml.safe_load((K8S / name).read_text())


def pod_specs(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every pod spec of a manifest, by where it is."""
    spec = doc["spec"]
    if doc["kind"] == "DaskCluster":
        return {"worker": spec["worker"]["spec"], "scheduler": spec["scheduler"]["spec"]}
    if doc["kind"] == "DaskJob":
        c = spec["cluster"]["spec"]
        return {"job": spec["job"]["spec"], "worker": c["worker"]["spec"], "scheduler": c["scheduler"]["spec"]}
    if doc["kind"] == "Deployment":
        return {"template": spec["template"]["spec"]}
    return {}


# ---------------------------------------------------------------- against the CRDs
@pytest.mark.parametrize(("name", "kind"), [("daskcluster.yaml", "DaskCluster"), ("daskjob.yaml", "DaskJob")])
def test_manifest_validates_against_the_operators_crd(name, kind):
    doc = manifest(name)
    assert doc["apiVersion"] == "kubernetes.dask.org/v1" and doc["kind"] == kind
    assert schema_errors(doc, crd_schema(kind)) == []


def test_tile_server_pod_validates_against_kubernetes_podspec():
    docs = list(yaml.safe_load_all((K8S / "tiles.yaml").read_text()))
    deployment = next(d for d in docs if d["kind"] == "Deployment")
    podspec = crd_schema("DaskCluster")["properties"]["spec"]["properties"]["worker"]["properties"]["spec"]
    assert schema_errors(deployment["spec"]["template"]["spec"], podspec) == []


@pytest.mark.parametrize("breakage", ["cpu as a number", "a misspelt field", "no containers", "a bad volume"])
def test_the_schema_check_catches_a_broken_manifest(breakage):
    doc = manifest("daskjob.yaml")
    bad = copy.deepcopy(doc)
    job = bad["spec"]["job"]["spec"]
    if breakage == "cpu as a number":
        job["containers"][0]["resources"]["limits"]["cpu"] = 1
    elif breakage == "a misspelt field":
        job["containers"][0]["volumeMount"] = job["containers"][0].pop("volumeMounts")
    elif breakage == "no containers":
        del bad["spec"]["cluster"]["spec"]["worker"]["spec"]["containers"]
    else:
        job["volumes"][0]["configMap"]["items"][0] = {"path": "manifest.toml"}  # no key
    assert schema_errors(bad, crd_schema("DaskJob"))


# ---------------------------------------------------------------- the pods' core fields
def dockerfile_user() -> int:
    text = (DEPLOY / "docker" / "Dockerfile").read_text()
    m = re.search(r"useradd --uid (\d+)", text)
    assert m and re.search(r"^USER furnace$", text, re.M)
    return int(m.group(1))


QUANTITY = {"": 1, "m": 1e-3, "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "k": 1e3, "M": 1e6, "G": 1e9}


def quantity(text: str) -> float:
    m = re.fullmatch(r"([0-9.]+)([a-zA-Z]*)", str(text))
    assert m and m.group(2) in QUANTITY, text
    return float(m.group(1)) * QUANTITY[m.group(2)]


@pytest.mark.parametrize("name", ["daskcluster.yaml", "daskjob.yaml", "tiles.yaml"])
def test_pods_core_fields(name):
    uid = dockerfile_user()
    for doc in yaml.safe_load_all((K8S / name).read_text()):
        for where, pod in pod_specs(doc).items():
            assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] == uid, where
            volumes = {v["name"]: v for v in pod.get("volumes", [])}
            for c in pod["containers"]:
                assert c["image"] == IMAGE, where
                ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
                mounts = [m["mountPath"] for m in c.get("volumeMounts", [])]
                assert len(mounts) == len(set(mounts)), where
                for m in c.get("volumeMounts", []):
                    assert m["name"] in volumes, f"{where}: mount of an undeclared volume {m['name']}"
                for probe in ("readinessProbe", "livenessProbe"):
                    if probe in c:
                        port = c[probe]["httpGet"]["port"]
                        assert port in ports or port in ports.values(), f"{where}: {probe} on no port"
                res = c.get("resources", {})
                for k, v in res.get("requests", {}).items():
                    assert quantity(v) <= quantity(res["limits"][k]), f"{where}: {k} request over limit"
                args = c.get("args") or []
                if args:  # the image's entrypoint is `furnace`
                    check_furnace_args(args)
                cmd = c.get("command") or []
                if cmd:
                    assert cmd[:2] in (["dask", "worker"], ["dask", "scheduler"]), where
                    if cmd[1] == "worker":
                        assert "--nthreads" in cmd and cmd[cmd.index("--nthreads") + 1] == "1"
                        env = {e["name"]: e.get("value") for e in c.get("env", [])}
                        assert env.get("NUMBA_NUM_THREADS") == "1"


def test_tile_server_probes_its_health_endpoint():
    docs = list(yaml.safe_load_all((K8S / "tiles.yaml").read_text()))
    deployment = next(d for d in docs if d["kind"] == "Deployment")
    (c,) = deployment["spec"]["template"]["spec"]["containers"]
    assert c["args"][0] == "serve"
    port = int(c["args"][c["args"].index("--port") + 1])
    for probe in ("readinessProbe", "livenessProbe"):
        get = c[probe]["httpGet"]
        assert get["path"] == "/healthz"
        assert {p["name"]: p["containerPort"] for p in c["ports"]}[get["port"]] == port
    service = next(d for d in docs if d["kind"] == "Service")
    assert service["spec"]["selector"] == deployment["spec"]["template"]["metadata"]["labels"]


def test_daskjob_writes_only_to_writable_volumes_and_mounts_job_files_with_their_paths():
    doc = manifest("daskjob.yaml")
    (job,) = doc["spec"]["job"]["spec"]["containers"]
    volumes = {v["name"]: v for v in doc["spec"]["job"]["spec"]["volumes"]}
    mounts = {m["mountPath"]: m for m in job["volumeMounts"]}

    def mount_of(path: str) -> dict[str, Any]:
        best = max((p for p in mounts if path.startswith(p.rstrip("/") + "/")), key=len, default=None)
        assert best is not None, f"{path} is on no volume (the container's own files)"
        return mounts[best]

    args = job["args"]
    summary = args[args.index("--summary") + 1]
    out = mount_of(summary)
    assert not out.get("readOnly") and "persistentVolumeClaim" in volumes[out["name"]], \
        "the summary must go to a volume that is writable and outlives the pod"
    manifest_path = args[1]
    jobs_mount = mount_of(manifest_path)
    assert jobs_mount.get("readOnly")
    cm = volumes[jobs_mount["name"]]["configMap"]
    items = {i["path"]: i["key"] for i in cm["items"]}
    local = K8S / "jobs"
    # the mounted manifest is deploy/kubernetes/jobs/manifest.toml, and every job it names is an
    # item at that path, so the relative paths resolve inside the pod as they do here
    rel = manifest_path[len(jobs_mount["mountPath"].rstrip("/")) + 1:]
    assert rel in items
    data = tomllib.loads((local / rel).read_text())
    assert data["batch"]["summary"] == summary
    for f in data["furnace"]:
        assert f["job"] in items, f"{f['job']} is not mounted with its path"
        store = tomllib.loads((local / f["job"]).read_text())["job"]["store"]
        assert "://" in store, "a worker pod shares no disk with the job pod: stores go to the object store"
    # each item's key is a file of deploy/kubernetes/jobs/, loaded by the README's command
    readme = (K8S / "README.md").read_text()
    create = next(line for line in readme.splitlines() if "kubectl create configmap" in line)
    sources = dict(a.split("=", 2)[1:] for a in shlex.split(create.strip()) if a.startswith("--from-file="))
    for path, key in items.items():
        assert sources.get(key) == f"deploy/kubernetes/jobs/{path}", f"{key} is not loaded from jobs/{path}"
        assert (local / path).is_file()
    assert cm["name"] == shlex.split(create.strip())[3]

"""The store check: every node a complete stage promises is there, readable and of its kind,
and the first one that is not is named, for each stage; a stage not complete promises nothing.

The stores are built node by node (no pipeline run), so each case removes or spoils exactly one
node and the expected message is known."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from furnace_wall.storage import maps
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.integrity import check_store
from furnace_wall.storage.store import FurnaceStore

METHODS = ("fixed", "spline")
LEVELS = 2


def build(tmp_path, stages=("ingest", "sections", "fit", "raster", "regions"), scans=2,
          methods=METHODS) -> FurnaceStore:
    """A store holding every node of ``stages`` (complete), for ``scans`` scans and ``methods``."""
    store = FurnaceStore.create(str(tmp_path / "s.zarr"), attrs={"job": {"methods": list(methods)}})
    root = store.root
    if "ingest" in stages:
        for k in range(scans):
            g = root.require_group(f"points/{k}")
            g.create_array("xyz", shape=(2, 2, 3), dtype="f4")
            g.create_array("intensity", shape=(2, 2), dtype="f4")
        store.mark_complete("ingest", {"scans": scans})
    if "sections" in stages:
        g = root.require_group("sections")
        for name in ("xyz", "plane", "scan", "offsets"):
            g.create_array(name, shape=(3,), dtype="f4")
        store.mark_complete("sections")
    if "fit" in stages:
        for m in methods:
            root.require_group(f"references/{m}")
        store.mark_complete("fit")
    if "raster" in stages:
        for m in methods:
            maps.create_map(store, m, maps.level_geometry(
                [(8, 16), (4, 8)][:LEVELS], z_min_m=0.0, pixel_z_m=0.1, pixel_theta_rad=0.4))
        store.mark_complete("raster")
    if "regions" in stages:
        for m in methods:
            root.require_group(f"regions/{m}")
        store.mark_complete("regions")
    return FurnaceStore.open(store.url)


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> str:
    """The complete store of build(), made once (each test spoils a copy)."""
    return build(tmp_path_factory.mktemp("template")).url


@pytest.fixture
def complete(template, tmp_path) -> FurnaceStore:
    """A copy of the complete store, to spoil."""
    shutil.copytree(template, tmp_path / "s.zarr")
    return FurnaceStore.open(str(tmp_path / "s.zarr"))


def node_dir(store: FurnaceStore, path: str):
    from pathlib import Path

    return Path(store.url) / path


def test_a_complete_store_passes(complete):
    store = complete
    check_store(store)
    check_store(store, ["spline"])
    assert store.stages().keys() == {"ingest", "sections", "fit", "raster", "regions"}


# every node each stage promises, for the store of build(): removing it is named
PROMISED = (
    [f"points/{k}" for k in range(2)]
    + [f"points/{k}/{a}" for k in range(2) for a in ("xyz", "intensity")]
    + [f"sections/{n}" for n in ("xyz", "plane", "scan", "offsets")]
    + [f"references/{m}" for m in METHODS]
    + [f"maps/{m}" for m in METHODS]
    + [f"maps/{m}/{lv}/{a}" for m in METHODS for lv in range(LEVELS)
       for a in ("difference", "z", "theta")]
    + [f"regions/{m}" for m in METHODS]
)


@pytest.mark.parametrize("path", PROMISED)
def test_a_missing_node_is_named(complete, path):
    store = complete
    shutil.rmtree(node_dir(store, path))
    store = FurnaceStore.open(store.url)
    with pytest.raises(StoreError) as info:
        check_store(store)
    msg = str(info.value)
    assert msg.startswith(f"{store.url}: ")
    assert msg == (f"{store.url}: {path} is missing (the store says its stage is complete); "
                   "run the job again with --force to rebuild it")


@pytest.mark.parametrize("path", ["points/1/xyz", "sections/offsets", "maps/spline/1/theta"])
def test_a_node_whose_metadata_is_cut_cannot_be_read(complete, path):
    store = complete
    meta = node_dir(store, path) / "zarr.json"
    meta.write_bytes(meta.read_bytes()[:20])
    store = FurnaceStore.open(store.url)
    with pytest.raises(StoreError, match=rf"^{store.url}: {path} cannot be read: ."):
        check_store(store)


@pytest.mark.parametrize(("path", "kind"), [("points/0/xyz", "array"), ("points/1", "group"),
                                            ("maps/fixed/0/z", "array"),
                                            ("references/spline", "group")])
def test_a_node_of_the_wrong_kind_is_named(complete, path, kind):
    store = complete
    shutil.rmtree(node_dir(store, path))
    parent, name = path.rsplit("/", 1)
    g = FurnaceStore.open(store.url, mode="r+").root[parent]
    if kind == "array":
        g.require_group(name)  # a group where an array belongs
    else:
        g.create_array(name, shape=(1,), dtype="f4")  # and an array where a group does
    store = FurnaceStore.open(store.url)
    with pytest.raises(StoreError) as info:
        check_store(store)
    assert str(info.value) == f"{store.url}: {path} is not a Zarr {kind}"


def test_a_map_without_its_description_is_named(complete):
    store = complete
    rw = FurnaceStore.open(store.url, mode="r+")
    attrs = dict(rw.root["maps/spline"].attrs)
    del attrs["furnace_map"]
    rw.root["maps/spline"].attrs.put(attrs)
    with pytest.raises(StoreError) as info:
        check_store(FurnaceStore.open(store.url))
    assert str(info.value) == (f"{store.url}: maps/spline has no readable map description "
                               "(attribute furnace_map)")
    check_store(FurnaceStore.open(store.url), ["fixed"])  # only the methods asked for


@pytest.mark.parametrize("bad", [{"levels": [{"level": 0}]}, {"levels": 3}, "x"])
def test_a_map_description_that_is_not_one_is_named(complete, bad):
    store = complete
    rw = FurnaceStore.open(store.url, mode="r+")
    rw.root["maps/fixed"].attrs["furnace_map"] = bad
    with pytest.raises(StoreError, match="maps/fixed has no readable map description"):
        check_store(FurnaceStore.open(store.url))


@pytest.mark.parametrize("stage", ["ingest", "sections", "fit", "raster", "regions"])
def test_a_stage_not_complete_promises_nothing(complete, stage):
    """A node missing is no error when its stage is not marked complete (a resumed run)."""
    store = complete
    victim = {"ingest": "points/1/intensity", "sections": "sections/plane",
              "fit": "references/fixed", "raster": "maps/spline/1/difference",
              "regions": "regions/spline"}[stage]
    shutil.rmtree(node_dir(store, victim))
    rw = FurnaceStore.open(store.url, mode="r+")
    stages = rw.stages()
    with pytest.raises(StoreError, match=victim):
        check_store(FurnaceStore.open(store.url))
    del stages[stage]
    rw.set_attrs(stages=stages)
    check_store(FurnaceStore.open(store.url))


def test_the_scan_count_and_the_methods_come_from_the_store(complete, tmp_path):
    # ingest says 3 scans, the store holds 2: the third is named
    store = complete
    rw = FurnaceStore.open(store.url, mode="r+")
    rw.mark_complete("ingest", {"scans": 3})
    with pytest.raises(StoreError, match="points/2 is missing"):
        check_store(FurnaceStore.open(store.url))
    # the job's methods are the default; a method it does not have is looked for when asked
    store2 = build(tmp_path / "b", methods=("fixed",))
    check_store(store2)
    with pytest.raises(StoreError, match="references/spline is missing"):
        check_store(store2, ["fixed", "spline"])
    # no job table, no methods: only the stages' own arrays are checked
    rw2 = FurnaceStore.open(store2.url, mode="r+")
    rw2.set_attrs(job="not a table")
    shutil.rmtree(node_dir(store2, "maps/fixed"))
    check_store(FurnaceStore.open(store2.url))
    with pytest.raises(StoreError, match="maps/fixed is missing"):
        check_store(FurnaceStore.open(store2.url), ["fixed"])


def test_ingest_without_a_scan_count_promises_no_scan(tmp_path):
    store = build(tmp_path, stages=("ingest",))
    rw = FurnaceStore.open(store.url, mode="r+")
    rw.mark_complete("ingest", {})
    shutil.rmtree(node_dir(store, "points/0"))
    check_store(FurnaceStore.open(store.url))


def test_stages_that_are_not_a_table_are_named(tmp_path):
    store = build(tmp_path, stages=())
    rw = FurnaceStore.open(store.url, mode="r+")
    rw.set_attrs(stages=["ingest"])
    with pytest.raises(StoreError) as info:
        check_store(FurnaceStore.open(store.url))
    assert str(info.value) == f"{store.url}: the root attribute 'stages' is not a table"


def test_the_first_missing_node_is_named(complete):
    """Of two nodes missing, the one of the earlier stage (then the earlier scan) is named."""
    store = complete
    for p in ("regions/fixed", "sections/xyz", "points/1/xyz"):
        shutil.rmtree(node_dir(store, p))
    with pytest.raises(StoreError, match="points/1/xyz is missing"):
        check_store(FurnaceStore.open(store.url))
    assert np.isnan(maps.difference_array(store, "fixed", 0)[0, 0])

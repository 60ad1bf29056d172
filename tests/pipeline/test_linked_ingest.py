"""Files read without an index pass (on a cluster, a job of many one-scan files): the same store
as the indexed read, bit for bit, and back to the index when a file holds more than one scan."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.pipeline.stages import ingest as ingest_stage
from furnace_wall.storage import ptx
from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx import index_ptx
from furnace_wall.storage.store import FurnaceStore

# a valid scan of 3 x 2 points, small enough that a file holding it after its own scan still
# looks like one scan to the probe
SMALL_SCAN = ("3\n2\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
              + "".join(f"{c}.5 {r}.25 1.0 0.5\n" for c in range(3) for r in range(2)))


# whole ingests of a simulated furnace on a local cluster
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def furnace(tmp_path_factory):
    out = tmp_path_factory.mktemp("linked")
    files = write_simulation(out, preset="furnace", seed=6, points=60_000)
    cfg = load_job(str(files.job), env={})
    assert len(cfg.scans) == 12
    return cfg.replace(ingest=cfg.ingest.__class__(chunk_points=1000))


@pytest.fixture(scope="module")
def cluster():
    with Runner(None, workers=2) as runner:
        yield runner


@pytest.fixture
def paths(monkeypatch):
    """Which ingest path each run took: 'linked', 'indexed' or 'linked, then indexed'."""
    taken: list[str] = []
    linked, indexed = ingest_stage._run_linked, ingest_stage._run_indexed

    def spy_linked(*a, **k):
        taken.append("linked")
        got = linked(*a, **k)
        if got is None:
            taken[-1] = "linked, then"
        return got

    def spy_indexed(*a, **k):
        if taken and taken[-1] == "linked, then":
            taken[-1] = "linked, then indexed"
        else:
            taken.append("indexed")
        return indexed(*a, **k)

    monkeypatch.setattr(ingest_stage, "_run_linked", spy_linked)
    monkeypatch.setattr(ingest_stage, "_run_indexed", spy_indexed)
    return taken


def assert_same_store(a_url: str, b_url: str) -> None:
    a, b = FurnaceStore.open(a_url), FurnaceStore.open(b_url)
    assert a.points.count() == b.points.count()
    for k in range(a.points.count()):
        ga, gb = a.root[f"points/{k}"], b.root[f"points/{k}"]
        assert dict(ga.attrs) == dict(gb.attrs)
        for name in ("xyz", "intensity"):
            x, y = np.asarray(ga[name][:]), np.asarray(gb[name][:])
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), (k, name)
    la, lb = a.sections.layout(), b.sections.layout()
    for x, y in zip(a.sections.read(0, la.n_points), b.sections.read(0, lb.n_points),
                    strict=True):
        assert x.tobytes() == y.tobytes()
    assert la.offsets.tobytes() == lb.offsets.tobytes()


def test_files_read_without_an_index_give_the_indexed_store(furnace, cluster, paths, tmp_path):
    linked = dataclasses.replace(furnace, store=str(tmp_path / "linked.zarr"))
    indexed = dataclasses.replace(furnace, store=str(tmp_path / "indexed.zarr"))
    before = cluster.tasks
    summary = run_job(linked, cluster, until="sections")
    with Runner("sync") as runner:
        run_job(indexed, runner, until="sections")
    assert paths == ["linked", "indexed"]
    store = FurnaceStore.open(linked.store)
    chunks = [-(-store.points.shape(k)[0] // store.points.shape(k)[2]) for k in range(12)]
    assert min(chunks) >= 3  # each file is read in several links
    # no index task: one task a chunk, then the sections stage's
    assert summary.stats["scans"] == 12
    assert cluster.tasks - before > sum(chunks)
    assert_same_store(linked.store, indexed.store)


def test_a_file_of_two_scans_sends_the_job_back_to_the_index(furnace, cluster, paths, tmp_path,
                                                             monkeypatch):
    """A second scan after a file's first, small enough for the probe to miss (past the bytes
    it reads): every task ends, then the scans are numbered again with the index (13 scans)
    and read again."""
    monkeypatch.setattr(ptx, "PROBE_BYTES", 16 << 10)
    scans = list(furnace.scans)
    two = tmp_path / "two-scans.ptx"
    two.write_bytes(Path(scans[4]).read_bytes() + SMALL_SCAN.encode())
    assert len(index_ptx(str(two), 1)) == 2
    scans[4] = str(two)
    cfg = dataclasses.replace(furnace, scans=tuple(scans))
    linked = dataclasses.replace(cfg, store=str(tmp_path / "linked.zarr"))
    indexed = dataclasses.replace(cfg, store=str(tmp_path / "indexed.zarr"))
    summary = run_job(linked, cluster, until="sections")
    with Runner("sync") as runner:
        run_job(indexed, runner, until="sections")
    assert paths == ["linked, then indexed", "indexed"]
    assert summary.stats["scans"] == 13
    assert_same_store(linked.store, indexed.store)
    assert not (Path(linked.store) / "_done").exists()


@pytest.mark.parametrize("probe_bytes", [16 << 10, 1 << 20])
def test_files_that_look_like_several_scans_are_indexed_first(furnace, cluster, paths, tmp_path,
                                                              monkeypatch, probe_bytes):
    """A file twice the size its first scan's lines make (the probe reads part of the scan), or
    one whose second scan the probe has seen (it read the whole file), is indexed first."""
    monkeypatch.setattr(ptx, "PROBE_BYTES", probe_bytes)
    scans = list(furnace.scans)
    assert os.path.getsize(scans[0]) > 4 * (16 << 10)
    two = tmp_path / "twice.ptx"
    two.write_bytes(Path(scans[0]).read_bytes() * 2)
    cfg = dataclasses.replace(furnace, scans=(str(two), *scans[1:]),
                              store=str(tmp_path / "s.zarr"))
    summary = run_job(cfg, cluster, until="ingest")
    assert paths == ["indexed"]
    assert summary.stats["scans"] == 13


@pytest.mark.parametrize("damage", ["truncated", "cut in a line", "bad token", "text after",
                                    "blank line"])
def test_bad_input_fails_as_the_indexed_read_does(furnace, cluster, paths, tmp_path, damage,
                                                  monkeypatch):
    monkeypatch.setattr(ptx, "PROBE_BYTES", 16 << 10)  # it does not see the file's end
    scans = list(furnace.scans)
    text = Path(scans[7]).read_bytes()
    lines = text.split(b"\n")
    if damage == "truncated":
        text = b"\n".join(lines[: len(lines) // 2]) + b"\n"
    elif damage == "cut in a line":  # an interrupted copy
        cut = len(b"\n".join(lines[: len(lines) // 2])) + 9
        text = text[:cut]
    elif damage == "bad token":
        i = len(lines) // 3
        lines[i] = b"1.5 x2 " + b" ".join(lines[i].split()[2:])
        text = b"\n".join(lines)
    elif damage == "blank line":  # every later line shifts by one
        blank = len(lines) // 3  # 0-based: line blank + 1
        lines.insert(blank, b"")
        text = b"\n".join(lines)
    else:
        text += b"not a header\n"
    bad = tmp_path / "bad.ptx"
    bad.write_bytes(text)
    scans[7] = str(bad)
    errors = []
    with Runner("sync") as sync:
        for name, runner in (("linked", cluster), ("indexed", sync)):
            cfg = dataclasses.replace(furnace, scans=tuple(scans),
                                      store=str(tmp_path / f"{name}.zarr"))
            with pytest.raises(PTXFormatError) as e:
                run_job(cfg, runner, until="sections")
            errors.append((e.value.path, e.value.line, e.value.message))
            assert not Path(cfg.store).exists()
    assert errors[0] == errors[1]
    assert errors[0][0] == str(bad)
    if damage == "blank line":  # where it is, not where the shifted lines end
        assert errors[0][1:] == (blank + 1, "line has 0 values, expected 4 or 7")
    # bad input is reported by the index pass, whichever read found it
    assert paths == ["linked, then indexed", "indexed"]

"""E57 input through the whole job: the simulator's scans as PTX, structured E57 and unstructured
E57 give the same store (points within float32, the same sections, maps and verdicts; from
unstructured E57 maps within 1 mm median), records in any order and spherical coordinates
ingest as the same points, and what cannot be read or gridded is refused naming the file."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.evaluate import evaluate_method, load_truth
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.pipeline.stages import ingest_e57
from furnace_wall.storage.e57 import E57Write, write_e57
from furnace_wall.storage.errors import E57FormatError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.pose import matrix_quaternion
from furnace_wall.tasks.simulate import simulate

#: libE57Format's test files, beside the repository (never copied into it)
FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "e57-libe57"
SIM = {"preset": "furnace", "seed": 2, "scale": 0.3, "points": 120_000}
METHODS = ("nominal", "robust")
CHUNK_POINTS = 2_500  # several chunks a scan: tiles with halo columns of their neighbours


def _run(out: Path, file_format: str):
    files = write_simulation(out, file_format=file_format, **SIM)
    cfg = load_job(str(files.job), env={})
    cfg = cfg.replace(ingest=cfg.ingest.__class__(chunk_points=CHUNK_POINTS), methods=METHODS)
    with Runner("sync") as runner:
        run_job(cfg, runner)
    return files, cfg


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("e57")
    return {f: _run(base / f, f) for f in ("ptx", "e57", "e57-unstructured")}


def _verdicts(store: FurnaceStore, truth_path: Path) -> dict[str, tuple[str, str]]:
    truth = load_truth(str(truth_path))
    out = {}
    for m in METHODS:
        e = evaluate_method(store, m, truth)
        out[m] = (e["verdict"], e["paper_verdict"])
    return out


def _points(store: FurnaceStore, k: int) -> np.ndarray:
    columns = store.points.shape(k)[0]
    return store.points.read_xyz(k, 0, columns)


def assert_within_float32(a: np.ndarray, b: np.ndarray, ulps: int = 0) -> None:
    """Same NaN cells, and stored offsets at most ``ulps`` float32 steps apart."""
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(a)
    step = np.spacing(np.abs(a[ok]).astype(np.float32)).astype(np.float64)
    assert np.all(np.abs(a[ok] - b[ok]) <= ulps * step + 1e-12)


@pytest.mark.slow
def test_structured_e57_gives_the_ptx_store(runs):
    (_, ptx_cfg), (e57_files, e57_cfg) = runs["ptx"], runs["e57"]
    a, b = FurnaceStore.open(ptx_cfg.store), FurnaceStore.open(e57_cfg.store)
    assert a.points.count() == b.points.count() == 12
    for k in range(a.points.count()):
        assert a.points.shape(k) == b.points.shape(k)
        assert a.points.origin(k) == b.points.origin(k)
        # the pose read back as a quaternion makes the PTX matrix again to rounding
        np.testing.assert_allclose(b.points.group(k).attrs["matrix"],
                                   a.points.group(k).attrs["matrix"], rtol=0, atol=1e-12)
        xa, oa = a.points.read_offsets(k, 0, a.points.shape(k)[0])
        xb, ob = b.points.read_offsets(k, 0, b.points.shape(k)[0])
        assert_within_float32(xa, xb, ulps=1)
        ia, ib = (np.asarray(s.points.group(k)["intensity"][:]) for s in (a, b))
        np.testing.assert_allclose(ib, ia, atol=1e-6)  # E57 keeps intensity as float32
    la, lb = a.sections.layout(), b.sections.layout()
    np.testing.assert_array_equal(la.offsets, lb.offsets)
    pa, pb = a.sections.read(0, la.n_points), b.sections.read(0, lb.n_points)
    for u, v in zip(pa, pb, strict=True):
        if u.dtype.kind == "f":
            assert_within_float32(u, v, ulps=1)
        else:
            np.testing.assert_array_equal(u, v)
    for m in METHODS:
        da = np.asarray(a.root[f"maps/{m}/0/difference"][:])
        db = np.asarray(b.root[f"maps/{m}/0/difference"][:])
        np.testing.assert_array_equal(np.isnan(da), np.isnan(db))
        np.testing.assert_allclose(db, da, rtol=0, atol=1e-6)
    truth = e57_files.truth
    assert _verdicts(a, truth) == _verdicts(b, truth)


@pytest.mark.slow
def test_unstructured_e57_is_gridded_to_the_same_maps_and_verdicts(runs):
    (_, ptx_cfg), (files, cfg) = runs["ptx"], runs["e57-unstructured"]
    a, b = FurnaceStore.open(ptx_cfg.store), FurnaceStore.open(cfg.store)
    assert b.points.count() == 12
    for k in range(12):
        # the grid is rebuilt from the directions: the structured scan's, up to where it starts
        assert b.points.shape(k)[1] <= a.points.shape(k)[1]
        pa, pb = _points(a, k), _points(b, k)
        assert np.isfinite(pb[..., 0]).sum() == np.isfinite(pa[..., 0]).sum()
    for m in METHODS:
        da = np.asarray(a.root[f"maps/{m}/0/difference"][:])
        db = np.asarray(b.root[f"maps/{m}/0/difference"][:])
        assert da.shape == db.shape
        both = np.isfinite(da) & np.isfinite(db)
        assert both.sum() >= 0.99 * np.isfinite(da).sum()
        assert np.median(np.abs(da[both] - db[both])) <= 1e-3
    assert _verdicts(a, files.truth) == _verdicts(b, files.truth)


@pytest.mark.slow
def test_spherical_records_in_any_order_beside_ptx_give_the_same_points(runs, tmp_path,
                                                                       monkeypatch):
    """A job of one PTX file and one spherical E57 scan whose records come in a random order,
    ingested keeping one chunk in memory (chunks are pushed out and read back)."""
    ptx_files, ptx_cfg = runs["ptx"]
    sim = simulate(SIM["preset"], seed=SIM["seed"], scale=SIM["scale"], points=SIM["points"])
    scans = sim.scans()
    next(scans)
    scan = next(scans)  # the job's second scan
    m = np.asarray(scan.matrix)
    path = tmp_path / "second.e57"
    write_e57(str(path), [E57Write(scan.xyz, scan.intensity, tuple(matrix_quaternion(m[:3, :3].T)),
                                   tuple(m[3, :3]))], spherical=True, shuffle_seed=5)
    cfg = dataclasses.replace(ptx_cfg, scans=(str(ptx_files.scans[0]), str(path)),
                              store=str(tmp_path / "mixed.zarr"))
    monkeypatch.setattr(ingest_e57, "OPEN_CHUNKS", 1)
    with Runner("sync") as runner:
        run_job(cfg, runner, until="sections")
    a, b = FurnaceStore.open(ptx_cfg.store), FurnaceStore.open(cfg.store)
    assert b.points.count() == 2
    for k in range(2):
        assert a.points.shape(k) == b.points.shape(k)
        xa, _ = a.points.read_offsets(k, 0, a.points.shape(k)[0])
        xb, _ = b.points.read_offsets(k, 0, b.points.shape(k)[0])
        # spherical to cartesian in float64 moves a point by ~1e-15 m: at most one float32 step
        assert_within_float32(xa, xb, ulps=1 if k else 0)


def test_several_stations_merged_into_one_scan_are_refused(tmp_path):
    sim = simulate("furnace", seed=1, scale=0.3, points=24_000)
    world = []
    for _, scan in zip(range(2), sim.scans(), strict=False):
        pts = np.concatenate([scan.xyz.reshape(-1, 3), np.ones((scan.xyz[..., 0].size, 1))], 1)
        world.append((pts @ scan.matrix)[:, :3].reshape(scan.xyz.shape))
    merged = np.concatenate(world, axis=0)
    path = tmp_path / "merged.e57"
    write_e57(str(path), [E57Write(merged, np.full(merged.shape[:2], 0.5), (1, 0, 0, 0),
                                   (0, 0, 0))], structured=False)
    with pytest.raises(E57FormatError, match="cannot be gridded") as err:
        ingest_e57.index_e57(str(path))
    assert "not one station's scan" in str(err.value) and "What works" in str(err.value)


def test_an_e57_url_is_refused_with_what_to_do(tmp_path):
    """libE57 reads local files only: a URL whose bytes fsspec can reach is refused, not
    staged."""
    import fsspec

    from furnace_wall.pipeline.stages.ingest import _index_file

    local = tmp_path / "one.e57"
    write_e57(str(local), [E57Write(np.ones((2, 2, 3)), np.ones((2, 2)), (1, 0, 0, 0),
                                    (0, 0, 0))])
    with fsspec.open("memory://scans/one.e57", "wb") as f:
        f.write(local.read_bytes())
    with pytest.raises(E57FormatError, match="local paths only") as err:
        _index_file("memory://scans/one.e57")
    assert str(err.value).startswith("memory://scans/one.e57: ")


# libE57Format's test files: none is one station's gridded scan, so each is refused, the reason
# with it (FIXTURES/README.md says what each file is)
FIXTURE_REASONS = [
    # a cube's faces sampled on a cartesian lattice, no pose: no azimuth step
    ("ColouredCubeDouble.e57", "cannot be gridded: the azimuths do not fall on lines"),
    ("ColouredCubeFloat.e57", "cannot be gridded: the azimuths do not fall on lines"),
    # 153 points converted from LAS (an airborne cloud), no pose
    ("ColourRepresentation.e57", "cannot be gridded"),
    # the Stanford bunny, merged from many range scans, no pose
    ("bunnyDouble.e57", "cannot be gridded: the azimuths do not fall on lines"),
    ("bunnyInt32.e57", "cannot be gridded: the azimuths do not fall on lines"),
    # a scan of zero records
    ("ZeroPoints.e57", "scan 1 has no points"),
    ("ZeroPointsInvalid.e57", "scan 1 has no points"),
    # libE57 reads the broken compressed-vector header as a vector of no records
    ("InvalidCVHeader.e57", "scan 1 has no points"),
    # libE57 refuses the file at open: its first page's checksum is wrong
    ("bad-crc.e57", "not a readable E57 file: checksum mismatch"),
    # a valid file with an empty data3D list
    ("empty.e57", "holds no scans"),
]


def test_every_fixture_is_listed():
    assert sorted(p.name for p in FIXTURES.glob("*.e57")) == sorted(n for n, _ in FIXTURE_REASONS)


@pytest.mark.parametrize(("name", "fragment"), FIXTURE_REASONS)
def test_libe57_fixture_is_refused_with_one_line_and_no_store(tmp_path, name, fragment):
    path = FIXTURES / name
    store = tmp_path / "out.zarr"
    res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "run", str(path),
                          "--out", str(store), "--scheduler", "sync"], capture_output=True,
                         text=True, env={**os.environ, "FURNACE_NO_PROGRESS": "1"}, timeout=300)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {path}: "), lines[0]
    assert fragment in lines[0]
    assert "Traceback" not in res.stderr
    assert not store.exists()


def test_an_unstructured_scan_grids_alike_from_spherical_or_shuffled_records(tmp_path):
    """The grid comes from the points' directions alone: record order and coordinate kind do
    not change it, and it has the scanner's columns (the simulator's full turn)."""
    sim = simulate("furnace", seed=4, scale=0.3, points=48_000)
    scan = next(sim.scans())
    m = np.asarray(scan.matrix)
    pose = (tuple(matrix_quaternion(m[:3, :3].T)), tuple(m[3, :3]))
    grids = []
    for name, kw in (("cart", {}), ("sph", {"spherical": True}), ("shuf", {"shuffle_seed": 9})):
        path = tmp_path / f"{name}.e57"
        write_e57(str(path), [E57Write(scan.xyz, scan.intensity, *pose)], structured=False, **kw)
        (h,) = ingest_e57.index_e57(str(path))
        grids.append(h.grid)
    first = grids[0]
    assert first.columns == scan.xyz.shape[0]
    assert first.rows <= scan.xyz.shape[1]
    for g in grids[1:]:
        assert (g.columns, g.rows) == (first.columns, first.rows)
        assert abs(g.azimuth_step_rad - first.azimuth_step_rad) < 1e-9
        assert abs(g.elevation0_rad - first.elevation0_rad) < 1e-6

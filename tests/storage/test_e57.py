"""E57 files: what write_e57 writes reads back through read_e57_scans and read_blocks (checked
against pye57's own reader as well), bad files and URLs are refused naming the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from furnace_wall.storage.e57 import (
    E57Write,
    is_e57,
    local_e57_path,
    read_blocks,
    read_e57_scans,
    write_e57,
)
from furnace_wall.storage.errors import E57FormatError

#: libE57Format's test files, beside the repository (never copied into it)
FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "e57-libe57"


def a_scan(cols=6, rows=5, seed=0, rgb=False):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(cols, rows, 3)) * 4
    xyz[1, 2] = np.nan
    xyz[4, 0] = np.nan
    colours = rng.integers(0, 256, size=(cols, rows, 3), dtype=np.uint8) if rgb else None
    return E57Write(xyz, rng.random((cols, rows)), (0.5, 0.5, 0.5, 0.5), (10.0, -2.5, 3.25),
                    name="north", rgb=colours)


def read_all(scan, fields, block=7):
    parts = {f: [] for f in fields}
    for b in read_blocks(scan, fields, block):
        for f in fields:
            parts[f].append(b[f].copy())
    return {f: np.concatenate(v) for f, v in parts.items()}


def test_structured_scan_reads_back_cell_for_cell(tmp_path):
    s = a_scan(rgb=True)
    path = str(tmp_path / "a.e57")
    write_e57(path, [s, a_scan(seed=1)])
    assert is_e57(path)
    scans = read_e57_scans(path)
    assert len(scans) == 2
    h = scans[0]
    assert h.structured and not h.spherical and h.has_pose and h.name == "north"
    assert h.index_bounds == (0, 5, 0, 4) and h.records == 30
    assert h.rotation == (0.5, 0.5, 0.5, 0.5) and h.translation == (10.0, -2.5, 3.25)
    assert h.intensity_limits == (0.0, 1.0) and h.has_rgb
    got = read_all(h, h.fields)
    c, r = got["columnIndex"], got["rowIndex"]
    valid = got["cartesianInvalidState"] == 0
    want = np.round(s.xyz, 6)
    assert (~valid).sum() == 2 and np.isnan(want[c[~valid], r[~valid], 0]).all()
    xyz = np.stack([got["cartesianX"], got["cartesianY"], got["cartesianZ"]], axis=1)
    np.testing.assert_array_equal(xyz[valid], want[c[valid], r[valid]])
    np.testing.assert_array_equal(got["colorRed"][valid], s.rgb[c[valid], r[valid], 0])
    # float32 intensity, as a scanner writes it
    np.testing.assert_allclose(got["intensity"][valid], s.intensity[c[valid], r[valid]],
                               atol=6e-8)


def test_pye57_reads_what_we_write(tmp_path):
    pye57 = pytest.importorskip("pye57")
    s = a_scan()
    path = str(tmp_path / "b.e57")
    write_e57(path, [s])
    raw = pye57.E57(path).read_scan_raw(0)
    ok = raw["cartesianInvalidState"] == 0
    c, r = raw["columnIndex"][ok], raw["rowIndex"][ok]
    np.testing.assert_array_equal(raw["cartesianX"][ok], np.round(s.xyz, 6)[c, r, 0])


@pytest.mark.parametrize("spherical", [False, True])
def test_unstructured_scan_has_only_its_valid_points(tmp_path, spherical):
    s = a_scan()
    path = str(tmp_path / "c.e57")
    write_e57(path, [s], structured=False, spherical=spherical, shuffle_seed=3)
    (h,) = read_e57_scans(path)
    assert not h.structured and h.spherical == spherical and h.records == 28
    got = read_all(h, h.coordinate_fields)
    a, b, c = (got[f] for f in h.coordinate_fields)
    if spherical:
        pts = np.stack([a * np.cos(c) * np.cos(b), a * np.cos(c) * np.sin(b), a * np.sin(c)], 1)
    else:
        pts = np.stack([a, b, c], 1)
    want = np.round(s.xyz, 6).reshape(-1, 3)
    want = want[~np.isnan(want[:, 0])]
    key = np.lexsort(want.T)
    got_sorted = pts[np.lexsort(np.round(pts, 6).T)]
    np.testing.assert_allclose(got_sorted, want[key], rtol=0, atol=1e-12)


@pytest.mark.parametrize(("name", "fragment"), [
    ("empty.e57", "holds no scans"),
    ("bad-crc.e57", "checksum mismatch"),
    ("ZeroPoints.e57", "scan 1 has no points"),
])
def test_bad_fixtures_are_refused_naming_the_file(name, fragment):
    path = str(FIXTURES / name)
    with pytest.raises(E57FormatError, match=fragment) as err:
        read_e57_scans(path)
    assert str(err.value).startswith(f"{path}: ")


def test_a_url_is_refused_and_a_text_file_is_no_e57(tmp_path):
    with pytest.raises(E57FormatError, match="local paths only"):
        local_e57_path("s3://bucket/scan.e57")
    assert local_e57_path("file:///data/scan.e57") == "/data/scan.e57"
    text = tmp_path / "scan.ptx"
    text.write_text("3\n2\n")
    assert not is_e57(str(text))
    assert not is_e57(str(tmp_path / "missing.e57"))

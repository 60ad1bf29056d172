"""Tests of the PNG quicklook: picture content, layout and the atomic write."""

from __future__ import annotations

import io

import fsspec
import numpy as np
import pytest
from PIL import Image

from furnace_wall.storage.quicklook import render_quicklook, write_quicklook

H, W = 120, 300  # rows (z) x columns (theta); neither divides anything in particular


def make_map() -> np.ndarray:
    d = np.zeros((H, W), dtype=np.float32)
    d[80:100, 40:70] = 0.045  # wearing, high up (z rows 80..100 of 120)
    d[10:30, 200:240] = -0.045  # scaffolding, low down
    d[50:70, 120:160] = np.nan  # not observed
    return d


def map_pixel(ql, row: int, col: int) -> tuple[int, int, int]:
    """Picture colour at the centre of map pixel (row, col), row 0 = lowest z."""
    x0, y0, x1, y1 = ql.map_box
    s = ql.scale
    x = x0 + col * s + s // 2
    y = y1 - 1 - (row * s + s // 2)
    return ql.image.getpixel((x, y))


def test_written_png_reads_back(tmp_path):
    path = tmp_path / "sub" / "map.png"
    write_quicklook(str(path), make_map(), z_min_m=0.0, z_max_m=12.0, title="test furnace")
    img = Image.open(path)
    img.load()
    assert img.format == "PNG"
    assert 400 <= img.width <= 3000
    assert 250 <= img.height <= 2000
    assert [p.name for p in tmp_path.rglob("*")] == ["sub", "map.png"]  # no temp file left
    ql = render_quicklook(make_map(), z_min_m=0.0, z_max_m=12.0, title="test furnace")
    assert np.array_equal(np.asarray(img.convert("RGB")), np.asarray(ql.image))


def test_colours_orientation_and_background():
    ql = render_quicklook(make_map(), z_min_m=0.0, z_max_m=12.0, title="t")
    r, g, b = map_pixel(ql, 90, 55)
    assert r > 200
    assert g < 80
    assert b < 60
    r, g, b = map_pixel(ql, 20, 220)
    assert b > 200
    assert r < 40
    r, g, b = map_pixel(ql, 60, 140)
    assert (r, g, b) == (255, 255, 255)  # not observed: background
    r, g, b = map_pixel(ql, 5, 5)
    assert g > 150
    assert r < 80
    assert b < 80
    # high z on top: the red patch (high rows) lies above the blue one in the picture
    img = np.asarray(ql.image).astype(int)
    x0, y0, x1, y1 = ql.map_box
    inside = img[y0:y1, x0:x1]
    red_rows = np.flatnonzero(((inside[..., 0] > 200) & (inside[..., 2] < 60)).any(axis=1))
    blue_rows = np.flatnonzero(((inside[..., 2] > 200) & (inside[..., 0] < 40)).any(axis=1))
    assert red_rows.max() < blue_rows.min()


def test_colour_bar_runs_red_to_blue_and_has_labels():
    ql = render_quicklook(make_map(), z_min_m=0.0, z_max_m=12.0)
    img = np.asarray(ql.image).astype(int)
    bx0, by0, bx1, by1 = ql.bar_box
    column = img[by0:by1, (bx0 + bx1) // 2]
    assert by1 - by0 >= 150
    top, bottom = column[0], column[-1]
    assert top[0] > 200
    assert top[2] < 60
    assert bottom[2] > 200
    assert bottom[0] < 40
    assert column[len(column) // 2][1] > 150  # green in the middle
    assert (np.diff(column[: len(column) // 2, 0]) <= 0).all()  # red fades going down
    # tick labels (dark ink) right of the bar, axis labels left of and under the map
    right = img[by0:by1, bx1 + 8 :]
    assert (right.sum(axis=2) < 200).sum() > 50
    x0, y0, x1, y1 = ql.map_box
    assert (img[y0:y1, : x0 - 2].sum(axis=2) < 200).sum() > 50
    assert (img[y1 + 2 :, x0:x1].sum(axis=2) < 200).sum() > 50


def test_small_maps_are_upscaled_and_bad_input_rejected():
    ql = render_quicklook(np.zeros((7, 11), np.float32), z_min_m=0.0, z_max_m=1.0)
    assert ql.scale > 1
    x0, y0, x1, y1 = ql.map_box
    assert (x1 - x0, y1 - y0) == (11 * ql.scale, 7 * ql.scale)
    with pytest.raises(ValueError, match="2-D"):
        render_quicklook(np.zeros(5), z_min_m=0.0, z_max_m=1.0)
    with pytest.raises(ValueError, match="z range"):
        render_quicklook(np.zeros((3, 3)), z_min_m=1.0, z_max_m=1.0)


def test_write_through_fsspec_url():
    url = "memory://quicklooks/m.png"
    write_quicklook(url, make_map(), z_min_m=0.0, z_max_m=12.0)
    with fsspec.open(url, "rb") as f:
        img = Image.open(io.BytesIO(f.read()))
        assert img.format == "PNG"
    fsspec.filesystem("memory").rm("/quicklooks", recursive=True)

"""scatter_records against a naive loop: pose, origin offsets, spherical input, missing returns
and the first record of a cell kept."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks.gridscatter import scatter_records
from furnace_wall.tasks.pose import registration_matrix


def naive(coords, spherical, invalid, intensity, col, row, m, origin, c0, ncols, rows):
    xyz = np.full((ncols, rows, 3), np.nan, np.float32)
    inten = np.full((ncols, rows), np.nan, np.float32)
    for i in range(coords.shape[0]):
        if not c0 <= col[i] < c0 + ncols or invalid[i]:
            continue
        a, b, c = coords[i]
        if spherical:
            if a == 0:
                continue
            p = np.array([a * np.cos(c) * np.cos(b), a * np.cos(c) * np.sin(b), a * np.sin(c)])
        else:
            if a == 0 and b == 0 and c == 0:
                continue
            p = np.array([a, b, c])
        j, r = col[i] - c0, row[i]
        if not np.isnan(xyz[j, r, 0]):
            continue
        w = np.append(p, 1.0) @ m
        xyz[j, r] = (w[:3] - np.asarray(origin)).astype(np.float32)
        inten[j, r] = intensity[i]
    return xyz, inten


@pytest.mark.parametrize("spherical", [False, True])
def test_scatter_matches_a_naive_loop(spherical):
    rng = np.random.default_rng(3)
    n, cols, rows = 400, 9, 7
    coords = rng.normal(size=(n, 3)) * 5
    if spherical:
        coords[:, 0] = np.abs(coords[:, 0])
    coords[::17] = 0.0  # missing returns written as zeros
    invalid = (rng.random(n) < 0.1).astype(np.int8)
    intensity = rng.random(n).astype(np.float32)
    col = rng.integers(0, cols, n)  # many records share a cell: the first is kept
    row = rng.integers(0, rows, n)
    m = registration_matrix((0.9, 0.1, -0.3, 0.2), (500013.25, 200003.5, 100.5))
    origin = (500013.0, 200003.0, 100.0)
    c0, ncols = 3, 4
    xyz = np.full((ncols, rows, 3), np.nan, np.float32)
    inten = np.full((ncols, rows), np.nan, np.float32)
    counts = scatter_records(tuple(coords.T), spherical=spherical, invalid=invalid,
                             intensity=intensity, rgb=None, column=col, row=row, matrix=m,
                             origin=origin, c0=c0, xyz_out=xyz, intensity_out=inten, rgb_out=None)
    want_xyz, want_int = naive(coords, spherical, invalid, intensity, col, row, m, origin, c0,
                               ncols, rows)
    np.testing.assert_array_equal(xyz, want_xyz)
    np.testing.assert_array_equal(inten, want_int)
    assert counts.written == int((~np.isnan(want_xyz[..., 0])).sum())
    inside = (col >= c0) & (col < c0 + ncols)
    assert counts.written + counts.missing + counts.collisions == int(inside.sum())


def test_rgb_goes_with_its_point_and_a_bad_row_is_refused():
    coords = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    rgb = np.array([[10, 20, 30], [40, 50, 60]], np.uint8)
    xyz = np.full((1, 2, 3), np.nan, np.float32)
    inten = np.full((1, 2), np.nan, np.float32)
    out = np.zeros((1, 2, 3), np.uint8)
    scatter_records(tuple(coords.T), spherical=False, invalid=np.zeros(2, np.int8),
                    intensity=np.ones(2, np.float32), rgb=rgb, column=np.array([0, 0]),
                    row=np.array([1, 0]), matrix=np.eye(4), origin=(0, 0, 0), c0=0,
                    xyz_out=xyz, intensity_out=inten, rgb_out=out)
    np.testing.assert_array_equal(out[0, 1], [10, 20, 30])
    np.testing.assert_array_equal(out[0, 0], [0, 0, 0])  # a missing return has no colour
    with pytest.raises(ValueError, match="row index"):
        scatter_records(tuple(coords.T), spherical=False, invalid=np.zeros(2, np.int8),
                        intensity=np.ones(2, np.float32), rgb=None, column=np.array([0, 0]),
                        row=np.array([2, 0]), matrix=np.eye(4), origin=(0, 0, 0), c0=0,
                        xyz_out=xyz, intensity_out=inten, rgb_out=None)

"""Outline polygons against the mask they came from: pixel centres inside them, areas."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks.outlines import mask_polygons


def inside_naive(x: float, y: float, ring: list[tuple[int, int]]) -> bool:
    """Even-odd rule by a ray to +x, edge by edge."""
    hit = False
    for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:], strict=True):
        if (y0 > y) != (y1 > y):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
            if x < xc:
                hit = not hit
    return hit


def rasterise(polygons, shape) -> np.ndarray:  # noqa: ANN001
    out = np.zeros(shape, dtype=bool)
    for r in range(shape[0]):
        for c in range(shape[1]):
            for poly in polygons:
                if sum(inside_naive(c + 0.5, r + 0.5, ring) for ring in poly) % 2:
                    out[r, c] = True
    return out


def area(ring) -> float:  # noqa: ANN001
    return 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:],
                                                                      strict=True))


def masks():
    rng = np.random.default_rng(0)
    ring = np.zeros((9, 9), bool)
    ring[1:8, 1:8] = True
    ring[3:6, 3:6] = False
    ring[4, 4] = True                       # an island in the hole
    diagonal = np.zeros((4, 4), bool)
    diagonal[1, 1] = diagonal[2, 2] = True  # touch at a corner only
    yield ring
    yield diagonal
    yield np.ones((3, 5), bool)
    for _ in range(20):
        yield rng.random((12, 15)) < 0.55


@pytest.mark.parametrize("mask", list(masks()))
def test_polygons_cover_the_mask_exactly(mask):
    polys = mask_polygons(mask)
    np.testing.assert_array_equal(rasterise(polys, mask.shape), mask)
    assert sum(sum(area(r) for r in p) for p in polys) == mask.sum()
    for p in polys:
        assert area(p[0]) > 0 and all(area(h) < 0 for h in p[1:])
        assert all(r[0] == r[-1] for r in p)


def test_parts_and_holes_are_counted():
    ring = next(masks())
    polys = mask_polygons(ring)
    assert sorted(len(p) for p in polys) == [1, 2]       # the frame with its hole, the island
    assert len(mask_polygons(list(masks())[1])) == 2     # corner-touching pixels are two parts
    square = mask_polygons(np.ones((3, 5), bool))
    assert square == [[[(0, 0), (5, 0), (5, 3), (0, 3), (0, 0)]]]

"""Synthetic walls shared by the surface tests: the paper's 10 m x 10 m wall with patches."""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks.profile import Segment

TWO_PI = 2.0 * np.pi
PAPER_R = 10.0 / TWO_PI
PAPER = [Segment("cylinder", 0.0, 10.0, {"radius": PAPER_R})]


def smooth_wall(theta: np.ndarray, z: np.ndarray, amplitude_m: float) -> np.ndarray:
    """The paper's distorted cylinder: R + A sin(2 pi z / 6.6) sin(2 theta)."""
    return PAPER_R + amplitude_m * np.sin(TWO_PI * z / 6.6) * np.sin(2.0 * theta)


def paper_points(amplitude_m: float, *, side: int = 500, patches: bool = False, seed: int = 0):
    """(theta, z, r, smooth, depth, core) on the paper's 10 m x 10 m wall, noise 3 mm.

    Patches: 9 wearing (z = 7 m) and 9 scaffolding (z = 3 m), 0.6 m square, 1..9 cm deep,
    centred at arc lengths 1..9 m; ``core`` is the patch id in its central 0.36 m square.
    """
    rng = np.random.default_rng(seed)
    th, zz = np.meshgrid((np.arange(side) + 0.5) * TWO_PI / side,
                         (np.arange(side) + 0.5) * 10.0 / side, indexing="ij")
    th, zz = th.ravel(), zz.ravel()
    smooth = smooth_wall(th, zz, amplitude_m)
    depth = np.zeros_like(th)
    core = np.full(th.shape, -1)
    if patches:
        for band, (sign, zc) in enumerate(((1, 7.0), (-1, 3.0))):
            for k in range(9):
                s = PAPER_R * ((th - (1.0 + k) / PAPER_R + np.pi) % TWO_PI - np.pi)
                inside = (np.abs(s) <= 0.3) & (np.abs(zz - zc) <= 0.3)
                depth[inside] = sign * 0.01 * (k + 1)
                core[(np.abs(s) <= 0.18) & (np.abs(zz - zc) <= 0.18)] = band * 9 + k
    r = smooth + depth + 0.003 * rng.standard_normal(th.size)
    return th, zz, r, smooth, depth, core


def patch_errors(res: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Median residual at each patch core minus its true depth (metres)."""
    out = []
    for p in range(18):
        depth = (1 if p < 9 else -1) * 0.01 * (p % 9 + 1)
        out.append(float(np.median(res[core == p])) - depth)
    return np.array(out)


def check_empty_band(surface_cls, seed: int) -> None:
    """A wall with a 2 m band without points: the fit stays determined there, close to the
    truth, and does not wiggle (its slope stays within the truth's range, 0.1 * 2 pi / 6.6)."""
    th, zz, r, *_ = paper_points(0.1, side=300, seed=seed)
    keep = ~((zz > 4.0) & (zz < 6.0))
    surf = surface_cls.fit(th[keep], zz[keep], r[keep], PAPER)
    tg, zg = np.meshgrid(np.linspace(0, TWO_PI, 181), np.linspace(4.0, 6.0, 81))
    rg, _, d_z = surf.evaluate(tg, zg)
    assert np.all(np.isfinite(rg))
    assert np.abs(rg - smooth_wall(tg, zg, 0.1)).max() < 0.015
    assert np.abs(d_z).max() < 1.2 * 0.1 * TWO_PI / 6.6


def fused_against_base_difference(surface, theta, z, r, atol):  # noqa: ANN001
    """A surface's fused ``difference`` against the interface's formula from ``evaluate``
    (``ReferenceSurface.difference``): the same NaNs and the same values; returns the fused
    result. Broadcasting keeps the shape."""
    from furnace_wall.tasks.surfaces.base import ReferenceSurface

    got = surface.difference(theta, z, r)
    want = ReferenceSurface.difference(surface, theta, z, r)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=atol)
    assert surface.difference(np.linspace(0, 1, 3)[:, None], np.array([1.0, 9.0]), 6.0).shape \
        == (3, 2)
    return got

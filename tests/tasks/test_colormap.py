"""Tests of the difference-map colours."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks.colormap import N_LEVELS, colorize, lookup_table


def test_endpoints_and_zero():
    rgba = colorize(np.array([-0.05, 0.0, 0.05, -1.0, 1.0]), vmax_m=0.05).astype(int)
    blue, green, red, below, above = rgba
    assert blue[2] > 200
    assert blue[0] < 30
    assert blue[1] < 80
    assert red[0] > 200
    assert red[1] < 30
    assert red[2] < 30
    assert green[1] > 150
    assert green[0] < 60
    assert green[2] < 80
    np.testing.assert_array_equal(below, blue)  # clipped beyond -vmax
    np.testing.assert_array_equal(above, red)
    assert (rgba[:, 3] == 255).all()


def test_nan_is_transparent_and_shape_kept():
    d = np.full((3, 5), 0.01, dtype=np.float32)
    d[1, 2] = np.nan
    rgba = colorize(d)
    assert rgba.shape == (3, 5, 4)
    assert rgba.dtype == np.uint8
    assert rgba[1, 2, 3] == 0
    assert (np.delete(rgba.reshape(-1, 4), 7, axis=0)[:, 3] == 255).all()


def test_channels_are_monotone_on_each_side():
    pos = colorize(np.linspace(0, 0.06, 500), vmax_m=0.05).astype(int)
    neg = colorize(np.linspace(0, -0.06, 500), vmax_m=0.05).astype(int)
    assert (np.diff(pos[:, 0]) >= 0).all()  # more wearing -> more red
    assert (np.diff(neg[:, 2]) >= 0).all()  # more scaffolding -> more blue
    assert pos[-1, 0] - pos[0, 0] > 200
    assert neg[-1, 2] - neg[0, 2] > 200


def test_vmax_scales_and_matches_lut():
    lut = lookup_table()
    assert lut.shape == (N_LEVELS + 1, 4)
    np.testing.assert_array_equal(
        colorize(np.array([0.01]), vmax_m=0.02)[0], colorize(np.array([0.025]), vmax_m=0.05)[0]
    )
    x = np.linspace(-1, 1, N_LEVELS)  # every level centre maps to its own entry
    np.testing.assert_array_equal(colorize(x, vmax_m=1.0), lut[:N_LEVELS])
    # smooth: neighbouring levels differ by a few units per channel
    assert np.abs(np.diff(lut[:N_LEVELS, :3].astype(int), axis=0)).max() <= 10
    with pytest.raises(ValueError, match="vmax_m"):
        colorize(x, vmax_m=0.0)

"""The difference-map colours against exact arithmetic: each level's colour from the stops, and
each difference's level, computed with fractions."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from furnace_wall.tasks.colormap import COLOR_STOPS, N_LEVELS, colorize, lookup_table


def exact_colour(x: Fraction) -> tuple[int, int, int]:
    """The RGB of position x in [-1, 1] (a fraction of vmax): linear between the two stops
    around it, rounded half to even as the table is built."""
    stops = [(Fraction(p), c) for p, c in COLOR_STOPS]
    for (p0, c0), (p1, c1) in zip(stops[:-1], stops[1:], strict=True):
        if p0 <= x <= p1:
            f = (x - p0) / (p1 - p0)
            return tuple(round(a + (b - a) * f) for a, b in zip(c0, c1, strict=True))
    raise AssertionError(x)


def exact_level(v: float, vmax_m: float) -> int | None:
    """The level of difference v: floor((clip(v / vmax, -1, 1) + 1) * 128 + 1/2); None for NaN."""
    if v != v:
        return None
    if math.isinf(v):
        return 0 if v < 0 else N_LEVELS - 1
    x = min(max(Fraction(v) * Fraction(1.0 / vmax_m), Fraction(-1)), Fraction(1))
    return math.floor((x + 1) * Fraction(N_LEVELS - 1, 2) + Fraction(1, 2))


def test_the_table_is_the_stops_interpolated() -> None:
    lut = lookup_table()
    assert lut.shape == (N_LEVELS + 1, 4) and lut.dtype == np.uint8
    for k in range(N_LEVELS):
        x = Fraction(2 * k, N_LEVELS - 1) - 1
        assert tuple(int(c) for c in lut[k, :3]) == exact_colour(x), f"level {k}"
        assert lut[k, 3] == 255
    assert lut[N_LEVELS].tolist() == [0, 0, 0, 0]
    # the stops themselves are levels 0, 64, 128, 192, 256
    for p, c in COLOR_STOPS:
        assert lut[round((p + 1) * 128), :3].tolist() == list(c)


@pytest.mark.parametrize("vmax_m", [0.05, 0.02, 0.3])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_each_difference_takes_its_exact_level(vmax_m: float, dtype: type) -> None:
    rng = np.random.default_rng(1)
    step = vmax_m / 128.0  # one level, in metres
    # just either side of each level border (half a level from each centre; a thousandth of a
    # level off it, far beyond the rounding of the kernel's float arithmetic), the clip points,
    # and values far past them
    borders = (np.arange(-128, 128) + 0.5) * step
    off = 1e-3 * step
    v = np.concatenate([
        rng.uniform(-1.5 * vmax_m, 1.5 * vmax_m, 500),
        borders - off, borders + off, (np.arange(-128, 129)) * step,
        [0.0, -0.0, vmax_m, -vmax_m, 2 * vmax_m, -2 * vmax_m, 1e30, -1e30, np.inf, -np.inf,
         np.nan, 5e-324, -5e-324],
    ]).astype(dtype)
    got = colorize(v, vmax_m=vmax_m)
    lut = lookup_table()
    for value, rgba in zip(v.tolist(), got, strict=True):
        level = exact_level(value, vmax_m)
        want = lut[N_LEVELS] if level is None else lut[level]
        assert rgba.tolist() == want.tolist(), f"difference {value!r}: level {level}"


def test_integer_and_nd_input_keep_their_shape_and_values() -> None:
    d = np.arange(-6, 6).reshape(2, 3, 2)  # metres: every one past +-vmax but 0
    got = colorize(d, vmax_m=5.5)
    assert got.shape == (2, 3, 2, 4)
    lut = lookup_table()
    for idx in np.ndindex(d.shape):
        assert got[idx].tolist() == lut[exact_level(float(d[idx]), 5.5)].tolist()


@pytest.mark.parametrize("vmax_m", [0.0, -0.05, np.nan, np.inf])
def test_a_bad_vmax_is_refused(vmax_m: float) -> None:
    with pytest.raises(ValueError, match="vmax_m must be positive"):
        colorize(np.zeros(3), vmax_m=vmax_m)


def test_the_palette_is_the_published_one() -> None:
    """The five colour stops are the maps' legend: a change to one changes every tile (and the
    tile server's render version), so it must be made here too, on purpose."""
    legend = {-1.0: (0, 40, 255), -0.5: (0, 190, 255), 0.0: (20, 200, 40), 0.5: (255, 220, 0),
              1.0: (255, 0, 0)}
    assert dict(COLOR_STOPS) == legend
    lut = lookup_table()
    for level, colour in zip((0, 64, 128, 192, 256), legend.values(), strict=True):
        assert tuple(int(c) for c in lut[level, :3]) == colour


def test_vmax_is_keyword_only_and_the_map_may_be_named() -> None:
    """The call the tile server and scripts make: ``colorize(diff_m=..., vmax_m=...)``; a
    positional vmax (which reads as a second map) is refused."""
    d = np.array([0.01, -0.02])
    np.testing.assert_array_equal(colorize(diff_m=d, vmax_m=0.04), colorize(d, vmax_m=0.04))
    with pytest.raises(TypeError):
        colorize(d, 0.04)  # type: ignore[misc]


def test_full_colour_is_at_the_repair_depth_by_default() -> None:
    """Without vmax_m the map saturates at the inspectors' repair depth (the regions' default
    depth): a wall that needs repair is full red or blue."""
    from furnace_wall.tasks.regions import DEFAULT_MIN_DEPTH_M

    d = np.linspace(-0.08, 0.08, 161)
    np.testing.assert_array_equal(colorize(d), colorize(d, vmax_m=DEFAULT_MIN_DEPTH_M))


def test_a_half_precision_map_takes_the_levels_of_its_values() -> None:
    """float16 differences (or any other number type) are coloured by their exact values, as
    float64 ones: half-precision arithmetic would misround next to a level border."""
    step = 0.05 / 128.0
    v = ((np.arange(-128, 128) + 0.5) * step * (1 + np.linspace(-4e-3, 4e-3, 256)))
    half = v.astype(np.float16)
    np.testing.assert_array_equal(colorize(half), colorize(half.astype(np.float64)))
    lut = lookup_table()
    for value, rgba in zip(half.tolist(), colorize(half), strict=True):
        assert rgba.tolist() == lut[exact_level(value, 0.05)].tolist()

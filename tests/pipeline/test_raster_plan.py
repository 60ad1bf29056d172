"""How the raster stage cuts the map into bands (``furnace_wall.pipeline.stages.raster.choose_band``)."""

from __future__ import annotations

import math

import pytest

from furnace_wall.pipeline.stages.raster import BAND_BYTES, choose_band


def busiest_naive(n_cols: int, band: int, workers: int) -> int:
    """Chunk columns on the busiest worker when each band in turn goes to the least busy."""
    loads = [0] * workers
    left = n_cols
    while left > 0:
        width = min(band, left)
        i = min(range(workers), key=lambda w: (loads[w], w))
        loads[i] += width
        left -= width
    return max(loads)


@pytest.mark.parametrize("workers", [1, 2, 3, 4, 8])
def test_the_band_spreads_the_map_over_the_workers(workers):
    for n_cols in range(1, 90):
        spread = {b: busiest_naive(n_cols, b, workers) for b in (1, 2, 4, 8)}
        best = min(spread.values())
        expected = max(b for b in spread if spread[b] <= 1.05 * best)
        while expected > 1 and math.ceil(n_cols / expected) < 2 * workers:
            expected //= 2
        assert choose_band(n_cols, workers, 1000) == expected, (n_cols, workers, spread)


def test_twenty_chunk_columns_on_two_workers_end_together():
    # five bands of four would leave one worker a third band while the other waits
    band = choose_band(20, 2, 1000)
    assert busiest_naive(20, band, 2) == 10
    assert band == 2


def test_a_band_of_every_method_fits_the_memory_bound():
    per_col = int(BAND_BYTES // 3)  # three chunk columns fit, four do not
    for n_cols in (8, 40, 400):
        assert choose_band(n_cols, 1, per_col) * per_col <= BAND_BYTES
    assert choose_band(400, 1, int(BAND_BYTES) + 1) == 1

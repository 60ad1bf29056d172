"""Random PTX scans for the reader tests: NaN holes, a rotation and a survey-sized translation."""

from __future__ import annotations

import numpy as np

from furnace_wall.storage.ptx import PTXScan


def random_scan(rng: np.random.Generator, cols: int, rows: int, rgb: bool) -> PTXScan:
    """A scan of ``cols`` x ``rows`` points, 15 % missing, with RGB when ``rgb``."""
    xyz = rng.uniform(-30.0, 30.0, (cols, rows, 3))
    xyz[rng.random((cols, rows)) < 0.15] = np.nan
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q
    m[3, :3] = [637012.24, 849028.31, 431.66] + rng.uniform(-5, 5, 3)
    return PTXScan(
        xyz=xyz,
        intensity=rng.uniform(0.0, 1.0, (cols, rows)),
        matrix=m,
        scanner_position=tuple(m[3, :3]),
        scanner_axes=q,
        rgb=rng.integers(0, 256, (cols, rows, 3), dtype=np.uint8) if rgb else None,
    )

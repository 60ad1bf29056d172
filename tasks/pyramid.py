"""Map pyramid kernels: the NaN-aware 2 x 2 mean and the shapes of levels 0..L.

Level l + 1 is ``downsample2`` of level l. A mean keeps the sign meaning of the differences
(wearing positive, scaffolding negative) and is what a display wants; region statistics are
always computed on level 0.

Chunk-wise: chunk ``(i, j)`` of level l + 1 (chunk shape ``(ch, cw)``) is ``downsample2`` of the
level-l region ``source_slices((i, j), (ch, cw), level_l_shape)``, a 2 x 2 block of level-l
chunks of the same chunk shape. Because that region starts at even offsets, its 2 x 2 mean
equals the matching part of ``downsample2`` of the whole level, bit for bit.
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit

__all__ = ["downsample2", "pyramid_shapes", "source_slices"]


@ngjit
def _downsample2(block, out):  # pragma: no cover - compiled
    h, w = block.shape
    oh, ow = out.shape
    zero = 0.0
    # full 2 x 2 cells, unrolled and branch-free: the same four values added in the same order
    # (row by row) as the general loop below, so the same bits
    fh, fw = h // 2, w // 2
    for i in range(fh):
        top = block[2 * i]
        bot = block[2 * i + 1]
        o = out[i]
        for j in range(fw):
            a = np.float64(top[2 * j])
            b = np.float64(top[2 * j + 1])
            c = np.float64(bot[2 * j])
            d = np.float64(bot[2 * j + 1])
            fa = np.isfinite(a)
            fb = np.isfinite(b)
            fc = np.isfinite(c)
            fd = np.isfinite(d)
            s = zero
            s += a if fa else zero
            s += b if fb else zero
            s += c if fc else zero
            s += d if fd else zero
            n = np.int64(fa) + np.int64(fb) + np.int64(fc) + np.int64(fd)
            o[j] = s / n if n > 0 else np.nan
    # the last row and column of an odd size: cells with the values that exist
    for i in range(oh):
        # rows of full cells: only their last column (when the width is odd)
        for j in range(fw if i < fh else 0, ow):
            r0 = 2 * i
            r1 = min(r0 + 2, h)
            c0 = 2 * j
            c1 = min(c0 + 2, w)
            s = 0.0
            n = 0
            for r in range(r0, r1):
                for c in range(c0, c1):
                    v = block[r, c]
                    if np.isfinite(v):
                        s += v
                        n += 1
            out[i, j] = s / n if n > 0 else np.nan


def downsample2(block: np.ndarray) -> np.ndarray:
    """The NaN-aware 2 x 2 mean of a 2-D map block.

    Parameters
    ----------
    block : ndarray
        2-D float array (metres); NaN (or any non-finite value) = not observed.

    Returns
    -------
    ndarray
        Shape ``(ceil(h / 2), ceil(w / 2))``, the block's float dtype (float64 for other
        dtypes): each value is the mean of the finite values of its 2 x 2 cell (summed in float64
        in a fixed order), NaN where none is finite. With an odd size the last row/column's
        cells hold only the values that exist.
    """
    block = np.asarray(block)
    if block.ndim != 2:
        raise ValueError(f"block must be 2-D, got shape {block.shape}")
    if block.dtype != np.float32 and block.dtype != np.float64:
        block = block.astype(np.float64)
    h, w = block.shape
    out = np.empty(((h + 1) // 2, (w + 1) // 2), dtype=block.dtype)
    _downsample2(block, out)
    return out


def pyramid_shapes(shape: tuple[int, int], tile: int = 256) -> list[tuple[int, int]]:
    """Shapes of pyramid levels 0..L: each halves (ceil) the last, until both dims are <= tile.

    Level 0 is ``shape`` itself; a map already within one tile has one level.
    """
    h, w = int(shape[0]), int(shape[1])
    if h < 1 or w < 1:
        raise ValueError(f"shape must be positive, got {shape!r}")
    if tile < 1:
        raise ValueError(f"tile must be positive, got {tile!r}")
    shapes = [(h, w)]
    while h > tile or w > tile:
        h, w = (h + 1) // 2, (w + 1) // 2
        shapes.append((h, w))
    return shapes


def source_slices(
    chunk: tuple[int, int], chunk_shape: tuple[int, int], source_shape: tuple[int, int]
) -> tuple[slice, slice]:
    """The region of level l whose ``downsample2`` is chunk ``chunk`` of level l + 1.

    Parameters
    ----------
    chunk : (int, int)
        (row_chunk, col_chunk) of the level l + 1 chunk.
    chunk_shape : (int, int)
        Chunk shape of level l + 1 (rows, cols).
    source_shape : (int, int)
        Shape of level l.

    Returns
    -------
    (slice, slice)
        Rows ``[2 i ch, min(2 (i + 1) ch, H))`` and columns likewise.
    """
    ch, cw = int(chunk_shape[0]), int(chunk_shape[1])
    h, w = int(source_shape[0]), int(source_shape[1])
    i, j = int(chunk[0]), int(chunk[1])
    if ch < 1 or cw < 1:
        raise ValueError(f"chunk_shape must be positive, got {chunk_shape!r}")
    if not (0 <= 2 * i * ch < h and 0 <= 2 * j * cw < w):
        raise IndexError(f"chunk {tuple(chunk)!r} is outside the level made from {source_shape}")
    return (
        slice(2 * i * ch, min(2 * (i + 1) * ch, h)),
        slice(2 * j * cw, min(2 * (j + 1) * cw, w)),
    )

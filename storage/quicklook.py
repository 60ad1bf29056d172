"""The PNG quicklook of a difference map: the coloured map with axes, a title and a colour bar.

``render_quicklook`` draws (Pillow only) and ``write_quicklook`` writes the PNG atomically: to a
temporary file beside the target, fsync, then ``os.replace``, so a reader never sees a torn
picture. Paths with a protocol (``s3://...``, ``memory://...``) go through fsspec, whose object
stores publish a file whole on close.

The map is drawn with high z at the top (row 0 of the array is the lowest z), theta from 0 to 360
degrees left to right, NaN (not observed) left white. Colours are ``furnace_wall.tasks.colormap.colorize``'s,
shared with the tile server.
"""

from __future__ import annotations

import io
import math
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from furnace_wall.tasks.colormap import colorize

__all__ = ["Quicklook", "quicklook_png", "render_quicklook", "write_quicklook"]

#: zlib level of the PNG (``quicklook_png``)
PNG_COMPRESS_LEVEL = 1
#: the largest map side accepted (pass a pyramid level of a bigger map)
MAX_SIDE_PX = 8192

_BACKGROUND = (255, 255, 255)
_INK = (0, 0, 0)
_FRAME = (90, 90, 90)
_FONT_SIZE = 14
_TITLE_SIZE = 18

# margins and colour-bar geometry, pixels
_LEFT = 84
_TOP = 44
_BOTTOM = 58
_BAR_GAP = 28
_BAR_W = 22
_RIGHT = _BAR_GAP + _BAR_W + 100
_BAR_PAD = 26  # room above and below the bar for its captions
_MIN_PLOT_H = 200


@dataclass(frozen=True, slots=True)
class Quicklook:
    """A rendered quicklook and where its parts are, boxes as (x0, y0, x1, y1) pixels (x1, y1
    exclusive)."""

    image: Image.Image
    map_box: tuple[int, int, int, int]
    bar_box: tuple[int, int, int, int]
    scale: int  # picture pixels per map pixel


_Font = ImageFont.FreeTypeFont | ImageFont.ImageFont


def _font(size: int, *, bold: bool = False) -> tuple[_Font, bool]:
    """A DejaVu TrueType font if one is installed (True), else Pillow's default font (False)."""
    name = "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"
    try:
        return ImageFont.truetype(name, size), True
    except OSError:
        pass
    try:
        return ImageFont.load_default(size=size), False
    except TypeError:  # Pillow without FreeType sizing
        return ImageFont.load_default(), False


def _display_scale(h: int, w: int) -> int:
    """Integer upscaling so a small map is still readable (at most 2400 px a side)."""
    s = 1
    while (h * s < 240 or w * s < 480) and max(h, w) * (s + 1) <= 2400 and s < 64:
        s += 1
    return s


def _nice_step(raw: float) -> float:
    """The smallest 1, 2, 2.5 or 5 times a power of ten not below ``raw``."""
    k = 10.0 ** math.floor(math.log10(raw))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * k >= raw * (1 - 1e-9):
            return m * k
    return 10.0 * k  # pragma: no cover - the loop always returns


def _fmt(v: float, step: float) -> str:
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step < 1 else 0
    if step < 1 and abs(round(step * 10**decimals) - step * 10**decimals) > 1e-6:
        decimals += 1
    s = f"{v:.{decimals}f}"
    return "0" if s.strip("-0.") == "" else s


def render_quicklook(
    diff_m: np.ndarray,
    *,
    z_min_m: float,
    z_max_m: float,
    vmax_m: float = 0.05,
    title: str = "",
) -> Quicklook:
    """Draw the quicklook picture of a difference map.

    Parameters
    ----------
    diff_m : ndarray
        2-D map (rows = z, row 0 the lowest; columns = theta over [0, 2 pi)), metres, NaN = not
        observed; at most ``MAX_SIDE_PX`` a side (a pyramid level ~2000 px wide is the intent).
    z_min_m, z_max_m : float
        Height of the lower edge of row 0 and the upper edge of the last row, metres.
    vmax_m : float
        Difference of full red / full blue, metres; the colour bar is labelled in centimetres.
    title : str
        Drawn above the map.

    Returns
    -------
    Quicklook
        The RGB image and the boxes of the map and the colour bar.
    """
    d = np.asarray(diff_m)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise ValueError(f"diff_m must be a non-empty 2-D map, got shape {d.shape}")
    if max(d.shape) > MAX_SIDE_PX:
        raise ValueError(
            f"map {d.shape} is larger than {MAX_SIDE_PX} px a side; pass a pyramid level"
        )
    if not (math.isfinite(z_min_m) and math.isfinite(z_max_m) and z_max_m > z_min_m):
        raise ValueError(f"z range [{z_min_m!r}, {z_max_m!r}] is empty or not finite")
    if not (math.isfinite(vmax_m) and vmax_m > 0):
        raise ValueError(f"vmax_m must be positive, got {vmax_m!r}")

    h, w = d.shape
    s = _display_scale(h, w)
    mw, mh = w * s, h * s
    plot_h = max(mh, _MIN_PLOT_H)
    width = _LEFT + mw + _RIGHT
    height = _TOP + plot_h + _BOTTOM
    img = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(img)
    font, unicode_ok = _font(_FONT_SIZE)
    tfont, _ = _font(_TITLE_SIZE, bold=True)

    # the map: high z at the top, NaN transparent over the white background
    mx0, my0 = _LEFT, _TOP + (plot_h - mh) // 2
    rgba = colorize(d[::-1], vmax_m=vmax_m)
    tile = Image.fromarray(rgba, "RGBA")
    if s > 1:
        tile = tile.resize((mw, mh), Image.Resampling.NEAREST)
    img.paste(tile, (mx0, my0), mask=tile)
    draw.rectangle((mx0 - 1, my0 - 1, mx0 + mw, my0 + mh), outline=_FRAME)

    # theta axis along the bottom, degrees
    step_deg = next((st for st in (30, 45, 60, 90, 180) if st / 360 * mw >= 56), 360)
    for deg in range(0, 361, step_deg):
        x = mx0 + round(deg / 360 * mw)
        x = min(x, mx0 + mw - 1)
        draw.line((x, my0 + mh, x, my0 + mh + 5), fill=_INK)
        draw.text((x, my0 + mh + 7), str(deg), fill=_INK, font=font, anchor="ma")
    theta_label = "θ (degrees)" if unicode_ok else "theta (degrees)"
    draw.text((mx0 + mw // 2, my0 + mh + 28), theta_label, fill=_INK, font=font, anchor="ma")

    # z axis on the left, metres
    span = z_max_m - z_min_m
    z_step = _nice_step(span / max(2, mh // 55))
    first = math.ceil(z_min_m / z_step - 1e-9)
    last = math.floor(z_max_m / z_step + 1e-9)
    for k in range(first, last + 1):
        z = k * z_step
        y = my0 + round((z_max_m - z) / span * mh)
        y = min(max(y, my0), my0 + mh - 1)
        draw.line((mx0 - 6, y, mx0 - 1, y), fill=_INK)
        draw.text((mx0 - 9, y), _fmt(z, z_step), fill=_INK, font=font, anchor="rm")
    _draw_vertical_text(img, "height z (m)", font, x_center=14, y_center=my0 + mh // 2)

    # title
    if title:
        draw.text((mx0 + mw // 2, _TOP // 2), title, fill=_INK, font=tfont, anchor="mm")

    # colour bar: +vmax (wearing) at the top, -vmax (scaffolding) at the bottom
    bx0 = mx0 + mw + _BAR_GAP
    by0 = _TOP + _BAR_PAD
    by1 = _TOP + plot_h - _BAR_PAD
    bar_h = by1 - by0
    values = np.linspace(vmax_m, -vmax_m, bar_h)[:, None].repeat(_BAR_W, axis=1)
    bar = Image.fromarray(colorize(values, vmax_m=vmax_m)[..., :3], "RGB")
    img.paste(bar, (bx0, by0))
    draw.rectangle((bx0 - 1, by0 - 1, bx0 + _BAR_W, by1), outline=_FRAME)
    vmax_cm = vmax_m * 100.0
    for f in (1.0, 0.5, 0.0, -0.5, -1.0):
        y = by0 + round((1.0 - f) / 2.0 * (bar_h - 1))
        draw.line((bx0 + _BAR_W, y, bx0 + _BAR_W + 5, y), fill=_INK)
        label = f"{f * vmax_cm:+.3g} cm" if f else "0 cm"
        draw.text((bx0 + _BAR_W + 8, y), label, fill=_INK, font=font, anchor="lm")
    draw.text((bx0, by0 - 6), "wearing", fill=_INK, font=font, anchor="ld")
    draw.text((bx0, by1 + 6), "scaffolding", fill=_INK, font=font, anchor="la")

    return Quicklook(
        image=img,
        map_box=(mx0, my0, mx0 + mw, my0 + mh),
        bar_box=(bx0, by0, bx0 + _BAR_W, by1),
        scale=s,
    )


def _draw_vertical_text(
    img: Image.Image,
    text: str,
    font: _Font,
    *,
    x_center: int,
    y_center: int,
) -> None:
    """Paste ``text`` rotated 90 degrees counter-clockwise, centred on (x_center, y_center)."""
    probe = ImageDraw.Draw(img)
    left, top, right, bottom = probe.textbbox((0, 0), text, font=font)
    tw, th = int(right - left) + 2, int(bottom - top) + 2
    label = Image.new("RGB", (tw, th), _BACKGROUND)
    ImageDraw.Draw(label).text((-left + 1, -top + 1), text, fill=_INK, font=font)
    label = label.rotate(90, expand=True)
    img.paste(label, (x_center - label.width // 2, y_center - label.height // 2))


def write_quicklook(
    path: str | os.PathLike[str],
    diff_m: np.ndarray,
    *,
    z_min_m: float,
    z_max_m: float,
    vmax_m: float = 0.05,
    title: str = "",
) -> None:
    """Render the quicklook of ``diff_m`` (see ``render_quicklook``) and write it as a PNG.

    Parameters
    ----------
    path : str or os.PathLike
        Local path (parent folders are created) or an fsspec URL. A local file is written to a
        temporary name beside it and renamed into place.
    diff_m, z_min_m, z_max_m, vmax_m, title
        As for ``render_quicklook``.
    """
    _write_bytes_atomic(os.fspath(path), quicklook_png(diff_m, z_min_m=z_min_m, z_max_m=z_max_m,
                                                        vmax_m=vmax_m, title=title))


def quicklook_png(
    diff_m: np.ndarray,
    *,
    z_min_m: float,
    z_max_m: float,
    vmax_m: float = 0.05,
    title: str = "",
) -> bytes:
    """The quicklook of ``diff_m`` (see ``render_quicklook``) as PNG bytes.

    zlib level 1: a picture of a map comes out a little larger than at the default level 6
    and is written in a fraction of the time.
    """
    ql = render_quicklook(diff_m, z_min_m=z_min_m, z_max_m=z_max_m, vmax_m=vmax_m, title=title)
    buf = io.BytesIO()
    ql.image.save(buf, format="PNG", optimize=False, compress_level=PNG_COMPRESS_LEVEL)
    return buf.getvalue()


def _write_bytes_atomic(path: str, data: bytes) -> None:
    """Publish ``data`` at ``path`` whole or not at all."""
    if "://" in path and not path.startswith("file://"):
        import fsspec

        with fsspec.open(path, "wb") as f:
            f.write(data)
        return
    target = Path(path.removeprefix("file://"))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

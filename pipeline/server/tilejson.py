"""TileJSON 3.0.0 documents of the tile server's maps, for dashboards and map libraries.

TileJSON (https://github.com/mapbox/tilejson-spec/tree/master/3.0.0) assumes WGS84 longitude
and latitude for ``bounds`` and ``center``; a furnace map is the unrolled wall, so here they are
in **map units**: x = theta (radians, counter-clockwise seen from above, from world +x made
perpendicular to the axis), y = z (metres along the axis). The document says so in ``crs`` and
``units``, and ``tile_grid`` gives the one formula between tile pixels and (theta, z) (the
scheme of ``furnace_wall.pipeline.server.tiles``), so a client can place the tiles on a plain
(non-geographic) CRS such as Leaflet's ``CRS.Simple``. Keys TileJSON does not define are the
spec's "unknown keys", which readers must keep and may use.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import quote

from furnace_wall.pipeline.server.registry import MapSource
from furnace_wall.tasks.colormap import COLOR_STOPS

__all__ = ["TILEJSON_VERSION", "tilejson"]

TILEJSON_VERSION = "3.0.0"

_MEANINGS = {-1.0: "scaffolding (wall towards the axis)", 0.0: "healthy",
             1.0: "wearing (wall away from the axis)"}


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def color_scale(vmax_m: float) -> dict[str, Any]:
    """The tiles' colour scale at ``vmax_m`` metres of full red / blue (linear between stops)."""
    return {
        "quantity": "difference along the reference surface's normal",
        "units": "m",
        "vmin_m": -vmax_m,
        "vmax_m": vmax_m,
        "interpolation": "linear in RGB between stops, 257 levels; beyond +-vmax the end colours",
        "stops": [{"value_m": p * vmax_m, "color": _hex(rgb),
                   **({"meaning": _MEANINGS[p]} if p in _MEANINGS else {})}
                  for p, rgb in COLOR_STOPS],
        "transparent": "not observed (no point), and outside the map",
    }


def tilejson(src: MapSource, *, base_url: str, vmax_m: float, vmax_in_url: bool,
             render_version: str) -> dict[str, Any]:
    """The TileJSON document of one furnace's map of one method.

    Parameters
    ----------
    src : MapSource
        The map (its grid gives zooms, bounds and the tile scheme).
    base_url : str
        The server's absolute base URL, ending in ``/`` (TileJSON wants absolute tile URLs).
    vmax_m : float
        Metres of full red / blue of the tiles the template names.
    vmax_in_url : bool
        Whether the template carries ``?vmax=`` (when the request named one).
    render_version : str
        The tile renderer's version (tiles of another version may look different).

    Returns
    -------
    dict
        JSON-compatible TileJSON 3.0.0 with the extra keys ``crs``, ``units``, ``tile_grid``,
        ``color_scale``, ``content_version``, ``value_url`` and ``regions_url``.
    """
    g = src.grid
    base, top = g.levels[0], g.top
    furnace = quote(src.furnace_id, safe="")
    method = quote(src.method, safe="")
    api = f"{base_url}furnaces/{furnace}/{method}"
    query = f"?vmax={vmax_m!r}" if vmax_in_url else ""
    theta_max = base.n_theta * base.pixel_theta_rad
    bounds = [0.0, g.z_min_m, theta_max, g.z_max_m]
    scale = color_scale(vmax_m)
    return {
        "tilejson": TILEJSON_VERSION,
        "name": f"{src.furnace_id} {src.method} difference map",
        "description": (f"Difference between the scanned wall of {src.furnace_id} and its "
                        f"'{src.method}' reference surface, on the unrolled wall: x = theta "
                        "(radians), y = z (metres along the axis); red = wearing, blue = "
                        "scaffolding. bounds and center are in these map units, not WGS84."),
        "tiles": [f"{api}/tiles/{{z}}/{{x}}/{{y}}.png{query}"],
        "scheme": "xyz",
        "minzoom": 0,
        "maxzoom": g.max_zoom,
        "bounds": bounds,
        "center": [0.5 * theta_max, 0.5 * (g.z_min_m + g.z_max_m), 0],
        "legend": ", ".join(f"{s['color']} {100 * s['value_m']:+g} cm"
                            + (f" {s['meaning']}" if "meaning" in s else "")
                            for s in scale["stops"]) + "; transparent: not observed",
        "crs": "furnace-unrolled-wall",
        "units": {"x": "theta, radians", "y": "z, metres along the furnace axis",
                  "bounds": ["rad", "m", "rad", "m"], "center": ["rad", "m", "zoom"]},
        "tile_grid": {
            "tile_size": 256,
            "origin": "top-left: tile y = 0 is the top band (highest z), x = 0 starts at theta 0",
            "zoom0_rows": top.n_z,
            "zoom0_cols": top.n_theta,
            "z_top_m": g.z_top_m,
            "unit_theta_rad": top.pixel_theta_rad,
            "unit_z_m": top.pixel_z_m,
            "pixel_at_maxzoom": {"theta_rad": base.pixel_theta_rad, "z_m": base.pixel_z_m},
            "formula": ("at zoom k, tile pixel (px, py) of tile (x, y) is at u = (256 x + px) / "
                        "2**k, v = (256 y + py) / 2**k zoom-0 pixels; theta_rad = u * "
                        "unit_theta_rad, z_m = z_top_m - v * unit_z_m"),
        },
        "color_scale": {**scale, "legend_url": f"{base_url}colormap.png"},
        "content_version": src.version,
        "render_version": render_version,
        "value_url": f"{api}/value?theta={{theta_rad}}&z={{z_m}}",
        "regions_url": f"{api}/regions",
    }

"""Reference surfaces behind one interface (``base.ReferenceSurface``), by method name."""

from __future__ import annotations

from importlib import import_module

from furnace_wall.tasks.surfaces.base import ReferenceSurface

_MODULES = {
    "nominal": ("furnace_wall.tasks.surfaces.nominal", "NominalSurface"),
    "strips": ("furnace_wall.tasks.surfaces.strips", "StripSurface"),
    "bspline": ("furnace_wall.tasks.surfaces.bspline", "BSplineSurface"),
    "robust": ("furnace_wall.tasks.surfaces.robust", "RobustSurface"),
}


def surface_class(method: str) -> type[ReferenceSurface]:
    """The surface class of a method name (``nominal``, ``strips``, ``bspline``, ``robust``)."""
    try:
        module, name = _MODULES[method]
    except KeyError:
        raise ValueError(f"unknown reference method {method!r} (known: {sorted(_MODULES)})") from None
    return getattr(import_module(module), name)


__all__ = ["ReferenceSurface", "surface_class"]

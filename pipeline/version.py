"""The installed distribution's version, for ``furnace --version`` and the store's attributes."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

DISTRIBUTION = "furnace-wall"


def package_version() -> str:
    """The version pip installed (``0+unknown`` when the code runs from a checkout that was
    never installed)."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:
        return "0+unknown"

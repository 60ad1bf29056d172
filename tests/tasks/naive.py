"""Kept so that ``from tests.tasks.naive import ...`` still works: see :mod:`tests.helpers.naive`."""

from tests.helpers.naive import *  # noqa: F403
from tests.helpers.naive import slice_grid_naive  # noqa: F401

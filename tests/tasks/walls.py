"""Kept so that ``from tests.tasks.walls import ...`` still works: see :mod:`tests.helpers.walls`."""

from tests.helpers.walls import *  # noqa: F403

"""Fixtures for every test folder; the helpers they use live in :mod:`tests.helpers`."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.fixtures import shared_fixture


@pytest.fixture(scope="session")
def ptx_pdal_dir() -> Path:
    """PTX files written by PDAL (``../shared/fixtures/ptx-pdal``); the test fails without them."""
    return shared_fixture("ptx-pdal")


@pytest.fixture(scope="session")
def e57_libe57_dir() -> Path:
    """E57 files written by libE57 (``../shared/fixtures/e57-libe57``); the test fails without
    them."""
    return shared_fixture("e57-libe57")

"""Where the fixtures written by other software (PDAL's PTX, libE57's E57) are found.

They live beside the checkout, in ``<repository root>/../shared/fixtures``, which CI provides.
A missing folder or file fails the test that needs it: a skip would let those tests silently
not run on a clone where the fixtures were never put in place.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_FIXTURES = REPO_ROOT.parent / "shared" / "fixtures"


def shared_fixture(*parts: str) -> Path:
    """The path of a shared fixture (a folder or a file under it); fails the test when absent."""
    path = SHARED_FIXTURES.joinpath(*parts)
    if not path.exists():
        pytest.fail(f"fixture {path} is missing: the shared fixtures belong in "
                    f"{SHARED_FIXTURES} (beside the repository)", pytrace=False)
    return path

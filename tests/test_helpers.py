"""The shared helpers themselves: fixtures are found beside the repository, and a missing one
fails the test that asks for it (a skip would hide it)."""

from __future__ import annotations

import pytest

from tests.helpers import fixtures


def test_shared_fixtures_are_found_beside_the_repository(ptx_pdal_dir):
    assert ptx_pdal_dir == fixtures.REPO_ROOT.parent / "shared" / "fixtures" / "ptx-pdal"
    assert (fixtures.REPO_ROOT / "pyproject.toml").is_file()
    assert any(ptx_pdal_dir.glob("*.ptx"))


def test_a_missing_fixture_fails_not_skips():
    with pytest.raises(pytest.fail.Exception, match="is missing"):
        fixtures.shared_fixture("ptx-pdal", "no-such-file.ptx")


def test_old_helper_paths_still_import():
    from tests.helpers import naive, walls
    from tests.tasks import naive as old_naive
    from tests.tasks import walls as old_walls

    assert old_naive.slice_grid_naive is naive.slice_grid_naive
    assert old_walls.paper_points is walls.paper_points

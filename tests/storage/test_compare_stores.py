"""benchmarks/compare_stores.py: two stores of the same results compare the same, whatever
random id each was created with; one changed value, NaN or attribute is a difference."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from furnace_wall.storage.store import FurnaceStore

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "compare_stores.py"


@pytest.fixture(scope="module")
def compare():
    spec = importlib.util.spec_from_file_location("compare_stores", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _store(path: Path, values: np.ndarray, *, params: dict) -> str:
    store = FurnaceStore.create(str(path), attrs={"job": {"name": str(path)}, "axis": [0, 0, 1]})
    store.write_reference("nominal", params)
    a = store.root.create_array("maps/nominal/0/difference", shape=values.shape,
                                chunks=(2, 2), dtype="f4", fill_value=np.nan)
    a[...] = values
    return str(path)


def test_same_results_compare_the_same_and_each_change_is_one_line(compare, tmp_path):
    values = np.array([[0.0, np.nan, 1.5], [np.nan, -2.0, 3.0]], dtype=np.float32)
    before = _store(tmp_path / "a.zarr", values, params={"r": 5.0})
    same = _store(tmp_path / "b.zarr", values.copy(), params={"r": 5.0})
    assert compare.differences(before, same) == []
    assert compare.main([before, same]) == 0

    moved = values.copy()
    moved[1, 2] = np.nextafter(np.float32(3.0), np.float32(4.0))  # one ulp
    one_value = _store(tmp_path / "c.zarr", moved, params={"r": 5.0})
    assert compare.differences(before, one_value) == ["maps/nominal/0/difference: values differ"]

    filled = values.copy()
    filled[0, 1] = 0.0  # a NaN (not observed) that became a value
    assert compare.differences(before, _store(tmp_path / "d.zarr", filled, params={"r": 5.0})) \
        == ["maps/nominal/0/difference: values differ"]

    other_ref = _store(tmp_path / "e.zarr", values, params={"r": 5.0000001})
    assert compare.differences(before, other_ref) == [
        "references/nominal: attribute 'params' differs"]
    assert compare.main([before, other_ref]) == 1

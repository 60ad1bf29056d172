"""Two furnace stores compared bit for bit: every array (maps at every level, sections, points,
regions), the attributes of every
group that holds results, and the quick-look images.

A refactoring is checked with it: run the same job with the code before and after into two
stores, then ``python benchmarks/compare_stores.py before.zarr after.zarr``; exit status 0
when they hold the same results, 1 with one line a difference otherwise. NaNs compare equal.
Root attributes that record when or with what software a store was written are not compared.

Example::

    furnace simulate /tmp/ref --preset paper-small --seed 3
    furnace run /tmp/ref/job.toml --out /tmp/before.zarr --methods nominal,strips,bspline,robust
    # ... change the code ...
    furnace run /tmp/ref/job.toml --out /tmp/after.zarr --methods nominal,strips,bspline,robust
    python benchmarks/compare_stores.py /tmp/before.zarr /tmp/after.zarr
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zarr

#: root attributes that say when, where or by which software a store was written (or a random
#: version tag, or the ownership marker's random store id), not what it holds
VOLATILE_ROOT_ATTRS = {"versions", "software", "created", "updated", "stages", "manifest",
                       "timings", "runs", "job", "config", "content_version", "furnace_store"}


def _walk(group: zarr.Group, path: str = "") -> Iterator[tuple[str, Any]]:
    yield path, group
    for name, node in sorted(group.members(), key=lambda m: m[0]):
        sub = f"{path}/{name}" if path else name
        if isinstance(node, zarr.Group):
            yield from _walk(node, sub)
        else:
            yield sub, node


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (np.isnan(a) and np.isnan(b))
    return bool(a == b)


def differences(before: str, after: str) -> list[str]:
    """Every difference between the stores at ``before`` and ``after``, one line each."""
    with warnings.catch_warnings():  # quicklook/ holds PNG files, not Zarr nodes
        warnings.simplefilter("ignore")
        a = dict(_walk(zarr.open_group(before, mode="r")))
        b = dict(_walk(zarr.open_group(after, mode="r")))
    out = [f"{p}: only in {before}" for p in sorted(a.keys() - b.keys())]
    out += [f"{p}: only in {after}" for p in sorted(b.keys() - a.keys())]
    for path in sorted(a.keys() & b.keys()):
        x, y = a[path], b[path]
        if isinstance(x, zarr.Group) != isinstance(y, zarr.Group):
            out.append(f"{path}: a group in one store, an array in the other")
            continue
        ax, ay = dict(x.attrs), dict(y.attrs)
        if path == "":
            ax = {k: v for k, v in ax.items() if k not in VOLATILE_ROOT_ATTRS}
            ay = {k: v for k, v in ay.items() if k not in VOLATILE_ROOT_ATTRS}
        for k in sorted(ax.keys() | ay.keys()):
            if k not in ax or k not in ay or not _same(ax[k], ay[k]):
                out.append(f"{path or '/'}: attribute {k!r} differs")
        if isinstance(x, zarr.Array):
            if x.shape != y.shape or x.dtype != y.dtype:
                out.append(f"{path}: {x.shape} {x.dtype} against {y.shape} {y.dtype}")
                continue
            u, v = x[...], y[...]
            nan = u.dtype.kind in "fc"
            if not np.array_equal(u, v, equal_nan=nan):
                out.append(f"{path}: values differ")
    for png in sorted(Path(before).glob("quicklook/*.png")):
        other = Path(after) / "quicklook" / png.name
        if not other.exists() or other.read_bytes() != png.read_bytes():
            out.append(f"quicklook/{png.name}: differs")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before")
    parser.add_argument("after")
    args = parser.parse_args(argv)
    diff = differences(args.before, args.after)
    for line in diff:
        print(line)
    print("same" if not diff else f"{len(diff)} difference(s)")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())

"""Write deploy/constraints.txt: every dependency of the project, at the version installed here.

    python deploy/constraints.py            # after the tests passed in this environment

The project's dependencies and those of all its extras (pyproject.toml), and theirs in turn, are
pinned at the versions of this environment, so the image (``pip install -c``) and CI install what
the tests passed with. Only the project's own closure is written: other packages of the
environment are not the project's to pin.
"""

from __future__ import annotations

import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "deploy" / "constraints.txt"


def _wanted(req: Requirement, extras: set[str]) -> bool:
    if req.marker is None:
        return True
    return any(req.marker.evaluate({**default_environment(), "extra": e}) for e in (extras or {""}))


def closure(pyproject: Path) -> dict[str, str]:
    """Canonical name -> installed version of every distribution the project needs."""
    project = tomllib.loads(pyproject.read_text())["project"]
    roots = [Requirement(r) for r in project["dependencies"]]
    for reqs in project.get("optional-dependencies", {}).values():
        roots += [Requirement(r) for r in reqs]
    self_name = canonicalize_name(project["name"])
    pins: dict[str, str] = {}
    todo = [(r, set(r.extras)) for r in roots]
    seen: set[tuple[str, frozenset[str]]] = set()
    while todo:
        req, extras = todo.pop()
        name = canonicalize_name(req.name)
        if name == self_name or (name, frozenset(extras)) in seen:
            continue
        seen.add((name, frozenset(extras)))
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            raise SystemExit(f"error: {req.name} is not installed: install the project with all its "
                             "extras first") from None
        pins[name] = dist.version
        for sub in dist.requires or []:
            r = Requirement(sub)
            if _wanted(r, extras):
                todo.append((r, set(r.extras)))
    return pins


def main() -> int:
    pins = closure(REPO / "pyproject.toml")
    py = ".".join(map(str, sys.version_info[:3]))
    lines = [f"# The project's dependencies as installed where its tests passed (Python {py});",
             "# written by deploy/constraints.py. Used by deploy/docker/Dockerfile and .ci/run.",
             *(f"{n}=={v}" for n, v in sorted(pins.items()))]
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT} ({len(pins)} pins)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The installed distribution: one import package, ``furnace_wall``, and nothing at the top level
of site-packages that a user's own ``tasks.py``, ``storage/`` or ``pipeline/`` could collide with.

The slow test builds the wheel from the repository's files in a fresh virtual environment
(``--system-site-packages`` for the dependencies, build isolation on), installs it and runs a small
job from a folder that holds such modules of the user's, on a local cluster of two workers.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.helpers.fixtures import REPO_ROOT

PYPROJECT = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
GENERIC = ("pipeline", "tasks", "storage")


def _packages_on_disk() -> set[str]:
    """Every folder with an ``__init__.py`` under the mapped folders, as its import name."""
    found = set()
    for name, folder in SETUPTOOLS["package-dir"].items():
        root = REPO_ROOT / folder
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root).parts
            found.add(".".join((name, *rel)))
    return found


def test_every_package_folder_is_in_the_wheels_package_list():
    listed = set(SETUPTOOLS["packages"])
    on_disk = _packages_on_disk()
    assert on_disk - listed == set(), "folders with __init__.py missing from [tool.setuptools] packages"
    assert listed - on_disk == set(), "packages listed in pyproject.toml with no folder"


def test_import_names_are_under_furnace_wall_only():
    assert all(p.split(".")[0] == "furnace_wall" for p in SETUPTOOLS["packages"])
    assert set(SETUPTOOLS["package-dir"].values()) == set(GENERIC)
    assert PYPROJECT["project"]["scripts"]["furnace"].startswith("furnace_wall.")


def _env_without_checkout() -> dict[str, str]:
    # nothing of this checkout on the path: the installed copy is what runs
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["FURNACE_NO_PROGRESS"] = "1"
    return env


def _run(args, *, cwd, env, timeout=900):
    res = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=timeout)
    assert res.returncode == 0, f"{args}\n{res.stdout}\n{res.stderr}"
    return res


USER_MODULE = 'raise RuntimeError("the user\'s own {name} was imported in place of furnace-wall\'s")\n'


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_installed_wheel_has_no_generic_top_level_names_and_runs_beside_users_modules(tmp_path):
    # the sources as a clean clone has them (no build/ or egg-info left in the checkout)
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO_ROOT / name, src / name)
    for folder in GENERIC:
        shutil.copytree(REPO_ROOT / folder, src / folder,
                        ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    venv = tmp_path / "venv"
    env = _env_without_checkout()
    _run([sys.executable, "-m", "venv", "--system-site-packages", venv], cwd=tmp_path, env=env)
    py, furnace = venv / "bin" / "python", venv / "bin" / "furnace"
    _run([py, "-m", "pip", "install", "--quiet", "--no-deps", src], cwd=tmp_path, env=env)

    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=tmp_path, env=env).stdout.strip())
    for name in GENERIC:
        assert not (site / name).exists(), f"site-packages/{name} installed"
        assert not (site / f"{name}.py").exists()
    dist = next(site.glob("furnace_wall-*.dist-info"))
    assert (dist / "top_level.txt").read_text().split() == ["furnace_wall"]
    tops = {line.split(",")[0].split("/")[0] for line in (dist / "RECORD").read_text().splitlines()}
    assert tops == {"furnace_wall", dist.name, ".."}, tops  # ".." is bin/furnace
    assert (site / "furnace_wall" / "pipeline" / "server" / "static" / "index.html").is_file()

    # a user's folder with modules named like the project's folders, on sys.path everywhere
    user = tmp_path / "user"
    user.mkdir()
    (user / "tasks.py").write_text(USER_MODULE.format(name="tasks.py"))
    for name in ("storage", "pipeline"):
        (user / name).mkdir()
        (user / name / "__init__.py").write_text(USER_MODULE.format(name=f"{name}/"))
    env_user = {**env, "PYTHONPATH": str(user)}
    where = _run([py, "-c", "import furnace_wall.pipeline.cli as c; print(c.__file__)"],
                 cwd=user, env=env_user).stdout.strip()
    assert Path(where).is_relative_to(site), where
    version = _run([furnace, "--version"], cwd=user, env=env_user).stdout.split()
    assert version[0] == "furnace-wall" and version[1] == PYPROJECT["project"]["version"]

    _run([furnace, "simulate", "sim", "--preset", "paper-small", "--seed", 3, "--points", 40_000],
         cwd=user, env=env_user)
    res = _run([furnace, "-q", "run", "sim/job.toml", "--out", "sim.zarr", "--workers", 2],
               cwd=user, env=env_user)
    assert "sim.zarr" in res.stdout and "regions nominal" in res.stdout, res.stdout
    info = _run([furnace, "info", "sim.zarr"], cwd=user, env=env_user).stdout
    assert "nominal" in info

"""Run ``furnace batch`` on a Slurm cluster through dask-jobqueue.

    sbatch deploy/slurm/furnace.sbatch MANIFEST     # or: python deploy/slurm/furnace_batch.py MANIFEST

The driver (this script, a small Slurm job or a login-node process) starts a Dask scheduler and
keeps between ``--min-workers`` and ``--max-workers`` single-core workers with ``adapt``; each
worker is a Slurm job of its own. A worker retires itself ``--lifetime-margin`` before its
``--walltime`` (give or take ``--lifetime-stagger``, so workers do not all leave at once): the
scheduler moves its results to the other workers and gives its tasks to them, and ``adapt``
submits a replacement job. There is no ``--lifetime-restart``: a worker restarted inside the same
Slurm job would be killed by Slurm at the wall time with nothing handed over. A worker lost
without warning (``scancel``, a node failure) costs only its running tasks, which the scheduler
runs again elsewhere; a task writes whole chunks that no other task writes, so a task run twice
writes the same bytes.

Exit status: that of ``furnace batch`` (0 when every furnace finished, 1 when one failed, 2 for
bad input), or 2 with one line on stderr when the recipe's own options are wrong.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

#: the workers' Dask settings (malloc thresholds), in the repository's deploy/dask
DASK_CONFIG_DIR = Path(__file__).resolve().parent.parent / "dask"

#: the workers' environment, as on a local cluster (pipeline/runner.py WORKER_ENV): one
#: single-threaded worker a core, so neither numba nor Zarr's codec pool starts more threads
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "ZARR_THREADING__MAX_WORKERS": "1"}


class RecipeError(ValueError):
    """A wrong option of this recipe (reported in one line, exit status 2)."""


def parse_duration_s(text: str) -> int:
    """Seconds of a Slurm time (``MM``, ``MM:SS``, ``HH:MM:SS``, ``D-HH[:MM[:SS]]``) or of a
    Dask duration with a unit (``90s``, ``5m``, ``1h``)."""
    t = text.strip()
    units = {"s": 1, "m": 60, "h": 3600, "d": 86400}
    if t and t[-1] in units and t[:-1].replace(".", "", 1).isdigit():
        return int(float(t[:-1]) * units[t[-1]])
    days = 0
    if "-" in t:
        d, t = t.split("-", 1)
        if not d.isdigit():
            raise RecipeError(f"not a Slurm time: {text!r}")
        days = int(d)
    parts = t.split(":")
    if not t or not all(p.isdigit() for p in parts) or len(parts) > 3:
        raise RecipeError(f"not a Slurm time: {text!r}")
    nums = [int(p) for p in parts]
    if days:  # D-HH, D-HH:MM, D-HH:MM:SS
        nums += [0] * (3 - len(nums))
        h, m, s = nums
    elif len(nums) == 1:  # MM
        h, m, s = 0, nums[0], 0
    elif len(nums) == 2:  # MM:SS
        h, m, s = 0, nums[0], nums[1]
    else:
        h, m, s = nums
    return days * 86400 + h * 3600 + m * 60 + s


def worker_lifetime_args(walltime: str, margin: str, stagger: str) -> list[str]:
    """``dask worker`` options that retire a worker before Slurm's wall time kills it.

    The lifetime is the wall time less ``margin``; a worker leaves at a random time within
    ``stagger`` of it, so ``stagger`` must stay under ``margin``, with room for the worker's start
    and its handover (at least a tenth of the margin, and 5 s).

    Raises
    ------
    RecipeError
        When the margin leaves no lifetime, or the stagger does not fit in the margin.
    """
    wall_s, margin_s, stagger_s = (parse_duration_s(v) for v in (walltime, margin, stagger))
    lifetime_s = wall_s - margin_s
    if lifetime_s <= 0:
        raise RecipeError(f"--lifetime-margin {margin} leaves no lifetime in --walltime {walltime}")
    room_s = max(5, margin_s // 10)
    if stagger_s + room_s > margin_s:
        raise RecipeError(f"--lifetime-stagger {stagger} must be at most --lifetime-margin {margin} "
                          f"less {room_s} s, or workers may still run at the wall time")
    if stagger_s >= lifetime_s:
        raise RecipeError(f"--lifetime-stagger {stagger} must be under the lifetime ({lifetime_s} s)")
    return ["--lifetime", f"{lifetime_s}s", "--lifetime-stagger", f"{stagger_s}s"]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("manifest", help="the batch manifest (TOML) on a path every node sees")
    ap.add_argument("--summary", default=None, help="write the summary JSON here (overrides the manifest)")
    ap.add_argument("--queue", default=None, help="Slurm partition of the workers (default: the cluster's)")
    ap.add_argument("--account", default=None)
    ap.add_argument("--min-workers", type=int, default=2)
    ap.add_argument("--max-workers", type=int, default=32)
    ap.add_argument("--memory", default="4GiB", help="memory of a worker job")
    ap.add_argument("--walltime", default="02:00:00", help="wall time of a worker job (Slurm's HH:MM:SS)")
    ap.add_argument("--lifetime-margin", default="10m",
                    help="a worker retires this long before its wall time (90s, 10m)")
    ap.add_argument("--lifetime-stagger", default="4m",
                    help="workers retire at random within this of their lifetime")
    ap.add_argument("--interface", default=None,
                    help="network interface of the scheduler and workers (ib0, eth0; lo on one node)")
    ap.add_argument("--log-directory", default="furnace-workers",
                    help="folder for the worker jobs' Slurm logs")
    ap.add_argument("--job-name", default="furnace-worker")
    ap.add_argument("--job-extra", action="append", default=[],
                    help="an extra #SBATCH directive for the worker jobs (repeatable)")
    return ap


def make_cluster(args: argparse.Namespace):  # noqa: ANN201
    """The ``SLURMCluster`` of single-core, self-retiring workers, scaled by ``adapt``."""
    from dask_jobqueue import SLURMCluster

    lifetime = worker_lifetime_args(args.walltime, args.lifetime_margin, args.lifetime_stagger)
    prologue = [f"export {k}={v}" for k, v in WORKER_ENV.items()]
    prologue.append(f"export DASK_CONFIG={DASK_CONFIG_DIR}")
    Path(args.log_directory).mkdir(parents=True, exist_ok=True)
    cluster = SLURMCluster(
        queue=args.queue,
        account=args.account,
        cores=1,
        processes=1,
        memory=args.memory,
        walltime=args.walltime,
        interface=args.interface,
        job_name=args.job_name,
        python=sys.executable,
        log_directory=args.log_directory,
        job_script_prologue=prologue,
        job_extra_directives=list(args.job_extra),
        worker_extra_args=lifetime,
        scheduler_options={"dashboard_address": None},
    )
    cluster.adapt(minimum=args.min_workers, maximum=args.max_workers)
    return cluster


def batch_command(args: argparse.Namespace, scheduler_address: str) -> list[str]:
    """The ``furnace batch`` command line that runs the manifest on the cluster."""
    cmd = ["furnace", "batch", args.manifest, "--scheduler", scheduler_address]
    if args.summary:
        cmd += ["--summary", args.summary]
    return cmd


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if not 1 <= args.min_workers <= args.max_workers:
            raise RecipeError(f"need 1 <= --min-workers ({args.min_workers}) <= --max-workers "
                              f"({args.max_workers})")
        worker_lifetime_args(args.walltime, args.lifetime_margin, args.lifetime_stagger)
        if not Path(args.manifest).is_file():
            raise RecipeError(f"{args.manifest}: no such manifest")
        if importlib.util.find_spec("dask_jobqueue") is None:
            raise RecipeError("dask-jobqueue is not installed: pip install \".[jobqueue]\"")
    except RecipeError as exc:
        print(f"error: furnace_batch.py: {exc}", file=sys.stderr)
        return 2
    cluster = make_cluster(args)
    try:
        # `furnace` is the script of this same environment, which the workers run too
        exe = Path(sys.executable).with_name("furnace")
        cmd = batch_command(args, cluster.scheduler_address)
        if exe.exists():
            cmd[0] = str(exe)
        else:
            cmd[:1] = [sys.executable, "-m", "furnace_wall.pipeline.cli"]
        return subprocess.call(cmd, env=os.environ.copy())
    finally:
        cluster.close()


if __name__ == "__main__":
    sys.exit(main())

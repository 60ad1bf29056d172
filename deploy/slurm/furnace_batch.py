"""Run `furnace batch` on a Slurm cluster through dask-jobqueue.

    sbatch deploy/slurm/furnace.sbatch        # or: python deploy/slurm/furnace_batch.py MANIFEST

Workers are single-threaded Slurm jobs that retire themselves before their wall-time runs out
(``--lifetime`` with ``--lifetime-stagger`` so they do not all leave at once); ``adapt`` keeps
between ``--min-workers`` and ``--max-workers`` of them as the queue allows.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

#: the workers' Dask settings (malloc thresholds), in the repository's deploy/dask
DASK_CONFIG_DIR = Path(__file__).resolve().parent.parent / "dask"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("manifest")
    ap.add_argument("--queue", default="compute")
    ap.add_argument("--account", default=None)
    ap.add_argument("--min-workers", type=int, default=2)
    ap.add_argument("--max-workers", type=int, default=32)
    ap.add_argument("--walltime", default="02:00:00")
    args = ap.parse_args()

    from dask_jobqueue import SLURMCluster

    cluster = SLURMCluster(
        queue=args.queue,
        account=args.account,
        cores=1,
        processes=1,
        memory="4GiB",
        walltime=args.walltime,
        job_script_prologue=["export NUMBA_NUM_THREADS=1", "export ZARR_THREADING__MAX_WORKERS=1",
                             f"export DASK_CONFIG={DASK_CONFIG_DIR}"],
        worker_extra_args=["--lifetime", "110m", "--lifetime-stagger", "5m",
                           "--lifetime-restart"],
    )
    cluster.adapt(minimum=args.min_workers, maximum=args.max_workers)
    try:
        return subprocess.call(["furnace", "batch", args.manifest,
                                "--scheduler", cluster.scheduler_address])
    finally:
        cluster.close()


if __name__ == "__main__":
    sys.exit(main())

#!/bin/bash
#SBATCH --job-name=furnace-batch
#SBATCH --cpus-per-task=1
#SBATCH --mem=4G
#SBATCH --time=12:00:00
#SBATCH --output=furnace-batch-%j.log
# The driver (the Dask scheduler and `furnace batch`) runs as this small Slurm job; its workers
# are Slurm jobs of their own, each retiring before its own wall time and replaced by `adapt`,
# so a batch may run far longer than a worker's wall time, up to this job's --time.
#   sbatch deploy/slurm/furnace.sbatch jobs/manifest.toml        (from the repository root)
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
python deploy/slurm/furnace_batch.py "${1:-jobs/manifest.toml}" --min-workers "${MIN_WORKERS:-2}" --max-workers "${MAX_WORKERS:-32}" --log-directory "${WORKER_LOG_DIRECTORY:-furnace-workers}" --walltime "${WORKER_WALLTIME:-02:00:00}" --lifetime-margin "${WORKER_LIFETIME_MARGIN:-10m}" --lifetime-stagger "${WORKER_LIFETIME_STAGGER:-4m}" ${FURNACE_INTERFACE:+--interface "$FURNACE_INTERFACE"} ${SLURM_JOB_PARTITION:+--queue "$SLURM_JOB_PARTITION"}

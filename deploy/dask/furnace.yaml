# Dask settings for furnace-wall workers (read from /etc/dask in the image, or from the
# directory named by DASK_CONFIG). The nanny's default MALLOC_TRIM_THRESHOLD_ of 64 KiB turns
# off glibc's dynamic malloc thresholds, so every array a task allocates is fresh pages to fault
# in: these are the values the dynamic thresholds reach, fixed (pipeline/runner.py sets the same
# for local clusters).
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_MMAP_THRESHOLD_: 33554432
      MALLOC_TRIM_THRESHOLD_: 67108864

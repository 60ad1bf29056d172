# Dask settings for furnace-wall workers (read from /etc/dask in the image, or from the
# directory named by DASK_CONFIG): glibc's malloc settings of pipeline/runner.py's
# WORKER_MALLOC, which local clusters use too. The nanny's default MALLOC_TRIM_THRESHOLD_ of
# 64 KiB hands freed memory back at once, so every array a task allocates is fresh pages for
# the kernel to fault in and zero; a worker instead keeps what it allocates (one arena, no mmap,
# no trimming) and reuses it task after task.
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_ARENA_MAX: 1
      MALLOC_MMAP_MAX_: 0
      MALLOC_TRIM_THRESHOLD_: 4294967296
      MALLOC_TOP_PAD_: 268435456

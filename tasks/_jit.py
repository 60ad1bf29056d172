"""The one numba decorator every kernel in ``tasks`` uses."""

from __future__ import annotations

import numba as nb

#: ``@ngjit`` compiles a nopython kernel that releases the GIL and caches its machine code.
ngjit = nb.njit(nogil=True, cache=True)

#: ``@ngjit_parallel`` is the same with ``prange`` loops run on numba's threads.
ngjit_parallel = nb.njit(nogil=True, cache=True, parallel=True)

#: ``@ngjit_inline`` is ``@ngjit`` for small per-point helpers, inlined into the calling kernels
#: at numba IR level (LLVM does not always inline them, which doubled the time of a pass).
ngjit_inline = nb.njit(nogil=True, cache=True, inline="always")

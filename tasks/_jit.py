"""The numba decorators every kernel in ``tasks`` uses."""

from __future__ import annotations

import numba as nb

#: ``@ngjit`` compiles a nopython kernel that releases the GIL and caches its machine code.
ngjit = nb.njit(nogil=True, cache=True)

#: ``@ngjit_parallel`` is the same with ``prange`` loops run on numba's threads.
ngjit_parallel = nb.njit(nogil=True, cache=True, parallel=True)

#: ``@ngjit_inline`` is ``@ngjit`` for small per-point helpers, inlined into the calling kernels
#: at numba IR level (LLVM does not always inline them, which doubled the time of a pass).
ngjit_inline = nb.njit(nogil=True, cache=True, inline="always")

#: ``@ngjit_ieee`` is ``@ngjit`` with IEEE division (``x / 0`` is inf or NaN, no check): numba's
#: default tests every divisor, and that branch keeps LLVM from vectorising a loop that divides.
#: Only for loops written to vectorise (no early exits), whose divisors cannot be zero.
ngjit_ieee = nb.njit(nogil=True, cache=True, error_model="numpy")

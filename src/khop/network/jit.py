"""numba compilation for every kernel of khop: once per function and process, cached on disk.

``cache=True`` keeps the machine code on disk between processes (next to the
source, or numba's user cache directory where that is read-only); no
fastmath, so that each kernel's arithmetic is its plain Python's, operation
for operation, and its floats numpy's.  Callers decide whether numba runs at
all (``KHOP_KERNEL``, the sizes from which it pays) and import it only then.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["compiled"]

_COMPILED: dict = {}


def compiled(function: Callable) -> Callable:
    """``function`` compiled by numba (``nogil``), once per process.

    Raises
    ------
    ImportError
        Where numba is not installed: callers that may run without it check first.
    """
    if function not in _COMPILED:
        import numba

        try:
            _COMPILED[function] = numba.njit(cache=True, nogil=True)(function)
        except RuntimeError:  # no writable cache directory: compile in every process
            _COMPILED[function] = numba.njit(nogil=True)(function)
    return _COMPILED[function]

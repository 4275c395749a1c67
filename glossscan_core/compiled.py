"""Compiled kernels (numba): one decorator for every per-pixel loop of the project.

:func:`kernel` is ``numba.njit`` without the GIL (``nogil``: the row bands of
:mod:`glossscan_core.parallel` run them on every core), with the machine code cached beside the
package or in numba's user-wide cache. Where neither can be written (a read-only install run by a
user without a writable home, as in the lamp controller's VM test), numba refuses to cache at
import; the kernels then compile on their first call in each process instead (seconds).
"""
from numba import njit


def kernel(**options):
    """``numba.njit(nogil=True, cache=True, **options)``, without the cache where none can be written."""
    def compile_(function):
        try:
            return njit(nogil=True, cache=True, **options)(function)
        except RuntimeError:     # "cannot cache function …: no locator available for file …"
            return njit(nogil=True, **options)(function)
    return compile_

"""Optional compilation of the scalar hot kernels: one Python source, run compiled or not.

A kernel is a plain function of floats and tuples of floats (no objects, no numpy calls but
indexing), written once in Python. :func:`kernel` compiles it with numba (``njit``, cached
on disk next to the source) when numba is installed (the ``fast`` extra), and returns the
function itself otherwise: a companion computer without numba (a fresh ARM image) flies
the very same code, interpreted. numba's compiled function keeps the original as
``py_func``; so does the interpreted one here, so tests can compare the two ways of
running one source on any install (tests/test_kernels.py pins them to identical results).

``NUMBA_DISABLE_JIT=1`` (numba's own switch) runs interpreted with numba installed.
No fast-math: compiled kernels keep IEEE evaluation order, hence the interpreter's results.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

try:
    import numba
except ImportError:  # the onboard process must run without it
    numba = None

__all__ = ["COMPILED", "kernel"]

#: The kernels run compiled (numba installed and not disabled by ``NUMBA_DISABLE_JIT``).
COMPILED = numba is not None and not numba.config.DISABLE_JIT


def kernel(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled by numba if available, else ``fn``; either way ``.py_func`` is ``fn``."""
    if not COMPILED:
        fn.py_func = fn  # type: ignore[attr-defined]
        return fn
    # cache=True: a subprocess (campaign worker, onboard process) loads the machine code
    # compiled by an earlier one instead of compiling for seconds again.
    return numba.njit(cache=True)(fn)

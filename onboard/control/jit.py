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

Cache freshness across files. numba counts a cached function fresh while the one file
that defines it is unchanged, yet a kernel's cached machine code contains every kernel it
calls. A kernel calling another module's kernel (``closed_loop.act_kernel`` calls
``controller._control_law``, which calls ``flatness`` and ``vehicle`` kernels) thus kept
the old callee after the callee's file was edited: the sim silently flew the old filter
or control law. numba documents this limitation ("cache invalidation fails to recognize
changes in symbols defined in a different file"; numba issue #1833, unmerged fix PR
#8396) and has no public option against it. So each kernel gets a cache of its own class
(:func:`_kernel_cache_class`), stamped with numba's stamp plus a sha256 of what its
compiled code reads (:func:`_dependencies_digest`): its bytecode and its callees'
(followed through their calls), and the numbers, strings and tuples they read as
globals, wherever those are defined (``from x import C``: constants are frozen into the
machine code too). All of it from the live code objects, at the first compile or cache
load (when the module's kernels are all defined): no source file is read, as the core does
no file I/O. A change to any of them recompiles the kernel once; unchanged, it loads from
the cache as before (a cold compile of the closed-loop kernels takes ~14 s). Not followed:
a kernel reached other than by a global name (an argument), global arrays.

This uses numba internals (``numba.core.caching.FunctionCache``, ``IndexDataCacheFile``,
the dispatcher's ``_cache``). Should they move or fail, :func:`kernel` warns in one line
and falls back to numba's plain ``cache=True``.
"""

from __future__ import annotations

import functools
import hashlib
import types
import warnings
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
    # Cached: a subprocess (campaign worker, onboard process) loads the machine code
    # compiled by an earlier one instead of compiling for seconds again.
    dispatcher = numba.njit(fn)
    try:
        cache_class = _kernel_cache_class()
    except Exception as exc:  # numba internals changed: numba's own cache, as before
        warnings.warn(f"onboard.control.jit: numba's plain cache for {fn.__qualname__}, "
                      f"not refreshed on edits of its callees' files ({exc!r})", stacklevel=2)
        dispatcher.enable_caching()
    else:
        dispatcher._cache = cache_class(fn)  # what enable_caching() does, with our class
    return dispatcher


# --- what a kernel's compiled code depends on -------------------------------------------

#: Constant types numba freezes into machine code when a kernel reads them as globals.
_FROZEN = (bool, int, float, complex, str, bytes, type(None))


def _names(code: types.CodeType) -> set[str]:
    """Global and attribute names read by ``code`` and the code nested in it."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names(const)
    return names


def _code_text(code: types.CodeType) -> str:
    """What a compile of ``code`` reads of it: bytecode, names and constants, nested code
    too (not its file name or line numbers, which an edit elsewhere in the file moves)."""
    consts = ",".join(_const_text(c) for c in code.co_consts)
    return (f"{code.co_name}|{code.co_argcount}|{code.co_code.hex()}|{code.co_names}|"
            f"{code.co_varnames}|{code.co_freevars}|{consts}")


def _const_text(c: Any) -> str:
    """A code constant, the same in every process (a frozenset's repr follows the hash seed)."""
    if isinstance(c, types.CodeType):
        return _code_text(c)
    if isinstance(c, frozenset):
        return "{" + ",".join(sorted(_const_text(v) for v in c)) + "}"
    if isinstance(c, tuple):
        return "(" + ",".join(_const_text(v) for v in c) + ")"
    return repr(c)


def _value_text(value: Any) -> str | None:
    """A global's value as numba freezes it (numbers, strings, tuples of them), else None."""
    if isinstance(value, _FROZEN):
        return repr(value)
    if isinstance(value, tuple) and all(isinstance(v, _FROZEN) for v in value):
        return repr(value)
    return None


def _dependencies_digest(fn: Callable[..., Any]) -> str:
    """sha256 of what a compile of ``fn`` reads: its code and its callees' (numba
    dispatchers, transitively, also as ``module.kernel``), and the constants they read as
    globals (``from x import C``, ``module.C``), by value. All of it from the live objects:
    no source file is read (the core does no file I/O)."""
    from numba.core.dispatcher import Dispatcher

    parts: list[str] = []
    todo, done = [fn], set()
    while todo:
        f = todo.pop()
        if f in done:
            continue
        done.add(f)
        parts.append(f"{f.__module__}.{f.__qualname__}:{_code_text(f.__code__)}")
        names = _names(f.__code__)
        values = [(n, f.__globals__[n]) for n in sorted(names) if n in f.__globals__]
        values += [(f"<cell {i}>", c.cell_contents) for i, c in enumerate(f.__closure__ or ())]
        seen_modules: set[str] = set()
        while values:
            name, value = values.pop()
            if isinstance(value, Dispatcher):
                todo.append(value.py_func)
            elif isinstance(value, types.ModuleType):
                if value.__name__ not in seen_modules:
                    # ``module.kernel(...)``, ``module.CONSTANT``: the attributes the code names.
                    seen_modules.add(value.__name__)
                    values += [(f"{value.__name__}.{n}", getattr(value, n))
                               for n in sorted(names) if hasattr(value, n)]
            else:
                text = _value_text(value)
                if text is not None:
                    parts.append(f"{f.__module__} {name}={text}")
    return hashlib.sha256("\n".join(sorted(parts)).encode()).hexdigest()


# --- the cache --------------------------------------------------------------------------

@functools.cache
def _kernel_cache_class() -> type:
    """numba's ``FunctionCache`` (locator, index and data files unchanged) with the index
    stamped by :func:`_dependencies_digest` as well as by numba's stamp of the defining file. A
    stamp mismatch empties the index, as numba does for an edit of that file."""
    from numba.core.caching import FunctionCache, IndexDataCacheFile

    class KernelCache(FunctionCache):
        # Stamped at the first load or save, not at decoration: the kernel's callees may
        # be defined after it.
        _stamped = False

        def _restamp(self) -> None:
            if self._stamped:
                return
            self._stamped = True
            try:
                stamp = (self._impl.locator.get_source_stamp(),
                         _dependencies_digest(self._py_func))
                self._cache_file = IndexDataCacheFile(
                    cache_path=self._cache_path, filename_base=self._impl.filename_base,
                    source_stamp=stamp)
            except Exception as exc:  # numba's own stamp, as with cache=True
                warnings.warn(f"onboard.control.jit: numba's plain cache for "
                              f"{self._py_func.__qualname__} ({exc!r})", stacklevel=1)

        def load_overload(self, sig: Any, target_context: Any) -> Any:
            self._restamp()
            return super().load_overload(sig, target_context)

        def save_overload(self, sig: Any, data: Any) -> None:
            self._restamp()
            super().save_overload(sig, data)

    return KernelCache

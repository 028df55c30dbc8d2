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
(:func:`_kernel_cache_class`), stamped with numba's stamp plus a sha256 of every source
file its compiled code reads: its own, its callees' (followed through their calls), and
those its global names are imported from (``from x import C``: constants are frozen into
the machine code too). The files are found from the code's global names at the first
compile or cache load, when the module's kernels are all defined. An edit of any of them
recompiles the kernel once; unchanged, it loads from the cache as before (a cold compile
of the closed-loop kernels takes ~14 s). Not followed: a kernel reached other than by a
global name (an argument), a constant re-exported through a third module.

This uses numba internals (``numba.core.caching.FunctionCache``, ``IndexDataCacheFile``,
the dispatcher's ``_cache``). Should they move or fail, :func:`kernel` warns in one line
and falls back to numba's plain ``cache=True``.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import os
import sys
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


# --- the files a kernel's compiled code depends on --------------------------------------

#: sha256 of each source file, as first read in this process.
_FILE_DIGESTS: dict[str, str] = {}


def _file_digest(path: str) -> str:
    if path not in _FILE_DIGESTS:
        with open(path, "rb") as f:
            _FILE_DIGESTS[path] = hashlib.sha256(f.read()).hexdigest()
    return _FILE_DIGESTS[path]


def _names(code: types.CodeType) -> set[str]:
    """Global and attribute names read by ``code`` and the code nested in it."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names(const)
    return names


@functools.cache
def _imported_from(module_name: str) -> dict[str, str]:
    """``{name: module}`` of the module's top-level ``from module import name`` statements."""
    path = getattr(sys.modules.get(module_name), "__file__", None) or ""
    if not path.endswith(".py"):
        return {}
    package = sys.modules[module_name].__package__
    with open(path, "rb") as f:
        tree = ast.parse(f.read(), path)
    out = {}
    nodes = list(tree.body)
    while nodes:  # the statements run at import: not those in functions or classes
        node = nodes.pop()
        if isinstance(node, ast.ImportFrom):
            source = importlib.util.resolve_name("." * node.level + (node.module or ""),
                                                 package)
            out.update({a.asname or a.name: source for a in node.names})
        elif not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            nodes.extend(ast.iter_child_nodes(node))
    return out


def _source_files(fn: Callable[..., Any]) -> dict[str, str]:
    """``{module name: source path}`` of every module whose source a compile of ``fn`` reads:
    its own, its callees' (numba dispatchers, transitively), and its global names' origins."""
    from numba.core.dispatcher import Dispatcher

    files: dict[str, str] = {}

    def add(module_name: str) -> None:
        path = getattr(sys.modules.get(module_name), "__file__", None) or ""
        if path.endswith(".py") and os.path.isfile(path):
            files[module_name] = path

    todo, done = [fn], set()
    while todo:
        f = todo.pop()
        if f in done:
            continue
        done.add(f)
        add(f.__module__)
        names = _names(f.__code__)
        imported = _imported_from(f.__module__)
        for name in names & imported.keys():
            add(imported[name])
        values = [f.__globals__[n] for n in names if n in f.__globals__]
        values += [cell.cell_contents for cell in f.__closure__ or ()]
        seen_modules: set[str] = set()
        while values:
            value = values.pop()
            if isinstance(value, Dispatcher):
                todo.append(value.py_func)
            elif isinstance(value, types.ModuleType) and value.__name__ not in seen_modules:
                # ``module.kernel(...)``, ``module.CONSTANT``: the module's file and the
                # attributes the code names.
                seen_modules.add(value.__name__)
                add(value.__name__)
                values += [getattr(value, n) for n in names if hasattr(value, n)]
    return files


def _sources_digest(fn: Callable[..., Any]) -> str:
    files = _source_files(fn)
    lines = "".join(f"{name} {_file_digest(files[name])}\n" for name in sorted(files))
    return hashlib.sha256(lines.encode()).hexdigest()


# --- the cache --------------------------------------------------------------------------

@functools.cache
def _kernel_cache_class() -> type:
    """numba's ``FunctionCache`` (locator, index and data files unchanged) with the index
    stamped by :func:`_sources_digest` as well as by numba's stamp of the defining file. A
    stamp mismatch empties the index, as numba does for an edit of that file."""
    from numba.core.caching import FunctionCache, IndexDataCacheFile

    class KernelCache(FunctionCache):
        # Stamped at the first load or save, not at decoration: the kernel's callees may
        # be defined after it.
        _stamped = False

        def __init__(self, py_func: Callable[..., Any]) -> None:
            super().__init__(py_func)
            # The kernel's own file hashed as it was imported, not as at the first compile.
            try:
                _file_digest(py_func.__code__.co_filename)
            except OSError:
                pass

        def _restamp(self) -> None:
            if self._stamped:
                return
            self._stamped = True
            try:
                stamp = (self._impl.locator.get_source_stamp(), _sources_digest(self._py_func))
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

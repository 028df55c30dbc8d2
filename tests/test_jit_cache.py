"""numba's disk cache of a kernel is refreshed when a file it depends on is edited.

numba counts a cached function fresh while the file defining it is unchanged, yet the
machine code contains every function it calls: a kernel calling another module's kernel
kept the old callee after that module was edited (numba issue #1833). onboard.control.jit
stamps each kernel's cache with its callees' and imported constants' files as well. Here a
tiny package (``a``: a kernel and a constant; ``b``: a kernel using both) is run in fresh
processes, as campaign workers are, before and after edits of ``a.py`` only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.control import jit

ROOT = Path(__file__).resolve().parents[1]

A = """{decorator}
OFFSET = 0.5


@kernel
def inner(x):
    return x + 1.0
"""

B = """{decorator}
from pkg import a
from pkg.a import OFFSET, inner


@kernel
def outer(x):
    return 2.0 * inner(x) + a.inner(0.0) + OFFSET
"""

KERNEL = "from onboard.control.jit import kernel"
PLAIN = "import numba\nkernel = numba.njit(cache=True)"  # numba's own cache, for contrast

RUN = """import json, time
from pkg import b
t0 = time.perf_counter()
y = b.outer(1.0)
print(json.dumps({"y": y, "hits": len(b.outer.stats.cache_hits),
                  "s": time.perf_counter() - t0}))
"""

pytestmark = pytest.mark.skipif(not jit.COMPILED, reason="numba absent or disabled")


def _package(tmp: Path, decorator: str) -> Path:
    pkg = tmp / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(A.format(decorator=decorator))
    (pkg / "b.py").write_text(B.format(decorator=decorator))
    return pkg / "a.py"


def _run(tmp: Path) -> dict:
    """``b.outer(1.0)`` in a fresh process: its value, cache hits and call time."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_DISABLE_JIT", "NUMBA_CACHE_DIR")}  # in-tree cache, compiled
    env["PYTHONPATH"] = os.pathsep.join([str(tmp), str(ROOT)])
    res = subprocess.run([sys.executable, "-c", RUN], capture_output=True, text=True,
                         env=env, timeout=120, cwd=tmp)
    assert res.returncode == 0, res.stderr
    assert "onboard.control.jit" not in res.stderr  # no fallback to the plain cache
    return json.loads(res.stdout.strip().splitlines()[-1])


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))  # a new size too: no same-stamp ambiguity


def test_a_cached_kernel_follows_edits_of_its_callees_file(tmp_path: Path) -> None:
    a_py = _package(tmp_path, KERNEL)
    first = _run(tmp_path)
    assert (first["y"], first["hits"]) == (2.0 * 2.0 + 1.0 + 0.5, 0)  # compiled
    again = _run(tmp_path)
    assert (again["y"], again["hits"]) == (first["y"], 1)  # loaded from the cache

    _edit(a_py, "return x + 1.0", "return x + 100.0  # edited")
    edited = _run(tmp_path)
    assert (edited["y"], edited["hits"]) == (2.0 * 101.0 + 100.0 + 0.5, 0)  # recompiled
    assert _run(tmp_path)["hits"] == 1  # and cached again

    # A constant imported from the other file is frozen into the machine code too.
    _edit(a_py, "OFFSET = 0.5", "OFFSET = 0.25")
    assert _run(tmp_path)["y"] == 2.0 * 101.0 + 100.0 + 0.25


def test_numba_alone_keeps_the_stale_callee(tmp_path: Path) -> None:
    """Why onboard.control.jit stamps the cache itself: with numba's plain ``cache=True``
    the same edit is not seen. If this fails, numba tracks callees' files itself (numba
    PR #8396) and jit's own stamp may go."""
    a_py = _package(tmp_path, PLAIN)
    assert _run(tmp_path)["y"] == 5.5
    _edit(a_py, "return x + 1.0", "return x + 100.0  # edited")
    stale = _run(tmp_path)
    assert (stale["y"], stale["hits"]) == (5.5, 1)

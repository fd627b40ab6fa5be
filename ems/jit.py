"""Numba, imported once with the project's threading layer.

Numba's OpenMP layer leaves its threads spinning after each kernel call, which slowed the torch work that
followed in the same process by up to 10x on 2 cores (DP after a study, DQN after tabular runs); the
workqueue layer runs the kernels as fast and sleeps between calls. A user's own choice is kept. Every
module with a Numba kernel (``ems.dp``, ``agents.fused``) imports numba from here.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import types
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numba  # noqa: E402

__all__ = ["compile_notice", "is_compiled", "numba", "stamp_dependencies", "with_globals"]


def is_compiled(*kernels) -> bool:
    """Whether every Numba kernel has a machine-code version at hand: compiled in this process, or in the
    on-disk cache for the current source (Numba's cache index; False when that cannot be read)."""
    for k in kernels:
        if k.signatures:
            continue
        try:
            if not k._cache._cache_file._load_index():  # noqa: SLF001 - Numba has no public query for this
                return False
        except Exception:  # noqa: BLE001 - any failure means "unknown": say so by compiling with the notice
            return False
    return True


@contextlib.contextmanager
def compile_notice(what: str, *kernels):
    """Tell the user, on stderr, that ``what`` is being compiled (the first call on a fresh install takes up to
    a minute or two), with a seconds counter on a terminal; silent when the kernels are cached."""
    if is_compiled(*kernels):
        yield
        return
    import sys
    import threading
    import time

    stream = sys.stderr
    print(f"ems: compiling {what} (once per install, cached afterwards; `make install` does it ahead)",
          file=stream, flush=True)
    stop = threading.Event()
    t0 = time.perf_counter()

    def tick():
        while not stop.wait(1.0):
            print(f"\r  compiling ... {time.perf_counter() - t0:.0f} s", end="", file=stream, flush=True)

    ticker = threading.Thread(target=tick, daemon=True) if stream.isatty() else None
    if ticker is not None:
        ticker.start()
    try:
        yield
    finally:
        stop.set()
        if ticker is not None:
            ticker.join()
            print("\r", end="", file=stream)
        print(f"ems: compiled {what} in {time.perf_counter() - t0:.0f} s", file=stream, flush=True)


def stamp_dependencies(kernels, modules) -> None:
    """Make each cached kernel's on-disk cache depend on the source files of ``modules`` too (the twins it
    inlines from them): Numba checks only the kernel's own file before reusing its machine code. Without Numba's
    cache internals, caching stays as Numba made it. (``agents.fused`` keeps its own copy of this.)"""
    digest = hashlib.sha256()
    for m in modules:
        digest.update(Path(m.__file__).read_bytes())
    for kernel in kernels:
        try:
            cache_file = kernel._cache._cache_file  # noqa: SLF001 - Numba has no public hook for this
            cache_file._source_stamp = (cache_file._source_stamp, digest.hexdigest())
        except AttributeError:
            pass


def with_globals(fn, **names):
    """A copy of the plain function ``fn`` whose global ``names`` are replaced (by their compiled versions, so
    that Numba compiles ``fn`` calling them: the plain originals cannot be called from compiled code)."""
    scope = dict(fn.__globals__)
    scope.update(names)
    clone = types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__, fn.__closure__)
    clone.__qualname__, clone.__doc__, clone.__module__ = fn.__qualname__, fn.__doc__, fn.__module__
    return clone

"""The C allocator's settings for tensor work: keep freed buffers in the heap (glibc).

glibc's malloc serves a request above its mmap threshold with a fresh ``mmap`` and unmaps it
on ``free``; the first write to each of its pages is then a page fault. Planning and training
allocate and free buffers of a few hundred KB to a few MB for every op (a tree depth's
activations, a batch's attention), just above the threshold it settles on, so a large share
of their CPU time went to page faults (``benchmarks/plan.py``'s ``allocator`` entry: the
settings make the planner 1.02-1.15x faster, the same plans; ``tests/test_allocator.py``
counts the faults). PyTorch's CPU tuning guide recommends a caching allocator (jemalloc,
tcmalloc) for the same reason; this is the same effect with glibc's own knobs, no new library:

- ``M_MMAP_THRESHOLD`` = 32 MiB (glibc's maximum): buffers below it come from the heap and are
  reused after ``free``;
- ``M_TRIM_THRESHOLD`` = 1 GiB: free memory at the top of the heap is kept for the next
  allocation instead of being returned to the kernel after every large ``free``.

Setting either fixes both (glibc then stops adapting them), which is why both are set: the
trim threshold alone makes every buffer an ``mmap`` again and planning twice as slow
(measured). Memory that is kept is returned by :func:`release_free_memory`
(``malloc_trim``), which the stage runner calls before it resets the peak-RSS mark, so a
stage's recorded peak is its own. Elsewhere (macOS, musl, Windows) nothing is changed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 1024 * 1024 * 1024


@functools.cache
def _glibc():
    """The C library when it is glibc (it has ``mallopt`` and ``malloc_trim``), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return lib if hasattr(lib, "gnu_get_libc_version") and hasattr(lib, "mallopt") else None


@functools.cache
def tune_allocator() -> bool:
    """Set the two thresholds (module docstring) once per process; True where they are set.
    Safe to call again (the second call does nothing)."""
    lib = _glibc()
    if lib is None:
        return False
    return bool(lib.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        lib.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )


def release_free_memory() -> bool:
    """Return the heap's free memory to the kernel (``malloc_trim(0)``); False where glibc is
    not the allocator."""
    lib = _glibc()
    if lib is None:
        return False
    lib.malloc_trim(ctypes.c_size_t(0))
    return True

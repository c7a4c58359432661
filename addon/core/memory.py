"""Keep freed memory for reuse by large computations (glibc only; elsewhere a no-op).

Why: glibc's ``malloc`` serves every block above 32 MB (and, until it adapts, above
128 KB) with a fresh ``mmap`` and gives it back with ``munmap`` when numpy frees it.
Each new temporary array then pays its page faults before its first use: measured here,
a fresh 48 MB array costs 18.7 ms to fill against 5.9 ms for a reused one, and at a
million vertices the kernels make hundreds of such temporaries. Inside
:func:`reuse_freed_memory` big blocks come from the heap and freed ones stay there for
the next temporary.

On leaving, blocks above 32 MB are ``mmap``'ed again, but the freed heap is *kept* for the next
call until :func:`return_freed_memory` gives it back to the system (meanwhile glibc does not
trim the heap on its own either, for anyone's frees). Returning it after every call made the
next one fault its pages in again, and on this VM that was not only slow but erratic: numpy
asks for huge pages, and refaulting them cost 0.1 s in one call and 1–1.9 s of kernel time
in another (a 1M-vertex curvature call: 0.25 s or 1.2 s for the same sums). The Blender
layer returns the memory when a file loads, when Lapis is disabled and, in Blender's UI,
after a short idle time.

Other allocators (macOS, Windows, a Blender built with jemalloc, musl) are left alone.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import sys
import threading

__all__ = ["reuse_freed_memory", "return_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Heap blocks of any size a mesh needs; large enough that nothing numpy allocates is mmap'ed.
_LARGE = 1 << 30
# What to leave behind. Setting either threshold switches glibc's own adjustment off for the rest of
# the process (``man mallopt``), so its defaults (128 KB, growing with the blocks freed) cannot come
# back: 128 KB fixed made every numpy temporary above it an mmap, 4 MB ones 4x slower for everyone in
# the process. These are where glibc's adjustment ends for a process that frees big blocks (its
# DEFAULT_MMAP_THRESHOLD_MAX on 64-bit, and the trim threshold it sets beside it, twice that).
_LEFT_MMAP_THRESHOLD = 32 * 1024 * 1024
_LEFT_TRIM_THRESHOLD = 2 * _LEFT_MMAP_THRESHOLD

_lock = threading.Lock()
_depth = 0


def _load_glibc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt, malloc_trim = libc.mallopt, libc.malloc_trim
        ctypes.CDLL(None).gnu_get_libc_version  # noqa: B018 - glibc, not musl
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    malloc_trim.argtypes, malloc_trim.restype = (ctypes.c_size_t,), ctypes.c_int
    return mallopt, malloc_trim


_glibc = _load_glibc()


@contextlib.contextmanager
def reuse_freed_memory():
    """Context manager: inside it, freed numpy arrays are reused instead of returned to the system.

    Re-entrant and thread-safe. The outermost use restores ``mmap`` for big blocks on leaving
    and keeps the freed heap for the next use, until :func:`return_freed_memory`. Results do
    not depend on it; only the time spent in page faults does.
    """
    global _depth
    if _glibc is None:
        yield
        return
    mallopt, malloc_trim = _glibc
    with _lock:
        _depth += 1
        if _depth == 1:
            # Both succeed or the allocator simply keeps its previous behavior.
            mallopt(_M_MMAP_THRESHOLD, _LARGE)
            mallopt(_M_TRIM_THRESHOLD, _LARGE)
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                mallopt(_M_MMAP_THRESHOLD, _LEFT_MMAP_THRESHOLD)
                # _M_TRIM_THRESHOLD stays large: the freed heap is kept (see the module's doc).


def return_freed_memory():
    """Give the heap's free pages back to the system (``malloc_trim``) and let glibc trim it
    again (above 64 MB free at its top, where its own adjustment would have ended); a no-op inside
    :func:`reuse_freed_memory`, and off glibc.

    Arrays made inside :func:`reuse_freed_memory` live on the heap, and freeing them returns
    their pages only to the heap: measured here, 0.65 GB of a 1M-vertex mesh's kept
    connectivity stayed resident after it was dropped, until this call.
    """
    if _glibc is None:
        return
    mallopt, malloc_trim = _glibc
    with _lock:
        if _depth == 0:
            mallopt(_M_TRIM_THRESHOLD, _LEFT_TRIM_THRESHOLD)
            malloc_trim(0)

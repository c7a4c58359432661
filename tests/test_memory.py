"""addon.core.memory: the allocator setting is scoped, re-entrant and changes no result."""

import sys
import threading

import numpy as np
import pytest

from addon.core import memory
from addon.core.memory import reuse_freed_memory


def test_glibc_is_found_on_linux():
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc only")
    assert memory._glibc is not None


def test_nesting_restores_mmap_once_and_keeps_the_freed_heap(monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "_glibc", (lambda p, v: calls.append((p, v)) or 1,
                                           lambda pad: calls.append(("trim", pad)) or 1))
    with reuse_freed_memory():
        with reuse_freed_memory():
            assert memory._depth == 2
        assert len(calls) == 2
    assert memory._depth == 0
    # Blocks above 32 MB are mmap'ed again; the heap is not trimmed: the next call reuses it.
    assert calls == [(memory._M_MMAP_THRESHOLD, memory._LARGE), (memory._M_TRIM_THRESHOLD, memory._LARGE),
                     (memory._M_MMAP_THRESHOLD, memory._LEFT_MMAP_THRESHOLD)]
    memory.return_freed_memory()
    assert calls[3:] == [(memory._M_TRIM_THRESHOLD, memory._LEFT_TRIM_THRESHOLD), ("trim", 0)]


def test_after_leaving_mid_sized_blocks_still_come_from_the_heap():
    """glibc stops adjusting its mmap threshold once it is set: left at its 128 KB default, every
    later block above it (4 MB numpy temporaries of Blender or another add-on) was an mmap, 4x
    slower to fill. A 4 MB block freed and asked for again must come back from the heap."""
    import ctypes

    if memory._glibc is None:
        pytest.skip("glibc only")
    libc = ctypes.CDLL("libc.so.6")
    if not hasattr(libc, "mallinfo2"):
        pytest.skip("glibc < 2.33: no mallinfo2")

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                          "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

    libc.mallinfo2.restype = MallInfo2
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    with reuse_freed_memory():
        np.ones(1 << 20).sum()
    memory.return_freed_memory()
    size = 4 << 20
    libc.free(libc.malloc(size))
    mapped = libc.mallinfo2().hblks
    block = libc.malloc(size)
    try:
        assert libc.mallinfo2().hblks == mapped
    finally:
        libc.free(block)


def test_restored_after_an_exception():
    with pytest.raises(RuntimeError):
        with reuse_freed_memory():
            raise RuntimeError("boom")
    assert memory._depth == 0


def test_results_do_not_depend_on_it():
    rng = np.random.default_rng(1)
    a = rng.random(5_000_000)
    expected = np.sqrt(a) * 2.0 + a
    results = []

    def work():
        with reuse_freed_memory():
            for _ in range(3):
                results.append(np.sqrt(a) * 2.0 + a)

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert memory._depth == 0
    assert len(results) == 6 and all(np.array_equal(r, expected) for r in results)


def _resident_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def test_memory_freed_after_leaving_goes_back_to_the_system():
    """Arrays made inside reuse_freed_memory live on the heap; freed later (the kept connectivity,
    when a file loads), their pages stay resident until return_freed_memory."""
    if memory._glibc is None or not sys.platform.startswith("linux"):
        pytest.skip("glibc only")
    size = 200 << 20
    with reuse_freed_memory():
        big = [np.ones(size // 8 // 4) for _ in range(4)]
        pinned = np.ones(1 << 17)  # 1 MB on the heap above the big arrays: its top cannot just shrink
    before = _resident_bytes()
    del big
    still = _resident_bytes()
    memory.return_freed_memory()
    after = _resident_bytes()
    assert pinned.sum() == 1 << 17
    assert before - still < 0.1 * size, (before, still)  # freed, but still resident
    assert still - after > 0.9 * size, (still, after)


def test_return_freed_memory_waits_while_memory_is_reused(monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "_glibc", (lambda p, v: 1, lambda pad: calls.append(pad) or 1))
    with reuse_freed_memory():
        memory.return_freed_memory()
        assert calls == []
    assert calls == []  # kept on leaving
    memory.return_freed_memory()
    assert calls == [0]


def _minor_faults():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def test_the_next_call_reuses_the_kept_memory_without_page_faults():
    """What keeping the freed heap is for: a second call's big temporaries need no new pages."""
    if memory._glibc is None or not sys.platform.startswith("linux"):
        pytest.skip("glibc only")
    size = 64 << 20
    memory.return_freed_memory()

    def call():
        with reuse_freed_memory():
            faults = _minor_faults()
            a = np.ones(size // 8)
            a += 1.0
            return _minor_faults() - faults

    try:
        first = call()
        second = call()
    finally:
        memory.return_freed_memory()
    assert first > 1000 or first > 10 * max(second, 1), first  # 4 KB pages, or huge pages
    assert second < 0.1 * first, (first, second)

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


def test_nesting_restores_the_defaults_once(monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "_glibc", (lambda p, v: calls.append((p, v)) or 1,
                                           lambda pad: calls.append(("trim", pad)) or 1))
    with reuse_freed_memory():
        with reuse_freed_memory():
            assert memory._depth == 2
        assert ("trim", 0) not in calls
    assert memory._depth == 0
    assert calls == [(memory._M_MMAP_THRESHOLD, memory._LARGE), (memory._M_TRIM_THRESHOLD, memory._LARGE),
                     (memory._M_TRIM_THRESHOLD, memory._DEFAULT_TRIM_THRESHOLD),
                     (memory._M_MMAP_THRESHOLD, memory._DEFAULT_MMAP_THRESHOLD), ("trim", 0)]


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
    assert calls == [0]  # once, on leaving
    memory.return_freed_memory()
    assert calls == [0, 0]

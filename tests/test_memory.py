"""slam.memory: freed heap pages handed back to the OS (what lowers a long run's fusion peak;
the figure itself is the benchmark's, benchmarks/realtime.py, not a test's)."""

from __future__ import annotations

import ctypes.util

import slam.memory as memory


def test_malloc_trim_is_found_and_called_on_this_glibc_machine():
    memory._malloc_trim.cache_clear()
    assert memory._malloc_trim() is not None      # Linux with glibc, as CI is
    assert memory.return_freed_memory() is True


def test_without_malloc_trim_it_does_nothing_and_says_so(monkeypatch):
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    memory._malloc_trim.cache_clear()
    try:
        assert memory._malloc_trim() is None
        assert memory.return_freed_memory() is False
    finally:
        memory._malloc_trim.cache_clear()

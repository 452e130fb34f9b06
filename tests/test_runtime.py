"""Run-time settings of the sharded stages."""

import platform

import pytest

from laptnet_cli import runtime


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_keep_freed_memory_sets_glibc_malloc_thresholds():
    import ctypes

    assert runtime.keep_freed_memory() is True
    # mallopt refuses (returns 0) an mmap threshold above glibc's maximum: ours is within it
    assert ctypes.CDLL(None).mallopt(-3, runtime.MMAP_THRESHOLD) == 1


def test_keep_freed_memory_without_mallopt_changes_nothing(monkeypatch):
    import ctypes

    class NoMallopt:
        def __init__(self, _name):
            pass

    monkeypatch.setattr(ctypes, "CDLL", NoMallopt)
    assert runtime.keep_freed_memory() is False

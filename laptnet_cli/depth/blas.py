"""One BLAS thread for the depth projection's float32 cull (and, for the benchmarks, anywhere).

The depth projection's float32 cull is one small product per sweep, ``(24, 4) @ (4, ~35k)``.
numpy's OpenBLAS splits such a product over every core it sees, and its threads spin while they
wait: measured on a 2-core AVX2 AMD EPYC shared with other jobs, the cull took 0.64 ms of CPU
with one thread and 64 ms of CPU (threads spinning) with two; and a ``--workers 2`` run puts two
processes with two BLAS threads each on two cores. The work is split over samples (``--workers``)
instead, so each process keeps one BLAS thread while it computes.

Results do not depend on it: the cull is conservative by a margin far wider than any rounding
difference between BLAS kernels, and the float64 arithmetic that decides every kept point uses
no BLAS at all.

:func:`single_blas_thread` is a context manager that sets every OpenBLAS loaded in the process
to one thread and restores the previous counts on the way out: numpy's, and the copies other
wheels bring (OpenCV's, SciPy's: one process may hold three, and setting the wrong one leaves
numpy's at a thread per core), each found by its exported ``openblas_set_num_threads`` in any of
the names their builds use; a no-op where there is no OpenBLAS.
Use it around a whole run, not a call: switching the count back up per call wakes OpenBLAS's
threads each time (measured: the projection's CPU time 1.2 -> 2.2 ms per sample with a switch
per call). Forked workers inherit the setting; :func:`use_single_blas_thread` sets it in others.
"""

from __future__ import annotations

import ctypes
import functools
from contextlib import contextmanager

#: The names OpenBLAS builds export (plain, 64-bit-integer builds, numpy's scipy-openblas wheels).
_NAMES = [(f"{prefix}openblas_get_num_threads{suffix}", f"{prefix}openblas_set_num_threads{suffix}")
          for prefix in ("scipy_", "") for suffix in ("64_", "", "_64")]


@functools.lru_cache(maxsize=1)
def _openblas() -> tuple:
    """``((get, set), ...)``: the ctypes functions of every OpenBLAS loaded in this process (numpy's,
    and those other wheels bundle: OpenCV's, SciPy's), each once; empty where there is none."""
    import numpy as np

    np.ones((2, 2)) @ np.ones((2, 2))  # numpy's BLAS loaded
    paths = []
    try:
        with open("/proc/self/maps") as f:  # Linux: the shared objects mapped into this process
            for line in f:
                parts = line.split()
                path = parts[-1] if len(parts) >= 6 else ""
                if "blas" in path.lower() and path not in paths:
                    paths.append(path)
    except OSError:
        return ()
    found, seen = [], set()
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _NAMES:
            get, set_ = getattr(lib, get_name, None), getattr(lib, set_name, None)
            if get is None or set_ is None:
                continue
            address = ctypes.cast(set_, ctypes.c_void_p).value
            if address not in seen:  # a symbol found through a library's dependencies: once
                seen.add(address)
                get.restype, get.argtypes = ctypes.c_int, []
                set_.restype, set_.argtypes = None, [ctypes.c_int]
                found.append((get, set_))
    return tuple(found)


def use_single_blas_thread() -> None:
    """Every OpenBLAS at one thread from now on in this process (a worker's setting; nothing restored)."""
    for get, set_ in _openblas():
        if get() != 1:
            set_(1)


@contextmanager
def single_blas_thread():
    """Every OpenBLAS at one thread inside the block, the previous settings restored after it."""
    before = [(get(), set_) for get, set_ in _openblas()]
    for count, set_ in before:
        if count != 1:
            set_(1)
    try:
        yield
    finally:
        for count, set_ in before:
            if count != 1:
                set_(count)

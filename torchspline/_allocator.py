"""glibc malloc settings for the command line: keep freed memory for the next large temporaries.

glibc serves an allocation above its mmap threshold (128 KB at first, raised as large blocks are
freed, to 32 MB at most) by a fresh ``mmap`` and returns it to the system when freed, and it trims
the heap's top above 128 KB. Each new megabyte-sized temporary then costs page faults, one per 4 KB
page as it is first written: in ``torchspline fuse`` on a simulated 60 s recording, reshaping the
tracks' Gram matrices into knot blocks spent 3.9 ms a call on 5.5 MB, against 0.3 ms for the same
copy into memory already mapped. With the threshold at 32 MB and no trimming the heap keeps what it
once held: that recording fused in 13.0-13.7 s against 16.6-17.1 s, its peak memory 0.58 against
0.55 GB (docs/benchmarks.md). The same as ``MALLOC_MMAP_THRESHOLD_=33554432
MALLOC_TRIM_THRESHOLD_=2147483647`` in the environment, which Python API users can set.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
_MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's largest (DEFAULT_MMAP_THRESHOLD_MAX on 64 bits)
_TRIM_THRESHOLD_BYTES = 2**31 - 1  # an int: never trim in practice


def keep_freed_memory() -> bool:
    """Set glibc's mmap threshold to 32 MB and its trim threshold to 2 GB for this process (module
    docstring); whether it did (False off Linux, or without glibc's ``mallopt``)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES))

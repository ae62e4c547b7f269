"""Process-level speed settings for training on a CPU (no effect on what is computed).

`tune_malloc`: glibc returns every large block (a 100+ MB activation) to the OS and faults it back
in on the next step; forbidding mmap'd blocks and heap trimming keeps the pages, which removed
about a third of the training step time here (sys time of page faults). Linux/glibc only; a no-op
elsewhere.

mallopt takes a C int: the trim threshold is the largest one (2 GiB of free heap top before a
trim); a larger Python int would be truncated by ctypes to 0 (a trim on every free: 50k-500k page
faults per training step).
"""
from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_INT_MAX = 2**31 - 1
_done = False


def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL("libc.so.6")
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    return libc


def tune_malloc() -> bool:
    """Keep freed heap pages in this process (see the module docstring) -> whether it was applied."""
    global _done
    if _done or not sys.platform.startswith("linux"):
        return _done
    try:
        libc = _libc()
        _done = bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, _INT_MAX))
    except (OSError, AttributeError):
        _done = False
    return _done

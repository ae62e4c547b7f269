"""Process-level speed settings for training on a CPU (no effect on what is computed).

`tune_malloc`: glibc returns every large block (a 100+ MB activation) to the OS and faults it back
in on the next step; forbidding mmap'd blocks and heap trimming keeps the pages, which removed
about a third of the training step time here (sys time of page faults). Linux/glibc only; a no-op
elsewhere.
"""
from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_done = False


def tune_malloc() -> bool:
    global _done
    if _done or not sys.platform.startswith("linux"):
        return _done
    try:
        libc = ctypes.CDLL("libc.so.6")
        _done = bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 1 << 40))
    except (OSError, AttributeError):
        _done = False
    return _done

"""tfn.perf: the malloc settings really keep freed memory in the process."""
import ctypes
import sys

import pytest

from tfn.perf import tune_malloc


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_freed_large_block_is_neither_unmapped_nor_trimmed():
    """After tune_malloc, a freed 256 MB block stays in the heap: the program break does not move
    back down (exact: sbrk(0) is an address) and a second block of the same size reuses it
    (the break does not grow either). Without the settings glibc mmaps such a block, or trims
    the heap top on free, and the next step faults every page back in."""
    assert tune_malloc()
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.sbrk.restype = ctypes.c_void_p
    libc.sbrk.argtypes = [ctypes.c_long]
    size = 256 << 20
    block = libc.malloc(size)
    assert block
    ctypes.memset(block, 1, size)
    brk_held = libc.sbrk(0)
    libc.free(block)
    assert libc.sbrk(0) == brk_held, "the heap was trimmed on free"
    again = libc.malloc(size)
    try:
        assert libc.sbrk(0) == brk_held, "the freed block was not reused"
    finally:
        libc.free(again)

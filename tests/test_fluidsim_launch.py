"""fluidsim.launch's guards: the short launch path is taken only on the tested Taichi release and
only for kernels it can launch exactly; everything else goes through Taichi's own call, with the
same results."""
import warnings

import numpy as np
import pytest
import taichi as ti

from fluidsim import launch
from fluidsim.launch import FastKernel


@ti.data_oriented
class _Kernels:
    def __init__(self) -> None:
        self.total = ti.field(ti.f32, shape=())

    @ti.kernel
    def scale(self, out: ti.types.ndarray(dtype=ti.f32, ndim=1), n: ti.i32, factor: ti.f32):
        for i in range(n):
            out[i] = factor * i

    @ti.kernel
    def scale_and_print(self, out: ti.types.ndarray(dtype=ti.f32, ndim=1), n: ti.i32):
        for i in range(n):
            out[i] = 2.0 * i
        print("scaled", n)

    @ti.kernel
    def summed(self, n: ti.i32) -> ti.f32:
        s = 0.0
        for i in range(n):
            s += i
        return s


@pytest.fixture
def kernels(world):   # the world fixture initialises Taichi
    return _Kernels()


def test_short_path_matches_taichis_call(kernels):
    """A plain kernel takes the short path after its first (compiling) launch and writes what
    Taichi's own call writes."""
    if not (launch.fast_launch_enabled() and launch.taichi_version_supported()):
        pytest.skip("short path off (FLUIDSIM_FAST_LAUNCH=0 or another Taichi release)")
    fast = FastKernel(kernels.scale)
    assert fast.fast
    out_fast, out_usual = np.zeros(64, np.float32), np.zeros(64, np.float32)
    fast(out_fast, 50, 0.5)      # compiles through Taichi's call
    out_fast[:] = 0
    fast(out_fast, 50, 0.5)      # the short path
    kernels.scale(out_usual, 50, 0.5)
    assert np.array_equal(out_fast, out_usual)
    assert out_fast[49] == pytest.approx(24.5) and out_fast[50] == 0


def test_kernel_with_return_value_uses_taichis_call(kernels):
    """A kernel with a return value is refused at construction and keeps working through Taichi's
    call, its return value included."""
    with_return = FastKernel(kernels.summed)
    assert not with_return.fast
    assert with_return(10) == pytest.approx(45.0)


def test_kernel_with_print_uses_taichis_call(kernels):
    """A kernel with a print is refused after its first launch (Taichi knows of the print once it
    has compiled the kernel) and keeps working through Taichi's call."""
    with_print = FastKernel(kernels.scale_and_print)
    out = np.zeros(8, np.float32)
    for _ in range(2):
        with_print(out, 8)
    assert not with_print.fast
    assert np.array_equal(out, 2.0 * np.arange(8, dtype=np.float32))


def test_another_taichi_release_falls_back_with_one_warning(kernels, monkeypatch):
    """On any release but the tested one the short path is off, one warning says so, and kernels
    still compute their results through Taichi's call."""
    monkeypatch.setattr(launch, "TESTED_TAICHI_VERSION", (0, 0, 0))
    monkeypatch.setattr(launch, "_version_warned", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first, second = FastKernel(kernels.scale), FastKernel(kernels.scale)
    messages = [str(w.message) for w in caught if "short launch path is off" in str(w.message)]
    assert len(messages) == 1 and "is not the tested 0.0.0" in messages[0]
    assert not first.fast and not second.fast
    out = np.zeros(16, np.float32)
    for _ in range(2):
        first(out, 16, 3.0)
    assert np.array_equal(out, 3.0 * np.arange(16, dtype=np.float32))


def test_version_gate_is_exact(monkeypatch):
    monkeypatch.setattr(launch, "_version_warned", True)   # (its warning is tested above)
    assert launch.taichi_version_supported(launch.TESTED_TAICHI_VERSION)
    major, minor, patch = launch.TESTED_TAICHI_VERSION
    assert not launch.taichi_version_supported((major, minor, patch + 1))

"""fluidsim's CPU thread pool (fluidsim.cpu_pool): it runs Taichi's parallel loops, correctly and
with the same results as Taichi's own pool; its settings are checked."""
import ctypes
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import taichi as ti

from fluidsim import cpu_pool

from test_fluidsim_physics import _scripted_run


def _pool_or_skip():
    if cpu_pool.pool_kind() != "fluidsim":
        pytest.skip("FLUIDSIM_CPU_POOL=taichi")
    if cpu_pool.active() is None:
        pytest.fail("fluidsim's CPU pool is not active (see the RuntimeWarning of fluidsim.cpu_pool)")


@ti.kernel
def _fill(out: ti.types.ndarray(dtype=ti.i32, ndim=1), n: ti.i32, salt: ti.i32):
    for i in range(n):
        out[i] = 7 * i + salt
    for i in range(n):  # a second loop of the same kernel, right behind the first
        out[i] += 1


def test_pool_runs_every_block_once(world):
    """Loops of 1 to 100k items, run back to back and after pauses longer than the workers' spin
    (so that they sleep and are woken): every item is written exactly once per loop, and the loops
    go through the pool (its call counter), some with a sleeping worker woken (its wake counter)."""
    _pool_or_skip()
    before = cpu_pool.stats()
    for rep in range(3):
        for n in (1, 2, 511, 512, 513, 4096, 5001, 100_000):
            out = np.full(n, -1, np.int32)
            _fill(out, n, rep)
            assert np.array_equal(out, 7 * np.arange(n, dtype=np.int32) + rep + 1), (rep, n)
            if rep == 1:
                time.sleep(2 * cpu_pool.active()["spin_us"] * 1e-6 + 0.002)
    after = cpu_pool.stats()
    assert after["calls"] - before["calls"] >= 3 * 8 * 2
    # Taichi cut the 100k loops into one block per Taichi thread (cpu_pool.BLOCKS_PER_THREAD)
    big = np.zeros(100_000, np.int32)
    last = cpu_pool.stats()
    _fill(big, len(big), 0)
    now = cpu_pool.stats()
    assert (now["blocks"] - last["blocks"]) == 2 * cpu_pool.taichi_threads()
    if cpu_pool.active()["workers"] > 0:
        assert after["jobs"] > before["jobs"]
        assert after["wakes"] > before["wakes"]


_TASK = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_int)


def test_pool_shares_and_steals_blocks_directly(world):
    """The pool's parallel_for called directly (a Python task through ctypes): every block of loops
    of 2 to 70000 blocks runs exactly once, also when the worker sleeps at the start (the caller
    then runs its own share and takes the worker's); a worker takes part in the shared loops;
    a loop of more than 65535 blocks (the ticket's 16-bit field) runs on the caller alone."""
    _pool_or_skip()
    lib = cpu_pool._lib
    workers = cpu_pool.active()["workers"]
    runs, threads = [], set()

    @_TASK
    def task(context, thread_id, block):
        runs.append(block)
        threads.add(thread_id)

    parallel_for = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, _TASK)(
        lib.fluidsim_parallel_for_address())
    for splits in (2, 3, 12, 13, 1000, 65535, 70000):
        for asleep in (False, True):
            if asleep:
                time.sleep(2 * cpu_pool.active()["spin_us"] * 1e-6 + 0.002)
            runs.clear()
            threads.clear()
            parallel_for(None, splits, 0, None, task)
            assert sorted(runs) == list(range(splits)), (splits, asleep)
            if splits > 65535:
                assert threads == {0}
            else:
                assert threads <= set(range(workers + 1))
    if workers:
        seen = set()
        for _ in range(20):   # the worker joins a long loop (each block holds the GIL briefly)
            threads.clear()
            parallel_for(None, 2000, 0, None, task)
            seen |= threads
        assert workers in seen and seen - {workers}  # the caller (id `workers`) and a worker


def test_pool_results_match_taichi_pool(world):
    """A scene (moving cup, water, ball) run on fluidsim's pool and on Taichi's is bit-identical:
    every block of a loop writes its own particles' slots whichever thread runs it."""
    _pool_or_skip()
    calls = cpu_pool.stats()["calls"]
    ours = _scripted_run(world, steps=20)
    assert cpu_pool.stats()["calls"] > calls
    with cpu_pool.taichi_pool():
        calls = cpu_pool.stats()["calls"]
        theirs = _scripted_run(world, steps=20)
        assert cpu_pool.stats()["calls"] == calls  # nothing went through fluidsim's pool
    for u, v in zip(ours, theirs):
        assert np.array_equal(u, v)


@pytest.mark.parametrize("name,value,read,message", [
    ("FLUIDSIM_CPU_POOL", "openmp", "pool_kind", "FLUIDSIM_CPU_POOL must be 'fluidsim' or 'taichi', got 'openmp'"),
    ("FLUIDSIM_CPU_POOL_SPIN_US", "-1", "spin_microseconds", "FLUIDSIM_CPU_POOL_SPIN_US must be an integer >= 0, got '-1'"),
    ("FLUIDSIM_CPU_POOL_SPIN_US", "fast", "spin_microseconds", "FLUIDSIM_CPU_POOL_SPIN_US must be an integer >= 0, got 'fast'"),
    ("FLUIDSIM_CPU_THREADS", "0", "pool_threads", "FLUIDSIM_CPU_THREADS must be an integer >= 1, got '0'"),
])
def test_pool_settings_are_checked(monkeypatch, name, value, read, message):
    """A bad setting raises an error that names the variable and the value."""
    monkeypatch.setenv(name, value)
    with pytest.raises(ValueError, match=message):
        getattr(cpu_pool, read)()


def test_without_a_compiler_taichi_pool_runs_with_a_warning(tmp_path):
    """No C compiler (and no cached build): a RuntimeWarning names the cause, Taichi's pool runs the
    loops, and the world still steps."""
    code = ("import warnings; warnings.simplefilter('always')\n"
            "from fluidsim import World, cpu_pool\n"
            "w = World(); w.add_fluid_block((-0.05, 0.02, -0.05), (0.05, 0.1, 0.05)); w.step()\n"
            "print('ACTIVE', cpu_pool.active(), cpu_pool.stats()['calls'])\n")
    env = dict(os.environ, CC=str(tmp_path / "no-such-cc"), FLUIDSIM_CACHE=str(tmp_path / "cache"),
               FLUIDSIM_CPU_POOL="fluidsim")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "ACTIVE None 0" in done.stdout
    assert "fluidsim's CPU thread pool is off (cannot build cpu_pool.c" in done.stderr

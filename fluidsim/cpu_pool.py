"""fluidsim's thread pool for Taichi's CPU parallel loops: the caller works too, idle workers spin
briefly before they sleep (`cpu_pool.c`).

Why: Taichi's own pool wakes sleeping worker threads for every parallel loop and puts the caller to
sleep until they finish: two thread wake-ups per loop, 40-80 us on a 2-vCPU VM, and a PBF substep
has 12 parallel loops (192 per env step). With this pool a loop that follows another within the
spin window starts at once; measured on the bench scene (`tools.bench_sim`, alternating processes):
the fixed cost of an env step 12-21 -> 4.5-7 ms, 5k particles 0.96-1.23e6 -> 1.32-1.67e6
particle-substeps/s; `python -m tools.bench sim` also times 5k on Taichi's pool in the same
process (`taichi_pool()`): 1.2-2.1x slower. Results are bit-identical (tested): every block of a
loop computes what it would on any thread.

Each thread first runs its own share of a loop's blocks (the same share every loop, so a core
keeps working on the particles whose data its cache holds), then helps with the others'. Against
all threads taking blocks from one shared run: 2-6% less time per inner step at 5k (same process,
alternating every 4 inner steps, median ratio of 0.941-0.980 over 3 runs of 400 steps).

How: for every parallel loop, Taichi 1.7's LLVM runtime calls the function pointer
`LLVMRuntime.parallel_for` (range, struct and mesh for alike). `install` builds `cpu_pool.c` with
the system C compiler (once, cached: `fluidsim.native_build`), finds this process's LLVMRuntime
and points `parallel_for` at the pool. The LLVMRuntime is found through a probe kernel's launch:
its launch context holds the RuntimeContext that the launch filled, whose second field is the
runtime. Every step is checked: the pointer that is replaced must point into Taichi's own library,
and the probe kernel, run again, must go through the pool and compute the right values; otherwise
the old pointer is put back and a warning says the pool is off (as it does without a compiler).

Settings: FLUIDSIM_CPU_POOL=taichi keeps Taichi's pool; FLUIDSIM_CPU_THREADS threads in all (the
caller and the workers; default: one per core); FLUIDSIM_CPU_POOL_SPIN_US how long an idle worker
spins before it sleeps (default 300: a substep's kernels follow each other within it, the gap
between env steps mostly not). One worker per extra core: two workers on this 2-vCPU machine were
slower (1.05-1.17e6 against 1.41-1.59e6 at 5k), spinning threads then compete for the vCPUs.
"""
import contextlib
import ctypes
import os
import struct
import warnings

import numpy as np
import taichi as ti
from taichi.lang import impl

from .native_build import build_shared_library, cache_dir

# Byte offsets in Taichi 1.7's runtime structs (taichi/_lib/runtime/runtime_x64.bc):
# RuntimeContext {arg_buffer, runtime, cpu_thread_id, result_buffer}; LLVMRuntime fields 9 and 10.
CONTEXT_RUNTIME_OFFSET = 8
RUNTIME_THREAD_POOL_OFFSET = 8280
RUNTIME_PARALLEL_FOR_OFFSET = 8288
DEFAULT_SPIN_US = 300
MAX_WORKERS = 64     # MAX_WORKERS of cpu_pool.c: more cores than that run 64 workers
BLOCKS_PER_THREAD = 6
"""Blocks per parallel loop and pool thread. Taichi cuts a CPU range-for into as many blocks as its
own pool has threads (its adaptive block size), so with this pool Taichi is started with
BLOCKS_PER_THREAD x `pool_threads()` threads (idle ones: this pool runs the blocks). Claiming a
block is cheap here, and more, smaller blocks leave less idle time at a loop's end: summed over a
5k-particle substep's parallel loops, the loops' fastest times were 3.12-3.19 ms with 6 blocks per
thread against 3.27-3.36 ms with 3 (Taichi's kernel profiler, alternating processes); fixed blocks
of 128 or 256 particles, 3.37-3.43 ms."""
PROBE_ITEMS = 4096   # several blocks: Taichi's CPU range-for makes one per Taichi pool thread

_SOURCE_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cpu_pool.c")
_active: dict | None = None
_lib = None
_switch: dict = {}   # the runtime's parallel_for slot and the two values it can hold
_loaded: dict = {}   # the library ("lib"), or why it is missing ("why")


def pool_kind() -> str:
    """'fluidsim' (default) or 'taichi', from FLUIDSIM_CPU_POOL."""
    kind = os.environ.get("FLUIDSIM_CPU_POOL", "fluidsim")
    if kind not in ("fluidsim", "taichi"):
        raise ValueError(f"FLUIDSIM_CPU_POOL must be 'fluidsim' or 'taichi', got {kind!r}")
    return kind


def _int_setting(name: str, default: int, minimum: int) -> int:
    text = os.environ.get(name) or str(default)
    try:
        value = int(text)
    except ValueError:
        value = minimum - 1
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {text!r}")
    return value


def pool_threads() -> int:
    """Threads of fluidsim's pool, the caller included: FLUIDSIM_CPU_THREADS, else one per core."""
    return _int_setting("FLUIDSIM_CPU_THREADS", os.cpu_count() or 1, 1)


def spin_microseconds() -> int:
    """How long an idle worker spins before it sleeps: FLUIDSIM_CPU_POOL_SPIN_US, else 300."""
    return _int_setting("FLUIDSIM_CPU_POOL_SPIN_US", DEFAULT_SPIN_US, 0)


def taichi_threads() -> int:
    """The thread count to start Taichi with when this pool will run its loops."""
    return BLOCKS_PER_THREAD * pool_threads()


def active() -> dict | None:
    """{'workers', 'spin_us'} of the installed pool, None while Taichi's own pool runs the loops."""
    return None if _active is None else dict(_active)


@contextlib.contextmanager
def taichi_pool():
    """Within the block Taichi's own pool runs the parallel loops (for comparisons in one process;
    nothing changes where fluidsim's pool is not active, or where Taichi's runtime is no longer
    the one it was installed in, e.g. after ti.reset). Not thread-safe: call between launches."""
    if not _switch:
        yield
        return
    with _Memory() as mem:
        current = mem.u64(ctypes.addressof(_switch["slot"]))
    if current != _switch["fluidsim"]:
        yield
        return
    _switch["slot"].value = _switch["taichi"]
    try:
        yield
    finally:
        _switch["slot"].value = _switch["fluidsim"]


def stats() -> dict:
    """Counters of the installed pool: parallel loops called, those shared with workers and their
    blocks (Taichi's tasks), and the loops that had to wake a sleeping worker (all zero without
    the pool)."""
    if _lib is None:
        return {"calls": 0, "jobs": 0, "blocks": 0, "wakes": 0}
    return {"calls": _lib.fluidsim_pool_calls(), "jobs": _lib.fluidsim_pool_jobs(),
            "blocks": _lib.fluidsim_pool_blocks(), "wakes": _lib.fluidsim_pool_wakes()}


def install() -> bool:
    """Run Taichi's CPU parallel loops on fluidsim's pool (after ti.init on the CPU with
    `taichi_threads()` threads; once per process). Returns whether the pool is active; on failure
    warns and leaves Taichi's pool."""
    global _active, _lib
    if _active is not None:
        return True
    threads, spin_us = pool_threads(), spin_microseconds()
    if not prepare():
        return False
    lib = _loaded["lib"]
    probe = _Probe()
    try:
        runtime = probe.find_runtime()
    except OSError as exc:
        return _off(f"cannot read this process's memory map: {exc}")
    if runtime is None:
        return _off("Taichi's runtime struct is not laid out as in Taichi 1.7")
    with _Memory() as mem:
        old = mem.u64(runtime + RUNTIME_PARALLEL_FOR_OFFSET)
        writable = mem.writable(runtime + RUNTIME_PARALLEL_FOR_OFFSET)
    if old is None or not writable:
        return _off("Taichi's runtime struct is not writable")
    status = lib.fluidsim_pool_start(min(max(threads - 1, 0), MAX_WORKERS), spin_us * 1000)
    if status != 0:
        return _off(f"its workers did not start (status {status})")
    slot = ctypes.c_uint64.from_address(runtime + RUNTIME_PARALLEL_FOR_OFFSET)
    slot.value = lib.fluidsim_parallel_for_address()
    calls = lib.fluidsim_pool_calls()
    if not probe.check() or lib.fluidsim_pool_calls() == calls:
        slot.value = old
        return _off("the probe kernel did not run through it correctly")
    _lib = lib
    _active = {"workers": lib.fluidsim_pool_workers(), "spin_us": spin_us}
    _switch.update(slot=slot, taichi=old, fluidsim=slot.value)
    return True


def prepare() -> bool:
    """Build (or find in the cache) and load the pool's library, before Taichi starts; warns and
    returns False where that is not possible."""
    if "lib" not in _loaded:
        _loaded["lib"] = None
        if not os.path.exists("/proc/self/mem"):
            _loaded["why"] = "it needs Linux"
        else:
            _loaded["lib"] = _load_library()
            if _loaded["lib"] is None:
                from . import native_build
                _loaded["why"] = f"cannot build cpu_pool.c ({native_build.last_error or 'no C compiler'})"
    if _loaded["lib"] is None:
        return _off(_loaded["why"])
    return True


def _off(why: str) -> bool:
    warnings.warn(f"fluidsim.cpu_pool: fluidsim's CPU thread pool is off ({why}); Taichi's pool runs the "
                  "parallel loops, slower per loop. FLUIDSIM_CPU_POOL=taichi selects it without this warning.",
                  RuntimeWarning, stacklevel=3)
    return False


def _load_library():
    with open(_SOURCE_FILE) as f:
        source = f.read()
    path = build_shared_library("cpu_pool", source, cache_dir("FLUIDSIM_CACHE", "fluidsim"),
                                [["-O2", "-pthread"]])
    if path is None:
        return None
    lib = ctypes.CDLL(path)
    lib.fluidsim_parallel_for_address.restype = ctypes.c_void_p
    lib.fluidsim_pool_start.argtypes = [ctypes.c_int, ctypes.c_long]
    lib.fluidsim_pool_workers.restype = ctypes.c_int
    for name in ("fluidsim_pool_calls", "fluidsim_pool_jobs", "fluidsim_pool_blocks", "fluidsim_pool_wakes"):
        getattr(lib, name).restype = ctypes.c_longlong
    return lib


@ti.kernel
def _probe_kernel(out: ti.types.ndarray(dtype=ti.i32, ndim=1), n: ti.i32):
    for i in range(n):
        out[i] = 3 * i + 1


class _Probe:
    """A small parallel kernel, launched through Taichi's internal launch objects so that the
    launch context (and the runtime it points to) can be read afterwards."""

    def __init__(self) -> None:
        self.out = np.zeros(PROBE_ITEMS, np.int32)
        _probe_kernel(self.out, PROBE_ITEMS)   # compiles (or loads) it
        kernel = _probe_kernel._primal
        self.t_kernel = kernel.compiled_kernels[kernel.ensure_compiled(self.out, PROBE_ITEMS)]
        self.prog = impl.get_runtime().prog
        self.data = self.prog.compile_kernel(self.prog.config(), self.prog.get_device_caps(), self.t_kernel)

    def launch(self):
        ctx = self.t_kernel.make_launch_context()
        ctx.set_arg_external_array_with_shape((0,), int(self.out.ctypes.data), self.out.nbytes, self.out.shape, 0)
        ctx.set_arg_int((1,), PROBE_ITEMS)
        self.prog.launch_kernel(self.data, ctx)
        return ctx

    def check(self) -> bool:
        self.out[:] = 0
        self.launch()
        return bool(np.array_equal(self.out, 3 * np.arange(PROBE_ITEMS, dtype=np.int32) + 1))

    def find_runtime(self) -> int | None:
        """Address of the LLVMRuntime: among the first pointers of the launch context's C++ object
        (a pybind11 instance keeps its object's address right after the Python object header), the
        one to a RuntimeContext whose runtime holds Taichi's parallel_for and a thread pool."""
        ctx = self.launch()
        with _Memory() as mem:
            text = mem.taichi_code_ranges()
            builder = mem.u64(id(ctx) + 2 * ctypes.sizeof(ctypes.c_void_p))
            for offset in range(0, 256, 8):
                context = mem.u64(builder + offset) if builder else None
                runtime = mem.u64(context + CONTEXT_RUNTIME_OFFSET) if context else None
                if not runtime:
                    continue
                parallel_for = mem.u64(runtime + RUNTIME_PARALLEL_FOR_OFFSET)
                pool = mem.u64(runtime + RUNTIME_THREAD_POOL_OFFSET)
                if pool and parallel_for and any(lo <= parallel_for < hi for lo, hi in text):
                    return runtime
        return None


class _Memory:
    """Reads of this process's memory through /proc/self/mem: an address that is not mapped gives
    None instead of a crash."""

    def __enter__(self):
        self.fd = os.open("/proc/self/mem", os.O_RDONLY)
        with open("/proc/self/maps") as f:
            self.maps = []
            for line in f:
                fields = line.split()
                lo, hi = (int(v, 16) for v in fields[0].split("-"))
                self.maps.append((lo, hi, fields[1], fields[5] if len(fields) > 5 else ""))
        return self

    def __exit__(self, *exc):
        os.close(self.fd)

    def u64(self, address: int) -> int | None:
        try:
            data = os.pread(self.fd, 8, address)
        except (OSError, OverflowError, ValueError):
            return None
        return struct.unpack("<Q", data)[0] if len(data) == 8 else None

    def writable(self, address: int) -> bool:
        return any(lo <= address < hi and "w" in perms for lo, hi, perms, _ in self.maps)

    def taichi_code_ranges(self) -> list[tuple[int, int]]:
        return [(lo, hi) for lo, hi, perms, path in self.maps if "x" in perms and "taichi_python" in path]

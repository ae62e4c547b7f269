"""Taichi initialisation, once per process: CPU by default, CUDA/GPU by argument or FLUIDSIM_ARCH."""
from __future__ import annotations

import os

import taichi as ti

_initialized_arch: str | None = None

_ARCHS = {"cpu": ti.cpu, "cuda": ti.cuda, "gpu": ti.gpu, "vulkan": ti.vulkan, "metal": ti.metal}


def cpu_threads() -> int:
    """Taichi's CPU thread count: FLUIDSIM_CPU_THREADS if set, else 3 per logical core on machines
    of up to 4 cores, else one per core (Taichi's default).

    Why more threads than cores on small machines: a PBF substep is a dozen parallel loops, each
    cut into one block per Taichi thread; with several blocks per core, a loop is less held up
    when the host pauses one vCPU (docs/performance.md has the measurements). Results do not
    depend on it: every parallel loop writes per-particle slots, and float sums are serial.
    """
    text = os.environ.get("FLUIDSIM_CPU_THREADS", "")
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise ValueError(f"FLUIDSIM_CPU_THREADS must be a positive integer, got {text!r}")
        return value
    cores = os.cpu_count() or 1
    return 3 * cores if cores <= 4 else cores


def init_taichi(arch: str = "cpu") -> str:
    """Initialise Taichi for `arch` (f32, offline kernel cache on) if not done yet; return the arch.

    Taichi has one runtime per process, so a second call with another arch raises.
    """
    global _initialized_arch
    if _initialized_arch is not None:
        if arch != _initialized_arch:
            raise RuntimeError(f"Taichi is already initialised for {_initialized_arch!r} in this process; "
                               f"cannot switch to {arch!r} (use one process per backend)")
        return _initialized_arch
    if arch not in _ARCHS:
        raise ValueError(f"unknown arch {arch!r}; valid: {sorted(_ARCHS)}")
    kwargs = dict(arch=_ARCHS[arch], default_fp=ti.f32, default_ip=ti.i32, offline_cache=True,
                  log_level=ti.WARN, random_seed=0,
                  kernel_profiler=os.environ.get("FLUIDSIM_KERNEL_PROFILER", "") == "1")
    if arch == "cpu":
        kwargs["cpu_max_num_threads"] = cpu_threads()
    ti.init(**kwargs)
    _initialized_arch = arch
    return arch


def initialized_arch() -> str | None:
    return _initialized_arch


def serial_short_loops() -> bool:
    """Whether kernels run their short loops (copies, counts, a few tools) on one thread: on the
    CPU a parallel loop costs tens of microseconds of thread-pool wake-ups, more than these loops
    take (microseconds, even for thousands of particles). A GPU runs them in parallel."""
    return _initialized_arch in (None, "cpu")


def compiled_kernel_count() -> int:
    """How many kernel instances Taichi has materialised in this process (to check for recompiles)."""
    from taichi.lang import impl

    # a diagnostic (tests check that a new scene compiles nothing): it reads Taichi's runtime
    # objects, so another Taichi release may lack them
    try:
        return sum(len(k.compiled_kernels) for k in impl.get_runtime().kernels)
    except AttributeError as e:
        raise RuntimeError(f"compiled_kernel_count needs Taichi 1.7's runtime objects ({e})") from None

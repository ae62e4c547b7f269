"""Taichi initialisation, once per process: CPU by default, CUDA/GPU by argument or FLUIDSIM_ARCH."""
from __future__ import annotations

import os

import taichi as ti

_initialized_arch: str | None = None

_ARCHS = {"cpu": ti.cpu, "cuda": ti.cuda, "gpu": ti.gpu, "vulkan": ti.vulkan, "metal": ti.metal}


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
    if arch == "cpu" and os.environ.get("FLUIDSIM_CPU_THREADS"):
        kwargs["cpu_max_num_threads"] = int(os.environ["FLUIDSIM_CPU_THREADS"])
    ti.init(**kwargs)
    _initialized_arch = arch
    return arch


def initialized_arch() -> str | None:
    return _initialized_arch


def compiled_kernel_count() -> int:
    """How many kernel instances Taichi has materialised in this process (to check for recompiles)."""
    from taichi.lang import impl

    return sum(len(k.compiled_kernels) for k in impl.get_runtime().kernels)

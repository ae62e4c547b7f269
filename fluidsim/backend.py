"""Taichi initialisation, once per process: CPU by default, CUDA/GPU by argument or FLUIDSIM_ARCH."""
from __future__ import annotations

import os
from textwrap import TextWrapper

import taichi as ti

from . import cpu_pool

_initialized_arch: str | None = None

_ARCHS = {"cpu": ti.cpu, "cuda": ti.cuda, "gpu": ti.gpu, "vulkan": ti.vulkan, "metal": ti.metal}


def _memoize_taichi_frontend() -> None:
    """Make Taichi's Python frontend (1.7) redo less work per compile, with identical results.

    Compiling a kernel with a warm offline cache still runs the frontend, which inlines every
    ti.func at every call site: each time it reads the function's source again (inspect, tokenize)
    and formats a source-position message with textwrap for every AST node it visits (thousands per
    solver kernel, most of them repeats: 84% when this was measured). Both are memoised here: the
    source per function object, the message per (source lines, position), and the messages that
    are still formatted take a one-line shortcut of textwrap (`LineWrapper`). Measured: 0.3-0.6 s
    of a new process's first step (`python -m tools.bench sim`, A/B with the switch). Error
    messages are unchanged. FLUIDSIM_TAICHI_FRONTEND_CACHE=0 switches it off.
    """
    from taichi.lang import kernel_impl
    from taichi.lang.ast import ast_transformer_utils

    context = getattr(ast_transformer_utils, "ASTTransformerContext", None)
    pos_info = getattr(context, "get_pos_info", None)
    source_lines = getattr(kernel_impl, "getsourcelines", None)
    source_file = getattr(kernel_impl, "getsourcefile", None)
    if None in (pos_info, source_lines, source_file) or getattr(pos_info, "memoized", False):
        return  # another Taichi layout: leave it alone
    messages: dict = {}
    sources: dict = {}

    def get_pos_info(self, node):
        body = getattr(node, "body", None)
        key = (self.file, self.lineno_offset, self.indent, self.func.func.__name__, type(node).__name__,
               node.lineno, node.end_lineno, node.col_offset, node.end_col_offset,
               body[0].lineno if isinstance(body, list) and body else None,
               tuple(self.src[node.lineno - 1:node.end_lineno]))
        message = messages.get(key)
        if message is None:
            message = messages[key] = pos_info(self, node)
        return message

    def getsourcelines(func):
        if ("lines", func) not in sources:
            sources["lines", func] = source_lines(func)
        lines, start = sources["lines", func]
        return list(lines), start

    def getsourcefile(func):
        if ("file", func) not in sources:
            sources["file", func] = source_file(func)
        return sources["file", func]

    get_pos_info.memoized = True
    context.get_pos_info = get_pos_info
    kernel_impl.getsourcelines = getsourcelines
    kernel_impl.getsourcefile = getsourcefile
    if getattr(ast_transformer_utils, "TextWrapper", None) is TextWrapper:
        ast_transformer_utils.TextWrapper = LineWrapper


_PRINTABLE_ASCII = frozenset(chr(c) for c in range(0x20, 0x7F))


class LineWrapper(TextWrapper):
    """textwrap.TextWrapper whose wrap() answers the common case of the frontend's position
    messages directly: a line of printable ASCII no longer than the width is one line with its
    trailing spaces dropped (none if it is blank), exactly what TextWrapper's default settings give
    (tested against it); anything else goes to TextWrapper. ~10 us per call saved, ~8.6k calls in
    a new process's first step."""

    def wrap(self, text: str) -> list:
        plain = (len(text) <= self.width and not self.initial_indent and not self.subsequent_indent
                 and self.drop_whitespace and self.max_lines is None and _PRINTABLE_ASCII.issuperset(text))
        if not plain:
            return super().wrap(text)
        line = text.rstrip(" ")
        return [line] if line.strip(" ") else []


def cpu_threads() -> int:
    """Taichi's CPU thread-pool size: FLUIDSIM_CPU_THREADS if set, else 3 per logical core on
    machines of up to 4 cores, else one per core (Taichi's default). Used where fluidsim's pool
    (`fluidsim.cpu_pool`) is off; with it, Taichi starts with `cpu_pool.taichi_threads()`.

    Why 3 per core on small machines: on the 2-vCPU machine this project is developed on, 6 pool
    threads beat 2 in 4 of 5 alternating runs of the 5k-particle bench scene (session 3: best env
    step 8.2e5 against 7.5e5 particle-substeps/s on average; session 6, after the solver's later
    changes: 4 of 5 again, 1.04-1.39e6 against 0.90-1.28e6) and at 2k and 10k particles: with more
    threads queued, a stage is less held up by a vCPU the host has paused. 12 threads were a coin
    flip at 5k and worse at 10k (6 of 8 pairs), 24 worse. Results do not depend on it (every
    parallel loop writes per-particle slots; float sums are serial).
    """
    if os.environ.get("FLUIDSIM_CPU_THREADS"):
        value = int(os.environ["FLUIDSIM_CPU_THREADS"])
        if value < 1:
            raise ValueError(f"FLUIDSIM_CPU_THREADS must be a positive integer, got {value}")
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
    use_pool = False
    if arch == "cpu":
        use_pool = cpu_pool.pool_kind() == "fluidsim" and cpu_pool.prepare()
        # With fluidsim's pool, Taichi's thread count only sets how many blocks a loop is cut into
        # (see cpu_pool.BLOCKS_PER_THREAD); its own threads then stay idle.
        kwargs["cpu_max_num_threads"] = cpu_pool.taichi_threads() if use_pool else cpu_threads()
    if os.environ.get("FLUIDSIM_TAICHI_FRONTEND_CACHE", "1") != "0":
        _memoize_taichi_frontend()
    ti.init(**kwargs)
    _initialized_arch = arch
    if use_pool:
        cpu_pool.install()
    return arch


def initialized_arch() -> str | None:
    return _initialized_arch


def serial_short_loops() -> bool:
    """Whether kernels run their short loops (copies, counts, a few tools) on one thread: on the
    CPU a parallel task costs ~50 us of thread-pool wake-ups here with Taichi's pool (a futex round
    trip between the two vCPUs is ~43 us), more than these loops take (2-6 us for 5k particles);
    with fluidsim's pool (`fluidsim.cpu_pool`) a task costs little, but these loops would gain
    nothing either. A GPU runs them in parallel."""
    return _initialized_arch in (None, "cpu")


def compiled_kernel_count() -> int:
    """How many kernel instances Taichi has materialised in this process (to check for recompiles)."""
    from taichi.lang import impl

    return sum(len(k.compiled_kernels) for k in impl.get_runtime().kernels)

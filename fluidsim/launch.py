"""A short launch path for the Taichi kernels a step calls many times (CPU).

Taichi's Python call path (argument processing, the template lookup, per-call closures) costs
tens of microseconds per launch, as much as a small kernel, and a PBF substep makes several
launches. `FastKernel` looks the compiled kernel up once per combination of template arguments,
through Taichi's own call, and afterwards only fills a launch context and launches it. Results are
the same: the same compiled kernel runs on the same arguments (tested).

It reads Taichi's internal kernel objects (`Kernel.ensure_compiled`, `compiled_kernels`,
`return_type`, `has_print`, `Program.compile_kernel / launch_kernel`), which change between
releases, so it is guarded three ways:

- an exact-version gate: only the Taichi release it was written and tested against
  (`TESTED_TAICHI_VERSION`) takes the short path; any other one uses Taichi's call, with one
  warning;
- a refusal of every kernel it cannot launch exactly: a return value or a `print` needs Taichi's
  post-launch work (a sync, reading the result buffer), and an argument kind it does not fill
  (anything but i32/i64/f32/f64 scalars, C-contiguous numpy arrays and templates); those kernels
  always go through Taichi's call;
- the fallback, Taichi's own call, is the same code path every kernel takes on its first launch
  and off the CPU, and is tested against the short path.

`FLUIDSIM_FAST_LAUNCH=0` switches the path off. `FastKernel.fast` says which path a kernel takes.
"""
from __future__ import annotations

import os
import warnings

import numpy as np
import taichi as ti
from taichi.lang import impl
from taichi.types.ndarray_type import NdarrayType

_INT, _FLOAT, _ARRAY = range(3)
_ARRAY_DTYPES = {ti.f32: np.dtype(np.float32), ti.f64: np.dtype(np.float64), ti.i32: np.dtype(np.int32),
                 ti.i64: np.dtype(np.int64)}


TESTED_TAICHI_VERSION = (1, 7, 4)
"""The Taichi release whose internal kernel objects the short path was written against."""


def fast_launch_enabled() -> bool:
    """FLUIDSIM_FAST_LAUNCH is not "0"."""
    return os.environ.get("FLUIDSIM_FAST_LAUNCH", "1") != "0"


_version_warned = False


def taichi_version_supported(version: tuple | None = None) -> bool:
    """Whether this Taichi (or `version`) is exactly TESTED_TAICHI_VERSION; warns once if not."""
    global _version_warned
    version = tuple(ti.__version__) if version is None else tuple(version)
    if version == TESTED_TAICHI_VERSION:
        return True
    if not _version_warned:
        _version_warned = True
        _unavailable(f"Taichi {'.'.join(map(str, version))} is not the tested "
                     f"{'.'.join(map(str, TESTED_TAICHI_VERSION))}")
    return False


class FastKernel:
    """Call `bound_kernel` (a @ti.kernel method of a data-oriented object, scalar and C-contiguous
    numpy array arguments) like the method itself, positionally."""

    def __init__(self, bound_kernel, fast: bool = True) -> None:
        self._bound = bound_kernel
        self._compiled: dict[tuple, tuple] = {}
        self._templates: list[int] = []   # positions (in the caller's arguments) of template arguments
        self._setters: list[tuple[int, int, object]] = []   # (position, kind, annotation) of the others
        try:
            self._kernel = bound_kernel._primal
            self._owner = bound_kernel._kernel_owner
            self.name = self._kernel.func.__name__
            arguments = self._kernel.arguments[1:]  # [0] is the owner (self)
        except AttributeError:  # not Taichi 1.7's kernel objects
            self.name, arguments = getattr(bound_kernel, "__name__", "kernel"), []
            fast = _unavailable("Taichi's kernel objects are not the 1.7 ones") if fast else False
        if fast and (not fast_launch_enabled() or not taichi_version_supported()):
            fast = False
        self._arity = len(arguments)
        for pos, arg in enumerate(arguments):
            ann = arg.annotation
            if isinstance(ann, ti.template):
                self._templates.append(pos)
            elif ann in (ti.i32, ti.i64):
                self._setters.append((pos, _INT, ann))
            elif ann in (ti.f32, ti.f64):
                self._setters.append((pos, _FLOAT, ann))
            elif isinstance(ann, NdarrayType) and ann.dtype in _ARRAY_DTYPES:
                self._setters.append((pos, _ARRAY, ann))
            else:
                fast = False  # an argument kind this path does not fill: Taichi's own call
        if getattr(self._kernel, "return_type", None) is not None:
            fast = False  # a return value is read back after a sync: Taichi's call
        self.fast = bool(fast)

    def __call__(self, *args):
        if not self.fast:
            return self._bound(*args)   # Taichi's call, its return value included
        if len(args) != self._arity:
            raise TypeError(f"{self.name}: takes {self._arity} arguments, got {len(args)}")
        key = tuple(args[p] for p in self._templates)
        entry = self._compiled.get(key)
        if entry is None:
            self._bound(*args)  # compiles (or loads) and runs it, checking every argument
            if self._kernel.has_print or self._kernel.return_type is not None:
                self.fast = False  # known once compiled: it needs Taichi's post-launch sync
                return
            instance = self._kernel.ensure_compiled(self._owner, *args)
            t_kernel = self._kernel.compiled_kernels[instance]
            prog = impl.get_runtime().prog
            self._compiled[key] = (t_kernel, prog, prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel))
            return
        t_kernel, prog, data = entry
        ctx = t_kernel.make_launch_context()
        for slot, (pos, kind, ann) in enumerate(self._setters):
            value = args[pos]
            if kind == _INT:
                if not isinstance(value, (int, np.integer)):
                    raise TypeError(f"{self.name}: argument {pos} must be an integer, got {type(value).__name__}")
                ctx.set_arg_int((slot,), int(value))
            elif kind == _FLOAT:
                if not isinstance(value, (float, int, np.floating, np.integer)):
                    raise TypeError(f"{self.name}: argument {pos} must be a number, got {type(value).__name__}")
                ctx.set_arg_float((slot,), float(value))
            else:
                _check_array(self.name, pos, value, ann)
                ctx.set_arg_external_array_with_shape((slot,), int(value.ctypes.data), value.nbytes, value.shape, 0)
        prog.launch_kernel(data, ctx)


def _unavailable(why: str) -> bool:
    warnings.warn(f"fluidsim.launch: the short launch path is off ({why}); kernels use Taichi's call",
                  RuntimeWarning, stacklevel=3)
    return False


def _check_array(name: str, pos: int, value, ann) -> None:
    if not isinstance(value, np.ndarray) or not value.flags.c_contiguous:
        raise TypeError(f"{name}: argument {pos} must be a C-contiguous numpy array")
    if ann.ndim is not None and value.ndim != ann.ndim:
        raise ValueError(f"{name}: argument {pos} must have {ann.ndim} dimensions, got shape {value.shape}")
    if value.dtype != _ARRAY_DTYPES[ann.dtype]:
        raise TypeError(f"{name}: argument {pos} must be {_ARRAY_DTYPES[ann.dtype]}, got {value.dtype}")

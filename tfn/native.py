"""Native kernels of the learner (C, compiled on first use for this CPU, loaded with ctypes).

- Sampling and neighbour search (`fps`, `knn`), one cloud at a time: the same indices as their
  references (fluidsim.pointcloud.farthest_point_indices for `fps`, tfn.pointops for `knn`):
  float32 squared distances summed x, y, z in order, no FMA contraction, ties broken by the
  lower index.
- Max over neighbours and the fused last Linear + max of training (`max_over_k`,
  `linear_max`, `linear_max_backward`).
- Training BatchNorm + ReLU (`bn_relu_forward/backward`) and the first Linear of a PointNet layer
  from its per-point part (`grouped_affine`): fewer passes over the (S * K, C) activations, which
  are memory bound.
- The whole eval PointNet layer per neighbourhood (`pointnet_max`, bf16 or float32), activations
  in cache.

The library is built for the CPU that runs it (`-march=native`, capped by ONEDNN_MAX_CPU_ISA /
ATEN_CPU_CAPABILITY as tfn.hardware reads them: a cap below AVX-512 builds without it), cached
per processor (tfn.native_build), into $TFN_CACHE or ~/.cache/tfn. The bf16 kernels exist only
in builds with AVX512-BF16 (they report "not available" otherwise and the callers use their
PyTorch path); the others are plain C that the compiler vectorises for the CPU at hand. Parallel
kernels split rows over POSIX threads (torch's thread count); each output row or per-thread
partial sum is computed in a fixed order, so results are deterministic for a thread count.

Every kernel has a PyTorch path (for `fps`: fluidsim's numpy) that computes the same function.
Where the library cannot be built (no compiler), one warning says so and those paths run;
TFN_NATIVE=0 selects them without a warning. `disabled(...)` switches single kernel families off for a block (A/B timings, tests).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import platform
import warnings

import numpy as np

from .hardware import isa_cap

SOURCE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc")
SOURCES = ("common.h", "pointops.c", "linear_max.c", "batchnorm.c", "grouped_affine.c", "pointnet_bf16.c",
           "pointnet_f32.c", "bn_linear_max.c")
"""The C files of the library, in tfn/csrc, compiled as one translation unit in this order (each
file may use what the files before it define; `#line` keeps the compiler's messages per file)."""


def _read_sources() -> str:
    parts = []
    for name in SOURCES:
        with open(os.path.join(SOURCE_DIR, name)) as f:
            parts.append(f'#line 1 "{name}"\n' + f.read())
    return "\n".join(parts)


_SOURCE = _read_sources()

KERNELS = ("pointops", "linear_max", "fused_inference", "grouped_first_layer", "bn_relu")
"""The kernel families: sampling and neighbours (fps, knn); the training last Linear + max over
neighbours and its backward; the eval PointNet layer in one pass (float32, and bf16 builds); the training first
Linear from its per-point part; the training BatchNorm + ReLU."""

_lib = None
_tried = False
_off: set = set()


def enabled() -> bool:
    """TFN_NATIVE is not "0"."""
    return os.environ.get("TFN_NATIVE", "1") != "0"


def compile_flags() -> list[list[str]]:
    """The flag variants tried, best first: this CPU's vector units (without AVX-512 where
    tfn.hardware's cap forbids it), then a plain build. -ffp-contract=off keeps the float
    arithmetic, hence the indices, the same on every build; no OpenMP: torch has its own threads."""
    base = ["-O3", "-ffp-contract=off", "-pthread"]
    native = base + ["-march=native"]
    avx512_allowed, _, _ = isa_cap()
    if not avx512_allowed and platform.machine().lower() in ("x86_64", "amd64"):
        native.append("-mno-avx512f")          # (switches off every AVX-512 subset with it)
    return [native, base]


def _build() -> ctypes.CDLL | None:
    if not enabled():
        return None
    from . import native_build

    lib_path = native_build.build_shared_library("pointops", _SOURCE,
                                                 native_build.cache_dir("TFN_CACHE", "tfn"),
                                                 compile_flags(), libraries=("m",))
    why = native_build.last_error or "no C compiler"
    lib = None
    if lib_path is not None:
        try:
            lib = ctypes.CDLL(lib_path)
        except OSError as exc:
            why = f"cannot load {lib_path}: {exc}"
    if lib is None:
        warnings.warn(f"tfn.native: the C kernels are not available ({why}); PyTorch computes the same "
                      "functions, slower. TFN_NATIVE=0 selects PyTorch without this warning.",
                      RuntimeWarning, stacklevel=3)
        return None
    _declare(lib)
    return lib


def _declare(lib) -> None:
    i64, f32 = ctypes.c_int64, ctypes.c_float
    ptr = ctypes.c_void_p
    lib.tfn_fps.argtypes = [ptr, i64, i64, i64, ptr]
    lib.tfn_knn.argtypes = [ptr, i64, ptr, i64, f32, i64, i64, i64, ptr, ptr]
    for name in ("tfn_max_k_f32", "tfn_max_k_bf16"):
        getattr(lib, name).argtypes = [ptr, i64, i64, i64, ptr, ptr]
    for name in ("tfn_linear_max_backward_f32", "tfn_linear_max_backward_bf16"):
        getattr(lib, name).argtypes = [ptr, ptr, ptr, ptr, i64, i64, i64, i64, ptr, ptr]
    lib.tfn_pointnet_max_bf16.argtypes = [ptr, i64, ptr, i64] + [ptr] * 8 + [i64] * 4 + [ptr]
    lib.tfn_pointnet_max_bf16.restype = i64
    lib.tfn_linear_max_bf16.argtypes = [ptr, i64, i64, i64, ptr, i64, i64, ptr, ptr]
    lib.tfn_linear_max_bf16.restype = i64
    lib.tfn_pointnet_max_f32.argtypes = [ptr, i64, ptr, i64] + [ptr] * 8 + [i64] * 4 + [ptr]
    lib.tfn_pointnet_max_f32.restype = i64
    lib.tfn_linear_max_f32.argtypes = [ptr, i64, i64, i64, ptr, i64, ptr, ptr, i64, ptr, ptr]
    lib.tfn_linear_max_f32.restype = i64
    lib.tfn_grouped_affine.argtypes = [ptr] * 6 + [i64] * 5 + [ptr]
    lib.tfn_grouped_affine_backward.argtypes = [ptr] * 5 + [i64] * 6 + [ptr, ptr]
    f64 = ctypes.c_double
    lib.tfn_bn_relu_forward.argtypes = [ptr, i64, i64, i64, ptr, ptr, f64, i64, ptr, ptr, ptr, ptr, ptr]
    lib.tfn_bn_relu_backward.argtypes = [ptr, ptr, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, i64, ptr, ptr, ptr]
    lib.tfn_bn_relu_linear_max_backward_f32.argtypes = [ptr] * 4 + [i64] * 4 + [ptr] * 5 + [i64] + [ptr] * 4


def library():
    """The loaded native library, or None (no compiler, TFN_NATIVE=0)."""
    global _lib, _tried
    if not _tried:
        _tried = True
        _lib = _build()
    return _lib


def available(kernel: str) -> bool:
    """Whether the kernel family `kernel` (one of KERNELS) runs natively: built and not disabled."""
    if kernel not in KERNELS:
        raise ValueError(f"unknown native kernel family {kernel!r}; known: {', '.join(KERNELS)}")
    return kernel not in _off and library() is not None


@contextlib.contextmanager
def disabled(*kernels: str):
    """Within the block the named kernel families (default: all) use their PyTorch path."""
    names = kernels or KERNELS
    unknown = [k for k in names if k not in KERNELS]
    if unknown:
        raise ValueError(f"unknown native kernel families {unknown}; known: {', '.join(KERNELS)}")
    added = [k for k in names if k not in _off]
    _off.update(added)
    try:
        yield
    finally:
        _off.difference_update(added)


def _c(a: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def fps(pos: np.ndarray, m: int, start: int = 0) -> np.ndarray:
    """pos (n, 3) float32 -> (m,) int64 farthest point sample from index `start`: the indices of
    fluidsim.pointcloud.farthest_point_indices(pos, m, start) (0 < m <= n, distinct)."""
    pos = _c(pos, np.float32)
    if pos.ndim != 2 or pos.shape[1] != 3 or not 0 < m <= len(pos) or not 0 <= start < len(pos):
        raise ValueError(f"fps: needs (n, 3) points, 0 < m <= n and 0 <= start < n; got {pos.shape}, "
                         f"m={m}, start={start}")
    out = np.empty(m, np.int64)
    library().tfn_fps(pos.ctypes.data, len(pos), m, start, out.ctypes.data)
    return out


MAX_OVER_K_DTYPES = {"float32": "f32", "bfloat16": "bf16"}   # torch dtype name -> kernel suffix
MAX_OVER_K_CHANNELS = 1024                                    # MAX_K_CHANNELS of the C source


def max_over_k(x, y=None, arg=None):
    """x (M, K, C) contiguous float32/bfloat16 CPU torch tensor, K <= 255, C <= 1024 -> (y (M, C), arg (M, C)
    uint8): the maximum over K and the first index attaining it (written into contiguous `y` and
    `arg` when given)."""
    import torch

    m, k, c = x.shape
    suffix = MAX_OVER_K_DTYPES[str(x.dtype).split(".")[-1]]
    y = torch.empty((m, c), dtype=x.dtype) if y is None else y
    arg = torch.empty((m, c), dtype=torch.uint8) if arg is None else arg
    if y.shape != (m, c) or arg.shape != (m, c) or not (y.is_contiguous() and arg.is_contiguous()):
        raise ValueError(f"max_over_k: outputs must be contiguous ({m}, {c})")
    getattr(library(), f"tfn_max_k_{suffix}")(x.data_ptr(), m, k, c, y.data_ptr(), arg.data_ptr())
    return y, arg


def linear_max_backward(grad, arg, x, w):
    """Gradients of y = max over K of x @ w.T (x (M, K, Cin), w (Cout, Cin), both float32 or both
    bfloat16, contiguous CPU) from grad (M, Cout) and the argmax arg (M, Cout) uint8 ->
    (dx (M, K, Cin) in x's dtype, dw (Cout, Cin) float32)."""
    import torch

    m, k, cin = x.shape
    cout = w.shape[0]
    grad = grad.to(x.dtype).contiguous()
    suffix = MAX_OVER_K_DTYPES[str(x.dtype).split(".")[-1]]
    w = w.contiguous()                      # a named reference: alive during the call
    dx = torch.empty_like(x)
    dw = torch.zeros((cout, cin), dtype=torch.float32)
    getattr(library(), f"tfn_linear_max_backward_{suffix}")(
        grad.data_ptr(), arg.data_ptr(), x.data_ptr(), w.data_ptr(), m, k, cin, cout,
        dx.data_ptr(), dw.data_ptr())
    return dx, dw


def panels16(w):
    """(cout, cin) weight -> (cout / 16, cin, 16) float32, the layout of the float32 kernels: per
    panel of 16 outputs, for each input its 16 weights side by side."""
    cout, cin = w.shape
    return w.detach().float().t().reshape(cin, cout // 16, 16).permute(1, 0, 2).contiguous()


def pointnet_max(rows, nbr, pos, centres, p1, r1, w2, b2, w3, b3, threads: int):
    """The fused inference of a PointNet layer (see the C source): torch CPU tensors, rows (s,)
    int64 centre rows, nbr (S, k) int64 into the points, pos (N, 3) and centres (S, 3) float32,
    p1 (N, c1) and r1 (3, c1) float32, b2 (c2,) and b3 (c3,) float32; w2, w3 either bfloat16 VNNI
    pairs (c1 / 2, c2, 2), (c2 / 2, c3, 2) (vnni_pairs: the AVX512-BF16 kernel, out bfloat16) or
    float32 panels (c2 / 16, c1, 16), (c3 / 16, c2, 16) (panels16: the float32 kernel, out float32)
    -> out (s, c3), or None where this build or these sizes have no kernel."""
    import torch

    tensors = (rows, nbr, pos, centres, p1, r1, w2, b2, w3, b3)
    if not all(t.is_contiguous() and t.device.type == "cpu" for t in tensors):
        raise ValueError("pointnet_max: contiguous CPU tensors expected")
    c1, bf16 = p1.shape[1], w2.dtype == torch.bfloat16
    if bf16:
        c2, c3 = w2.shape[1], w3.shape[1]
        layout = ((c1 // 2, c2, 2), (c2 // 2, c3, 2)) if c1 % 2 == 0 else None
    else:
        c2, c3 = w2.shape[0] * 16, w3.shape[0] * 16
        layout = ((c2 // 16, c1, 16), (c3 // 16, c2, 16))
    if layout is None or (w2.shape, w3.shape) != layout or r1.shape != (3, c1) or w3.dtype != w2.dtype:
        raise ValueError(f"pointnet_max: inconsistent shapes {[tuple(t.shape) for t in tensors]}")
    out = torch.empty((rows.shape[0], c3), dtype=torch.bfloat16 if bf16 else torch.float32)
    kernel = library().tfn_pointnet_max_bf16 if bf16 else library().tfn_pointnet_max_f32
    done = kernel(rows.data_ptr(), rows.shape[0], nbr.data_ptr(), nbr.shape[1], pos.data_ptr(), centres.data_ptr(),
                  p1.data_ptr(), r1.data_ptr(), w2.data_ptr(), b2.data_ptr(), w3.data_ptr(), b3.data_ptr(),
                  c1, c2, c3, int(threads), out.data_ptr())
    return out if done else None


def vnni_pairs(w):
    """(cout, cin) weight -> (cin / 2, cout, 2) bfloat16, the layout of the AVX512-BF16 kernels: for
    each pair of inputs, every output's two weights side by side."""
    return w.detach().to(__import__("torch").bfloat16).t().reshape(w.shape[1] // 2, 2, w.shape[0]) \
        .permute(0, 2, 1).contiguous()


def linear_max(x, w_packed, threads: int, a=None, b=None):
    """max over K of x @ w.T with the argmax, in registers: x (M, K, Cin) contiguous CPU, bfloat16
    with w_packed = vnni_pairs(w) (the AVX512-BF16 kernel) or float32 with w_packed = panels16(w)
    -> (y (M, Cout) in x's dtype, arg (M, Cout) uint8), or None where this build or these sizes
    have no kernel. float32 only: with a, b (Cin,) float32 the rows are relu(x a + b) (a training
    BatchNorm + ReLU, as bn_relu_forward applies it), formed per neighbourhood, never stored."""
    import torch

    m, k, cin = x.shape
    bf16 = x.dtype == torch.bfloat16
    cout = w_packed.shape[1] if bf16 else w_packed.shape[0] * 16
    layout = (cin // 2, cout, 2) if bf16 else (cout // 16, cin, 16)
    if (x.dtype not in (torch.bfloat16, torch.float32) or w_packed.dtype != x.dtype or not x.is_contiguous()
            or w_packed.shape != layout):
        raise ValueError(f"linear_max: bad input {x.dtype} {tuple(x.shape)}, {w_packed.dtype} {tuple(w_packed.shape)}")
    if (a is None) != (b is None) or (a is not None and (bf16 or any(
            t.dtype != torch.float32 or t.shape != (cin,) or not t.is_contiguous() for t in (a, b)))):
        raise ValueError("linear_max: a and b must both be contiguous float32 (Cin,) tensors, float32 x only")
    y = torch.empty((m, cout), dtype=x.dtype)
    arg = torch.empty((m, cout), dtype=torch.uint8)
    if bf16:
        done = library().tfn_linear_max_bf16(x.data_ptr(), m, k, cin, w_packed.data_ptr(), cout, int(threads),
                                             y.data_ptr(), arg.data_ptr())
    else:
        done = library().tfn_linear_max_f32(x.data_ptr(), m, k, cin, w_packed.data_ptr(), cout,
                                            None if a is None else a.data_ptr(), None if b is None else b.data_ptr(),
                                            int(threads), y.data_ptr(), arg.data_ptr())
    return (y, arg) if done else None


def bn_relu_linear_max_backward(grad, arg, z, w, gamma, mean, invstd, a, b, threads: int):
    """The backward of y = max over K of relu(batch_norm(z)) @ w.T (training statistics; the
    forward is bn_relu_forward(..., apply=False) then linear_max(z, panels16(w), a=a, b=b)):
    grad (M, Cout), arg (M, Cout) uint8, z (M, K, Cin), w (Cout, Cin), gamma, mean, invstd, a, b
    (Cin,), all float32 contiguous CPU -> (dz (M, K, Cin), dgamma (Cin,) and dbeta (Cin,) float64,
    dw (Cout, Cin) float32). dL/dh never leaves the cache: z is read twice and dz written once."""
    import torch

    m, k, cin = z.shape
    cout = w.shape[0]
    tensors = (grad, z, w, gamma, mean, invstd, a, b)
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in tensors) or arg.dtype != torch.uint8 \
            or grad.shape != (m, cout) or arg.shape != (m, cout) or w.shape != (cout, cin) or not z.is_contiguous():
        raise ValueError(f"bn_relu_linear_max_backward: bad input z {z.dtype} {tuple(z.shape)}, "
                         f"w {tuple(w.shape)}, grad {tuple(grad.shape)}")
    grad, arg, w = grad.contiguous(), arg.contiguous(), w.detach().contiguous()
    gamma, mean, invstd = gamma.detach().contiguous(), mean.contiguous(), invstd.contiguous()
    dz = torch.empty_like(z)
    dgamma, dbeta = torch.empty(cin, dtype=torch.float64), torch.empty(cin, dtype=torch.float64)
    dw = torch.empty((cout, cin), dtype=torch.float32)
    library().tfn_bn_relu_linear_max_backward_f32(
        grad.data_ptr(), arg.data_ptr(), z.data_ptr(), w.data_ptr(), m, k, cin, cout, gamma.data_ptr(),
        mean.data_ptr(), invstd.data_ptr(), a.data_ptr(), b.data_ptr(), int(threads), dz.data_ptr(),
        dgamma.data_ptr(), dbeta.data_ptr(), dw.data_ptr())
    return dz, dgamma, dbeta, dw


def grouped_affine(p, r, pos, centres, nbr, rows, dtype, threads: int):
    """z (M, K, C) in `dtype` (float32/bfloat16): z[t, q] = p[j] + r (pos[j] - centres[i]) with
    i = rows[t], j = nbr[i, q]; p (Np, C) and r (C, 3) float32, pos (Np, 3), centres (Nc, 3) float32,
    nbr (Nc, K) and rows (M,) int64, all contiguous CPU."""
    import torch

    m, (nc, k), c = rows.shape[0], nbr.shape, p.shape[1]
    _check_grouped(pos, centres, nbr, rows, p.shape[0])
    p, rt = p.detach().float().contiguous(), r.detach().float().t().contiguous()
    z = torch.empty((m, k, c), dtype=dtype)
    library().tfn_grouped_affine(p.data_ptr(), rt.data_ptr(), pos.data_ptr(), centres.data_ptr(),
                                 nbr.data_ptr(), rows.data_ptr(), m, k, c, _dtype_flag(z.view(m * k, c)),
                                 int(threads), z.data_ptr())
    return z


def grouped_affine_backward(dz, pos, centres, nbr, rows, num_points: int, threads: int):
    """The gradients of grouped_affine: dz (M, K, C) -> (dp (Np, C), dr (C, 3)) float32. The
    indices are those grouped_affine checked (a pass over them is not repeated here)."""
    import torch

    m, k, c = dz.shape
    _check_grouped(pos, centres, nbr, rows, num_points, check_indices=False)
    dz = dz.contiguous()
    dp, dr = torch.empty((num_points, c)), torch.empty((3, c))
    library().tfn_grouped_affine_backward(dz.data_ptr(), pos.data_ptr(), centres.data_ptr(), nbr.data_ptr(),
                                          rows.data_ptr(), m, k, c, num_points, _dtype_flag(dz.view(m * k, c)),
                                          int(threads), dp.data_ptr(), dr.data_ptr())
    return dp, dr.t()


def _check_grouped(pos, centres, nbr, rows, num_points, check_indices=True):
    import torch

    for t, dt in ((pos, torch.float32), (centres, torch.float32), (nbr, torch.int64), (rows, torch.int64)):
        if t.dtype != dt or not t.is_contiguous() or t.device.type != "cpu":
            raise ValueError(f"grouped_affine: expected contiguous CPU {dt}, got {t.dtype} {tuple(t.shape)}")
    if pos.shape != (num_points, 3) or centres.shape[1:] != (3,) or nbr.shape[0] != centres.shape[0]:
        raise ValueError(f"grouped_affine: shapes pos {tuple(pos.shape)}, centres {tuple(centres.shape)}, "
                         f"nbr {tuple(nbr.shape)} do not fit {num_points} points")
    for t, bound, name in ((nbr, num_points, "nbr"), (rows, centres.shape[0], "rows")) if check_indices else ():
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= bound):
            raise ValueError(f"grouped_affine: {name} indices outside [0, {bound})")


def bn_relu_forward(z, gamma, beta, eps: float, threads: int, apply: bool = True):
    """Training BatchNorm + ReLU of z (M, C) contiguous float32/bfloat16 CPU: -> (y (M, C) in z's
    dtype, mean (C,), biased var (C,) float64, a, b (C,) float32: y = max(0, z a + b)); with
    apply=False the statistics only (y None: a fused consumer applies them)."""
    import torch

    m, c = z.shape
    bf16 = _dtype_flag(z)
    gamma, beta = gamma.detach().float().contiguous(), beta.detach().float().contiguous()
    y = torch.empty_like(z) if apply else None
    mean, var = torch.empty(c, dtype=torch.float64), torch.empty(c, dtype=torch.float64)
    a, b = torch.empty(c), torch.empty(c)
    library().tfn_bn_relu_forward(z.data_ptr(), m, c, bf16, gamma.data_ptr(), beta.data_ptr(), float(eps),
                                  int(threads), None if y is None else y.data_ptr(), mean.data_ptr(),
                                  var.data_ptr(), a.data_ptr(), b.data_ptr())
    return y, mean, var, a, b


def bn_relu_backward(gy, z, gamma, mean, invstd, a, b, threads: int):
    """The backward of bn_relu_forward: gy, z (M, C) one dtype; gamma, mean, invstd, a, b (C,)
    float32 -> (dz (M, C) in z's dtype, dgamma (C,), dbeta (C,) float64)."""
    import torch

    m, c = z.shape
    bf16 = _dtype_flag(z)
    gy = gy.to(z.dtype).contiguous()
    gamma = gamma.detach().float().contiguous()
    dz = torch.empty_like(z)
    dgamma, dbeta = torch.empty(c, dtype=torch.float64), torch.empty(c, dtype=torch.float64)
    library().tfn_bn_relu_backward(gy.data_ptr(), z.data_ptr(), m, c, bf16, gamma.data_ptr(), mean.data_ptr(),
                                   invstd.data_ptr(), a.data_ptr(), b.data_ptr(), int(threads), dz.data_ptr(),
                                   dgamma.data_ptr(), dbeta.data_ptr())
    return dz, dgamma, dbeta


def _dtype_flag(t) -> int:
    name = str(t.dtype).split(".")[-1]
    if name not in MAX_OVER_K_DTYPES or not t.is_contiguous() or t.device.type != "cpu" or t.ndim != 2:
        raise ValueError(f"expected a contiguous 2-D float32/bfloat16 CPU tensor, got {t.dtype} {tuple(t.shape)}")
    return int(name == "bfloat16")


def knn(points: np.ndarray, queries: np.ndarray, k: int, radius2: float = -1.0, index_order: bool = False,
        threads: int = 1, first_found: bool = False):
    """k nearest `points` (n, 3) of each query (s, 3), within radius2 if >= 0 -> (idx, d2) (s, k),
    nearest first, the others by distance or (index_order) by index; with `first_found`, the first
    k within radius2 in index order instead (missing ones repeat the first). Queries are split over
    `threads` threads (each query alone: the same result for any count)."""
    points, queries = _c(points, np.float32), _c(queries, np.float32)
    idx = np.empty((len(queries), k), np.int64)
    d2 = np.empty((len(queries), k), np.float32)
    library().tfn_knn(points.ctypes.data, len(points), queries.ctypes.data, len(queries),
                      float(radius2), k, 2 if first_found else int(index_order), int(threads), idx.ctypes.data,
                      d2.ctypes.data)
    return idx, d2

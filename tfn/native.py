"""Optional native kernels for sampling and neighbour search (C, compiled on first use, via ctypes).

The PyTorch versions in tfn.pointops are the reference; these compute the same indices for one
cloud at a time (float32 squared distances summed x, y, z in order, no FMA contraction; ties broken
by the lower index) in a few milliseconds instead of the ~100 ms of per-sample Python loops, which
matters for the rollout latency. The library is built with the system C compiler (`cc`, override
with $CC; -march=native when available) into $TFN_CACHE or ~/.cache/tfn; without a compiler
everything falls back to PyTorch.
Set TFN_NATIVE=0 to disable.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile

import numpy as np

_SOURCE = r"""
#include <stdint.h>
#include <stdlib.h>
#include <math.h>
#include <string.h>

/* positions (n, 3) -> three coordinate arrays (vectorisable distance loops) */
static float *soa(const float *pos, int64_t n) {
    float *c = (float *)malloc(sizeof(float) * 3 * (n ? n : 1));
    for (int64_t i = 0; i < n; i++) { c[i] = pos[3 * i]; c[n + i] = pos[3 * i + 1]; c[2 * n + i] = pos[3 * i + 2]; }
    return c;
}

/* d[i] = squared distance of point i to p, summed x, y, z in order as sqd() */
static inline void sq_dists(const float *c, int64_t n, const float *p, float *d) {
    const float *x = c, *y = c + n, *z = c + 2 * n;
    for (int64_t i = 0; i < n; i++) {
        float dx = x[i] - p[0], dy = y[i] - p[1], dz = z[i] - p[2];
        float s = dx * dx;
        s = s + dy * dy;
        s = s + dz * dz;
        d[i] = s;
    }
}

/* farthest point sampling from index 0: out[0..m) (ties: the lower index) */
void tfn_fps(const float *pos, int64_t n, int64_t m, int64_t *out) {
    float *c = soa(pos, n);
    float *dist = (float *)malloc(sizeof(float) * n), *d = (float *)malloc(sizeof(float) * n);
    for (int64_t i = 0; i < n; i++) dist[i] = INFINITY;
    int64_t last = 0;
    out[0] = 0;
    for (int64_t s = 1; s < m; s++) {
        float p[3] = {pos[3 * last], pos[3 * last + 1], pos[3 * last + 2]};
        sq_dists(c, n, p, d);
        float best = -1.0f;
        for (int64_t i = 0; i < n; i++) {
            float v = d[i] < dist[i] ? d[i] : dist[i];
            dist[i] = v;
            best = v > best ? v : best;
        }
        int64_t arg = 0;
        while (dist[arg] != best) arg++;          /* the first index attaining the maximum */
        last = arg;
        out[s] = last;
    }
    free(c); free(dist); free(d);
}

typedef struct { float d; int64_t i; } cand_t;
/* the total order of neighbours: distance, then the lower index */
static inline int cand_less(cand_t a, cand_t b) { return a.d < b.d || (a.d == b.d && a.i < b.i); }

/* partially order c[0..m) so that c[0..k) are the k smallest (quickselect, Hoare-style) */
static void select_k(cand_t *c, int64_t m, int64_t k) {
    int64_t lo = 0, hi = m - 1;
    while (lo < hi) {
        cand_t piv = c[lo + (hi - lo) / 2];
        int64_t i = lo, j = hi;
        while (i <= j) {
            while (cand_less(c[i], piv)) i++;
            while (cand_less(piv, c[j])) j--;
            if (i <= j) { cand_t t = c[i]; c[i] = c[j]; c[j] = t; i++; j--; }
        }
        if (k - 1 <= j) hi = j;
        else if (k - 1 >= i) lo = i;
        else break;
    }
}

static void sort_small(cand_t *c, int64_t m) {
    for (int64_t a = 1; a < m; a++) {
        cand_t v = c[a];
        int64_t j = a;
        while (j > 0 && cand_less(v, c[j - 1])) { c[j] = c[j - 1]; j--; }
        c[j] = v;
    }
}

/* for each of s queries: the k nearest of n points with d2 <= r2 (r2 < 0: no radius), nearest
   first; out_i (s, k), out_d (s, k) (missing: index of the nearest found, distance INFINITY) */
void tfn_knn(const float *pts, int64_t n, const float *qry, int64_t s, float r2, int64_t k,
             int64_t *out_i, float *out_d) {
    float *c = soa(pts, n);
    float *d = (float *)malloc(sizeof(float) * (n ? n : 1));
    cand_t *cand = (cand_t *)malloc(sizeof(cand_t) * (n ? n : 1));
    float limit = r2 >= 0.0f ? r2 : INFINITY;
    for (int64_t q = 0; q < s; q++) {
        float *bd = out_d + q * k;
        int64_t *bi = out_i + q * k, m = 0;
        sq_dists(c, n, qry + 3 * q, d);
        if (k <= 4) {                     /* few neighbours: keep a sorted buffer while scanning */
            float thr = limit;                /* admit d <= thr while filling, then d < cand[k-1].d */
            for (int64_t lo = 0; lo < n; lo += 16) {
                int64_t hi = lo + 16 < n ? lo + 16 : n, any = 0;
                for (int64_t i = lo; i < hi; i++) any |= (d[i] <= thr);
                if (!any) continue;           /* the common case: a vector compare per 16 points */
                for (int64_t i = lo; i < hi; i++) {
                    if (!(d[i] <= limit) || (m == k && !cand_less((cand_t){d[i], i}, cand[k - 1]))) continue;
                    int64_t j = m < k ? m : k - 1;
                    while (j > 0 && cand_less((cand_t){d[i], i}, cand[j - 1])) { cand[j] = cand[j - 1]; j--; }
                    cand[j] = (cand_t){d[i], i};
                    if (m < k) m++;
                    if (m == k) thr = cand[k - 1].d;
                }
            }
        } else {                          /* many: gather the candidates, select k, sort them */
            for (int64_t i = 0; i < n; i++) {         /* branch-free compaction */
                cand[m].d = d[i]; cand[m].i = i;
                m += (d[i] <= limit);
            }
            if (m > k) { select_k(cand, m, k); m = k; }
            sort_small(cand, m);
        }
        for (int64_t j = 0; j < m; j++) { bd[j] = cand[j].d; bi[j] = cand[j].i; }
        for (int64_t j = m; j < k; j++) { bd[j] = INFINITY; bi[j] = m ? cand[0].i : 0; }
    }
    free(c); free(d); free(cand);
}

/* max over the neighbour axis of x (m, k, c) -> y (m, c) and arg (m, c): the first k attaining
   the maximum (a NaN wins, as in torch's max); c <= MAX_K_CHANNELS. T is float, or uint16_t
   holding bfloat16 bits (exact: the maximum is one of the inputs). */
#define MAX_K_CHANNELS 1024
static inline float bf16_load(uint16_t h) { uint32_t u = (uint32_t)h << 16; float f; memcpy(&f, &u, 4); return f; }
static inline uint16_t bf16_store(float f) { uint32_t u; memcpy(&u, &f, 4); return (uint16_t)(u >> 16); }
static inline uint16_t bf16_store_rne(float f) {          /* round to nearest even, as torch */
    uint32_t u; memcpy(&u, &f, 4);
    if ((u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((u >> 16) | 0x40);   /* NaN stays NaN */
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}
static inline float f32_load(float v) { return v; }
static inline float f32_store(float v) { return v; }
#define MAX_OVER_K(NAME, T, LOAD, STORE)                                                       \
void NAME(const T *x, int64_t m, int64_t k, int64_t c, T *y, uint8_t *arg) {                   \
    float best[MAX_K_CHANNELS];                                                                \
    for (int64_t r = 0; r < m; r++) {                                                          \
        const T *xr = x + r * k * c;                                                           \
        uint8_t *ar = arg + r * c;                                                             \
        for (int64_t j = 0; j < c; j++) { best[j] = LOAD(xr[j]); ar[j] = 0; }                  \
        for (int64_t q = 1; q < k; q++) {                                                      \
            const T *xq = xr + q * c;                                                          \
            for (int64_t j = 0; j < c; j++) {                                                  \
                float v = LOAD(xq[j]), b = best[j];                                            \
                int take = (v > b) | ((v != v) & (b == b));                                    \
                best[j] = take ? v : b;                                                        \
                ar[j] = take ? (uint8_t)q : ar[j];                                             \
            }                                                                                  \
        }                                                                                      \
        for (int64_t j = 0; j < c; j++) y[r * c + j] = STORE(best[j]);                         \
    }                                                                                          \
}
MAX_OVER_K(tfn_max_k_f32, float, f32_load, f32_store)
MAX_OVER_K(tfn_max_k_bf16, uint16_t, bf16_load, bf16_store)

/* the backward of y = max_k (x w^T) (x (m, k, cin), w (cout, cin)) given g = dL/dy (m, cout) and
   the argmax arg (m, cout): only row arg[r, c] of neighbourhood r sees channel c, so
   dx[r, arg, :] += g[r, c] w[c, :] and dw[c, :] += g[r, c] x[r, arg, :], float32 accumulation,
   cout * cin multiply-adds per neighbourhood instead of k times that for the dense products.
   dx (m, k, cin) is written in T; dw (cout, cin) float32 is accumulated into (zero it first). */
#define LINEAR_MAX_BACKWARD(NAME, T, LOAD, STORE)                                              \
void NAME(const T *g, const uint8_t *arg, const T *x, const T *w, int64_t m, int64_t k,        \
          int64_t cin, int64_t cout, T *dx, float *dw) {                                       \
    float *acc = (float *)malloc(sizeof(float) * k * cin);                                     \
    float *wf = (float *)malloc(sizeof(float) * cout * cin);                                   \
    for (int64_t j = 0; j < cout * cin; j++) wf[j] = LOAD(w[j]);                               \
    for (int64_t r = 0; r < m; r++) {                                                          \
        const T *xr = x + r * k * cin;                                                         \
        memset(acc, 0, sizeof(float) * k * cin);                                               \
        for (int64_t c = 0; c < cout; c++) {                                                   \
            float gv = LOAD(g[r * cout + c]);                                                  \
            if (gv == 0.0f) continue;                                                          \
            int64_t a = arg[r * cout + c];                                                     \
            float *ar = acc + a * cin, *dwc = dw + c * cin;                                    \
            const float *wc = wf + c * cin;                                                    \
            const T *xa = xr + a * cin;                                                        \
            for (int64_t j = 0; j < cin; j++) { ar[j] += gv * wc[j]; dwc[j] += gv * LOAD(xa[j]); } \
        }                                                                                      \
        T *dxr = dx + r * k * cin;                                                             \
        for (int64_t j = 0; j < k * cin; j++) dxr[j] = STORE(acc[j]);                          \
    }                                                                                          \
    free(acc); free(wf);                                                                       \
}
LINEAR_MAX_BACKWARD(tfn_linear_max_backward_f32, float, f32_load, f32_store)
LINEAR_MAX_BACKWARD(tfn_linear_max_backward_bf16, uint16_t, bf16_load, bf16_store_rne)
"""

_BUILD_TAG = "O3 no-fp-contract march=native|plain"   # part of the cache key
_lib = None
_tried = False


def _build() -> ctypes.CDLL | None:
    if os.environ.get("TFN_NATIVE", "1") == "0":
        return None
    cache = os.environ.get("TFN_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "tfn"))
    tag = hashlib.sha1((_SOURCE + _BUILD_TAG).encode()).hexdigest()[:12]
    lib_path = os.path.join(cache, f"pointops_{tag}.so")
    if not os.path.isfile(lib_path):
        try:
            os.makedirs(cache, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                src = os.path.join(tmp, "pointops.c")
                with open(src, "w") as f:
                    f.write(_SOURCE)
                out = os.path.join(tmp, "pointops.so")
                cc = os.environ.get("CC", "cc")
                base = [cc, "-O3", "-ffp-contract=off", "-fPIC", "-shared", src, "-o", out, "-lm"]
                # this CPU's vector units if the compiler can (-ffp-contract=off keeps the float
                # arithmetic, hence the indices, the same); no OpenMP: torch has its own threads
                for extra in (["-march=native"], []):
                    if subprocess.run(base + extra, capture_output=True, timeout=120).returncode == 0:
                        break
                else:
                    return None
                os.replace(out, lib_path)
        except (OSError, subprocess.SubprocessError):
            return None
    try:
        lib = ctypes.CDLL(lib_path)
    except OSError:
        return None
    i64, f32 = ctypes.c_int64, ctypes.c_float
    ptr = ctypes.c_void_p
    lib.tfn_fps.argtypes = [ptr, i64, i64, ptr]
    lib.tfn_knn.argtypes = [ptr, i64, ptr, i64, f32, i64, ptr, ptr]
    for name in ("tfn_max_k_f32", "tfn_max_k_bf16"):
        getattr(lib, name).argtypes = [ptr, i64, i64, i64, ptr, ptr]
    for name in ("tfn_linear_max_backward_f32", "tfn_linear_max_backward_bf16"):
        getattr(lib, name).argtypes = [ptr, ptr, ptr, ptr, i64, i64, i64, i64, ptr, ptr]
    return lib


def library():
    """The loaded native library, or None (no compiler, disabled)."""
    global _lib, _tried
    if not _tried:
        _tried = True
        _lib = _build()
    return _lib


def _c(a: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def fps(pos: np.ndarray, m: int) -> np.ndarray:
    """pos (n, 3) float32 -> (m,) int64 farthest point sample starting at index 0."""
    pos = _c(pos, np.float32)
    out = np.empty(m, np.int64)
    library().tfn_fps(pos.ctypes.data, len(pos), m, out.ctypes.data)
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


def knn(points: np.ndarray, queries: np.ndarray, k: int, radius2: float = -1.0):
    """k nearest `points` (n, 3) of each query (s, 3), within radius2 if >= 0 -> (idx, d2) (s, k)."""
    points, queries = _c(points, np.float32), _c(queries, np.float32)
    idx = np.empty((len(queries), k), np.int64)
    d2 = np.empty((len(queries), k), np.float32)
    library().tfn_knn(points.ctypes.data, len(points), queries.ctypes.data, len(queries),
                      float(radius2), k, idx.ctypes.data, d2.ctypes.data)
    return idx, d2

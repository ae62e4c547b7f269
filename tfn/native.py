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

static inline float sqd(const float *a, const float *b) {
    float dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
    float s = dx * dx;
    s = s + dy * dy;
    s = s + dz * dz;
    return s;
}

/* farthest point sampling from index 0: out[0..m) */
void tfn_fps(const float *pos, int64_t n, int64_t m, int64_t *out) {
    float *dist = (float *)malloc(sizeof(float) * n);
    for (int64_t i = 0; i < n; i++) dist[i] = INFINITY;
    int64_t last = 0;
    out[0] = 0;
    for (int64_t s = 1; s < m; s++) {
        const float *p = pos + 3 * last;
        float best = -1.0f;
        int64_t arg = 0;
        for (int64_t i = 0; i < n; i++) {
            float d = sqd(pos + 3 * i, p);
            if (d < dist[i]) dist[i] = d;
            if (dist[i] > best) { best = dist[i]; arg = i; }
        }
        last = arg;
        out[s] = last;
    }
    free(dist);
}

/* keep the k smallest (d, index) pairs in a sorted buffer (insertion; k is small) */
static inline void push(float *bd, int64_t *bi, int64_t *cnt, int64_t k, float d, int64_t i) {
    int64_t c = *cnt;
    if (c == k && !(d < bd[c - 1])) return;      /* equal distance: the lower index (earlier) wins */
    int64_t j = (c < k) ? c : k - 1;
    while (j > 0 && d < bd[j - 1]) { bd[j] = bd[j - 1]; bi[j] = bi[j - 1]; j--; }
    bd[j] = d; bi[j] = i;
    if (c < k) *cnt = c + 1;
}

/* for each of s queries: the k nearest of n points with d2 <= r2 (r2 < 0: no radius);
   out_i (s, k), out_d (s, k) (missing: index of the nearest found, distance INFINITY) */
void tfn_knn(const float *pts, int64_t n, const float *qry, int64_t s, float r2, int64_t k,
             int64_t *out_i, float *out_d) {
    for (int64_t q = 0; q < s; q++) {
        float *bd = out_d + q * k;
        int64_t *bi = out_i + q * k, cnt = 0;
        const float *c = qry + 3 * q;
        for (int64_t i = 0; i < n; i++) {
            float d = sqd(pts + 3 * i, c);
            if (r2 >= 0.0f && d > r2) continue;
            push(bd, bi, &cnt, k, d, i);
        }
        for (int64_t j = cnt; j < k; j++) { bd[j] = INFINITY; bi[j] = cnt ? bi[0] : 0; }
    }
}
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


def knn(points: np.ndarray, queries: np.ndarray, k: int, radius2: float = -1.0):
    """k nearest `points` (n, 3) of each query (s, 3), within radius2 if >= 0 -> (idx, d2) (s, k)."""
    points, queries = _c(points, np.float32), _c(queries, np.float32)
    idx = np.empty((len(queries), k), np.int64)
    d2 = np.empty((len(queries), k), np.float32)
    library().tfn_knn(points.ctypes.data, len(points), queries.ctypes.data, len(queries),
                      float(radius2), k, idx.ctypes.data, d2.ctypes.data)
    return idx, d2

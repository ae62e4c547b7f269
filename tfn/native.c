/* Native kernels of tfn (see tfn/native.py, which compiles this file on first use and calls it
   with ctypes). Sections: sampling and neighbour search; max over neighbours and the fused last
   Linear + max (training); BatchNorm + ReLU (training); the grouped first layer (training); the
   fused eval PointNet layer and the register-tiled linear + max (AVX512-BF16). */
#include <stdint.h>
#include <stdlib.h>
#include <math.h>
#include <string.h>
#include <pthread.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

/* the build's cache key (tfn/native_build.py checks it before loading a cached library) */
#ifndef TFN_BUILD_KEY
#define TFN_BUILD_KEY "unkeyed"
#endif
__attribute__((used)) const char tfn_build_key[] = "tfn-build-key:" TFN_BUILD_KEY;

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

/* the same for points lo..hi-1 into d[0..hi-lo) */
static inline void sq_dists_range(const float *c, int64_t n, const float *p, int64_t lo, int64_t hi, float *d) {
    const float *x = c, *y = c + n, *z = c + 2 * n;
    for (int64_t i = lo; i < hi; i++) {
        float dx = x[i] - p[0], dy = y[i] - p[1], dz = z[i] - p[2];
        float s = dx * dx;
        s = s + dy * dy;
        s = s + dz * dz;
        d[i - lo] = s;
    }
}

/* farthest point sampling from index `start`: out[0..m), m <= n distinct indices, each the point
   farthest from those chosen (ties: the lower index); fluidsim.pointcloud.farthest_point_indices
   is the same function in numpy. A chosen point's distance is set to -1, so it is never picked
   again, even among duplicate points. */
void tfn_fps(const float *pos, int64_t n, int64_t m, int64_t start, int64_t *out) {
    float *c = soa(pos, n);
    float *dist = (float *)malloc(sizeof(float) * n), *d = (float *)malloc(sizeof(float) * n);
    for (int64_t i = 0; i < n; i++) dist[i] = INFINITY;
    int64_t last = start;
    out[0] = start;
    for (int64_t s = 1; s < m; s++) {
        dist[last] = -1.0f;
        float p[3] = {pos[3 * last], pos[3 * last + 1], pos[3 * last + 2]};
        float best = -1.0f;
        int64_t i = 0;
#ifdef __AVX512F__
        /* one pass: distance (as sq_dists: no FMA), running minimum, and per lane the maximum and
           the first index attaining it */
        const __m512 px = _mm512_set1_ps(p[0]), py = _mm512_set1_ps(p[1]), pz = _mm512_set1_ps(p[2]);
        __m512 bv = _mm512_set1_ps(-1.0f);
        __m512i bi = _mm512_setzero_si512(), iv = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        const __m512i step = _mm512_set1_epi32(16);
        for (; i < n; i += 16, iv = _mm512_add_epi32(iv, step)) {
            __mmask16 lanes = n - i >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << (n - i)) - 1);
            __m512 dx = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, c + i), px);
            __m512 dy = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, c + n + i), py);
            __m512 dz = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, c + 2 * n + i), pz);
            __m512 sq = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz));
            __m512 v = _mm512_min_ps(sq, _mm512_maskz_loadu_ps(lanes, dist + i));
            _mm512_mask_storeu_ps(dist + i, lanes, v);
            __mmask16 up = _mm512_mask_cmp_ps_mask(lanes, v, bv, _CMP_GT_OQ);  /* strict: a lane keeps its first */
            bv = _mm512_mask_mov_ps(bv, up, v);
            bi = _mm512_mask_mov_epi32(bi, up, iv);
        }
        best = _mm512_reduce_max_ps(bv);
        /* the first index attaining the maximum: the lowest of the lanes' first ones */
        __mmask16 at = _mm512_cmp_ps_mask(bv, _mm512_set1_ps(best), _CMP_EQ_OQ);
        last = _mm512_mask_reduce_min_epi32(at, bi);
#else
        sq_dists(c, n, p, d);
        for (; i < n; i++) {
            float v = d[i] < dist[i] ? d[i] : dist[i];
            dist[i] = v;
            best = v > best ? v : best;
        }
        last = 0;
        while (dist[last] != best) last++;        /* the first index attaining the maximum */
#endif
        out[s] = last;
    }
    free(c); free(dist); free(d);
}

/* (threads section below) run fn over rows [0, m) split over up to `threads` threads */
static int64_t run_rows(void *(*fn)(void *), const void *tmpl, size_t size, int64_t m, int64_t threads,
                        int64_t grain);
#define KNN_GRAIN 128    /* queries per thread at least (starting a thread costs more than a few queries) */

typedef struct { float d; int64_t i; } cand_t;
/* the total order of neighbours: distance, then the lower index */
static inline int cand_less(cand_t a, cand_t b) { return a.d < b.d || (a.d == b.d && a.i < b.i); }

/* Ball query selection. Squared distances d >= 0 are compared by their float bits (for
   non-negative floats the unsigned order of the bits is the order of the values). */
static inline uint32_t fbits(float f) { uint32_t u; memcpy(&u, &f, 4); return u; }
static inline float bitsf(uint32_t u) { float f; memcpy(&f, &u, 4); return f; }

/* the distance bits and indices of the points with d[i] <= limit, in index order; returns their
   number m; db has room for n + 16 and db[m..m+16) is set to UINT32_MAX */
static int64_t compact_within(const float *d, int64_t n, float limit, uint32_t *db, uint32_t *di) {
    int64_t m = 0, i = 0;
#ifdef __AVX512F__
    const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512 lim = _mm512_set1_ps(limit);
    for (; i + 16 <= n; i += 16) {   /* branch-free: compress in registers, store all 16 lanes */
        __m512 x = _mm512_loadu_ps(d + i);
        __mmask16 in = _mm512_cmp_ps_mask(x, lim, _CMP_LE_OQ);
        /* (a compress straight to memory is microcoded and slow on some CPUs, e.g. AMD Zen 4) */
        _mm512_storeu_si512(db + m, _mm512_maskz_compress_epi32(in, _mm512_castps_si512(x)));
        _mm512_storeu_si512(di + m, _mm512_maskz_compress_epi32(in, _mm512_add_epi32(lane, _mm512_set1_epi32((int)i))));
        m += __builtin_popcount((unsigned)in);
    }
#endif
    for (; i < n; i++) {
        db[m] = fbits(d[i]); di[m] = (uint32_t)i;
        m += (d[i] <= limit);
    }
    for (int64_t j = 0; j < 16; j++) db[m + j] = UINT32_MAX;
    return m;
}

/* how many of db[0..m) are <= t (db is padded with UINT32_MAX to a multiple of 16; t < UINT32_MAX) */
static inline int64_t count_at_most(const uint32_t *db, int64_t m, uint32_t t) {
    int64_t c = 0;
#ifdef __AVX512F__
    const __m512i tv = _mm512_set1_epi32((int)t);
    for (int64_t j = 0; j < m; j += 16)
        c += __builtin_popcount((unsigned)_mm512_cmple_epu32_mask(_mm512_loadu_si512(db + j), tv));
#else
    uint32_t c32 = 0;
    for (int64_t j = 0; j < m; j++) c32 += db[j] <= t;
    c = c32;
#endif
    return c;
}

/* out (k): of the m candidates (db, di) the k nearest in the order (distance, index): the nearest
   first, the others in index order. Threshold by bisection on the distance bits (the smallest t
   with k candidates at most t), ties at t to the lowest indices: no sort, no data-dependent
   branches but the final scan. Returns how many were written (min(m, k)). */
static int64_t select_nearest(const uint32_t *db, const uint32_t *di, int64_t m, int64_t k,
                              uint32_t *tmp, int64_t *out_i, float *out_d) {
    if (m == 0) return 0;
    int64_t near = 0;
    for (int64_t j = 1; j < m; j++) near = db[j] < db[near] ? j : near;
    uint32_t t = UINT32_MAX;
    int64_t quota = k;                /* how many candidates at distance t may still be taken */
    if (m > k) {
        uint32_t lo = db[near], hi = 0;
        for (int64_t j = 0; j < m; j++) hi = db[j] > hi ? db[j] : hi;
        while (lo < hi) {
            uint32_t mid = lo + (hi - lo) / 2;
            if (count_at_most(db, m, mid) >= k) hi = mid; else lo = mid + 1;
        }
        t = lo;
        quota = k - (t ? count_at_most(db, m, t - 1) : 0);
    }
    int64_t o = 1, j = 0;             /* tmp (m + 16): positions of the taken ones, branch-free */
    tmp[0] = (uint32_t)near;
#ifdef __AVX512F__
    const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512i tv = _mm512_set1_epi32((int)t);
    for (; j + 16 <= m; j += 16) {
        __m512i u = _mm512_loadu_si512(db + j);
        unsigned take = _mm512_cmplt_epu32_mask(u, tv);
        unsigned eq = _mm512_cmpeq_epu32_mask(u, tv);
        while (eq && quota > 0) { take |= eq & -eq; eq &= eq - 1; quota--; }  /* lowest lanes first */
        if (near >= j && near < j + 16) take &= ~(1u << (near - j));
        _mm512_storeu_si512(tmp + o, _mm512_maskz_compress_epi32((__mmask16)take,
                                                                 _mm512_add_epi32(lane, _mm512_set1_epi32((int)j))));
        o += __builtin_popcount(take);
    }
#endif
    for (; j < m; j++) {
        uint32_t u = db[j];
        int take = (u < t) | ((u == t) & (quota > 0));
        quota -= (u == t) & take;
        tmp[o] = (uint32_t)j;
        o += take & (j != near);
    }
    for (int64_t j = 0; j < o; j++) { out_i[j] = di[tmp[j]]; out_d[j] = bitsf(db[tmp[j]]); }
    return o;
}

/* for each of s queries: the k nearest of n points with d2 <= r2 (r2 < 0: no radius), nearest
   first, then by distance (index_order 0) or by index (index_order 1: a ball query, whose max does
   not care, skips the sort); out_i (s, k), out_d (s, k) (missing: index of the nearest found,
   distance INFINITY). Queries are split over `threads` threads; each is computed alone. */
typedef struct {
    int64_t lo, hi, part;                  /* job_rows */
    const float *c, *qry; int64_t n, k, index_order; float limit; int64_t *out_i; float *out_d;
} knn_job;
static void *knn_rows(void *arg) {
    const knn_job *jb = (const knn_job *)arg;
    const float *c = jb->c, *qry = jb->qry;
    const int64_t n = jb->n, k = jb->k, index_order = jb->index_order;
    const float limit = jb->limit;
    int64_t *out_i = jb->out_i;
    float *out_d = jb->out_d;
    float *d = (float *)malloc(sizeof(float) * (n ? n : 1));
    cand_t *cand = (cand_t *)malloc(sizeof(cand_t) * (n ? n : 1));
    uint32_t *db = (uint32_t *)malloc(sizeof(uint32_t) * (n + 16));
    uint32_t *di = (uint32_t *)malloc(sizeof(uint32_t) * (n + 16));
    uint32_t *tmp = (uint32_t *)malloc(sizeof(uint32_t) * (n + 32));
    for (int64_t q = jb->lo; q < jb->hi; q++) {
        float *bd = out_d + q * k;
        int64_t *bi = out_i + q * k, m = 0;
        if (k <= 4 || !index_order) {     /* keep a sorted buffer while scanning */
            float thr = limit;                /* admit d <= thr while filling, then d < cand[k-1].d */
            for (int64_t lo = 0; lo < n; lo += 16) {
                int64_t hi = lo + 16 < n ? lo + 16 : n;
                float blk[16];
                uint32_t hits = 0;
#ifdef __AVX512F__
                /* distances of 16 points (as sq_dists: no FMA) and which may enter, in registers */
                __mmask16 lanes = hi - lo == 16 ? (__mmask16)0xffff : (__mmask16)((1u << (hi - lo)) - 1);
                const float *p = qry + 3 * q;
                __m512 dx = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, c + lo), _mm512_set1_ps(p[0]));
                __m512 dy = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, c + n + lo), _mm512_set1_ps(p[1]));
                __m512 dz = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, c + 2 * n + lo), _mm512_set1_ps(p[2]));
                __m512 sq = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz));
                hits = _mm512_mask_cmp_ps_mask(lanes, sq, _mm512_set1_ps(thr), _CMP_LE_OQ);
                if (!hits) continue;          /* the common case once the buffer is full */
                _mm512_storeu_ps(blk, sq);
#else
                sq_dists_range(c, n, qry + 3 * q, lo, hi, blk);
                for (int64_t i = lo; i < hi; i++) hits |= (uint32_t)(blk[i - lo] <= thr) << (i - lo);
                if (!hits) continue;
#endif
                for (; hits; hits &= hits - 1) {
                    int64_t i = lo + __builtin_ctz(hits);
                    cand_t cd = {blk[i - lo], i};
                    if (!(cd.d <= limit) || (m == k && !cand_less(cd, cand[k - 1]))) continue;
                    int64_t j = m < k ? m : k - 1;
                    while (j > 0 && cand_less(cd, cand[j - 1])) { cand[j] = cand[j - 1]; j--; }
                    cand[j] = cd;
                    if (m < k) m++;
                    if (m == k) thr = cand[k - 1].d;
                }
            }
            for (int64_t a = 2; a < m && index_order; a++) {     /* the others by index */
                cand_t v = cand[a];
                int64_t j = a;
                while (j > 1 && v.i < cand[j - 1].i) { cand[j] = cand[j - 1]; j--; }
                cand[j] = v;
            }
        } else {                          /* many: compact the candidates, select the k nearest */
            sq_dists(c, n, qry + 3 * q, d);
            m = select_nearest(db, di, compact_within(d, n, limit, db, di), k, tmp, bi, bd);
            for (int64_t j = m; j < k; j++) { bd[j] = INFINITY; bi[j] = m ? bi[0] : 0; }
            continue;
        }
        for (int64_t j = 0; j < m; j++) { bd[j] = cand[j].d; bi[j] = cand[j].i; }
        for (int64_t j = m; j < k; j++) { bd[j] = INFINITY; bi[j] = m ? cand[0].i : 0; }
    }
    free(d); free(cand); free(db); free(di); free(tmp);
    return NULL;
}

void tfn_knn(const float *pts, int64_t n, const float *qry, int64_t s, float r2, int64_t k,
             int64_t index_order, int64_t threads, int64_t *out_i, float *out_d) {
    float *c = soa(pts, n);
    knn_job tmpl = {0, 0, 0, c, qry, n, k, index_order, r2 >= 0.0f ? r2 : INFINITY, out_i, out_d};
    run_rows(knn_rows, &tmpl, sizeof tmpl, s, threads, KNN_GRAIN);
    free(c);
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


/* ---- Threads: run fn on jobs[0..n) (each job a struct of `size` bytes), jobs 1.. on new POSIX
   threads and job 0 on the caller's; a job whose thread cannot start runs on the caller's too. */
#define MAX_THREADS 16
static void run_jobs(void *(*fn)(void *), void *jobs, size_t size, int64_t n) {
    pthread_t tid[MAX_THREADS];
    int64_t started = 0;
    for (int64_t k = 1; k < n; k++)
        if (pthread_create(&tid[k], NULL, fn, (char *)jobs + k * size) == 0) started = k; else break;
    fn(jobs);
    for (int64_t k = 1; k <= started; k++) pthread_join(tid[k], NULL);
    for (int64_t k = started + 1; k < n; k++) fn((char *)jobs + k * size);
}
/* how many threads for `work` items, at least `grain` items each, at most `threads` and MAX_THREADS */
static int64_t thread_count(int64_t threads, int64_t work, int64_t grain) {
    int64_t n = threads < 1 ? 1 : threads > MAX_THREADS ? MAX_THREADS : threads;
    int64_t most = work / grain + 1;
    return n < most ? n : most;
}

/* A job whose rows are split over threads starts with these members (set by run_rows). */
typedef struct { int64_t lo, hi, part; } job_rows;

/* copies of the job template `tmpl` (a struct of `size` bytes starting with job_rows) for rows
   [0, m) split over thread_count(threads, m, grain) threads, part = the thread's index; run fn
   on them; returns the thread count */
static int64_t run_rows(void *(*fn)(void *), const void *tmpl, size_t size, int64_t m, int64_t threads,
                        int64_t grain) {
    int64_t n = thread_count(threads, m, grain);
    char *jobs = (char *)malloc(size * n);
    for (int64_t k = 0; k < n; k++) {
        memcpy(jobs + k * size, tmpl, size);
        job_rows *r = (job_rows *)(jobs + k * size);
        r->lo = m * k / n; r->hi = m * (k + 1) / n; r->part = k;
    }
    run_jobs(fn, jobs, size, n);
    free(jobs);
    return n;
}

/* ---- BatchNorm (training: batch statistics) + ReLU over z (m, c) row-major, fused: the forward
   reads z twice (statistics, then y = max(0, z a + b) with a = gamma * invstd, b = beta - mean a),
   the backward twice (sums, then dz), instead of the five and eight passes over memory of separate
   batch_norm, relu and their backwards. Statistics are accumulated about the first row (a shift
   that keeps the float32 sums of blocks of rows from cancelling) and in double across blocks; the
   ReLU mask of the backward is recomputed from z with the forward's arithmetic, so it is the same.
   Rows are split over `threads` POSIX threads (the sums combined in thread order: deterministic
   for a given thread count). */
#define BN_BLOCK 64
typedef struct {
    int64_t lo, hi, part;                  /* job_rows */
    const void *z, *gy; void *out; int64_t c;
    const float *shift, *a, *b, *mean, *invstd, *scale; const double *sums;
    double *partial;                       /* per-thread sums: thread part at 2 c part (2 c each) */
} bn_job;

/* s1[j], s2[j] (this thread's, in J->partial) = the sums over rows lo..hi of E1 and E2, expressions of row r and channel j
   after the statements PREP (c: the channel count): float32 within blocks of BN_BLOCK rows, double
   across blocks; the inner loop runs over channels and vectorises */
#define BLOCKED_SUMS(J, PREP, E1, E2)                                                           \
    do {                                                                                       \
        int64_t c = (J)->c;                                                                    \
        double *s1 = (J)->partial + 2 * (J)->part * c, *s2 = s1 + c;                           \
        float *f1 = (float *)malloc(sizeof(float) * c), *f2 = (float *)malloc(sizeof(float) * c); \
        for (int64_t j = 0; j < c; j++) { s1[j] = 0.0; s2[j] = 0.0; }                          \
        for (int64_t r0 = (J)->lo; r0 < (J)->hi; r0 += BN_BLOCK) {                             \
            int64_t r1 = r0 + BN_BLOCK < (J)->hi ? r0 + BN_BLOCK : (J)->hi;                    \
            for (int64_t j = 0; j < c; j++) { f1[j] = 0.0f; f2[j] = 0.0f; }                    \
            for (int64_t r = r0; r < r1; r++)                                                  \
                for (int64_t j = 0; j < c; j++) {                                              \
                    PREP                                                                       \
                    f1[j] += (E1);                                                             \
                    f2[j] += (E2);                                                             \
                }                                                                              \
            for (int64_t j = 0; j < c; j++) { s1[j] += f1[j]; s2[j] += f2[j]; }                \
        }                                                                                      \
        free(f1); free(f2);                                                                    \
    } while (0)

/* the four passes, for T = float (f32) and uint16_t holding bfloat16 bits (bf16); the inner loops
   run over channels (contiguous) and vectorise */
#define BN_PASSES(SUF, T, LOAD, STORE)                                                          \
static void *bn_stats_##SUF(void *arg) {     /* sums of (z - shift), (z - shift)^2 */          \
    bn_job *J = (bn_job *)arg;                                                                 \
    const T *z = (const T *)J->z;                                                              \
    BLOCKED_SUMS(J, float v = LOAD(z[r * c + j]) - J->shift[j];, v, v * v);                    \
    return NULL;                                                                               \
}                                                                                              \
static void *bn_apply_##SUF(void *arg) {     /* y = max(0, z a + b) */                         \
    bn_job *J = (bn_job *)arg;                                                                 \
    int64_t c = J->c;                                                                          \
    const float *a = J->a, *b = J->b;                                                          \
    for (int64_t r = J->lo; r < J->hi; r++) {                                                  \
        const T *zr = (const T *)J->z + r * c;                                                 \
        T *yr = (T *)J->out + r * c;                                                           \
        for (int64_t j = 0; j < c; j++) {                                                      \
            float y = LOAD(zr[j]) * a[j] + b[j];                                               \
            yr[j] = STORE(y <= 0.0f ? 0.0f : y);       /* a NaN passes, as in torch.relu */    \
        }                                                                                      \
    }                                                                                          \
    return NULL;                                                                               \
}                                                                                              \
static void *bn_grad_sums_##SUF(void *arg) { /* sums of g, g xhat; g = gy where z a + b > 0 */  \
    bn_job *J = (bn_job *)arg;                                                                 \
    const float *a = J->a, *b = J->b, *mu = J->mean, *is = J->invstd;                          \
    const T *z = (const T *)J->z, *gy = (const T *)J->gy;                                      \
    BLOCKED_SUMS(J, float zz = LOAD(z[r * c + j]);                                             \
                    float g = zz * a[j] + b[j] > 0.0f ? LOAD(gy[r * c + j]) : 0.0f;,           \
                 g, g * ((zz - mu[j]) * is[j]));                                               \
    return NULL;                                                                               \
}                                                                                              \
static void *bn_grad_apply_##SUF(void *arg) { /* dz = scale (g - mean g - xhat mean(g xhat)) */ \
    bn_job *J = (bn_job *)arg;                                                                 \
    int64_t c = J->c;                                                                          \
    const float *a = J->a, *b = J->b, *mu = J->mean, *is = J->invstd, *sc = J->scale;          \
    float *mg = (float *)malloc(sizeof(float) * c), *mgx = (float *)malloc(sizeof(float) * c); \
    for (int64_t j = 0; j < c; j++) { mg[j] = (float)J->sums[j]; mgx[j] = (float)J->sums[c + j]; } \
    for (int64_t r = J->lo; r < J->hi; r++) {                                                  \
        const T *zr = (const T *)J->z + r * c, *gr = (const T *)J->gy + r * c;                 \
        T *dr = (T *)J->out + r * c;                                                           \
        for (int64_t j = 0; j < c; j++) {                                                      \
            float zz = LOAD(zr[j]);                                                            \
            float g = zz * a[j] + b[j] > 0.0f ? LOAD(gr[j]) : 0.0f;                            \
            dr[j] = STORE(sc[j] * (g - mg[j] - ((zz - mu[j]) * is[j]) * mgx[j]));              \
        }                                                                                      \
    }                                                                                          \
    free(mg); free(mgx);                                                                       \
    return NULL;                                                                               \
}
BN_PASSES(f32, float, f32_load, f32_store)
BN_PASSES(bf16, uint16_t, bf16_load, bf16_store_rne)

/* forward: z (m, c) -> y (m, c) (y NULL: the statistics only); mean, var (biased) (c) double,
   with a, b (c) float for the backward. gamma, beta float32. */
void tfn_bn_relu_forward(const void *z, int64_t m, int64_t c, int64_t bf16, const float *gamma,
                         const float *beta, double eps, int64_t threads, void *y, double *mean,
                         double *var, float *a, float *b) {
    float *shift = (float *)malloc(sizeof(float) * c);
    double *s = (double *)malloc(sizeof(double) * 2 * c * MAX_THREADS);
    for (int64_t j = 0; j < c; j++) shift[j] = bf16 ? bf16_load(((const uint16_t *)z)[j]) : ((const float *)z)[j];
    bn_job t = {0, 0, 0, z, NULL, y, c, shift, a, b, NULL, NULL, NULL, NULL, s};
    int64_t used = run_rows(bf16 ? bn_stats_bf16 : bn_stats_f32, &t, sizeof t, m, threads, 1024);
    for (int64_t j = 0; j < c; j++) {
        double s1 = 0.0, s2 = 0.0;
        for (int64_t k = 0; k < used; k++) { s1 += s[2 * k * c + j]; s2 += s[(2 * k + 1) * c + j]; }
        double mu = s1 / (double)m;
        double v = s2 / (double)m - mu * mu;
        v = v > 0.0 ? v : 0.0;
        mean[j] = shift[j] + mu;
        var[j] = v;
        double is = 1.0 / sqrt(v + eps);
        a[j] = (float)(gamma[j] * is);
        b[j] = (float)(beta[j] - mean[j] * gamma[j] * is);
    }
    if (y) run_rows(bf16 ? bn_apply_bf16 : bn_apply_f32, &t, sizeof t, m, threads, 1024);
    free(shift); free(s);
}

/* backward: from gy and z -> dz (m, c) in z's dtype, dgamma, dbeta (c) double. mean, invstd
   (float32) as from the forward; a, b the forward's. */
void tfn_bn_relu_backward(const void *gy, const void *z, int64_t m, int64_t c, int64_t bf16,
                          const float *gamma, const float *mean, const float *invstd, const float *a,
                          const float *b, int64_t threads, void *dz, double *dgamma, double *dbeta) {
    double *s = (double *)malloc(sizeof(double) * 2 * c * MAX_THREADS);
    double *sums = (double *)malloc(sizeof(double) * 2 * c);
    float *scale = (float *)malloc(sizeof(float) * c);
    bn_job t = {0, 0, 0, z, gy, dz, c, NULL, a, b, mean, invstd, scale, sums, s};
    int64_t used = run_rows(bf16 ? bn_grad_sums_bf16 : bn_grad_sums_f32, &t, sizeof t, m, threads, 1024);
    for (int64_t j = 0; j < c; j++) {
        double s1 = 0.0, s2 = 0.0;
        for (int64_t k = 0; k < used; k++) { s1 += s[2 * k * c + j]; s2 += s[(2 * k + 1) * c + j]; }
        dbeta[j] = s1; dgamma[j] = s2;
        sums[j] = s1 / (double)m; sums[c + j] = s2 / (double)m;
        scale[j] = gamma[j] * invstd[j];
    }
    run_rows(bf16 ? bn_grad_apply_bf16 : bn_grad_apply_f32, &t, sizeof t, m, threads, 1024);
    free(s); free(sums); free(scale);
}


/* ---- The first Linear of a PointNet layer on the neighbour rows, from its per-point part:
   z[t, q] = P[j] + R (pos[j] - centre[i]) with i = rows[t], j = nbr[i, q] (P (np, c) and R as
   (3, c) float32; z (m, k, c) in T), and its backward: dP[j] += dz[t, q], dR += dz[t, q] rel^T
   (float32; per-thread sums combined in thread order: deterministic for a thread count). One
   pass that writes z, instead of gathering, concatenating and a K = 3..6 matmul. */
typedef struct {
    int64_t lo, hi, part;                  /* job_rows */
    const float *p, *r, *pos, *centres; const int64_t *nbr, *rows; const void *dz; void *z;
    int64_t k, c, np;
    float *scratch;                        /* backward: thread part's dp (np * c) and dr (3 * c) */
} ga_job;

/* the point in slot q of row t's neighbourhood, and its offset (rx, ry, rz) from the centre */
static inline int64_t ga_neighbour(const ga_job *J, int64_t t, int64_t q, float *rx, float *ry, float *rz) {
    int64_t i = J->rows[t];
    const float *ci = J->centres + 3 * i;
    int64_t j = J->nbr[i * J->k + q];
    *rx = J->pos[3 * j] - ci[0]; *ry = J->pos[3 * j + 1] - ci[1]; *rz = J->pos[3 * j + 2] - ci[2];
    return j;
}

#define GROUPED_AFFINE(SUF, T, LOAD, STORE)                                                     \
static void *ga_fwd_##SUF(void *arg) {                                                         \
    ga_job *J = (ga_job *)arg;                                                                 \
    int64_t k = J->k, c = J->c;                                                                \
    const float *r0 = J->r, *r1 = J->r + c, *r2 = J->r + 2 * c;                                \
    for (int64_t t = J->lo; t < J->hi; t++) {                                                  \
        for (int64_t q = 0; q < k; q++) {                                                      \
            float rx, ry, rz;                                                                  \
            int64_t j = ga_neighbour(J, t, q, &rx, &ry, &rz);                                  \
            const float *pj = J->p + j * c;                                                    \
            T *zr = (T *)J->z + (t * k + q) * c;                                               \
            for (int64_t a = 0; a < c; a++)                                                    \
                zr[a] = STORE(((pj[a] + r0[a] * rx) + r1[a] * ry) + r2[a] * rz);               \
        }                                                                                      \
    }                                                                                          \
    return NULL;                                                                               \
}                                                                                              \
static void *ga_bwd_##SUF(void *arg) {                                                         \
    ga_job *J = (ga_job *)arg;                                                                 \
    int64_t k = J->k, c = J->c;                                                                \
    float *dp = J->scratch + J->part * (J->np + 3) * c, *dr = dp + J->np * c;                  \
    float *d0 = dr, *d1 = dr + c, *d2 = dr + 2 * c;                                            \
    memset(dp, 0, sizeof(float) * (J->np + 3) * c);                                            \
    for (int64_t t = J->lo; t < J->hi; t++) {                                                  \
        for (int64_t q = 0; q < k; q++) {                                                      \
            float rx, ry, rz;                                                                  \
            int64_t j = ga_neighbour(J, t, q, &rx, &ry, &rz);                                  \
            float *dpj = dp + j * c;                                                           \
            const T *g = (const T *)J->dz + (t * k + q) * c;                                   \
            for (int64_t a = 0; a < c; a++) {                                                  \
                float v = LOAD(g[a]);                                                          \
                dpj[a] += v;                                                                   \
                d0[a] += v * rx; d1[a] += v * ry; d2[a] += v * rz;                             \
            }                                                                                  \
        }                                                                                      \
    }                                                                                          \
    return NULL;                                                                               \
}
GROUPED_AFFINE(f32, float, f32_load, f32_store)
GROUPED_AFFINE(bf16, uint16_t, bf16_load, bf16_store_rne)

void tfn_grouped_affine(const float *p, const float *r, const float *pos, const float *centres,
                        const int64_t *nbr, const int64_t *rows, int64_t m, int64_t k, int64_t c,
                        int64_t bf16, int64_t threads, void *z) {
    ga_job t = {0, 0, 0, p, r, pos, centres, nbr, rows, NULL, z, k, c, 0, NULL};
    run_rows(bf16 ? ga_fwd_bf16 : ga_fwd_f32, &t, sizeof t, m, threads, 64);
}

/* dp (np, c) and dr (3, c) float32 are written (not accumulated into) */
void tfn_grouped_affine_backward(const void *dz, const float *pos, const float *centres,
                                 const int64_t *nbr, const int64_t *rows, int64_t m, int64_t k, int64_t c,
                                 int64_t np, int64_t bf16, int64_t threads, float *dp, float *dr) {
    int64_t cap = thread_count(threads, m, 64);
    float *scratch = (float *)malloc(sizeof(float) * cap * (np + 3) * c);
    ga_job t = {0, 0, 0, NULL, NULL, pos, centres, nbr, rows, dz, NULL, k, c, np, scratch};
    int64_t used = run_rows(bf16 ? ga_bwd_bf16 : ga_bwd_f32, &t, sizeof t, m, threads, 64);
    for (int64_t e = 0; e < (np + 3) * c; e++) {
        float v = 0.0f;
        for (int64_t n = 0; n < used; n++) v += scratch[n * (np + 3) * c + e];
        if (e < np * c) dp[e] = v; else dr[e - np * c] = v;
    }
    free(scratch);
}

/* ---- Inference of a PointNet layer, fused: per centre i, max over its neighbours j of
   W3 relu(W2 relu(P_j + R (pos_j - c_i)) + b2), plus b3 (the eval MLP of a set abstraction with
   BatchNorm folded in; P_j = W1x x_j + b1 per point and R = W1rel, both float32, computed by the
   caller). One neighbourhood at a time, every activation stays in the L1/L2 cache instead of
   megabytes of (S * K, C) tensors going through memory between separate matmuls, ReLUs and a max.
   Layer 1 in float32; layers 2 and 3 bfloat16 x bfloat16 with float32 accumulation (AVX512-BF16
   dot products), the precision of the bf16 matmuls it replaces; hidden activations are rounded
   to bf16 (nearest even), the output too. Centres are split over `threads` POSIX threads; every
   centre is computed alone, so the result does not depend on the thread count. */
/* how a fused layer's centres are split over threads: by centre, or with fewer centres than
   threads (a global layer: one per cloud) by output columns in blocks of `width`, each thread
   recomputing layers 1-2; fills (lo, hi, q_lo, q_hi) per thread, returns the thread count */
static int64_t pn_split(int64_t s, int64_t c3, int64_t width, int64_t threads, int64_t part[][4]) {
    int64_t blocks = c3 / width, by_columns = s < threads && blocks > 1;
    int64_t n = by_columns ? thread_count(threads, blocks, 1) : thread_count(threads, s, 1);
    if (by_columns && n > blocks) n = blocks;
    for (int64_t t = 0; t < n; t++) {
        part[t][0] = by_columns ? 0 : s * t / n;
        part[t][1] = by_columns ? s : s * (t + 1) / n;
        part[t][2] = by_columns ? width * (blocks * t / n) : 0;
        part[t][3] = by_columns ? width * (blocks * (t + 1) / n) : c3;
    }
    return n;
}

/* one thread's share of a fused layer; w2, w3 and out are in the layout and dtype of the kernel
   (bf16: VNNI pairs [cin / 2][cout][2], bf16 out; float32: panels [cout / 16][cin][16]) */
typedef struct {
    const int64_t *rows, *nbr; int64_t lo, hi, k;
    const float *pos, *centres, *p1, *r1;      /* r1: (3, c1), the x, y, z columns of W1rel */
    const void *w2, *w3; const float *b2, *b3;
    int64_t c1, c2, c3;
    void *out;
    int64_t q_lo, q_hi;                        /* the layer-3 output columns of this job */
} pn_job;

/* run `fn` on copies of `tmpl` for its s centres split by pn_split (columns in blocks of `width`) */
static void pn_launch(void *(*fn)(void *), const pn_job *tmpl, int64_t s, int64_t width, int64_t threads) {
    int64_t part[MAX_THREADS][4], n = pn_split(s, tmpl->c3, width, threads, part);
    pn_job jobs[MAX_THREADS];
    for (int64_t t = 0; t < n; t++) {
        jobs[t] = *tmpl;
        jobs[t].lo = part[t][0]; jobs[t].hi = part[t][1]; jobs[t].q_lo = part[t][2]; jobs[t].q_hi = part[t][3];
    }
    run_jobs(fn, jobs, sizeof(pn_job), n);
}

#if defined(__AVX512F__) && defined(__AVX512BF16__)
#define PN_FUSED 1

static inline __m512bh pn_bh(__m512i v) { return (__m512bh)v; }

/* rows (a multiple of 4) x cin bf16 (row-major) times w -> 4 x 64 float32 accumulators per tile */
#define PN_TILE(A, CIN, W, COUT, R0, Q0, ACC)                                                  \
    for (int64_t p = 0; p < (CIN) / 2; p++) {                                                  \
        const uint16_t *wp = (W) + (p * (COUT) + (Q0)) * 2;                                    \
        __m512bh b0 = pn_bh(_mm512_loadu_si512(wp)), b1 = pn_bh(_mm512_loadu_si512(wp + 32)); \
        __m512bh b2_ = pn_bh(_mm512_loadu_si512(wp + 64)), b3_ = pn_bh(_mm512_loadu_si512(wp + 96)); \
        for (int r = 0; r < 4; r++) {                                                          \
            int32_t pair; memcpy(&pair, (A) + ((R0) + r) * (CIN) + 2 * p, 4);                  \
            __m512bh a = pn_bh(_mm512_set1_epi32(pair));                                       \
            ACC[r][0] = _mm512_dpbf16_ps(ACC[r][0], a, b0);                                    \
            ACC[r][1] = _mm512_dpbf16_ps(ACC[r][1], a, b1);                                    \
            ACC[r][2] = _mm512_dpbf16_ps(ACC[r][2], a, b2_);                                   \
            ACC[r][3] = _mm512_dpbf16_ps(ACC[r][3], a, b3_);                                   \
        }                                                                                      \
    }

static void *pn_run(void *arg) {
    pn_job *J = (pn_job *)arg;
    const uint16_t *w2 = (const uint16_t *)J->w2, *w3 = (const uint16_t *)J->w3;
    uint16_t *out = (uint16_t *)J->out;
    int64_t k = J->k, kp = (k + 3) / 4 * 4, c1 = J->c1, c2 = J->c2, c3 = J->c3;
    uint16_t *h1 = (uint16_t *)aligned_alloc(64, (size_t)((kp * c1 * 2 + 63) / 64 * 64));
    uint16_t *h2 = (uint16_t *)aligned_alloc(64, (size_t)((kp * c2 * 2 + 63) / 64 * 64));
    for (int64_t t = J->lo; t < J->hi; t++) {
        int64_t i = J->rows[t];
        const int64_t *nb = J->nbr + i * k;
        const float *ci = J->centres + 3 * i;
        for (int64_t r = 0; r < kp; r++) {                 /* layer 1 (float32), padded rows repeat */
            int64_t j = nb[r < k ? r : k - 1];
            __m512 rx = _mm512_set1_ps(J->pos[3 * j] - ci[0]);
            __m512 ry = _mm512_set1_ps(J->pos[3 * j + 1] - ci[1]);
            __m512 rz = _mm512_set1_ps(J->pos[3 * j + 2] - ci[2]);
            const float *pj = J->p1 + j * c1;
            for (int64_t c = 0; c < c1; c += 16) {
                __m512 v = _mm512_loadu_ps(pj + c);
                v = _mm512_fmadd_ps(_mm512_loadu_ps(J->r1 + c), rx, v);
                v = _mm512_fmadd_ps(_mm512_loadu_ps(J->r1 + c1 + c), ry, v);
                v = _mm512_fmadd_ps(_mm512_loadu_ps(J->r1 + 2 * c1 + c), rz, v);
                v = _mm512_max_ps(v, _mm512_setzero_ps());
                _mm256_storeu_si256((__m256i *)(h1 + r * c1 + c), (__m256i)_mm512_cvtneps_pbh(v));
            }
        }
        for (int64_t q0 = 0; q0 < c2; q0 += 64)             /* layer 2: relu(h1 W2 + b2) */
            for (int64_t r0 = 0; r0 < kp; r0 += 4) {
                __m512 acc[4][4];
                for (int r = 0; r < 4; r++)
                    for (int q = 0; q < 4; q++) acc[r][q] = _mm512_loadu_ps(J->b2 + q0 + 16 * q);
                PN_TILE(h1, c1, w2, c2, r0, q0, acc)
                for (int r = 0; r < 4; r++)
                    for (int q = 0; q < 4; q++)
                        _mm256_storeu_si256((__m256i *)(h2 + (r0 + r) * c2 + q0 + 16 * q),
                                            (__m256i)_mm512_cvtneps_pbh(_mm512_max_ps(acc[r][q], _mm512_setzero_ps())));
            }
        for (int64_t q0 = J->q_lo; q0 < J->q_hi; q0 += 64) {  /* layer 3, max over the rows, + b3 */
            __m512 best[4];
            for (int q = 0; q < 4; q++) best[q] = _mm512_set1_ps(-INFINITY);
            for (int64_t r0 = 0; r0 < kp; r0 += 4) {
                __m512 acc[4][4];
                for (int r = 0; r < 4; r++)
                    for (int q = 0; q < 4; q++) acc[r][q] = _mm512_setzero_ps();
                PN_TILE(h2, c2, w3, c3, r0, q0, acc)
                for (int r = 0; r < 4; r++)
                    for (int q = 0; q < 4; q++) best[q] = _mm512_max_ps(best[q], acc[r][q]);
            }
            for (int q = 0; q < 4; q++)
                _mm256_storeu_si256((__m256i *)(out + t * c3 + q0 + 16 * q),
                                    (__m256i)_mm512_cvtneps_pbh(_mm512_add_ps(best[q], _mm512_loadu_ps(J->b3 + q0 + 16 * q))));
        }
    }
    free(h1); free(h2);
    return NULL;
}
#endif

/* out (s, c3) bf16 for the centres rows[0..s); returns 0 when this build has no fused kernel
   (no AVX512-BF16) or the sizes do not fit it (c1 % 16, c2 % 64, c3 % 64, k >= 1) */
int64_t tfn_pointnet_max_bf16(const int64_t *rows, int64_t s, const int64_t *nbr, int64_t k,
                              const float *pos, const float *centres, const float *p1, const float *r1,
                              const uint16_t *w2, const float *b2, const uint16_t *w3, const float *b3,
                              int64_t c1, int64_t c2, int64_t c3, int64_t threads, uint16_t *out) {
#ifdef PN_FUSED
    if (k < 1 || c1 % 16 || c2 % 64 || c3 % 64) return 0;
    pn_job tmpl = {rows, nbr, 0, 0, k, pos, centres, p1, r1, w2, w3, b2, b3, c1, c2, c3, out, 0, 0};
    pn_launch(pn_run, &tmpl, s, 64, threads);
    return 1;
#else
    (void)rows; (void)s; (void)nbr; (void)k; (void)pos; (void)centres; (void)p1; (void)r1; (void)w2;
    (void)b2; (void)w3; (void)b3; (void)c1; (void)c2; (void)c3; (void)threads; (void)out;
    return 0;
#endif
}
/* ---- y = max over k of x w^T with its argmax, x (m, k, cin) bf16, w as VNNI pairs [cin/2][cout][2]
   (the forward of the fused last Linear + max of training): float32 accumulation in registers,
   the maximum rounded to bf16 once; argmax: the first row attaining the maximum (a NaN wins).
   Rows are split over threads; each neighbourhood is computed alone. */
#ifdef PN_FUSED
typedef struct { const uint16_t *x, *w; int64_t lo, hi, k, cin, cout; uint16_t *y; uint8_t *arg; } lm_job;

static void *lm_run(void *p) {
    lm_job *J = (lm_job *)p;
    int64_t k = J->k, kp = (k + 3) / 4 * 4, cin = J->cin, cout = J->cout;
    uint16_t *pad = (uint16_t *)malloc(sizeof(uint16_t) * kp * cin);
    for (int64_t i = J->lo; i < J->hi; i++) {
        const uint16_t *xi = J->x + i * k * cin;
        if (kp != k) {                  /* pad to whole 4-row tiles with copies of the last row */
            memcpy(pad, xi, sizeof(uint16_t) * k * cin);
            for (int64_t r = k; r < kp; r++) memcpy(pad + r * cin, xi + (k - 1) * cin, sizeof(uint16_t) * cin);
            xi = pad;
        }
        for (int64_t q0 = 0; q0 < cout; q0 += 64) {
            __m512 best[4];
            __m512i arg[4];
            for (int q = 0; q < 4; q++) { best[q] = _mm512_set1_ps(-INFINITY); arg[q] = _mm512_setzero_si512(); }
            for (int64_t r0 = 0; r0 < kp; r0 += 4) {
                __m512 acc[4][4];
                for (int r = 0; r < 4; r++)
                    for (int q = 0; q < 4; q++) acc[r][q] = _mm512_setzero_ps();
                PN_TILE(xi, cin, J->w, cout, r0, q0, acc)
                for (int r = 0; r < 4; r++)
                    for (int q = 0; q < 4; q++) {
                        __mmask16 take = _mm512_cmp_ps_mask(acc[r][q], best[q], _CMP_GT_OQ)
                            | (_mm512_cmp_ps_mask(acc[r][q], acc[r][q], _CMP_UNORD_Q)
                               & _mm512_cmp_ps_mask(best[q], best[q], _CMP_ORD_Q));
                        best[q] = _mm512_mask_mov_ps(best[q], take, acc[r][q]);
                        arg[q] = _mm512_mask_mov_epi32(arg[q], take, _mm512_set1_epi32((int)(r0 + r < k ? r0 + r : k - 1)));
                    }
            }
            for (int q = 0; q < 4; q++) {
                _mm256_storeu_si256((__m256i *)(J->y + i * cout + q0 + 16 * q), (__m256i)_mm512_cvtneps_pbh(best[q]));
                _mm_storeu_si128((__m128i *)(J->arg + i * cout + q0 + 16 * q), _mm512_cvtepi32_epi8(arg[q]));
            }
        }
    }
    free(pad);
    return NULL;
}
#endif

/* returns 0 when this build has no kernel (no AVX512-BF16) or the sizes do not fit (cout % 64,
   cin % 2, k in 1..255) */
int64_t tfn_linear_max_bf16(const uint16_t *x, int64_t m, int64_t k, int64_t cin, const uint16_t *w,
                            int64_t cout, int64_t threads, uint16_t *y, uint8_t *arg) {
#ifdef PN_FUSED
    if (cout % 64 || cin % 2 || k < 1 || k > 255) return 0;
    int64_t n = thread_count(threads, m, 1);
    lm_job jobs[MAX_THREADS];
    for (int64_t t = 0; t < n; t++) {
        lm_job j = {x, w, m * t / n, m * (t + 1) / n, k, cin, cout, y, arg};
        jobs[t] = j;
    }
    run_jobs(lm_run, jobs, sizeof(lm_job), n);
    return 1;
#else
    (void)x; (void)m; (void)k; (void)cin; (void)w; (void)cout; (void)threads; (void)y; (void)arg;
    return 0;
#endif
}

/* ---- float32 register-tiled kernels (any CPU): the fused eval PointNet layer and the training
   last Linear + max, as their bf16 twins above but in float32 for CPUs without bf16 instructions.
   Written with GCC/Clang generic vectors of 8 floats (AVX2 ymm registers on x86, two NEON
   registers on ARM); an explicit fused multiply-add where the CPU has one. A tile is 6 rows x
   16 columns (12 accumulators: the register file of AVX2); weights are packed into panels of
   16 output columns, [cout / 16][cin][16] (tfn.native.panels16). Rows of a neighbourhood are
   padded to whole tiles with copies of its last row, which leaves a max unchanged. */
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
#define F32_TILE_ROWS 6

static inline v8f v8_load(const float *p) { v8f v; memcpy(&v, p, sizeof v); return v; }
static inline void v8_store(float *p, v8f v) { memcpy(p, &v, sizeof v); }
static inline v8f v8_set1(float x) { v8f v = {x, x, x, x, x, x, x, x}; return v; }
static inline v8f v8_select(v8i mask, v8f a, v8f b) { return (v8f)(((v8i)a & mask) | ((v8i)b & ~mask)); }
static inline v8f v8_max(v8f a, v8f b) { return v8_select(a > b, a, b); }
static inline v8f v8_relu(v8f a) { return v8_max(a, v8_set1(0.0f)); }
#if defined(__FMA__)
#include <immintrin.h>
static inline v8f v8_fma(v8f a, v8f b, v8f c) { return (v8f)_mm256_fmadd_ps((__m256)a, (__m256)b, (__m256)c); }
#elif defined(__aarch64__) || defined(__FP_FAST_FMAF)
static inline v8f v8_fma(v8f a, v8f b, v8f c) {
    v8f r; for (int i = 0; i < 8; i++) r[i] = __builtin_fmaf(a[i], b[i], c[i]); return r; }
#else
static inline v8f v8_fma(v8f a, v8f b, v8f c) { return a * b + c; }
#endif

/* acc[r] += A[r, :cin] . panel (cin x 16) for the 6 rows of A starting at `a` (row stride lda) */
static inline __attribute__((always_inline)) void f32_tile(const float *a, int64_t lda, const float *panel,
                                                           int64_t cin, v8f acc[F32_TILE_ROWS][2]) {
    for (int64_t c = 0; c < cin; c++) {
        v8f b0 = v8_load(panel + 16 * c), b1 = v8_load(panel + 16 * c + 8);
        for (int r = 0; r < F32_TILE_ROWS; r++) {
            v8f x = v8_set1(a[r * lda + c]);
            acc[r][0] = v8_fma(x, b0, acc[r][0]);
            acc[r][1] = v8_fma(x, b1, acc[r][1]);
        }
    }
}

static inline int64_t f32_padded_rows(int64_t k) { return (k + F32_TILE_ROWS - 1) / F32_TILE_ROWS * F32_TILE_ROWS; }


static void *pnf_run(void *arg) {
    pn_job *J = (pn_job *)arg;
    const float *w2 = (const float *)J->w2, *w3 = (const float *)J->w3;
    float *out = (float *)J->out;
    int64_t k = J->k, kp = f32_padded_rows(k), c1 = J->c1, c2 = J->c2, c3 = J->c3;
    float *h1 = (float *)malloc(sizeof(float) * kp * c1), *h2 = (float *)malloc(sizeof(float) * kp * c2);
    for (int64_t t = J->lo; t < J->hi; t++) {
        int64_t i = J->rows[t];
        const int64_t *nb = J->nbr + i * k;
        const float *ci = J->centres + 3 * i;
        for (int64_t r = 0; r < kp; r++) {                 /* layer 1, padded rows repeat the last */
            int64_t j = nb[r < k ? r : k - 1];
            v8f rx = v8_set1(J->pos[3 * j] - ci[0]), ry = v8_set1(J->pos[3 * j + 1] - ci[1]);
            v8f rz = v8_set1(J->pos[3 * j + 2] - ci[2]);
            const float *pj = J->p1 + j * c1;
            for (int64_t c = 0; c < c1; c += 8) {
                v8f v = v8_fma(v8_load(J->r1 + c), rx, v8_load(pj + c));
                v = v8_fma(v8_load(J->r1 + c1 + c), ry, v);
                v = v8_fma(v8_load(J->r1 + 2 * c1 + c), rz, v);
                v8_store(h1 + r * c1 + c, v8_relu(v));
            }
        }
        for (int64_t q0 = 0; q0 < c2; q0 += 16) {         /* layer 2: relu(h1 W2 + b2) */
            v8f bias0 = v8_load(J->b2 + q0), bias1 = v8_load(J->b2 + q0 + 8);
            for (int64_t r0 = 0; r0 < kp; r0 += F32_TILE_ROWS) {
                v8f acc[F32_TILE_ROWS][2];
                for (int r = 0; r < F32_TILE_ROWS; r++) { acc[r][0] = bias0; acc[r][1] = bias1; }
                f32_tile(h1 + r0 * c1, c1, w2 + q0 * c1, c1, acc);
                for (int r = 0; r < F32_TILE_ROWS; r++) {
                    v8_store(h2 + (r0 + r) * c2 + q0, v8_relu(acc[r][0]));
                    v8_store(h2 + (r0 + r) * c2 + q0 + 8, v8_relu(acc[r][1]));
                }
            }
        }
        for (int64_t q0 = J->q_lo; q0 < J->q_hi; q0 += 16) {  /* layer 3, max over the rows, + b3 */
            v8f best0 = v8_set1(-INFINITY), best1 = best0;
            for (int64_t r0 = 0; r0 < kp; r0 += F32_TILE_ROWS) {
                v8f acc[F32_TILE_ROWS][2];
                for (int r = 0; r < F32_TILE_ROWS; r++) { acc[r][0] = v8_set1(0.0f); acc[r][1] = acc[r][0]; }
                f32_tile(h2 + r0 * c2, c2, w3 + q0 * c2, c2, acc);
                for (int r = 0; r < F32_TILE_ROWS; r++) { best0 = v8_max(best0, acc[r][0]); best1 = v8_max(best1, acc[r][1]); }
            }
            v8_store(out + t * c3 + q0, best0 + v8_load(J->b3 + q0));
            v8_store(out + t * c3 + q0 + 8, best1 + v8_load(J->b3 + q0 + 8));
        }
    }
    free(h1); free(h2);
    return NULL;
}

/* out (s, c3) float32 for the centres rows[0..s): max over the k neighbours j of centre i of
   W3 relu(W2 relu(p1[j] + r1 (pos[j] - centres[i])) + b2) + b3. Returns 0 where the sizes do not
   fit (c1 % 8, c2 % 16, c3 % 16, k < 1). Threads as tfn_pointnet_max_bf16. */
int64_t tfn_pointnet_max_f32(const int64_t *rows, int64_t s, const int64_t *nbr, int64_t k,
                             const float *pos, const float *centres, const float *p1, const float *r1,
                             const float *w2, const float *b2, const float *w3, const float *b3,
                             int64_t c1, int64_t c2, int64_t c3, int64_t threads, float *out) {
    if (k < 1 || c1 % 8 || c2 % 16 || c3 % 16) return 0;
    pn_job tmpl = {rows, nbr, 0, 0, k, pos, centres, p1, r1, w2, w3, b2, b3, c1, c2, c3, out, 0, 0};
    pn_launch(pnf_run, &tmpl, s, 16, threads);
    return 1;
}

typedef struct {
    const float *x, *w; int64_t lo, hi, k, cin, cout; float *y; uint8_t *arg;
    const float *a, *b;                    /* or NULL: the rows are relu(x a + b) (BatchNorm + ReLU) */
} lmf_job;

static void *lmf_run(void *p) {
    lmf_job *J = (lmf_job *)p;
    int64_t k = J->k, kp = f32_padded_rows(k), cin = J->cin, cout = J->cout;
    float *pad = (float *)malloc(sizeof(float) * kp * cin);
    for (int64_t i = J->lo; i < J->hi; i++) {
        const float *xi = J->x + i * k * cin;
        if (J->a) {                     /* the rows through BatchNorm + ReLU, as bn_apply_f32 */
            const float *a = J->a, *b = J->b;
            for (int64_t r = 0; r < k; r++)
                for (int64_t j = 0; j < cin; j++) {
                    float h = xi[r * cin + j] * a[j] + b[j];
                    pad[r * cin + j] = h <= 0.0f ? 0.0f : h;
                }
            xi = pad;
        } else if (kp != k) {
            memcpy(pad, xi, sizeof(float) * k * cin);
            xi = pad;
        }
        if (xi == pad)                  /* pad to whole tiles with copies of the last row */
            for (int64_t r = k; r < kp; r++) memcpy(pad + r * cin, pad + (k - 1) * cin, sizeof(float) * cin);
        for (int64_t q0 = 0; q0 < cout; q0 += 16) {
            v8f best[2] = {v8_set1(-INFINITY), v8_set1(-INFINITY)};
            v8i arg[2] = {{0}, {0}};
            for (int64_t r0 = 0; r0 < kp; r0 += F32_TILE_ROWS) {
                v8f acc[F32_TILE_ROWS][2];
                for (int r = 0; r < F32_TILE_ROWS; r++) { acc[r][0] = v8_set1(0.0f); acc[r][1] = acc[r][0]; }
                f32_tile(xi + r0 * cin, cin, J->w + q0 * cin, cin, acc);
                for (int r = 0; r < F32_TILE_ROWS; r++) {
                    int32_t row = (int32_t)(r0 + r < k ? r0 + r : k - 1);
                    v8i rowv = {row, row, row, row, row, row, row, row};
                    for (int h = 0; h < 2; h++) {   /* the first row attaining the maximum; a NaN wins */
                        v8i take = (acc[r][h] > best[h]) | ((acc[r][h] != acc[r][h]) & (best[h] == best[h]));
                        best[h] = v8_select(take, acc[r][h], best[h]);
                        arg[h] = (rowv & take) | (arg[h] & ~take);
                    }
                }
            }
            for (int h = 0; h < 2; h++) {
                v8_store(J->y + i * cout + q0 + 8 * h, best[h]);
                for (int c = 0; c < 8; c++) J->arg[i * cout + q0 + 8 * h + c] = (uint8_t)arg[h][c];
            }
        }
    }
    free(pad);
    return NULL;
}

/* y (m, cout) = max over k of x w^T, x (m, k, cin) float32, w panels [cout / 16][cin][16], with
   the argmax (uint8): float32 in registers, never the (m, k, cout) product. With a, b (cin) the
   rows are relu(x a + b) instead (a training BatchNorm + ReLU, formed per neighbourhood and never
   stored); NULL: x itself. Returns 0 where the sizes do not fit (cout % 16, k in 1..255). Rows
   are split over threads. */
int64_t tfn_linear_max_f32(const float *x, int64_t m, int64_t k, int64_t cin, const float *w,
                           int64_t cout, const float *a, const float *b, int64_t threads, float *y, uint8_t *arg) {
    if (cout % 16 || k < 1 || k > 255) return 0;
    int64_t n = thread_count(threads, m, 1);
    lmf_job jobs[MAX_THREADS];
    for (int64_t t = 0; t < n; t++) {
        lmf_job j = {x, w, m * t / n, m * (t + 1) / n, k, cin, cout, y, arg, a, b};
        jobs[t] = j;
    }
    run_jobs(lmf_run, jobs, sizeof(lmf_job), n);
    return 1;
}

/* ---- Training: BatchNorm + ReLU fused into the last Linear + max (float32). The forward forms
   h = relu(z a + b) per neighbourhood in a cache-sized buffer (tfn_linear_max_f32 with a, b), so
   h is never stored; this backward goes from g = dL/dy (m, cout) and the argmax straight to
   dL/dz: per neighbourhood i, dh[q, :] = sum over channels c with arg[i, c] = q of g[i, c] w[c, :]
   (in the cache), and the BatchNorm + ReLU backward of dh through z in two passes: pass 1 sums
   gg = dh where z a + b > 0 and gg xhat per channel (and dw[c, :] += g[i, c] h[arg, :]); pass 2
   forms dh again and writes dz = scale (gg - mean(gg) - xhat mean(gg xhat)). Memory: z read
   twice and dz written once, instead of h read, dh written, then dh and z read twice each.
   Sums: float32 per neighbourhood, double across, per thread combined in thread order
   (deterministic for a thread count). */
typedef struct {
    int64_t lo, hi, part;                  /* job_rows: neighbourhoods */
    const float *g, *z, *w, *a, *b, *mean, *invstd, *scale, *mg, *mgx;
    const uint8_t *arg;
    int64_t k, cin, cout;
    double *partial;                       /* pass 1: this thread's sums at 2 cin part */
    float *dw;                             /* pass 1: this thread's dw at cout cin part */
    float *dz;                             /* pass 2 */
} lmb_job;

/* acc (k, cin) = dL/dh of neighbourhood i; with dw: dw += g[i, c] h[arg[i, c], :] */
static void lmb_dh(const lmb_job *J, int64_t i, float *acc, float *dw) {
    int64_t k = J->k, cin = J->cin, cout = J->cout;
    memset(acc, 0, sizeof(float) * k * cin);
    for (int64_t c = 0; c < cout; c++) {
        float gv = J->g[i * cout + c];
        if (gv == 0.0f) continue;
        int64_t q = J->arg[i * cout + c];
        float *aq = acc + q * cin;
        const float *wc = J->w + c * cin;
        for (int64_t j = 0; j < cin; j++) aq[j] += gv * wc[j];
        if (dw) {
            const float *zq = J->z + (i * k + q) * cin;
            float *dwc = dw + c * cin;
            for (int64_t j = 0; j < cin; j++) {
                float h = zq[j] * J->a[j] + J->b[j];
                dwc[j] += gv * (h <= 0.0f ? 0.0f : h);
            }
        }
    }
}

static void *lmb_sums(void *arg) {
    lmb_job *J = (lmb_job *)arg;
    int64_t k = J->k, cin = J->cin;
    const float *a = J->a, *b = J->b, *mu = J->mean, *is = J->invstd;
    double *s1 = J->partial + 2 * J->part * cin, *s2 = s1 + cin;
    float *dw = J->dw + J->part * J->cout * cin;
    float *acc = (float *)malloc(sizeof(float) * k * cin);
    float *f1 = (float *)malloc(sizeof(float) * cin), *f2 = (float *)malloc(sizeof(float) * cin);
    for (int64_t j = 0; j < cin; j++) { s1[j] = 0.0; s2[j] = 0.0; }
    memset(dw, 0, sizeof(float) * J->cout * cin);
    for (int64_t i = J->lo; i < J->hi; i++) {
        lmb_dh(J, i, acc, dw);
        const float *zi = J->z + i * k * cin;
        for (int64_t j = 0; j < cin; j++) { f1[j] = 0.0f; f2[j] = 0.0f; }
        for (int64_t q = 0; q < k; q++)
            for (int64_t j = 0; j < cin; j++) {
                float zz = zi[q * cin + j];
                float g = zz * a[j] + b[j] > 0.0f ? acc[q * cin + j] : 0.0f;
                f1[j] += g;
                f2[j] += g * ((zz - mu[j]) * is[j]);
            }
        for (int64_t j = 0; j < cin; j++) { s1[j] += f1[j]; s2[j] += f2[j]; }
    }
    free(acc); free(f1); free(f2);
    return NULL;
}

static void *lmb_apply(void *arg) {
    lmb_job *J = (lmb_job *)arg;
    int64_t k = J->k, cin = J->cin;
    const float *a = J->a, *b = J->b, *mu = J->mean, *is = J->invstd, *sc = J->scale, *mg = J->mg, *mgx = J->mgx;
    float *acc = (float *)malloc(sizeof(float) * k * cin);
    for (int64_t i = J->lo; i < J->hi; i++) {
        lmb_dh(J, i, acc, NULL);
        const float *zi = J->z + i * k * cin;
        float *di = J->dz + i * k * cin;
        for (int64_t q = 0; q < k; q++)
            for (int64_t j = 0; j < cin; j++) {
                float zz = zi[q * cin + j];
                float g = zz * a[j] + b[j] > 0.0f ? acc[q * cin + j] : 0.0f;
                di[q * cin + j] = sc[j] * (g - mg[j] - ((zz - mu[j]) * is[j]) * mgx[j]);
            }
    }
    free(acc);
    return NULL;
}

/* g (m, cout), arg (m, cout) uint8, z (m, k, cin), w (cout, cin) row-major, gamma, mean, invstd,
   a, b (cin) float32 -> dz (m, k, cin) float32, dgamma, dbeta (cin) double, dw (cout, cin) float32 */
void tfn_bn_relu_linear_max_backward_f32(const float *g, const uint8_t *arg, const float *z, const float *w,
                                         int64_t m, int64_t k, int64_t cin, int64_t cout, const float *gamma,
                                         const float *mean, const float *invstd, const float *a, const float *b,
                                         int64_t threads, float *dz, double *dgamma, double *dbeta, float *dw) {
    double *s = (double *)malloc(sizeof(double) * 2 * cin * MAX_THREADS);
    float *dwp = (float *)malloc(sizeof(float) * cout * cin * MAX_THREADS);
    float *scale = (float *)malloc(sizeof(float) * cin), *mg = (float *)malloc(sizeof(float) * cin);
    float *mgx = (float *)malloc(sizeof(float) * cin);
    lmb_job t = {0, 0, 0, g, z, w, a, b, mean, invstd, scale, mg, mgx, arg, k, cin, cout, s, dwp, dz};
    int64_t used = run_rows(lmb_sums, &t, sizeof t, m, threads, 16);
    double rows = (double)(m * k);
    for (int64_t j = 0; j < cin; j++) {
        double s1 = 0.0, s2 = 0.0;
        for (int64_t p = 0; p < used; p++) { s1 += s[2 * p * cin + j]; s2 += s[(2 * p + 1) * cin + j]; }
        dbeta[j] = s1; dgamma[j] = s2;
        mg[j] = (float)(s1 / rows); mgx[j] = (float)(s2 / rows);
        scale[j] = gamma[j] * invstd[j];
    }
    for (int64_t e = 0; e < cout * cin; e++) {
        float v = 0.0f;
        for (int64_t p = 0; p < used; p++) v += dwp[p * cout * cin + e];
        dw[e] = v;
    }
    run_rows(lmb_apply, &t, sizeof t, m, threads, 16);
    free(s); free(dwp); free(scale); free(mg); free(mgx);
}

/* Sampling and neighbour search: farthest point sampling and the ball query / k nearest. */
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
   not care, skips the sort); or (index_order 2) the first k within r2 in index order, the
   reference PointNet++ ball query's rule. out_i (s, k), out_d (s, k) (missing: index of the
   nearest found, with 2 of the first found, distance INFINITY). Queries are split over `threads`
   threads; each is computed alone. */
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
        if (index_order == 2) {           /* the first k within the radius, in index order */
            for (int64_t lo = 0; lo < n && m < k; lo += 16) {
                int64_t hi = lo + 16 < n ? lo + 16 : n;
                float blk[16];
                sq_dists_range(c, n, qry + 3 * q, lo, hi, blk);
                for (int64_t i = lo; i < hi && m < k; i++)
                    if (blk[i - lo] <= limit) { bd[m] = blk[i - lo]; bi[m] = i; m++; }
            }
            for (int64_t j = m; j < k; j++) { bd[j] = INFINITY; bi[j] = m ? bi[0] : 0; }
            continue;
        }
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

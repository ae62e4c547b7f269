/* The fused eval PointNet layer and the training last Linear + max in bfloat16 (AVX512-BF16). */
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

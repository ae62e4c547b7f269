/* The training first Linear of a PointNet layer from its per-point part. */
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

/* Training BatchNorm + ReLU, fused: two passes each way. */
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

/* The last hidden BatchNorm + ReLU of a training PointNet layer inside its last Linear + max. */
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

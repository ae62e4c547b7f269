/* The fused eval PointNet layer and the training last Linear + max in float32 register tiles. */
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

/* Max over the neighbour axis, and the backward of the fused last Linear + max (any dtype). */
/* max over the neighbour axis of x (m, k, c) -> y (m, c) and arg (m, c): the first k attaining
   the maximum (a NaN wins, as in torch's max); c <= MAX_K_CHANNELS. T is float, or uint16_t
   holding bfloat16 bits (exact: the maximum is one of the inputs). */
#define MAX_K_CHANNELS 1024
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

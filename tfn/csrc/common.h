/* Shared by every kernel file of tfn/csrc (tfn/native.py compiles them as one translation unit,
   in the order of tfn.native.SOURCES, on first use): headers, the build key, bfloat16 bits <->
   float32, and the POSIX thread helpers (deterministic splits: a job's result never depends on
   which thread ran it). */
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


/* bfloat16 (uint16_t bits) and float32 loads and stores: T-generic kernels use LOAD / STORE */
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

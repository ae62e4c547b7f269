/* A spin-then-sleep thread pool for Taichi's CPU parallel loops (see fluidsim/cpu_pool.py).

   Taichi's runtime calls `parallel_for(pool, splits, threads, context, task)` for every parallel
   loop; task(context, thread_id, k) runs the k-th block of the loop. Here the calling thread works
   too, and idle workers spin for a while before they sleep on a futex, so a loop that follows
   another within the spin window starts without any thread wake-up.

   Tasks are claimed from one 64-bit ticket: (job generation << 32) | next block. A claim is a
   compare-and-swap that only succeeds while the ticket still names the claimer's job, so a worker
   that arrives late never takes a block of a later job. The caller returns when every block of its
   job has finished (`done`), whoever ran it: a descheduled worker holds a loop up by at most the
   block it is running, never by blocks it has not claimed.

   Which thread runs a block does not change results: Taichi gives each block its own thread-local
   scratch (prologue/epilogue per block), and the blocks of one loop write what they would write on
   any other thread. */
#define _GNU_SOURCE
#include <limits.h>
#include <linux/futex.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdint.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#define MAX_WORKERS 64

typedef void (*task_fn)(void *context, int thread_id, int block);

static struct {
    _Atomic uint64_t ticket;   /* (generation << 32) | next unclaimed block */
    _Atomic int done;          /* blocks of the current job finished */
    _Atomic(task_fn) fn;
    _Atomic(void *) context;
    _Atomic int splits;
    _Atomic int wake_seq;      /* futex word: bumped by every job */
    _Atomic int sleepers;
    _Atomic int busy;          /* a job is running (a second caller runs its loop serially) */
    _Atomic long long calls;   /* statistics: every parallel_for call, */
    _Atomic long long jobs;    /* those shared with the workers, their blocks, */
    _Atomic long long blocks;
    _Atomic long long wakes;   /* and those that had to wake a sleeping worker */
    int workers;
    long spin_ns;
    pthread_t threads[MAX_WORKERS];
} pool;

static inline void cpu_relax(void) { __builtin_ia32_pause(); }

static long long now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* Run blocks of job `gen` until none is left; returns when this thread finds no block to claim. */
static void run_blocks(uint32_t gen, int thread_id) {
    task_fn fn = atomic_load_explicit(&pool.fn, memory_order_relaxed);
    void *context = atomic_load_explicit(&pool.context, memory_order_relaxed);
    uint32_t splits = (uint32_t)atomic_load_explicit(&pool.splits, memory_order_relaxed);
    uint64_t t = atomic_load_explicit(&pool.ticket, memory_order_acquire);
    for (;;) {
        if ((uint32_t)(t >> 32) != gen || (uint32_t)t >= splits) return;
        if (!atomic_compare_exchange_weak_explicit(&pool.ticket, &t, t + 1, memory_order_acq_rel,
                                                   memory_order_acquire))
            continue; /* t now holds the current ticket */
        fn(context, thread_id, (int)(uint32_t)t);
        atomic_fetch_add_explicit(&pool.done, 1, memory_order_release);
        t = atomic_load_explicit(&pool.ticket, memory_order_acquire);
    }
}

static void *worker_main(void *arg) {
    int thread_id = (int)(intptr_t)arg;
    uint32_t seen = 0;
    for (;;) {
        uint64_t t = atomic_load_explicit(&pool.ticket, memory_order_acquire);
        uint32_t gen = (uint32_t)(t >> 32);
        if (gen != seen) {
            seen = gen;
            run_blocks(gen, thread_id);
            continue;
        }
        /* No new job: spin for spin_ns, then sleep until the next job bumps wake_seq. */
        long long start = now_ns();
        int idle = 1;
        while (idle) {
            for (int k = 0; k < 64; k++) {
                if ((uint32_t)(atomic_load_explicit(&pool.ticket, memory_order_acquire) >> 32) != seen) {
                    idle = 0;
                    break;
                }
                cpu_relax();
            }
            if (idle && now_ns() - start > pool.spin_ns) {
                int seq = atomic_load(&pool.wake_seq);
                atomic_fetch_add(&pool.sleepers, 1);
                if ((uint32_t)(atomic_load(&pool.ticket) >> 32) == seen)
                    syscall(SYS_futex, &pool.wake_seq, FUTEX_WAIT_PRIVATE, seq, NULL, NULL, 0);
                atomic_fetch_sub(&pool.sleepers, 1);
                idle = 0;
            }
        }
    }
    return NULL; /* not reached: workers live as long as the process */
}

/* Taichi's parallel_for signature; `taichi_pool` and `desired_threads` are not used. */
void fluidsim_parallel_for(void *taichi_pool, int splits, int desired_threads, void *context, task_fn fn) {
    (void)taichi_pool;
    (void)desired_threads;
    atomic_fetch_add_explicit(&pool.calls, 1, memory_order_relaxed);
    int expected = 0;
    if (splits <= 1 || pool.workers == 0 ||
        !atomic_compare_exchange_strong(&pool.busy, &expected, 1)) {
        for (int k = 0; k < splits; k++) fn(context, 0, k);
        return;
    }
    uint32_t gen = (uint32_t)(atomic_load_explicit(&pool.ticket, memory_order_relaxed) >> 32) + 1;
    if (gen == 0) gen = 1; /* generation 0 means "no job yet" to a new worker */
    atomic_store_explicit(&pool.done, 0, memory_order_relaxed);
    atomic_store_explicit(&pool.fn, fn, memory_order_relaxed);
    atomic_store_explicit(&pool.context, context, memory_order_relaxed);
    atomic_store_explicit(&pool.splits, splits, memory_order_relaxed);
    atomic_store_explicit(&pool.ticket, (uint64_t)gen << 32, memory_order_seq_cst);
    atomic_fetch_add(&pool.wake_seq, 1);
    if (atomic_load(&pool.sleepers) > 0) {
        syscall(SYS_futex, &pool.wake_seq, FUTEX_WAKE_PRIVATE, INT_MAX, NULL, NULL, 0);
        atomic_fetch_add_explicit(&pool.wakes, 1, memory_order_relaxed);
    }
    run_blocks(gen, pool.workers); /* the caller's thread id follows the workers' */
    /* Wait for blocks other threads still run; yield the vCPU if that takes long (a worker that
       shares it needs it to finish). */
    long long waited = 0;
    while (atomic_load_explicit(&pool.done, memory_order_acquire) < splits) {
        if (++waited > 4096) sched_yield(); else cpu_relax();
    }
    atomic_fetch_add_explicit(&pool.jobs, 1, memory_order_relaxed);
    atomic_fetch_add_explicit(&pool.blocks, splits, memory_order_relaxed);
    atomic_store_explicit(&pool.busy, 0, memory_order_release);
}

/* Start `workers` threads (thread ids 0..workers-1; the caller runs as id `workers`) that spin
   `spin_ns` after a job before they sleep. 0 workers: every loop runs in the caller. Once per
   process; the workers block all signals (Python handles them in its main thread). */
int fluidsim_pool_start(int workers, long spin_ns) {
    static int started = 0;
    if (started) return -1;
    if (workers < 0 || workers > MAX_WORKERS || spin_ns < 0) return -2;
    started = 1;
    pool.spin_ns = spin_ns;
    sigset_t all, old;
    sigfillset(&all);
    pthread_sigmask(SIG_SETMASK, &all, &old);
    int status = 0;
    for (int k = 0; k < workers; k++) {
        if (pthread_create(&pool.threads[k], NULL, worker_main, (void *)(intptr_t)k) != 0) {
            status = -3;
            break;
        }
        pool.workers = k + 1;
    }
    pthread_sigmask(SIG_SETMASK, &old, NULL);
    return status;
}

int fluidsim_pool_workers(void) { return pool.workers; }
long long fluidsim_pool_calls(void) { return atomic_load(&pool.calls); }
long long fluidsim_pool_jobs(void) { return atomic_load(&pool.jobs); }
long long fluidsim_pool_blocks(void) { return atomic_load(&pool.blocks); }
long long fluidsim_pool_wakes(void) { return atomic_load(&pool.wakes); }
void *fluidsim_parallel_for_address(void) { return (void *)&fluidsim_parallel_for; }

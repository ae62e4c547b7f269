/* A spin-then-sleep thread pool for Taichi's CPU parallel loops (see fluidsim/cpu_pool.py).

   Taichi's runtime calls `parallel_for(pool, splits, threads, context, task)` for every parallel
   loop; task(context, thread_id, k) runs the k-th block of the loop. Here the calling thread works
   too, and idle workers spin for a while before they sleep on a futex, so a loop that follows
   another within the spin window starts without any thread wake-up.

   Each thread has a home share of every loop's blocks (thread r: the r-th of T equal runs), so
   that the same particles go to the same core loop after loop and their data stays in that core's
   cache; a thread that has finished its share takes blocks from the others' (in thread order), so
   a late or descheduled thread holds a loop up by at most the block it is running. Every share is
   one 64-bit ticket, (job generation << 32) | (next block << 16) | (end of the share), claimed by
   compare-and-swap; a claim only succeeds while the ticket still names the claimer's job, so a
   worker that arrives late never takes a block of a later job (nor, with the end in the same word,
   reads the end of another job's share). Loops of more than 65535 blocks run on the caller alone.
   The caller returns when every block of its job has finished (`done`), whoever ran it.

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

#define MAX_SPLITS 65535

/* One thread's share of the current job, alone on its cache line. */
typedef struct {
    _Atomic uint64_t ticket;   /* (generation << 32) | (next unclaimed block << 16) | end of the share */
    char pad[64 - sizeof(uint64_t)];
} share_t;

static struct {
    share_t share[MAX_WORKERS + 1];
    _Atomic uint32_t generation;   /* the current job's, published after its shares */
    _Atomic int done;          /* blocks of the current job finished */
    _Atomic(task_fn) fn;
    _Atomic(void *) context;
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

/* Claim and run blocks of job `gen` from share `r` until it has none left. */
static void run_share(uint32_t gen, int r, int thread_id, task_fn fn, void *context) {
    _Atomic uint64_t *ticket = &pool.share[r].ticket;
    uint64_t t = atomic_load_explicit(ticket, memory_order_acquire);
    for (;;) {
        uint32_t next = (uint32_t)(t >> 16) & 0xFFFF, end = (uint32_t)t & 0xFFFF;
        if ((uint32_t)(t >> 32) != gen || next >= end) return;
        if (!atomic_compare_exchange_weak_explicit(ticket, &t, t + (1u << 16), memory_order_acq_rel,
                                                   memory_order_acquire))
            continue; /* t now holds the current ticket */
        fn(context, thread_id, (int)next);
        atomic_fetch_add_explicit(&pool.done, 1, memory_order_release);
        t = atomic_load_explicit(ticket, memory_order_acquire);
    }
}

/* Run blocks of job `gen`: this thread's own share first, then what is left of the others'. */
static void run_blocks(uint32_t gen, int thread_id) {
    task_fn fn = atomic_load_explicit(&pool.fn, memory_order_relaxed);
    void *context = atomic_load_explicit(&pool.context, memory_order_relaxed);
    int threads = pool.workers + 1;
    for (int k = 0; k < threads; k++) run_share(gen, (thread_id + k) % threads, thread_id, fn, context);
}

static void *worker_main(void *arg) {
    int thread_id = (int)(intptr_t)arg;
    uint32_t seen = 0;
    for (;;) {
        uint32_t gen = atomic_load_explicit(&pool.generation, memory_order_acquire);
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
                if (atomic_load_explicit(&pool.generation, memory_order_acquire) != seen) {
                    idle = 0;
                    break;
                }
                cpu_relax();
            }
            if (idle && now_ns() - start > pool.spin_ns) {
                int seq = atomic_load(&pool.wake_seq);
                atomic_fetch_add(&pool.sleepers, 1);
                if (atomic_load(&pool.generation) == seen)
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
    if (splits <= 1 || splits > MAX_SPLITS || pool.workers == 0 ||
        !atomic_compare_exchange_strong(&pool.busy, &expected, 1)) {
        for (int k = 0; k < splits; k++) fn(context, 0, k);
        return;
    }
    uint32_t gen = atomic_load_explicit(&pool.generation, memory_order_relaxed) + 1;
    if (gen == 0) gen = 1; /* generation 0 means "no job yet" to a new worker */
    atomic_store_explicit(&pool.done, 0, memory_order_relaxed);
    atomic_store_explicit(&pool.fn, fn, memory_order_relaxed);
    atomic_store_explicit(&pool.context, context, memory_order_relaxed);
    int threads = pool.workers + 1;
    for (int r = 0; r < threads; r++) {
        uint64_t begin = (uint64_t)((long long)splits * r / threads);
        uint64_t end = (uint64_t)((long long)splits * (r + 1) / threads);
        atomic_store_explicit(&pool.share[r].ticket, ((uint64_t)gen << 32) | (begin << 16) | end,
                              memory_order_release);
    }
    atomic_store_explicit(&pool.generation, gen, memory_order_seq_cst);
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

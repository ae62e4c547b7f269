"""Benchmark suite `tfn` for tools.bench: ToolFlowNet training step and inference on this machine,
against the machine's own limit.

Training step: batch 24 of synthetic segmented clouds (uniform in a 0.6 m box, 30% tool points),
the paper's network, cached sampling/neighbour plans (as tfn.train does), Adam, for 2000 points /
64 neighbours (paper protocol) and 512 / 16 (the `cpu` protocol). Inference: one 2000-point cloud
through `act()` (plan computation included, i.e. the rollout latency). Peak memory: the process's
maximum RSS.

The floor: the network's FLOPs (counted by torch.utils.flop_counter on the PyTorch reference
path: every Linear as a dense GEMM, forward and backward, the model FLOPs of an MFU figure)
divided by the GEMM rate this machine reaches at the chosen precision, measured in the same run
(the best of a few large matmuls on torch's threads). `*_floor_s_*` uses the best rate of the run;
`*_floor_ratio_*` = measured time / floor, with the rate probed right before the timed steps (or
inference calls) it is paired with, the median of those probes: 1.0 would mean every cycle spent
in GEMMs at the machine's best rate. The spread of the probes is in `gemm_gflops_probe_min`.

Serving: the same 2000-point request through tfn.serve on loopback TCP (a server thread, a
PolicyClient) against act() in process, alternating call by call: `serve_overhead_ms_2000`, the
difference of the two medians, carries the inference's jitter; `serve_transport_ms_2000`, the
median over calls of the round trip less the server's own time on it (`server_ms`), is what the
wire format, the sockets and the thread hand-offs add.
"""
from __future__ import annotations

import os
import resource
import time

import numpy as np

import tfn  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch starts its threads)
import torch

from tfn import native
from tfn.data import collate
from tfn.hardware import resolve_precision
from tfn.networks import build_plan
from tfn.perf import tune_malloc
from tfn.policies import PolicyConfig, TaskSpec, build_policy

SPEC = TaskSpec("PourWater-3D", ["tool", "target", "water"], [0, 1, 5])
GEMM_SHAPES = ((2048, 2048, 2048), (4096, 512, 1024), (16384, 128, 256))
"""(M, K, N) of the matmuls whose best rate is the machine's GEMM limit: a square one and two of
the network's own aspect (many rows, a few hundred channels)."""


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=int, default=24)
    parser.add_argument("--steps", type=int, default=4, help="timed training steps per size")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                        help="the MLPs' arithmetic (auto: bf16 where the hardware has it, else fp32)")
    parser.add_argument("--fp32", action="store_true", help="also time the 2000-point step in fp32")
    parser.add_argument("--compile", action="store_true", help="torch.compile the MLPs (adds warm-up)")
    parser.add_argument("--baseline", action="store_true",
                        help="also time the plain path in the same run (fp32, PyTorch sampling and "
                             "neighbour search recomputed every step), for a ratio under the same load")


def _samples(n_points: int, batch: int, cfg: PolicyConfig, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = []
    for b in range(batch):
        pos = torch.from_numpy(rng.uniform(0, 0.6, (n_points, 3)).astype(np.float32))
        cls = torch.from_numpy(rng.choice(3, n_points, p=[0.3, 0.3, 0.4]))
        flow = torch.randn(n_points, 3) * (cls == 0)[:, None]
        plan = build_plan(pos[None], torch.tensor([n_points]), cfg.hierarchy)
        out.append({"pos": pos, "x": torch.nn.functional.one_hot(cls, 3).float(), "tool": cls == 0,
                    "flow": flow, "pivot": torch.zeros(3), "action": torch.zeros(6),
                    "rot_gt": torch.eye(3), "t_gt": torch.zeros(3), "plan": plan})
    return collate(out)


def _observation(n_points: int) -> dict:
    rng = np.random.default_rng(1)
    return {"points": rng.uniform(0, 0.6, (n_points, 3)).astype(np.float32),
            "classes": rng.choice(3, n_points, p=[0.3, 0.3, 0.4]), "pivot": np.zeros(3, np.float32)}


def _policy(n_points: int, k: int, precision: str, compile_: bool):
    torch.manual_seed(0)
    cfg = PolicyConfig(max_points=n_points, neighbors1=k, neighbors2=k, precision=precision)
    policy = build_policy(cfg, SPEC)
    if compile_:
        for m in policy.net.modules():
            if type(m).__name__ == "MLP":
                m.compile(dynamic=True)
    return policy, cfg


def time_train_step(n_points: int, k: int, batch: int, steps: int, precision: str = "auto",
                    compile_: bool = False, cached_plan: bool = True) -> float:
    """Median seconds of a training step after the warm-up steps."""
    return _train_step_times(n_points, k, batch, steps, precision, compile_, cached_plan)[0]


def _train_step_times(n_points, k, batch, steps, precision="auto", compile_=False, cached_plan=True,
                      probe=None):
    """-> (median, best) seconds of `steps` training steps after two warm-up steps (the first two
    steps fault in the process's working set: activations, gradients, Adam's state), and the
    results of `probe()` called right before each timed step (the GEMM rate under the same load)."""
    policy, cfg = _policy(n_points, k, precision, compile_)
    data = _samples(n_points, batch, cfg)
    if not cached_plan:
        data.pop("plan")
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    policy.train()
    times, probes = [], []
    for i in range(steps + 2):                     # the first two steps are the warm-up
        if probe is not None and i >= 2:
            probes.append(probe())
        t0 = time.perf_counter()
        loss, _ = policy.compute_loss(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[2:])), float(np.min(times[2:])), probes


def time_inference(n_points: int, k: int, reps: int, precision: str = "auto",
                   probe=None) -> tuple[float, float, float, list]:
    """-> (median ms per act() call, of which ms for the plan, best ms per act() call, the results
    of `probe()` called before every fifth call)."""
    policy, cfg = _policy(n_points, k, precision, False)
    policy.eval()  # as a loaded checkpoint is (tfn.checkpoint): act() then switches no modes
    obs = _observation(n_points)
    policy.act(obs)
    t_act, t_plan, probes = [], [], []
    pos = torch.from_numpy(obs["points"])[None]
    for i in range(reps):
        if probe is not None and i % 5 == 0:
            probes.append(probe())
        t0 = time.perf_counter()
        policy.act(obs)
        t_act.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        build_plan(pos, torch.tensor([n_points]), cfg.hierarchy)
        t_plan.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t_act)), 1e3 * float(np.median(t_plan)), 1e3 * float(np.min(t_act)), probes


def time_serving(n_points: int, k: int, reps: int, precision: str = "auto") -> tuple[float, float, float]:
    """-> (median ms of act() in process, median ms of the same request through tfn.serve on
    loopback TCP from a PolicyClient, median ms of that round trip less the server's time on it),
    in process and served alternating call by call."""
    import threading

    from tfn.client import PolicyClient
    from tfn.serve import PolicyHandler, PolicyServer

    policy, _ = _policy(n_points, k, precision, False)
    policy.eval()
    obs = _observation(n_points)
    server = PolicyServer(PolicyHandler(policy, {"method": "toolflownet", "path": "bench"}), "tcp://127.0.0.1:*",
                          poll_s=0.01)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    local, remote, transport = [], [], []
    try:
        with PolicyClient(server.endpoint, timeout_s=60) as client:
            for i in range(reps + 2):
                t0 = time.perf_counter()
                policy.act(obs)
                t1 = time.perf_counter()
                client.act(obs["points"], classes=obs["classes"], pivot=obs["pivot"])
                t2 = time.perf_counter()
                if i >= 2:                                   # two warm-up calls
                    local.append(t1 - t0)
                    remote.append(t2 - t1)
                    transport.append(t2 - t1 - 1e-3 * client.last_server_ms)
    finally:
        server.stop()
        thread.join(timeout=5)
        server.close()
    return tuple(1e3 * float(np.median(t)) for t in (local, remote, transport))


def model_flops(n_points: int, k: int, batch: int) -> tuple[float, float]:
    """-> (FLOPs of one training step, forward and backward, of `batch` clouds; FLOPs of one
    inference of one cloud), counted on the PyTorch reference path in float32 (the native kernels
    are invisible to the counter and compute the same functions)."""
    from torch.utils.flop_counter import FlopCounterMode

    policy, cfg = _policy(n_points, k, "fp32", False)
    data = _samples(n_points, batch, cfg)
    with native.disabled():
        policy.train()
        with FlopCounterMode(display=False) as counter:
            loss, _ = policy.compute_loss(data)
            loss.backward()
        train = counter.get_total_flops()
        policy.eval()
        with FlopCounterMode(display=False) as counter:
            policy.act(_observation(n_points))
        infer = counter.get_total_flops()
    return float(train), float(infer)


def gemm_rate(dtype: torch.dtype, reps: int = 3) -> tuple[float, tuple]:
    """-> (the best FLOP/s of torch.matmul over GEMM_SHAPES in `dtype` on torch's threads, its shape)."""
    best, best_shape = 0.0, None
    g = torch.Generator().manual_seed(0)
    for m, kk, n in GEMM_SHAPES:
        a = torch.randn(m, kk, generator=g).to(dtype)
        b = torch.randn(kk, n, generator=g).to(dtype)
        torch.matmul(a, b)
        fastest = min(_timed(lambda: torch.matmul(a, b)) for _ in range(reps))
        rate = 2.0 * m * kk * n / fastest
        if rate > best:
            best, best_shape = rate, (m, kk, n)
    return best, best_shape


def _median_rate(probes: list) -> float:
    return float(np.median([p[0] for p in probes]))


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(args) -> dict:
    steps = 2 if args.quick else args.steps
    reps = 5 if args.quick else 20
    precision = resolve_precision(args.precision, "cpu")
    res = {"native_kernels": native.library() is not None,
           **precision.as_dict(), "torch_threads": torch.get_num_threads(), "malloc_tuned": tune_malloc(),
           "load_avg_1m_before": os.getloadavg()[0]}     # other jobs on the machine inflate timings
    name = precision.name
    # the GEMM rate is probed right before each timed step and each group of inference calls, so
    # a floor ratio pairs a time with the rate under the same load (this machine's speed drifts)
    probe = lambda: gemm_rate(precision.dtype, reps=1)        # noqa: E731
    timed = {}
    for n_points, k, key in ((2000, 64, "2000"), (512, 16, "512")):
        # median of the timed steps (the figure to quote) and the best one (this machine is shared)
        median, best, rates = _train_step_times(n_points, k, args.batch, steps, name, args.compile, probe=probe)
        res[f"train_step_s_{key}"], res[f"train_step_s_{key}_best"] = median, best
        timed[key] = rates
    if args.baseline:
        with native.disabled("pointops"):
            res["train_step_s_2000_plain_fp32"] = time_train_step(2000, 64, args.batch, 1, "fp32", False, False)
    if args.fp32 and name != "fp32":
        res["train_step_s_2000_fp32"] = time_train_step(2000, 64, args.batch, steps, "fp32")
    (res["infer_ms_2000"], res["infer_plan_ms_2000"], res["infer_ms_2000_best"],
     infer_rates) = time_inference(2000, 64, reps, name, probe=probe)
    (res["serve_inprocess_ms_2000"], res["serve_roundtrip_ms_2000"],
     res["serve_transport_ms_2000"]) = time_serving(2000, 64, reps, name)
    res["serve_overhead_ms_2000"] = res["serve_roundtrip_ms_2000"] - res["serve_inprocess_ms_2000"]
    probes = [gemm_rate(precision.dtype)] + infer_rates + [r for rates in timed.values() for r in rates]
    rate, shape = max(probes, key=lambda p: p[0])
    res["gemm_gflops"], res["gemm_shape"] = rate / 1e9, list(shape)
    res["gemm_gflops_probe_min"] = min(p[0] for p in probes) / 1e9
    for n_points, k, key in ((2000, 64, "2000"), (512, 16, "512")):
        train_flops, infer_flops = model_flops(n_points, k, args.batch)
        res[f"train_step_gflop_{key}"] = train_flops / 1e9
        res[f"train_step_floor_s_{key}"] = train_flops / rate
        res[f"train_step_floor_ratio_{key}"] = res[f"train_step_s_{key}"] * _median_rate(timed[key]) / train_flops
        if key == "2000":
            res["infer_gflop_2000"] = infer_flops / 1e9
            res["infer_floor_ms_2000"] = 1e3 * infer_flops / rate
            res["infer_floor_ratio_2000"] = res["infer_ms_2000"] / 1e3 * _median_rate(infer_rates) / infer_flops
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["load_avg_1m_after"] = os.getloadavg()[0]
    for k, v in res.items():
        print(f"tfn {k}: {v:.4g}" if isinstance(v, float) else f"tfn {k}: {v}")
    return res

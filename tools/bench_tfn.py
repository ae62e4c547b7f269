"""Benchmark suite `tfn` for tools.bench: ToolFlowNet training step and inference on this machine.

Training step: batch 24 of synthetic segmented clouds (uniform in a 0.6 m box, 30% tool points),
the paper's network, cached sampling/neighbour plans (as tfn.train does), Adam, for 2000 points /
64 neighbours (paper protocol) and 512 / 16. Inference: one 2000-point cloud through `act()`
(plan computation included, i.e. the rollout latency). Peak memory: the process's maximum RSS.
"""
from __future__ import annotations

import os
import resource
import time

import numpy as np

import tfn  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch starts its threads)
import torch

from tfn.data import collate
from tfn.networks import build_plan
from tfn.perf import tune_malloc
from tfn.policies import PolicyConfig, TaskSpec, build_policy

SPEC = TaskSpec("PourWater-3D", ["tool", "target", "water"], [0, 1, 5])


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=int, default=24)
    parser.add_argument("--steps", type=int, default=4, help="timed training steps per size")
    parser.add_argument("--fp32", action="store_true", help="also time without bf16 autocast")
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


def _policy(n_points: int, k: int, bf16: bool, compile_: bool):
    torch.manual_seed(0)
    cfg = PolicyConfig(max_points=n_points, neighbors1=k, neighbors2=k, bf16=bf16)
    policy = build_policy(cfg, SPEC)
    if compile_:
        for m in policy.net.modules():
            if type(m).__name__ == "MLP":
                m.compile(dynamic=True)
    return policy, cfg


def time_train_step(n_points: int, k: int, batch: int, steps: int, bf16: bool = True,
                    compile_: bool = False, cached_plan: bool = True) -> float:
    """Median seconds of a training step after one warm-up step."""
    return _train_step_times(n_points, k, batch, steps, bf16, compile_, cached_plan)[0]


def _train_step_times(n_points, k, batch, steps, bf16=True, compile_=False, cached_plan=True):
    """-> (median, best) seconds of `steps` training steps after one warm-up step."""
    policy, cfg = _policy(n_points, k, bf16, compile_)
    data = _samples(n_points, batch, cfg)
    if not cached_plan:
        data.pop("plan")
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    policy.train()
    times = []
    for i in range(steps + 1):                     # the first step is a warm-up
        t0 = time.perf_counter()
        loss, _ = policy.compute_loss(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:])), float(np.min(times[1:]))


def time_inference(n_points: int, k: int, reps: int, bf16: bool = True) -> tuple[float, float, float]:
    """-> (median ms per act() call, of which ms for the plan, best ms per act() call)."""
    policy, cfg = _policy(n_points, k, bf16, False)
    policy.eval()  # as a loaded checkpoint is (tfn.checkpoint): act() then switches no modes
    rng = np.random.default_rng(1)
    obs = {"points": rng.uniform(0, 0.6, (n_points, 3)).astype(np.float32),
           "classes": rng.choice(3, n_points, p=[0.3, 0.3, 0.4]), "pivot": np.zeros(3, np.float32)}
    policy.act(obs)
    t_act, t_plan = [], []
    pos = torch.from_numpy(obs["points"])[None]
    for _ in range(reps):
        t0 = time.perf_counter()
        policy.act(obs)
        t_act.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        build_plan(pos, torch.tensor([n_points]), cfg.hierarchy)
        t_plan.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t_act)), 1e3 * float(np.median(t_plan)), 1e3 * float(np.min(t_act))


def run(args) -> dict:
    steps = 2 if args.quick else args.steps
    reps = 5 if args.quick else 20
    res = {"torch_threads": torch.get_num_threads(), "malloc_tuned": tune_malloc(),
           "load_avg_1m_before": os.getloadavg()[0]}     # other jobs on the machine inflate timings
    # median of the timed steps (the figure to quote) and the best one (this machine is shared)
    res["train_step_s_2000"], res["train_step_s_2000_best"] = _train_step_times(2000, 64, args.batch, steps, True,
                                                                                args.compile)
    res["train_step_s_512"], res["train_step_s_512_best"] = _train_step_times(512, 16, args.batch, steps, True,
                                                                              args.compile)
    if args.baseline:
        from tfn import pointops
        pointops.USE_NATIVE = False
        try:
            res["train_step_s_2000_plain_fp32"] = time_train_step(2000, 64, args.batch, 1, False, False, False)
        finally:
            pointops.USE_NATIVE = True
    if args.fp32:
        res["train_step_s_2000_fp32"] = time_train_step(2000, 64, args.batch, steps, False)
    res["infer_ms_2000"], res["infer_plan_ms_2000"], res["infer_ms_2000_best"] = time_inference(2000, 64, reps)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["load_avg_1m_after"] = os.getloadavg()[0]
    for k, v in res.items():
        print(f"tfn {k}: {v:.4g}" if isinstance(v, float) else f"tfn {k}: {v}")
    return res

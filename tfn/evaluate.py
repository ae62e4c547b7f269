"""Evaluate a checkpoint by closed-loop rollouts.

    python -m tfn.evaluate --checkpoint PATH [--episodes N] [--seed S] [--set KEY=VALUE ...] [--video] [--json]

PATH is a checkpoint file or a run directory (its best.pt). Episodes use seeds S .. S + N - 1
(default: the run's held-out evaluation seeds). The env is the run's own (its
`data.task_overrides`); each `--set KEY=VALUE` (YAML value, dotted keys) changes one task option
on top of those, e.g. `--set collision=slide`, to ask how the same weights fare under another
rule; the task refuses keys it does not have. `--video` writes one MP4 per episode to videos/
next to the checkpoint (tasks.video.write_video: a GIF where ffmpeg cannot write the MP4), each
frame drawn as the demonstrator's videos are (the task's video camera and style: for the tasks,
liquid water in glass containers), overlaid with the cloud the policy saw, its predicted flow and
the flow of the SVD's transform (tasks.overlay), and captioned with the step, the task's
measures and success (tasks.video.CaptionRecorder); it needs an env that renders `rgb_array`
frames. With `--json` the last line is a JSON object with `success_rate`, `episodes` (and
`videos`, the files written).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from fluidsim.configtools import parse_overrides
from tasks.video import CaptionRecorder, write_video

from .checkpoint import load_raw, policy_from_payload
from .cli import add_rollout_arguments
from .config import config_from_dict
from .perf import tune_malloc
from .policies import TaskSpec
from .rollout import run_env, run_episodes, spec_field, success_rate

DEFAULT_VIDEO_FPS = 10.0   # frames per second of a video when the env's metadata names no render_fps


def open_run_env(checkpoint_path: str, task_overrides: dict | None = None, **extra):
    """The checkpoint's payload and config and its run's env (`run_env`) -> (payload, cfg, env,
    the overrides the env was made with)."""
    payload = load_raw(checkpoint_path)
    cfg = config_from_dict(payload["config"])
    env, overrides = run_env(payload["task"], cfg, task_overrides, **extra)
    return payload, cfg, env, overrides


def policy_for_env(payload: dict, env):
    """The checkpoint's policy, refused (ValueError) where its task, classes or action dims are not the env's."""
    info = env.unwrapped.spec_info
    expect = TaskSpec(payload["task"], list(spec_field(info, "class_names")),
                      [int(d) for d in spec_field(info, "action_dims")])
    return policy_from_payload(payload, expect)[0]


def eval_seeds(cfg, episodes: int | None = None, seed: int | None = None) -> list[int]:
    """Seeds seed .. seed + episodes - 1; defaults: the run's `eval.seed_start` and `eval.episodes`."""
    n = cfg.eval.episodes if episodes is None else int(episodes)
    if n < 1:
        raise ValueError(f"--episodes must be at least 1, got {n}")
    start = cfg.eval.seed_start if seed is None else int(seed)
    return list(range(start, start + n))


def evaluate(checkpoint_path: str, episodes: int | None = None, seed: int | None = None,
             video: bool = False, progress: bool = True, task_overrides: dict | None = None) -> dict:
    """Roll the checkpoint's policy out for `episodes` seeds from `seed` (defaults: the run's eval
    settings), in the run's env with `task_overrides` (nested task options) merged over the run's
    own; -> the summary dict that `--json` prints, whose `task_overrides` are those the env was
    made with. `progress` is accepted for callers that pass it; evaluation prints no progress bar."""
    payload, cfg, env, overrides = open_run_env(checkpoint_path, task_overrides,
                                                **({"render_mode": "rgb_array"} if video else {}))
    if video:
        env = CaptionRecorder(env)
    policy = policy_for_env(payload, env)
    seeds = eval_seeds(cfg, episodes, seed)
    frames: list = []
    on_frame = frames.append if video else None
    act = (lambda obs, info: policy.act(obs)) if not video else _overlaying_actor(policy, env, frames)
    fps = float((getattr(env, "metadata", None) or {}).get("render_fps") or DEFAULT_VIDEO_FPS)
    results, videos = [], []
    for s in seeds:
        frames.clear()
        results += run_episodes(env, act, [s], cfg.eval.max_steps, on_frame, False)
        if video:
            if not frames or frames[0] is None:
                raise ValueError("the env returned no frames from render(); --video needs an env that renders "
                                 "render_mode='rgb_array' frames")
            path = os.path.join(os.path.dirname(payload["path"]), "videos", f"episode_{s}.mp4")
            videos.append(write_video(path, frames, fps, captions=env.captions))
    env.close()
    return {"checkpoint": payload["path"], "task": payload["task"], "method": payload["method"],
            "protocol": cfg.protocol, "task_overrides": overrides,
            "success_rate": success_rate(results), "episodes": len(results),
            "seeds": [seeds[0], seeds[-1]] if seeds else [], "results": results, **policy.precision.as_dict(),
            **({"videos": videos} if video else {})}


def _overlaying_actor(policy, env, frames: list, scale: float = 10.0):
    """act(obs, info) that also draws, on the frame of the state it acts from (the last one
    appended by run_episodes), the cloud the policy saw, its predicted flow and the SVD's flow.
    scale: arrow length drawn per metre of flow, fixed for the whole video."""
    from tasks.overlay import dot_radius, overlay_prediction   # only with --video: PIL and the simulator

    camera = getattr(getattr(env.unwrapped, "observer", None), "video_camera", None)

    def act(obs, info):
        prediction = policy.predict_flow(obs)
        if camera is not None and frames and frames[-1] is not None:
            frames[-1] = overlay_prediction(frames[-1], camera, prediction, scale=scale,
                                            radius=dot_radius(frames[-1].shape[0]))
        return prediction["action"]

    return act


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.evaluate", description=__doc__.splitlines()[0])
    add_rollout_arguments(parser)
    parser.add_argument("--video", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    tune_malloc()
    try:
        out = evaluate(args.checkpoint, args.episodes, args.seed, args.video,
                       task_overrides=parse_overrides(args.set))
    except (FileNotFoundError, ValueError) as e:
        parser.exit(2, f"error: {e}\n")
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print(f"{out['method']} on {out['task']}: success {out['success_rate']:.3f} over {out['episodes']} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The command line every task shares: run its demonstrator (`--demo`) or write a dataset (`--generate N`).

    python -m tasks.<module> --demo [--dof D] [--seed S] [--episodes N] [--out DIR] [--overlay] [--still] [--json]
    python -m tasks.<module> --generate N [--dof D] [--out DIR] [--seed S] [--json]

A task family (`FAMILIES`: PourWater with dof 3|6, ScoopBall with dof 4|6) names its tasks
"<family>-<dof>D". --demo writes DIR/<family>_<dof>d_seed<S>.mp4 per episode (the task's video
camera and style, one frame per env step, each captioned with the step, the task's measures and
success; GIF if MP4 cannot be written; --overlay draws the observed cloud in class colours and
the executed action's tool flow as arrows on every frame; --still also writes a PNG of 8 of its
frames beside it, DIR/<family>_<dof>d_seed<S>.png), prints each episode's success and the
task's own measures (its env class's `episode_report`), then a summary; with --json the last line
is one JSON object: task, episodes, seed, success_rate, mean_<measure> (the env's
`summary_mean`), seconds_per_episode and the per-episode list. Episode i uses seed S + i.
--generate writes N successful demonstrations (tasks.generate) and, with --json, a JSON line
with the path, the episode count, the manifest's counts and the seconds it took.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

# family -> (module run as `python -m tasks.<module>`, the dofs it has, the default dof)
FAMILIES: dict[str, tuple[str, tuple[int, ...], int]] = {
    "PourWater": ("pour", (3, 6), 3),
    "ScoopBall": ("scoop", (4, 6), 4),
}
OVERLAY_FLOW_SCALE = 10.0   # arrows drawn 10x the per-inner-step flow: ~0.08 m at PourWater's bounds


def _parser(family: str) -> argparse.ArgumentParser:
    module, dofs, default = FAMILIES[family]
    p = argparse.ArgumentParser(prog=f"python -m tasks.{module}",
                                description=f"{family}: run the scripted demonstrator or write a dataset")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--demo", action="store_true", help="run the scripted demonstrator")
    mode.add_argument("--generate", type=int, metavar="N", help="write N successful demonstrations")
    p.add_argument("--dof", type=int, choices=dofs, default=default)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--out", default=None, help=f"output folder (default out/demo or data/{family}-<dof>D)")
    p.add_argument("--json", action="store_true", help="end with one JSON summary line")
    p.add_argument("--no-video", action="store_true", help="--demo: skip the videos (faster)")
    p.add_argument("--still", action="store_true",
                   help="--demo: also write a PNG of 8 frames of each video beside it (a storyboard)")
    p.add_argument("--overlay", action="store_true",
                   help="--demo: draw the point cloud and the tool flow (x10) on the video frames")
    p.add_argument("--stop-on-success", action="store_true",
                   help="--demo: end each episode at its first successful step (the same success rate "
                        "where success, once reached, stays: ScoopBall; not PourWater)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="task config override, YAML value (e.g. scene.gap=[0.1,0.1]); repeatable")
    return p


def parse_set(items) -> dict:
    """--set KEY=VALUE items -> {key: YAML value}."""
    import yaml
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        out[key] = yaml.safe_load(value)
    return out


def _overlay(frames: list, steps: list, camera) -> list:
    """frames[t] shows the state steps[t] acted from; draw its cloud and executed flow on it."""
    from .overlay import dot_radius, overlay_step

    out = list(frames)
    for t, step in enumerate(steps):
        out[t] = overlay_step(frames[t], camera, step, step["action"], scale=OVERLAY_FLOW_SCALE,
                              radius=dot_radius(frames[t].shape[0]))
    return out


def run_demo(task: str, seed: int, episodes: int, out_dir: str | None, video: bool, overrides: dict,
             overlay: bool = False, stop_on_success: bool = False, still: bool = False) -> dict:
    """Run the demonstrator of `task` on seeds seed .. seed + episodes - 1; -> the JSON summary."""
    import tasks
    from .generate import record_episode
    from .video import CaptionRecorder, write_storyboard, write_video

    env = CaptionRecorder(tasks.make(task, **overrides))
    report = tuple(getattr(env.unwrapped, "episode_report", ()))
    mean_key = getattr(env.unwrapped, "summary_mean", None)
    fps = env.metadata["render_fps"]
    results = []
    t_all = time.time()
    for i in range(episodes):
        s = seed + i
        frames = [] if video and out_dir else None
        t0 = time.time()
        steps, info = record_episode(env, s, on_frame=frames.append if frames is not None else None,
                                     stop_on_success=stop_on_success)
        seconds = time.time() - t0
        r = {"seed": s, "success": bool(info["success"])}
        r.update({key: round(float(info[key]), 4) for key, _ in report})
        r.update(particles=info["num_particles"], seconds=round(seconds, 2))
        if frames and overlay:
            frames = _overlay(frames, steps, env.unwrapped.observer.video_camera)
        if frames:
            stem = os.path.join(out_dir, f"{task.lower().replace('-', '_')}_seed{s}")
            r["video"] = write_video(stem + ".mp4", frames, fps, captions=env.captions)
            if still:
                r["still"] = write_storyboard(stem + ".png", frames, env.captions)
        results.append(r)
        measures = "".join(f" {label}={r[key]:.3f}" for key, label in report)
        print(f"episode {i} seed {s}: success={r['success']}{measures} "
              f"particles={r['particles']} {seconds:.1f}s" + (f" -> {r['video']}" if frames else ""), flush=True)
    env.close()
    n = max(1, len(results))
    summary = {"task": task, "episodes": len(results), "seed": seed,
               "success_rate": sum(r["success"] for r in results) / n}
    if mean_key:
        summary[f"mean_{mean_key}"] = sum(r[mean_key] for r in results) / n
    summary.update(seconds_per_episode=(time.time() - t_all) / n, results=results)
    return summary


def main(family: str, argv=None) -> int:
    """`python -m tasks.<module>` of task family `family` (see the module docstring)."""
    if family not in FAMILIES:
        raise KeyError(f"unknown task family {family!r}; valid: {sorted(FAMILIES)}")
    args = _parser(family).parse_args(argv)
    task = f"{family}-{args.dof}D"
    overrides = parse_set(args.set)
    if args.demo:
        summary = run_demo(task, args.seed, args.episodes, args.out or "out/demo", not args.no_video, overrides,
                           overlay=args.overlay, stop_on_success=args.stop_on_success, still=args.still)
        print(f"{task}: success {summary['success_rate']:.3f} over {summary['episodes']} episode(s), "
              f"{summary['seconds_per_episode']:.1f} s per episode")
        if args.json:
            print(json.dumps(summary))
        return 0
    import tasks
    t0 = time.time()
    out = args.out or f"data/{task}"
    path = tasks.generate_dataset(task, args.generate, out, args.seed, **overrides)
    from .dataset import DemoDataset
    ds = DemoDataset(path, task=task)
    counts = ds.manifest["counts"]
    print(f"{task}: {ds.num_episodes} demonstrations in {path} ({counts['failed']} failed seeds discarded)")
    if args.json:
        print(json.dumps({"task": task, "path": path, "episodes": ds.num_episodes, "counts": counts,
                          "seconds": time.time() - t0}))
    return 0


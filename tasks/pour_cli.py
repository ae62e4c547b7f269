"""Command line of PourWater: run the demonstrator (`--demo`) or write a dataset (`--generate N`).

    python -m tasks.pour --demo [--dof 3|6] [--seed S] [--episodes N] [--out DIR] [--overlay] [--json]
    python -m tasks.pour --generate N --dof 3 --out DIR [--seed S]

--demo writes DIR/pourwater_<dof>d_seed<S>.mp4 per episode (the task camera's RGB view; GIF if
MP4 cannot be written; --overlay draws the observed cloud in class colours and the executed action's
tool flow as arrows on every frame), prints each episode's success and fractions, then a summary; with --json
the last line is one JSON object (success_rate, episodes, seconds_per_episode, per-episode list).
Episode i uses seed S + i.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tasks.pour", description=__doc__.split("\n\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--demo", action="store_true", help="run the scripted demonstrator")
    mode.add_argument("--generate", type=int, metavar="N", help="write N successful demonstrations")
    p.add_argument("--dof", type=int, choices=(3, 6), default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--out", default=None, help="output folder (default out/demo or data/PourWater-<dof>D)")
    p.add_argument("--json", action="store_true", help="end with one JSON summary line")
    p.add_argument("--no-video", action="store_true", help="--demo: skip the videos (faster)")
    p.add_argument("--overlay", action="store_true",
                   help="--demo: draw the point cloud and the tool flow (x10) on the video frames")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="task config override, YAML value (e.g. scene.gap=[0.1,0.1]); repeatable")
    return p


def _overrides(items) -> dict:
    import yaml
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        out[key] = yaml.safe_load(value)
    return out


OVERLAY_FLOW_SCALE = 10.0   # arrows drawn 10x the per-inner-step flow: ~0.08 m at PourWater's bounds


def _overlay(frames: list, steps: list, camera) -> list:
    """frames[t] shows the state steps[t] acted from; draw its cloud and executed flow on it."""
    from .overlay import overlay_step

    out = list(frames)
    for t, step in enumerate(steps):
        out[t] = overlay_step(frames[t], camera, step, step["action"], scale=OVERLAY_FLOW_SCALE)
    return out


def run_demo(task: str, seed: int, episodes: int, out_dir: str | None, video: bool, overrides: dict,
             overlay: bool = False) -> dict:
    import tasks
    from .generate import record_episode
    from .video import write_video

    env = tasks.make(task, **overrides)
    fps = env.metadata["render_fps"]
    results = []
    t_all = time.time()
    for i in range(episodes):
        s = seed + i
        frames = [] if video and out_dir else None
        t0 = time.time()
        steps, info = record_episode(env, s, on_frame=frames.append if frames is not None else None)
        seconds = time.time() - t0
        r = {"seed": s, "success": bool(info["success"]), "fraction_in_target": round(info["fraction_in_target"], 4),
             "fraction_in_cup": round(info["fraction_in_cup"], 4), "fraction_spilled": round(info["fraction_spilled"], 4),
             "particles": info["num_particles"], "seconds": round(seconds, 2)}
        if frames and overlay:
            frames = _overlay(frames, steps, env.unwrapped.observer.video_camera)
        if frames:
            r["video"] = write_video(os.path.join(out_dir, f"{task.lower().replace('-', '_')}_seed{s}.mp4"),
                                     frames, fps)
        results.append(r)
        print(f"episode {i} seed {s}: success={r['success']} in_target={r['fraction_in_target']:.3f} "
              f"in_cup={r['fraction_in_cup']:.3f} spilled={r['fraction_spilled']:.3f} "
              f"particles={r['particles']} {seconds:.1f}s" + (f" -> {r['video']}" if frames else ""), flush=True)
    env.close()
    n = max(1, len(results))
    summary = {"task": task, "episodes": len(results), "seed": seed,
               "success_rate": sum(r["success"] for r in results) / n,
               "mean_fraction_in_target": sum(r["fraction_in_target"] for r in results) / n,
               "seconds_per_episode": (time.time() - t_all) / n, "results": results}
    return summary


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    task = f"PourWater-{args.dof}D"
    overrides = _overrides(args.set)
    if args.demo:
        summary = run_demo(task, args.seed, args.episodes, args.out or "out/demo", not args.no_video, overrides,
                           overlay=args.overlay)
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


if __name__ == "__main__":
    sys.exit(main())

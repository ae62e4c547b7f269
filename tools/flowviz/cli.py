"""The command line of the flow visualizer: `python -m tools.flowviz ...` (usage in tools/flowviz)."""
from __future__ import annotations

import argparse
import sys

import numpy as np

from .data import PolicyRollout, data_scene, load_checkpoint, open_dataset
from .export import write_html, write_ply
from .render import DEFAULT_VIEW, render_child, render_png
from .scene import FlowScene, FlowvizError
from .window import has_display, show_window


def _parser() -> argparse.ArgumentParser:
    from . import __doc__ as usage
    p = argparse.ArgumentParser(prog="python -m tools.flowviz", description=usage.split("\n\n")[0],
                                epilog="Colours: points by class (tool orange); ground-truth flow magenta, "
                                       "predicted flow green, flow of the SVD's transform black.")
    p.add_argument("--data", help="dataset folder (tasks.dataset format)")
    p.add_argument("--episode", type=int, default=0, help="episode index in the dataset (default 0)")
    p.add_argument("--step", type=int, default=0, help="step index (default 0); a rollout runs up to it")
    p.add_argument("--checkpoint", help="tfn checkpoint file or run directory: show the policy's flow")
    p.add_argument("--seed", type=int, default=None, help="rollout seed (default: the run's first evaluation seed)")
    p.add_argument("--scale", type=float, default=None, help="arrow length per metre of flow (default: automatic)")
    p.add_argument("--png", help="render offscreen to this PNG")
    p.add_argument("--ply", help="write the points and the flow line sets as PLY")
    p.add_argument("--html", help="write an interactive Plotly page")
    p.add_argument("--size", default="960x720", help="PNG size WxH (default 960x720)")
    p.add_argument("--view", default=",".join(map(str, DEFAULT_VIEW)),
                   help="viewing direction x,y,z from the scene centre toward the eye (default %(default)s)")
    p.add_argument("--renderer", choices=("auto", "open3d", "numpy"), default="auto",
                   help="PNG renderer: auto = Open3D offscreen, the 2-D overlay (numpy) if that fails")
    p.add_argument("--render-child", nargs=2, metavar=("NPZ", "PNG"), help=argparse.SUPPRESS)
    return p


def _check_args(args) -> tuple[int, int, list]:
    """FlowvizError for arguments that cannot work; -> (PNG width, height, view direction)."""
    if args.scale is not None and not (np.isfinite(args.scale) and args.scale > 0):
        raise FlowvizError(f"--scale must be a positive number, got {args.scale}")
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
        direction = [float(v) for v in args.view.split(",")]
        ok = width > 0 and height > 0 and len(direction) == 3 and np.linalg.norm(direction) > 0
    except ValueError:
        ok = False
    if not ok:
        raise FlowvizError(f"--size must look like 960x720 and --view like 0.3,0.5,1 (got {args.size!r}, "
                           f"{args.view!r})")
    if not (args.png or args.ply or args.html) and not has_display():
        raise FlowvizError("no display here for the interactive window; write a file instead with "
                           "--png FILE (offscreen render), --ply FILE or --html FILE")
    if args.data is None and args.checkpoint is None:
        raise FlowvizError("nothing to show: pass --data DIR --episode E --step T (a dataset step) or "
                           "--checkpoint PATH [--seed S] (a policy rollout)")
    if args.step < 0 or args.episode < 0:
        raise FlowvizError("--episode and --step count from 0")
    return width, height, direction


def run(args) -> list:
    """Do what the parsed arguments ask; -> list of lines describing what was written."""
    width, height, direction = _check_args(args)

    def scale_for(scene: FlowScene) -> FlowScene:
        scene.scale = float(args.scale) if args.scale is not None else scene.auto_scale()
        return scene

    rollout = None
    try:
        if args.data is not None:
            data = open_dataset(args.data)
            policy = None
            if args.checkpoint:
                policy = load_checkpoint(args.checkpoint, data.task, data.class_names, data.action_dims)
            scene_at = lambda t: data_scene(data, args.episode, t, policy)   # noqa: E731
            history = [scale_for(scene_at(args.step))]
        else:
            rollout = PolicyRollout(args.checkpoint, args.seed)
            scene_at = rollout.scene
            history = [scale_for(rollout.scene(args.step))]
            if args.html:   # every step up to T on the page's slider, at one scale
                history = [scale_for(rollout.scene(t)) for t in range(history[-1].step)] + history
                common = float(args.scale) if args.scale is not None else min(s.auto_scale() for s in history)
                for s in history:
                    s.scale = common
        scene = history[-1]
        written = []
        if args.png:
            used = render_png(scene, args.png, width, height, args.renderer, direction)
            written.append(f"{args.png} (rendered by {used}; arrows x {scene.scale:g})")
        if args.ply:
            paths = write_ply(scene, args.ply)
            written += [paths[0]] + [f"{p} (arrows x {scene.scale:g})" for p in paths[1:]]
        if args.html:
            written.append(f"{write_html(history, args.html)} (arrows x {scene.scale:g})")
        if not written:
            show_window(scene_at, args.step, scale_for)
        return written
    finally:
        if rollout is not None:
            rollout.close()


def main(argv: list[str] | None = None) -> int:
    """The command line; -> exit status (2 with a message on stderr for bad input)."""
    args = _parser().parse_args(argv)
    if args.render_child:
        return render_child(*args.render_child)
    try:
        written = run(args)
    except FlowvizError as e:
        print(f"flowviz: error: {e}", file=sys.stderr)
        return 2
    for line in written:
        print(f"[flowviz] wrote {line}")
    return 0

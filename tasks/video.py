"""Rollout videos: a list of RGB frames (H, W, 3) uint8 -> MP4 (imageio-ffmpeg) or GIF, each
frame optionally captioned.

The one video writer of the project: the demo CLI (`python -m tasks.pour --demo`) and
`python -m tfn.evaluate --video` both write through `write_video`, and both caption their frames
with `CaptionRecorder`: per frame the env step, the task's own measures (its env class's
`episode_report`, e.g. PourWater's fraction of the water in the target, ScoopBall's ball height)
and whether the episode has succeeded. `write_storyboard` puts a few of the frames side by side in
one PNG: the still the README shows.
"""
from __future__ import annotations

import os

import numpy as np


def caption(env, step: int, info: dict) -> str:
    """The caption of the frame showing `env` (a task env) after `step` env steps, from the step's
    info: "step 37/100  in_target 0.62  in_cup 0.30  spilled 0.08  success no"."""
    task = env.unwrapped
    horizon = getattr(task, "horizon", None)
    parts = [f"step {step}/{horizon}" if horizon else f"step {step}"]
    parts += [f"{label} {round(float(info[key]), 2) + 0.0:.2f}"      # + 0.0: no "-0.00"
              for key, label in getattr(task, "episode_report", ()) if key in info]
    if "success" in info:
        parts.append(f"success {'YES' if info['success'] else 'no'}")
    return "  ".join(parts)


class CaptionRecorder:
    """Wraps an env (a task env, or anything with its reset/step/unwrapped) to record the caption
    of every state it reaches: `captions[0]` after `reset`, then one per `step`, so captions[t]
    belongs to the frame rendered after the t-th of these calls (the frames the demo CLI and
    `tfn.rollout.run_episodes` collect). Reset starts a new list; all else is the wrapped env's."""

    def __init__(self, env):
        self.env = env
        self.captions: list[str] = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.captions = [caption(self.env, 0, info)]
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self.captions.append(caption(self.env, len(self.captions), out[-1]))
        return out

    def __getattr__(self, name):
        if name == "env":        # not yet set (unpickling): no recursion through __getattr__
            raise AttributeError(name)
        return getattr(self.env, name)


def _frames(path: str, frames) -> list:
    """The frames as uint8 arrays of one (H, W, 3) shape, or ValueError naming the first bad one."""
    out = []
    for i, f in enumerate(frames):
        a = np.asarray(f) if f is not None else None
        if a is None or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"{path}: frame {i} must be an (H, W, 3) RGB array, got "
                             f"{'None' if a is None else a.shape}")
        if out and a.shape != out[0].shape:
            raise ValueError(f"{path}: frame {i} has shape {a.shape}, frame 0 has {out[0].shape}; "
                             "a video needs frames of one size")
        out.append(a.astype(np.uint8, copy=False))
    if not out:
        raise ValueError(f"{path}: no frames to write")
    return out


def write_video(path: str, frames, fps: float, captions=None) -> str:
    """Write `frames` (RGB, uint8) to `path` (.mp4 or .gif) at `fps` frames per second, each with
    its line of `captions` drawn on top (`tasks.overlay.overlay_caption`) if given; an MP4 that
    ffmpeg cannot write falls back to a GIF beside it. -> the path written."""
    import imageio.v2 as imageio

    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{path}: fps must be a positive number, got {fps}")
    frames = _frames(path, frames)
    if captions is not None:
        captions = list(captions)
        if len(captions) != len(frames):
            raise ValueError(f"{path}: {len(captions)} captions for {len(frames)} frames; give one per frame")
        from .overlay import overlay_caption
        frames = [overlay_caption(f, text) for f, text in zip(frames, captions)]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.endswith(".mp4"):
        try:
            imageio.mimwrite(path, frames, fps=fps, codec="libx264", quality=7, macro_block_size=1)
            return path
        except Exception:  # no ffmpeg backend: keep the rollout as a GIF instead
            path = path[:-4] + ".gif"
    imageio.mimwrite(path, frames, duration=1000.0 / fps, loop=0)   # imageio's GIF writer: milliseconds
    return path


def write_storyboard(path: str, frames, captions=None, columns: int = 4, rows: int = 2,
                     scale: float = 0.5) -> str:
    """Write a PNG of `columns` x `rows` frames picked evenly from first to last (captioned like
    the video if `captions` are given), each shrunk by `scale`. -> the path written."""
    from PIL import Image

    frames = _frames(path, frames)
    if captions is not None and len(captions) != len(frames):
        raise ValueError(f"{path}: {len(captions)} captions for {len(frames)} frames; give one per frame")
    if not (isinstance(columns, int) and isinstance(rows, int) and columns >= 1 and rows >= 1):
        raise ValueError(f"{path}: columns and rows must be positive integers, got {columns!r}, {rows!r}")
    if not (np.isfinite(scale) and 0 < scale <= 1):
        raise ValueError(f"{path}: scale must lie in (0, 1], got {scale}")
    n = columns * rows
    picks = np.unique(np.round(np.linspace(0, len(frames) - 1, n)).astype(int))
    h, w = frames[0].shape[:2]
    tw, th = max(1, round(w * scale)), max(1, round(h * scale))
    sheet = Image.new("RGB", (columns * tw, rows * th), (255, 255, 255))
    for i, t in enumerate(picks):
        frame = frames[t]
        if captions is not None:
            from .overlay import overlay_caption
            frame = overlay_caption(frame, captions[t])
        tile = Image.fromarray(frame).resize((tw, th), Image.LANCZOS)
        sheet.paste(tile, ((i % columns) * tw, (i // columns) * th))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    sheet.save(path)
    return path

"""Rollout videos: a list of RGB frames (H, W, 3) uint8 -> MP4 (imageio-ffmpeg) or GIF.

The one video writer of the project: the demo CLI (`python -m tasks.pour --demo`) and
`python -m tfn.evaluate --video` both write through `write_video`.
"""
from __future__ import annotations

import os

import numpy as np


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


def write_video(path: str, frames, fps: float) -> str:
    """Write `frames` (RGB, uint8) to `path` (.mp4 or .gif) at `fps` frames per second; an MP4
    that ffmpeg cannot write falls back to a GIF beside it. -> the path written."""
    import imageio.v2 as imageio

    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{path}: fps must be a positive number, got {fps}")
    frames = _frames(path, frames)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.endswith(".mp4"):
        try:
            imageio.mimwrite(path, frames, fps=fps, codec="libx264", quality=7, macro_block_size=1)
            return path
        except Exception:  # no ffmpeg backend: keep the rollout as a GIF instead
            path = path[:-4] + ".gif"
    imageio.mimwrite(path, frames, duration=1000.0 / fps, loop=0)   # imageio's GIF writer: milliseconds
    return path

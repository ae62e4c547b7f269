"""Rollout videos: a list of RGB frames (H, W, 3) uint8 -> MP4 (imageio-ffmpeg) or GIF."""
from __future__ import annotations

import os

import numpy as np


def write_video(path: str, frames, fps: float) -> str:
    """Write `frames` to `path` (.mp4 or .gif); an MP4 that ffmpeg cannot write falls back to GIF."""
    import imageio.v2 as imageio

    frames = [np.asarray(f, np.uint8) for f in frames]
    if not frames:
        raise ValueError(f"{path}: no frames to write")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.endswith(".mp4"):
        try:
            imageio.mimwrite(path, frames, fps=fps, codec="libx264", quality=7, macro_block_size=1)
            return path
        except Exception:  # no ffmpeg backend: keep the rollout as a GIF instead
            path = path[:-4] + ".gif"
    imageio.mimwrite(path, frames, duration=1.0 / fps, loop=0)
    return path

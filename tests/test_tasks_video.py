"""tasks.video.write_video: MP4 and GIF round trips, the GIF fallback, bad frames."""
import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

from tasks.video import write_video


def frames(n=4, h=16, w=24):
    return [np.full((h, w, 3), 40 * k, np.uint8) for k in range(n)]


def test_mp4_holds_every_frame_at_its_size(tmp_path):
    path = write_video(str(tmp_path / "a" / "clip.mp4"), frames(), fps=10)
    assert path.endswith("clip.mp4")
    back = imageio.mimread(path, memtest=False)
    assert len(back) == 4 and back[0].shape == (16, 24, 3)


def test_gif_frames_last_one_over_fps_seconds(tmp_path):
    path = write_video(str(tmp_path / "clip.gif"), frames(), fps=12.5)
    gif = Image.open(path)
    assert gif.n_frames == 4
    gif.seek(1)
    assert gif.info["duration"] == 80        # milliseconds


def test_mp4_that_ffmpeg_cannot_write_becomes_a_gif(tmp_path, monkeypatch):
    real = imageio.mimwrite

    def no_ffmpeg(path, ims, **kw):
        if str(path).endswith(".mp4"):
            raise RuntimeError("no ffmpeg backend")
        return real(path, ims, **kw)
    monkeypatch.setattr(imageio, "mimwrite", no_ffmpeg)
    path = write_video(str(tmp_path / "clip.mp4"), frames(), fps=10)
    assert path == str(tmp_path / "clip.gif") and Image.open(path).n_frames == 4


@pytest.mark.parametrize("bad, message", [
    ([], "no frames to write"),
    ([None], r"frame 0 must be an \(H, W, 3\) RGB array, got None"),
    ([np.zeros((16, 24), np.uint8)], r"frame 0 must be an \(H, W, 3\)"),
    (frames(1) + frames(1, h=8), "frame 1 has shape"),
], ids=["empty", "none", "grey", "sizes_differ"])
def test_bad_frames_are_refused_with_the_frame_named(tmp_path, bad, message):
    with pytest.raises(ValueError, match=message):
        write_video(str(tmp_path / "clip.mp4"), bad, fps=10)


@pytest.mark.parametrize("fps", [0, -1, float("nan")])
def test_fps_must_be_positive(tmp_path, fps):
    with pytest.raises(ValueError, match="fps must be a positive"):
        write_video(str(tmp_path / "clip.mp4"), frames(), fps=fps)


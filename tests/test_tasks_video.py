"""tasks.video: MP4 and GIF round trips, the GIF fallback, bad frames, captions."""
import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

from tasks.video import CaptionRecorder, caption, write_storyboard, write_video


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



# --- captions ------------------------------------------------------------------------------------
class _Task:
    """The parts of a task env a caption reads."""
    horizon = 100
    episode_report = (("fraction_in_target", "in_target"), ("fraction_spilled", "spilled"))

    @property
    def unwrapped(self):
        return self


class _Env(_Task):
    """A task env whose info counts its steps."""

    def reset(self, seed=None):
        self.t = 0
        return None, {"fraction_in_target": 0.0, "fraction_spilled": 0.0, "success": False}

    def step(self, action):
        self.t += 1
        return None, 0.0, False, False, {"fraction_in_target": 0.25 * self.t, "fraction_spilled": 0.01,
                                          "success": self.t >= 3}


def test_caption_names_the_step_the_task_measures_and_success():
    info = {"fraction_in_target": 0.6234, "fraction_spilled": 0.05, "success": True, "reward": 1.0}
    assert caption(_Task(), 37, info) == "step 37/100  in_target 0.62  spilled 0.05  success YES"


def test_caption_recorder_keeps_one_caption_per_state():
    env = CaptionRecorder(_Env())
    env.reset(seed=0)
    for _ in range(3):
        env.step(None)
    assert len(env.captions) == 4 and env.horizon == 100           # the env's own attributes pass through
    assert env.captions[0] == "step 0/100  in_target 0.00  spilled 0.00  success no"
    assert env.captions[3] == "step 3/100  in_target 0.75  spilled 0.01  success YES"
    env.reset(seed=1)
    assert len(env.captions) == 1


def test_captions_are_drawn_on_their_frames(tmp_path):
    """Each frame gets its own caption band: the band of a captioned frame is darker than the
    frame and holds white text; the rest of the frame is unchanged."""
    grey = [np.full((48, 96, 3), 120, np.uint8) for _ in range(2)]
    path = write_video(str(tmp_path / "clip.gif"), grey, fps=10, captions=["step 0", "step 1"])
    gif = Image.open(path)
    first = np.array(gif.convert("RGB")).astype(int)
    band = max(10, round(48 / 18))
    assert first[:band].mean() < 100 and first[:band].max() > 200      # dark band, white text
    assert np.all(np.abs(first[band + 1:] - 120) <= 2)                  # GIF palette rounding
    with pytest.raises(ValueError, match="2 captions for 4 frames"):
        write_video(str(tmp_path / "clip.mp4"), frames(), fps=10, captions=["a", "b"])


def test_storyboard_tiles_frames_picked_evenly_first_to_last(tmp_path):
    """8 frames of 11 shades: tiles of half size, first to last in reading order."""
    shades = [np.full((40, 60, 3), 20 * k, np.uint8) for k in range(11)]
    sheet = np.array(Image.open(write_storyboard(str(tmp_path / "s.png"), shades, columns=4, rows=2)))
    assert sheet.shape == (40, 120, 3)
    centres = [int(sheet[10 + 20 * (i // 4), 15 + 30 * (i % 4), 0]) for i in range(8)]
    assert centres == [20 * k for k in np.round(np.linspace(0, 10, 8)).astype(int)]
    with pytest.raises(ValueError, match="3 captions for 11 frames"):
        write_storyboard(str(tmp_path / "s.png"), shades, captions=["a"] * 3)

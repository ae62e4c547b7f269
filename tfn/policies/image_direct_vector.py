"""Image Direct Vector baselines (paper Sec. 5 and appendix): a CNN on the env's camera images
regresses the same 6-vector action as PCL Direct Vector.

They are the `directvector` method with an image input (`policy.input`), and with
`policy.image_masks` for the "+S" rows; `build_policy` picks this class for them:

| row of Table 1       | policy.input | image_masks | config                              |
|----------------------|--------------|-------------|-------------------------------------|
| D Direct Vector      | depth        | false       | `<task>_directvector-d_<protocol>`     |
| D+S Direct Vector    | depth        | true        | `<task>_directvector-ds_<protocol>`    |
| RGB Direct Vector    | rgb          | false       | `<task>_directvector-rgb_<protocol>`   |
| RGB+S Direct Vector  | rgb          | true        | `<task>_directvector-rgbs_<protocol>`  |
| RGBD Direct Vector   | rgbd         | false       | `<task>_directvector-rgbd_<protocol>`  |
| RGBD+S Direct Vector | rgbd         | true        | `<task>_directvector-rgbds_<protocol>` |

Channels, stacked in this order: `rgb`, the colour image / 255 (3 channels); `depth`, the depth
along the optical axis in metres (0 = background, 1 channel); `masks`, one binary mask per class
of the task (tool first, as the cloud's classes: 3 for PourWater, 2 for ScoopBall). They are
resized to `policy.image_size` square pixels (area averaging for rgb and depth, nearest for the
masks) and fed to tfn.cnn.ImageRegressor. Its output, the loss ("mse" on the 6-vector, or "pm":
point matching on the tool points of the step's cloud) and the action convention are those of
PCL Direct Vector (tfn.policies.direct_vector), which this subclasses.

The images come from datasets recorded with the task option `observation.images: true`
(tasks.dataset) and, at rollout, from an env made that way by tfn.rollout.make_env; tfn.config
refuses an image input whose config does not ask for images.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..cnn import ImageRegressor
from ..data import obs_images
from .direct_vector import DirectVectorPolicy

INPUTS = {"cloud": (), "depth": ("depth",), "rgb": ("rgb",), "rgbd": ("rgb", "depth")}
"""policy.input -> the image channel groups it stacks (a cloud: none)."""
CHANNEL_ORDER = ("rgb", "depth", "masks")


def image_channels(cfg) -> tuple[str, ...]:
    """The channel groups of a PolicyConfig: its input's, then `masks` with image_masks; ValueError
    naming an unknown input, or masks without an image."""
    if cfg.input not in INPUTS:
        raise ValueError(f"unknown policy.input {cfg.input!r}; valid: {list(INPUTS)}")
    if cfg.image_masks and cfg.input == "cloud":
        raise ValueError("policy.image_masks adds segmentation channels to an image: it needs policy.input "
                         f"depth, rgb or rgbd, not {cfg.input!r}")
    return INPUTS[cfg.input] + (("masks",) if cfg.image_masks else ())


def channel_count(channels, num_classes: int) -> int:
    return sum({"rgb": 3, "depth": 1, "masks": num_classes}[c] for c in channels)


def image_input(batch: dict, channels, num_classes: int, side: int) -> torch.Tensor:
    """The CNN input of a batch (tfn.data.collate or obs_images layout): (B, C, side, side) float32."""
    missing = [k for k, group in (("rgb", "rgb"), ("depth", "depth"), ("seg_class", "masks"))
               if group in channels and k not in batch]
    if missing:
        raise ValueError(f"the batch lacks image fields {missing}: the dataset or env has no camera images "
                         "(task option observation.images: true)")
    parts = []
    if "rgb" in channels:
        parts.append(batch["rgb"].permute(0, 3, 1, 2).float() / 255.0)
    if "depth" in channels:
        parts.append(batch["depth"].float()[:, None])
    if parts:
        x = torch.cat(parts, 1)
        parts = [x if tuple(x.shape[2:]) == (side, side) else F.interpolate(x, size=(side, side), mode="area")]
    if "masks" in channels:
        seg = batch["seg_class"].long()
        masks = torch.stack([seg == c for c in range(num_classes)], 1).float()
        if tuple(masks.shape[2:]) != (side, side):
            masks = F.interpolate(masks, size=(side, side), mode="nearest-exact")
        parts.append(masks)
    return torch.cat(parts, 1)


class ImageDirectVectorPolicy(DirectVectorPolicy):
    """Direct Vector on camera images (see the module docstring)."""

    segmentation = False
    uses_cached_plan = False      # no PointNet++: a cached plan would be built for nothing

    def build_net(self, cfg):
        self.channels = image_channels(cfg)
        if not self.channels:
            raise ValueError("ImageDirectVectorPolicy needs an image policy.input (depth, rgb or rgbd)")
        return ImageRegressor(channel_count(self.channels, self.num_classes), cfg.image_size, 6)

    def run_net(self, batch: dict) -> torch.Tensor:
        """(B, 6) scaled action from the batch's images."""
        return self.net(image_input(batch, self.channels, self.num_classes, self.cfg.image_size))

    def _single_batch(self, obs: dict) -> dict:
        """The cloud batch of Policy plus the observation's images (checked by tfn.data.obs_images)."""
        batch = super()._single_batch(obs)
        images = obs_images(obs, self.num_classes)
        device = self.action_mask.device
        return {**batch, **({k: v.to(device) for k, v in images.items()} if device.type != "cpu" else images)}


IMAGE_VARIANTS = {"directvector": ImageDirectVectorPolicy}
"""method -> its class for an image policy.input (the methods that have one)."""

"""Training samples from a `tasks.dataset.DemoDataset`: clouds, one-hot classes, flow labels.

Per step: the cloud (world frame, metres) is subsampled to at most `max_points` points (a fixed,
seeded choice per step so cached indices stay valid), classes become one-hot features, and the
labels are derived from the executed action `a` about the pivot (docs/interfaces.md; with
`action_labels="commanded"` the action the demonstrator asked for, before the env clipped it) by
fluidsim.transforms.delta_motion, the env's own rule: a point p moves to R* p + t0* with
R* = exp(a_r), t0* = pivot + a_t - R* pivot; the flow label is fluidsim.pointcloud.tool_flow
(R* p + t0* - p, metres) times `scale` on tool points (class 0) and 0 elsewhere.

With a `Hierarchy`, each sample also carries its PointNet++ plan (sampling and neighbour indices),
computed once and cached in memory (int16/int32), since it depends only on the cloud.

A dataset with camera images (tasks.dataset.IMAGE_ARRAYS) adds them to every sample as the image
methods read them, the same at rollout (`obs_images`): `rgb` (H, W, 3) uint8, `depth` (H, W)
float32 metres (0 = background; at rollout rounded to the dataset's millimetres), `seg_class`
(H, W) int8 class index per pixel, -1 for none of the classes.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from fluidsim.pointcloud import tool_flow
from fluidsim.transforms import delta_motion

from .networks import Hierarchy, build_plan, collate_plans

TOOL_CLASS = 0
IMAGE_KEYS = ("rgb", "depth", "seg_class")
ACTION_LABELS = {"executed": "action", "commanded": "action_commanded"}
"""The action a sample's labels come from -> its dataset key: what the tool did over the env step
(the env clips a move that meets an obstacle), or what the demonstrator commanded (the official
code's labels)."""


def prepare_cloud(points: np.ndarray, classes: np.ndarray, num_classes: int, max_points: int,
                  seed: int | Sequence[int] = 0) -> tuple[np.ndarray, np.ndarray]:
    """Validate and subsample one observed cloud: -> (points (M, 3) float32, classes (M,) int64).
    A cloud of more than `max_points` keeps a uniform draw of them without replacement (numpy's
    generator seeded by `seed`, an int or a sequence of ints), in their original order."""
    points = np.asarray(points, dtype=np.float32)
    classes = np.asarray(classes).astype(np.int64).reshape(-1)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (M, 3), got {points.shape}")
    if classes.shape[0] != points.shape[0]:
        raise ValueError(f"classes must be (M,) with M = {points.shape[0]}, got {classes.shape}")
    if points.shape[0] == 0:
        raise ValueError("the observed cloud is empty")
    if classes.min() < 0 or classes.max() >= num_classes:
        raise ValueError(f"classes must lie in [0, {num_classes}), got [{classes.min()}, {classes.max()}]")
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain non-finite values")
    if points.shape[0] > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(points.shape[0], max_points, replace=False))
        points, classes = points[keep], classes[keep]
    return points, classes


def _compact(t: torch.Tensor) -> torch.Tensor:
    if t.is_floating_point():
        return t
    return t.to(torch.int16) if (t.numel() == 0 or int(t.max()) < 2 ** 15) else t.to(torch.int32)


class FlowDataset(torch.utils.data.Dataset):
    """(episode, t) steps of a DemoDataset as training samples.

    Args:
        demos: the DemoDataset.
        max_points: clouds with more points are subsampled (seeded by episode seed and t).
        scale: target scale (250 in the paper).
        hierarchy: if given, each sample carries its cached PointNet++ plan.
        segmentation: the plan includes the feature propagation neighbours.
        episodes: indices of the episodes to use (default all).
        images: add the camera images (IMAGE_KEYS) to each sample; None: when the dataset has them.
        resample: draw each cloud's subsample anew every epoch (`set_epoch`), seeded by episode
            seed, t and epoch, so that over the epochs the network sees all of a cloud's points
            and cannot learn one fixed draw by heart; False: one draw per step for every epoch
            (its plan cached). Only clouds of more than max_points are subsampled at all.
        action_labels: a key of ACTION_LABELS: the action the flow, rotation and translation
            labels (and `action`) come from.

    A sample: pos (M, 3), x (M, C) one-hot, tool (M,) bool, flow (M, 3) scaled label, pivot (3,),
    action (6,) metres/radians, rot_gt (3, 3), t_gt (3,) (q -> R q + t0 in metres), plan (dict);
    with images also rgb (H, W, 3) uint8, depth (H, W) float32 metres, seg_class (H, W) int8.
    """

    def __init__(self, demos, max_points: int, scale: float, hierarchy: Hierarchy | None = None,
                 segmentation: bool = True, episodes: Sequence[int] | None = None, images: bool | None = None,
                 resample: bool = False, action_labels: str = "executed"):
        if action_labels not in ACTION_LABELS:
            raise ValueError(f"action_labels must be one of {list(ACTION_LABELS)}, got {action_labels!r}")
        self.action_key = ACTION_LABELS[action_labels]
        has_images = getattr(demos, "image_size", None) is not None
        if images and not has_images:
            raise ValueError(f"{getattr(demos, 'path', 'the dataset')}: has no camera images; record one with "
                             "the task option observation.images: true (into a folder of its own)")
        self.images = has_images if images is None else bool(images)
        self.demos = demos
        self.num_classes = len(demos.class_names)
        self.max_points, self.scale = int(max_points), float(scale)
        self.hierarchy, self.segmentation = hierarchy, segmentation
        self.resample, self.epoch = bool(resample), 0
        episodes = range(demos.num_episodes) if episodes is None else episodes
        self.items = [(int(i), t) for i in episodes for t in range(demos.episode_length(int(i)))]
        self._plans: dict[int, dict] = {}

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose subsamples the next samples draw (resample only; 0 before training)."""
        self.epoch = int(epoch)

    def __getitem__(self, k: int) -> dict:
        i, t = self.items[k]
        step = self.demos.step(i, t)
        episode_seed = int(self.demos.manifest["episodes"][i]["seed"])
        seed = (episode_seed, t, self.epoch) if self.resample else episode_seed * 100003 + t
        pts, cls = prepare_cloud(step["points"], step["classes"], self.num_classes, self.max_points, seed)
        action = step[self.action_key]
        rot, t0 = delta_motion(action, step["pivot"])
        tool = cls == TOOL_CLASS
        flow = tool_flow(pts.astype(np.float64), action, step["pivot"])
        flow = np.where(tool[:, None], flow * self.scale, 0.0)
        pos = torch.from_numpy(pts)
        sample = {
            "pos": pos, "x": torch.nn.functional.one_hot(torch.from_numpy(cls), self.num_classes).float(),
            "tool": torch.from_numpy(tool), "flow": torch.from_numpy(flow.astype(np.float32)),
            "pivot": torch.from_numpy(np.asarray(step["pivot"], np.float32)),
            "action": torch.from_numpy(np.asarray(action, np.float32)),
            "rot_gt": torch.from_numpy(rot.astype(np.float32)),
            "t_gt": torch.from_numpy(t0.astype(np.float32)),
        }
        if self.images:
            sample.update({key: torch.from_numpy(np.ascontiguousarray(step[key])) for key in IMAGE_KEYS})
        if self.hierarchy is not None:
            drawn_anew = self.resample and len(step["points"]) > self.max_points
            plan = None if drawn_anew else self._plans.get(k)
            if plan is None:
                plan = build_plan(pos[None], torch.tensor([len(pts)]), self.hierarchy, self.segmentation)
                plan = {key: _compact(v) for key, v in plan.items()}
                if not drawn_anew:          # a draw that every epoch repeats: its plan is kept
                    self._plans[k] = plan
            sample["plan"] = plan
        return sample


def collate(samples: list[dict]) -> dict:
    """Pad a list of samples into a batch: pos (B, N, 3), x (B, N, C), tool (B, N), flow (B, N, 3),
    counts (B,), pivot (B, 3), action (B, 6), rot_gt (B, 3, 3), t_gt (B, 3), plan (dict); with
    images rgb (B, H, W, 3), depth (B, H, W), seg_class (B, H, W)."""
    counts = torch.tensor([len(s["pos"]) for s in samples])
    n = int(counts.max())

    def pad(key):
        rows = [s[key] for s in samples]
        out = rows[0].new_zeros((len(rows), n) + rows[0].shape[1:])
        for b, r in enumerate(rows):
            out[b, :len(r)] = r
        return out

    batch = {key: pad(key) for key in ("pos", "x", "tool", "flow")}
    batch["counts"] = counts
    for key in ("pivot", "action", "rot_gt", "t_gt") + (IMAGE_KEYS if "rgb" in samples[0] else ()):
        batch[key] = torch.stack([s[key] for s in samples])
    if "plan" in samples[0]:
        batch["plan"] = collate_plans([s["plan"] for s in samples])
    return batch


def to_device(batch: dict, device) -> dict:
    """Move every tensor of a (nested) batch dict to `device`."""
    return {k: to_device(v, device) if isinstance(v, dict) else v.to(device, non_blocking=True)
            for k, v in batch.items()}


def obs_to_batch(obs: dict, num_classes: int, max_points: int) -> dict:
    """One observation dict of the task API -> a batch of one cloud (no labels)."""
    for key in ("points", "classes", "pivot"):
        if key not in obs:
            raise ValueError(f"observation lacks '{key}' (has {sorted(obs)})")
    pts, cls = prepare_cloud(obs["points"], obs["classes"], num_classes, max_points, seed=0)
    return {
        "pos": torch.from_numpy(pts)[None],
        "x": torch.nn.functional.one_hot(torch.from_numpy(cls), num_classes).float()[None],
        "tool": torch.from_numpy(cls == TOOL_CLASS)[None],
        "counts": torch.tensor([len(pts)]),
        "pivot": torch.from_numpy(np.asarray(obs["pivot"], np.float32).reshape(3))[None],
    }


def obs_images(obs: dict, num_classes: int) -> dict:
    """The camera images of one observation as a batch of one (IMAGE_KEYS, the layout FlowDataset
    gives): checked, depth rounded to the dataset format's unit so that a policy sees at rollout
    exactly what a recorded dataset would hold. ValueError naming the field otherwise; `seg_class`
    comes from the env made by tfn.rollout.make_env (its object ids mapped to classes)."""
    from tasks.dataset import NO_CLASS, depth_from_storage, depth_to_storage

    missing = [k for k in IMAGE_KEYS if k not in obs]
    if missing:
        hint = (" (the env's object ids 'seg' are mapped to classes by envs made with tfn.rollout.make_env)"
                if "seg_class" in missing and "seg" in obs else
                " (make the env with the task option observation.images: true)")
        raise ValueError(f"observation lacks image fields {missing} (has {sorted(obs)}){hint}")
    rgb, depth, seg = (np.asarray(obs[k]) for k in IMAGE_KEYS)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"observation 'rgb' must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    for key, a in (("depth", depth), ("seg_class", seg)):
        if a.shape != rgb.shape[:2]:
            raise ValueError(f"observation '{key}' has shape {a.shape}, expected {rgb.shape[:2]} as 'rgb'")
    if seg.dtype.kind not in "iu" or (seg.size and (seg.min() < NO_CLASS or seg.max() >= num_classes)):
        raise ValueError(f"observation 'seg_class' must hold integer classes in [{NO_CLASS}, {num_classes}), "
                         f"got {seg.dtype} in [{seg.min()}, {seg.max()}]")
    depth = depth_from_storage(depth_to_storage(depth, "observation"))
    return {"rgb": torch.from_numpy(np.ascontiguousarray(rgb))[None], "depth": torch.from_numpy(depth)[None],
            "seg_class": torch.from_numpy(seg.astype(np.int8))[None]}

"""Demonstration datasets on disk: the `tfn-demos` format (docs/interfaces.md), writer and reader.

A dataset is a folder with `manifest.json` and one `episode_00000.npz` per kept demonstration.
Units and frames are those of the task API: world frame (y up), metres, radians; `action` is the
executed per-inner-step SE(3) delta about the tool pivot `[dx, dy, dz, rx, ry, rz]`.

Camera images are optional (a task config with `observation.images: true`; the manifest's
`images` entry then holds their height and width and every episode has them, see IMAGE_ARRAYS):
`rgb` (T, H, W, 3) uint8; `depth_mm` (T, H, W) uint16, depth along the optical axis in
millimetres (DEPTH_UNIT_M; 0 = background, as the renderer's), read back as float32 metres;
`seg_class` (T, H, W) int8, per pixel the class index of `class_names` (as `classes`), NO_CLASS
(-1) where the pixel shows none of the classes (background, floor).

Every write is atomic (a temporary file in the same folder, then `os.replace`), so a killed writer
leaves either the old or the new file, never half of one. Reopening an existing folder with
`DatasetWriter` continues it: an episode whose seed is already recorded is not written again.

numpy only: this module must not import torch.
"""
from __future__ import annotations

import json
import os
import platform
from collections import OrderedDict
from typing import Iterator, Mapping, Sequence

import numpy as np

FORMAT_NAME = "tfn-demos"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"

# name -> (dtype, shape with None for a free size); "P" = all points, "T" = steps, "S" = state size
EPISODE_ARRAYS: dict[str, tuple[type, tuple]] = {
    "points": (np.float32, ("P", 3)),
    "classes": (np.int8, ("P",)),
    "offsets": (np.int64, ("T+1",)),
    "tool_pose": (np.float32, ("T", 4, 4)),
    "pivot": (np.float32, ("T", 3)),
    "action": (np.float32, ("T", 6)),
    "action_commanded": (np.float32, ("T", 6)),
    "state": (np.float32, ("T", "S")),
    "reward": (np.float32, ("T",)),
}
STEP_KEYS = ("points", "classes", "tool_pose", "pivot", "action", "action_commanded", "state", "reward")

# the optional camera images: name -> (dtype, shape); "H", "W" = the manifest's image height, width
IMAGE_ARRAYS: dict[str, tuple[type, tuple]] = {
    "rgb": (np.uint8, ("T", "H", "W", 3)),
    "depth_mm": (np.uint16, ("T", "H", "W")),
    "seg_class": (np.int8, ("T", "H", "W")),
}
IMAGE_STEP_KEYS = ("rgb", "depth", "seg_class")   # per step: uint8 RGB, float depth in metres, class ids
DEPTH_UNIT_M = 0.001                               # metres per unit of the stored `depth_mm`
MAX_DEPTH_M = np.iinfo(np.uint16).max * DEPTH_UNIT_M
NO_CLASS = -1                                      # `seg_class` of a pixel that shows none of the classes


def atomic_write(path: str, write) -> None:
    """Call `write(fileobj)` on a temporary file next to `path`, then rename it onto `path`."""
    folder, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _episode_file(index: int) -> str:
    return f"episode_{index:05d}.npz"


def depth_to_storage(depth, where: str = "depth") -> np.ndarray:
    """Depth images in metres (float, 0 = background) -> uint16 millimetres, rounded; ValueError
    naming `where` for NaN, inf, negative or unstorable (> MAX_DEPTH_M) depths."""
    depth = np.asarray(depth)
    if depth.dtype.kind != "f":
        raise ValueError(f"{where}: 'depth' has dtype {depth.dtype}, expected float metres")
    if not np.all(np.isfinite(depth)):
        raise ValueError(f"{where}: 'depth' has non-finite values (NaN or inf); background depth is 0")
    if depth.size and (depth.min() < 0 or depth.max() > MAX_DEPTH_M):
        raise ValueError(f"{where}: 'depth' has values outside [0, {MAX_DEPTH_M}] m "
                         f"(got [{depth.min():.4g}, {depth.max():.4g}])")
    return np.rint(depth.astype(np.float64) / DEPTH_UNIT_M).astype(np.uint16)


def depth_from_storage(depth_mm: np.ndarray) -> np.ndarray:
    """Stored uint16 depth -> float32 metres (0 = background)."""
    return (np.asarray(depth_mm, np.float32) * np.float32(DEPTH_UNIT_M)).astype(np.float32)


def class_segmentation(ids: np.ndarray, objects: Sequence[int]) -> np.ndarray:
    """The renderer's object-id image (H, W) -> int8 class indices: class i where the pixel shows
    object `objects[i]` (the observation's object per class), NO_CLASS elsewhere."""
    ids = np.asarray(ids)
    if ids.dtype.kind not in "iu":
        raise ValueError(f"'seg' (object ids) has dtype {ids.dtype}, expected integers")
    if len(objects) > np.iinfo(np.int8).max:
        raise ValueError(f"{len(objects)} classes do not fit the int8 'seg_class'")
    out = np.full(ids.shape, NO_CLASS, np.int8)
    for cls, obj in enumerate(objects):
        out[ids == obj] = cls
    return out


def _pack_images(steps: Sequence[Mapping], where: str) -> dict[str, np.ndarray]:
    """The IMAGE_ARRAYS of an episode's steps; every step must carry IMAGE_STEP_KEYS of one size."""
    rgbs, depths, segs = [], [], []
    size = None
    for t, s in enumerate(steps):
        missing = [k for k in IMAGE_STEP_KEYS if k not in s]
        if missing:
            raise ValueError(f"{where}: step {t} lacks image fields {missing} (the steps of an episode with "
                             f"images carry all of {list(IMAGE_STEP_KEYS)})")
        rgb, depth, seg = (np.asarray(s[k]) for k in IMAGE_STEP_KEYS)
        if rgb.dtype != np.uint8:
            raise ValueError(f"{where}: step {t}: 'rgb' has dtype {rgb.dtype}, expected uint8 (0..255)")
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"{where}: step {t}: 'rgb' has shape {rgb.shape}, expected (H, W, 3)")
        size = rgb.shape[:2] if size is None else size
        for key, a in (("rgb", rgb[..., 0]), ("depth", depth), ("seg_class", seg)):
            if a.shape != size:
                raise ValueError(f"{where}: step {t}: '{key}' has shape {np.asarray(s[key]).shape}, expected "
                                 f"{size + ((3,) if key == 'rgb' else ())} (the image size of step 0)")
        if seg.dtype.kind not in "iu":
            raise ValueError(f"{where}: step {t}: 'seg_class' has dtype {seg.dtype}, expected integer class ids")
        if seg.size and (seg.min() < NO_CLASS or seg.max() > np.iinfo(np.int8).max):
            raise ValueError(f"{where}: step {t}: 'seg_class' has values outside [{NO_CLASS}, 127]")
        rgbs.append(rgb)
        depths.append(depth_to_storage(depth, f"{where}: step {t}"))
        segs.append(seg.astype(np.int8))
    return {"rgb": np.stack(rgbs), "depth_mm": np.stack(depths), "seg_class": np.stack(segs)}


def pack_steps(steps: Sequence[Mapping[str, np.ndarray]] | Mapping[str, Sequence[np.ndarray]],
               where: str = "episode") -> dict[str, np.ndarray]:
    """Concatenate per-step observations/actions into the episode arrays of the format.

    `steps` is either a list of per-step dicts (keys `STEP_KEYS`; `action_commanded` and `reward`
    optional: they default to `action` and 0) or a dict of per-step lists with the same keys.
    Steps that carry camera images (`IMAGE_STEP_KEYS`: `rgb` uint8 (H, W, 3), `depth` float (H, W)
    metres, `seg_class` (H, W) class ids) add the IMAGE_ARRAYS; `where` names the episode in errors.
    """
    if isinstance(steps, Mapping):
        lengths = {k: len(v) for k, v in steps.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"per-step lists have different lengths: {lengths}")
        n = next(iter(lengths.values()))
        steps = [{k: steps[k][t] for k in steps} for t in range(n)]
    if len(steps) == 0:
        raise ValueError("an episode needs at least one step")
    missing = [k for k in ("points", "classes", "tool_pose", "pivot", "action", "state") if k not in steps[0]]
    if missing:
        raise ValueError(f"step dicts lack {missing}; expected keys {list(STEP_KEYS)}")
    points = [np.asarray(s["points"], np.float32).reshape(-1, 3) for s in steps]
    counts = np.array([len(p) for p in points], np.int64)
    arrays = {
        "points": np.concatenate(points, 0),
        "classes": np.concatenate([np.asarray(s["classes"]).reshape(-1) for s in steps]).astype(np.int8),
        "offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "tool_pose": np.stack([np.asarray(s["tool_pose"], np.float32) for s in steps]),
        "pivot": np.stack([np.asarray(s["pivot"], np.float32) for s in steps]),
        "action": np.stack([np.asarray(s["action"], np.float32) for s in steps]),
        "action_commanded": np.stack(
            [np.asarray(s.get("action_commanded", s["action"]), np.float32) for s in steps]),
        "state": np.stack([np.asarray(s["state"], np.float32).reshape(-1) for s in steps]),
        "reward": np.array([float(s.get("reward", 0.0)) for s in steps], np.float32),
    }
    if any(k in steps[0] for k in IMAGE_STEP_KEYS):
        arrays.update(_pack_images(steps, where))
    return arrays


def _validate_images(arrays: Mapping[str, np.ndarray], num_classes: int, where: str, size, steps: int) -> None:
    """The IMAGE_ARRAYS of an episode: all or none of them, present exactly when the manifest's
    image `size` (H, W) says so, of their exact dtype and shape, classes in [NO_CLASS, num_classes)."""
    present = [k for k in IMAGE_ARRAYS if k in arrays]
    if size is None:
        if present:
            raise ValueError(f"{where}: has image arrays {present} but the manifest records no images")
        return
    missing = [k for k in IMAGE_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing image arrays {missing} (the manifest records "
                         f"{size[0]}x{size[1]} images)")
    dims = {"T": steps, "H": int(size[0]), "W": int(size[1])}
    for key, (dtype, shape) in IMAGE_ARRAYS.items():
        a = arrays[key]
        want = tuple(dims.get(d, d) for d in shape)
        if a.dtype != dtype:
            raise ValueError(f"{where}: '{key}' has dtype {a.dtype}, expected {np.dtype(dtype)}")
        if a.shape != want:
            raise ValueError(f"{where}: '{key}' has shape {a.shape}, expected {want} (T, H, W from the "
                             "steps and the manifest's image size)")
    seg = arrays["seg_class"].reshape(steps, -1)
    bad = (seg < NO_CLASS) | (seg >= num_classes)
    if bad.any():
        t = int(np.argmax(bad.any(1)))
        raise ValueError(f"{where}: step {t}: 'seg_class' has values outside [{NO_CLASS}, {num_classes})")


def validate_episode(arrays: Mapping[str, np.ndarray], num_classes: int, where: str,
                     images: Sequence[int] | None = None) -> None:
    """Raise ValueError naming `where` unless `arrays` follow the episode layout of the format;
    `images`: the manifest's image (height, width), None for a dataset without images."""
    missing = [k for k in EPISODE_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing arrays {missing} (format {FORMAT_NAME} v{FORMAT_VERSION})")
    sizes: dict[str, int] = {}
    for key, (_, shape) in EPISODE_ARRAYS.items():
        a = arrays[key]
        if a.ndim != len(shape):
            raise ValueError(f"{where}: '{key}' has shape {a.shape}, expected {shape}")
        for dim, want in zip(a.shape, shape):
            if isinstance(want, int):
                if dim != want:
                    raise ValueError(f"{where}: '{key}' has shape {a.shape}, expected {shape}")
            elif sizes.setdefault(want, dim) != dim:
                raise ValueError(f"{where}: '{key}' has {want}={dim} but another array has {sizes[want]}")
    offsets = arrays["offsets"]
    if sizes["T+1"] != sizes["T"] + 1:
        raise ValueError(f"{where}: 'offsets' has {sizes['T+1']} entries for {sizes['T']} steps")
    if offsets[0] != 0 or offsets[-1] != sizes["P"] or np.any(np.diff(offsets) < 0):
        raise ValueError(f"{where}: 'offsets' must rise from 0 to the number of points {sizes['P']}")
    classes = arrays["classes"]
    if classes.size and (classes.min() < 0 or classes.max() >= num_classes):
        raise ValueError(f"{where}: 'classes' has values outside [0, {num_classes})")
    for key, (dtype, _) in EPISODE_ARRAYS.items():
        a = arrays[key]
        if a.dtype.kind not in "iuf":
            raise ValueError(f"{where}: '{key}' has dtype {a.dtype}, expected {np.dtype(dtype)}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: '{key}' has non-finite values")
    poses = arrays["tool_pose"].astype(np.float64)
    if len(poses):
        rot = poses[:, :3, :3]
        gram = np.abs(np.einsum("tji,tjk->tik", rot, rot) - np.eye(3)).max()
        bottom = np.abs(poses[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max()
        det = np.linalg.det(rot)
        # float32 storage of a rotation: R^T R = I to ~1e-6; 1e-4 allows rounding, not a scale
        if gram > 1e-4 or bottom > 1e-6 or np.any(det < 0):
            raise ValueError(f"{where}: 'tool_pose' is not a rigid transform (|R^T R - I| = {gram:.3g}, "
                             f"last row off by {bottom:.3g}, det min {det.min():.3g})")
    _validate_images(arrays, num_classes, where, images, sizes["T"])


def image_size(manifest: Mapping) -> tuple[int, int] | None:
    """The (height, width) of a dataset's camera images, None when it has none."""
    entry = manifest.get("images")
    return None if entry is None else (int(entry["height"]), int(entry["width"]))


VIDEO_ONLY_OBSERVATION_KEYS = ("video_camera", "video_size")
"""Observation settings that shape only the videos, never what a policy sees (`video_size`: the
name older datasets used for the video resolution)."""


def without_video_settings(task_config: Mapping) -> dict:
    """task_config without its VIDEO_ONLY_OBSERVATION_KEYS: what a dataset's steps depend on."""
    out = dict(task_config)
    if isinstance(out.get("observation"), Mapping):
        out["observation"] = {k: v for k, v in out["observation"].items() if k not in VIDEO_ONLY_OBSERVATION_KEYS}
    return out


def config_hash(task_config: Mapping) -> str:
    """A short hash of a task configuration (canonical JSON), recorded in the manifest."""
    import hashlib

    text = json.dumps(task_config, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def differing_keys(a, b, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested mappings (for error messages)."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [prefix.rstrip(".") or "(root)"] if a != b else []
    return [k for key in sorted(set(a) | set(b), key=str) for k in differing_keys(a.get(key), b.get(key),
                                                                                   f"{prefix}{key}.")]


class DatasetWriter:
    """Writes (or continues) a dataset folder.

    Args:
        path: the folder (created if missing).
        task: task name, e.g. "PourWater-3D".
        class_names: segmentation classes, tool first.
        action_dims: indices into the 6-vector that form the task's action.
        task_config: the task's resolved configuration (JSON-serialisable).
        versions: extra version strings recorded in the manifest.
        images: (height, width) of the camera images every episode carries (IMAGE_ARRAYS), None
            for a dataset without images.

    An existing folder must have been made for the same task, classes, action dims and images.
    """

    def __init__(self, path: str, task: str, class_names: Sequence[str], action_dims: Sequence[int],
                 task_config: Mapping | None = None, versions: Mapping[str, str] | None = None,
                 images: Sequence[int] | None = None):
        self.path = str(path)
        images = None if images is None else _image_entry(images, "images")
        os.makedirs(self.path, exist_ok=True)
        manifest_path = os.path.join(self.path, MANIFEST)
        if os.path.exists(manifest_path):
            self.manifest = read_manifest(self.path)
            for key, want in (("task", task), ("class_names", list(class_names)),
                              ("action_dims", [int(d) for d in action_dims])):
                if self.manifest[key] != want:
                    raise ValueError(f"{manifest_path}: existing dataset has {key}={self.manifest[key]!r}, "
                                     f"cannot continue it with {key}={want!r}")
            if self.manifest.get("images") != images:
                raise ValueError(f"{manifest_path}: existing dataset has images={self.manifest.get('images')!r}, "
                                 f"cannot continue it with images={images!r}")
            if task_config is not None:
                # the video settings shape no step: a dataset continues across them
                made = json.loads(json.dumps(without_video_settings(self.manifest.get("task_config", {})), default=list))
                now = json.loads(json.dumps(without_video_settings(task_config), default=list))
                if made != now:
                    raise ValueError(f"{manifest_path}: existing dataset was made with another task config "
                                     f"(differs in {differing_keys(made, now)}); continue it with the same "
                                     "settings, or write to a new folder")
        else:
            self.manifest = {
                "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "task": task,
                "class_names": list(class_names), "action_dims": [int(d) for d in action_dims],
                "task_config": dict(task_config or {}), "config_hash": config_hash(dict(task_config or {})),
                **({"images": images} if images is not None else {}),
                "episodes": [],
                "counts": {"attempted": 0, "kept": 0, "failed": 0}, "failed_seeds": [],
                "versions": {"numpy": np.__version__, "python": platform.python_version(),
                             **dict(versions or {})},
            }
            self._write_manifest()

    @property
    def seeds_done(self) -> set[int]:
        """Seeds already attempted (kept or failed): a resumed generator skips these."""
        kept = {int(e["seed"]) for e in self.manifest["episodes"]}
        return kept | {int(s) for s in self.manifest.get("failed_seeds", [])}

    @property
    def num_episodes(self) -> int:
        return len(self.manifest["episodes"])

    def add_episode(self, seed: int, steps, success: bool = True) -> bool:
        """Write one kept episode (see `pack_steps` for `steps`). False if `seed` was already done."""
        if int(seed) in self.seeds_done:
            return False
        index = self.num_episodes
        name = _episode_file(index)
        where = f"{os.path.join(self.path, name)} (seed {int(seed)})"
        arrays = pack_steps(steps, where)
        validate_episode(arrays, len(self.manifest["class_names"]), where, image_size(self.manifest))
        atomic_write(os.path.join(self.path, name), lambda f: np.savez_compressed(f, **arrays))
        self.manifest["episodes"].append(
            {"file": name, "seed": int(seed), "steps": int(len(arrays["action"])), "success": bool(success)})
        counts = self.manifest["counts"]
        counts["attempted"] += 1
        counts["kept"] += 1
        self._write_manifest()
        return True

    def add_failure(self, seed: int) -> bool:
        """Record a demonstration that was attempted and not kept. False if `seed` was already done."""
        if int(seed) in self.seeds_done:
            return False
        self.manifest.setdefault("failed_seeds", []).append(int(seed))
        self.manifest["counts"]["attempted"] += 1
        self.manifest["counts"]["failed"] += 1
        self._write_manifest()
        return True

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest, indent=1, sort_keys=True).encode()
        atomic_write(os.path.join(self.path, MANIFEST), lambda f: f.write(text))


def _check_entries(manifest: dict, manifest_path: str) -> None:
    """Episode entries: file names inside the folder (no path), no duplicate files or seeds,
    integer seeds and positive step counts."""
    episodes = manifest["episodes"]
    if not isinstance(episodes, list):
        raise ValueError(f"{manifest_path}: 'episodes' must be a list")
    files, seeds = set(), set()
    for k, entry in enumerate(episodes):
        if not isinstance(entry, dict) or not all(key in entry for key in ("file", "seed", "steps")):
            raise ValueError(f"{manifest_path}: episode entry {k} must have 'file', 'seed' and 'steps'")
        name, seed, steps = entry["file"], entry["seed"], entry["steps"]
        if (not isinstance(name, str) or not name or os.path.basename(name) != name or name in (".", "..")
                or os.path.isabs(name) or "\\" in name):
            raise ValueError(f"{manifest_path}: episode entry {k} names {name!r}, not a file inside the dataset folder")
        for value, what in ((seed, "seed"), (steps, "steps")):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{manifest_path}: episode entry {k} has {what} {value!r}, not an integer")
        if steps < 1:
            raise ValueError(f"{manifest_path}: episode entry {k} has {steps} steps")
        if name in files or seed in seeds:
            raise ValueError(f"{manifest_path}: episode entry {k} repeats "
                             f"{'file ' + repr(name) if name in files else 'seed ' + str(seed)}")
        files.add(name)
        seeds.add(seed)


def _image_entry(images, where: str) -> dict:
    """The manifest's `images` entry from (height, width) or an entry; ValueError naming `where`."""
    if isinstance(images, Mapping):
        unit = images.get("depth_unit_m", DEPTH_UNIT_M)
        if unit != DEPTH_UNIT_M:
            raise ValueError(f"{where}: depth_unit_m {unit!r} is not supported (this reader reads {DEPTH_UNIT_M})")
        images = (images.get("height"), images.get("width"))
    if (not isinstance(images, (tuple, list)) or len(images) != 2
            or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1 for n in images)):
        raise ValueError(f"{where}: image size must be (height, width) in pixels, got {images!r}")
    return {"height": int(images[0]), "width": int(images[1]), "depth_unit_m": DEPTH_UNIT_M}


def read_manifest(path: str, task: str | None = None) -> dict:
    """Load and validate `path/manifest.json`; ValueError naming the file on any mismatch."""
    manifest_path = os.path.join(path, MANIFEST)
    if not os.path.isfile(manifest_path):
        raise FileNotFoundError(f"{manifest_path}: no dataset manifest here")
    try:
        with open(manifest_path, "rb") as f:
            manifest = json.loads(f.read().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{manifest_path}: not valid JSON ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{manifest_path}: format is {got!r}, expected {FORMAT_NAME!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{manifest_path}: format_version {manifest.get('format_version')!r} is not "
                         f"supported (this reader reads version {FORMAT_VERSION})")
    for key in ("task", "class_names", "action_dims", "episodes", "counts"):
        if key not in manifest:
            raise ValueError(f"{manifest_path}: missing key {key!r}")
    _check_entries(manifest, manifest_path)
    if manifest.get("images") is not None:
        manifest["images"] = _image_entry(manifest["images"], f"{manifest_path}: 'images'")
    if task is not None and manifest["task"] != task:
        raise ValueError(f"{manifest_path}: dataset is for task {manifest['task']!r}, expected {task!r}")
    return manifest


class DemoDataset:
    """Reads a dataset folder. Episodes are loaded lazily and the last `cache_episodes` kept.

    Args:
        path: the folder.
        task: if given, the manifest's task must equal it.
        class_names: if given, the manifest's class names must equal it (same order).
    """

    def __init__(self, path: str, task: str | None = None, class_names: Sequence[str] | None = None,
                 cache_episodes: int = 256):
        self.path = str(path)
        self.manifest = read_manifest(self.path, task)
        self.class_names = list(self.manifest["class_names"])
        self.action_dims = list(self.manifest["action_dims"])
        self.task = self.manifest["task"]
        self.image_size = image_size(self.manifest)   # (height, width) of its camera images, or None
        if class_names is not None and list(class_names) != self.class_names:
            raise ValueError(f"{os.path.join(self.path, MANIFEST)}: dataset classes {self.class_names} "
                             f"differ from the expected {list(class_names)}")
        for entry in self.manifest["episodes"]:
            if not os.path.isfile(os.path.join(self.path, entry["file"])):
                raise ValueError(f"{os.path.join(self.path, entry['file'])}: listed in the manifest but missing")
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self._cache_size = cache_episodes

    def verify(self) -> None:
        """Read and validate every episode once (a fast pass: a corrupt or lying file is found
        before training starts, not at its first batch); ValueError naming the file."""
        for i in range(self.num_episodes):
            self.episode(i)

    @property
    def num_episodes(self) -> int:
        return len(self.manifest["episodes"])

    @property
    def seeds(self) -> list[int]:
        return [int(e["seed"]) for e in self.manifest["episodes"]]

    def episode_length(self, i: int) -> int:
        return int(self.manifest["episodes"][i]["steps"])

    def __len__(self) -> int:
        """Total number of steps over all episodes."""
        return sum(self.episode_length(i) for i in range(self.num_episodes))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """The arrays of episode `i` (see EPISODE_ARRAYS), validated on first load."""
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range [0, {self.num_episodes})")
        entry = self.manifest["episodes"][i]
        file = os.path.join(self.path, entry["file"])
        try:
            with np.load(file, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # zipfile.BadZipFile, OSError, ValueError: all mean a corrupt file
            raise ValueError(f"{file}: cannot read episode ({type(e).__name__}: {e})") from None
        validate_episode(arrays, len(self.class_names), file, self.image_size)
        if len(arrays["action"]) != entry["steps"]:
            raise ValueError(f"{file}: has {len(arrays['action'])} steps, manifest says {entry['steps']}")
        self._cache[i] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def steps(self) -> Iterator[tuple[int, int]]:
        """All (episode, t) pairs in order."""
        for i in range(self.num_episodes):
            for t in range(self.episode_length(i)):
                yield i, t

    def step(self, i: int, t: int) -> dict[str, np.ndarray]:
        """One step: `points` (M,3) float32, `classes` (M,) int64, `tool_pose` (4,4), `pivot` (3,),
        `action` (6,), `action_commanded` (6,), `state` (S,), `reward` (); with images also `rgb`
        (H, W, 3) uint8, `depth` (H, W) float32 metres (0 = background) and `seg_class` (H, W) int8."""
        ep = self.episode(i)
        lo, hi = ep["offsets"][t], ep["offsets"][t + 1]
        out = {
            "points": ep["points"][lo:hi], "classes": ep["classes"][lo:hi].astype(np.int64),
            "tool_pose": ep["tool_pose"][t], "pivot": ep["pivot"][t], "action": ep["action"][t],
            "action_commanded": ep["action_commanded"][t], "state": ep["state"][t], "reward": ep["reward"][t],
        }
        if self.image_size is not None:
            out.update(rgb=ep["rgb"][t], depth=depth_from_storage(ep["depth_mm"][t]), seg_class=ep["seg_class"][t])
        return out

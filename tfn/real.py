"""Real demonstrations into the dataset tfn.train reads, as in the paper's physical experiments.

    python -m tfn.real convert RECORDING OUT [--min-translation 0.01] [--hsv-lo H S V] [--hsv-hi H S V]
    python -m tfn.real record-sim TASK OUT [--seed 0] [--steps N] [--hsv-lo H S V --hsv-hi H S V] [--set KEY=VALUE]

A recording (docs/real.md) holds per step the RGB and depth images of one camera, its
intrinsics and extrinsics, and the robot's end-effector pose; once, the tool's mesh and the
gripper-to-tool transform. The conversion builds per kept step the segmented cloud of the
physical protocol:

- target points: the depth pixels whose colour lies in an HSV box (each component in [0, 1], hue
  in turns; a box with lo hue > hi hue wraps through red), back-projected into the world frame.
  The box is `hsv_lo`..`hsv_hi` if given, else the recording's `target_hsv`, else DEFAULT_HSV;
- tool points: a seeded sample of the mesh surface, posed by T_world_ee @ T_ee_tool;

and the action from consecutive end-effector poses, composed as the paper does until the pivot
has moved at least `min_translation` (1 cm: the raw 2-3 mm steps made jerky motions): per kept
step t and the next kept step t', the SE(3) delta about the pivot that takes the tool from its
pose at t to its pose at t' ([dx, dy, dz] = the pivot's displacement, [rx, ry, rz] the rotation
vector of R_t' R_t^T, world frame, metres and radians). A tail shorter than `min_translation` is
dropped. Flow labels follow from it in tfn.data exactly as for simulated demonstrations.

`record-sim` (`record_from_sim`) writes a recording of a task's scripted demonstrator seen by the
simulator's camera, optionally with the simulator's own dataset of the same episode: the whole
path, checked against the simulator's truth, without a robot.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass

import gymnasium
import numpy as np

from fluidsim.transforms import matrix_to_rotvec

RECORDING_FORMAT = "tfn-recording"
RECORDING_VERSION = 1
META_FILE = "recording.json"
STEP_FIELDS = ("rgb", "depth", "K", "T_world_camera", "T_world_ee")
CLASS_NAMES = ["tool", "target"]
DEFAULT_HSV = ((0.25, 0.4, 0.2), (0.45, 1.0, 1.0))     # green: the target cup of the PourWater scene


class RecordingError(ValueError):
    """A recording that does not follow docs/real.md (names the file, step and field)."""


@dataclass
class ConvertOptions:
    min_translation: float = 0.01          # m: composed actions move the pivot at least this far
    tool_points: int = 500                 # samples of the tool mesh surface
    hsv_lo: tuple | None = None            # HSV box of the target's colour, components in [0, 1]
    hsv_hi: tuple | None = None            # (None: the recording's target_hsv, else DEFAULT_HSV)
    max_target_points: int = 1500          # a seeded subsample beyond this many
    seed: int = 0
    action_dims: tuple | None = None       # the dims the policy controls (None: the recording's)

    def __post_init__(self):
        if self.action_dims is not None:
            dims = list(self.action_dims)
            if not dims or len(set(dims)) != len(dims) or any(d not in range(6) for d in dims):
                raise ValueError(f"action_dims must be distinct indices into [dx, dy, dz, rx, ry, rz], got {dims}")
        if not (np.isfinite(self.min_translation) and self.min_translation > 0):
            raise ValueError(f"min_translation must be a positive number of metres, got {self.min_translation}")
        for name in ("tool_points", "max_target_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if (self.hsv_lo is None) != (self.hsv_hi is None):
            raise ValueError("hsv_lo and hsv_hi go together: give both or neither")
        for name in ("hsv_lo", "hsv_hi"):
            if getattr(self, name) is not None:
                _check_hsv(getattr(self, name), name, ValueError)


def _check_hsv(v, where: str, error) -> tuple:
    """An HSV corner (3 numbers in [0, 1]) as a tuple of floats; else `error` naming `where`."""
    try:
        a = np.asarray(v, float) if isinstance(v, (list, tuple, np.ndarray)) else np.zeros(0)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (3,) or not np.all((a >= 0) & (a <= 1)):
        raise error(f"{where} must be 3 numbers in [0, 1] (hue in turns), got {v!r}")
    return tuple(float(x) for x in a)


# --- reading ---------------------------------------------------------------------------------------
def _rigid(t: np.ndarray, where: str) -> np.ndarray:
    t = np.asarray(t, np.float64)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise RecordingError(f"{where}: must be a finite 4x4 transform, got shape {t.shape}")
    r = t[:3, :3]
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0 and np.allclose(t[3], [0, 0, 0, 1])):
        raise RecordingError(f"{where}: is not a rigid transform (rotation not orthonormal, or last row not 0 0 0 1)")
    return t


def read_meta(folder: str) -> dict:
    path = os.path.join(folder, META_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{folder}: no {META_FILE} (not a recording; see docs/real.md)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != RECORDING_FORMAT or meta.get("version") != RECORDING_VERSION:
        raise RecordingError(f"{path}: not a {RECORDING_FORMAT} v{RECORDING_VERSION} recording")
    missing = [k for k in ("task", "action_dims", "tool_mesh", "T_ee_tool", "pivot_tool", "steps") if k not in meta]
    if missing:
        raise RecordingError(f"{path}: missing fields {missing}")
    meta["T_ee_tool"] = _rigid(meta["T_ee_tool"], f"{path}: T_ee_tool")
    pivot = np.asarray(meta["pivot_tool"], np.float64)
    if pivot.shape != (3,) or not np.all(np.isfinite(pivot)):
        raise RecordingError(f"{path}: pivot_tool must be 3 finite numbers (m, tool frame)")
    meta["pivot_tool"] = pivot
    if not (isinstance(meta["steps"], int) and meta["steps"] >= 2):
        raise RecordingError(f"{path}: steps must be an integer of at least 2, got {meta['steps']!r}")
    if "target_hsv" in meta:
        box = meta["target_hsv"]
        if not (isinstance(box, dict) and set(box) == {"lo", "hi"}):
            raise RecordingError(f"{path}: target_hsv must be {{\"lo\": [h, s, v], \"hi\": [h, s, v]}}, got {box!r}")
        meta["target_hsv"] = tuple(_check_hsv(box[k], f"{path}: target_hsv.{k}", RecordingError) for k in ("lo", "hi"))
    return meta


def read_step(folder: str, t: int) -> dict:
    path = os.path.join(folder, f"step_{t:05d}.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            step = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{path}: cannot be read as an npz of arrays ({exc})") from None
    missing = [k for k in STEP_FIELDS if k not in step]
    if missing:
        raise RecordingError(f"{path} (step {t}): missing fields {missing}")
    rgb, depth, k = step["rgb"], step["depth"], np.asarray(step["K"], np.float64)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise RecordingError(f"{path} (step {t}): rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:2] or depth.dtype.kind != "f":
        raise RecordingError(f"{path} (step {t}): depth must be (H, W) float metres matching rgb {rgb.shape[:2]}, "
                             f"got {depth.dtype} {depth.shape}")
    h, w = depth.shape
    if k.shape != (3, 3) or not (0 <= k[0, 2] <= w and 0 <= k[1, 2] <= h and k[0, 0] > 0 and k[1, 1] > 0):
        raise RecordingError(f"{path} (step {t}): K must be a 3x3 intrinsic matrix for {w}x{h} images "
                             f"(principal point inside the image), got {k.tolist()}")
    step["K"] = k
    step["T_world_camera"] = _rigid(step["T_world_camera"], f"{path} (step {t}): T_world_camera")
    step["T_world_ee"] = _rigid(step["T_world_ee"], f"{path} (step {t}): T_world_ee")
    return step


# --- the pieces of a converted step ------------------------------------------------------------------
def hsv_mask(rgb: np.ndarray, lo, hi) -> np.ndarray:
    """(H, W) bool: pixels of (H, W, 3) uint8 RGB whose HSV (each in [0, 1]) lies in [lo, hi];
    a hue range with lo > hi wraps through 0 (red)."""
    x = rgb.astype(np.float64) / 255.0
    v = x.max(-1)
    c = v - x.min(-1)
    s = np.where(v > 0, c / np.maximum(v, 1e-12), 0.0)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    safe = np.maximum(c, 1e-12)
    hue = np.where(v == r, ((g - b) / safe) % 6, np.where(v == g, (b - r) / safe + 2, (r - g) / safe + 4)) / 6.0
    hue = np.where(c > 0, hue, 0.0)
    in_hue = (hue >= lo[0]) & (hue <= hi[0]) if lo[0] <= hi[0] else (hue >= lo[0]) | (hue <= hi[0])
    return in_hue & (s >= lo[1]) & (s <= hi[1]) & (v >= lo[2]) & (v <= hi[2])


def backproject(depth: np.ndarray, k: np.ndarray, t_world_camera: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """World points (M, 3) of the masked pixels with depth > 0 (metres along the optical axis;
    pixel centres at integer + 0.5; camera frame x right, y down, z forward, as OpenCV)."""
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u].astype(np.float64)
    x = (u + 0.5 - k[0, 2]) / k[0, 0] * z
    y = (v + 0.5 - k[1, 2]) / k[1, 1] * z
    cam = np.stack([x, y, z, np.ones_like(z)], 1)
    return (cam @ t_world_camera.T)[:, :3]


def sample_tool(mesh_path: str, n: int, seed: int) -> np.ndarray:
    """(n, 3) points on the tool mesh's surface (its own frame, metres), seeded."""
    import trimesh

    try:
        mesh = trimesh.load(mesh_path, force="mesh")
    except Exception as exc:                # any loader error: the file is the problem
        raise RecordingError(f"{mesh_path}: cannot be loaded as a mesh ({exc})") from None
    if len(mesh.faces) == 0:
        raise RecordingError(f"{mesh_path}: the mesh has no faces")
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points, np.float64)


def compose(pivots: np.ndarray, min_translation: float) -> list[int]:
    """Indices of the kept steps: from step 0, each next kept step is the first whose pivot is at
    least `min_translation` from the last kept one's; the last kept step ends the last action."""
    kept = [0]
    for t in range(1, len(pivots)):
        if np.linalg.norm(pivots[t] - pivots[kept[-1]]) >= min_translation:
            kept.append(t)
    return kept


def delta_between(pose_a: np.ndarray, pose_b: np.ndarray, pivot_a: np.ndarray, pivot_b: np.ndarray) -> np.ndarray:
    """The 6-vector SE(3) delta about the pivot that takes a tool from pose_a to pose_b."""
    rot = pose_b[:3, :3] @ pose_a[:3, :3].T
    return np.concatenate([pivot_b - pivot_a, matrix_to_rotvec(rot)])


# --- the conversion ----------------------------------------------------------------------------------
def convert(folder: str, out: str, options: ConvertOptions | None = None) -> str:
    """Convert the recording in `folder` into a dataset in `out` (tasks.dataset format); -> out."""
    from tasks.dataset import DatasetWriter

    options = options or ConvertOptions()
    meta = read_meta(folder)
    steps = [read_step(folder, t) for t in range(meta["steps"])]
    tool_local = sample_tool(os.path.join(folder, meta["tool_mesh"]), options.tool_points, options.seed)
    poses = [s["T_world_ee"] @ meta["T_ee_tool"] for s in steps]
    pivots = np.array([p[:3, :3] @ meta["pivot_tool"] + p[:3, 3] for p in poses])
    kept = compose(pivots, options.min_translation)
    if len(kept) < 2:
        raise RecordingError(f"{folder}: the pivot never moves {options.min_translation} m: no action to learn")
    hsv_lo, hsv_hi = ((options.hsv_lo, options.hsv_hi) if options.hsv_lo is not None
                      else meta.get("target_hsv", DEFAULT_HSV))
    rng = np.random.default_rng(options.seed)
    episode = []
    for a, b in zip(kept[:-1], kept[1:]):
        step, pose = steps[a], poses[a]
        tool = tool_local @ pose[:3, :3].T + pose[:3, 3]
        target = backproject(step["depth"], step["K"], step["T_world_camera"],
                             hsv_mask(step["rgb"], hsv_lo, hsv_hi))
        if len(target) > options.max_target_points:
            target = target[np.sort(rng.choice(len(target), options.max_target_points, replace=False))]
        quat = _quaternion(pose[:3, :3])
        episode.append({"points": np.concatenate([tool, target]),
                        "classes": np.concatenate([np.zeros(len(tool), np.int64), np.ones(len(target), np.int64)]),
                        "tool_pose": pose, "pivot": pivots[a],
                        "action": delta_between(pose, poses[b], pivots[a], pivots[b]),
                        "state": np.concatenate([pose[:3, 3], quat]), "reward": 0.0})
    dims = list(meta["action_dims"] if options.action_dims is None else options.action_dims)
    writer = DatasetWriter(out, meta["task"], CLASS_NAMES, dims,
                           {"source": "real", "recording": os.path.abspath(folder),
                            "min_translation": options.min_translation, "target_hsv": [list(hsv_lo), list(hsv_hi)]})
    writer.add_episode(int(meta.get("episode_seed", 0)), episode)
    return out


def _quaternion(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_quat().astype(np.float64)      # x, y, z, w


# --- a recording made by the simulator (the pipeline end to end without a robot) --------------------
def shape_mesh(shape):
    """A trimesh of a fluidsim shape in its own frame: a MeshSDF's mesh, or the union of the solid
    boxes of a BoxContainer / Box (overlapping parts are fine for surface sampling)."""
    import trimesh

    if hasattr(shape, "mesh"):
        return shape.mesh.copy()
    parts = shape.parts() if hasattr(shape, "parts") else None
    if not parts:
        raise ValueError(f"no mesh for a {type(shape).__name__}")
    boxes = [trimesh.creation.box(extents=2 * np.asarray(p.half), transform=_translation(p.center)) for p in parts]
    return trimesh.util.concatenate(boxes)


def _translation(v) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = v
    return t


class _FrameRecorder(gymnasium.Wrapper):
    """Calls `write()` after the reset and after every step, when the env's state is the frame's."""

    def __init__(self, env, write):
        super().__init__(env)
        self._write = write

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self._write()
        return out

    def step(self, action):
        out = self.env.step(action)
        self._write()
        return out


def record_from_sim(task: str, folder: str, seed: int = 0, steps: int | None = None,
                    t_ee_tool: np.ndarray | None = None, target_hsv: tuple | None = None,
                    dataset: str | None = None, **task_overrides) -> dict:
    """Write a recording (docs/real.md) of the task's scripted demonstrator from seed `seed`, run
    for `steps` env steps (default: the task's horizon): per frame (steps + 1 of them, before the
    first action and after each) the observation camera's RGB and depth (the water drawn only if
    the task's observation lets it occlude), its K and pose, and the end-effector pose
    T_world_ee = T_world_tool @ inv(T_ee_tool); once, the tool's mesh (tool.stl) and, if given,
    the target's HSV box `target_hsv` = (lo, hi) for the converter.

    dataset: also write there the simulator's own dataset of the same episode (tasks.dataset,
    as tasks.generate records it), to check a conversion against. -> {"tool_poses": (T + 1, 4, 4),
    "pivots": (T + 1, 3), "actions": (T, 6) executed per inner step, "action_repeat"}."""
    import tasks
    from tasks.dataset import DatasetWriter
    from tasks.generate import record_episode

    if steps is not None:
        task_overrides["horizon"] = int(steps)
    env = tasks.make(task, **task_overrides)
    unwrapped = env.unwrapped
    t_ee_tool = np.eye(4) if t_ee_tool is None else _rigid(t_ee_tool, "t_ee_tool")
    hsv = None if target_hsv is None else [list(map(float, target_hsv[0])), list(map(float, target_hsv[1]))]
    if hsv is not None:
        ConvertOptions(hsv_lo=tuple(hsv[0]), hsv_hi=tuple(hsv[1]))          # checks the box
    os.makedirs(folder, exist_ok=True)
    observer, camera = unwrapped.observer, unwrapped.observer.camera
    poses, pivots = [], []

    def write_frame() -> None:
        observer.renderer.world = unwrapped.world          # the renderer is shared by Worlds of one capacity
        frame = observer.renderer.render(camera, rgb=True, fluid=observer.water_occludes)
        pose = np.asarray(unwrapped.tool_pose(), np.float64)
        np.savez(os.path.join(folder, f"step_{len(poses):05d}.npz"), rgb=frame.rgb,
                 depth=frame.depth.astype(np.float32), K=camera.intrinsics(),
                 T_world_camera=camera.camera_to_world(), T_world_ee=pose @ np.linalg.inv(t_ee_tool))
        poses.append(pose)
        pivots.append(np.asarray(unwrapped.pivot_world(pose), np.float64))

    episode, _ = record_episode(_FrameRecorder(env, write_frame), seed)
    shape_mesh(unwrapped.world.tools[unwrapped.tool]).export(os.path.join(folder, "tool.stl"))
    pivot_tool = np.linalg.inv(poses[0]) @ np.append(pivots[0], 1.0)
    spec = unwrapped.spec_info
    meta = {"format": RECORDING_FORMAT, "version": RECORDING_VERSION, "task": task,
            "action_dims": [int(d) for d in spec["action_dims"]], "tool_mesh": "tool.stl",
            "T_ee_tool": t_ee_tool.tolist(), "pivot_tool": pivot_tool[:3].tolist(), "steps": len(poses),
            "episode_seed": int(seed), "source": f"fluidsim: {task} demonstrator, seed {seed}"}
    if hsv is not None:
        meta["target_hsv"] = {"lo": hsv[0], "hi": hsv[1]}
    with open(os.path.join(folder, META_FILE), "w") as f:
        json.dump(meta, f, indent=1)
    if dataset is not None:
        writer = DatasetWriter(dataset, task, spec["class_names"], spec["action_dims"], task_config=unwrapped.config)
        writer.add_episode(int(seed), episode)
    env.close()
    return {"tool_poses": np.array(poses), "pivots": np.array(pivots),
            "actions": np.array([s["action"] for s in episode], np.float64),
            "action_repeat": int(unwrapped.action_repeat)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tfn.real", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("convert", help="a recording (docs/real.md) -> a dataset for tfn.train")
    conv.add_argument("recording")
    conv.add_argument("out")
    conv.add_argument("--min-translation", type=float, default=ConvertOptions.min_translation)
    conv.add_argument("--tool-points", type=int, default=ConvertOptions.tool_points)
    conv.add_argument("--seed", type=int, default=0)
    conv.add_argument("--action-dims", type=int, nargs="+", default=None,
                      help="the dims the policy controls, e.g. 0 1 2 (translation only); default: the recording's")
    rec = sub.add_parser("record-sim", help="a recording of a task's scripted demonstrator in the simulator")
    rec.add_argument("task", help="e.g. ScoopBall-4D")
    rec.add_argument("out")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--steps", type=int, default=None, help="env steps (default: the task's horizon)")
    rec.add_argument("--dataset", default=None, help="also write the simulator's own dataset of the episode here")
    rec.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="task config override, YAML value (e.g. scene.water_layers=5); repeatable")
    for p in (conv, rec):
        p.add_argument("--hsv-lo", type=float, nargs=3, default=None,
                       help="the target's HSV box, each in [0, 1] (convert: default the recording's target_hsv, "
                            "else green; record-sim: written as the recording's target_hsv)")
        p.add_argument("--hsv-hi", type=float, nargs=3, default=None)
    args = parser.parse_args(argv)
    hsv_lo = None if args.hsv_lo is None else tuple(args.hsv_lo)
    hsv_hi = None if args.hsv_hi is None else tuple(args.hsv_hi)
    try:
        if args.command == "record-sim":
            from fluidsim.configtools import parse_overrides

            ConvertOptions(hsv_lo=hsv_lo, hsv_hi=hsv_hi)                      # both or neither, in [0, 1]
            record_from_sim(args.task, args.out, args.seed, args.steps, dataset=args.dataset,
                            target_hsv=None if hsv_lo is None else (hsv_lo, hsv_hi), **parse_overrides(args.set))
            out, source = args.out, f"{args.task} seed {args.seed}"
        else:
            options = ConvertOptions(args.min_translation, args.tool_points, hsv_lo, hsv_hi, seed=args.seed,
                                     action_dims=None if args.action_dims is None else tuple(args.action_dims))
            out, source = convert(args.recording, args.out, options), args.recording
    except (RecordingError, ValueError, KeyError, FileNotFoundError) as exc:
        parser.error(str(exc))
    print(f"[tfn.real] {source} -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

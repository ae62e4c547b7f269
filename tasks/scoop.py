"""ScoopBall (4D and 6D): lift a floating ball out of a box of water with a ladle.

One class for both variants; `configs/tasks/scoopball_4d.yaml` and `scoopball_6d.yaml` differ in
`action_dims`, the ladle (6D: drain holes in the bowl) and the start tilt. World frame y-up,
metres, floor y = 0; the water box (tool 1, a `BoxContainer`) stands centred on the origin.

Scene: a lattice of water at the rest spacing filling the box's footprint (14 x 14 particles of
0.01815 m at the defaults) `water_layers` deep, at rest; the ball (radius 0.03 m, density ratio
0.5) floats at its Archimedes depth at a rest position drawn per seed (the water where it floats
is removed: the displaced volume); the ladle (tool 0, `tasks.ladle`, a `MeshSDF`) starts above
the water at a drawn position and heading. `settle_steps` inner steps run before step 0.
Two-way coupling is fluidsim's: the ladle pushes water and ball, the water pushes the ball.

Pivot: the top of the ladle's handle (its local origin). The 4D action is dx, dy, dz and ry, the
rotation about the vertical axis through the pivot; 6D is the full SE(3) delta about it.
Clipping (`legal_pose`): the sphere that completes the bowl stays inside the box's inner walls,
above its floor and inside the world box, the largest legal fraction of a move being executed.

Success: the ball's centre at least `success_height` above the rest water surface and inside
the box's footprint for `success_steps` consecutive env steps (it stays True once reached);
reward: the ball centre's height above the rest water surface (m).

Command line: `python -m tasks.scoop --demo [--dof 4|6] ...` (see tasks.cli).
"""
from __future__ import annotations

import math

import numpy as np

from fluidsim import BoxContainer
from fluidsim.render import ID_BALL, tool_id
from fluidsim.transforms import make_pose, rotvec_to_matrix

from .ladle import LadleSpec, ladle_sdf
from .pour import quat_wxyz
from .tool_env import ToolEnv

LADLE, BOX = 0, 1
_LADLES: dict = {}


def ladle_for(spec: LadleSpec):
    """The MeshSDF of a ladle spec, built once per process (and cached on disk by MeshSDF)."""
    if spec not in _LADLES:
        _LADLES[spec] = ladle_sdf(spec)
    return _LADLES[spec]


def submerged_depth(radius: float, density_ratio: float) -> float:
    """Depth (m) below the surface of the bottom of a floating sphere: the cap of that height has
    density_ratio of the sphere's volume (Archimedes; bisection on the cap volume)."""
    if not 0 < density_ratio < 1:
        raise ValueError(f"ball_density_ratio must lie in (0, 1) for the ball to float, got {density_ratio}")
    lo, hi = 0.0, 2 * radius
    target = density_ratio * 4.0 / 3.0 * math.pi * radius ** 3
    for _ in range(60):
        h = 0.5 * (lo + hi)
        if math.pi * h * h * (3 * radius - h) / 3 < target:
            lo = h
        else:
            hi = h
    return 0.5 * (lo + hi)


class ScoopBall(ToolEnv):
    """ScoopBall-4D / -6D (see the module docstring)."""

    class_names = ("ladle", "ball")
    state_size = 10
    pivot_definition = "top of the ladle's handle (its local origin)"
    # the demo command line's per-episode measures (info key, label) and the one it averages
    episode_report = (("ball_height", "ball_height"), ("max_ball_height", "max_height"))
    summary_mean = "max_ball_height"

    def __init__(self, config: dict, render_mode: str | None = None):
        self.ladle_spec = LadleSpec.from_config(config["ladle"], f"{config['task']}.ladle")
        super().__init__(config, render_mode)
        scene = config["scene"]
        for key in ("box_inner", "box_wall", "freeboard", "ball_radius", "ball_density_ratio"):
            if not float(scene[key]) > 0:
                raise ValueError(f"{self.task_name}.scene.{key} must be positive, got {scene[key]!r}")
        self.ladle = ladle_for(self.ladle_spec)
        self.bowl_center_local = self.ladle_spec.bowl_center
        self.bowl_radius = self.ladle_spec.bowl_radius
        self.success_height = float(config["success_height"])
        self.success_steps = int(config["success_steps"])
        self.inner = float(scene["box_inner"])
        self.wall = float(scene["box_wall"])
        if self.inner <= 2 * self.bowl_radius:
            raise ValueError(f"{self.task_name}.scene.box_inner={self.inner} m leaves no room for the bowl "
                             f"(outer diameter {2 * self.bowl_radius} m)")
        self.surface = 0.0
        self._streak, self._reached, self._max_height = 0, False, 0.0

    # --- geometry ------------------------------------------------------------------------------
    def bowl_center(self, pose: np.ndarray | None = None) -> np.ndarray:
        """World centre (m) of the sphere that completes the bowl, at `pose` (default: now)."""
        pose = self.tool_pose() if pose is None else pose
        return pose[:3, :3] @ self.bowl_center_local + pose[:3, 3]

    @property
    def bowl_limit(self) -> float:
        """|x|, |z| of the bowl's centre at most this (m): its sphere inside the box's walls."""
        return self.inner / 2 - self.bowl_radius

    def water_in_bowl(self) -> int:
        """How many water particles lie in the bowl's cavity: within its inner radius of the bowl's
        centre and below its rim plane (the bowl's own frame)."""
        pose = self.tool_pose()
        c = self.bowl_center(pose)
        local = (self.world.particle_positions() - c) @ pose[:3, :3]
        inner = self.bowl_radius - self.ladle_spec.thickness
        rim_y = -inner * math.cos(self.ladle_spec.rim_angle)
        return int(np.count_nonzero((np.linalg.norm(local, axis=1) < inner) & (local[:, 1] < rim_y)))

    def legal_pose(self, pose: np.ndarray) -> bool:
        c = self.bowl_center(pose)
        r, lim = self.bowl_radius, self.bowl_limit + 1e-9
        lo = np.asarray(self.world.cfg.domain_lo, float)
        hi = np.asarray(self.world.cfg.domain_hi, float)
        return bool(abs(c[0]) <= lim and abs(c[2]) <= lim and c[1] - r >= self.wall - 1e-9
                    and np.all(c - r >= lo) and np.all(c + r <= hi))

    def pose_for(self, rotation: np.ndarray, bowl_center) -> np.ndarray:
        """The ladle pose with `rotation` whose bowl centre is at `bowl_center` (world, m)."""
        return make_pose(rotation, np.asarray(bowl_center, float) - rotation @ self.bowl_center_local)

    # --- scene ---------------------------------------------------------------------------------
    def build_scene(self, rng: np.random.Generator) -> None:
        cfg, w = self.config["scene"], self.world
        s, cd = w.cfg.spacing, w.cfg.collision_distance
        n = int(round(self.inner / s))
        layers = int(cfg["water_layers"])
        if n < 2 or layers < 1:
            raise ValueError(f"{self.task_name}.scene: box_inner={self.inner} and water_layers={layers} give no water")
        axis = (np.arange(n) - (n - 1) / 2) * s
        ys = self.wall + (np.arange(layers) + 0.5) * s
        water = np.stack(np.meshgrid(axis, ys, axis, indexing="ij"), -1).reshape(-1, 3)
        self.surface = self.wall + len(water) * s ** 3 / self.inner ** 2     # rest level of the water alone
        height = self.surface + float(cfg["freeboard"])
        radius, ratio = float(cfg["ball_radius"]), float(cfg["ball_density_ratio"])
        ball = self._sample_ball(rng, cfg, radius, ratio)
        water = water[np.linalg.norm(water - ball, axis=1) >= radius + cd]   # the water the ball displaces
        start = self._sample_start(rng, cfg)
        w.clear()
        self.tool = w.add_tool(self.ladle, start)
        w.add_tool(BoxContainer(self.inner, self.inner, height, self.wall), np.eye(4))
        w.add_particles(water.astype(np.float32))
        w.add_ball(radius, ratio, ball)
        for _ in range(int(cfg["settle_steps"])):
            w.step()
        self._streak, self._reached = 0, False

    def _sample_ball(self, rng, cfg, radius: float, ratio: float) -> np.ndarray:
        """A rest centre with a legal bowl position whose rim clears the ball (see the config)."""
        region, lim = float(cfg["ball_region"]), self.bowl_limit
        need = self.bowl_radius + radius + float(cfg["ball_clearance"])
        for _ in range(1000):
            x, z = rng.uniform(-region, region, 2)
            far = np.array([-math.copysign(lim, x), -math.copysign(lim, z)])
            if np.hypot(far[0] - x, far[1] - z) >= need:
                return np.array([x, self.surface + radius - submerged_depth(radius, ratio), z])
        raise ValueError(f"{self.task_name}.scene: no ball position within ball_region={region} leaves room to "
                         f"lower the bowl beside the ball; widen ball_region or lower ball_clearance")

    def _sample_start(self, rng, cfg) -> np.ndarray:
        yaw = rng.uniform(*cfg["start_yaw"])
        rot = rotvec_to_matrix([0.0, yaw, 0.0])
        tilt = float(cfg["start_tilt"])
        if tilt > 0:
            heading = rng.uniform(0.0, 2 * math.pi)
            rot = rotvec_to_matrix(rng.uniform(0.0, tilt) * np.array([math.cos(heading), 0.0, math.sin(heading)])) @ rot
        off = float(cfg["start_offset"])
        x, z = rng.uniform(-off, off, 2)
        bottom = self.surface + rng.uniform(*cfg["start_height"])
        pose = self.pose_for(rot, (x, bottom + self.bowl_radius, z))
        if not self.legal_pose(pose):
            raise ValueError(f"{self.task_name}.scene: the start pose puts the bowl outside the box "
                             f"(start_offset={off}); lower scene.start_offset")
        return pose

    def observed_objects(self):
        return (tool_id(LADLE), ID_BALL), None

    # --- measures ------------------------------------------------------------------------------
    def measure(self) -> dict:
        b = self.world.ball_position()
        height = float(b[1] - self.surface)
        in_box = bool(abs(b[0]) < self.inner / 2 and abs(b[2]) < self.inner / 2)
        above = in_box and height >= self.success_height
        if self.steps == 0:
            self._streak, self._reached, self._max_height = 0, False, height
        else:
            self._streak = self._streak + 1 if above else 0
            self._reached |= self._streak >= self.success_steps
            self._max_height = max(self._max_height, height)
        c = self.bowl_center()
        return {"success": bool(self._reached), "reward": height, "ball_height": height,
                "max_ball_height": float(self._max_height),
                "ball_in_box": in_box, "ball_streak": int(self._streak),
                "bowl_depth": float(self.surface - (c[1] - self.bowl_radius)),
                "num_particles": int(self.world.num_particles)}

    def state_vector(self) -> np.ndarray:
        """The ladle's pivot (3, m) and orientation (quaternion wxyz, 4), the ball's centre (3, m)."""
        pose = self.tool_pose()
        return np.concatenate([pose[:3, 3], quat_wxyz(pose[:3, :3]), self.world.ball_position()]).astype(np.float32)

    # --- demonstrator --------------------------------------------------------------------------
    def demonstrator(self):
        from .scoop_demonstrator import ScoopDemonstrator
        return ScoopDemonstrator(self, self.config["demonstrator"])


def main(argv=None) -> int:
    from .cli import main as cli_main
    return cli_main("ScoopBall", argv)


if __name__ == "__main__":
    raise SystemExit(main())

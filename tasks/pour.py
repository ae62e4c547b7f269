"""PourWater (3D and 6D): pour the water of a controlled cup into a fixed target cup in +x.

One class for both variants; `configs/tasks/pourwater_3d.yaml` and `pourwater_6d.yaml` differ in
`action_dims` and the random start pose. Scene sampling follows SoftGym's generator (tasks.md):
a water column of n_x x n_y x n_z particles (n_x, n_z in 4..10 spacings, n_y = 3.5 or 4 x
min(n_x, n_z): 224..4000 particles) poured at rest into a cup n * spacing + 0.1 m wide whose
height the water fills to `fill_fraction`; a target n * spacing + 0.07 m wide, 0..0.1 m taller,
`gap` metres away in +x. World frame y-up, metres; tool 0 = controlled cup (pivot: the centre of
its floor, its local origin), tool 1 = target cup.

Command line (see `main`): `python -m tasks.pour --demo [--dof 3|6] [--seed S] [--episodes N]
[--out DIR] [--json]` and `python -m tasks.pour --generate N --dof 3 --out DIR [--seed S]`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluidsim import BoxContainer
from fluidsim.collision import lowest_point, shapes_intersect
from fluidsim.render import ID_FLUID, tool_id
from fluidsim.transforms import make_pose, rotvec_to_matrix, transform_points

from .tool_env import ToolEnv

CONTROLLED, TARGET = 0, 1


@dataclass(frozen=True)
class PourScene:
    """One sampled episode: both cups with their poses and the water lattice (local to the cup)."""

    cup: BoxContainer
    cup_pose: np.ndarray
    target: BoxContainer
    target_pose: np.ndarray
    water_local: np.ndarray          # (N, 3) particle positions in the controlled cup's frame
    column: tuple[int, int, int]     # SoftGym's (n_x, n_y, n_z) water column


def _uniform(rng: np.random.Generator, bounds) -> float:
    lo, hi = float(bounds[0]), float(bounds[1])
    return lo if hi <= lo else float(rng.uniform(lo, hi))


def sample_scene(rng: np.random.Generator, cfg: dict, spacing: float, collision_distance: float,
                 legal=None) -> PourScene:
    """Draw a PourWater scene from the `scene:` config (see pourwater_3d.yaml for each range).

    `legal(cup, pose, target, target_pose)` -> bool vets a 6D start pose (the cups must not touch).
    """
    lo_n, hi_n = (int(v) for v in cfg["footprint_particles"])
    n_x, n_z = (int(rng.integers(lo_n, hi_n + 1)) for _ in range(2))
    factor = float(rng.choice(np.asarray(cfg["column_factors"], float)))
    n_y = int(round(factor * min(n_x, n_z)))
    num_water = n_x * n_y * n_z
    wall = _uniform(rng, cfg["wall"])
    inner_x = n_x * spacing + float(cfg["controlled_margin"])
    inner_z = n_z * spacing + float(cfg["controlled_margin"])
    # The same water as a lattice filling the cavity's footprint (kept clear of the walls).
    c_x = int(np.floor((inner_x - 2 * collision_distance) / spacing))
    c_z = int(np.floor((inner_z - 2 * collision_distance) / spacing))
    layers = max(1, int(round(num_water / (c_x * c_z))))
    water_height = layers * spacing
    height = wall + water_height / _uniform(rng, cfg["fill_fraction"])
    cup = BoxContainer(inner_x, inner_z, height, wall)
    t_height = height + _uniform(rng, cfg["target_extra_height"])
    target = BoxContainer(n_x * spacing + float(cfg["target_margin"]),
                          n_z * spacing + float(cfg["target_margin"]), t_height, wall)
    gap = _uniform(rng, cfg["gap"])
    target_x = cup.outer_half[0] + gap + target.outer_half[0]
    target_pose = make_pose(position=(target_x, 0.0, 0.0))

    axes = [(np.arange(c_x) - (c_x - 1) / 2) * spacing,
            wall + collision_distance + (np.arange(layers) + 0.5) * spacing,
            (np.arange(c_z) - (c_z - 1) / 2) * spacing]
    water_local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    cup_pose = np.eye(4)
    start = cfg.get("start_pose")
    if start:
        rot = (rotvec_to_matrix([0.0, _uniform(rng, start["tilt_y"]), 0.0])
               @ rotvec_to_matrix([_uniform(rng, start["tilt_x"]), 0.0, 0.0]))
        cup_pose = make_pose(rot, (0.0, 0.0, _uniform(rng, start["shift_z"])))
        cup_pose[1, 3] = -lowest_point(cup, cup_pose) + _uniform(rng, start["lift"])
        for _ in range(100):   # back away from the target until the tilted cup clears it
            if legal is None or legal(cup, cup_pose, target, target_pose):
                break
            cup_pose[0, 3] -= 0.01
    return PourScene(cup, cup_pose, target, target_pose, water_local, (n_x, n_y, n_z))


def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, float)
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = np.array([s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


class PourWater(ToolEnv):
    """PourWater-3D / -6D (see the module docstring). Reward: fraction of water in the target."""

    class_names = ("controlled_cup", "target_cup", "water")
    state_size = 22
    pivot_definition = "centre of the controlled cup's floor (its local origin)"
    # the demo command line's per-episode measures (info key, label) and the one it averages
    episode_report = (("fraction_in_target", "in_target"), ("fraction_in_cup", "in_cup"),
                      ("fraction_spilled", "spilled"))
    summary_mean = "fraction_in_target"

    def __init__(self, config: dict, render_mode: str | None = None):
        super().__init__(config, render_mode)
        self.success_fraction = float(config["success_fraction"])
        self.scene: PourScene | None = None
        self._fractions = (0.0, 0.0, 0.0)

    # --- scene ---------------------------------------------------------------------------------
    def build_scene(self, rng: np.random.Generator) -> None:
        cfg = self.config["scene"]
        w = self.world
        for _ in range(int(cfg["settle_attempts"])):
            scene = sample_scene(rng, cfg, w.cfg.spacing, w.cfg.collision_distance, self._cups_clear)
            w.clear()
            self.tool = w.add_tool(scene.cup, scene.cup_pose)
            w.add_tool(scene.target, scene.target_pose)
            w.add_particles(transform_points(scene.cup_pose, scene.water_local).astype(np.float32))
            for _ in range(int(cfg["settle_steps"])):
                w.step()
            if np.all(w.particles_inside(CONTROLLED)):
                self.scene = scene
                self._update_fractions()
                return
        raise RuntimeError(f"{self.task_name}: water left the cup while settling in "
                           f"{cfg['settle_attempts']} sampled scenes; raise scene.settle_steps or lower "
                           "scene.fill_fraction")

    @staticmethod
    def _cups_clear(cup, pose, target, target_pose) -> bool:
        return lowest_point(cup, pose) >= 0 and not shapes_intersect(cup, pose, target, target_pose)

    def observed_objects(self):
        return (tool_id(CONTROLLED), tool_id(TARGET), ID_FLUID), ID_FLUID

    # --- measures ------------------------------------------------------------------------------
    def _update_fractions(self) -> None:
        pos = self.world.particle_positions()
        n = max(1, len(pos))
        in_target = float(np.count_nonzero(self.world.particles_inside(TARGET, pos))) / n
        in_cup = float(np.count_nonzero(self.world.particles_inside(CONTROLLED, pos))) / n
        self._fractions = (in_target, in_cup, max(0.0, 1.0 - in_target - in_cup))

    def measure(self) -> dict:
        self._update_fractions()
        in_target, in_cup, spilled = self._fractions
        return {"success": bool(in_target >= self.success_fraction), "reward": in_target,
                "fraction_in_target": in_target, "fraction_in_cup": in_cup, "fraction_spilled": spilled,
                "num_particles": int(self.world.num_particles)}

    def state_vector(self) -> np.ndarray:
        """Per cup (controlled, then target): centre (3), quaternion wxyz (4), outer size (3),
        fraction of the water inside it (1); 22 numbers."""
        parts = []
        for index, fraction in ((CONTROLLED, self._fractions[1]), (TARGET, self._fractions[0])):
            shape, pose = self.world.tools[index], self.world.tool_pose(index)
            centre = pose[:3, :3] @ np.array([0.0, shape.height / 2, 0.0]) + pose[:3, 3]
            size = shape.outer_half * np.array([2.0, 2.0, 2.0])
            parts += [centre, quat_wxyz(pose[:3, :3]), size, [fraction]]
        return np.concatenate(parts).astype(np.float32)

    # --- demonstrator --------------------------------------------------------------------------
    def demonstrator(self):
        from .pour_demonstrator import PourDemonstrator
        return PourDemonstrator(self, self.config["demonstrator"])


def main(argv=None) -> int:
    from .pour_cli import main as cli_main
    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())

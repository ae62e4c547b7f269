"""The scripted PourWater expert (3D and 6D), acting on the env's ground-truth geometry.

Phases: (6D: undo the start tilt while lifting) -> approach: lift the controlled cup until its
floor clears the target's rim, then carry it in +x until its pouring lip (the top of its +x wall)
is over the target cavity, with a trapezoidal speed profile so the water does not slosh out ->
pour: tilt about the lip (negative rotation about z turns the mouth toward +x) at `tilt_rate`
to `max_tilt`, lowering the lip as the cup body swings clear of the target rim -> hold -> tilt
back to upright about the lip -> rest. After a step the env's collision clipping blocked, the
lip is raised by `nudge_up`. Actions are per-inner-step 6-vector deltas about the pivot, scaled
down as a whole when a component would pass the env's bounds (the motion keeps its shape), and
returned as the env's `action_dims` subset. Metres, radians, world frame y-up.

With `tilt_about: pivot` the cup tilts about its pivot (the centre of its floor), as SoftGym's
expert did. The pivot stays where the approach put it (`_pivot_goal`), raised by the nudges.
"""
from __future__ import annotations

import numpy as np

from fluidsim.transforms import matrix_to_rotvec, rotvec_to_matrix


TILT_CENTRES = ("lip", "pivot")
"""What the pour tilts about (`demonstrator.tilt_about`): the pouring lip, or the cup's pivot."""


class PourDemonstrator:
    """callable(obs, info) -> action; restarts its plan whenever the env is at step 0."""

    def __init__(self, env, cfg: dict):
        if cfg.get("tilt_about") not in TILT_CENTRES:
            raise ValueError(f"demonstrator.tilt_about must be one of {list(TILT_CENTRES)}, "
                             f"got {cfg.get('tilt_about')!r}")
        self.env, self.cfg = env, cfg
        self._episode_key = None

    # --- geometry ------------------------------------------------------------------------------
    def _plan(self) -> None:
        env, cfg = self.env, self.cfg
        cup, target = env.world.tools[0], env.world.tools[1]
        t_pose = env.world.tool_pose(1)
        self.lip_local = np.array([cup.outer_half[0], cup.height, 0.0])
        self.cup_height = cup.height
        # Tilt at which still water reaches the lip: tan = 2 (cavity height - water height) / width.
        spacing = env.world.cfg.spacing
        water_height = env.world.num_particles * spacing ** 3 / (cup.inner_x * cup.inner_z)
        spill = np.arctan2(2 * max(cup.height - cup.wall - water_height, 0.0), cup.inner_x)
        self.slow_from = max(0.0, spill - float(cfg["slow_tilt_margin"]))
        self.rim_y = target.height + float(cfg["clearance"])
        if cfg["tilt_about"] == "lip":
            lip_x = t_pose[0, 3] - target.inner_x / 2 + float(cfg["lip_offset_fraction"]) * target.inner_x
            self.goal = np.array([lip_x - cup.outer_half[0], self.rim_y, t_pose[2, 3]])
        else:
            self.goal = self._pivot_goal(cup, t_pose, spill)
        # Until the floor clears the rim, the cup's +x side stays left of the target's outer wall.
        self.safe_right_x = t_pose[0, 3] - target.outer_half[0] - 0.01
        half = cup.outer_half
        self.corners_local = np.array([[sx * half[0], y, sz * half[2]] for sx in (-1, 1)
                                       for y in (0.0, cup.height) for sz in (-1, 1)])
        self.phase, self.velocity, self.nudge, self.hold_left = "approach", np.zeros(3), 0.0, int(cfg["hold_steps"])
        self.lip_world = None

    def _pivot_goal(self, cup, target_pose: np.ndarray, spill: float) -> np.ndarray:
        """Where the pivot waits while the cup tilts about it: the lip over the target's centre at
        `spill`, the tilt at which still water reaches it, and the cup's lowest corner above the
        rim at every tilt up to that one (past it, a blocked step raises the cup)."""
        half, height = cup.outer_half[0], cup.height
        corners = np.array([[sx * half, y] for sx in (-1, 1) for y in (0.0, height)])
        lowest = 0.0
        for tilt in np.linspace(0.0, spill, 64):
            c, s = np.cos(tilt), np.sin(tilt)        # rotation by -tilt about z, in the xy plane
            lowest = min(lowest, float(np.min(corners[:, 1] * c - corners[:, 0] * s)))
        lip_dx = half * np.cos(spill) + height * np.sin(spill)
        return np.array([target_pose[0, 3] - lip_dx, self.rim_y - lowest, target_pose[2, 3]])

    @staticmethod
    def tilt_of(rotation: np.ndarray) -> float:
        """Tilt toward +x (rad): the angle of the cup's y axis from world y in the xy plane."""
        return float(np.arctan2(rotation[0, 1], rotation[1, 1]))

    def _to_action(self, delta: np.ndarray) -> np.ndarray:
        bound = self.env.bound6
        scale = max(1.0, float(np.max(np.abs(delta) / bound)))
        return (delta / scale)[self.env.action_dims].astype(np.float32)

    # --- phases --------------------------------------------------------------------------------
    def __call__(self, obs, info) -> np.ndarray:
        env = self.env
        key = (id(env.scene), env.world.num_particles)
        if env.steps == 0 or key != self._episode_key:
            self._episode_key = key
            self._plan()
        if info.get("collision_clipped"):
            self.nudge += float(self.cfg["nudge_up"])
        pose = env.tool_pose()
        self._info = info
        delta = (self._hold(pose, info) if self.phase == "hold" else getattr(self, "_" + self.phase)(pose))
        return self._to_action(delta)

    def _approach(self, pose) -> np.ndarray:
        cfg, reps = self.cfg, self.env.action_repeat
        corners = pose[:3, :3] @ self.corners_local.T
        corners = corners.T + pose[:3, 3]
        floor_clear = corners[:, 1].min() >= self.rim_y - 0.5 * float(cfg["clearance"])
        goal = self.goal + [0.0, self.nudge, 0.0]
        pivot = pose[:3, 3]
        if not floor_clear:
            goal[0] = min(goal[0], pivot[0] + self.safe_right_x - corners[:, 0].max())
        error = goal - pivot
        dist = float(np.linalg.norm(error))
        accel, vmax = float(cfg["accel"]), float(cfg["max_speed"])
        speed = min(vmax, np.sqrt(2 * accel * dist / reps), dist / reps)
        desired = error / dist * speed if dist > 1e-9 else np.zeros(3)
        change = desired - self.velocity
        norm = float(np.linalg.norm(change))
        if norm > accel:
            change *= accel / norm
        self.velocity = self.velocity + change
        rot_error = matrix_to_rotvec(pose[:3, :3].T)            # exp(r) R = I
        angle = float(np.linalg.norm(rot_error))
        rate = min(float(cfg["untilt_rate"]), angle / reps)
        rotation = rot_error / angle * rate if angle > 1e-9 else np.zeros(3)
        if (float(np.linalg.norm(self.goal + [0.0, self.nudge, 0.0] - pivot)) < float(cfg["position_tolerance"])
                and angle < 1e-3):
            self.phase = "pour"
            self.lip_world = pose[:3, :3] @ self.lip_local + pivot
            self.velocity[:] = 0.0
            return self._pour(pose)
        return np.concatenate([self.velocity, rotation])

    def _tilt_move(self, pose, next_tilt: float) -> np.ndarray:
        """Delta per inner step that brings the cup to `next_tilt` in one env step: about the lip
        (kept on its path, lowered as the body swings clear of the rim), or about the pivot (kept
        at the approach's goal, raised by the nudges)."""
        reps = self.env.action_repeat
        rot_next = rotvec_to_matrix([0.0, 0.0, -next_tilt])
        if self.cfg["tilt_about"] == "lip":
            lip = self.lip_world.copy()
            lip[1] = self.rim_y + self.nudge + self.cup_height * max(np.cos(next_tilt), 0.0)
            pivot_next = lip - rot_next @ self.lip_local
        else:
            pivot_next = self.goal + [0.0, self.nudge, 0.0]
        rotation = matrix_to_rotvec(rot_next @ pose[:3, :3].T)
        return np.concatenate([(pivot_next - pose[:3, 3]) / reps, rotation / reps])

    def _pour(self, pose) -> np.ndarray:
        cfg, reps = self.cfg, self.env.action_repeat
        tilt = self.tilt_of(pose[:3, :3])
        if tilt >= float(cfg["max_tilt"]) - 1e-3:
            self.phase = "hold"
            return self._hold(pose, self._info)
        rate = float(cfg["fast_tilt_rate"] if tilt < self.slow_from else cfg["tilt_rate"])
        return self._tilt_move(pose, min(tilt + reps * rate, float(cfg["max_tilt"])))

    def _hold(self, pose, info) -> np.ndarray:
        self.hold_left -= 1
        if self.hold_left < 0 or info.get("fraction_in_cup", 1.0) <= float(self.cfg["empty_fraction"]):
            self.phase = "back"
            return self._back(pose)
        return self._tilt_move(pose, self.tilt_of(pose[:3, :3]))

    def _back(self, pose) -> np.ndarray:
        tilt = self.tilt_of(pose[:3, :3])
        if tilt <= 1e-3:
            self.phase = "rest"
            return self._rest(pose)
        return self._tilt_move(pose, max(tilt - self.env.action_repeat * float(self.cfg["tilt_back_rate"]), 0.0))

    def _rest(self, pose) -> np.ndarray:
        return np.zeros(6)

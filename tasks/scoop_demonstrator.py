"""The scripted ScoopBall expert (4D and 6D), acting on the env's ground-truth state.

It steers the bowl (the centre of the sphere the bowl is cut from) and the ladle's orientation
toward targets, one env step at a time; each action is the per-inner-step delta about the pivot
that moves the bowl's centre toward its target at a bounded speed while turning toward the
target orientation at a bounded rate (so a turn about the pivot does not swing the bowl), scaled
down as a whole when a component would pass the env's bounds, returned as the env's
`action_dims` subset. Metres, radians, world frame y-up.

Phases: approach (above the water: to the legal bowl position beside the ball, the one farthest
from it, brought within reach of it; 6D also undoes the start tilt) -> lower (the rim `depth`
below the surface) -> under (the bowl's centre toward the ball, which it keeps tracking) ->
lift (straight up, still under the ball, to `lift_height`) -> hold. Throughout, the ladle turns
about the vertical so that the bowl leads and the handle trails (the heading from the pivot to
the bowl points at the ball), and turns back to its start heading once the ball is lifted. 6D,
"a natural scoop that uses all rotations": while lowering and moving under the ball, the bowl is
also tilted by `tilt` about the horizontal axis across the heading, its leading rim down, and is
levelled again before it lifts.
"""
from __future__ import annotations

import math

import numpy as np

from fluidsim.transforms import matrix_to_rotvec, rotvec_to_matrix

MAX_UNDER_STEPS = 40          # env steps in "under" before lifting anyway
TURN_BEFORE_LOWERING = 0.5    # rad of the turn toward the ball that may be left when lowering starts
CLEARANCE_FROM_LIMIT = 0.001  # m: bowl targets this far inside the walls' limit, so turns have room
LEVEL_FROM = 0.08             # m: 6D, the bowl levels out as it closes in on the ball from here


def yaw_of(rotation: np.ndarray) -> float:
    """Heading (rad about +y) of the ladle: of its local +x axis (pivot -> bowl) in the xz plane."""
    x = rotation[:, 0]
    return float(math.atan2(-x[2], x[0]))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class ScoopDemonstrator:
    """callable(obs, info) -> action; restarts its plan whenever the env is at step 0."""

    def __init__(self, env, cfg: dict):
        self.env, self.cfg = env, cfg
        self.six_dof = any(d in env.action_dims for d in (3, 5))
        self._episode = None

    def _plan(self) -> None:
        env = self.env
        self.phase = "approach"
        self.start_yaw = yaw_of(env.tool_pose()[:3, :3])
        self.under_steps = 0
        self.under_held = 0
        self.heading = self.start_yaw

    # --- control ---------------------------------------------------------------------------------
    def _rotation(self, yaw: float, tilt: float) -> np.ndarray:
        """Heading `yaw` about +y, then `tilt` about the horizontal axis across the heading (leading
        rim down for tilt > 0)."""
        rot = rotvec_to_matrix([0.0, yaw, 0.0])
        heading = rot[:, 0]
        across = np.cross(heading, [0.0, 1.0, 0.0])        # horizontal, right of the heading
        return rotvec_to_matrix(-tilt * across) @ rot if tilt else rot

    def _toward(self, yaw: float, tilt: float) -> np.ndarray:
        """The orientation one env step's turn closer to (heading `yaw`, `tilt`): the heading is
        stepped by at most turn_rate x action_repeat the short way round, so the rotation asked for
        never comes near pi (where its axis is ambiguous)."""
        reps, rate = self.env.action_repeat, float(self.cfg["turn_rate"])
        current = yaw_of(self.env.tool_pose()[:3, :3])
        step = float(np.clip(_wrap(yaw - current), -rate * reps, rate * reps))
        return self._rotation(current + step, tilt)

    def _move(self, target_center, target_rot, speed: float) -> np.ndarray:
        """6-vector delta per inner step toward (bowl centre, rotation); bounded speed and turn rate.

        The same delta is applied `action_repeat` times about the moving pivot p: after k inner
        steps the bowl's centre is p + k t + exp(k r) (c - p), so t is solved for the centre to be
        where it is asked for at the end of the env step."""
        env, reps = self.env, self.env.action_repeat
        pose = env.tool_pose()
        rot, pivot = pose[:3, :3], pose[:3, 3]
        c = env.bowl_center(pose)
        target = np.asarray(target_center, float).copy()
        lim = env.bowl_limit - CLEARANCE_FROM_LIMIT
        target[[0, 2]] = np.clip(target[[0, 2]], -lim, lim)
        err = target - c
        dist = float(np.linalg.norm(err))
        v = err if dist <= speed * reps else err * (speed * reps / dist)
        r = matrix_to_rotvec(target_rot @ rot.T)
        angle = float(np.linalg.norm(r))
        rate = float(self.cfg["turn_rate"])
        r = r if angle <= rate * reps else r * (rate * reps / angle)
        if not self.six_dof:
            r = np.array([0.0, r[1], 0.0])
        t = (c + v - pivot - rotvec_to_matrix(r) @ (c - pivot)) / reps
        delta = np.concatenate([t, r / reps])
        scale = max(1.0, float(np.max(np.abs(delta) / env.bound6)))
        return delta / scale

    def _to_action(self, delta: np.ndarray) -> np.ndarray:
        return delta[self.env.action_dims].astype(np.float32)

    # --- phases --------------------------------------------------------------------------------
    def __call__(self, obs, info) -> np.ndarray:
        env = self.env
        key = id(env.world) , env.world.num_particles, float(env.surface)
        if env.steps == 0 or key != self._episode:
            self._episode = key
            self._plan()
        return self._to_action(self._act())

    def _clip_xz(self, p) -> np.ndarray:
        lim = self.env.bowl_limit
        return np.clip(np.asarray(p, float), -lim, lim)

    def _act(self) -> np.ndarray:
        env, cfg = self.env, self.cfg
        ball = env.world.ball_position()
        c = env.bowl_center()
        surface, R = env.surface, env.bowl_radius
        to_ball = ball[[0, 2]] - c[[0, 2]]
        dist = float(np.linalg.norm(to_ball))
        if dist > 0.02 and self.phase in ("approach", "lower", "under"):
            self.heading = math.atan2(-to_ball[1], to_ball[0])
        tilt = float(cfg["tilt"]) if self.six_dof else 0.0
        scoop_y = surface - float(cfg["depth"])           # bowl centre (= rim plane) while scooping
        tol = float(cfg["position_tolerance"])
        if self.phase == "approach":
            spot = self._descent_spot(ball)
            target = np.array([spot[0], surface + R + 0.03, spot[1]])
            target[1] = max(target[1], c[1])
            rot = self._toward(self.heading, 0.0)
            # lowering may start before the turn ends: the bowl is still above the water then
            done = (np.linalg.norm(target[[0, 2]] - c[[0, 2]]) < tol and
                    np.linalg.norm(matrix_to_rotvec(rot @ env.tool_pose()[:3, :3].T)) < TURN_BEFORE_LOWERING)
            if done:
                self.phase = "lower"
            else:
                return self._move(target, rot, float(cfg["speed"]) * 1.3)
        if self.phase == "lower":
            spot = self._descent_spot(ball)
            target = np.array([spot[0], scoop_y, spot[1]])
            if c[1] - scoop_y < tol:
                self.phase = "under"
            else:
                return self._move(target, self._toward(self.heading, tilt), float(cfg["lower_speed"]))
        if self.phase == "under":
            self.under_steps += 1
            goal = self._clip_xz(ball[[0, 2]])
            reached = np.linalg.norm(goal - c[[0, 2]]) < tol
            inner = R - env.ladle_spec.thickness
            under = dist < float(cfg["under_tolerance"]) or (reached and dist < inner - 0.03)
            self.under_held = self.under_held + 1 if under else 0
            # under the ball for `dwell_steps` env steps (the water the bowl pushed comes to rest)
            if self.under_held > int(cfg["dwell_steps"]) or self.under_steps > MAX_UNDER_STEPS:
                self.phase = "lift"
            else:
                target = np.array([goal[0], scoop_y, goal[1]])
                tilt *= float(np.clip((dist - float(cfg["under_tolerance"])) / LEVEL_FROM, 0.0, 1.0))
                # slowing down toward the ball, so that the bowl's bow wave does not push it on
                speed = min(float(cfg["speed"]), max(dist / (2 * env.action_repeat), 0.0005))
                return self._move(target, self._toward(self.heading, tilt), speed)
        if self.phase == "lift":
            top = surface + float(cfg["lift_height"])
            level = self._toward(yaw_of(env.tool_pose()[:3, :3]), 0.0)
            cur_tilt = np.linalg.norm(matrix_to_rotvec(level @ env.tool_pose()[:3, :3].T))
            if cfg["track_lift"]:     # under the ball while the rim is in the water
                in_water = c[1] < surface + float(cfg["slow_lift_until"])
            else:                     # under the ball while it is below the rim (near the surface)
                in_water = ball[1] < c[1] + 0.02 and c[1] < surface + 0.05
            goal = self._clip_xz(ball[[0, 2]]) if in_water else c[[0, 2]]
            if cur_tilt > 0.05:                               # 6D: level the bowl first, under the ball
                return self._move(np.array([goal[0], c[1], goal[1]]), level, float(cfg["speed"]))
            yaw = self.start_yaw if c[1] > surface + 0.05 else self.heading
            if c[1] >= top - tol:
                self.phase = "hold"
            else:
                # slowly while the rim comes out of the water: the water in the bowl stays calm
                slow = c[1] < surface + float(cfg["slow_lift_until"])
                speed = float(cfg["slow_lift_speed"] if slow else cfg["lift_speed"])
                return self._move(np.array([goal[0], top, goal[1]]), self._toward(yaw, 0.0), speed)
        # hold: finish turning back, stay put
        return self._move(c, self._toward(self.start_yaw, 0.0), float(cfg["speed"]))

    def _descent_spot(self, ball) -> np.ndarray:
        """Where to lower the bowl (x, z): on the line from the legal position farthest from the
        ball toward the ball, as close to it as leaves the rim `clearance` from the ball."""
        env = self.env
        lim = env.bowl_limit
        b = ball[[0, 2]]
        far = np.array([-math.copysign(lim, b[0]), -math.copysign(lim, b[1])])
        need = env.bowl_radius + env.world.ball_radius + 0.01
        gap = float(np.linalg.norm(b - far))
        if gap <= need:
            return far
        return far + (b - far) * (1.0 - need / gap)

"""`python -m tools.bench render`: depth + ids + point cloud per frame at 128x128 and 256x256.

Scene: a cup holding ~5k particles of water and a target cup, seen by the SoftGym PourWater
camera (position (1.2, 1.5, 0.1), yaw 0.45 pi, pitch -65 deg, 45 deg vertical FOV). A frame is
`Renderer.render(camera, rgb=False)` plus `build_cloud` (cups and water from pixels, 2000
points; variants: image only, with RGB, ground-truth water, ground-truth water + FPS). Times are
medians over repetitions after a warm-up (kernels compiled), in ms.
Target (issue 3): render_ms_128 <= 10 with 5k particles.

`fluid_frame_ms_640x480`: one liquid-style video frame (`Renderer.video_frame`, fluidsim.liquid)
at 640x480 through PourWater's video camera, of a cup holding ~4000 particles (a 14 x 14 x 20
block, ScoopBall's count) beside an empty target cup, with a falling column of water between
them. Target (issue 20): <= 40 ms.
"""
from __future__ import annotations

import math
import statistics
import time

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--reps", type=int, default=30, help="timed frames per resolution")
    parser.add_argument("--arch", default=None, help="Taichi arch (default: SimConfig's)")


def _scene():
    from fluidsim.config import SimConfig
    from fluidsim.shapes import BoxContainer
    from fluidsim.transforms import make_pose
    from fluidsim.world import World

    world = World(SimConfig())
    world.add_tool(BoxContainer(0.30, 0.30, 0.45, 0.02), make_pose(position=(0.5, 0.0, 0.0)))
    world.add_tool(BoxContainer(0.20, 0.20, 0.40, 0.02), make_pose(position=(0.05, 0.0, 0.0)))
    world.add_fluid_block((0.35, 0.02, -0.15), (0.65, 0.40, 0.15))
    return world


def _liquid_scene():
    """The liquid frame's world and PourWater's video camera (640x480)."""
    import tasks
    from fluidsim.config import SimConfig
    from fluidsim.shapes import BoxContainer
    from fluidsim.transforms import make_pose
    from fluidsim.world import World
    from tasks.observation import make_video_camera

    world = World(SimConfig(max_particles=5000, domain_lo=(-0.6, 0.0, -0.6), domain_hi=(1.4, 1.6, 0.6)))
    s = world.cfg.spacing
    world.add_tool(BoxContainer(0.28, 0.28, 0.50, 0.02), make_pose(position=(0.0, 0.0, 0.0)))
    world.add_tool(BoxContainer(0.24, 0.24, 0.56, 0.03), make_pose(position=(0.45, 0.0, 0.0)))
    lo = np.array([-7.0 * s, 0.02, -7.0 * s])
    world.add_fluid_block(lo, lo + s * np.array([14, 20, 14]))                       # 14 x 14 x 20
    lo = np.array([0.45 - 1.5 * s, 0.6, -1.5 * s])
    world.add_fluid_block(lo, lo + s * np.array([3, 10, 3]))                         # the stream
    camera, _ = make_video_camera(tasks.task_config("PourWater-3D")["observation"])
    return world, camera.resized(640, 480)


def _time(fn, reps: int) -> float:
    fn()  # warm-up: compile, caches
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def run(args) -> dict:
    if getattr(args, "arch", None):
        import os
        os.environ["FLUIDSIM_ARCH"] = args.arch
    from fluidsim.camera import Camera
    from fluidsim.pointcloud import CloudSpec, build_cloud
    from fluidsim.render import ID_FLUID, renderer_for, tool_id

    reps = 5 if args.quick else max(1, args.reps)
    world = _scene()
    renderer = renderer_for(world, 256, 256)
    spec = CloudSpec(objects=(tool_id(0), tool_id(1), ID_FLUID))
    spec_gt = CloudSpec(objects=(tool_id(0), tool_id(1), ID_FLUID), water_from_particles=True)
    spec_fps = CloudSpec(objects=(tool_id(0), tool_id(1), ID_FLUID), water_from_particles=True, sampling="fps")
    out: dict = {"render_particles": int(world.num_particles)}
    timed = []  # (key, fn); every fn is warmed up before any is timed, so order does not matter
    for res in (128, 256):
        cam = Camera.from_angles((1.2, 1.5, 0.1), 0.45 * math.pi, math.radians(-65.0), 45.0, res, res)
        rng = np.random.default_rng(0)

        def frame(rgb=False, s=spec, cam=cam, rng=rng):
            f = renderer.render(cam, rgb=rgb)
            return build_cloud(f, s, rng, world=world)

        timed += [(f"render_ms_{res}", frame),
                  (f"render_image_only_ms_{res}", lambda cam=cam: renderer.render(cam, rgb=False)),
                  (f"render_rgb_ms_{res}", lambda frame=frame: frame(rgb=True)),
                  (f"render_gt_water_ms_{res}", lambda frame=frame: frame(s=spec_gt)),
                  (f"render_gt_water_fps_ms_{res}", lambda frame=frame: frame(s=spec_fps))]
        f = renderer.render(cam, rgb=False)
        out[f"render_fluid_pixels_{res}"] = int(np.sum(f.ids == ID_FLUID))
        out[f"render_cloud_points_{res}"] = len(build_cloud(f, spec, rng))
    for _, fn in timed:
        for _ in range(3):
            fn()
    for key, fn in timed:
        out[key] = round(_time(fn, reps), 3)
    liquid_world, video = _liquid_scene()
    liquid = renderer_for(liquid_world, video.width, video.height)
    out["fluid_frame_particles"] = int(liquid_world.num_particles)
    out["fluid_frame_ms_640x480"] = round(_time(lambda: liquid.video_frame(video, "liquid"), reps), 3)
    for key in sorted(out):
        print(f"{key:32s} {out[key]}")
    ok = out["render_ms_128"] <= 10.0
    print(f"target render_ms_128 <= 10 ms: {'met' if ok else 'NOT met'}")
    ok = out["fluid_frame_ms_640x480"] <= 40.0
    print(f"target fluid_frame_ms_640x480 <= 40 ms: {'met' if ok else 'NOT met'}")
    return out

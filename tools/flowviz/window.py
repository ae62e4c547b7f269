"""The interactive Open3D window of the flow visualizer: one scene at a time, stepped by keys."""
from __future__ import annotations

import os
import sys

from .render import open3d_geometries
from .scene import LAYER_COLOR_NAMES, FlowvizError

KEY_RIGHT, KEY_LEFT = 262, 263      # GLFW key codes of the arrow keys
POINT_SIZE_PX = 4.0


def has_display() -> bool:
    """Whether a window can open here (on Linux: an X11 or Wayland display is set)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def show_window(scene_at, t0: int, scale_for) -> None:
    """Open3D window on scene_at(t) (a FlowScene, scaled by scale_for) from step t0;
    N / right = next step, P / left = previous, Q / Esc = quit."""
    import open3d as o3d
    state = {"t": t0}
    first = scale_for(scene_at(t0))
    vis = o3d.visualization.VisualizerWithKeyCallback()
    if not vis.create_window(f"flowviz - {first.title} - arrows x {first.scale:g} (N/P: step, Q: quit)", 1280, 900):
        raise FlowvizError("cannot open a window (no usable display); use --png FILE, --ply FILE or --html FILE")

    def show(scene, reset):
        vis.clear_geometries()
        for _, g, _ in open3d_geometries(scene):
            vis.add_geometry(g, reset_bounding_box=reset)
        print(f"[flowviz] {scene.title}; arrows x {scene.scale:g}; " +
              ", ".join(f"{lay.label}: {LAYER_COLOR_NAMES.get(lay.name, '')}" for lay in scene.layers), flush=True)

    def move(delta):
        def callback(_vis):
            try:
                scene = scale_for(scene_at(max(0, state["t"] + delta)))
            except FlowvizError as e:
                print(f"[flowviz] {e}", flush=True)
                return False
            state["t"] = scene.step          # a rollout that ended stays at its last step
            show(scene, False)
            return True
        return callback

    show(first, True)
    vis.get_render_option().point_size = POINT_SIZE_PX
    for key in (ord("N"), KEY_RIGHT):
        vis.register_key_callback(key, move(+1))
    for key in (ord("P"), KEY_LEFT):
        vis.register_key_callback(key, move(-1))
    vis.register_key_callback(ord("Q"), lambda v: v.close() or False)
    vis.run()
    vis.destroy_window()

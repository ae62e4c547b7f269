"""The flow visualizer: a segmented point cloud with tool flow arrows, from a dataset or a policy.

    python -m tools.flowviz --data DIR --episode E --step T [--png FILE] [--ply FILE] [--html FILE]
    python -m tools.flowviz --checkpoint PATH [--seed S] [--step T] [...]       # live policy rollout
    python -m tools.flowviz --data DIR --episode E --step T --checkpoint PATH     # policy on a demo step

Dataset mode shows the ground-truth flow of the tool points (class 0) under the step's executed
action about its pivot (`fluidsim.pointcloud.tool_flow`; docs/interfaces.md). With a checkpoint it
shows the flow the network predicts before the SVD and the flow the SVD's rigid transform induces,
in two colours (plus the ground truth when the step comes from a dataset). Flows are per inner step
(metres); every arrow is drawn from p to p + scale * flow, one scale for all arrows, shown in the
legend / title / file names (`--scale S`, default: a round number that makes the longest arrow
~15 % of the scene). Points are coloured by class (tasks.overlay.CLASS_COLORS).

Outputs: `--png` renders offscreen with Open3D (in a child process, so a broken GPU/EGL stack
cannot take this process down; if it fails, the 2-D overlay of tasks.overlay draws the same view
and says so; `--renderer numpy` asks for that one directly); `--ply` writes the points and one line
set per flow (`FILE` and `FILE-stem.<flow>_x<scale>.ply`, one segment per tool point); `--html` an
interactive Plotly page (a rollout: one frame per step with a slider). With none of them an Open3D
window opens (needs a display): N / right arrow = next step, P / left arrow = previous step,
Q / Esc = quit.

Modules: scene (what is shown), data (datasets, checkpoints, rollouts -> scenes), render (camera,
PNG renderers, legend), export (PLY, HTML), window (the interactive window), cli (the flags).
"""
from .cli import main, run
from .data import (PolicyRollout, data_scene, dataset_step, ground_truth_layer, load_checkpoint, load_payload,
                   open_dataset, policy_layers)
from .export import layer_ply_path, write_html, write_ply
from .render import (DEFAULT_VIEW, FOV_DEG, legend_lines, open3d_geometries, render_overlay, render_png,
                     stamp_legend, view_camera)
from .scene import LAYER_COLOR_NAMES, LAYER_LABELS, TOOL_CLASS, FlowLayer, FlowScene, FlowvizError
from .window import has_display, show_window

__all__ = [
    "main", "run",
    "FlowvizError", "FlowLayer", "FlowScene", "TOOL_CLASS", "LAYER_LABELS", "LAYER_COLOR_NAMES",
    "open_dataset", "dataset_step", "ground_truth_layer", "policy_layers", "load_payload", "load_checkpoint",
    "data_scene", "PolicyRollout",
    "view_camera", "legend_lines", "stamp_legend", "open3d_geometries", "render_overlay", "render_png",
    "DEFAULT_VIEW", "FOV_DEG",
    "write_ply", "write_html", "layer_ply_path",
    "has_display", "show_window",
]

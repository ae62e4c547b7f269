"""Files of a FlowScene for other viewers: PLY (points and one line set per flow layer) and a
self-contained interactive Plotly page (one scene, or a slider over the steps of a rollout)."""
from __future__ import annotations

import os
import sys

import numpy as np

from tasks.overlay import class_colors

from .render import open3d_geometries
from .scene import FlowLayer, FlowScene, FlowvizError


def layer_ply_path(path: str, layer: FlowLayer, scale: float) -> str:
    """Where `write_ply` puts a layer's line set: FILE-stem.<layer>_x<scale>.ply."""
    stem = path[:-4] if path.lower().endswith(".ply") else path
    return f"{stem}.{layer.name}_x{scale:g}.ply"


def write_ply(scene: FlowScene, path: str) -> list:
    """The coloured points to `path`, each flow layer's line set (one segment per tool point, from
    p to p + scale * flow) to `layer_ply_path`; -> the paths written."""
    import open3d as o3d
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    geoms = dict((name, g) for name, g, _ in open3d_geometries(scene))
    written = []
    if not o3d.io.write_point_cloud(path, geoms["points"]):
        raise FlowvizError(f"{path}: Open3D could not write the point cloud")
    written.append(path)
    for lay in scene.layers:
        p = layer_ply_path(path, lay, scene.scale)
        if len(lay.points) == 0:    # Open3D cannot write an empty line set
            print(f"[flowviz] no tool points in this step: no {lay.name} line set written", file=sys.stderr)
            continue
        if not o3d.io.write_line_set(p, geoms[lay.name]):
            raise FlowvizError(f"{p}: Open3D could not write the line set")
        written.append(p)
    return written


def _rgb(color) -> str:
    return "rgb({},{},{})".format(*(int(c) for c in color))


def _traces(scene: FlowScene) -> list:
    """Plotly traces: one marker set per class, and per flow layer its segments and their tips."""
    import plotly.graph_objects as go
    out = []
    classes = np.asarray(scene.classes)
    for c in sorted(set(classes.tolist())):
        p = scene.points[classes == c]
        out.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=scene.class_label(c),
                                marker=dict(size=2, color=_rgb(class_colors([c])[0]))))
    for lay in scene.layers:
        ends = lay.points + scene.scale * lay.flow
        seg = np.full((3 * len(ends), 3), np.nan).astype(object)
        seg[0::3], seg[1::3], seg[2::3] = lay.points, ends, None      # None breaks the line between arrows
        rgb = _rgb(lay.color)
        out.append(go.Scatter3d(x=seg[:, 0], y=seg[:, 1], z=seg[:, 2], mode="lines", legendgroup=lay.name,
                                line=dict(color=rgb, width=3), name=f"{lay.label} x{scene.scale:g}"))
        out.append(go.Scatter3d(x=ends[:, 0], y=ends[:, 1], z=ends[:, 2], mode="markers", showlegend=False,
                                marker=dict(size=2.5, color=rgb), legendgroup=lay.name, name=f"{lay.name} tips"))
    return out


def _title(scene: FlowScene) -> str:
    return f"{scene.title} — arrows: flow per inner step x {scene.scale:g}"


def write_html(scenes: list, path: str) -> str:
    """An interactive Plotly page of one scene, or of several (a slider over their steps)."""
    import plotly.graph_objects as go
    fig = go.Figure(data=_traces(scenes[0]))
    fig.update_layout(title=_title(scenes[0]), legend=dict(itemsizing="constant"),
                      scene=dict(aspectmode="data", camera=dict(up=dict(x=0, y=1, z=0))))
    if len(scenes) > 1:
        fig.frames = [go.Frame(data=_traces(s), name=str(s.step), layout=dict(title=_title(s))) for s in scenes]
        animate = dict(mode="immediate", frame=dict(duration=0, redraw=True))
        fig.update_layout(sliders=[dict(active=0, currentvalue=dict(prefix="step "), steps=[
            dict(label=str(s.step), method="animate", args=[[str(s.step)], animate]) for s in scenes])])
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.write_html(path, include_plotlyjs=True)   # self-contained: opens without internet
    return path

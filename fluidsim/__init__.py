"""fluidsim: Position Based Fluids in Taichi, with rigid SDF tools, a floating ball and a depth camera.

World frame y-up, metres, seconds, floor at y = 0. Build a scene with `World` (configured by
`SimConfig`), look at it with a `Camera` through a `Renderer`, and turn the images into segmented
point clouds with `build_cloud` / `observe`.
"""
from .camera import Camera
from .config import SimConfig
from .pointcloud import (CloudSpec, EmptyToolError, PointCloud, build_cloud, farthest_point_indices, observe,
                         subsample_indices, tool_flow)
from .render import (BACKGROUND_DEPTH, ID_BACKGROUND, ID_BALL, ID_FLOOR, ID_FLUID, ID_TOOL0, Frame, Renderer,
                     object_name, renderer_for, tool_id)
from .shapes import Box, BoxContainer, MeshSDF, Shape, Sphere
from .transforms import apply_delta, delta_motion, make_pose, matrix_to_rotvec, rotvec_to_matrix
from .world import World

__all__ = [
    "World", "SimConfig", "Shape", "Box", "BoxContainer", "Sphere", "MeshSDF",
    "Camera", "Renderer", "renderer_for", "Frame", "tool_id", "object_name",
    "ID_BACKGROUND", "ID_FLOOR", "ID_FLUID", "ID_BALL", "ID_TOOL0", "BACKGROUND_DEPTH",
    "CloudSpec", "PointCloud", "EmptyToolError", "build_cloud", "observe", "tool_flow",
    "subsample_indices", "farthest_point_indices",
    "apply_delta", "delta_motion", "make_pose", "rotvec_to_matrix", "matrix_to_rotvec",
]

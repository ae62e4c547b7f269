"""fluidsim: Position Based Fluids in Taichi, with rigid SDF tools, a floating ball and a depth camera.

World frame y-up, metres, seconds, floor at y = 0. See `World` and `SimConfig`.
"""
from .config import SimConfig
from .shapes import Box, BoxContainer, MeshSDF, Shape, Sphere
from .transforms import apply_delta, make_pose, rotvec_to_matrix, matrix_to_rotvec
from .world import World

__all__ = ["World", "SimConfig", "Shape", "Box", "BoxContainer", "Sphere", "MeshSDF",
           "apply_delta", "make_pose", "rotvec_to_matrix", "matrix_to_rotvec"]

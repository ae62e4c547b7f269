"""tfn: ToolFlowNet (Seita et al., CoRL 2022) and its baselines, learnt from segmented point clouds.

Layers: pointops (sampling, neighbours) -> modules (PointNet++ parts; fused: their fast paths
through the native kernels) -> networks -> svd / losses -> policies (methods by name) -> train /
evaluate (config + workspace). Units: metres, radians,
world frame y up; actions in the convention of docs/interfaces.md.
"""
import os

# Threads that wait at OpenMP barriers sleep instead of spinning: on a machine shared with other
# work (the simulator's threads, other processes) a spinning torch thread steals the cores the
# others need. A short spin first (GOMP_SPINCOUNT) saves the sleep and wake-up between the ~100
# small ops of one act(). Figures: docs/performance.md. Only effective if tfn is imported before
# torch initialises OpenMP; set the variables yourself to override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("GOMP_SPINCOUNT", "10000")

from .networks import Hierarchy, PointNet2Classification, PointNet2Segmentation
from .policies import (METHODS, DirectVectorPolicy, Policy, PolicyConfig, TaskSpec, ToolFlowNetPolicy,
                       build_policy, register_method)
from .svd import weighted_procrustes

ToolFlowNet = ToolFlowNetPolicy
PCLDirectVector = DirectVectorPolicy

__all__ = ["ToolFlowNet", "PCLDirectVector", "ToolFlowNetPolicy", "DirectVectorPolicy", "Policy",
           "PolicyConfig", "TaskSpec", "METHODS", "build_policy", "register_method",
           "PointNet2Segmentation", "PointNet2Classification", "Hierarchy", "weighted_procrustes"]

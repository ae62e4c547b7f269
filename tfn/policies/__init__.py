"""Policies (methods) by name; importing this package registers the built-in ones."""
from .base import METHODS, Policy, PolicyConfig, TaskSpec, register_method
from .dense_transformation import DenseTransformationPolicy
from .direct_vector import DirectVectorPolicy
from .toolflownet import ToolFlowNetPolicy


def build_policy(cfg: PolicyConfig, spec: TaskSpec) -> Policy:
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; registered: {sorted(METHODS)}")
    return METHODS[cfg.method](cfg, spec)


__all__ = ["METHODS", "Policy", "PolicyConfig", "TaskSpec", "register_method", "build_policy",
           "ToolFlowNetPolicy", "DirectVectorPolicy", "DenseTransformationPolicy"]

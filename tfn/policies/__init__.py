"""Policies (methods) by name; importing this package registers the built-in ones."""
from .base import METHODS, Policy, PolicyConfig, TaskSpec, register_method
from .dense_transformation import DenseTransformationPolicy
from .direct_vector import DirectVectorPolicy
from .image_direct_vector import IMAGE_VARIANTS, ImageDirectVectorPolicy, image_channels
from .toolflownet import ToolFlowNetPolicy


def policy_class(cfg: PolicyConfig) -> type[Policy]:
    """The class that builds `cfg`: the registered method's, or its image variant for an image
    `input` (IMAGE_VARIANTS); ValueError naming an unknown method or input."""
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; registered: {sorted(METHODS)}")
    if not image_channels(cfg):
        return METHODS[cfg.method]
    if cfg.method not in IMAGE_VARIANTS:
        raise ValueError(f"method {cfg.method!r} takes point clouds only (policy.input: cloud); image inputs "
                         f"({cfg.input!r}) are for {sorted(IMAGE_VARIANTS)}")
    return IMAGE_VARIANTS[cfg.method]


def build_policy(cfg: PolicyConfig, spec: TaskSpec) -> Policy:
    return policy_class(cfg)(cfg, spec)


__all__ = ["METHODS", "Policy", "PolicyConfig", "TaskSpec", "register_method", "build_policy", "policy_class",
           "ToolFlowNetPolicy", "DirectVectorPolicy", "DenseTransformationPolicy", "ImageDirectVectorPolicy",
           "IMAGE_VARIANTS", "image_channels"]

"""What the flow visualizer shows: one step's segmented cloud and its flow layers, at one arrow scale.

Points and flows are world-frame metres; a flow is the displacement of a tool point over one inner
step. Every arrow is drawn from p to p + scale * flow, one scale for all layers of a scene.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasks.overlay import FLOW_COLORS, nice_scale

TOOL_CLASS = 0
LAYER_LABELS = {"ground_truth": "ground-truth flow", "predicted": "predicted flow (before SVD)",
                "svd": "flow of the SVD's transform", "action": "flow of the predicted action"}
LAYER_COLOR_NAMES = {"ground_truth": "magenta", "predicted": "green", "svd": "black", "action": "black"}


class FlowvizError(Exception):
    """Bad input; the message says what to do instead."""


@dataclass
class FlowLayer:
    """Arrows of one kind: from `points` (K, 3) along `flow` (K, 3), world metres per inner step."""
    name: str                       # key of FLOW_COLORS / LAYER_LABELS
    points: np.ndarray
    flow: np.ndarray

    @property
    def color(self) -> tuple:
        """RGB 0-255; a layer without its own colour (the action's flow) is drawn like the SVD's."""
        return FLOW_COLORS.get(self.name, FLOW_COLORS["svd"])

    @property
    def label(self) -> str:
        return LAYER_LABELS.get(self.name, self.name)


@dataclass
class FlowScene:
    """One step to show: the cloud (M, 3) with classes (M,), its flow layers and the arrow scale."""
    points: np.ndarray
    classes: np.ndarray
    class_names: list
    layers: list = field(default_factory=list)
    title: str = ""
    scale: float = 1.0
    step: int = 0

    def arrow_ends(self) -> np.ndarray:
        """The cloud and every arrow's end (N, 3): what a view of the scene must frame."""
        ends = [lay.points + self.scale * lay.flow for lay in self.layers]
        return np.concatenate([self.points] + ends) if ends else self.points

    def auto_scale(self) -> float:
        """nice_scale over every layer's longest flow and the cloud's extent."""
        longest = max([float(np.linalg.norm(l.flow, axis=1).max()) for l in self.layers if len(l.flow)],
                      default=0.0)
        extent = float(np.ptp(self.points, axis=0).max()) if len(self.points) else 0.0
        return nice_scale(longest, extent)

    def class_label(self, c: int) -> str:
        """"class c: name", the name from class_names or "class c" beyond them."""
        name = self.class_names[c] if c < len(self.class_names) else f"class {c}"
        return f"class {c}: {name}"


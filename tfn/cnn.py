"""The CNN of the image baselines: an image (B, C, S, S) -> a vector (B, out_dim).

The layout is the one the paper's appendix prints for its image Direct Vector baselines (after
the pixel encoder of SAC/CURL): four 3x3 convolutions of 16 filters, the first with stride 2, each
followed by a ReLU; a linear layer to a 100-wide feature with LayerNorm and tanh; then a trunk of
two 256-wide ReLU layers and a linear output. At the paper's 100x100 input this is 3.0M
parameters, almost all of them in the linear layer after the convolutions, whose width grows with
the image area.
"""
from __future__ import annotations

import torch
from torch import nn


def conv_output_side(side: int, convs: int) -> int:
    """Side of the last feature map for a `side`-pixel input: (side - 3) // 2 + 1, then -2 per conv."""
    return (side - 3) // 2 + 1 - 2 * (convs - 1)


class ImageRegressor(nn.Module):
    """CNN encoder + MLP trunk (see the module docstring).

    Args:
        in_channels: input channels C.
        side: input height = width S in pixels (the linear layer is sized for it).
        out_dim: output width.
        filters, convs: convolution width and count; feature_dim: the LayerNorm feature; hidden:
            the trunk's width.

    `compute_dtype` (set by tfn.policies' set_compute_dtype): bfloat16 runs the layers under
    autocast; parameters and the output stay float32.
    """

    def __init__(self, in_channels: int, side: int, out_dim: int = 6, filters: int = 16, convs: int = 4,
                 feature_dim: int = 100, hidden: int = 256):
        super().__init__()
        last = conv_output_side(int(side), int(convs))
        if last < 1:
            smallest = next(s for s in range(3, 4096) if conv_output_side(s, convs) >= 1)
            raise ValueError(f"images of {side}x{side} pixels are too small for {convs} 3x3 convolutions "
                             f"(at least {smallest}x{smallest})")
        if in_channels < 1:
            raise ValueError(f"the CNN needs at least one input channel, got {in_channels}")
        self.in_channels, self.side = int(in_channels), int(side)
        layers = [nn.Conv2d(in_channels, filters, 3, stride=2)]
        layers += [nn.Conv2d(filters, filters, 3, stride=1) for _ in range(convs - 1)]
        self.convs = nn.ModuleList(layers)
        self.fc = nn.Linear(filters * last * last, feature_dim)
        self.ln = nn.LayerNorm(feature_dim)
        self.trunk = nn.Sequential(nn.Linear(feature_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                   nn.Linear(hidden, out_dim))
        self.compute_dtype = torch.float32

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, C, S, S) float -> (B, out_dim) float32."""
        if images.ndim != 4 or images.shape[1] != self.in_channels or tuple(images.shape[2:]) != (self.side,) * 2:
            raise ValueError(f"the CNN takes (B, {self.in_channels}, {self.side}, {self.side}) images, "
                             f"got {tuple(images.shape)}")
        low = self.compute_dtype != torch.float32
        with torch.autocast(images.device.type, dtype=self.compute_dtype, enabled=low):
            h = images
            for conv in self.convs:
                h = torch.relu(conv(h))
            h = torch.tanh(self.ln(self.fc(h.flatten(1))))
            return self.trunk(h).float()

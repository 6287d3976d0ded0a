"""MERF's tiny deferred (view-dependence) MLP, evaluated once per pixel.

Input, 34 values in MERF's order (docs/design.md §6.4, docs/format.md §4): the diffuse RGB
composited with the background (3), the 4 accumulated specular features, the unit view direction
x, y, z, then sin(2^k d) for k = 0..3 ordered by k then component (12), then the same with cos,
computed as sin(. + pi/2) (12).
Layers 34 -> 16 ReLU -> 16 ReLU -> 3 sigmoid; the final colour is diffuse **plus** the output.

``export_weights`` writes the layers as MERF's ``scene_params.json`` keys: ``{i}_weights`` laid out
[in][out] (y = x W + b) and ``{i}_bias``.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

N_FEATURES = 4
DIR_DEGREE = 4
N_INPUTS = 3 + N_FEATURES + 3 + 2 * 3 * DIR_DEGREE  # 34

__all__ = ["encode_direction", "DeferredMLP", "N_INPUTS"]


def encode_direction(d: torch.Tensor, degree: int = DIR_DEGREE) -> torch.Tensor:
    """(N, 3) unit directions -> (N, 3 + 6 * degree): [d, sin(2^k d) k-major, cos(2^k d) k-major]."""
    scales = 2.0 ** torch.arange(degree, dtype=d.dtype, device=d.device)
    xb = (d[:, None, :] * scales[:, None]).reshape(d.shape[0], -1)  # ordered by k, then component
    four = torch.sin(torch.cat([xb, xb + 0.5 * math.pi], dim=-1))
    return torch.cat([d, four], dim=-1)


class DeferredMLP(nn.Module):
    """Residual view-dependent colour: ``forward(rgb_diffuse, features, dirs) -> rgb_specular``."""

    def __init__(self, hidden: int = 16, n_hidden_layers: int = 2):
        super().__init__()
        dims = [N_INPUTS] + [hidden] * n_hidden_layers + [3]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        with torch.no_grad():
            # start near "no view dependence": sigmoid(-4) ~ 0.018 residual
            self.layers[-1].weight.mul_(0.1)
            self.layers[-1].bias.fill_(-4.0)

    def forward(self, rgb_diffuse: torch.Tensor, features: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        x = torch.cat([rgb_diffuse, features, encode_direction(dirs)], dim=-1)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            x = torch.relu(x) if i < len(self.layers) - 1 else torch.sigmoid(x)
        return x

    def export_weights(self) -> dict[str, list]:
        out = {}
        for i, layer in enumerate(self.layers):
            out[f"{i}_weights"] = layer.weight.detach().double().cpu().t().tolist()  # [in][out]
            out[f"{i}_bias"] = layer.bias.detach().double().cpu().tolist()
        return out

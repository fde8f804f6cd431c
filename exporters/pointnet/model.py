"""The PointNet of the paper, changed to regress a fruit's sphere and grasp angles.

Input ``points_centred_m`` (N, P, 3) float32: the fruit's P points minus their mean, metres, optical frame.
Output ``unit`` (N, 6) float32 after the paper's activations: ``x_u, y_u, z_u`` linear (offset from the cloud
centre to the apple centre / S), ``r_u = exp(r_p)`` (radius / S), ``θ_u, φ_u = tanh(·)`` (angle / (π/4)).
The input is divided by S inside the graph so that what is exported is what is served (metres in).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PointNetModelConfig:
    conv_widths: tuple[int, ...] = (64, 128, 256)  # shared per-point MLP (1x1 convolutions)
    fc_widths: tuple[int, ...] = (256, 128)
    dropout: float = 0.3  # in the FC layers, training only
    scale_m: float = 0.05  # S (see the model card for why not the paper's 0.30)
    init_radius_m: float = 0.04  # bias of r_p so that training starts at a plausible radius
    # "camera": centred points in the optical frame (the paper); "ray": also rotated so that the viewing ray
    # to the cloud centre is +z (Frustum PointNets); see services.grasp_estimation.estimators.network_input.
    input_frame: str = "camera"


class PointNetGrasp(nn.Module):
    def __init__(self, cfg: PointNetModelConfig):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        c_in = 3
        for w in cfg.conv_widths:
            layers += [nn.Conv1d(c_in, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            c_in = w
        self.point_mlp = nn.Sequential(*layers)
        fc: list[nn.Module] = []
        for w in cfg.fc_widths:
            fc += [
                nn.Linear(c_in, w, bias=False),
                nn.BatchNorm1d(w),
                nn.ReLU(inplace=True),
                nn.Dropout(cfg.dropout),
            ]
            c_in = w
        self.fc = nn.Sequential(*fc)
        self.head = nn.Linear(c_in, 6)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[3] = float(torch.log(torch.tensor(cfg.init_radius_m / cfg.scale_m)))
        self.register_buffer("inv_scale", torch.tensor(1.0 / cfg.scale_m, dtype=torch.float32))

    def raw(self, points_centred_m: torch.Tensor) -> torch.Tensor:
        """(N, P, 3) -> (N, 6) pre-activation [x_p, y_p, z_p, r_p, θ_p, φ_p]."""
        x = (points_centred_m * self.inv_scale).transpose(1, 2)  # (N, 3, P)
        x = self.point_mlp(x)
        x = torch.amax(x, dim=2)  # the symmetric function
        return self.head(self.fc(x))

    def forward(self, points_centred_m: torch.Tensor) -> torch.Tensor:
        p = self.raw(points_centred_m)
        return torch.cat([p[:, :3], torch.exp(p[:, 3:4]), torch.tanh(p[:, 4:6])], dim=1)


def model_config_from_dict(d: dict) -> PointNetModelConfig:
    from services.runtime.config import from_dict

    return from_dict(PointNetModelConfig, d, "[model]")

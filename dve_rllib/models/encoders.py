"""Observation encoders: the IMPALA CNN (Espeholt et al. 2018) and a small MLP.

Plain torch modules that map one observation per row to a flat feature vector;
the RLModule adds the time axis and the LSTM around them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

COMPUTE_DTYPES = ("float32", "bfloat16")


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, kernel_size=3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, kernel_size=3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv0(torch.relu(x))
        out = self.conv1(torch.relu(out))
        return x + out


class _ConvSequence(nn.Module):
    """conv 3x3 -> max-pool 3x3 stride 2 -> two residual blocks."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.pool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.res0 = _ResidualBlock(out_channels)
        self.res1 = _ResidualBlock(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.res1(self.res0(self.pool(self.conv(x))))


class ImpalaCNN(nn.Module):
    """IMPALA CNN as used by Cobbe et al. (2019) for ProcGen.

    Input: frames [N, H, W, C], uint8 in [0, 255] or float already in [0, 1]
    (uint8 is scaled here so that env runners and learners can ship the
    4x smaller uint8 frames). Output: [N, out_dim] float32 after a ReLU.
    ``compute_dtype="bfloat16"`` runs the CNN under bfloat16 autocast (an
    opt-in speed/precision trade; use it only where the hardware has native
    bfloat16, else it is slower).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        channels: Sequence[int] = (16, 32, 32),
        out_dim: int = 256,
        compute_dtype: str = "float32",
    ):
        super().__init__()
        if compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"compute_dtype {compute_dtype!r}; allowed: {list(COMPUTE_DTYPES)}")
        self.compute_dtype = compute_dtype
        if len(obs_shape) != 3:
            raise ValueError(f"ImpalaCNN needs [H, W, C] observations, got shape {obs_shape}")
        height, width, in_channels = obs_shape
        stacks = []
        for out_channels in channels:
            stacks.append(_ConvSequence(in_channels, out_channels))
            in_channels = out_channels
            height, width = (height + 1) // 2, (width + 1) // 2
        self.stacks = nn.Sequential(*stacks)
        self.fc = nn.Linear(in_channels * height * width, out_dim)
        self.out_dim = out_dim

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dtype == torch.uint8:
            x = frames.to(torch.float32) / 255.0
        else:
            x = frames.to(torch.float32)
        x = x.permute(0, 3, 1, 2)  # NHWC -> NCHW (a channels-last view, which oneDNN likes)
        if self.compute_dtype == "bfloat16":
            # Mixed precision: weights stay float32, the convolutions run in
            # bfloat16 (2.5x faster fwd+bwd on a CPU with AVX512-BF16), the
            # features return as float32 to the LSTM and the heads.
            with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16):
                x = self.stacks(x)
                x = torch.relu(self.fc(torch.relu(torch.flatten(x, start_dim=1))))
            return x.float()
        x = self.stacks(x)
        x = torch.relu(torch.flatten(x, start_dim=1))
        return torch.relu(self.fc(x))


class MLPEncoder(nn.Module):
    """Fully connected tanh encoder for vector observations [N, D] -> [N, out_dim]."""

    def __init__(self, obs_dim: int, hiddens: Sequence[int] = (64, 64)):
        super().__init__()
        if not hiddens:
            raise ValueError("MLPEncoder needs at least one hidden layer size")
        layers: list[nn.Module] = []
        in_dim = obs_dim
        for size in hiddens:
            layers += [nn.Linear(in_dim, size), nn.Tanh()]
            in_dim = size
        self.net = nn.Sequential(*layers)
        self.out_dim = in_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.to(torch.float32))

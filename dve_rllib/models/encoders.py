"""Observation encoders (plain torch): the IMPALA CNN (Espeholt et al. 2018), a small MLP.

Each maps one observation per row to features; the RLModules add the time
axis and the LSTM. :class:`FrameFeatureMap` is the IMPALA CNN's conv part as
a pooled feature map (the navigation encoder's frame input).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from dve_rllib.models.precision import COMPUTE_DTYPES, autocast_dtype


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


def _conv_stacks(
    frame_shape: Sequence[int], channels: Sequence[int]
) -> tuple[nn.Sequential, int, int, int]:
    """IMPALA conv sequences over [H, W, C] frames: (stacks, out channels, out height, out width)."""
    height, width, in_channels = frame_shape
    stacks = []
    for out_channels in channels:
        stacks.append(_ConvSequence(in_channels, out_channels))
        in_channels = out_channels
        height, width = (height + 1) // 2, (width + 1) // 2
    return nn.Sequential(*stacks), in_channels, height, width


def _check_compute_dtype(compute_dtype: str) -> str:
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype {compute_dtype!r}; allowed: {list(COMPUTE_DTYPES)}")
    return compute_dtype


def _frames_nchw(frames: torch.Tensor) -> torch.Tensor:
    """[N, H, W, C] frames (uint8 scaled to [0, 1]) as float32 [N, C, H, W].

    The permute is a channels-last view, which oneDNN likes.
    """
    if frames.dtype == torch.uint8:
        x = frames.to(torch.float32) / 255.0
    else:
        x = frames.to(torch.float32)
    return x.permute(0, 3, 1, 2)


class ImpalaCNN(nn.Module):
    """IMPALA CNN as used by Cobbe et al. (2019) for ProcGen.

    Input: frames [N, H, W, C], uint8 in [0, 255] or float already in [0, 1]
    (uint8 is scaled here so that env runners and learners can ship the
    4x smaller uint8 frames). Output: [N, out_dim] float32 after a ReLU.
    ``compute_dtype="bfloat16"`` runs the CNN under bfloat16 autocast,
    ``"auto"`` does so only where the hardware has native bfloat16
    (:mod:`dve_rllib.models.precision`; elsewhere bfloat16 is slower).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        channels: Sequence[int] = (16, 32, 32),
        out_dim: int = 256,
        compute_dtype: str = "auto",
    ):
        super().__init__()
        self.compute_dtype = _check_compute_dtype(compute_dtype)
        if len(obs_shape) != 3:
            raise ValueError(f"ImpalaCNN needs [H, W, C] observations, got shape {obs_shape}")
        self.stacks, in_channels, height, width = _conv_stacks(obs_shape, channels)
        self.fc = nn.Linear(in_channels * height * width, out_dim)
        self.out_dim = out_dim

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _frames_nchw(frames)
        if autocast_dtype(self.compute_dtype, x.device.type) is not None:
            # Mixed precision: weights stay float32, the convolutions run in
            # bfloat16 (docs/model.md), the features return as float32.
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


class FrameFeatureMap(nn.Module):
    """The IMPALA CNN's conv sequences without its linear layer, pooled to a fixed grid.

    Frames [N, H, W, C] (uint8 scaled here, as in :class:`ImpalaCNN`) ->
    [N, channels[-1], *grid]. Average pooling (not a crop or a resize of the
    frame) keeps every part of the view in the map, as ResNet's 7x7 grid does.
    """

    def __init__(
        self,
        frame_shape: Sequence[int],
        channels: Sequence[int],
        grid: tuple[int, int],
        compute_dtype: str = "auto",
    ):
        super().__init__()
        self.compute_dtype = _check_compute_dtype(compute_dtype)
        if not channels:
            raise ValueError("the frame encoder needs at least one conv sequence (cnn_channels)")
        self.stacks, in_channels, height, width = _conv_stacks(frame_shape, channels)
        if height < grid[0] or width < grid[1]:
            # Adaptive pooling would then repeat cells instead of summarising them.
            raise ValueError(
                f"frames {tuple(frame_shape)} give a {height}x{width} map after "
                f"{len(channels)} stride-2 conv sequences (cnn_channels {tuple(channels)}), "
                f"smaller than the {grid[0]}x{grid[1]} grid: use larger frames or fewer "
                "cnn_channels"
            )
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.out_channels = in_channels

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _frames_nchw(frames)
        if autocast_dtype(self.compute_dtype, x.device.type) is not None:
            with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16):
                x = torch.relu(self.stacks(x))
            x = x.float()
        else:
            x = torch.relu(self.stacks(x))
        return self.pool(x)

"""SAVN's models' layers (allenai/savn models/basemodel.py, models/savn.py, models/tcn.py).

The same attribute names, types and shapes at SAVN's defaults (512 ResNet
channels, GloVe 300, 6 actions, LSTM 512, ``num_steps`` 6), without their
forwards: the state dicts SAVN's ``main.py`` saves, for the weight loader's
tests (tests/navigation/savn/test_weights.py, tests/navigation/test_import_savn_weights.py).
"""

from __future__ import annotations

import torch
from torch import nn


class SavnBaseModel(nn.Module):
    """SAVN's BaseModel's layers (models/basemodel.py), names and shapes, no forward."""

    def __init__(self, action_space=6, glove_dim=300, hidden_state_sz=512):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden_state_sz, 64, 1)  # resnet_embedding_sz = hidden_state_sz
        self.maxp1 = nn.MaxPool2d(2, 2)
        self.embed_glove = nn.Linear(glove_dim, 64)
        self.embed_action = nn.Linear(action_space, 10)
        self.pointwise = nn.Conv2d(138, 64, 1, 1)
        self.lstm = nn.LSTMCell(7 * 7 * 64, hidden_state_sz)
        self.critic_linear = nn.Linear(hidden_state_sz, 1)
        self.actor_linear = nn.Linear(hidden_state_sz, action_space)
        self.action_predict_linear = nn.Linear(2 * 7 * 7 * 64, action_space)
        self.dropout = nn.Dropout(p=0.25)


class SavnTemporalBlock(nn.Module):
    def __init__(self, n_inputs, n_outputs, kernel_size, dilation, padding):
        super().__init__()
        self.ll_conv1 = nn.Conv1d(
            n_inputs, n_outputs, kernel_size, stride=1, padding=padding, dilation=dilation
        )
        self.ll_conv2 = nn.Conv1d(
            n_outputs, n_outputs, kernel_size, stride=1, padding=padding, dilation=dilation
        )


class SavnTemporalConvNet(nn.Module):
    """models/tcn.py's TemporalConvNet(num_steps, [10, 1], kernel_size=2)."""

    def __init__(self, num_inputs, num_channels, kernel_size=2):
        super().__init__()
        for i, out_channels in enumerate(num_channels):
            dilation = 2**i
            in_channels = num_inputs if i == 0 else num_channels[i - 1]
            block = SavnTemporalBlock(
                in_channels, out_channels, kernel_size, dilation, (kernel_size - 1) * dilation
            )
            setattr(self, f"ll_temporal_block{i}", block)


class SavnModel(SavnBaseModel):
    """SAVN's SAVN (models/savn.py): BaseModel + ll_key, ll_linear, ll_tc."""

    def __init__(self, num_steps=6):
        super().__init__()
        feature_size = 512 + 6
        self.ll_key = nn.Linear(feature_size, feature_size)
        self.ll_linear = nn.Linear(feature_size, feature_size)
        self.ll_tc = SavnTemporalConvNet(num_steps, [10, 1], kernel_size=2)


def randomized(model: nn.Module, seed: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {
        key: 0.05 * torch.randn(value.shape, generator=generator)
        for key, value in model.state_dict().items()
    }

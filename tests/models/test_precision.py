"""cnn_compute_dtype "auto": bfloat16 only where the hardware has it natively."""

import pytest
import torch

from dve_rllib.models import precision
from dve_rllib.models.encoders import ImpalaCNN


def test_cpu_flags_are_read_from_cpuinfo():
    with_bf16 = "processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512_bf16 amx_tile\n"
    with_amx = "flags\t: avx512f amx_bf16 amx_tile\n"
    without = "flags\t: fpu sse2 avx2 avx512f avx512bw\n"
    assert precision.cpu_bfloat16_flags(with_bf16) == ["avx512_bf16"]
    assert precision.cpu_bfloat16_flags(with_amx) == ["amx_bf16"]
    assert precision.cpu_bfloat16_flags(without) == []


@pytest.mark.parametrize("native, expected", [(True, "bfloat16"), (False, "float32")])
def test_auto_follows_the_hardware_and_explicit_dtypes_override(monkeypatch, native, expected):
    precision.resolve_compute_dtype.cache_clear()
    monkeypatch.setattr(precision, "native_bfloat16", lambda device: (native, "test"))
    try:
        assert precision.resolve_compute_dtype("auto", "cpu") == expected
        assert precision.resolve_compute_dtype("float32", "cpu") == "float32"
        assert precision.resolve_compute_dtype("bfloat16", "cpu") == "bfloat16"
        cnn = ImpalaCNN((16, 16, 3), channels=(4,), out_dim=8)  # compute_dtype "auto"
        seen = []
        monkeypatch.setattr(
            torch, "autocast", lambda **kw: seen.append(kw["dtype"]) or torch.no_grad()
        )
        cnn(torch.zeros(2, 16, 16, 3, dtype=torch.uint8))
        assert seen == ([torch.bfloat16] if native else [])
    finally:
        precision.resolve_compute_dtype.cache_clear()


def test_auto_is_decided_once_per_device_and_logged(monkeypatch, caplog):
    precision.resolve_compute_dtype.cache_clear()
    calls = []
    monkeypatch.setattr(
        precision, "native_bfloat16", lambda device: calls.append(device) or (False, "no flags")
    )
    try:
        with caplog.at_level("INFO", logger=precision.__name__):
            for _ in range(3):
                precision.resolve_compute_dtype("auto", "cpu")
        assert calls == ["cpu"]
        assert [r.getMessage() for r in caplog.records] == [
            "cnn_compute_dtype 'auto' on cpu: float32 (no flags)"
        ]
    finally:
        precision.resolve_compute_dtype.cache_clear()


def test_bad_dtype_is_refused():
    with pytest.raises(ValueError, match="float16"):
        precision.resolve_compute_dtype("float16", "cpu")
    with pytest.raises(ValueError, match="float16"):
        ImpalaCNN((16, 16, 3), channels=(4,), compute_dtype="float16")


def test_a_bfloat16_cnn_gives_nearly_the_float32_gradient():
    # What PPO learns from: the gradient of a loss over policy and critic, on the same
    # module, batch and targets in both dtypes. bfloat16 keeps 8 bits of mantissa, so
    # the gradient must agree in direction, not bit for bit.
    import gymnasium as gym
    import numpy as np
    from ray.rllib.core.columns import Columns

    from dve_rllib.models.spec import ActorCriticRLModuleSpec

    def module(dtype):
        torch.manual_seed(0)
        return ActorCriticRLModuleSpec(
            observation_space=gym.spaces.Box(0, 255, (32, 32, 3), np.uint8),
            action_space=gym.spaces.Discrete(5),
            model_config={
                "cnn_channels": (8, 16),
                "cnn_out_dim": 32,
                "lstm_cell_size": 32,
                "dve_value_head": "dve",
                "cnn_compute_dtype": dtype,
            },
        ).build()

    generator = torch.Generator().manual_seed(1)
    batch = {
        Columns.OBS: torch.randint(
            0, 256, (4, 6, 32, 32, 3), generator=generator, dtype=torch.uint8
        ),
        Columns.STATE_IN: {"h": torch.zeros(4, 32), "c": torch.zeros(4, 32)},
    }
    actions = torch.randint(0, 5, (4, 6), generator=generator)
    targets = torch.randn(4, 6, generator=generator)
    gradients = []
    for dtype in ("float32", "bfloat16"):
        m = module(dtype)
        out = m.forward_train(batch)
        logp = torch.log_softmax(out[Columns.ACTION_DIST_INPUTS], -1).gather(-1, actions[..., None])
        values = m.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])
        (-logp.mean() + (values - targets).square().mean()).backward()
        gradients.append(torch.cat([p.grad.flatten() for p in m.parameters()]))
    cosine = torch.nn.functional.cosine_similarity(gradients[0], gradients[1], dim=0)
    assert cosine > 0.99, float(cosine)
    assert not torch.equal(gradients[0], gradients[1])  # bfloat16 did run

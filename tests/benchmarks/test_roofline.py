"""benchmarks/roofline.py: the plain-torch PPO throughput bound, on a tiny CNN-LSTM.

Fast, no Ray: one CLI run that writes the JSON, ``measure_bound`` called
in-process (thread count restored, the channels-last trial), and bad
arguments that exit 2 before anything is measured or written.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from tests.benchmarks.scripts import load_script

REPO = Path(__file__).resolve().parents[2]
TINY_MODEL = {"cnn_channels": [4], "cnn_out_dim": 16, "lstm_cell_size": 16}
TINY_ARGS = ["--envs", "4", "--steps", "8", "--seq-len", "4", "--minibatches", "2"]
TINY_ARGS += ["--threads", "1", "--value-chunks", "8", "16"]
PHASES = (
    "rollout_inference_s",
    "rollout_inference_with_values_s",
    "value_pass_s",
    "learner_s",
)


def _roofline():
    return load_script("roofline")


def _positive_finite(x) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0


def test_cli_writes_the_report(tmp_path, capsys):
    out = tmp_path / "roofline.json"
    argv = [*TINY_ARGS, "--repeats", "3", "--model-config", json.dumps(TINY_MODEL)]
    assert _roofline().main([*argv, "--out", str(out)]) == 0
    report = json.loads(out.read_text())

    phases = report["phases_median_s"]
    assert set(PHASES) <= set(phases)
    assert all(_positive_finite(phases[k]) for k in PHASES)
    # F = 32 frames: chunks of 8, 16 and the whole batch.
    assert set(report["value_pass_chunked_s"]) == {"8", "16", "32"}
    assert all(_positive_finite(t) for t in report["value_pass_chunked_s"].values())
    assert report["value_pass_chunked_s"]["32"] == phases["value_pass_s"]
    for key in ("bound_with_rollout_values", "bound_with_value_pass"):
        assert _positive_finite(report[key])
    assert report["bound_with_rollout_values"] > report["bound_with_value_pass"]
    assert report["bound_with_value_pass"] == pytest.approx(
        32 / (phases["rollout_inference_s"] + phases["value_pass_s"] + phases["learner_s"])
    )

    setting = report["setting"]
    assert setting["frames"] == 32 and setting["minibatch_frames"] == 16
    assert setting["model_config"]["lstm_cell_size"] == 16
    assert setting["dtype"] == "float32" and report["compile"] is None
    machine = report["machine"]
    assert machine["torch"] == torch.__version__
    assert {"avx512_bf16", "amx_bf16"} <= set(machine["cpu_flags"])
    assert "git_commit" in report
    assert "written:" in capsys.readouterr().out
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write left no temp file


def test_measure_bound_in_process_restores_threads():
    roofline = _roofline()
    before = torch.get_num_threads()
    target = 1 if before != 1 else 2
    rng_before = torch.random.get_rng_state()
    report = roofline.measure_bound(
        {**TINY_MODEL, "dve_value_head": "dve", "dve_num_heads": 3},
        threads=target,
        envs=2,
        steps=4,
        minibatches=1,
        seq_len=4,
        repeats=1,
        value_chunk_frames=(4,),
        channels_last=True,
    )
    assert torch.get_num_threads() == before
    assert torch.equal(torch.random.get_rng_state(), rng_before)
    assert report["setting"]["threads"] == target
    assert report["setting"]["model_config"]["dve_value_head"] == "dve"
    assert all(_positive_finite(report["phases_median_s"][k]) for k in PHASES)
    assert report["cnn_memory_format"]["channels_last_trial"]["conv_weight"] == "channels_last"
    assert report["cnn_memory_format"]["channels_last_trial"]["conv_input"] == "channels_last"


def test_measure_bound_rejects_a_bad_setting():
    with pytest.raises(ValueError, match="--seq-len"):
        _roofline().measure_bound(TINY_MODEL, envs=4, steps=8, seq_len=0)


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--dtype", "float16"], "--dtype"),
        (["--model-config", "{not json"], "--model-config"),
        (["--model-config", "[1, 2]"], "--model-config"),
        (["--model-config", '{"dve_value_head": "nope"}'], "--model-config"),
        (["--envs", "0"], "--envs"),
        (["--steps", "-3"], "--steps"),
        (["--repeats", "x"], "--repeats"),
        (["--minibatches", "3"], "--minibatches"),  # 32 frames / (3 x 4)
    ],
)
def test_bad_argument_exits_2_and_writes_nothing(tmp_path, capsys, argv, flag):
    out = tmp_path / "roofline.json"
    args = [*TINY_ARGS, "--model-config", json.dumps(TINY_MODEL), *argv, "--out", str(out)]
    with pytest.raises(SystemExit) as exc:
        _roofline().main(args)
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())

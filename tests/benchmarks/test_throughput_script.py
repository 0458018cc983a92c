"""benchmarks/throughput.py's argument checks and phase arithmetic (benchmarks/common.py's
``inner_phases``), and benchmarks/gpu.sh's guard.

No training here (the benchmark itself is measured, not tested): what could
silently give wrong figures is checked in-process, on hand-made inputs.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from tests.benchmarks.scripts import load_script

REPO = Path(__file__).resolve().parents[2]


def _throughput():
    return load_script("throughput")


def test_paper_scale_is_64_envs_x_256_steps_3_epochs_8_minibatches():
    args = _throughput().parse_args(["--paper-scale", "--env-runners", "4"])
    assert (args.envs, args.train_batch, args.epochs) == (64, 64 * 256, 3)
    assert args.train_batch // args.minibatch == 8


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--iterations", "0"], "--iterations 0"),
        (["--envs", "30"], "--envs 30"),
        (["--env-runners", "3"], "--env-runners 3"),
        (["--minibatch", "500"], "--minibatch 500"),
        (["--variants", "nope"], "invalid choice"),
    ],
)
def test_bad_arguments_exit_2_naming_the_flag(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _throughput().parse_args(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_env_runner_phases_are_per_step_means_times_steps_and_the_rest_is_bookkeeping():
    result = {
        "env_runners": {
            "env_step_timer": 0.01,
            "rlmodule_inference_timer": 0.02,
            "env_to_module_connector": {"connector_pipeline_timer": 0.001},
            "module_to_env_connector": {"connector_pipeline_timer": 0.002},
            "sample": 2.5,
        },
        "learners": {
            "__all_modules__": {"dve_timers": {"forward_s": 1.5, "learner_connector_s": 0.2}}
        },
    }
    phases = load_script("common").inner_phases(result, steps_per_runner=64)
    assert phases["env_step_s"] == pytest.approx(0.64)
    assert phases["module_inference_s"] == pytest.approx(1.28)
    assert phases["episode_bookkeeping_s"] == pytest.approx(2.5 - 64 * 0.033)
    assert phases["learner_forward_s"] == 1.5 and phases["learner_connector_s"] == 0.2
    assert phases["learner_backward_s"] is None  # not reported: not invented


def test_gpu_script_refuses_a_machine_without_a_gpu(tmp_path):
    # A PATH whose nvidia-smi fails, as on this CPU machine: exit 2, one line, nothing written.
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "nvidia-smi").write_text("#!/bin/sh\nexit 9\n")
    (fake / "nvidia-smi").chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}:{os.environ['PATH']}", "OUT_DIR": str(tmp_path / "out")}
    completed = subprocess.run(
        ["bash", str(REPO / "benchmarks" / "gpu.sh")], env=env, capture_output=True, text=True
    )
    assert completed.returncode == 2
    assert "no NVIDIA GPU visible" in completed.stderr
    assert not (tmp_path / "out" / "gpu.json").exists()

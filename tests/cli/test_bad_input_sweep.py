"""One sweep over malformed input to `rllib`: exit status 2, one line, nothing written, no Ray.

Each case is a command line (with `{tmp}` for the test's directory and
`{yaml}` for an experiment file written from the case's text) and a piece
of the one `rllib: error:` line it must print, naming the key, value or
file. All run in this process (everything is checked before Ray starts);
two run the real console entry point, where the process itself is the point.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from dve_rllib.analysis.checkpoints import write_manifest
from tests.cli.in_process import GOOD, rllib

DVE = """\
coinrun:
  env: procgen
  run: DVEPPO
  stop: {training_iteration: 1}
  config:
    env_config: {env_name: coinrun, distribution_mode: easy}
    num_env_runners: 0
    dve_value_head: dve
"""
TRAIN = ("train", "file", "{yaml}", "--storage-path", "{tmp}/results")


def good(**replace: str) -> str:
    text = GOOD
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    return text


# (id, yaml text or None, command line, what the line must contain)
CASES = [
    # YAML syntax and structure
    ("yaml-syntax", "cartpole:\n  env: [CartPole-v1\n  run: PPO\n", TRAIN, "malformed YAML"),
    ("yaml-duplicate-key", GOOD + "  stop: {}\n", TRAIN, "found duplicate key 'stop'"),
    ("yaml-empty", "", TRAIN, "got an empty file"),
    ("top-level-list", "- env: CartPole-v1\n", TRAIN, "got a list"),
    ("experiment-not-mapping", "cartpole: 5\n", TRAIN, "experiment 'cartpole': must be a mapping"),
    ("missing-file", None, TRAIN, "exp.yaml: no such file"),
    # Unknown keys at every level
    ("unknown-experiment-key", GOOD + "  num_sample: 2\n", TRAIN, "unknown key 'num_sample'"),
    ("unknown-config-key", GOOD + "    minibatch_sise: 64\n", TRAIN, "'minibatch_sise' for PPO"),
    (
        "unknown-checkpoint-key",
        GOOD + "  checkpoint_config: {checkpoint_freqency: 2}\n",
        TRAIN,
        "unknown checkpoint_config key 'checkpoint_freqency'",
    ),
    (
        "unknown-scheduler-argument",
        GOOD + "  scheduler: {type: asha, grace_periods: 1}\n",
        TRAIN,
        "unknown argument 'grace_periods'",
    ),
    (
        "unknown-evaluation-config-key",
        GOOD + "    evaluation_config: {lrr: 0.1}\n",
        TRAIN,
        "evaluation_config: unknown config key 'lrr'",
    ),
    ("unknown-algorithm", good(**{"run: PPO": "run: PPPO"}), TRAIN, "'run: PPPO'"),
    ("unknown-env", good(**{"CartPole-v1": "CartPool-v1"}), TRAIN, "'env: CartPool-v1'"),
    # Wrong types
    (
        "stop-value-string",
        good(**{"training_iteration: 1": "training_iteration: one"}),
        TRAIN,
        "'training_iteration' is a string 'one'",
    ),
    ("num-samples-string", GOOD + "  num_samples: two\n", TRAIN, "'num_samples' is a string"),
    (
        "config-value-string",
        good(**{"num_epochs: 1": "num_epochs: one"}),
        TRAIN,
        "'num_epochs' has value 'one' (a string); must be a number",
    ),
    ("config-not-mapping", "cartpole: {env: CartPole-v1, run: PPO, config: [1]}\n", TRAIN,
     "'config' must be a mapping"),
    # Negative or zero sizes
    ("num-samples-zero", GOOD + "  num_samples: 0\n", TRAIN, "'num_samples' is a number 0"),
    (
        "batch-size-zero",
        good(**{"train_batch_size_per_learner: 256": "train_batch_size_per_learner: 0"}),
        TRAIN,
        "'train_batch_size_per_learner' has value 0; must be >= 1",
    ),
    (
        "minibatch-size-zero",
        good(**{"minibatch_size: 64": "minibatch_size: 0"}),
        TRAIN,
        "'minibatch_size' has value 0; must be >= 1",
    ),
    (
        "num-epochs-zero-in-a-grid",
        good(**{"num_epochs: 1": "num_epochs: {grid_search: [1, 0]}"}),
        TRAIN,
        "'num_epochs' has value 0; must be >= 1",
    ),
    (
        "env-runners-negative",
        good(**{"num_env_runners: 0": "num_env_runners: -1"}),
        TRAIN,
        "'num_env_runners' has value -1; must be >= 0",
    ),
    (
        "checkpoint-frequency-negative",
        GOOD + "  checkpoint_config: {checkpoint_frequency: -1}\n",
        TRAIN,
        "'checkpoint_config.checkpoint_frequency' is a number -1",
    ),
    # env_config
    (
        "env-config-not-mapping",
        GOOD + "    env_config: 5\n",
        TRAIN,
        "'env_config' has value 5 (a number); must be a mapping",
    ),
    # DVE options
    ("dve-num-heads-zero", DVE + "    dve_num_heads: 0\n", TRAIN, "dve_num_heads"),
    ("dve-k1-negative", DVE + "    dve_k1: -1.0\n", TRAIN, "dve_k1"),
    ("dve-cc-schedule-unknown", DVE + "    dve_cc_schedule: sometimes\n", TRAIN, "sometimes"),
    # --stop / --config JSON
    ("stop-json-syntax", GOOD, (*TRAIN, "--stop", "{training_iteration: 1}"), "--stop: invalid JSON"),
    ("config-json-syntax", GOOD, (*TRAIN, "--config", '{"lr": 0.1,}'), "--config: invalid JSON"),
    ("config-json-not-object", GOOD, (*TRAIN, "--config", "[1]"), "--config: expected a JSON object"),
    ("stop-json-nested", GOOD, (*TRAIN, "--stop", '{"env_runners": {"x": 1}}'),
     "'env_runners' is a mapping"),
    # Storage paths
    (
        "storage-under-a-file",
        GOOD,
        ("train", "file", "{yaml}", "--storage-path", "{tmp}/a_file/results"),
        "a_file is a file, not a directory",
    ),
    # Resume
    ("resume-without-experiment", GOOD, (*TRAIN, "--resume"),
     "--resume: nothing to resume at {tmp}/results/cartpole"),
    ("resume-with-config", GOOD, (*TRAIN, "--resume", "--config", '{"lr": 0.1}'),
     "--config cannot change them"),
    # Cannot fit: one trial needs 65 CPUs, the local instance would have 2.
    (
        "cannot-fit-the-cluster",
        good(**{"num_env_runners: 0": "num_env_runners: 64"}),
        (*TRAIN, "--ray-num-cpus", "2"),
        "one trial needs 65 CPU but the local Ray instance would have 2 CPU",
    ),
    # Checkpoints
    ("evaluate-missing", None, ("evaluate", "{tmp}/nowhere"), "nowhere: no such checkpoint"),
    ("evaluate-foreign-dir", None, ("evaluate", "{tmp}/foreign"), "not an RLlib algorithm checkpoint"),
    (
        "evaluate-corrupted-state-file",
        None,
        ("evaluate", "{tmp}/corrupted"),
        "corrupted/learner_group/learner/state.pkl: corrupted checkpoint file",
    ),
]  # fmt: skip


def make_inputs(tmp: Path, yaml_text: str | None) -> None:
    """The experiment file and the odd paths that the cases point at."""
    if yaml_text is not None:
        (tmp / "exp.yaml").write_text(yaml_text)
    (tmp / "a_file").write_text("")
    foreign = tmp / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a checkpoint\n")
    # A checkpoint whose algorithm class is readable but whose learner state is cut short.
    from ray.rllib.algorithms.ppo import PPO, PPOConfig

    corrupted = tmp / "corrupted"
    (corrupted / "learner_group" / "learner").mkdir(parents=True)
    (corrupted / "rllib_checkpoint.json").write_text('{"type": "Algorithm"}')
    with (corrupted / "class_and_ctor_args.pkl").open("wb") as stream:
        pickle.dump({"class": PPO, "ctor_args_and_kwargs": ((PPOConfig(),), {})}, stream)
    (corrupted / "learner_group" / "learner" / "state.pkl").write_bytes(b"\x80\x05\x95garbage")
    write_manifest(corrupted)  # signed: the unpickling check (not the digests) finds it


def fill(text: str, tmp: Path) -> str:
    """`text` with {tmp} and {yaml} filled in (str.format would trip on JSON braces)."""
    return text.replace("{tmp}", str(tmp)).replace("{yaml}", str(tmp / "exp.yaml"))


def snapshot(tmp: Path) -> dict[str, int]:
    return {
        str(p.relative_to(tmp)): p.stat().st_size if p.is_file() else -1 for p in tmp.rglob("*")
    }


def ray_started() -> bool:
    return "ray" in sys.modules and sys.modules["ray"].is_initialized()


@pytest.mark.parametrize(
    "yaml_text, argv, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, yaml_text, argv, expected
) -> None:  # fmt: skip
    make_inputs(tmp_path, yaml_text)
    before = snapshot(tmp_path)
    args = [fill(a, tmp_path) for a in argv]
    status, out, err = rllib(capsys, *args)
    assert status == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("rllib: error: "), err
    assert fill(expected, tmp_path) in lines[0], lines[0]
    assert "Traceback" not in out + err
    assert snapshot(tmp_path) == before
    assert not ray_started()


def test_the_sweep_is_wide() -> None:
    assert len(CASES) >= 25 and len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize(
    "argv, expected",
    [
        (("train", "file", "{tmp}/exp.yaml", "--storage-path", "{tmp}/results", "--resume"),
         "--resume: nothing to resume at"),
        (("evaluate", "{tmp}/foreign"), "not an RLlib algorithm checkpoint"),
    ],
    ids=["resume-without-experiment", "evaluate-foreign-dir"],
)  # fmt: skip
def test_the_console_entry_point_prints_one_line(tmp_path: Path, argv, expected) -> None:
    make_inputs(tmp_path, GOOD)
    before = snapshot(tmp_path)
    completed = subprocess.run(
        [sys.executable, "-m", "dve_rllib.cli.main", *(fill(a, tmp_path) for a in argv)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "RAY_ADDRESS": ""},
    )
    assert completed.returncode == 2, completed.stderr
    [line] = completed.stderr.strip().splitlines()
    assert line.startswith("rllib: error: ") and expected in line, line
    assert snapshot(tmp_path) == before

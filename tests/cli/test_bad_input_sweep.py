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
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dve_rllib.checkpoint.manifest import write_manifest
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


# --------------------------------------------------------------------------
# Inputs that would hang or escape, and values checked before Ray starts
# --------------------------------------------------------------------------

TESTBED = """\
testbed:
  env: dve_testbed
  run: PPO
  stop: {training_iteration: 1}
  config:
    num_env_runners: 0
    env_config: {horizon: 4}
"""
NAVIGATION = """\
nav:
  env: navigation
  run: PPO
  stop: {training_iteration: 1}
  config:
    num_env_runners: 0
    env_config: {backend: miniworld}
"""
# Nine levels of ten aliases each: 10**9 values once expanded, a few hundred bytes on disk.
LAUGHS = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 10)}]\n" for i in range(9)
)


def config(old: str, new: str, base: str = GOOD) -> str:
    assert old in base
    return base.replace(old, new)


def with_config(line: str, base: str = GOOD) -> str:
    """`base` with one more line in its config block."""
    return base + f"    {line}\n"


def env_config(text: str, base: str) -> str:
    """`base` with its env_config replaced by the flow mapping `text`."""
    head, _, _ = base.partition("    env_config:")
    return head + f"    env_config: {text}\n"


HANG_CASES = [
    # Counts and sizes far past any machine: refused before the resource request is built.
    ("env-runners-1e20", config("num_env_runners: 0", "num_env_runners: 100000000000000000000"),
     TRAIN, "'num_env_runners' has value 100000000000000000000; must be an integer in [0, 100000]"),
    ("learners-huge", with_config("num_learners: 1000000000000"), TRAIN,
     "'num_learners' has value 1000000000000; must be an integer in [0, 100000]"),
    ("envs-per-runner-huge", with_config("num_envs_per_env_runner: 1000000000"), TRAIN,
     "'num_envs_per_env_runner' has value 1000000000"),
    ("cpus-per-runner-huge", with_config("num_cpus_per_env_runner: 1.0e+12"), TRAIN,
     "'num_cpus_per_env_runner' has value 1000000000000.0; must be a number in [0, 100000]"),
    ("batch-size-huge", config("train_batch_size_per_learner: 256",
                               "train_batch_size_per_learner: 1000000000000000"), TRAIN,
     "'train_batch_size_per_learner' has value 1000000000000000; must be an integer in [1, 2147483647]"),
    ("num-samples-huge", GOOD, (*TRAIN, "--num-samples", "100000000000000000000"),
     "'num_samples' 100000000000000000000 x grid_search sizes 1 makes 100000000000000000000 "
     "trials; at most 100000"),
    ("grid-product-huge", with_config("lr: {grid_search: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]}")
     + "  num_samples: 20000\n", TRAIN, "'num_samples' 20000 x grid_search sizes 10 makes 200000 trials"),
    # --ray-address: nothing listens, or not an address at all.
    ("ray-address-refused", GOOD, (*TRAIN, "--ray-address", "127.0.0.1:1"),
     "--ray-address 127.0.0.1:1: no Ray head answers at 127.0.0.1:1"),
    ("ray-address-malformed", GOOD, (*TRAIN, "--ray-address", "nonsense"),
     "--ray-address 'nonsense': expected HOST:PORT"),
    ("ray-address-port-range", GOOD, (*TRAIN, "--ray-address", "127.0.0.1:70000"),
     "--ray-address '127.0.0.1:70000': expected HOST:PORT"),
    ("ray-address-scheme", GOOD, (*TRAIN, "--ray-address", "http://127.0.0.1:1"),
     "unknown scheme 'http://'"),
    # YAML whose aliases expand without bound.
    ("yaml-billion-laughs", LAUGHS, TRAIN, "aliases expand to more than 100000 values"),
    ("yaml-recursive-alias", "a: &a [1, *a]\n", TRAIN, "found an alias that contains itself"),
    # Stop conditions that could never be met, or that stop before training.
    ("stop-nan", GOOD, (*TRAIN, "--stop", '{"training_iteration": NaN}'),
     "--stop: 'training_iteration' is nan; stop values must be finite numbers"),
    ("stop-inf", config("training_iteration: 1", "training_iteration: .inf"), TRAIN,
     "'training_iteration' is inf; stop values must be finite numbers"),
    ("stop-zero", config("training_iteration: 1", "training_iteration: 0"), TRAIN,
     "'training_iteration' is 0; must be >= 1"),
    ("stop-negative", GOOD, (*TRAIN, "--stop", '{"training_iteration": -5}'),
     "--stop: 'training_iteration' is -5; must be >= 1"),
    ("stop-env-steps-negative", GOOD, (*TRAIN, "--stop", '{"num_env_steps_sampled_lifetime": -1}'),
     "'num_env_steps_sampled_lifetime' is -1; must be >= 1"),
    ("stop-metric-infinite", GOOD, (*TRAIN, "--stop", '{"env_runners/episode_return_mean": -Infinity}'),
     "'env_runners/episode_return_mean' is -inf; stop values must be finite"),
    # Numbers: finite, in range, whole where they count.
    ("lr-zero", with_config("lr: 0"), TRAIN, "'lr' has value 0; must be a finite number > 0"),
    ("lr-negative", with_config("lr: -0.001"), TRAIN, "'lr' has value -0.001; must be a finite number > 0"),
    ("lr-nan", with_config("lr: .nan"), TRAIN, "'lr' has value nan; must be a finite number > 0"),
    ("lr-inf", with_config("lr: .inf"), TRAIN, "'lr' has value inf; must be a finite number > 0"),
    ("lr-grid-candidate", with_config("lr: {grid_search: [0.001, -0.1]}"), TRAIN,
     "'lr' has value -0.1; must be a finite number > 0"),
    ("gamma-zero", with_config("gamma: 0"), TRAIN, "'gamma' has value 0; must be a number in (0, 1]"),
    ("gamma-above-one", with_config("gamma: 1.5"), TRAIN, "'gamma' has value 1.5; must be a number in (0, 1]"),
    ("gamma-uniform-candidate", with_config("gamma: {uniform: [0.9, 1.5]}"), TRAIN,
     "'gamma' has value 1.5"),
    ("gamma-in-evaluation-config", with_config("evaluation_config: {gamma: 2.0}"), TRAIN,
     "evaluation_config: config key 'gamma' has value 2.0; must be a number in (0, 1]"),
    ("lambda-negative", with_config("lambda_: -0.1"), TRAIN, "'lambda_' has value -0.1; must be a number in [0, 1]"),
    ("lambda-classic-above-one", with_config("lambda: 1.5"), TRAIN, "'lambda' has value 1.5; must be a number in [0, 1]"),
    ("clip-param-zero", with_config("clip_param: 0"), TRAIN, "'clip_param' has value 0; must be a finite number > 0"),
    ("vf-clip-param-negative", with_config("vf_clip_param: -1.0"), TRAIN, "'vf_clip_param' has value -1.0"),
    ("grad-clip-zero", with_config("grad_clip: 0"), TRAIN, "'grad_clip' has value 0; must be a number > 0 or null"),
    ("vf-loss-coeff-negative", with_config("vf_loss_coeff: -0.5"), TRAIN, "'vf_loss_coeff' has value -0.5"),
    ("kl-coeff-nan-json", GOOD, (*TRAIN, "--config", '{"kl_coeff": NaN}'), "'kl_coeff' has value nan"),
    ("num-epochs-fraction", config("num_epochs: 1", "num_epochs: 1.5"), TRAIN,
     "'num_epochs' has value 1.5; must be an integer >= 1 (not a fraction)"),
    ("minibatch-fraction", config("minibatch_size: 64", "minibatch_size: 32.5"), TRAIN,
     "'minibatch_size' has value 32.5; must be an integer >= 1"),
    ("batch-fraction-in-grid", config("train_batch_size_per_learner: 256",
                                      "train_batch_size_per_learner: {grid_search: [256, 100.5]}"),
     TRAIN, "'train_batch_size_per_learner' has value 100.5"),
    ("evaluation-interval-negative", with_config("evaluation_interval: -1"), TRAIN,
     "'evaluation_interval' has value -1; must be an integer >= 0 or null"),
    ("unknown-number-nan", with_config("min_time_s_per_iteration: .nan"), TRAIN,
     "'min_time_s_per_iteration' has value nan"),
    ("checkpoint-freq-negative-classic", GOOD + "  checkpoint_freq: -3\n", TRAIN,
     "'checkpoint_freq' is a number -3"),
    # Names and storage paths that would lead results outside --storage-path.
    ("name-parent", config("cartpole:", "../escape:"), TRAIN, "experiment name '../escape'"),
    ("name-absolute", config("cartpole:", "/tmp/abs-experiment:"), TRAIN,
     "experiment name '/tmp/abs-experiment'"),
    ("name-separator", config("cartpole:", "a/b:"), TRAIN, "experiment name 'a/b'"),
    ("name-dot-dot", config("cartpole:", "'..':"), TRAIN, "experiment name '..'"),
    ("name-backslash", config("cartpole:", "'a\\b':"), TRAIN, "experiment name 'a\\\\b'"),
    ("name-home", config("cartpole:", "'~x':"), TRAIN, "experiment name '~x'"),
    ("storage-uri-http", GOOD, ("train", "file", "{yaml}", "--storage-path", "http://127.0.0.1:1/r"),
     "unsupported URI scheme 'http://'"),
    ("storage-uri-in-yaml", GOOD + "  storage_path: ftp://host/results\n", ("train", "file", "{yaml}"),
     "storage path 'ftp://host/results': unsupported URI scheme 'ftp://'"),
    ("storage-proc", GOOD, ("train", "file", "{yaml}", "--storage-path", "/proc/rllib-results"),
     "storage path /proc/rllib-results: /proc is a special filesystem"),
    ("storage-sys", GOOD, ("train", "file", "{yaml}", "--storage-path", "/sys/rllib-results"),
     "/sys is a special filesystem"),
    ("storage-nul-in-yaml", GOOD + '  storage_path: "a\\0b"\n', ("train", "file", "{yaml}"),
     "contains a NUL character"),
    # env_config of the project's envs, checked in the driver.
    ("procgen-misspelt-game", env_config("{env_name: coinrn}", DVE), TRAIN,
     "config key 'env_config' of env 'procgen': env_name 'coinrn' is not allowed (not a ProcGen game); did you mean 'coinrun'?"),
    ("procgen-game-in-a-grid", env_config("{env_name: {grid_search: [coinrun, plunderr]}}", DVE),
     TRAIN, "env_name 'plunderr' is not allowed (not a ProcGen game); did you mean 'plunder'?"),
    ("procgen-distribution-mode", env_config("{env_name: coinrun, distribution_mode: medium}", DVE),
     TRAIN, "env_config['distribution_mode']='medium' is not allowed"),
    ("procgen-num-levels-negative", env_config("{env_name: coinrun, num_levels: -1}", DVE), TRAIN,
     "env_config['num_levels'] must be an integer in [0, 2147483647], got -1"),
    ("procgen-start-level-fraction", env_config("{env_name: coinrun, start_level: 0.5}", DVE), TRAIN,
     "env_config['start_level'] must be an integer"),
    ("procgen-level-split", env_config("{env_name: coinrun, num_levels: 5, level_split: val}", DVE),
     TRAIN, "env_config['level_split']='val' is not allowed"),
    ("procgen-unknown-key", env_config("{env_name: coinrun, num_level: 5}", DVE), TRAIN,
     "Unknown ProcGen env_config key(s) ['num_level']"),
    ("procgen-no-game", env_config("{distribution_mode: easy}", DVE), TRAIN,
     "ProcGen env_config needs 'env_name'"),
    ("procgen-evaluation-env-config",
     with_config("evaluation_config: {env_config: {env_name: coinrun, num_levels: -2}}", DVE),
     TRAIN, "config key 'evaluation_config.env_config' of env 'procgen'"),
    ("testbed-horizon", env_config("{horizon: 99}", TESTBED), TRAIN, "testbed config 'horizon' = 99"),
    ("testbed-unknown-key", env_config("{horizons: 4}", TESTBED), TRAIN,
     "unknown testbed config key 'horizons'"),
    ("navigation-backend", env_config("{backend: savn_ofline}", NAVIGATION), TRAIN,
     "backend 'savn_ofline' (did you mean 'savn_offline'?)"),
    ("navigation-data-dir-relative", env_config("{backend: savn_offline, data_dir: no_data}", NAVIGATION),
     TRAIN, "{tmp}/no_data"),
    ("navigation-glove-missing", env_config("{glove_path: no_glove.json}", NAVIGATION), TRAIN,
     "glove_path '{tmp}/no_glove.json': no such file"),
    ("navigation-target", env_config("{targets: [Unicorn]}", NAVIGATION), TRAIN,
     "target class 'Unicorn': allowed are"),
    ("navigation-split", env_config("{split: dev}", NAVIGATION), TRAIN, "split 'dev': allowed are"),
    ("navigation-room-type", env_config("{room_types: [garage]}", NAVIGATION), TRAIN,
     "room type 'garage': allowed are"),
    # --resume of a damaged experiment, evaluate/analyze inputs.
    ("resume-truncated-tuner-state", GOOD, (*TRAIN, "--resume"),
     "{tmp}/results/cartpole/tuner.pkl is empty or cut short"),
    ("resume-corrupted-state-json", GOOD, (*TRAIN, "--resume"),
     "{tmp}/results/cartpole/experiment_state-2026-01-01_00-00-00.json is empty or cut short "
     "(the run was killed while Tune wrote it) and no good copy of it was kept"),
    ("resume-empty-state-json", GOOD, (*TRAIN, "--resume"),
     "nothing can be recovered; start the experiment again without --resume"),
    ("algo-env-unreachable-ray", None,
     ("train", "--algo", "PPO", "--env", "CartPole-v1", "--ray-address", "127.0.0.1:1"),
     "--ray-address 127.0.0.1:1: no Ray head answers"),
    ("analyze-missing-values", None, ("analyze", "clusters", "{tmp}/none.npz", "--out", "{tmp}/out"),
     "{tmp}/none.npz: no such file"),
    ("evaluate-unreachable-ray", None, ("evaluate", "{tmp}/nowhere", "--ray-address", "127.0.0.1:1"),
     "nowhere: no such checkpoint"),
]  # fmt: skip


def make_hang_inputs(tmp: Path, case_id: str, yaml_text: str | None) -> None:
    import dve_rllib

    # The first case of a session would otherwise time the imports of RLlib,
    # torch and the DVE algorithms, which every `rllib train` pays before any check.
    dve_rllib.register()
    make_inputs(tmp, yaml_text)
    if case_id == "resume-truncated-tuner-state":
        state = tmp / "results" / "cartpole"
        state.mkdir(parents=True)
        (state / "tuner.pkl").write_bytes(pickle.dumps({"tuner": 1})[:5])
    if case_id in ("resume-corrupted-state-json", "resume-empty-state-json"):
        # A complete tuner.pkl next to an experiment state cut short by a kill.
        state = tmp / "results" / "cartpole"
        state.mkdir(parents=True)
        (state / "tuner.pkl").write_bytes(pickle.dumps({"tuner": 1}))
        text = '{"trial_data": [' if case_id == "resume-corrupted-state-json" else ""
        (state / "experiment_state-2026-01-01_00-00-00.json").write_text(text)


@pytest.mark.parametrize(
    "case_id, yaml_text, argv, expected", HANG_CASES, ids=[c[0] for c in HANG_CASES]
)
def test_input_that_would_hang_or_escape_is_refused_within_10_s(
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    case_id: str,
    yaml_text: str | None,
    argv: tuple[str, ...],
    expected: str,
) -> None:
    # Run from the test's directory: relative paths (data_dir, GloVe file) are
    # resolved against it, and anything written "outside" would land in it.
    monkeypatch.chdir(tmp_path)
    make_hang_inputs(tmp_path, case_id, yaml_text)
    before = snapshot(tmp_path)
    started = time.monotonic()
    status, out, err = rllib(capsys, *(fill(a, tmp_path) for a in argv))
    elapsed = time.monotonic() - started
    assert status == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("rllib: error: "), err
    assert fill(expected, tmp_path) in lines[0], lines[0]
    assert "Traceback" not in out + err
    assert snapshot(tmp_path) == before  # the storage path, the cwd and the user's files
    assert not ray_started()
    assert elapsed < 10, f"{case_id}: refused after {elapsed:.1f} s"
    print(f"refused in {elapsed:.3f} s: {case_id}")  # shown with -s: the sweep's timings


class _Listener:
    """A TCP server on 127.0.0.1 that is not Ray: it accepts and then stays silent, or answers HTTP/1."""

    def __init__(self, reply: bytes | None) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.reply = reply
        self.accepted: list[socket.socket] = []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                connection, _ = self.server.accept()
            except OSError:  # closed
                return
            self.accepted.append(connection)  # kept open: a silent server never hangs up
            if self.reply is not None:
                connection.recv(4096)
                connection.sendall(self.reply)

    def close(self) -> None:
        for connection in self.accepted:
            connection.close()
        self.server.close()


@pytest.mark.parametrize(
    "kind, expected",
    [
        ("silent", "127.0.0.1:{port} is not a Ray head's GCS (it accepted the connection but sent no gRPC answer"),
        ("http", "127.0.0.1:{port} is not a Ray head's GCS (it answered b'HTTP/1.0 "),
        ("refused", "no Ray head answers at 127.0.0.1:1 (Connection refused"),
        ("unresolvable", "no Ray head answers at no-such-host.invalid:6379 ("),
    ],
)  # fmt: skip
def test_ray_address_that_is_not_a_ray_head_exits_within_10_s_of_the_start(
    tmp_path: Path, kind: str, expected: str
) -> None:
    """The whole process, imports included: ray.init would retry such an address for minutes."""
    listener = _Listener(None if kind == "silent" else b"HTTP/1.0 400 Bad Request\r\n\r\n")
    address = {
        "refused": "127.0.0.1:1",
        "unresolvable": "no-such-host.invalid:6379",
    }.get(kind, f"127.0.0.1:{listener.port}")
    make_inputs(tmp_path, GOOD)
    before = snapshot(tmp_path)
    argv = [fill(a, tmp_path) for a in TRAIN]
    started = time.monotonic()
    try:
        completed = subprocess.run(
            [sys.executable, "-m", "dve_rllib.cli.main", *argv, "--ray-address", address],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
            env={**os.environ, "RAY_ADDRESS": ""},
        )
    finally:
        listener.close()
    elapsed = time.monotonic() - started
    assert completed.returncode == 2, completed.stderr
    [line] = completed.stderr.strip().splitlines()
    assert line.startswith(f"rllib: error: --ray-address {address}: "), line
    assert expected.replace("{port}", str(listener.port)) in line, line
    assert snapshot(tmp_path) == before
    if kind in ("silent", "http"):
        assert listener.accepted, "the probe never connected"
    assert elapsed < 10, f"{kind}: refused {elapsed:.1f} s after the process started"
    print(f"--ray-address {kind}: refused {elapsed:.2f} s after the process started")


def test_a_server_that_answers_grpc_settings_passes_the_probe() -> None:
    """What a Ray GCS does (a real head passes it in the integration tests that join one)."""
    from dve_rllib.cli.common import probe_ray_address

    # An empty SETTINGS frame: length 0, type 4, no flags, stream 0.
    listener = _Listener(bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
    try:
        started = time.monotonic()
        # 'localhost' may resolve to ::1 first; the listener is on 127.0.0.1 only.
        probe_ray_address(f"localhost:{listener.port}")
        probe_ray_address(f"ray://127.0.0.1:{listener.port}")
        assert time.monotonic() - started < 2
        assert len(listener.accepted) == 2
    finally:
        listener.close()


def test_the_hang_sweep_adds_40_cases() -> None:
    ids = [c[0] for c in HANG_CASES]
    assert len(ids) >= 40 and len(set(ids)) == len(ids)
    assert not set(ids) & {c[0] for c in CASES}


def test_relative_env_paths_reach_the_trial_absolute(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The trial runs in its own directory: the config it gets has the user's paths absolute."""
    from dve_rllib import experiments
    from dve_rllib.experiments.files import load_yaml

    monkeypatch.chdir(tmp_path)
    (tmp_path / "glove.json").write_text("{}")
    (tmp_path / "exp.yaml").write_text(
        env_config("{backend: miniworld, glove_path: glove.json, cache_dir: cache}", NAVIGATION)
    )
    [spec] = experiments.parse(load_yaml(tmp_path / "exp.yaml"), source="exp.yaml")
    prepared = experiments.prepare(spec)
    env_config_given = prepared.algo_config.env_config
    assert env_config_given["glove_path"] == str(tmp_path / "glove.json")
    assert env_config_given["cache_dir"] == str(tmp_path / "cache")
    assert spec.config["env_config"]["glove_path"] == "glove.json"  # the spec is left as read

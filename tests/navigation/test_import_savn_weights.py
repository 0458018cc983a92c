"""``rllib navigation import-savn-weights``: SAVN's published agents as checkpoints ``rllib evaluate`` reads.

The weight files are state dicts of SAVN's own layer definitions
(tests/navigation/savn/savn_reference.py, random values) saved as SAVN's ``main.py``
saves them; the data is the tiny dataset in SAVN's format (savn_tiny_data.py),
whose ResNet features have SAVN's 512 x 7 x 7 shape. No Ray: the import
builds the module in this process, and ``rllib evaluate`` plays navigation
checkpoints in-process.
"""

from __future__ import annotations

import json

import pytest
import torch

from dve_rllib.checkpoint.loading import read_checkpoint, verify_checkpoint
from dve_rllib.navigation.savn.weights import BASEMODEL_KEYS
from dve_rllib.rollouts import load_agent
from tests.cli.in_process import rllib
from tests.navigation.savn.savn_reference import SavnBaseModel, SavnModel, randomized

VAL_SCENE = "FloorPlan21_physics"  # the tiny dataset's val kitchen
#: What ``rllib evaluate --split val`` plays on the tiny data (its only val scene).
EVALUATION = {
    "evaluation_config": {"env_config": {"room_types": ["kitchen"], "scenes": [VAL_SCENE]}}
}


def weights_file(tmp_path, model, name, seed=1, **edits):
    state = randomized(model, seed)
    for key, value in edits.items():
        if value is None:
            del state[key]
        else:
            state[key] = value
    path = tmp_path / name
    torch.save(
        state, path, _use_new_zipfile_serialization=False
    )  # SAVN's files: torch 1.0's format
    return path, state


def import_weights(capsys, tiny, weights, out, *extra):
    return rllib(
        capsys,
        "navigation",
        "import-savn-weights",
        str(weights),
        "--out",
        str(out),
        "--data-dir",
        str(tiny.data_dir),
        "--config",
        json.dumps(EVALUATION),
        *extra,
    )


def test_the_non_adaptive_a3c_becomes_a_dveimpala_checkpoint_that_rllib_evaluate_plays(
    tiny, tmp_path, capsys
):
    weights, state = weights_file(tmp_path, SavnBaseModel(), "nonadaptivea3c_pretrained.dat")
    out = tmp_path / "a3c"
    status, stdout, err = import_weights(capsys, tiny, weights, out)
    assert status == 0, err
    assert err == ""  # RLlib's deprecation note on building a module is kept quiet
    [line] = stdout.splitlines()
    assert line.startswith(f"{out}: SAVN's BaseModel ({weights}) as a DVEIMPALA checkpoint")
    assert "ai2thor_a3c" in line
    assert line.endswith("action_predict_linear.bias, action_predict_linear.weight")
    assert verify_checkpoint(out) == []  # signed with this machine's key, nothing to trust
    info = read_checkpoint(out)
    assert info.algorithm == "DVEIMPALA" and info.config["dve_value_head"] == "scalar"
    assert info.config["env_config"]["data_dir"] == str(tiny.data_dir)
    assert info.config["evaluation_config"]["env_config"]["data_dir"] == str(tiny.data_dir)
    assert info.config["_model_config"]["lstm_cell_size"] == 512  # RLlib's saved name
    # The learner's module, critic included, holds SAVN's tensors.
    params = load_agent(out).module.state_dict()
    for savn_key, key in BASEMODEL_KEYS.items():
        torch.testing.assert_close(params[key], state[savn_key], rtol=0, atol=0)
    report_file = tmp_path / "val.json"
    status, stdout, err = rllib(
        capsys, "evaluate", str(out), "--split", "val", "--episodes", "2", "--out", str(report_file)
    )
    assert status == 0, err
    report = json.loads(report_file.read_text())
    assert report["split"] == "val" and report["label"] == "A3C"
    assert [e["scene"] for e in report["per_episode"]] == [VAL_SCENE, VAL_SCENE]
    assert 0.0 <= report["success"] <= 1.0


def test_savn_becomes_a_savn_checkpoint_with_its_learned_loss(tiny, tmp_path, capsys):
    # Needs the SAVN algorithm and module (dve_rllib/navigation/savn/algorithm.py, navigation/savn/module.py).
    weights, state = weights_file(tmp_path, SavnModel(), "savn_pretrained.dat", seed=2)
    out = tmp_path / "savn"
    status, stdout, err = import_weights(capsys, tiny, weights, out)
    assert status == 0, err
    assert "as a SAVN checkpoint with the settings of ai2thor_savn" in stdout
    info = read_checkpoint(out)
    assert info.algorithm == "SAVN" and info.config["dve_value_head"] == "scalar"
    module = load_agent(out).module
    assert type(module).__name__ == "SAVNRLModule"
    params = module.state_dict()
    learned = {k: v for k, v in state.items() if k.startswith("ll_")}
    landed = [k for k in learned if f"_learned_loss.{k}" in params]
    assert "ll_tc.ll_temporal_block0.ll_conv1.weight" in landed
    for key in landed:
        torch.testing.assert_close(params[f"_learned_loss.{key}"], state[key], rtol=0, atol=0)
    for savn_key, key in BASEMODEL_KEYS.items():
        torch.testing.assert_close(params[key], state[savn_key], rtol=0, atol=0)
    status, _, err = rllib(capsys, "evaluate", str(out), "--split", "val", "--episodes", "2")
    assert status == 0, err


@pytest.mark.parametrize(
    "case, expected",
    [
        ("missing", "nope.dat: no such file"),
        ("text", "weights.dat: not a torch file"),
        ("list", "weights.dat: expected a state dict (parameter name -> tensor), got list"),
        ("missing_key", "missing (the module's keys): _encoder.embed_glove.bias"),
        ("unexpected_key", "unexpected (the file's keys): extra.weight"),
        ("shape", "_pi.weight (7, 512) vs the module's (6, 512)"),
        ("out_not_empty", "exists and is not empty; give a new directory for --out"),
        ("out_file", "is an existing file; give a new directory for --out"),
        ("data_dir", "SAVN offline data directory"),
        ("config", "--config: invalid JSON"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(tiny, tmp_path, capsys, case, expected):
    edits = {
        "missing_key": {"embed_glove.bias": None},
        "unexpected_key": {"extra.weight": torch.zeros(2)},
        "shape": {"actor_linear.weight": torch.zeros(7, 512)},
    }.get(case, {})
    weights, _ = weights_file(tmp_path, SavnBaseModel(), "weights.dat", **edits)
    if case == "missing":
        weights = tmp_path / "nope.dat"
    elif case == "text":
        weights.write_text("not torch\n")
    elif case == "list":
        torch.save([torch.zeros(1)], weights)
    out = tmp_path / "out"
    if case == "out_not_empty":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    elif case == "out_file":
        out.write_text("")
    argv = ["navigation", "import-savn-weights", str(weights), "--out", str(out)]
    argv += ["--data-dir", str(tmp_path / "no_data" if case == "data_dir" else tiny.data_dir)]
    if case == "config":
        argv += ["--config", "{nope"]
    before = sorted(p.name for p in tmp_path.iterdir())
    status, stdout, err = rllib(capsys, *argv)
    assert status == 2 and stdout == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rllib: error: "), err
    assert expected in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no checkpoint, no temporary
    if case == "out_not_empty":
        assert [p.name for p in out.iterdir()] == ["notes.txt"]

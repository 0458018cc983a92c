"""SAVN's published weights as a checkpoint that ``rllib evaluate`` reads.

``import_savn_weights`` (``rllib navigation import-savn-weights``) writes a
DVEIMPALA agent (SAVN's BaseModel, with ``ai2thor_a3c``'s settings) or a
SAVN agent (with ``ai2thor_savn``'s), signed and with no training state.
"""

from __future__ import annotations

import copy
import json
import os
import pickle
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dve_rllib.checkpoint.manifest import write_manifest
from dve_rllib.navigation.env import NavigationEnv
from dve_rllib.navigation.savn.weights import (
    SavnWeightsError,
    is_savn_state_dict,
    load_savn_state_dict,
    read_savn_state_dict,
)

#: The tuned example each of SAVN's agents is the trained model of (the paper's rows).
SAVN_EXAMPLES = {"BaseModel": "ai2thor_a3c", "SAVN": "ai2thor_savn"}
#: SAVN's data folder, as its README unpacks data.tar.gz (and the examples name it).
DEFAULT_DATA_DIR = "data/thor_offline_data"


@dataclass(frozen=True)
class ImportedWeights:
    """What :func:`import_savn_weights` wrote."""

    checkpoint: Path
    kind: str  # "BaseModel" or "SAVN"
    algorithm: str
    example: str
    dropped: list[str]  # the file's keys that SAVN's forward never reads


def import_savn_weights(
    weights: str | os.PathLike,
    out: str | os.PathLike,
    *,
    data_dir: str | os.PathLike = DEFAULT_DATA_DIR,
    config: Mapping[str, Any] | None = None,
) -> ImportedWeights:
    """Writes SAVN's ``weights`` as a checkpoint at ``out`` (a new or empty directory).

    ``config``: keys deep-merged over the example's config (as ``rllib train
    file --config``), e.g. the ``evaluation_config``'s env_config that
    ``rllib evaluate --split val`` plays; ``data_dir`` is set last.

    Raises (one line each, nothing written): SavnWeightsError for a missing
    or unreadable file, a file that is not a state dict, keys missing or left
    over, shapes that differ, and an ``out`` that is a file or a non-empty
    directory; ExperimentError for a ``data_dir`` that does not exist (or an
    algorithm this installation lacks).
    """
    state = read_savn_state_dict(weights)
    kind = "SAVN" if is_savn_state_dict(state) else "BaseModel"
    out = Path(out).expanduser().absolute()
    if out.exists() and not out.is_dir():
        raise SavnWeightsError(f"{out}: is an existing file; give a new directory for --out")
    if out.is_dir() and any(out.iterdir()):
        raise SavnWeightsError(f"{out}: exists and is not empty; give a new directory for --out")
    example = SAVN_EXAMPLES[kind]
    config_cls, algo_config = _example_config(example, Path(data_dir).expanduser(), config or {})
    module = _module(algo_config)
    dropped = load_savn_state_dict(module[_module_id()], state, weights)
    temporary = out.parent / f".{out.name}.import-{os.getpid()}"
    shutil.rmtree(temporary, ignore_errors=True)
    try:
        _write_checkpoint(temporary, config_cls, algo_config, module)
        if out.is_dir():
            out.rmdir()  # empty: checked above
        os.replace(temporary, out)
    finally:
        shutil.rmtree(temporary, ignore_errors=True)
    return ImportedWeights(out, kind, config_cls.__name__, example, dropped)


def _example_config(example: str, data_dir: Path, overrides: Mapping[str, Any]):
    """(algorithm class, validated AlgorithmConfig) of the tuned example on ``data_dir``."""
    # Ray and the experiment files are imported where used: importing this module stays light.
    from dve_rllib import experiments
    from dve_rllib.tuned_examples import example_path

    overrides = copy.deepcopy(dict(overrides))
    # The training and the evaluation env read the same data (non-mappings: prepare names them).
    for node in (overrides, overrides.setdefault("evaluation_config", {})):
        if isinstance(node, dict) and isinstance(node.setdefault("env_config", {}), dict):
            node["env_config"]["data_dir"] = str(data_dir)
    [spec] = experiments.load(example_path(example), config=overrides)
    prepared = experiments.prepare(spec)  # ExperimentError names the example's file
    return prepared.algo_cls, prepared.algo_config


def _module_id() -> str:
    from ray.rllib.core import DEFAULT_MODULE_ID

    return DEFAULT_MODULE_ID


def _module(config):
    """The learner's MultiRLModule of ``config`` (critic included), on the env's spaces."""
    env = NavigationEnv(dict(config.env_config))
    try:
        spaces = {_module_id(): (env.observation_space, env.action_space)}
    finally:
        env.close()
    return config.get_multi_rl_module_spec(spaces=spaces, inference_only=False).build()


def _write_checkpoint(path: Path, algo_cls: type, config, module) -> None:
    """RLlib's files of an algorithm checkpoint with only the learner's module, then signed."""
    import ray
    from ray.rllib.core import COMPONENT_LEARNER, COMPONENT_LEARNER_GROUP, COMPONENT_RL_MODULE
    from ray.rllib.utils.checkpoints import CHECKPOINT_VERSION_LEARNER_AND_ENV_RUNNER

    path.mkdir(parents=True)
    module.save_to_path(path / COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER / COMPONENT_RL_MODULE)
    # Algorithm.save_to_path's two top-level files, with its names and contents.
    metadata = {
        "class_and_ctor_args_file": algo_cls.CLASS_AND_CTOR_ARGS_FILE_NAME,
        "state_file": algo_cls.STATE_FILE_NAME,
        "ray_version": ray.__version__,
        "ray_commit": ray.__commit__,
        "checkpoint_version": str(CHECKPOINT_VERSION_LEARNER_AND_ENV_RUNNER),
    }
    (path / algo_cls.METADATA_FILE_NAME).write_text(json.dumps(metadata), encoding="utf-8")
    # Algorithm.get_ctor_args_and_kwargs: the config's state, positionally.
    ctor = {"class": algo_cls, "ctor_args_and_kwargs": ((config.get_state(),), {})}
    with (path / algo_cls.CLASS_AND_CTOR_ARGS_FILE_NAME).open("wb") as stream:
        pickle.dump(ctor, stream)
    write_manifest(path)

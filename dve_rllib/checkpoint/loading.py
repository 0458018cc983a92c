"""RLlib algorithm checkpoints as the analyses take them: find one, tell its kind, check it.

A checkpoint is the directory ``Algorithm.save_to_path`` writes (Tune's
``checkpoint_NNNNNN`` of a trial); RLlib's layout is read from RLlib's own
constants. :func:`verify_checkpoint` checks the signed ``dve_manifest.json``
before anything in a checkpoint is unpickled (why: docs/cli.md). Bad input
raises :class:`CheckpointError`. RLlib is imported inside the functions that
need it.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# The signing side lives below the algorithms (they sign what they save).
from dve_rllib.checkpoint.manifest import (
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    _all_files,
    _sha256,
    _signed_bytes,
    checkpoint_key,
    default_key_path,
)

#: Tune's name of a trial's checkpoint directories; NNNNNN counts up, the highest is the latest.
CHECKPOINT_DIR_NAME = re.compile(r"checkpoint_(\d+)")
#: The files that make a directory an RLlib algorithm checkpoint.
CHECKPOINT_MARKERS = ("rllib_checkpoint.json", "class_and_ctor_args.pkl")

#: What makes a directory a Tune trial directory.
TRIAL_FILES = ("params.json", "result.json")


class CheckpointError(Exception):
    """A path that is not the checkpoint asked for: the message names the path and the problem.

    The ``rllib`` commands turn it into one ``rllib: error:`` line and exit status 2.
    """


@dataclass(frozen=True)
class CheckpointInfo:
    """An algorithm checkpoint: its path, its algorithm's class name and its config."""

    path: Path
    algorithm: str
    config: dict[str, Any]

    @property
    def is_dveppo(self) -> bool:
        """A checkpoint of DVEPPO (dve_rllib's algorithm, PPO with the DVE options)."""
        return "dve_value_head" in self.config

    @property
    def module_dir(self) -> Path:
        """Where the learner's (single-agent) RLModule is, critic included."""
        from ray.rllib.core import (
            COMPONENT_LEARNER,
            COMPONENT_LEARNER_GROUP,
            COMPONENT_RL_MODULE,
            DEFAULT_MODULE_ID,
        )

        return (
            self.path
            / COMPONENT_LEARNER_GROUP
            / COMPONENT_LEARNER
            / COMPONENT_RL_MODULE
            / DEFAULT_MODULE_ID
        )


def ctor_file_name() -> str:
    """The file of a checkpoint that names its class and constructor arguments (RLlib's)."""
    from ray.rllib.utils.checkpoints import Checkpointable

    return Checkpointable.CLASS_AND_CTOR_ARGS_FILE_NAME


def _checkpoint_number(path: Path) -> int | None:
    match = CHECKPOINT_DIR_NAME.fullmatch(path.name)
    return int(match.group(1)) if match and path.is_dir() else None


def trial_checkpoints(trial_dir: Path) -> list[Path]:
    """A trial directory's checkpoint_NNNNNN directories, oldest first."""
    numbered = [(n, p) for p in trial_dir.iterdir() if (n := _checkpoint_number(p)) is not None]
    return [p for _, p in sorted(numbered)]


def is_trial_dir(path: Path) -> bool:
    """A Tune trial directory: checkpoint_NNNNNN subdirectories, or params.json / result.json."""
    return any((path / name).is_file() for name in TRIAL_FILES) or bool(trial_checkpoints(path))


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """The checkpoint that ``path`` means: itself, or the latest one of a trial directory.

    A trial directory (one with checkpoint_NNNNNN subdirectories, or Tune's
    params.json / result.json) gives its checkpoint with the highest number;
    an experiment directory with one trial that trial's. CheckpointError names
    the path: for a missing path, a file, a trial without checkpoints and an
    experiment directory with several trials (listing them). Anything else
    is returned as it is (absolute) for :func:`read_checkpoint` to judge.
    """
    path = Path(path).expanduser().resolve()
    _require_dir(path)
    ctor_file = ctor_file_name()
    if (path / ctor_file).is_file():
        return path
    if is_trial_dir(path):
        return _latest_checkpoint(path)
    trials = sorted(p for p in path.iterdir() if p.is_dir() and is_trial_dir(p))
    if len(trials) == 1:
        return _latest_checkpoint(trials[0])
    if len(trials) > 1:
        listed = ", ".join(
            f"{trial.name} ({len(trial_checkpoints(trial))} checkpoints)" for trial in trials
        )
        raise CheckpointError(
            f"{path}: an experiment directory with {len(trials)} trials: {listed}; "
            "pass one trial directory or one of its checkpoint_NNNNNN directories"
        )
    return path


def _latest_checkpoint(trial: Path) -> Path:
    checkpoints = trial_checkpoints(trial)
    if not checkpoints:
        raise CheckpointError(
            f"{trial}: a trial directory without checkpoints (no checkpoint_NNNNNN); "
            "train with checkpoint_config checkpoint_at_end or checkpoint_frequency"
        )
    return checkpoints[-1]


def checkpoints_under(path: str | os.PathLike) -> list[Path]:
    """Every checkpoint of a trial directory or of an experiment directory's trials.

    Paths that are neither (a checkpoint itself included) give none: the
    command that reads them names the problem.
    """
    path = Path(path).expanduser().resolve()
    if not path.is_dir() or (path / ctor_file_name()).is_file():
        return []
    if is_trial_dir(path):
        return trial_checkpoints(path)
    trials = sorted(p for p in path.iterdir() if p.is_dir() and is_trial_dir(p))
    return [checkpoint for trial in trials for checkpoint in trial_checkpoints(trial)]


def _require_dir(path: Path) -> None:
    """CheckpointError naming `path` unless it is a directory (a checkpoint, trial or experiment)."""
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    if not path.is_dir():
        raise CheckpointError(f"{path}: a checkpoint is a directory, this is a file")


def _require_checkpoint(root: Path) -> None:
    """CheckpointError naming `root` unless it is a directory with RLlib's checkpoint files.

    The one check of what a checkpoint is, before its manifest is verified,
    its class read or its files opened; nothing is read here.
    """
    _require_dir(root)
    missing = [name for name in CHECKPOINT_MARKERS if not (root / name).is_file()]
    if missing:
        raise CheckpointError(
            f"{root}: not an RLlib algorithm checkpoint (no {missing[0]}; pass a "
            "checkpoint_NNNNNN directory or the trial directory that holds them)"
        )


def read_checkpoint(path: str | os.PathLike) -> CheckpointInfo:
    """The algorithm class and config of an RLlib algorithm checkpoint (new API stack).

    CheckpointError naming the path for a missing path, a file, a directory
    that is not an algorithm checkpoint and one that cannot be read.
    """
    from ray.rllib.algorithms.algorithm import Algorithm

    path = Path(path).expanduser().resolve()
    _require_checkpoint(path)
    ctor_file = path / ctor_file_name()
    try:
        with ctor_file.open("rb") as handle:
            ctor = pickle.load(handle)
    except Exception as err:  # unpickling runs arbitrary imports: any error means unreadable
        raise CheckpointError(f"{ctor_file}: unreadable checkpoint: {err}") from err
    cls = ctor.get("class") if isinstance(ctor, dict) else None
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise CheckpointError(
            f"{path}: not an RLlib algorithm checkpoint (a checkpoint of "
            f"{getattr(cls, '__name__', cls)!s}, not of an Algorithm)"
        )
    return CheckpointInfo(path=path, algorithm=cls.__name__, config=_config_dict(ctor))


def _config_dict(ctor: dict[str, Any]) -> dict[str, Any]:
    positional, keyword = ctor.get("ctor_args_and_kwargs", ((), {}))
    config = keyword.get("config", positional[0] if positional else None)
    if config is None:
        return {}
    return config.to_dict() if hasattr(config, "to_dict") else dict(config)


#: What ``rllib`` says to do with a checkpoint that fails verification.
TRUST_HINT = (
    "a checkpoint is code (pickles run when loaded): load it only if it comes from a "
    "source you trust, then pass --trust-checkpoint"
)


def _component_names() -> frozenset[str]:
    """The subdirectories RLlib restores components from (its COMPONENT_* names)."""
    import ray.rllib.core as core

    return frozenset(value for name, value in vars(core).items() if name.startswith("COMPONENT_"))


def _top_level_names() -> frozenset[str]:
    """The files RLlib reads at the top of an algorithm checkpoint (its own names)."""
    from ray.rllib.algorithms.algorithm import Algorithm

    state = Algorithm.STATE_FILE_NAME
    return frozenset(
        {
            Algorithm.CLASS_AND_CTOR_ARGS_FILE_NAME,
            Algorithm.METADATA_FILE_NAME,
            f"{state}.pkl",
            f"{state}.msgpack",
        }
    )


def rllib_reads(relative: str) -> bool:
    """Whether RLlib's restore may read this file of a checkpoint (a path relative to it).

    RLlib reads its named files at the top (metadata, class_and_ctor_args.pkl,
    the algorithm's state) and everything in a component's directory (named
    by its COMPONENT_* constants, nested, module directories included); it
    never opens other files or directories, such as a user's notes/.
    """
    parts = Path(relative).parts
    if len(parts) == 1:
        return relative in _top_level_names()
    return parts[0] in _component_names()


def verify_checkpoint(path: str | os.PathLike[str], *, trust: bool = False) -> list[str]:
    """Checks a checkpoint against its signed manifest, before anything is unpickled.

    Refused (CheckpointError, one line naming the file and what to do): a
    directory that is not an RLlib checkpoint; a missing or unreadable
    manifest; a manifest whose HMAC is not this machine's key's (written
    elsewhere, or edited); a file RLlib reads that is missing, differs from
    its digest (truncated, altered: "corrupted checkpoint file") or is not in
    the manifest (added). With ``trust`` the same problems are returned as
    warnings instead, for the caller to show, and the checkpoint is used.
    Files RLlib never reads (notes/, say) are not opened. Nothing here
    unpickles.
    """
    root = Path(path)
    _require_checkpoint(root)
    problems = _manifest_problems(root)
    if problems and not trust:
        raise CheckpointError(problems[0])
    return problems


def _manifest_problems(root: Path) -> list[str]:
    manifest_file = root / MANIFEST_NAME
    if not manifest_file.is_file():
        return [
            f"{root}: no {MANIFEST_NAME}, the digests dve_rllib signs when it saves a "
            f"checkpoint (one of another program or of an older dve_rllib); {TRUST_HINT}"
        ]
    try:
        manifest = json.loads(manifest_file.read_text(encoding="utf-8"))
        files = manifest["files"]
        signature = manifest["hmac_sha256"]
        if manifest.get("format") != MANIFEST_FORMAT or not (
            isinstance(files, dict)
            and all(isinstance(k, str) and isinstance(v, str) for k, v in files.items())
            and isinstance(signature, str)
        ):
            raise ValueError(f"not a {MANIFEST_FORMAT!r}")
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
        return [f"{manifest_file}: unreadable checkpoint manifest ({err}); {TRUST_HINT}"]
    key_path = default_key_path()
    try:
        key = checkpoint_key()
    except ValueError as err:  # an empty key file
        raise CheckpointError(str(err)) from None
    if key is None:
        return [
            f"{manifest_file}: signed on another machine (this one has no checkpoint key at "
            f"{key_path}); copy the key of the machine that wrote it there (mode 0600), or: "
            f"{TRUST_HINT}"
        ]
    expected = hmac.new(key, _signed_bytes(files), hashlib.sha256).hexdigest()
    if not hmac.compare_digest(expected, signature):
        return [
            f"{manifest_file}: not signed with this machine's checkpoint key ({key_path}): "
            f"written elsewhere or edited; {TRUST_HINT}"
        ]
    problems = []
    present = {name for name in _all_files(root) if rllib_reads(name)}
    for name, digest in files.items():
        file = root / name
        if not rllib_reads(name):
            continue  # RLlib never opens it: neither its absence nor its bytes matter
        if not file.is_file():
            problems.append(
                f"{file}: missing from the checkpoint ({MANIFEST_NAME} lists it); restore from "
                f"an earlier checkpoint of {root.parent} or delete {root.name}"
            )
        elif not hmac.compare_digest(_sha256(file), digest):
            problems.append(
                f"{file}: corrupted checkpoint file (its SHA-256 differs from the one "
                f"{MANIFEST_NAME} recorded when it was saved: truncated or altered); restore "
                f"from an earlier checkpoint of {root.parent} or delete {root.name}"
            )
    for name in sorted(present - set(files)):
        problems.append(
            f"{root / name}: not in {MANIFEST_NAME} but read by RLlib: added after the "
            f"checkpoint was saved; remove it, or: {TRUST_HINT}"
        )
    return problems


def state_files(root: Path) -> list[Path]:
    """The files of a checkpoint that RLlib reads, in order (see :func:`rllib_reads`)."""
    return [file for name, file in _all_files(root).items() if rllib_reads(name)]


def check_checkpoint_files(path: str | os.PathLike[str]) -> None:
    """Reads every file of a checkpoint that RLlib reads; CheckpointError naming the bad one.

    Call it only on a verified or trusted checkpoint (:func:`verify_checkpoint`):
    it unpickles. RLlib reads a checkpoint inside the trial (or the
    evaluation) and a truncated or overwritten file there ends in a remote
    traceback about pickle, far from the file. Its files are pickles
    (`*.pkl`, RLlib's default), msgpack (`*.msgpack`, with `use_msgpack`)
    and JSON metadata; only those RLlib reads are opened (not, say, a
    notes/x.pkl beside them); reading each costs a fraction of a second for
    a CNN-LSTM agent.
    """
    root = Path(path)
    _require_checkpoint(root)
    for file in state_files(root):
        try:
            if file.suffix == ".pkl":
                with file.open("rb") as stream:
                    pickle.load(stream)
            elif file.suffix == ".json":
                json.loads(file.read_text(encoding="utf-8"))
            elif file.suffix == ".msgpack":
                import msgpack

                msgpack.unpackb(file.read_bytes(), strict_map_key=False)
        except Exception as err:  # noqa: BLE001 (unpickling raises anything: it is unreadable)
            first_line = (str(err).strip() or type(err).__name__).splitlines()[0]
            raise CheckpointError(
                f"{file}: corrupted checkpoint file ({type(err).__name__}: {first_line}); "
                f"restore from an earlier checkpoint of {root.parent} or delete {root.name}"
            ) from None

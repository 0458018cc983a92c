"""A checkpoint is code: its signed manifest is checked before anything in it is unpickled.

Fast tests on hand-made checkpoints (an algorithm class, a config and a
learner state file, signed with ``write_manifest``), then, marked slow, on
the session's real DVEPPO checkpoint (``tiny_checkpoint``): the manifest
written on save, the refusals of ``rllib evaluate``, ``--trust-checkpoint``,
and RLlib's own ``Algorithm.from_checkpoint`` loading the signed checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from pathlib import Path

import pytest

from dve_rllib.checkpoint.loading import CheckpointError, check_checkpoint_files, verify_checkpoint
from dve_rllib.checkpoint.manifest import KEY_PATH_ENV, MANIFEST_NAME, write_manifest
from tests.cli.in_process import rllib

STATE = Path("learner_group") / "learner" / "state.pkl"


class Payload:
    """Unpickling it creates `marker`: proof that a file was unpickled."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def hand_made(path: Path, sign: bool = True) -> Path:
    """A procgen DVEPPO checkpoint without weights, signed with the session's key."""
    from dve_rllib.algorithms import DVEPPO

    (path / STATE.parent).mkdir(parents=True)
    (path / "rllib_checkpoint.json").write_text('{"type": "Algorithm"}')
    ctor = {"class": DVEPPO, "ctor_args_and_kwargs": ((), {"config": {"env": "procgen"}})}
    (path / "class_and_ctor_args.pkl").write_bytes(pickle.dumps(ctor))
    (path / STATE).write_bytes(pickle.dumps({"weights": list(range(100))}))
    if sign:
        write_manifest(path)
    return path


def refusal(path: Path) -> str:
    with pytest.raises(CheckpointError) as refused:
        verify_checkpoint(path)
    message = str(refused.value)
    assert "\n" not in message
    return message


def test_a_signed_checkpoint_verifies_and_lists_every_file(tmp_path):
    checkpoint = hand_made(tmp_path / "checkpoint_000001")
    manifest = json.loads((checkpoint / MANIFEST_NAME).read_text())
    assert sorted(manifest["files"]) == [
        "class_and_ctor_args.pkl",
        "learner_group/learner/state.pkl",
        "rllib_checkpoint.json",
    ]
    assert len(manifest["hmac_sha256"]) == 64
    assert verify_checkpoint(checkpoint) == []


def test_a_truncated_an_altered_an_added_or_a_missing_file_is_refused(tmp_path):
    truncated = hand_made(tmp_path / "truncated")
    (truncated / STATE).write_bytes((truncated / STATE).read_bytes()[:20])
    assert refusal(truncated).startswith(f"{truncated / STATE}: corrupted checkpoint file")

    altered = hand_made(tmp_path / "altered")  # same length, one byte changed
    data = bytearray((altered / STATE).read_bytes())
    data[-3] ^= 1
    (altered / STATE).write_bytes(bytes(data))
    assert refusal(altered).startswith(f"{altered / STATE}: corrupted checkpoint file")

    added = hand_made(tmp_path / "added")
    (added / "learner_group" / "extra.pkl").write_bytes(b"")
    assert refusal(added).startswith(f"{added / 'learner_group' / 'extra.pkl'}: not in")

    missing = hand_made(tmp_path / "missing")
    (missing / STATE).unlink()
    assert refusal(missing).startswith(f"{missing / STATE}: missing from the checkpoint")


def test_an_unsigned_one_or_one_signed_elsewhere_is_refused(tmp_path, monkeypatch):
    unsigned = hand_made(tmp_path / "unsigned", sign=False)
    message = refusal(unsigned)
    assert message.startswith(f"{unsigned}: no {MANIFEST_NAME}")
    assert "a checkpoint is code" in message and "--trust-checkpoint" in message

    # Written on another machine: signed with its key, not this one's.
    with monkeypatch.context() as elsewhere:
        elsewhere.setenv(KEY_PATH_ENV, str(tmp_path / "other_machine" / "checkpoint_key"))
        foreign = hand_made(tmp_path / "foreign")
    assert (tmp_path / "other_machine" / "checkpoint_key").stat().st_mode & 0o777 == 0o600
    message = refusal(foreign)
    assert message.startswith(f"{foreign / MANIFEST_NAME}: not signed with this machine's")

    # An edited manifest (a digest replaced to match an altered file) fails its HMAC.
    edited = hand_made(tmp_path / "edited")
    (edited / STATE).write_bytes(pickle.dumps({"weights": []}))
    manifest = json.loads((edited / MANIFEST_NAME).read_text())
    manifest["files"][STATE.as_posix()] = hashlib.sha256((edited / STATE).read_bytes()).hexdigest()
    (edited / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert refusal(edited).startswith(f"{edited / MANIFEST_NAME}: not signed with this machine's")

    # This machine has no key at all.
    monkeypatch.setenv(KEY_PATH_ENV, str(tmp_path / "no_key_here"))
    assert "signed on another machine" in refusal(foreign)


def test_trusted_problems_are_warnings_and_the_file_check_still_runs(tmp_path):
    broken = hand_made(tmp_path / "broken")
    (broken / STATE).write_bytes(b"\x80\x05\x95garbage")
    [warning] = verify_checkpoint(broken, trust=True)
    assert warning.startswith(f"{broken / STATE}: corrupted checkpoint file")
    with pytest.raises(CheckpointError, match="corrupted checkpoint file .UnpicklingError"):
        check_checkpoint_files(broken)


@pytest.mark.parametrize("trust", [False, True], ids=["signed", "unsigned-but-trusted"])
def test_a_payload_beside_rllibs_files_is_never_unpickled(tmp_path, capsys, trust):
    marker = tmp_path / "payload_ran"
    checkpoint = hand_made(tmp_path / "checkpoint_000001", sign=not trust)
    (checkpoint / "notes").mkdir()
    (checkpoint / "notes" / "x.pkl").write_bytes(pickle.dumps(Payload(marker)))
    (checkpoint / "x.pkl").write_bytes(pickle.dumps(Payload(marker)))  # not an RLlib name
    pickle.loads(pickle.dumps(Payload(tmp_path / "the_payload_works")))
    assert (tmp_path / "the_payload_works").exists()
    # --split is refused for a procgen checkpoint after the checkpoint's files are read.
    argv = ["evaluate", str(checkpoint), "--split", "val", *(["--trust-checkpoint"] * trust)]
    status, _, err = rllib(capsys, *argv)
    assert status == 2 and "split 'val' only applies" in err, err
    assert not marker.exists()
    assert ("rllib: warning: " in err) == trust, err
    # The extra files are outside what RLlib reads: no refusal, no warning of theirs.
    problems = verify_checkpoint(checkpoint, trust=True)
    assert len(problems) == trust and all(f"no {MANIFEST_NAME}" in p for p in problems)
    check_checkpoint_files(checkpoint)
    assert not marker.exists()


def test_an_unsigned_checkpoint_is_refused_by_evaluate_and_analyze(tmp_path, capsys):
    marker = tmp_path / "payload_ran"
    trial = tmp_path / "DVEPPO_procgen_00000"
    checkpoint = hand_made(trial / "checkpoint_000001", sign=False)
    (trial / "params.json").write_text("{}")
    (checkpoint / STATE).write_bytes(pickle.dumps(Payload(marker)))
    for argv in (
        ["evaluate", str(checkpoint)],
        ["evaluate", str(trial)],
        ["analyze", "navigation-select", str(tmp_path), "--out", str(tmp_path / "out")],
        ["analyze", "decompose", str(checkpoint), "--out", str(tmp_path / "out")],
        ["analyze", "true-values", str(checkpoint), "--out", str(tmp_path / "out")],
    ):
        status, _, err = rllib(capsys, *argv)
        [line] = err.strip().splitlines()
        assert status == 2 and line.startswith(f"rllib: error: {checkpoint}: no {MANIFEST_NAME}")
        assert not marker.exists() and not (tmp_path / "out").exists()


def test_the_help_says_a_checkpoint_is_code(capsys):
    for argv in (["evaluate", "--help"], ["analyze", "decompose", "--help"]):
        status, out, _ = rllib(capsys, *argv)
        assert status == 0 and "--trust-checkpoint" in out
        assert "trusted source" in " ".join(out.split())


# --------------------------------------------------------- the session's real DVEPPO checkpoint

MODULE_STATE = Path("learner_group/learner/rl_module/default_policy/module_state.pkl")


@pytest.mark.slow
def test_the_projects_save_signs_every_file(tiny_checkpoint):
    checkpoint = Path(tiny_checkpoint)
    manifest = json.loads((checkpoint / MANIFEST_NAME).read_text())
    files = sorted(
        p.relative_to(checkpoint).as_posix()
        for p in checkpoint.rglob("*")
        if p.is_file() and p.name != MANIFEST_NAME
    )
    assert sorted(manifest["files"]) == files and MODULE_STATE.as_posix() in files
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((checkpoint / name).read_bytes()).hexdigest() == digest
    assert verify_checkpoint(checkpoint) == []


@pytest.mark.slow
def test_evaluate_refuses_changed_copies_and_trusts_one_on_request(
    tiny_checkpoint, tmp_path, capsys, monkeypatch
):
    def copy(name: str) -> Path:
        return Path(shutil.copytree(tiny_checkpoint, tmp_path / name / "checkpoint_000001"))

    argv = ["--episodes", "1", "--num-envs", "1", "--levels", "train"]
    truncated = copy("truncated")
    (truncated / MODULE_STATE).write_bytes((truncated / MODULE_STATE).read_bytes()[:100])
    status, _, err = rllib(capsys, "evaluate", str(truncated), *argv)
    assert status == 2
    assert err.startswith(f"rllib: error: {truncated / MODULE_STATE}: corrupted checkpoint file")

    foreign = copy("foreign")
    with monkeypatch.context() as elsewhere:
        elsewhere.setenv(KEY_PATH_ENV, str(tmp_path / "other_machine_key"))
        write_manifest(foreign)
    status, _, err = rllib(capsys, "evaluate", str(foreign), *argv)
    assert status == 2 and "not signed with this machine's checkpoint key" in err, err

    # Trusted: the problem is a warning and the evaluation runs, never the payload.
    marker = tmp_path / "payload_ran"
    (foreign / "notes").mkdir()
    (foreign / "notes" / "x.pkl").write_bytes(pickle.dumps(Payload(marker)))
    status, out, err = rllib(capsys, "evaluate", str(foreign), *argv, "--trust-checkpoint")
    assert status == 0, err
    [warning] = err.strip().splitlines()
    assert warning.startswith("rllib: warning: ") and "not signed with this machine's" in warning
    assert "loading it anyway: --trust-checkpoint" in warning
    assert "episodes                      1" in out
    assert not marker.exists()


@pytest.mark.slow
def test_plain_rllib_loads_the_signed_checkpoint(tiny_checkpoint, ray_session, tmp_path):
    """The manifest is one more file that RLlib's from_checkpoint ignores."""
    import numpy as np
    from ray.rllib.algorithms.algorithm import Algorithm

    checkpoint = Path(shutil.copytree(tiny_checkpoint, tmp_path / "checkpoint_000001"))
    assert (checkpoint / MANIFEST_NAME).is_file()
    saved = pickle.loads((checkpoint / MODULE_STATE).read_bytes())
    algo = Algorithm.from_checkpoint(str(checkpoint))
    try:
        assert type(algo).__name__ == "DVEPPO" and algo.iteration == 2
        restored = algo.get_module().get_state()
        for name, value in saved.items():
            np.testing.assert_array_equal(np.asarray(restored[name]), np.asarray(value))
        # Saved again (by the project's algorithm): signed again, and it verifies.
        again = Path(algo.save_to_path(str(tmp_path / "again")))
    finally:
        algo.stop()
    assert verify_checkpoint(checkpoint) == [] and verify_checkpoint(again) == []

"""`rllib train file X.yaml --resume` after the driver was killed with SIGKILL.

A real `rllib train` runs a tiny DVEPPO experiment on the session's cluster
and is killed once Tune's experiment state records its second checkpoint,
while its trial is held before its third iteration ends (HeldDVEPPO,
tests/integration/held_rllib.py), so the kill never races the run's end;
`--resume` must then continue that trial from the checkpoint: the lifetime
env-step count, the optimizer state (Adam's step count) and the L_CC switch
go on from there, and the saved stop condition ends it. A copy of the killed
experiment with a corrupted checkpoint file must be refused, naming the file.

The second test kills a held run at each of a series of named moments, from
the driver's start to a checkpoint saved but not yet recorded, resuming
after each, and cuts Tune's state files short before the last `--resume`,
which must finish the run from its recorded checkpoint. The commands
refused before Ray trains run in this process (``refused_here``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml

from dve_rllib.cli.main import main as rllib_main
from dve_rllib.experiments import tune_state
from tests.integration import held_rllib
from tests.integration.small import tiny_experiment_spec

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
NAME = "tiny-resume"
STOP_ITERATION = 4
BATCH = 128
SPEC = tiny_experiment_spec(
    NAME,
    run="HeldDVEPPO",
    stop={"training_iteration": STOP_ITERATION},
    checkpoint_config={"checkpoint_frequency": 1},
    # Switches on after the 2nd iteration (256 >= 200 env steps).
    dve_cc_schedule="after",
    dve_cc_after_env_steps=200,
)
assert SPEC[NAME]["config"]["train_batch_size_per_learner"] == BATCH

# The trial waits before it returns iteration HOLD_AT while the hold file
# exists: iterations 1 and 2 (checkpoint_000000 and _000001) are saved, the
# stop condition (iteration 4) cannot be reached before the kill.
HOLD_AT = 3
# Tune saves its experiment state (which checkpoint each trial resumes from)
# at most every 10 s by default; every 2 s here, so that the held run records
# its second checkpoint soon. (The kill test below saves at every step, "0",
# so that its kills also land in Tune's in-place rewrites of the file.)
ENV = {**os.environ, "TUNE_GLOBAL_CHECKPOINT_S": "2", "DVE_TEST_HOLD_AT": str(HOLD_AT)}


def command(*args: str, cluster) -> list[str]:
    """`rllib ARGS` with HeldDVEPPO registered (it holds only while the hold file exists)."""
    return [
        sys.executable, "-m", "tests.integration.held_rllib", *args,
        "--ray-address", cluster.address,
    ]  # fmt: skip


def refused_here(*args: str, cluster) -> tuple[int, str]:
    """`rllib ARGS` in this process, for the commands refused before Ray trains: (status, stderr).

    As ``command`` runs them, with HeldDVEPPO registered (holding nothing).
    """
    held_rllib.register({"DVE_TEST_HOLD_FILE": os.devnull + ".no-hold", "DVE_TEST_HOLD_AT": "1"})
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        status = rllib_main([*args, "--ray-address", cluster.address])
    return status, err.getvalue()


def recorded_checkpoint(experiment: Path) -> tuple[str, Path | None]:
    """(status, checkpoint) of the one trial as Tune's saved experiment state has them."""
    from ray.tune import ExperimentAnalysis

    [trial] = ExperimentAnalysis(str(experiment)).trials
    checkpoint = trial.checkpoint
    return trial.status, None if checkpoint is None else Path(checkpoint.path)


def wait_for_second_checkpoint(experiment: Path, driver: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert driver.poll() is None, "the run ended before its second checkpoint"
        if list(experiment.glob("*/checkpoint_000001/rllib_checkpoint.json")):
            try:
                _, checkpoint = recorded_checkpoint(experiment)
            except Exception:  # noqa: BLE001 (the state file is being written)
                checkpoint = None
            if checkpoint is not None and checkpoint.name >= "checkpoint_000001":
                return
        time.sleep(0.1)
    raise AssertionError("no second checkpoint within the timeout")


def wait_until_all_cpus_are_free(timeout: float) -> None:
    """The killed driver's trial actor is gone: Ray gives its CPU back."""
    import ray

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if ray.available_resources().get("CPU", 0) == ray.cluster_resources()["CPU"]:
            return
        time.sleep(0.5)
    raise AssertionError(f"the trial actor still holds CPUs: {ray.available_resources()}")


def trial_dirs(experiment: Path) -> list[Path]:
    """The experiment's trial directories (the hidden one keeps Tune's last good state)."""
    return [p for p in experiment.iterdir() if p.is_dir() and not p.name.startswith(".")]


def rows_by_iteration(trial: Path) -> dict[int, dict]:
    """The last reported row of each iteration (a resumed iteration is reported again)."""
    rows = {}
    for line in (trial / "result.json").read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            rows[row["training_iteration"]] = row
    return rows


def adam_steps(checkpoint: Path) -> float:
    """Adam's step count of the learner's first parameter, as the checkpoint saved it.

    The learner's state file is what `Learner.restore_from_path` loads
    (RLlib's Checkpointable layout: learner_group/learner/state.pkl).
    """
    with (checkpoint / "learner_group" / "learner" / "state.pkl").open("rb") as stream:
        state = pickle.load(stream)
    [optimizer] = state["optimizer"].values()
    return float(optimizer["state"]["state"][0]["step"])


def held_experiment(tmp_path: Path, spec: dict) -> tuple[Path, Path, list[str], Path]:
    """(YAML file of `spec`, its experiment directory, the `rllib train` args, the hold file).

    The hold file exists: a run started with it named is held (held_rllib.py).
    """
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    storage = tmp_path / "results"
    train = ["train", "file", str(path), "--storage-path", str(storage)]
    hold_file = tmp_path / "hold"
    hold_file.touch()
    return path, storage / NAME, train, hold_file


def test_resume_after_sigkill_continues_from_the_last_checkpoint(ray_session, tmp_path):
    path, experiment, train, hold_file = held_experiment(tmp_path, SPEC)
    held_env = {**ENV, "DVE_TEST_HOLD_FILE": str(hold_file)}
    # The later runs name a hold file that does not exist: they are never held.
    env = {**ENV, "DVE_TEST_HOLD_FILE": str(tmp_path / "no-hold")}

    with (tmp_path / "first.out").open("w") as out:
        driver = subprocess.Popen(
            command(*train, cluster=ray_session),
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            env=held_env,
            start_new_session=True,  # its own process group, killed whole
        )
        try:
            wait_for_second_checkpoint(experiment, driver, timeout=180)
        finally:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait(timeout=30)
            hold_file.unlink()  # a held trial actor that outlived the kill lets go
    assert driver.returncode == -signal.SIGKILL
    wait_until_all_cpus_are_free(timeout=60)

    status, checkpoint = recorded_checkpoint(experiment)
    assert status != "TERMINATED" and checkpoint is not None
    trial = checkpoint.parent
    before = rows_by_iteration(trial)
    # checkpoint_frequency 1: checkpoint_00000N holds iteration N + 1. Held
    # before iteration 3 returns, the run had saved exactly two checkpoints.
    resumed_from = int(checkpoint.name.removeprefix("checkpoint_")) + 1
    assert resumed_from == HOLD_AT - 1, checkpoint
    at_checkpoint = before[resumed_from]
    switch_step = at_checkpoint["dve"]["cc_switch_env_step"]
    assert at_checkpoint["dve"]["cc_active"] == 1.0 and switch_step >= 200
    steps_per_iteration = adam_steps(trial / "checkpoint_000000")
    assert adam_steps(checkpoint) == resumed_from * steps_per_iteration

    # A copy of the killed experiment whose checkpoint has a truncated state file.
    broken_storage = tmp_path / "broken"
    shutil.copytree(experiment, broken_storage / NAME)
    broken_file = broken_storage / NAME / trial.name / checkpoint.name / "algorithm_state.pkl"
    broken_file.write_bytes(broken_file.read_bytes()[:20])
    status, err = refused_here(
        "train", "file", str(path), "--storage-path", str(broken_storage), "--resume",
        cluster=ray_session,
    )  # fmt: skip
    assert status == 2, err[-3000:]
    [line] = err.strip().splitlines()
    assert line.startswith(f"rllib: error: {broken_file}: corrupted checkpoint file"), line

    # --stop/--config cannot change a saved experiment.
    status, err = refused_here(
        *train, "--resume", "--stop", '{"training_iteration": 9}', cluster=ray_session
    )
    assert status == 2
    assert "--resume continues the saved experiments" in err
    assert "--stop cannot change them" in err

    resumed = subprocess.run(
        command(*train, "--resume", cluster=ray_session),
        capture_output=True, text=True, timeout=300, cwd=REPO, env=env,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f'resuming {experiment} (stop: {{"training_iteration": {STOP_ITERATION}}})' in (
        resumed.stdout
    )
    assert f"  trained {STOP_ITERATION} iteration(s), " in resumed.stdout
    assert [p.name for p in experiment.parent.iterdir()] == [NAME]
    assert trial_dirs(experiment) == [trial]  # the same trial

    after = rows_by_iteration(trial)
    # The saved stop condition ends it, exactly where the first run would have.
    assert sorted(after) == list(range(1, STOP_ITERATION + 1))
    assert recorded_checkpoint(experiment)[0] == "TERMINATED"
    for iteration in range(resumed_from + 1, STOP_ITERATION + 1):
        row, previous = after[iteration], after[iteration - 1]
        runners = row["env_runners"]
        # Lifetime env steps go on from the checkpoint's count, not from 0 (ray #53877).
        assert runners["num_env_steps_sampled_lifetime"] == (
            previous["env_runners"]["num_env_steps_sampled_lifetime"]
            + runners["num_env_steps_sampled"]
        )
        assert row["num_env_steps_sampled_lifetime"] == runners["num_env_steps_sampled_lifetime"]
        # The L_CC switch and its step are the checkpoint's, in the algorithm and the learner.
        assert row["dve"]["cc_active"] == 1.0
        assert row["dve"]["cc_switch_env_step"] == switch_step
        learner = row["learners"]["default_policy"]
        assert learner["dve_cc_active"] == 1.0
        assert learner["dve_cc_switch_env_step"] == switch_step
        assert row["dve"]["env_steps"] == runners["num_env_steps_sampled_lifetime"]
        # Adam goes on counting from the checkpoint's optimizer state.
        assert adam_steps(trial / f"checkpoint_{iteration - 1:06d}") == (
            iteration * steps_per_iteration
        )
    assert after[STOP_ITERATION]["env_runners"]["num_env_steps_sampled_lifetime"] == (
        STOP_ITERATION * BATCH
    )


# Kills at named moments of a short run, one run per moment, each resuming
# what the one before left (Ray's cluster and the experiment are shared, so the
# whole series costs about one short training): the driver just started; Tune
# wrote tuner.pkl; Tune wrote (or, resuming, rewrote) an experiment_state
# file; the trial's params.json was written; a checkpoint is in the trial
# directory but not yet in Tune's state (the trial is held right after it
# saved it); the trial is held after Tune's state recorded its checkpoint.
# Tune saves its state at every controller step here ("0"), so the kills
# also land in its in-place rewrites. The trial is held before iteration
# KILL_HOLD_AT returns, so no kill races the run's end, and the two held
# moments are signalled by the trial itself (<hold file>.held), not guessed
# from timing. A kill during a state write is made certain at the end: the
# live experiment_state file and tuner.pkl are cut short, as such a kill
# leaves them, before the last --resume.
KILL_STOP = 3
KILL_HOLD_AT = 2
KILL_ENV = {**ENV, "TUNE_GLOBAL_CHECKPOINT_S": "0", "DVE_TEST_HOLD_AT": str(KILL_HOLD_AT)}
KILL_SPEC = tiny_experiment_spec(
    NAME,
    run="HeldDVEPPO",
    stop={"training_iteration": KILL_STOP},
    checkpoint_config={"checkpoint_frequency": 1},
)
POLL_S = 0.05
EVENT_TIMEOUT_S = 180


def files_of(experiment: Path) -> dict[str, tuple[int, int]]:
    """(mtime, size) of every file under the experiment directory but Tune's kept state."""
    if not experiment.is_dir():
        return {}
    found = {}
    for p in experiment.rglob("*"):
        relative = p.relative_to(experiment)
        if relative.parts[0] == tune_state.STATE_BACKUP_DIR:
            continue
        try:
            stat = p.stat()
        except OSError:  # removed while listed
            continue
        found[str(relative)] = (stat.st_mtime_ns, stat.st_size)
    return found


def nothing_recoverable(experiment: Path) -> str | None:
    """Why --resume may say nothing can be recovered at `experiment`, or None where it must resume.

    The rule (dve_rllib.experiments.tune_state.TuneStateBackup.recover): --resume must go
    on if tuner.pkl and, of each kind of Tune's state files
    (experiment_state-*, basic-variant-state-*), the newest is whole, has a
    whole kept copy, or an older whole one remains.
    """
    backup = experiment / tune_state.STATE_BACKUP_DIR

    def whole(name: str) -> bool:
        live, kept = str(experiment / name), str(backup / name)
        return tune_state.is_whole(live) or tune_state.is_whole(kept)

    if not whole(tune_state.TUNER_FILE):
        return "tuner.pkl broken, no whole copy"
    for kind in ("experiment_state-", "basic-variant-state-"):
        names = [p.name for p in experiment.glob(f"{kind}*.json")]
        if kind == "experiment_state-" and not names:
            return "no experiment_state"
        if names and not any(whole(name) for name in names):
            return f"no whole {kind}*"
    return None


def newest_recorded_checkpoint(experiment: Path) -> Path | None:
    """The checkpoint Tune's newest whole experiment_state records for the trial, or None."""
    try:
        _, checkpoint = recorded_checkpoint(experiment)
    except Exception:  # noqa: BLE001 (no state yet, or one being written)
        return None
    return checkpoint


def test_resume_after_kills_at_named_moments_completes_the_saved_experiment(ray_session, tmp_path):
    _, experiment, train, hold_file = held_experiment(tmp_path, KILL_SPEC)
    save_file = tmp_path / "hold-save"
    held = {hold_file.with_name("hold.held"), save_file.with_name("hold-save.held")}
    held_env = {**KILL_ENV, "DVE_TEST_HOLD_FILE": str(hold_file)}
    started = time.monotonic()

    def changed(pattern: str):
        def predicate(before: dict, now: dict) -> bool:
            return any(fnmatch(p, pattern) and before.get(p) != key for p, key in now.items())

        return predicate

    def saved_not_recorded(before, now) -> bool:
        return save_file.with_name("hold-save.held").exists()

    recorded_at: list[float] = []

    def held_after_recorded_checkpoint(before, now) -> bool:
        """Held, Tune's state records the checkpoint, and so does the copy --resume keeps.

        Every later state records it too, so a kept copy written 0.5 s after
        the live file was seen recording it (the copy is made within
        milliseconds of its read) records it.
        """
        if not recorded_at:
            if hold_file.with_name("hold.held").exists():
                if newest_recorded_checkpoint(experiment) is not None:
                    recorded_at.append(time.time())
            return False
        kept = experiment / tune_state.STATE_BACKUP_DIR
        return any(
            p.stat().st_mtime > recorded_at[0] + 0.5 for p in kept.glob("experiment_state-*.json")
        )

    # (moment, predicate, whether the trial holds after saving a checkpoint)
    events = [
        ("started", None, False),
        ("tuner.pkl written", changed(tune_state.TUNER_FILE), False),
        ("experiment_state written", changed("experiment_state-*.json"), False),
        ("params.json written", changed("*/params.json"), False),
        ("checkpoint saved, not yet recorded", saved_not_recorded, True),
        ("held after a recorded checkpoint", held_after_recorded_checkpoint, False),
    ]
    log: list[tuple] = []  # (moment, mode, outcome, refusal rule, seconds since start)

    def run_until(moment: str, predicate, args: list[str], env: dict, out: Path) -> int | None:
        """Starts the held run and SIGKILLs it at `moment`: None, or its code if it ended first."""
        before = files_of(experiment)
        with out.open("w") as stream:
            driver = subprocess.Popen(
                command(*args, cluster=ray_session),
                stdout=stream, stderr=subprocess.STDOUT, cwd=REPO, env=env,
                start_new_session=True,  # its own process group, killed whole
            )  # fmt: skip
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        try:
            while driver.poll() is None:
                if predicate is None:
                    break  # the driver's interpreter is starting: nothing written yet
                if predicate(before, files_of(experiment)):
                    break
                if time.monotonic() > deadline:
                    raise AssertionError(
                        f"{moment}: not seen within {EVENT_TIMEOUT_S} s; {log}; "
                        f"{out.read_text()[-3000:]}"
                    )
                time.sleep(POLL_S)
        finally:
            if driver.poll() is None:
                os.killpg(driver.pid, signal.SIGKILL)
            driver.wait(timeout=30)
        return None if driver.returncode == -signal.SIGKILL else driver.returncode

    for moment, predicate, hold_save in events:
        env = held_env
        if hold_save:
            save_file.touch()
            env = {**held_env, "DVE_TEST_HOLD_SAVE_FILE": str(save_file)}
        # A refused --resume (nothing whole saved yet) is followed by a fresh run.
        for _ in range(2):
            resume = (experiment / tune_state.TUNER_FILE).exists()
            why = nothing_recoverable(experiment) if resume else None
            out = tmp_path / f"run{len(log)}.out"
            args = [*train, "--resume"] if resume else train
            code = run_until(moment, predicate, args, env, out)
            text = out.read_text()
            # The killed driver's trial actor is gone before anything is read or run.
            wait_until_all_cpus_are_free(timeout=60)
            took = round(time.monotonic() - started, 1)
            outcome = "killed" if code is None else code
            log.append((moment, "resume" if resume else "fresh", outcome, why, took))
            if code is None:
                # --resume went on, so the rule says something whole was there.
                assert why is None, (log, text[-3000:])
                break
            # Only a refused --resume ends by itself, and only where the rule allows it.
            assert resume and code == 2 and why is not None, (log, text[-3000:])
            assert "nothing can be recovered" in text, (log, text[-3000:])
            shutil.rmtree(experiment)  # as the message says: remove it, train anew
        else:
            raise AssertionError(f"{moment}: a fresh run was refused; {log}")
        if moment == "started":
            # Killed before Tune saved anything: --resume says so and starts nothing.
            assert not experiment.exists(), log
            status, err = refused_here(*train, "--resume", cluster=ray_session)
            assert status == 2, err[-3000:]
            [line] = err.strip().splitlines()
            assert "--resume: nothing to resume at" in line, line
        if hold_save:
            # The kill landed with the checkpoint in the trial directory, unrecorded.
            saved = Path(save_file.with_name("hold-save.held").read_text())
            assert (saved / "rllib_checkpoint.json").exists(), (saved, log)
            assert newest_recorded_checkpoint(experiment) != saved, (saved, log)
            save_file.unlink()
        for marker in held:
            marker.unlink(missing_ok=True)
    print("kills (moment, mode, outcome, refusal rule, s):", log)

    # A kill during a state write: the files Tune rewrites in place cut short,
    # as the kill leaves them (tuner.pkl too: a resumed run's syncer rewrites it).
    [trial] = trial_dirs(experiment)
    checkpoint = newest_recorded_checkpoint(experiment)
    assert checkpoint is not None and checkpoint.parent == trial, log
    live = max(experiment.glob("experiment_state-*.json"))
    tuner = experiment / tune_state.TUNER_FILE
    for broken in (live, tuner):
        assert tune_state.is_whole(str(experiment / tune_state.STATE_BACKUP_DIR / broken.name)), log
        broken.write_bytes(broken.read_bytes()[: broken.stat().st_size // 2])

    def iterations() -> list[int]:
        """The trial's reported iterations in the order reported (result.json's rows)."""
        text = (trial / "result.json").read_text()
        return [json.loads(line)["training_iteration"] for line in text.splitlines() if line]

    before = iterations()
    hold_file.unlink()
    final = subprocess.run(
        command(*train, "--resume", cluster=ray_session),
        capture_output=True, text=True, timeout=300, cwd=REPO,
        env={**KILL_ENV, "DVE_TEST_HOLD_FILE": str(tmp_path / "no-hold")},
    )  # fmt: skip
    assert final.returncode == 0, (log, final.stderr[-3000:])
    for broken in (live, tuner):
        assert f"--resume: {broken} was empty or cut short" in final.stderr, final.stderr[-3000:]
    # A kill may have cut other state files short as well: each one restored.
    assert final.stderr.count("restored the last good copy, saved ") >= 2, final.stderr[-3000:]
    assert f"  trained {KILL_STOP} iteration(s), " in final.stdout, final.stdout[-3000:]
    assert recorded_checkpoint(experiment)[0] == "TERMINATED"
    assert trial_dirs(experiment) == [trial]
    # It went on from the recorded checkpoint (not from iteration 1 again) to
    # the saved stop; the runs killed before a recorded checkpoint restarted
    # the trial, so iteration 1 was reported more than once before.
    resumed_from = int(checkpoint.name.removeprefix("checkpoint_")) + 1
    assert resumed_from == KILL_HOLD_AT - 1, checkpoint
    after = iterations()
    assert set(before) == set(range(1, resumed_from + 1)), before
    assert after[: len(before)] == before, after
    assert after[len(before) :] == list(range(resumed_from + 1, KILL_STOP + 1)), after
    last = rows_by_iteration(trial)[KILL_STOP]
    assert last["env_runners"]["num_env_steps_sampled_lifetime"] == KILL_STOP * BATCH
    print(f"kills and resumes: {time.monotonic() - started:.1f} s")

"""The L_CC switch survives a Tune restore (trial failure -> restart from checkpoint).

RLlib does not restore its lifetime env-step counter under Tune restore (ray
issue #53877); the schedule must keep its switch and switch step anyway.
"""

import json
from pathlib import Path

import pytest
from ray import tune
from ray.rllib.callbacks.callbacks import RLlibCallback

from tests.integration.small import tiny_dveppo_config

pytestmark = pytest.mark.slow


class FailOnceAtIteration3(RLlibCallback):
    """Raises in the 3rd iteration of the first attempt only (a marker file remembers)."""

    marker: Path  # set per test below

    def on_train_result(self, *, algorithm, result, **kwargs):
        if result["training_iteration"] == 3 and not self.marker.exists():
            self.marker.write_text("failed once")
            raise RuntimeError("injected failure to force a Tune restore")


def test_switch_and_its_step_survive_a_tune_restore(ray_session, tmp_path):
    marker = tmp_path / "failed_once"

    class Callback(FailOnceAtIteration3):
        pass

    Callback.marker = marker
    config = tiny_dveppo_config(
        seed=7,
        dve_value_head="dve",
        dve_num_heads=2,
        dve_cc_schedule="after",
        dve_cc_after_env_steps=200,
    ).training(lr=5e-4)
    # Under Tune the trial itself takes a CPU: one env runner keeps it within 2.
    config = config.callbacks(Callback).env_runners(num_env_runners=1)
    tuner = tune.Tuner(
        "DVEPPO",
        param_space=config,
        run_config=tune.RunConfig(
            name="restore",
            storage_path=str(tmp_path),
            stop={"training_iteration": 4},
            checkpoint_config=tune.CheckpointConfig(checkpoint_frequency=1),
            failure_config=tune.FailureConfig(max_failures=1),
            verbose=0,
        ),
    )
    [result] = tuner.fit()
    assert result.error is None
    assert marker.exists(), "the injected failure did not happen"

    rows = [
        json.loads(line) for line in (Path(result.path) / "result.json").read_text().splitlines()
    ]
    by_iteration = {}
    for row in rows:  # after the restore, iteration 3 is reported again
        by_iteration[row["training_iteration"]] = row
    assert sorted(by_iteration) == [1, 2, 3, 4]
    switch_step = by_iteration[2]["dve"]["cc_switch_env_step"]
    assert by_iteration[1]["dve"]["cc_active"] == 0.0 and switch_step >= 200
    for iteration in (3, 4):  # restored from the iteration-2 checkpoint
        row = by_iteration[iteration]
        assert row["dve"]["cc_active"] == 1.0
        assert row["dve"]["cc_switch_env_step"] == switch_step
        assert row["learners"]["default_policy"]["dve_cc_active"] == 1.0
        assert row["learners"]["default_policy"]["dve_cc_switch_env_step"] == switch_step
    assert by_iteration[4]["dve"]["env_steps"] > by_iteration[2]["dve"]["env_steps"]

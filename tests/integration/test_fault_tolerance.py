"""DVEPPO survives lost env runners and lost nodes (RLlib's restart_failed_env_runners).

Two failures, each in a real run:

- an env runner process killed by its pid in the middle of an iteration, on
  the session's 2-CPU cluster;
- a second node of a two-node cluster on this machine (Ray's own
  ``ray.cluster_utils.Cluster``, every node on 127.0.0.1) removed mid-run,
  after the env runners were spread over both nodes.

In both, training goes on to its stop condition, RLlib counts the restart,
and the env steps RLlib reports equal the steps of the episodes the learner
was actually given (a killed runner's partial sample is lost, never counted
twice).
"""

from __future__ import annotations

import os
import signal
import tempfile
import threading
import time

import pytest
import ray
from ray.rllib.callbacks.callbacks import RLlibCallback

from dve_rllib.local_ray.head import LOOPBACK
from tests.integration.small import tiny_dveppo_config

pytestmark = pytest.mark.slow


def fault_tolerant_config():
    """Two remote env runners of 1 CPU each that RLlib restarts when they fail."""
    return (
        tiny_dveppo_config(seed=7, dve_value_head="dve", dve_num_heads=2, dve_cc_schedule="always")
        .training(lr=5e-4)
        .env_runners(num_env_runners=2, num_cpus_per_env_runner=1, sample_timeout_s=60)
        .fault_tolerance(
            restart_failed_env_runners=True,
            max_num_env_runner_restarts=5,
            delay_between_env_runner_restarts_s=0.0,
            env_runner_health_probe_timeout_s=10,
            env_runner_restore_timeout_s=60,
        )
    )


def count_delivered_env_steps(algo) -> list[int]:
    """Records, per learner update, the env steps of the episodes handed to the learners."""
    delivered: list[int] = []
    update = algo.learner_group.update

    def counting_update(*args, episodes=None, **kwargs):
        delivered.append(sum(len(episode) for episode in episodes or ()))
        return update(*args, episodes=episodes, **kwargs)

    algo.learner_group.update = counting_update
    return delivered


def runner_facts(algo) -> list[tuple[int, int, str]]:
    """(worker_index, pid, node id) of every healthy remote env runner."""
    return algo.env_runner_group.foreach_env_runner(
        lambda runner: (
            runner.worker_index,
            os.getpid(),
            ray.get_runtime_context().get_node_id(),
        ),
        local_env_runner=False,
    )


def assert_counted_once(results: list[dict], delivered: list[int]) -> None:
    lifetime = results[-1]["env_runners"]["num_env_steps_sampled_lifetime"]
    assert len(delivered) == len(results)
    assert lifetime == sum(delivered), (lifetime, delivered)


def train_until_restored(algo, min_iterations: int, during=None, deadline_s: float = 240.0):
    """Trains at least ``min_iterations``, then until RLlib has brought a runner back, plus one.

    Ray restarts a dead env runner actor by itself; RLlib probes the
    unhealthy ones at the start of each iteration and counts a restart when
    one answers again. The new process builds its env and module first,
    which on 2 busy cores takes some seconds, so the number of iterations
    until then varies; the deadline turns a restart that never comes into a
    failure. ``during(i)`` runs before iteration i.
    """
    results = []
    deadline = time.monotonic() + deadline_s
    while True:
        iteration = len(results) + 1
        if during is not None:
            during(iteration)
        results.append(algo.train())
        restored = results[-1]["fault_tolerance"]["num_remote_worker_restarts"] >= 1
        if iteration >= min_iterations and restored and len(results) > _first_restored(results):
            return results
        assert time.monotonic() < deadline, [r["fault_tolerance"] for r in results]


def _first_restored(results: list[dict]) -> int:
    """The iteration whose result first counted a restart (len(results) if none)."""
    for index, result in enumerate(results, start=1):
        if result["fault_tolerance"]["num_remote_worker_restarts"] >= 1:
            return index
    return len(results)


class KillRunner2MidSample(RLlibCallback):
    """SIGKILLs env runner 2 by its pid in the middle of its second sample (once).

    Each runner samples 2 envs x 32 steps per iteration, so its env step 80
    falls inside the second iteration's sampling. A marker file keeps the
    replacement process alive.
    """

    marker: str = ""  # set per test

    def on_episode_step(self, *, env_runner, **kwargs):
        if env_runner.worker_index != 2 or os.path.exists(self.marker):
            return
        steps = getattr(env_runner, "_test_env_steps", 0) + 1
        env_runner._test_env_steps = steps
        if steps == 2 * 32 + 16:  # an episode step is one step of one sub-env
            with open(self.marker, "w") as file:
                file.write(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)


def test_a_killed_env_runner_is_restarted_and_its_steps_are_not_counted_twice(
    ray_session, tmp_path
):
    class Callback(KillRunner2MidSample):
        marker = str(tmp_path / "killed")

    algo = fault_tolerant_config().callbacks(Callback).build_algo()
    try:
        delivered = count_delivered_env_steps(algo)
        before = {index: pid for index, pid, _ in runner_facts(algo)}
        assert sorted(before) == [1, 2]
        results = train_until_restored(algo, min_iterations=3)
        after = {index: pid for index, pid, _ in runner_facts(algo)}
    finally:
        algo.stop()

    assert (tmp_path / "killed").read_text() == str(before[2])
    restarts = [r["fault_tolerance"]["num_remote_worker_restarts"] for r in results]
    assert restarts[0] == 0 and restarts[-1] >= 1, restarts
    assert results[-1]["fault_tolerance"]["num_healthy_workers"] == 2
    assert sorted(after) == [1, 2]
    assert after[2] != before[2], "runner 2 should be a new process"
    assert after[1] == before[1], "runner 1 was never touched"
    assert_counted_once(results, delivered)


@pytest.fixture
def two_node_cluster():
    """A head (2 CPUs) and a second node (1 CPU) on 127.0.0.1, joined by this driver."""
    from ray.cluster_utils import Cluster

    assert not ray.is_initialized()
    temp_dir = tempfile.mkdtemp(prefix="dve_2n_", dir="/tmp")  # short: unix socket paths
    node_args = {
        "node_ip_address": LOOPBACK,
        "include_dashboard": False,
        "object_store_memory": 200 * 1024 * 1024,
    }
    cluster = Cluster(
        initialize_head=True,
        head_node_args={**node_args, "num_cpus": 2, "temp_dir": temp_dir},
    )
    try:
        second = cluster.add_node(**node_args, num_cpus=1)
        cluster.wait_for_nodes()
        cluster.connect()
        import dve_rllib

        dve_rllib.register()
        yield cluster, second
    finally:
        ray.shutdown()
        cluster.shutdown()


@ray.remote(num_cpus=1)
class Placeholder:
    """Holds one CPU of the head so that the env runners must use both nodes."""

    def node(self) -> str:
        return ray.get_runtime_context().get_node_id()


def test_env_runners_on_two_nodes_survive_the_loss_of_one(two_node_cluster):
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    cluster, second = two_node_cluster
    head_id = cluster.head_node.node_id
    second_id = second.node_id
    nodes = {node["NodeID"]: node for node in ray.nodes() if node["Alive"]}
    assert set(nodes) == {head_id, second_id}
    assert {node["NodeManagerAddress"] for node in nodes.values()} == {LOOPBACK}

    placeholder = Placeholder.options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(head_id, soft=False)
    ).remote()
    assert ray.get(placeholder.node.remote()) == head_id
    algo = fault_tolerant_config().build_algo()
    try:
        delivered = count_delivered_env_steps(algo)
        spread = {index: node for index, _, node in runner_facts(algo)}
        assert set(spread.values()) == {head_id, second_id}, "runners did not use both nodes"
        lost_index = next(index for index, node in spread.items() if node == second_id)

        def during(iteration):
            if iteration == 3:
                # The head gets room for the replacement, then the node goes
                # in the middle of the iteration's sampling.
                ray.kill(placeholder)
                threading.Timer(0.5, cluster.remove_node, args=(second,)).start()

        results = train_until_restored(algo, min_iterations=4, during=during)
        after = {index: node for index, _, node in runner_facts(algo)}
    finally:
        algo.stop()

    first_two = results[1]["env_runners"]["num_env_steps_sampled_lifetime"]
    assert results[-1]["env_runners"]["num_env_steps_sampled_lifetime"] > first_two
    assert results[-1]["fault_tolerance"]["num_remote_worker_restarts"] >= 1
    assert results[-1]["fault_tolerance"]["num_healthy_workers"] == 2
    assert sorted(after) == [1, 2] and after[lost_index] == head_id
    assert set(after.values()) == {head_id}
    assert_counted_once(results, delivered)

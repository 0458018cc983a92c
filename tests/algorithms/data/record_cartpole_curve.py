"""Records the mean-episode-length curve of a real PPO run, for the plateau-rule tests.

    python tests/algorithms/data/record_cartpole_curve.py   # writes cartpole_episode_len.csv

CartPole's episode length rises while the policy improves and then saturates
at the 500-step limit: a real "explored, then flat" curve (the shape the
paper's class-2 criterion looks for). Seeded; recorded once, committed.
"""

import csv
import os
import sys
from pathlib import Path

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
HERE = Path(__file__).resolve().parent


def main() -> int:
    import ray

    from dve_rllib import DVEPPOConfig
    from dve_rllib.local_ray.head import start_local_head

    head = start_local_head(num_cpus=2)
    ray.init(address=head.address, log_to_driver=False)
    config = (
        DVEPPOConfig()
        .environment("CartPole-v1")
        .env_runners(num_env_runners=1, num_envs_per_env_runner=8)
        .training(train_batch_size_per_learner=2000, minibatch_size=250, num_epochs=6, lr=3e-4)
        .rl_module(model_config={"use_lstm": False, "mlp_hiddens": (64, 64)})
        .dve(dve_value_head="dve", dve_num_heads=2, dve_cc_schedule="off")
        .debugging(seed=0)
    )
    rows = []
    try:
        algo = config.build_algo()
        for i in range(60):
            result = algo.train()
            runners = result["env_runners"]
            rows.append(
                (runners["num_env_steps_sampled_lifetime"], runners.get("episode_len_mean"))
            )
            print(
                f"iteration {i + 1}: steps {rows[-1][0]}, mean episode length {rows[-1][1]}",
                flush=True,
            )
        algo.stop()
    finally:
        ray.shutdown()
        head.stop()
    with (HERE / "cartpole_episode_len.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["env_steps", "episode_len_mean"])
        writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

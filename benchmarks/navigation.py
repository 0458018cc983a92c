"""Visual navigation throughput: env steps/s of each scene backend, and of A3C-style training.

NavigationEnv on MiniWorld and on its ``savn_offline`` export, DVEIMPALA
training with 1 and 2 env runners, and with ``--savn`` SAVN against
DVEIMPALA (training rates and per-episode costs); benchmarks/README.md
("Visual navigation") says what each figure times.

    python benchmarks/navigation.py                      # all, JSON to benchmarks/out/
    python benchmarks/navigation.py --skip-training      # the backends only
    python benchmarks/navigation.py --savn --skip-backends --skip-training   # SAVN's cost only
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENES = ["miniworld_kitchen_1", "miniworld_kitchen_2"]
FRAME = {"frame_width": 32, "frame_height": 32}
MODEL = {"cnn_channels": [16, 32], "lstm_cell_size": 128, "max_seq_len": 30, "nav_dropout": 0.0}


def env_steps_per_second(env_config: dict, steps: int, repeats: int, seed: int = 0) -> dict:
    """Median env steps/s of random actions (episodes reset as they end)."""
    from dve_rllib.navigation.env import NavigationEnv, clear_backend_cache

    clear_backend_cache()
    env = NavigationEnv(env_config)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(50):  # build the scenes, fill the caches
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        rates.append(steps / (time.perf_counter() - start))
    env.close()
    return {"env_steps_per_second": statistics.median(rates), "repeats": rates}


TRAIN_ENV = {
    "backend": "miniworld",
    **FRAME,
    "scenes": SCENES,
    "room_types": ["kitchen"],
    "targets": ["Fridge"],
}
#: SAVN's learner replays whole episodes: one sequence holds the 30 steps + IMPALA's bootstrap.
SAVN_MODEL = {**MODEL, "max_seq_len": 32}


def impala_config(algorithm: str, num_env_runners: int, num_envs: int = 4):
    """DVEIMPALA (DVE critic, L_CC on), or for the SAVN comparison SAVN / DVEIMPALA alike.

    ``algorithm``: "DVEIMPALA" (the project's navigation setting), or
    "SAVN" and "DVEIMPALA-complete": the SAVN and A3C rows (scalar critic) on
    the same settings, complete episodes in sequences of 32 steps;
    "SAVN-no-inner-steps" is SAVN's code path without inner steps (what
    the adaptation itself costs).
    """
    from dve_rllib import DVEIMPALAConfig
    from dve_rllib.navigation.savn.algorithm import SAVNConfig

    config = SAVNConfig() if algorithm.startswith("SAVN") else DVEIMPALAConfig()
    if algorithm == "SAVN-no-inner-steps":
        config = config.savn(savn_max_inner_steps=0)
    config = (
        config.environment("navigation", env_config=TRAIN_ENV)
        .env_runners(
            num_env_runners=num_env_runners,
            num_envs_per_env_runner=num_envs,
            rollout_fragment_length=30,
        )
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=120, lr=1e-3, entropy_coeff=0.01, vf_loss_coeff=0.5)
        .reporting(min_time_s_per_iteration=5)
    )
    if algorithm == "DVEIMPALA":
        return config.rl_module(model_config=MODEL).dve(
            dve_value_head="dve", dve_num_heads=3, dve_cc_schedule="always"
        )
    return (
        config.env_runners(batch_mode="complete_episodes")
        .rl_module(model_config=SAVN_MODEL)
        .dve(dve_value_head="scalar", dve_cc_schedule="off")
    )


def training_steps_per_second(
    num_env_runners: int, iterations: int, warmup: int, algorithm: str = "DVEIMPALA"
) -> dict:
    """Median env steps sampled per second over the timed iterations (see :func:`impala_config`)."""
    algo = impala_config(algorithm, num_env_runners).build_algo()
    rates = []
    try:
        previous = 0
        for iteration in range(warmup + iterations):
            start = time.perf_counter()
            result = algo.train()
            elapsed = time.perf_counter() - start
            lifetime = result["env_runners"].get("num_env_steps_sampled_lifetime") or previous
            if iteration >= warmup:
                rates.append((lifetime - previous) / elapsed)
            previous = lifetime
            print(
                f"  {algorithm}, {num_env_runners} runner(s), iteration {iteration + 1}: "
                f"{lifetime} env steps"
            )
    finally:
        algo.stop()
    return {"env_steps_per_second": statistics.median(rates), "iterations": rates}


def episode_costs(episodes: int, repeats: int) -> dict:
    """SAVN, SAVN without inner steps and DVEIMPALA per env step: sampling, learner, graph bytes.

    In this process: each algorithm's local env runner (4 envs) samples
    ``episodes`` complete episodes with its learner's weights (timed). Both
    learners then take the same episodes, SAVN's, as one train batch from SAVN's connectors
    (its recurrent state holds SAVN's step counter too, which DVEIMPALA's
    module does not read), and their loss's forward and backward are timed
    ``repeats`` times (median). The graph's bytes are those of the tensors
    autograd saves for the backward pass (the learner's memory beyond weights).
    """
    import torch
    from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

    from dve_rllib.rllib_private import learner_connector

    built, report = {}, {}
    for algorithm in ("DVEIMPALA-complete", "SAVN-no-inner-steps", "SAVN"):
        config = impala_config(algorithm, num_env_runners=0)
        runner = SingleAgentEnvRunner(config=config)
        learner = config.build_learner(env=runner.env)
        runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
        runner.sample(num_episodes=4)  # builds the scenes
        start = time.perf_counter()
        sampled = runner.sample(num_episodes=episodes)
        sample_s = time.perf_counter() - start
        steps = sum(len(e) for e in sampled)
        report[algorithm] = {
            "sampled_episodes": len(sampled),
            "sampled_env_steps": steps,
            "sample_ms_per_env_step": 1000 * sample_s / steps,
        }
        built[algorithm] = (learner, sampled)
        runner.stop()

    episodes_in = built["SAVN"][1]
    steps = sum(len(e) for e in episodes_in)
    # One train batch, from SAVN's connectors: DVEIMPALA's module reads h, c and
    # prev_probs of its state and ignores SAVN's step counter.
    savn_learner = built["SAVN"][0]
    batch = learner_connector(savn_learner)(
        rl_module=savn_learner.module, batch={}, episodes=copy.deepcopy(episodes_in),
        shared_data={}, metrics=savn_learner.metrics,
    )["default_policy"]  # fmt: skip
    saved = [0]

    def pack(tensor):
        saved[0] += tensor.numel() * tensor.element_size()
        return tensor

    for algorithm, (learner, _) in built.items():
        module = learner.module["default_policy"]
        module_config = learner.config.get_config_for_module("default_policy")
        times = []
        for _ in range(repeats):
            module.zero_grad()
            saved[0] = 0
            start = time.perf_counter()
            with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
                loss = learner.compute_loss_for_module(
                    module_id="default_policy", config=module_config, batch=batch,
                    fwd_out=module.forward_train(batch),
                )  # fmt: skip
            loss.backward()
            times.append(time.perf_counter() - start)
        report[algorithm].update(
            {
                "learner_episodes": len(episodes_in),
                "learner_env_steps": steps,
                "learner_s_per_episode": statistics.median(times) / len(episodes_in),
                "learner_ms_per_env_step": 1000 * statistics.median(times) / steps,
                "graph_mb_per_episode": saved[0] / len(episodes_in) / 2**20,
                "learner_repeats_s": times,
            }
        )
    return report


def write(report: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))


def measure_backends(report: dict, args) -> None:
    """The env-only rates: MiniWorld, and its export read through ``savn_offline``."""
    from dve_rllib.navigation.backends.miniworld.export import export_savn_offline

    miniworld = {"backend": "miniworld", **FRAME, "scenes": SCENES, "room_types": ["kitchen"]}
    print("miniworld backend ...")
    report["miniworld"] = env_steps_per_second(miniworld, args.env_steps, args.repeats)
    with tempfile.TemporaryDirectory() as data_dir:
        print("exporting the scenes in SAVN's offline format ...")
        export_savn_offline({"backend": "miniworld", **FRAME}, SCENES, data_dir)
        offline = {
            "backend": "savn_offline",
            "data_dir": data_dir,
            "scenes": ["FloorPlan1_physics", "FloorPlan2_physics"],  # SAVN's names of SCENES
            "room_types": ["kitchen"],
        }
        print("savn_offline backend ...")
        report["savn_offline"] = env_steps_per_second(offline, args.env_steps, args.repeats)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env-steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--skip-backends", action="store_true", help="no env-only measurements")
    parser.add_argument(
        "--savn", action="store_true", help="also SAVN against DVEIMPALA on the same settings"
    )
    parser.add_argument("--episodes", type=int, default=16, help="episodes of --savn's cost")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "navigation.json")
    args = parser.parse_args(argv)

    report = {"machine": platform.platform(), "cpus": os.cpu_count(), "scenes": SCENES, **FRAME}
    if not args.skip_backends:
        measure_backends(report, args)
    training = [] if args.skip_training else [(f"train_{n}", "DVEIMPALA", n) for n in (1, 2)]
    if args.savn:
        training += [("dveimpala_train", "DVEIMPALA-complete", 2), ("savn_train", "SAVN", 2)]
    if training:
        import ray

        import dve_rllib
        from dve_rllib.local_ray.head import start_local_head

        head = start_local_head(num_cpus=2)
        try:
            for key, algorithm, runners in training:
                # A fresh driver per setting: nothing of the first run stays in the second.
                ray.init(address=head.address, log_to_driver=False)
                try:
                    dve_rllib.register()
                    print(f"{algorithm} training, {runners} env runner(s) ...")
                    report[key] = training_steps_per_second(
                        runners, args.iterations, args.warmup, algorithm
                    )
                    write(report, args.out)  # what is measured stays if a later part fails
                finally:
                    ray.shutdown()
        finally:
            head.stop()
    if args.savn:
        import dve_rllib

        dve_rllib.register()
        print("SAVN and DVEIMPALA: cost per episode ...")
        report["episode_cost"] = episode_costs(args.episodes, args.repeats)

    write(report, args.out)
    print("\nmeasurement               env steps/s (median)")
    for key in ("miniworld", "savn_offline", "train_1", "train_2", "dveimpala_train", "savn_train"):
        if key in report:
            print(f"{key:<25} {report[key]['env_steps_per_second']:>10.1f}")
    for algorithm, cost in report.get("episode_cost", {}).items():
        print(
            f"{algorithm:<19} sampling {cost['sample_ms_per_env_step']:.1f} ms/env step; "
            f"learner {cost['learner_ms_per_env_step']:.1f} ms/env step, "
            f"graph {cost['graph_mb_per_episode']:.1f} MB/episode"
        )
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""PPO training throughput (env steps sampled and trained per second) on ProcGen.

Runs, in one process and on one local Ray cluster bound to 127.0.0.1, the
same PPO setting with several RLModules and reports the median over the timed
iterations (the first iterations are warm-up):

- ``stock``: RLlib's default PPO module (DefaultModelConfig with RLlib's
  default conv filters for 64x64 frames and an LSTM 256; frames cast to float
  inside, as the stock encoder needs);
- ``scalar``: this project's IMPALA CNN-LSTM with the scalar critic (PPO baseline);
- ``dve``: the same with the DVE critic (N_b = 3) and L_CC on;
- ``scalar_bf16``: ``scalar`` with the CNN under bfloat16 autocast (opt-in
  ``model_config["cnn_compute_dtype"]``).

Setting: coinrun easy, train batch 2048,
minibatch 512, 1 epoch, 2 env runners x 16 envs, max_seq_len 32.

    python benchmarks/throughput.py                 # all three, JSON to benchmarks/out/
    python benchmarks/throughput.py --variants dve scalar --iterations 8

An iteration's wall time covers sampling, the GAE pass and the SGD update
(PPO samples and learns in turn), so steps/s = train batch / iteration time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VARIANTS = ("stock", "scalar", "dve", "scalar_bf16")


def build_config(variant: str, args: argparse.Namespace):
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    import dve_rllib
    from dve_rllib import DVEPPOConfig

    dve_rllib.register()  # "procgen" for the stock PPO variant too

    env_config = {"env_name": args.game, "distribution_mode": "easy", "num_levels": 500}
    if variant == "stock":
        config = PPOConfig().rl_module(
            rl_module_spec=RLModuleSpec(module_class=_stock_module_class()),
            # conv_filters left to RLlib: its default stack for 64x64 frames.
            model_config=DefaultModelConfig(
                use_lstm=True,
                lstm_cell_size=256,
                max_seq_len=32,
            ),
        )
    else:
        model_config = {"max_seq_len": 32}
        if variant.endswith("_bf16"):
            model_config["cnn_compute_dtype"] = "bfloat16"
        config = DVEPPOConfig().rl_module(model_config=model_config)
        if variant.startswith("scalar"):
            config = config.dve(value_head="scalar", cc_schedule="off")
        else:
            config = config.dve(value_head="dve", num_heads=3, cc_schedule="always")
    return (
        config.environment("procgen", env_config=env_config)
        .env_runners(
            num_env_runners=2,
            num_envs_per_env_runner=16,
            gym_env_vectorize_mode="vector_entry_point",
        )
        .learners(num_learners=0)
        .training(
            train_batch_size_per_learner=args.train_batch,
            minibatch_size=args.minibatch,
            num_epochs=args.epochs,
            lr=5e-4,
        )
        .reporting(metrics_num_episodes_for_smoothing=100)
    )


def _stock_module_class():
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import (
        DefaultPPOTorchRLModule,
    )
    from ray.rllib.core.columns import Columns

    class StockFloatObsModule(DefaultPPOTorchRLModule):
        """RLlib's default PPO module; its CNN encoder needs float frames."""

        @staticmethod
        def _as_float(batch):
            batch = dict(batch)
            batch[Columns.OBS] = batch[Columns.OBS].float()
            return batch

        def _forward(self, batch, **kwargs):
            return super()._forward(self._as_float(batch), **kwargs)

        def _forward_train(self, batch, **kwargs):
            return super()._forward_train(self._as_float(batch), **kwargs)

        def compute_values(self, batch, embeddings=None):
            return super().compute_values(self._as_float(batch), embeddings)

    return StockFloatObsModule


def measure(variant: str, args: argparse.Namespace) -> dict:
    algo = build_config(variant, args).build_algo()
    times, phases, learner_threads = [], [], None
    try:
        for i in range(args.warmup + args.iterations):
            start = time.perf_counter()
            result = algo.train()
            elapsed = time.perf_counter() - start
            if i >= args.warmup:
                times.append(elapsed)
                timers = result.get("timers", {})
                phases.append(
                    {
                        "sampling_s": timers.get("env_runner_sampling_timer"),
                        "learner_update_s": timers.get("learner_update_timer"),
                    }
                )
            print(
                f"  {variant}: iteration {i + 1}/{args.warmup + args.iterations} "
                f"{elapsed:.2f} s{' (warm-up)' if i < args.warmup else ''}",
                flush=True,
            )
        learner_threads = [
            call.get()
            for call in algo.learner_group.foreach_learner(
                lambda learner: __import__("torch").get_num_threads()
            )
        ]
    finally:
        algo.stop()
    median = statistics.median(times)
    return {
        "variant": variant,
        "iteration_seconds": times,
        # RLlib's own timers (exponential moving averages, so they lag a little).
        "rllib_phase_timers": phases,
        "median_iteration_seconds": median,
        "env_steps_per_second": args.train_batch / median,
        "learner_torch_threads": learner_threads,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--game", default="coinrun")
    parser.add_argument("--iterations", type=int, default=6, help="timed iterations per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--train-batch", type=int, default=2048)
    parser.add_argument("--minibatch", type=int, default=512)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "throughput.json")
    parser.add_argument(
        "--ray-address", default=None, help="join this cluster instead of starting one"
    )
    args = parser.parse_args(argv)

    import ray

    from dve_rllib.ray_local import start_local_head

    head = None if args.ray_address else start_local_head(num_cpus=2)
    ray.init(address=args.ray_address or head.address, log_to_driver=False)
    results = []
    try:
        for variant in args.variants:
            print(f"[{variant}] building and training ...", flush=True)
            results.append(measure(variant, args))
    finally:
        ray.shutdown()
        if head is not None:
            head.stop()

    by_variant = {r["variant"]: r for r in results}
    report = {
        "setting": {
            "game": args.game,
            "distribution_mode": "easy",
            "train_batch": args.train_batch,
            "minibatch": args.minibatch,
            "epochs": args.epochs,
            "env_runners": 2,
            "envs_per_env_runner": 16,
            "timed_iterations": args.iterations,
            "warmup_iterations": args.warmup,
        },
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "git_commit": _git_commit(),
        "results": results,
    }
    if "scalar" in by_variant and "dve" in by_variant:
        report["dve_overhead"] = (
            by_variant["dve"]["median_iteration_seconds"]
            / by_variant["scalar"]["median_iteration_seconds"]
            - 1
        )
    if "stock" in by_variant and "scalar" in by_variant:
        report["scalar_over_stock_speed"] = (
            by_variant["scalar"]["env_steps_per_second"]
            / by_variant["stock"]["env_steps_per_second"]
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))

    print("\nvariant   median s/iter   env steps/s")
    for r in results:
        print(
            f"{r['variant']:<9} {r['median_iteration_seconds']:>13.2f} {r['env_steps_per_second']:>13.1f}"
        )
    if "dve_overhead" in report:
        print(f"DVE overhead vs scalar critic: {100 * report['dve_overhead']:+.1f}%")
    if "scalar_over_stock_speed" in report:
        print(f"IMPALA CNN-LSTM speed / stock model speed: {report['scalar_over_stock_speed']:.2f}")
    print(f"written: {args.out}")
    return 0


def _git_commit() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


if __name__ == "__main__":
    sys.exit(main())

"""PPO training throughput (env steps sampled and trained per second) on ProcGen, against its bound.

Trains the same PPO setting with several RLModules on one local Ray cluster,
interleaved (one iteration of each variant per round), and gives each project
variant's speed as a fraction of its plain-torch bound (``benchmarks/roofline.py``);
benchmarks/README.md ("Throughput against its bound") says what each variant and
phase is.

    python benchmarks/throughput.py                          # JSON to benchmarks/out/throughput.json
    python benchmarks/throughput.py --variants dve scalar --iterations 8
    python benchmarks/throughput.py --paper-scale --variants scalar dve --warmup 0 --iterations 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# The benchmarks/ imports follow the sys.path line above; torch, RLlib and dve_rllib are
# imported where used, so --help and argument errors answer without loading them.
from benchmarks.common import inner_phases, local_ray, median_per_key  # noqa: E402
from benchmarks.reporting import (  # noqa: E402
    format_throughput_summary,
    git_info,
    machine_info,
    write_json_atomic,
)
from benchmarks.roofline import measure_bound  # noqa: E402

#: variant -> (value head, CNN dtype, values from the rollout); "stock" is RLlib's module.
PROJECT_VARIANTS = {
    "scalar": ("scalar", "float32", True),
    "scalar_value_pass": ("scalar", "float32", False),
    "dve": ("dve", "float32", True),
    "scalar_bf16": ("scalar", "bfloat16", True),
    "dve_bf16": ("dve", "bfloat16", True),
    # The trial of RLlib's torch_compile_learner (torch.compile of the learner's update).
    "scalar_compile": ("scalar", "float32", True),
}
VARIANTS = ("stock", *PROJECT_VARIANTS)
DEFAULT_VARIANTS = ("stock", "scalar", "scalar_value_pass", "dve", "scalar_bf16")


def module_config(variant: str) -> tuple[dict, dict, dict]:
    """(model_config, .dve() options, .training() options) of a project variant."""
    value_head, dtype, from_rollout = PROJECT_VARIANTS[variant]
    model_config = {"max_seq_len": 32, "cnn_compute_dtype": dtype}
    if value_head == "scalar":
        dve = {"dve_value_head": "scalar", "dve_cc_schedule": "off"}
    else:
        dve = {"dve_value_head": "dve", "dve_num_heads": 3, "dve_cc_schedule": "always"}
    return model_config, dve, {"values_from_rollout": from_rollout}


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
        model_config, dve, training = module_config(variant)
        config = DVEPPOConfig().rl_module(model_config=model_config).dve(**dve)
        config = config.training(**training)
        if variant.endswith("_compile"):
            config = config.framework(torch_compile_learner=True)
    return (
        config.environment("procgen", env_config=env_config)
        .env_runners(
            num_env_runners=args.env_runners,
            num_envs_per_env_runner=args.envs // args.env_runners,
            rollout_fragment_length=args.train_batch // args.envs,
            gym_env_vectorize_mode="vector_entry_point",
        )
        .learners(num_learners=0, num_gpus_per_learner=1 if args.gpu else 0)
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


class PhaseClock:
    """Wall time of PPO's three calls in ``training_step``, per algorithm, summed per iteration.

    ``sampling_s`` wraps PPO's module-level ``synchronous_parallel_sample``
    (one patch for all algorithms: the one that trains is ``current``);
    ``learner_update_s`` and ``weight_sync_s`` wrap each algorithm's own
    learner group and env-runner group.
    """

    PHASES = ("sampling_s", "learner_update_s", "weight_sync_s")

    def __init__(self):
        import ray.rllib.algorithms.ppo.ppo as ppo_module

        self.current: str | None = None
        self.seconds: dict[str, dict[str, float]] = {}
        self._ppo_module = ppo_module
        self._sample = ppo_module.synchronous_parallel_sample
        ppo_module.synchronous_parallel_sample = self._timed(None, "sampling_s", self._sample)

    def attach(self, name: str, algo) -> None:
        self.seconds[name] = dict.fromkeys(self.PHASES, 0.0)
        group = algo.learner_group
        group.update = self._timed(name, "learner_update_s", group.update)
        runners = algo.env_runner_group
        runners.sync_weights = self._timed(name, "weight_sync_s", runners.sync_weights)

    def _timed(self, name, phase, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name or self.current][phase] += time.perf_counter() - start

        return timed

    def take(self, name: str) -> dict[str, float]:
        out, self.seconds[name] = self.seconds[name], dict.fromkeys(self.PHASES, 0.0)
        return out

    def close(self) -> None:
        self._ppo_module.synchronous_parallel_sample = self._sample


def measure(variants: list[str], args: argparse.Namespace) -> list[dict]:
    """Trains every variant's algorithm in turn, one iteration each per round.

    Interleaved, not one variant after the other: the machine's speed drifts
    (benchmarks/README.md), which one-after-the-other runs would read as
    differences between the variants. All algorithms exist at once (their idle
    env runners sleep; the head has 2 logical CPUs per variant).
    """
    clock = PhaseClock()
    algos: dict[str, Any] = {}
    steps_per_runner = args.train_batch // args.envs
    times = {v: [] for v in variants}
    phases = {v: [] for v in variants}
    try:
        for variant in variants:
            print(f"[{variant}] building ...", flush=True)
            algos[variant] = build_config(variant, args).build_algo()
            clock.attach(variant, algos[variant])
        for i in range(args.warmup + args.iterations):
            for variant, algo in algos.items():
                clock.current = variant
                clock.take(variant)
                start = time.perf_counter()
                result = algo.train()
                elapsed = time.perf_counter() - start
                outer = clock.take(variant)
                if i >= args.warmup:
                    times[variant].append(elapsed)
                    phases[variant].append({**outer, **inner_phases(result, steps_per_runner)})
                print(
                    f"  round {i + 1}/{args.warmup + args.iterations} {variant}: {elapsed:.2f} s "
                    f"(sampling {outer['sampling_s']:.2f}, learner "
                    f"{outer['learner_update_s']:.2f}){' (warm-up)' if i < args.warmup else ''}",
                    flush=True,
                )
        devices = {
            variant: [
                call.get() for call in algo.learner_group.foreach_learner(_learner_device_report)
            ]
            for variant, algo in algos.items()
        }
    finally:
        clock.close()
        for algo in algos.values():
            algo.stop()
    results = []
    for variant in variants:
        median = statistics.median(times[variant])
        results.append(
            {
                "variant": variant,
                "iteration_seconds": times[variant],
                "phases_per_iteration": phases[variant],
                "phases_median_s": median_per_key(phases[variant]),
                "median_iteration_seconds": median,
                "env_steps_per_second": args.train_batch / median,
                "learner_device": devices[variant],
            }
        )
    return results


def paired_ratio(results: dict[str, dict], numerator: str, denominator: str) -> float:
    """Median over rounds of the iteration-time ratio (same round: same machine state)."""
    pairs = zip(
        results[numerator]["iteration_seconds"],
        results[denominator]["iteration_seconds"],
        strict=True,
    )
    return statistics.median(a / b for a, b in pairs)


def _learner_device_report(learner) -> dict:
    """The learner's device and, on a GPU, its peak memory (GiB) since the learner started."""
    import torch

    device = next(learner.module["default_policy"].parameters()).device
    report = {"device": str(device)}
    if device.type == "cuda":
        report["gpu"] = torch.cuda.get_device_name(device)
        report["max_memory_allocated_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
        report["max_memory_reserved_gib"] = torch.cuda.max_memory_reserved(device) / 2**30
    return report


def measure_bounds(variants, args) -> dict[str, dict]:
    """The plain-torch bound of each variant (measured once per distinct model and dtype)."""
    by_model: dict[tuple[str, str], dict] = {}
    bounds: dict[str, dict] = {}
    for variant in variants:
        if variant == "stock":
            continue
        value_head, dtype, _ = PROJECT_VARIANTS[variant]
        if (value_head, dtype) not in by_model:
            print(f"[bound] {value_head} critic, {dtype} CNN (plain torch) ...", flush=True)
            dve = module_config(variant)[1]
            head = {"dve_value_head": value_head}
            if "dve_num_heads" in dve:
                head["dve_num_heads"] = dve["dve_num_heads"]
            by_model[value_head, dtype] = measure_bound(
                head,
                dtype=dtype,
                threads=2,
                envs=args.envs,
                steps=args.train_batch // args.envs,
                epochs=args.epochs,
                minibatches=args.train_batch // args.minibatch,
                seq_len=32,
                repeats=args.bound_repeats,
                value_chunk_frames=(512,),
            )
        bounds[variant] = by_model[value_head, dtype]
    return bounds


#: The issue's targets: fraction of the bound with values from the rollout, and DVE's overhead.
TARGETS = {
    "float32_fraction_of_bound": 0.85,
    "bfloat16_fraction_of_bound": 0.75,
    "dve_overhead": 0.03,
}
PAPER_SCALE = {"envs": 64, "train_batch": 64 * 256, "minibatch": 64 * 256 // 8, "epochs": 3}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(DEFAULT_VARIANTS))
    parser.add_argument("--game", default="coinrun")
    parser.add_argument("--iterations", type=int, default=5, help="timed iterations per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--envs", type=int, default=32, help="envs over all env runners")
    parser.add_argument("--env-runners", type=int, default=2)
    parser.add_argument(
        "--gpu", action="store_true", help="the learner on one GPU (the bound stays on the CPU)"
    )
    parser.add_argument(
        "--num-cpus", type=int, default=2, help="CPUs of the local Ray head (this machine: 2)"
    )
    parser.add_argument("--train-batch", type=int, default=2048)
    parser.add_argument("--minibatch", type=int, default=512)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument(
        "--paper-scale",
        action="store_true",
        help="64 envs x 256 steps, 3 epochs, 8 minibatches (overrides the four above)",
    )
    parser.add_argument(
        "--bound-repeats", type=int, default=2, help="timed repeats of the bound, before and after"
    )
    parser.add_argument("--no-bound", action="store_true", help="skip the plain-torch bound")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "throughput.json")
    parser.add_argument(
        "--ray-address", default=None, help="join this cluster instead of starting one"
    )
    return parser


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.paper_scale:
        for key, value in PAPER_SCALE.items():
            setattr(args, key, value)
    for name in (
        "iterations",
        "envs",
        "env_runners",
        "num_cpus",
        "train_batch",
        "minibatch",
        "epochs",
        "bound_repeats",
    ):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    if args.warmup < 0:
        parser.error(f"--warmup {args.warmup}: must be >= 0")
    if args.envs % args.env_runners or args.train_batch % (args.envs * 32):
        parser.error(
            f"--envs {args.envs} / --train-batch {args.train_batch}: the envs must split over "
            f"--env-runners {args.env_runners} and the batch must be envs x a multiple of 32 steps"
        )
    if args.train_batch % args.minibatch or args.minibatch % 32:
        parser.error(
            f"--minibatch {args.minibatch}: must divide --train-batch {args.train_batch} "
            "and be a multiple of max_seq_len 32"
        )
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # Before Ray starts, in this process: the plain-torch bound of each model.
    bounds = {} if args.no_bound else measure_bounds(args.variants, args)
    # Logical CPUs: each variant's env runners hold theirs while the others train.
    num_cpus = max(args.num_cpus, args.env_runners * len(args.variants))
    with local_ray(num_cpus, num_gpus=1 if args.gpu else 0, address=args.ray_address):
        results = measure(list(args.variants), args)
    # Again after training: the bound's drift over the run is part of its uncertainty.
    bounds_after = {} if args.no_bound else measure_bounds(args.variants, args)
    for result in results:
        if result["variant"] in bounds:
            _add_bound(result, [bounds[result["variant"]], bounds_after[result["variant"]]])
    report = build_report(args, results)
    write_json_atomic(args.out, report)
    print()
    print(format_throughput_summary(report))
    print(f"written: {args.out}")
    return 0


def _add_bound(result: dict[str, Any], measured: list[dict[str, Any]]) -> None:
    """The bound before and after the training, and the training's fraction of their mean."""
    result["bound"] = {
        "with_rollout_values": statistics.fmean(b["bound_with_rollout_values"] for b in measured),
        "with_value_pass": statistics.fmean(b["bound_with_value_pass"] for b in measured),
        "with_rollout_values_before_after": [b["bound_with_rollout_values"] for b in measured],
        "phases_median_s_before_after": [b["phases_median_s"] for b in measured],
    }
    result["fraction_of_bound"] = (
        result["env_steps_per_second"] / result["bound"]["with_rollout_values"]
    )


def build_report(args: argparse.Namespace, results: list[dict]) -> dict[str, Any]:
    from dve_rllib.models.precision import resolve_compute_dtype

    by_variant = {r["variant"]: r for r in results}
    report = {
        "setting": {
            "game": args.game,
            "distribution_mode": "easy",
            "train_batch": args.train_batch,
            "minibatch": args.minibatch,
            "epochs": args.epochs,
            "env_runners": args.env_runners,
            "envs_per_env_runner": args.envs // args.env_runners,
            "learner": "one GPU" if args.gpu else "CPU, in the driver process",
            "steps_per_env": args.train_batch // args.envs,
            "paper_scale": args.paper_scale,
            "timed_rounds": args.iterations,
            "order": "interleaved: one iteration of each variant per round",
            "warmup_rounds": args.warmup,
        },
        "machine": {
            **machine_info(),
            "cnn_compute_dtype_auto": resolve_compute_dtype("auto", "cpu"),
        },
        "git_commit": git_info()["git_commit"],
        "targets": TARGETS,
        "results": results,
    }
    # Ratios: medians over rounds of same-round ratios of iteration times.
    if "scalar" in by_variant and "dve" in by_variant:
        report["dve_overhead"] = paired_ratio(by_variant, "dve", "scalar") - 1
    if "scalar" in by_variant and "scalar_value_pass" in by_variant:
        report["rollout_values_speedup"] = paired_ratio(by_variant, "scalar_value_pass", "scalar")
    if "stock" in by_variant and "scalar" in by_variant:
        report["scalar_over_stock_speed"] = paired_ratio(by_variant, "stock", "scalar")
    return report


if __name__ == "__main__":
    sys.exit(main())

"""Visual navigation throughput: env steps/s of each scene backend, and of A3C-style training.

Three measurements, in one process:

- ``miniworld``: NavigationEnv on the embedded MiniWorld simulator (frames
  rendered per step), random actions, after its scenes are built;
- ``savn_offline``: NavigationEnv on SAVN's offline format, read from the
  same MiniWorld scenes exported by ``export_savn_offline`` (ResNet-sized
  features from HDF5 per step);
- ``train_1`` / ``train_2``: DVEIMPALA (DVE critic, L_CC on) on MiniWorld
  with 1 and 2 env runners on a loopback Ray head, env steps sampled per
  second over the timed iterations (the first ones build scenes and warm up).

Env rates are medians over repeats of ``--env-steps`` random steps; training
rates the median of (env steps / wall time) over timed iterations.

    python benchmarks/navigation.py                      # all, JSON to benchmarks/out/
    python benchmarks/navigation.py --skip-training      # the backends only
"""

from __future__ import annotations

import argparse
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
    from dve_rllib.envs.navigation.env import NavigationEnv, clear_backend_cache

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


def training_steps_per_second(num_env_runners: int, iterations: int, warmup: int) -> dict:
    """Median env steps sampled per second of DVEIMPALA over the timed iterations."""
    from dve_rllib import DVEIMPALAConfig

    env_config = {
        "backend": "miniworld",
        **FRAME,
        "scenes": SCENES,
        "room_types": ["kitchen"],
        "targets": ["Fridge"],
    }
    config = (
        DVEIMPALAConfig()
        .environment("navigation", env_config=env_config)
        .env_runners(
            num_env_runners=num_env_runners, num_envs_per_env_runner=4, rollout_fragment_length=30
        )
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=120, lr=1e-3, entropy_coeff=0.01, vf_loss_coeff=0.5)
        .rl_module(model_config=MODEL)
        .dve(dve_value_head="dve", dve_num_heads=3, dve_cc_schedule="always")
        .reporting(min_time_s_per_iteration=5)
    )
    algo = config.build_algo()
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
            print(f"  {num_env_runners} runner(s), iteration {iteration + 1}: {lifetime} env steps")
    finally:
        algo.stop()
    return {"env_steps_per_second": statistics.median(rates), "iterations": rates}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env-steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "navigation.json")
    args = parser.parse_args(argv)

    from dve_rllib.envs.navigation.miniworld_export import export_savn_offline

    report = {"machine": platform.platform(), "cpus": os.cpu_count(), "scenes": SCENES, **FRAME}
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

    if not args.skip_training:
        import ray

        import dve_rllib
        from dve_rllib.ray_local import start_local_head

        head = start_local_head(num_cpus=2)
        try:
            for runners in (1, 2):
                # A fresh driver per setting: nothing of the first run stays in the second.
                ray.init(address=head.address, log_to_driver=False)
                try:
                    dve_rllib.register()
                    print(f"DVEIMPALA training, {runners} env runner(s) ...")
                    report[f"train_{runners}"] = training_steps_per_second(
                        runners, args.iterations, args.warmup
                    )
                finally:
                    ray.shutdown()
        finally:
            head.stop()

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print("\nmeasurement               env steps/s (median)")
    for key in ("miniworld", "savn_offline", "train_1", "train_2"):
        if key in report:
            print(f"{key:<25} {report[key]['env_steps_per_second']:>10.1f}")
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

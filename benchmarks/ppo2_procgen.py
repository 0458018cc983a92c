"""Short CoinRun runs for the ppo2 fidelity checks: the critic's loss, the L_CC schedule, the CNN dtype.

Three studies (``--study critic``, ``schedule``, ``precision``), each a grid of
configurations x seeds trained one at a time on a loopback 2-CPU Ray head;
docs/ppo2.md and benchmarks/README.md ("bfloat16 does not change learning")
give their settings and results.

    python benchmarks/ppo2_procgen.py --study critic --seeds 0 1 --env-steps 24000
    python benchmarks/ppo2_procgen.py --study schedule --seeds 0 1 --env-steps 60000
    python benchmarks/ppo2_procgen.py --study precision --seeds 0 1 --env-steps 24000

Writes ``benchmarks/out/ppo2_<study>.json`` (every iteration of every run)
and ``ppo2_<study>.png`` (return curves, mean and min-max over seeds), and
prints the Markdown table (mean ± std over seeds).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: (label, .training() options) of the critic study.
CRITICS = {
    f"{clip}{'+rn' if rn else ''}": {"value_clipping": clip, "reward_normalization": rn}
    for rn, clip in itertools.product((False, True), ("rllib", "ppo2", "none"))
}
#: (label, .dve() schedule options) of the schedule study, scaled to ~100k env steps:
#: the plateau rule looks at 15k-step windows from 20k on; pre-training is 30k steps.
SCHEDULES = {
    "always": {"dve_cc_schedule": "always"},
    "plateau": {
        "dve_cc_schedule": "plateau",
        "dve_plateau_window_env_steps": 15_000,
        "dve_plateau_min_growth": 0.05,
        "dve_plateau_patience": 3,
        "dve_plateau_min_env_steps": 20_000,
    },
    "after": {"dve_cc_schedule": "after", "dve_cc_after_env_steps": 30_000},
}
#: (label, cnn_compute_dtype) of the precision study.
PRECISIONS = {"float32": "float32", "bfloat16": "bfloat16"}
STUDIES = {"critic": CRITICS, "schedule": SCHEDULES, "precision": PRECISIONS}
LAST_K = 5


def build_config(study: str, label: str, seed: int):
    from dve_rllib import DVEPPOConfig, variants

    train_levels = {
        "env_name": "coinrun",
        "distribution_mode": "easy",
        "num_levels": 500,
        "level_split": "train",
    }
    ppo = {**variants.PAPER_PPO, "num_epochs": 1}
    # The critic and schedule studies ran with the bfloat16 CNN (a CPU with AVX512-BF16).
    dtype = PRECISIONS[label] if study == "precision" else "bfloat16"
    if study == "critic":
        ppo |= CRITICS[label]
        options = variants.dve_options("ppo")
    elif study == "precision":
        options = variants.dve_options("ppo")
    else:
        options = variants.dve_options("sparse_dve", schedule=SCHEDULES[label])
    return (
        DVEPPOConfig()
        .environment("procgen", env_config=train_levels)
        .env_runners(
            num_env_runners=0,
            num_envs_per_env_runner=16,
            rollout_fragment_length=128,
            gym_env_vectorize_mode="vector_entry_point",
        )
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=2048, minibatch_size=512)
        .update_from_dict(ppo)  # YAML-style keys (`lambda`), as the tuned examples
        .rl_module(model_config={"max_seq_len": 32, "cnn_compute_dtype": dtype})
        .dve(**options)
        .debugging(seed=seed)
    )


def train(study: str, label: str, seed: int, env_steps: int) -> dict[str, Any]:
    algo = build_config(study, label, seed).build_algo()
    rows = []
    start = time.perf_counter()
    try:
        while not rows or rows[-1]["env_steps"] < env_steps:
            result = algo.train()
            runners = result["env_runners"]
            learner = result["learners"]["default_policy"]
            rows.append(
                {
                    "iteration": result["training_iteration"],
                    "env_steps": result["dve"]["env_steps"],
                    "return": runners.get("episode_return_mean"),
                    "length": runners.get("episode_len_mean"),
                    "vf_explained_var": learner.get("vf_explained_var"),
                    "vf_loss_unclipped": learner.get("vf_loss_unclipped"),
                    "confusion": learner.get("dve_confusion"),
                    "head_usage": [
                        learner[key] for key in sorted(learner) if key.startswith("dve_head_usage_")
                    ],
                    "cc_active": result["dve"]["cc_active"],
                    "cc_switch_env_step": result["dve"]["cc_switch_env_step"],
                }
            )
            last = rows[-1]
            print(
                f"  {study}/{label} seed {seed}: {last['env_steps']} steps, return "
                f"{last['return']}, explained var {last['vf_explained_var']:.3f}",
                flush=True,
            )
    finally:
        algo.stop()
    return {
        "study": study,
        "config": label,
        "seed": seed,
        "wall_s": time.perf_counter() - start,
        "rows": rows,
    }


def final(run: dict[str, Any], key: str) -> float:
    values = [row[key] for row in run["rows"][-LAST_K:] if row[key] is not None]
    values = [v for v in values if math.isfinite(v)]
    return statistics.fmean(values) if values else float("nan")


def _mean_std(values: list[float]) -> str:
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return "n/a"
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.3g} ± {std:.2g}"


def summary(study: str, runs: list[dict[str, Any]]) -> str:
    from dve_rllib.analysis.outputs import markdown_table

    labels = list(dict.fromkeys(run["config"] for run in runs))
    columns = ["return", "confusion"] if study == "schedule" else ["return", "vf_explained_var"]
    rows = []
    for label in labels:
        group = [run for run in runs if run["config"] == label]
        cells = [label, str(len(group))]
        for key in columns:
            cells.append(_mean_std([final(run, key) for run in group]))
        if study == "schedule":
            shares = [max(run["rows"][-1]["head_usage"]) for run in group]
            switches = [run["rows"][-1]["cc_switch_env_step"] for run in group]
            cells += [f"{statistics.fmean(shares):.2f}", ", ".join(map(str, switches))]
        rows.append(cells)
    header = ["config", "seeds", *(f"final {c} (last {LAST_K} it.)" for c in columns)]
    if study == "schedule":
        header += ["largest head share", "switch env step per seed"]
    return markdown_table(header, rows)


def plot(study: str, runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4))
    for label in dict.fromkeys(run["config"] for run in runs):
        group = [run for run in runs if run["config"] == label]
        length = min(len(run["rows"]) for run in group)
        steps = [row["env_steps"] for row in group[0]["rows"][:length]]
        curves = np.array(
            [
                [np.nan if r["return"] is None else r["return"] for r in run["rows"][:length]]
                for run in group
            ]
        )
        ax.plot(steps, np.nanmean(curves, axis=0), label=label)
        ax.fill_between(steps, np.nanmin(curves, axis=0), np.nanmax(curves, axis=0), alpha=0.15)
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return (CoinRun easy, train levels)")
    ax.set_title(f"ppo2 fidelity: {study} (mean, min-max over seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--study", choices=tuple(STUDIES), required=True)
    parser.add_argument("--configs", nargs="+", help="a subset of the study's configurations")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--env-steps", type=int, default=60_000)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument(
        "--summarize",
        action="store_true",
        help="only print the table and redraw the figure of the study's JSON in --out",
    )
    args = parser.parse_args(argv)
    runs_path = args.out / f"ppo2_{args.study}.json"
    if args.summarize:
        runs = json.loads(runs_path.read_text())
        plot(args.study, runs, runs_path.with_suffix(".png"))
        print(summary(args.study, runs))
        return 0
    table = STUDIES[args.study]
    configs = args.configs or list(table)
    unknown = [c for c in configs if c not in table]
    if unknown:
        parser.error(f"unknown configurations {unknown}; allowed: {list(table)}")

    import ray

    import dve_rllib
    from dve_rllib.local_ray.head import loopback_environment, start_local_head

    loopback_environment()
    dve_rllib.register()
    head = start_local_head(num_cpus=2)
    ray.init(address=head.address, log_to_driver=False)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = []
    try:
        for label, seed in itertools.product(configs, args.seeds):
            runs.append(train(args.study, label, seed, args.env_steps))
            # After every run, so that an interrupted study keeps what it measured.
            runs_path.write_text(json.dumps(runs, indent=1))
    finally:
        ray.shutdown()
        head.stop()

    plot(args.study, runs, args.out / f"ppo2_{args.study}.png")
    print(summary(args.study, runs))
    print(f"wrote {runs_path} and {runs_path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

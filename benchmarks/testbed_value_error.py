"""Value prediction error and policy-gradient variance of PPO, DVE and Sparse DVE critics.

Trains each variant on the multi-scene testbed for several seeds and measures
every agent exactly, under its own current policy, at checkpoints during
training (``dve_rllib.testbed.study``); docs/testbed.md ("The benchmark") says
what is measured and why.

    python benchmarks/testbed_value_error.py                   # 3 variants x 3 seeds
    python benchmarks/testbed_value_error.py --seeds 5 --iterations 120 --eval-every 30
    python benchmarks/testbed_value_error.py --variants ppo dve --env-config '{"num_scenes": 6}'
    python benchmarks/testbed_value_error.py --variants ppo --env-config '{"reward_scale": 3}' \
        --training '{"value_clipping": "rllib", "vf_clip_param": 10.0}'

Prints one line per trained agent and the Markdown table (mean ± std over
seeds), writes everything to ``benchmarks/out/testbed_value_error.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from dve_rllib.variants import VARIANT_SLUGS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", nargs="+", default=list(VARIANT_SLUGS), choices=VARIANT_SLUGS)
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1 per variant")
    parser.add_argument(
        "--iterations", type=int, default=60, help="training iterations (512 env steps each)"
    )
    parser.add_argument(
        "--eval-every", type=int, default=20, help="measure every N iterations (and at the end)"
    )
    parser.add_argument(
        "--minibatches", type=int, default=256, help="minibatches for the gradient variance"
    )
    parser.add_argument("--episodes-per-minibatch", type=int, default=16)
    parser.add_argument(
        "--env-config",
        type=json.loads,
        default={},
        help="testbed config (JSON); default: the testbed defaults",
    )
    parser.add_argument(
        "--training",
        type=json.loads,
        default={},
        help="DVEPPOConfig.training() options over the study's (JSON), e.g. "
        '\'{"value_clipping": "rllib", "vf_clip_param": 10.0}\'',
    )
    parser.add_argument(
        "--out", type=Path, default=REPO / "benchmarks" / "out" / "testbed_value_error.json"
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)

    from dve_rllib.analysis.outputs import json_bytes, write_file
    from dve_rllib.testbed.env import optimal_return, resolve_testbed_config
    from dve_rllib.testbed.study import DEFAULT_TRAINING, run_study, summary_table

    spec = resolve_testbed_config(args.env_config)
    best = optimal_return(args.env_config, DEFAULT_TRAINING["gamma"])
    total = len(args.variants) * args.seeds
    checkpoints = len(range(args.eval_every, args.iterations, args.eval_every)) + 1
    print(
        f"testbed: {spec}; goals {spec.goals.tolist()}, payoffs {spec.payoffs.tolist()}, "
        f"start {spec.start}; "
        f"optimal expected return {best:.3f} (gamma {DEFAULT_TRAINING['gamma']})",
        flush=True,
    )
    start = time.perf_counter()
    df = run_study(
        args.variants,
        range(args.seeds),
        args.iterations,
        eval_every=args.eval_every,
        env_config=args.env_config,
        training=args.training,
        num_minibatches=args.minibatches,
        episodes_per_minibatch=args.episodes_per_minibatch,
        progress=_progress_printer(total * checkpoints),
    )
    runtime = time.perf_counter() - start
    table = summary_table(df)
    print()
    print(table)
    print(
        f"\nmean ± std over seeds; optimal expected return {best:.3f}; pg_variance* = trace of "
        f"the covariance over {args.minibatches} minibatches of {args.episodes_per_minibatch} "
        "episodes (critic / exact V(h, M) / no baseline), each under the agent's own policy."
    )
    print(f"total runtime {runtime:.0f} s")
    report = {
        "settings": _settings(args, spec),
        "optimal_return": best,
        "summary": _summary(df),
        "rows": df.to_dict(orient="records"),
        "table": table,
        "runtime_s": runtime,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
    }
    write_file(args.out, json_bytes(report))
    print(f"wrote {args.out}")


def _progress_printer(total: int):
    """A ``run_study`` progress callback: one line per measured checkpoint."""
    done = []

    def progress(row: dict) -> None:
        done.append(row)
        print(
            f"[{len(done)}/{total}] {row['variant']} seed {row['seed']} "
            f"iteration {row['iteration']}: "
            f"{row['env_steps']} env steps, trained {row['train_time_s']:.1f} s, "
            f"measured {row['eval_time_s']:.1f} s | return {row['expected_return']:.2f}, "
            f"epsilon {row['epsilon']:.4f} (obs-only {row['epsilon_obs_only']:.3f}), "
            f"pg var {row['pg_variance']:.4g} (exact V {row['pg_variance_exact']:.4g}, "
            f"none {row['pg_variance_none']:.4g}), confusion {row['confusion']:.3f}",
            flush=True,
        )

    return progress


def _summary(df) -> list[dict]:
    """Mean and std over seeds of every metric, per variant and iteration."""
    from dve_rllib.testbed.study import METRICS

    grouped = df.groupby(["variant", "iteration"], sort=False)[list(METRICS)]
    return [
        {
            "variant": variant,
            "iteration": int(iteration),
            **{
                m: {
                    "mean": float(g[m].mean()),
                    "std": float(g[m].std(ddof=1)) if len(g) > 1 else None,
                }
                for m in METRICS
            },
        }
        for (variant, iteration), g in grouped
    ]


def _settings(args: argparse.Namespace, spec) -> dict:
    from dve_rllib.testbed.study import DEFAULT_TRAINING

    return {
        "env_config": args.env_config,
        "testbed": {
            **dataclasses.asdict(spec),
            "goals": spec.goals.tolist(),
            "start": spec.start,
            "payoffs": spec.payoffs.tolist(),
        },
        "variants": args.variants,
        "seeds": args.seeds,
        "train_iterations": args.iterations,
        "eval_every": args.eval_every,
        "training": {**DEFAULT_TRAINING, **args.training},
        "minibatches": args.minibatches,
        "episodes_per_minibatch": args.episodes_per_minibatch,
    }


if __name__ == "__main__":
    main()

"""``rllib evaluate CHECKPOINT``: the paper's metrics for a trained agent.

Plays episodes on the training levels or on unseen test levels (the level
split of ``dve_rllib.envs``) and reports mean total reward, mean episode length
and navigation efficiency (mean reward / mean length; Table 1 shows it
x 1e-2), optionally per level, as a table on stdout and as JSON. ``--gif``
writes episodes with the attention weights alpha drawn beside the frames.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.analysis import AnalysisError, prepare_out_dir, write_files
from dve_rllib.metrics import Episode, summarize, summarize_per_level

GIF_SCALE = 4  # 64x64 frames shown at 256x256
BAR_PANEL_WIDTH = 160


def level_env_config(agent_env_config: dict[str, Any], levels: str) -> dict[str, Any]:
    """The agent's training env_config restricted to its training or test levels."""
    from dve_rllib.envs import evaluation_env_config

    env_config = {k: v for k, v in agent_env_config.items() if k != "num_envs"}
    if not env_config.get("num_levels"):
        if levels == "test":
            raise AnalysisError(
                "--levels test: the agent trained on all levels (num_levels = 0), so no level is unseen"
            )
        return env_config
    if levels == "test":
        return evaluation_env_config(env_config)
    return {**env_config, "level_split": "train"}


def register_cli(subcommands: argparse._SubParsersAction) -> None:
    parser = subcommands.add_parser(
        "evaluate",
        help="evaluate a DVEPPO checkpoint on training or unseen test levels",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("checkpoint", help="a checkpoint_NNNNNN directory of a DVEPPO trial")
    parser.add_argument("--episodes", type=int, default=100, help="episodes to play (default 100)")
    parser.add_argument(
        "--levels",
        choices=("train", "test"),
        default="test",
        help="the agent's training levels, or the disjoint block of unseen test levels (default)",
    )
    parser.add_argument("--per-level", action="store_true", help="also report each level seed")
    parser.add_argument(
        "--deterministic", action="store_true", help="greedy actions instead of sampling"
    )
    parser.add_argument(
        "--num-envs", type=int, default=8, help="games played in parallel (default 8)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the level sequence and the actions"
    )
    parser.add_argument("--out", type=Path, help="write the metrics as JSON to this file")
    parser.add_argument(
        "--gif", type=Path, help="write the first episodes as a GIF with alpha beside the frames"
    )
    parser.add_argument(
        "--gif-episodes", type=int, default=1, help="episodes in the GIF (default 1)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dve_rllib.analysis.rollouts import load_agent, play_episodes

    for name in ("episodes", "num_envs", "gif_episodes"):
        if getattr(args, name) < 1:
            raise AnalysisError(
                f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}"
            )
    for output in (args.out, args.gif):
        if output is not None and output.is_dir():
            raise AnalysisError(f"{output}: is a directory; give a file path")
    agent = load_agent(args.checkpoint)
    env_config = level_env_config(agent.env_config, args.levels)
    print(
        f"evaluating {agent.checkpoint} on {args.levels} levels: {args.episodes} episodes",
        flush=True,
    )
    records = play_episodes(
        agent,
        env_config,
        args.episodes,
        explore=not args.deterministic,
        record_frames=args.gif is not None,
        num_envs=args.num_envs,
        seed=args.seed,
        progress=_progress_printer(),
    )
    episodes = [Episode(r.level_seed, r.total_reward, r.length) for r in records]
    report: dict[str, Any] = {
        "checkpoint": str(agent.checkpoint),
        "levels": args.levels,
        "env_config": env_config,
        "explore": not args.deterministic,
        **summarize(episodes),
    }
    if args.per_level:
        report["per_level"] = {
            str(seed): stats for seed, stats in summarize_per_level(episodes).items()
        }
    _print_report(report)
    if args.out is not None:
        write_atomically(args.out, json.dumps(report, indent=2).encode())
        print(f"written: {args.out}")
    if args.gif is not None:
        write_atomically(args.gif, attention_gif(records[: args.gif_episodes]))
        print(f"written: {args.gif}")
    return 0


def _progress_printer():
    def show(done: int, total: int) -> None:
        step = max(1, total // 10)
        if done == total or done % step == 0:
            print(f"  episodes {done}/{total}", flush=True)

    return show


def _print_report(report: dict[str, Any]) -> None:
    print(f"episodes                      {report['episodes']}")
    print(f"mean total reward             {report['mean_total_reward']:.3f}")
    print(f"mean episode length           {report['mean_episode_length']:.1f}")
    print(f"navigation efficiency x1e-2   {report['navigation_efficiency_x1e-2']:.3f}")
    for seed, stats in report.get("per_level", {}).items():
        print(
            f"  level {seed:>10}: {stats['episodes']:>3} ep, reward {stats['mean_total_reward']:.2f}, "
            f"length {stats['mean_episode_length']:.1f}, efficiency x1e-2 "
            f"{stats['navigation_efficiency_x1e-2']:.2f}"
        )


def write_atomically(path: Path, data: bytes) -> None:
    """Writes one file via a temp file in its directory: never a half-written file."""
    path = Path(path)
    write_files(prepare_out_dir(path.parent), {path.name: data})


def attention_gif(records) -> bytes:
    """GIF bytes: each frame enlarged, with a bar per head (alpha_i) and V beside it."""
    import imageio.v3 as iio

    frames = []
    for record in records:
        if record.frames is None:
            raise AnalysisError("episodes were played without recording frames")
        for t in range(record.length):
            frames.append(
                _compose(
                    record.frames[t], record.alpha[t], float(record.values[t]), record.level_seed
                )
            )
    if not frames:
        raise AnalysisError("no frames to write")
    return iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=50, loop=0)


def _compose(frame: np.ndarray, alpha: np.ndarray, value: float, level_seed: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    big = np.kron(frame, np.ones((GIF_SCALE, GIF_SCALE, 1), dtype=np.uint8))
    height = big.shape[0]
    panel = Image.new("RGB", (BAR_PANEL_WIDTH, height), (255, 255, 255))
    draw = ImageDraw.Draw(panel)
    num_heads = len(alpha)
    top, bottom = 22, height - 34
    slot = (BAR_PANEL_WIDTH - 20) / num_heads
    for i, weight in enumerate(alpha):
        x0 = 10 + i * slot + slot * 0.15
        x1 = 10 + (i + 1) * slot - slot * 0.15
        y0 = bottom - float(weight) * (bottom - top)
        draw.rectangle([x0, top, x1, bottom], outline=(200, 200, 200))
        draw.rectangle([x0, y0, x1, bottom], fill=(40, 90, 200))
        draw.text((x0, bottom + 4), f"a{i}", fill=(0, 0, 0))
    draw.text((10, 4), f"V={value:.2f}", fill=(0, 0, 0))
    draw.text((10, height - 14), f"level {level_seed}", fill=(0, 0, 0))
    return np.concatenate([big, np.asarray(panel)], axis=1)

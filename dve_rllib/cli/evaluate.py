"""``rllib evaluate CHECKPOINT``: the calls into ``dve_rllib.analysis.evaluate``, by kind."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dve_rllib.cli import common

DESCRIPTION = """\
Evaluate a trained agent: a checkpoint_NNNNNN directory, or a trial directory
(its latest checkpoint is used, and named in the output).

A DVEPPO checkpoint plays episodes on the agent's training levels or on unseen
test levels (the disjoint block of levels after its training levels) and
reports mean total reward, mean episode length and navigation efficiency
(mean reward / mean length; Table 1 shows it x 1e-2), optionally per level, as
a table on stdout and as JSON (--out). --gif writes episodes with the
attention weights alpha drawn beside the frames.

A checkpoint of another RLlib algorithm (e.g. PPO) is restored with RLlib's
Algorithm.from_checkpoint and evaluated by Algorithm.evaluate on its own env
and evaluation config: --episodes episodes on a local evaluation env runner,
reported with RLlib's metric names. --levels, --per-level, --num-envs and
--gif are DVEPPO's. Ray (--ray-*) runs only for such checkpoints.

A navigation checkpoint (env "navigation", SAVN's task; DVEPPO or DVEIMPALA)
plays the first --episodes episodes of the fixed evaluation sequence of
--split (val, the default, or test) in this process and reports SAVN's
metrics: success, SPL, total reward and episode length, overall, per room
type and in SAVN's buckets GreaterThan/1 and GreaterThan/5 (shortest path
L >= 1, >= 5). The default is 250 episodes per room type (SAVN's evaluation
size; 1000 for the four room types). The episodes depend only on the env
settings, --split, --seed and --episodes, so checkpoints are compared on the
same episodes. --levels, --per-level and --gif are ProcGen's; --split is the
navigation env's. To pick a run's best checkpoint on val and report it on
test, see `rllib analyze navigation-select`.

A checkpoint is code: RLlib's files are pickles, which run what they name
when loaded. Evaluate only checkpoints from a source you trust. Before
anything is unpickled, the checkpoint is checked against the dve_manifest.json
that dve_rllib signed when it saved it (SHA-256 digests and an HMAC with this
machine's key, ~/.config/dve_rllib/checkpoint_key): one without it, written on
another machine, or with a file RLlib reads changed since, is refused unless
--trust-checkpoint is given.
"""

EPILOG = """\
examples:
  rllib evaluate results/coinrun-dve/DVEPPO_procgen_00000 --episodes 500 --out eval.json
  rllib evaluate results/x/checkpoint_000100 --levels train --per-level --gif alpha.gif
  rllib evaluate results/nav/DVEIMPALA_navigation_00000/checkpoint_000010 --split test --out test.json
"""
#: NavigationEnv's evaluation splits (navigation.evaluate.EVAL_SPLITS; not imported: gymnasium).
SPLITS = ("val", "test")


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Adds ``rllib evaluate``."""
    parser = commands.add_parser(
        "evaluate",
        help="evaluate a checkpoint (DVEPPO: on training or unseen test levels)",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[
            common.checkpoint_parent(
                "a checkpoint_NNNNNN directory, or a trial directory (its latest checkpoint)"
            ),
            common.level_set_parent(
                None,
                "DVEPPO: the agent's training levels, or the disjoint block of unseen test "
                "levels (default test)",
            ),
            common.num_envs_parent(None, "DVEPPO: games played in parallel (default 8)"),
            common.deterministic_parent(),
            common.seed_parent("seed of the level sequence and the actions"),
            common.ray_parent(),
            common.trust_checkpoint_parent(),
        ],
    )
    parser.add_argument(
        "--episodes",
        type=common.positive_int,
        metavar="N",
        help="episodes to play (default 100; navigation: 250 per room type, SAVN's)",
    )
    parser.add_argument(
        "--split",
        choices=SPLITS,
        help="navigation: the split whose fixed episode sequence is played (default val)",
    )
    parser.add_argument(
        "--per-level", action="store_true", help="DVEPPO: also report each level seed"
    )
    parser.add_argument(
        "--out", type=Path, metavar="FILE", help="write the report as JSON to this file"
    )
    parser.add_argument(
        "--gif",
        type=Path,
        metavar="FILE",
        help="DVEPPO: write the first episodes as a GIF with alpha beside the frames",
    )
    parser.add_argument(
        "--gif-episodes",
        type=common.positive_int,
        default=1,
        metavar="N",
        help="episodes in the GIF (default %(default)s)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``rllib evaluate``: the evaluation of the checkpoint's kind; prints the report.

    AnalysisError and CheckpointError propagate to ``rllib``.
    """
    from dve_rllib.analysis.evaluate import (
        DEFAULT_EPISODES,
        DEFAULT_LEVELS,
        DEFAULT_PROCGEN_NUM_ENVS,
        check_options,
        check_rllib_options,
        evaluate_procgen,
        evaluate_with_rllib,
        evaluation_kind,
    )
    from dve_rllib.analysis.outputs import check_out_file
    from dve_rllib.checkpoint.loading import (
        check_checkpoint_files,
        read_checkpoint,
        resolve_checkpoint,
    )
    from dve_rllib.navigation.evaluate import DEFAULT_SPLIT, evaluate_navigation

    checkpoint = resolve_checkpoint(args.checkpoint)
    if checkpoint != args.checkpoint.expanduser().resolve():
        print(f"{args.checkpoint}: using its latest checkpoint, {checkpoint}")
    # A checkpoint is code (pickles): its signed manifest is checked before
    # anything in it is unpickled, read_checkpoint's class file included.
    common.verified_checkpoints([checkpoint], args.trust_checkpoint)
    info = read_checkpoint(checkpoint)
    # RLlib reads the state files deep inside the restore, where a truncated
    # one ends in a pickle traceback: name the file instead (only RLlib's files).
    check_checkpoint_files(checkpoint)
    # Before the "evaluating" line: an option of the other env is refused at once.
    check_options(
        info, split=args.split, levels=args.levels, per_level=args.per_level, gif=bool(args.gif)
    )
    kind = evaluation_kind(info)
    episodes = f"{args.episodes or DEFAULT_EPISODES} episodes"
    if kind == "navigation":
        split = args.split or DEFAULT_SPLIT
        what = f"(navigation) on the {split} split"
        episodes = f"{args.episodes} episodes" if args.episodes else "250 episodes per room type"
    elif kind == "procgen":
        levels = args.levels or DEFAULT_LEVELS
        what = f"on {levels} levels"
    else:
        what = f"(a {info.algorithm} checkpoint) with RLlib's Algorithm.evaluate"
    print(f"evaluating {checkpoint} {what}: {episodes}", flush=True)
    if kind == "navigation":
        report, written = evaluate_navigation(
            info,
            split,
            episodes=args.episodes,
            explore=not args.deterministic,
            num_envs=args.num_envs,
            seed=args.seed,
            out=args.out,
            progress=_progress_printer(),
        )
    elif kind == "procgen":
        report, written = evaluate_procgen(
            info,
            episodes=args.episodes or DEFAULT_EPISODES,
            levels=levels,
            per_level=args.per_level,
            explore=not args.deterministic,
            num_envs=args.num_envs or DEFAULT_PROCGEN_NUM_ENVS,
            seed=args.seed,
            out=args.out,
            gif=args.gif,
            gif_episodes=args.gif_episodes,
            progress=_progress_printer(),
        )
    else:
        for output in (args.out, args.gif):
            check_out_file(output)
        check_rllib_options(
            info,
            levels=args.levels,
            per_level=args.per_level,
            num_envs=args.num_envs,
            gif=args.gif is not None,
        )
        with _ray_session(args):
            report, written = evaluate_with_rllib(
                info,
                episodes=args.episodes or DEFAULT_EPISODES,
                explore=not args.deterministic,
                seed=args.seed,
                out=args.out,
            )
    _print_report(report)
    for path in written:
        print(f"written: {path}")
    return common.EXIT_OK


def _progress_printer():
    def show(done: int, total: int) -> None:
        step = max(1, total // 10)
        if done == total or done % step == 0:
            print(f"  episodes {done}/{total}", flush=True)

    return show


def _print_report(report: dict[str, Any]) -> None:
    if "split" in report and "spl" in report:  # navigation
        print_navigation_report(report)
        return
    if "mean_total_reward" not in report:  # RLlib's Algorithm.evaluate
        for name, value in report.items():
            if name not in ("checkpoint", "env", "explore", "evaluation"):
                print(
                    f"{name:<30}{value:.3f}" if isinstance(value, float) else f"{name:<30}{value}"
                )
        return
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


def print_navigation_report(report: dict[str, Any]) -> None:
    """SAVN's metrics: overall, per room type, per bucket (success and SPL in %)."""
    print(f"episodes                      {report['episodes']} ({report['split']} split)")
    print(f"success                       {100 * report['success']:.1f} %")
    print(f"SPL                           {100 * report['spl']:.1f} %")
    print(f"mean total reward             {report['total_reward']:.3f}")
    print(f"mean episode length           {report['episode_length']:.1f}")
    groups = [f"{room}/" for room in report.get("room_types", [])]
    groups += sorted({k.rsplit("/", 1)[0] + "/" for k in report if k.startswith("GreaterThan/")})
    for group in groups:
        count = int(report.get(f"{group}episodes", 0))
        if not count:
            print(f"  {group[:-1]:<26}  0 ep")
            continue
        print(
            f"  {group[:-1]:<26}{count:>4} ep, success {100 * report[f'{group}success']:.1f} %, "
            f"SPL {100 * report[f'{group}spl']:.1f} %"
        )


@contextlib.contextmanager
def _ray_session(args: argparse.Namespace) -> Iterator[None]:
    """Ray as ``rllib train`` starts it: join --ray-address, else a local instance on 127.0.0.1.

    Shut down when the block ends. A driver that is connected already
    (``ray.is_initialized()``) is used as it is.
    """
    import ray

    if ray.is_initialized():
        yield
        return
    common.prepare_ray(args)
    common.init_ray(args)
    try:
        yield
    finally:
        ray.shutdown()

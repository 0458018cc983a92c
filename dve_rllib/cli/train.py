"""``rllib train``: run classic RLlib experiment YAML files (or one algorithm on one env) with Tune.

The parser, its usage text and the flags; the work is :mod:`dve_rllib.experiments`.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import sys
from typing import Any

from dve_rllib import experiments
from dve_rllib.cli import common
from dve_rllib.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    init_ray,
    prepare_ray,
    print_error,
    print_warning,
)
from dve_rllib.experiments import console as output
from dve_rllib.experiments import report, resources, runner
from dve_rllib.experiments.files import load_yaml, parse_json_option

# Ray is imported inside train_experiments only: building the parser must not import it.

#: The source named in messages about an experiment given by --algo/--env.
COMMAND_LINE = "command line"


_USAGE = """\
rllib train [file] PATH [options]
       rllib train -f PATH [options]
       rllib train --algo ALGO --env ENV [options]"""

_DESCRIPTION = """\
Run the experiments of a classic RLlib experiment YAML file with Ray Tune
(`rllib train file PATH`, also `rllib train PATH` and `rllib train -f PATH`),
or one algorithm on one env (`rllib train --algo PPO --env CartPole-v1`).

The file maps experiment names to experiments:

  cartpole-ppo:
    env: CartPole-v1            # Tune-registered env (e.g. procgen) or gymnasium id
    run: PPO                    # algorithm: PPO, DVEPPO, ... (Tune's registry)
    stop: {training_iteration: 20, env_runners/episode_return_mean: 450}
    checkpoint_config: {checkpoint_frequency: 5, checkpoint_at_end: true}
    num_samples: 1              # repeats of each grid point / samples
    config:                     # AlgorithmConfig keys (update_from_dict)
      lr: {grid_search: [0.001, 0.0003]}
      gamma: {uniform: [0.95, 0.999]}
      env_config: {}
      model_config: {fcnet_hiddens: [64, 64]}

Experiment keys: env, run, stop, config, checkpoint_config (the fields of
tune.CheckpointConfig: checkpoint_frequency, checkpoint_at_end, num_to_keep,
checkpoint_score_attribute, checkpoint_score_order; the classic
checkpoint_freq, checkpoint_at_end and keep_checkpoints_num work too),
num_samples, storage_path, max_failures, scheduler (a Tune scheduler name:
async_hyperband or asha, hyperband, median_stopping_rule, pbt, ...; or
{type: NAME, ...arguments}), metric and mode (default
env_runners/episode_return_mean, max), which rank the trials.
Search spaces anywhere inside config: {grid_search: [..]}, {choice: [..]},
{uniform: [lo, hi]}, {loguniform: [lo, hi]}, {randint: [lo, hi]} (hi
exclusive). Numbers such as 1e-4 are read as floats.

Results, checkpoints and TensorBoard logs go to STORAGE/NAME/TRIAL/, where
STORAGE is --storage-path, else the experiment's storage_path, else
~/ray_results (relative paths are taken from the working directory). At
the end each trial (the best one, when there are many) is summed up: the
final training and evaluation episode return, length and navigation
efficiency, its searched config values, its logs and checkpoint, and the
commands to look at them.

The file is checked completely before Ray starts: a missing or malformed
file, an unknown key, algorithm, env or config key, a value of the wrong
type or one the algorithm's config validation rejects exits with status 2
and a message, and nothing is started or written. A trial that fails (e.g.
an env rejecting its env_config) exits with status 1 after the others end.
Without --ray-address, Ray runs locally and listens on 127.0.0.1 only.

--resume continues the experiments saved under the storage path with
Tune's restore: unfinished and failed trials go on from their last
checkpoint (weights, optimizer, lifetime counters, the L_CC switch), with
the saved config and stop criteria; finished trials stay finished. A
checkpoint is code (pickles): each one resumed from is first checked against
the dve_manifest.json signed when it was saved (this machine's checkpoint
key), and one that fails is refused unless --trust-checkpoint is given.
"""

_EPILOG = """\
examples:
  rllib train file tuned_examples/plunder_dve.yaml
  rllib train file x.yaml --stop '{"training_iteration": 2}' \\
      --config '{"num_env_runners": 0, "env_config": {"num_levels": 5}}'
  rllib train file x.yaml --checkpoint-freq 10 --num-samples 3 --storage-path results
  rllib train --algo PPO --env CartPole-v1 --stop '{"training_iteration": 5}'
  rllib train file x.yaml --storage-path results --resume   # continue after a kill
  rllib train file x.yaml --ray-num-cpus 2          # a local Ray with 2 CPUs
  rllib train file x.yaml --ray-address 127.0.0.1:6379   # join a running cluster
"""


# --------------------------------------------------------------------------
# The parser
# --------------------------------------------------------------------------


def options_parent() -> argparse.ArgumentParser:
    """The options of `rllib train` and `rllib example run`: overrides, output, Ray."""
    parent = argparse.ArgumentParser(add_help=False, parents=[common.ray_parent()])
    over = parent.add_argument_group("overrides (applied to every experiment of the file)")
    over.add_argument(
        "--stop",
        metavar="JSON",
        help="stop criteria replacing the file's, e.g. '{\"training_iteration\": 10}'",
    )
    over.add_argument(
        "--config",
        metavar="JSON",
        help="config deep-merged over the file's (nested mappings are merged key by "
        'key), e.g. \'{"env_config": {"num_levels": 5}}\'',
    )
    over.add_argument(
        "--storage-path",
        metavar="DIR",
        help="where results go (default: the experiment's storage_path, else ~/ray_results)",
    )
    over.add_argument(
        "--checkpoint-freq",
        type=common.non_negative_int,
        metavar="N",
        help="save a checkpoint every N iterations (0: never)",
    )
    over.add_argument(
        "--checkpoint-at-end",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="save a checkpoint when a trial ends (or not)",
    )
    over.add_argument(
        "--keep-checkpoints-num",
        type=common.positive_int,
        metavar="N",
        help="keep only the N latest checkpoints of a trial",
    )
    over.add_argument(
        "--num-samples",
        type=common.positive_int,
        metavar="N",
        help="run each grid point (or draw from the search space) N times",
    )
    parent.add_argument(
        "--resume",
        action="store_true",
        help="continue the file's experiments saved under the storage path (after a crash "
        "or a kill): unfinished and failed trials go on from their last checkpoint, with "
        "the saved config and stop criteria (so --stop, --config and the checkpoint and "
        "sample flags are refused); experiments never started run from the beginning",
    )
    common.add_trust_checkpoint(parent, "the checkpoints --resume continues from")
    parent.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="-v: also report trial starts and ends; -vv: every result",
    )
    return parent


def add_parser(commands: argparse._SubParsersAction) -> None:
    train = commands.add_parser(
        "train",
        help="train from an experiment file (rllib train file PATH) or --algo/--env",
        usage=_USAGE,
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[options_parent()],
    )
    train.add_argument(
        "words",
        nargs="*",
        metavar="[file] PATH",
        help="the experiment YAML file ('file' may be left out)",
    )
    train.add_argument("-f", "--file", metavar="PATH", help="the experiment YAML file")
    single = train.add_argument_group("one algorithm on one env, without a file")
    single.add_argument("--algo", "--run", dest="algo", metavar="ALGO", help="e.g. PPO, DVEPPO")
    single.add_argument("--env", metavar="ENV", help="e.g. CartPole-v1, procgen")
    train.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    """`rllib train`: the experiments of the file, or of --algo/--env."""
    return train_experiments(*experiments_of(args), args)


def experiments_of(args: argparse.Namespace) -> tuple[Any, str]:
    """The loaded experiment file (or the one experiment of --algo/--env) and its source."""
    path = _train_path(args)
    if path is not None:
        if args.algo or args.env:
            raise UsageError(
                "--algo/--env train without a file; to change the env of a file's "
                'experiments use --config \'{"env": "NAME"}\''
            )
        return load_yaml(path), path
    if not (args.algo and args.env):
        missing = "--env" if args.algo else "--algo" if args.env else "an experiment file"
        raise UsageError(
            f"rllib train: missing {missing}; use: rllib train file PATH, or rllib train "
            "--algo ALGO --env ENV"
        )
    # The experiment's directory name: gymnasium ids may hold '/' (ALE/Pong-v5)
    # and ':' (module:EnvId), which must not make it a path.
    name = re.sub(r"[^A-Za-z0-9._=+-]", "_", f"{args.algo}_{args.env}")
    return {name: {"run": args.algo, "env": args.env}}, COMMAND_LINE


def _train_path(args: argparse.Namespace) -> str | None:
    words = list(args.words)
    if words[:1] == ["file"]:
        words = words[1:]
        if not words:
            raise UsageError("rllib train file: missing PATH; use: rllib train file PATH")
    if len(words) > 1:
        raise UsageError(
            f"rllib train: unexpected arguments {' '.join(words[1:])!r}; "
            f"use: rllib train file {words[0]} [options]"
        )
    if words and args.file:
        raise UsageError(f"rllib train: give the file once: rllib train file {args.file}")
    return words[0] if words else args.file


# --------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------


def train_experiments(data: Any, source: str, args: argparse.Namespace) -> int:
    """Validates the experiments of a loaded file, then starts Ray and runs them one by one."""
    local = args.ray_address is None
    prepare_ray(args)
    if args.resume:
        _check_resume_options(args)
    prepared = _prepare(data, source, args)
    if local:
        # What a new local instance will have is known before it starts: at
        # most this machine's CPUs (Ray may detect fewer, e.g. in a container;
        # the check after the start covers that) and --ray-num-gpus if given.
        will_have = {"CPU": float(args.ray_num_cpus or os.cpu_count() or 1)}
        if args.ray_num_gpus is not None:
            will_have["GPU"] = float(args.ray_num_gpus)
        problem = resources.resource_problem(
            prepared, will_have, "the local Ray instance would have", only_named=True
        )
        if problem:
            raise UsageError(problem)
    resumable = runner.resumable(prepared, source, args.trust_checkpoint) if args.resume else {}

    # Piped or redirected to a file, stdout is block-buffered: progress of a
    # long run would only appear at its end.
    if isinstance(sys.stdout, io.TextIOWrapper):
        sys.stdout.reconfigure(line_buffering=True)
    output.plain_output()
    output.quiet_logs()
    try:
        init_ray(args, runtime_env={"worker_process_setup_hook": output.worker_setup_hook()})
    except ConnectionError as err:
        print_error(
            f"--ray-address {args.ray_address}: {err}. If the log above says "
            "InvalidAuthToken, the head uses token authentication and this driver has no token "
            "or another one: set RAY_AUTH_TOKEN or RAY_AUTH_TOKEN_PATH to the head's token "
            "(the driver uses ~/.ray/auth_token when neither is set)."
        )
        return EXIT_FAILED
    import ray

    try:
        problem = resources.resource_problem(
            prepared, ray.cluster_resources(), "the Ray cluster has"
        )
        if problem and local:
            raise UsageError(problem)
        if problem:
            print_warning(f"{problem} (waiting for the cluster to grow)")
        failed = False
        for item in prepared:
            if item.spec.name in resumable:
                path = resumable[item.spec.name]
                results, watch = runner.resume_experiment(item, path, verbose=1 + args.verbose)
            else:
                results, watch = runner.run_experiment(item, verbose=1 + args.verbose)
            failed |= report.report(item, results, watch)
        return EXIT_FAILED if failed else EXIT_OK
    finally:
        ray.shutdown()


def _prepare(
    data: Any, source: str, args: argparse.Namespace
) -> list[experiments.PreparedExperiment]:
    stop = None if args.stop is None else parse_json_option(args.stop, "--stop")
    config = None if args.config is None else parse_json_option(args.config, "--config")
    specs = experiments.parse(
        data,
        source=source,
        stop=stop,
        config=config,
        storage_path=args.storage_path,
        num_samples=args.num_samples,
        checkpoint_freq=args.checkpoint_freq,
        checkpoint_at_end=args.checkpoint_at_end,
        keep_checkpoints_num=args.keep_checkpoints_num,
    )
    return [experiments.prepare(spec) for spec in specs]


#: The options whose values Tune's saved experiment state holds: (attribute, flag).
RESUME_CONFLICTS = (
    ("stop", "--stop"),
    ("config", "--config"),
    ("checkpoint_freq", "--checkpoint-freq"),
    ("checkpoint_at_end", "--checkpoint-at-end"),
    ("keep_checkpoints_num", "--keep-checkpoints-num"),
    ("num_samples", "--num-samples"),
)


def _check_resume_options(args: argparse.Namespace) -> None:
    """Refuses the overrides that a resume could not apply.

    Tune's restore takes the stop criteria, checkpoint settings, samples and
    every trial's config from the experiment state it saved: an override
    would be silently ignored (or apply to some trials only), so it is an
    error rather than a surprise.
    """
    given = [flag for attribute, flag in RESUME_CONFLICTS if getattr(args, attribute) is not None]
    if given:
        raise UsageError(
            f"--resume continues the saved experiments with their own config, stop criteria "
            f"and checkpoint settings (Tune's experiment state), so {' and '.join(given)} "
            "cannot change them; drop "
            f"{'it' if len(given) == 1 else 'them'}, or train anew under another --storage-path"
        )

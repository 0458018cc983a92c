"""The `rllib` console script: `rllib train file EXPERIMENT.yaml`.

Ray 2.60 no longer ships an `rllib` command; this one restores its
`train file` form for classic experiment YAML files and runs them through
Ray Tune. Everything that can be checked is checked before Ray starts
(`dve_rllib.cli.experiment`): a bad file exits with status 2 and one message,
and neither starts Ray nor creates a directory. Trial failures (say, an env
that rejects its env_config) exit with status 1 and show the root cause.

Ray and Tune are imported inside the functions that need them, so the CLI
adds nothing to the start-up of `rllib --help` beyond `import dve_rllib`.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import io
import os
import re
import sys
import textwrap
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from dve_rllib.cli import experiment
from dve_rllib.cli.experiment import ExperimentError, PreparedExperiment
from dve_rllib.ray_local import is_loopback_address, loopback_environment

if TYPE_CHECKING:
    from ray.tune import Callback, Result, ResultGrid

#: Seconds between progress tables; Tune's default of 5 s floods long runs.
PROGRESS_INTERVAL_S = 30

EXIT_OK, EXIT_TRIAL_FAILED, EXIT_USAGE = 0, 1, 2

_TRAIN_FILE_DESCRIPTION = f"""\
Run the experiments of a classic RLlib experiment YAML file with Ray Tune.

The file maps experiment names to experiments:

  cartpole-ppo:
    env: CartPole-v1            # Tune-registered env (e.g. ours) or gymnasium id
    run: PPO                    # algorithm: PPO, DVEPPO, ... (Tune's registry)
    stop: {{training_iteration: 20, env_runners/episode_return_mean: 450}}
    checkpoint_config: {{checkpoint_frequency: 5, checkpoint_at_end: true}}
    num_samples: 1              # repeats of each grid point / samples
    config:                     # AlgorithmConfig keys (update_from_dict)
      lr: {{grid_search: [0.001, 0.0003]}}
      gamma: {{uniform: [0.95, 0.999]}}
      env_config: {{}}
      model_config: {{fcnet_hiddens: [64, 64]}}

{
    textwrap.fill(
        f"Experiment keys: {', '.join(experiment.EXPERIMENT_KEYS)}. checkpoint_config "
        f"takes {', '.join(experiment.CHECKPOINT_FIELDS)}; the classic checkpoint_freq, "
        "checkpoint_at_end and keep_checkpoints_num work too. scheduler is a Tune "
        "scheduler name (async_hyperband or asha, hyperband, median_stopping_rule, pbt, "
        "...) or {type: NAME, ...arguments}; metric and mode (default "
        f"{experiment.DEFAULT_METRIC}, {experiment.DEFAULT_MODE}) rank the trials.",
        width=79,
    )
}
Search spaces anywhere inside config: {{grid_search: [..]}}, {{choice: [..]}},
{{uniform: [lo, hi]}}, {{loguniform: [lo, hi]}}, {{randint: [lo, hi]}} (hi
exclusive). Numbers such as 1e-4 are read as floats.

Results, checkpoints and TensorBoard logs go to STORAGE/NAME/TRIAL/, where
STORAGE is --storage-path, else the experiment's storage_path, else
{experiment.DEFAULT_STORAGE_PATH} (relative paths are taken from the working directory).
At the end the best trial of each experiment is printed with its metric,
its searched config values and its directory.

The file is checked completely before Ray starts: a missing or malformed
file, an unknown key, algorithm, env or config key, a value of the wrong
type or one the algorithm's config validation rejects exits with status 2
and a message, and nothing is started or written. A trial that fails (e.g.
an env rejecting its env_config) exits with status 1 after the others end.
Without --ray-address, Ray runs locally and listens on 127.0.0.1 only.
"""

_TRAIN_FILE_EPILOG = """\
examples:
  rllib train file tuned_examples/plunder_dve.yaml
  rllib train file x.yaml --stop '{"training_iteration": 2}' \\
      --config '{"num_env_runners": 0, "env_config": {"num_levels": 5}}'
  rllib train file x.yaml --storage-path results --ray-address 127.0.0.1:6379
"""


# Modules that each add one subcommand with register_cli(subcommands).
ANALYSIS_COMMANDS = (
    "dve_rllib.analysis.evaluate",
    "dve_rllib.analysis.results",
    "dve_rllib.analysis.value_clusters",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser; each command adds its own subparser."""
    parser = argparse.ArgumentParser(
        prog="rllib",
        description="Train RLlib algorithms from classic experiment YAML files "
        "(the CLI that Ray 2.60 removed, restored by dve_rllib).",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_train_parser(commands)
    for module in ANALYSIS_COMMANDS:
        importlib.import_module(module).register_cli(commands)
    return parser


def _add_train_parser(commands: argparse._SubParsersAction) -> None:
    train = commands.add_parser(
        "train",
        help="train from an experiment file: rllib train file PATH",
        description="Train an algorithm. The only form is `rllib train file PATH`.",
    )
    forms = train.add_subparsers(dest="form", metavar="FORM", required=True)
    file_parser = forms.add_parser(
        "file",
        help="run the experiments of an experiment YAML file",
        description=_TRAIN_FILE_DESCRIPTION,
        epilog=_TRAIN_FILE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    file_parser.add_argument("path", metavar="PATH", help="experiment YAML file")
    file_parser.add_argument(
        "--stop",
        metavar="JSON",
        help="stop criteria replacing the file's, e.g. '{\"training_iteration\": 10}'",
    )
    file_parser.add_argument(
        "--config",
        metavar="JSON",
        help="config deep-merged over the file's (nested mappings are merged key by "
        'key), e.g. \'{"env_config": {"num_levels": 5}}\'',
    )
    file_parser.add_argument(
        "--storage-path",
        metavar="DIR",
        help=f"where results go (default: the experiment's storage_path, else "
        f"{experiment.DEFAULT_STORAGE_PATH})",
    )
    file_parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="join a running Ray cluster (ray.init(address=ADDR), e.g. 'auto' or "
        "127.0.0.1:6379) instead of starting a local one",
    )
    file_parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="-v: also report trial starts and ends; -vv: every result",
    )
    file_parser.set_defaults(func=train_file)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    from dve_rllib.analysis import AnalysisError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except AnalysisError as err:
        print(f"rllib: error: {err}", file=sys.stderr)
        return EXIT_USAGE


def train_file(args: argparse.Namespace) -> int:
    """`rllib train file`: validate everything, then start Ray and run Tune."""
    local = args.ray_address is None
    if local or is_loopback_address(args.ray_address):
        # Else a local node binds to the machine's network address.
        loopback_environment()
    try:
        prepared = _prepare(args)
    except ExperimentError as err:
        print(f"rllib: error: {err}", file=sys.stderr)
        return EXIT_USAGE

    # Piped or redirected to a file, stdout is block-buffered: progress of a
    # long run would only appear at its end.
    if isinstance(sys.stdout, io.TextIOWrapper):
        sys.stdout.reconfigure(line_buffering=True)
    try:
        _init_ray(args.ray_address)
    except ConnectionError as err:
        print(
            f"rllib: error: --ray-address {args.ray_address}: {err}. If the log above says "
            "InvalidAuthToken, the head uses token authentication: export RAY_AUTH_MODE=token "
            "(Ray sends ~/.ray/auth_token by itself only for address 'auto').",
            file=sys.stderr,
        )
        return EXIT_TRIAL_FAILED
    try:
        problem = _resource_problem(prepared)
        if problem and local:
            print(f"rllib: error: {problem}", file=sys.stderr)
            return EXIT_USAGE
        if problem:
            print(f"rllib: warning: {problem} (waiting for the cluster to grow)", file=sys.stderr)
        failed = False
        for item in prepared:
            results, failed_configs = _run(item, verbose=1 + args.verbose)
            failed |= _report(item, results, failed_configs)
        return EXIT_TRIAL_FAILED if failed else EXIT_OK
    finally:
        import ray

        ray.shutdown()


def _prepare(args: argparse.Namespace) -> list[PreparedExperiment]:
    stop = None if args.stop is None else experiment.parse_json_option(args.stop, "--stop")
    config = None if args.config is None else experiment.parse_json_option(args.config, "--config")
    specs = experiment.parse_experiments(experiment.load_yaml(args.path), args.path)
    specs = [
        experiment.apply_overrides(s, stop=stop, config=config, storage_path=args.storage_path)
        for s in specs
    ]
    return [experiment.prepare_experiment(s) for s in specs]


# --------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------


def _init_ray(address: str | None) -> None:
    """Joins the cluster at `address`, or starts a new local Ray instance.

    `address="local"` matters: a plain `ray.init()` silently joins any
    cluster that `ray start` left running on this machine (someone else's).
    Token authentication is left to RAY_AUTH_MODE: a driver that sends a
    token to a head without authentication connects, but its actors die.
    """
    import ray

    if address is None:
        ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=False)
        return
    ray.init(address=address)


def _resource_problem(prepared: Sequence[PreparedExperiment]) -> str | None:
    """Why a trial could never be placed on this cluster, or None.

    Tune would otherwise keep such a trial PENDING forever, e.g. PPO with
    num_env_runners: 2 needs 3 CPUs (one for the algorithm itself).
    """
    import ray

    total = ray.cluster_resources()
    for item in prepared:
        short = {k: v for k, v in item.resources.items() if v > total.get(k, 0.0)}
        if short:
            have = {k: total.get(k, 0.0) for k in short}
            return (
                f"{item.spec.where}: one trial needs {_format_resources(item.resources)} "
                f"but the Ray cluster has {_format_resources(have)}; lower num_env_runners, "
                "num_learners or their num_cpus_*/num_gpus_* settings"
            )
    return None


def _format_resources(resources: dict[str, float]) -> str:
    return ", ".join(f"{v:g} {k}" for k, v in sorted(resources.items()))


# --------------------------------------------------------------------------
# Tune
# --------------------------------------------------------------------------


def _run(item: PreparedExperiment, verbose: int) -> tuple[ResultGrid, dict[str, dict]]:
    """Runs one experiment with `tune.Tuner`.

    Returns the results and the resolved configs of the failed trials, by
    trial directory.
    """
    from ray import tune

    # The new Tune output ignores a custom reporter, and the table it infers
    # shows none of RLlib's nested metrics.
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    spec = item.spec
    # metric/mode go to TuneConfig only when asked for (or a scheduler needs
    # them): there Tune fails a trial whose result lacks the metric, and
    # RLlib reports no episode return before the first episode ends.
    rank_in_tune = spec.metric is not None or spec.mode is not None or item.scheduler is not None
    metric_columns = {
        "training_iteration": "iter",
        "time_total_s": "time (s)",
        "num_env_steps_sampled_lifetime": "env steps",
        "env_runners/episode_return_mean": "return",
        "env_runners/episode_len_mean": "ep. length",
    }
    metric_columns.setdefault(item.metric, item.metric)
    reporter = tune.CLIReporter(
        metric_columns=metric_columns,
        # An empty mapping would make Tune print the whole config as the best
        # trial's "parameters"; with nothing searched, the env says enough.
        parameter_columns={key: _display_key(key) for key in item.searched} or {"env": "env"},
        max_report_frequency=PROGRESS_INTERVAL_S,
        # Tune's default prints the trial table only at the end below -vvv.
        print_intermediate_tables=True,
        metric=None if rank_in_tune else item.metric,
        mode=None if rank_in_tune else item.mode,
        sort_by_metric=True,
    )
    watch = _trial_watch(spec.stop)
    tuner = tune.Tuner(
        item.algo_cls,
        param_space=item.algo_config,
        tune_config=tune.TuneConfig(
            num_samples=spec.num_samples,
            scheduler=item.scheduler,
            metric=item.metric if rank_in_tune else None,
            mode=item.mode if rank_in_tune else None,
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=item.storage_path,
            stop=spec.stop or None,
            checkpoint_config=tune.CheckpointConfig(**spec.checkpoint),
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            verbose=min(verbose, 3),
            progress_reporter=reporter,
            callbacks=[watch],
        ),
    )
    if not spec.stop:
        print(
            f"rllib: warning: {spec.where} has no stop criteria; it runs until interrupted",
            file=sys.stderr,
        )
    return tuner.fit(), watch.failed_configs


def _trial_watch(stop: dict[str, float]) -> Callback:
    """A Tune callback for what Tune leaves unsaid.

    It warns when a stop key is missing from a trial's first result (Tune
    only logs that, buried in the progress output, and then trains forever,
    e.g. for the old-stack name episode_reward_mean), and it keeps the config
    of each failed trial: `Result.config` comes from the last reported result
    and is None for a trial that failed while being built, and such a trial
    has no params.json either.
    """
    from ray.tune import Callback
    from ray.tune.utils import flatten_dict

    class TrialWatch(Callback):
        def __init__(self) -> None:
            self.failed_configs: dict[str, dict] = {}
            self._seen: set[str] = set()

        def on_trial_result(
            self, iteration: int, trials: list[Any], trial: Any, result: dict, **info: Any
        ) -> None:
            if trial.trial_id in self._seen:
                return
            self._seen.add(trial.trial_id)
            flat = flatten_dict(result, delimiter="/")
            for key in stop:
                if key not in flat:
                    close = difflib.get_close_matches(key, list(flat), n=3, cutoff=0.6)
                    hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
                    print(
                        f"rllib: warning: stop key {key!r} is not in the first result of "
                        f"{trial}{hint} If it is never reported, only the other stop "
                        "criteria can end the trial.",
                        file=sys.stderr,
                    )

        def on_trial_error(
            self, iteration: int, trials: list[Any], trial: Any, **info: Any
        ) -> None:
            self.failed_configs[trial.path] = trial.config

    return TrialWatch()


def _report(item: PreparedExperiment, results: ResultGrid, failed_configs: dict[str, dict]) -> bool:
    """Prints the best trial and any trial errors; returns whether a trial failed."""
    spec = item.spec
    failed = [r for r in results if r.error is not None]
    print(
        f"\n== {spec.name}: {len(results)} trial(s), {len(failed)} failed; "
        f"results in {results.experiment_path}"
    )
    best = _best_result(results, item.metric, item.mode)
    if best is None:
        print(f"no trial reported {item.metric!r}, so there is no best trial")
    else:
        print(f"best trial ({item.metric}, {item.mode}): {os.path.basename(best.path)}")
        print(f"  {item.metric} = {_lookup(best.metrics, item.metric)}")
        for key in item.searched:
            print(f"  {_display_key(key)} = {_lookup(best.config or {}, key)!r}")
        print(f"  log directory: {best.path}")
        if best.checkpoint is not None:
            print(f"  checkpoint: {best.checkpoint.path}")
    for result in failed:
        cause = root_cause(result.error)
        env_cause = _env_creation_error(spec.env, failed_configs.get(result.path, {}))
        if env_cause is not None:
            also = "" if env_cause == cause else f"; the trial itself reported {cause}"
            cause = f"{env_cause} (raised creating the env with this trial's env_config{also})"
        print(
            f"rllib: error: {spec.where}: trial {os.path.basename(result.path)} failed: "
            f"{cause}\n  (traceback: {os.path.join(result.path, 'error.txt')})",
            file=sys.stderr,
        )
    return bool(failed)


def _best_result(results: ResultGrid, metric: str, mode: str) -> Result | None:
    """The trial whose last `metric` is best, or None if no trial reported it."""
    try:
        best = results.get_best_result(metric=metric, mode=mode, scope="last")
    except RuntimeError:
        return None
    return best if _lookup(best.metrics or {}, metric) is not None else None


def _env_creation_error(env: str, trial_config: dict[str, Any]) -> str | None:
    """The error creating the trial's env raises on the cluster, or None.

    When a remote env runner cannot create its env, RLlib 2.60 (with the
    default restart_failed_env_runners=True) only logs the env's error and
    the trial then fails with an unrelated IndexError in
    EnvRunnerGroup.get_spaces. Creating one env again, as a Ray task where
    the env runners ran, recovers the real cause.
    """
    import ray

    probe = ray.remote(num_cpus=0, max_retries=0)(probe_env)
    task = probe.remote(env, dict(trial_config.get("env_config") or {}))
    try:
        ray.get(task, timeout=300)
    except ray.exceptions.GetTimeoutError:
        ray.cancel(task, force=True)
        return None
    except Exception as err:  # noqa: BLE001 (whatever the env raises is the answer)
        return root_cause(err)
    return None


def probe_env(env: str, env_config: dict[str, Any]) -> None:
    """Creates and closes one env the way RLlib's single-agent env runners do."""
    import gymnasium as gym
    from ray.rllib.env.env_context import EnvContext
    from ray.tune.registry import ENV_CREATOR, _global_registry

    if _global_registry.contains(ENV_CREATOR, env):
        instance = _global_registry.get(ENV_CREATOR, env)(
            EnvContext(env_config, worker_index=1, num_workers=1)
        )
    else:
        instance = gym.make(env, **env_config)
    instance.close()


def root_cause(error: BaseException) -> str:
    """The innermost error behind a trial failure, as 'ValueError: message'.

    Tune hands back the trial's exception, often a RayTaskError or an actor
    error whose text is a whole remote traceback; the user needs its last
    'SomeError: message' line, e.g. the env's ValueError about env_config.
    """
    from ray.exceptions import RayError, RayTaskError

    current: BaseException = error
    for _ in range(20):  # chains are short; the bound guards against cycles
        if isinstance(current, RayTaskError) and current.cause is not None:
            nxt = current.cause
        else:
            nxt = current.__cause__
        if nxt is None or nxt is current:
            break
        current = nxt
    text = str(current).strip()
    if isinstance(current, RayError):  # its text is a remote traceback
        matches = re.findall(r"^(\w+(?:Error|Exception|Exit)): (.+)$", text, flags=re.MULTILINE)
        if matches:
            name, message = matches[-1]
            return f"{name}: {message}"
    first_line = text.splitlines()[0] if text else ""
    return f"{type(current).__name__}: {first_line}" if first_line else type(current).__name__


def _display_key(key: str) -> str:
    """A param-space key as the YAML writes it (`to_dict()` says _model_config)."""
    prefix = "_model_config/"
    return "model_config/" + key[len(prefix) :] if key.startswith(prefix) else key


def _lookup(nested: dict[str, Any], key: str) -> Any:
    value: Any = nested
    for part in key.split("/"):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


if __name__ == "__main__":
    sys.exit(main())

"""The plain-torch bound of DVEIMPALA's navigation work, next to its training on the same paths.

Per path (``savn_offline``, ``miniworld``): the module's rollout and one learner
update in plain torch, the env alone, and DVEIMPALA training on the same shapes,
interleaved in rounds; benchmarks/README.md ("Navigation against its bound") says
what each figure times.

    python benchmarks/roofline_navigation.py --paths savn_offline miniworld
    python benchmarks/roofline_navigation.py --paths savn_offline --no-training --rounds 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# The benchmarks/ imports follow the sys.path line above; torch, RLlib and dve_rllib are
# imported where used, so --help and argument errors answer without loading them.
from benchmarks.common import (  # noqa: E402
    SettingError,
    Stopwatch,
    check_positive_ints,
    inner_phases,
    json_object,
    jsonable,
    local_ray,
    median_per_key,
    positive_int,
)
from benchmarks.reporting import (  # noqa: E402
    format_navigation_summary,
    write_report,
)

DEFAULT_OUT = REPO / "benchmarks" / "out" / "roofline_navigation.json"

#: The navigation bound's two input paths and their settings: the module and the
#: batch shapes of the 2-CPU navigation runs (benchmarks/navigation.py trains the
#: same). ``savn_offline``: SAVN's model (LSTM 512, sequences of 50 as the
#: paper's 50 steps per update) on ResNet-sized features; ``miniworld``: the
#: short MiniWorld example's (tuned_examples/miniworld_nav_short.yaml) frames
#: and small model. Both: 4 envs in one env runner, the train batch two
#: fragments (IMPALA: one update of the whole batch).
#: The critic both paths train with (benchmarks/navigation.py's): DVE, N_b 3.
NAV_DVE = {"dve_value_head": "dve", "dve_num_heads": 3}
NAVIGATION_PATHS: dict[str, dict[str, Any]] = {
    "savn_offline": {
        "visual": {"shape": (512, 7, 7), "dtype": "float32"},
        "model_config": {"lstm_cell_size": 512, "max_seq_len": 50, **NAV_DVE},
        "envs": 4,
        "steps": 50,
        "train_batch": 400,
    },
    "miniworld": {
        "visual": {"shape": (32, 32, 3), "dtype": "uint8"},
        "model_config": {
            "cnn_channels": [16, 32],
            "lstm_cell_size": 128,
            "max_seq_len": 30,
            "nav_dropout": 0.0,
            **NAV_DVE,
        },
        "envs": 4,
        "steps": 30,
        "train_batch": 120,
    },
}
NAV_NUM_ACTIONS = 6
NAV_GLOVE_DIM = 300
# IMPALA's loss coefficients and optimizer as the navigation examples set them.
NAV_LR = 1e-3
NAV_GRAD_CLIP = 40.0

# The scenes both paths run on: MiniWorld's kitchens 1 and 2 at 32x32 (the short
# example's), rendered per step, or exported once in SAVN's offline format.
NAV_MINIWORLD_SCENES = ["miniworld_kitchen_1", "miniworld_kitchen_2"]
NAV_SAVN_SCENES = ["FloorPlan1_physics", "FloorPlan2_physics"]  # SAVN's names of the same
NAV_FRAME = {"frame_width": 32, "frame_height": 32}


# --- the setting and the module -----------------------------------------------------


def navigation_setting(path: str, **overrides: Any) -> dict[str, Any]:
    """The path's setting with overrides (None = keep); raises SettingError on a bad one."""
    if path not in NAVIGATION_PATHS:
        raise SettingError("--paths", f"{path!r}; allowed: {list(NAVIGATION_PATHS)}")
    base = NAVIGATION_PATHS[path]
    setting = {
        "path": path,
        "visual": dict(base["visual"]),
        "model_config": {**base["model_config"], **(overrides.pop("model_config", None) or {})},
        "envs": base["envs"],
        "steps": base["steps"],
        "train_batch": base["train_batch"],
        "threads": 2,
        "repeats": 3,
    }
    for key, value in overrides.items():
        if value is not None:
            setting[key] = value
    flags = {
        "envs": "--envs",
        "steps": "--steps",
        "train_batch": "--train-batch",
        "threads": "--threads",
        "repeats": "--repeats",
    }
    check_positive_ints({flag: setting[key] for key, flag in flags.items()})
    seq_len = int(setting["model_config"]["max_seq_len"])
    if setting["train_batch"] % seq_len:
        raise SettingError(
            "--train-batch",
            f"{setting['train_batch']} is not a multiple of max_seq_len {seq_len} "
            "(the learner's batch is whole sequences)",
        )
    try:
        module = _build_navigation_module(setting)
    except (ValueError, TypeError, KeyError) as exc:
        raise SettingError(
            "--model-config", f"{json.dumps(setting['model_config'])}: {exc}"
        ) from exc
    setting["model_config_resolved"] = jsonable(dict(module.model_config))
    setting["num_parameters"] = sum(p.numel() for p in module.parameters())
    return setting


def _navigation_spaces(visual: dict[str, Any]):
    import gymnasium as gym
    import numpy as np

    if visual["dtype"] == "uint8":
        visual_space = gym.spaces.Box(0, 255, tuple(visual["shape"]), np.uint8)
    else:
        visual_space = gym.spaces.Box(-np.inf, np.inf, tuple(visual["shape"]), np.float32)
    obs = gym.spaces.Dict(
        {
            "visual": visual_space,
            "target": gym.spaces.Box(-np.inf, np.inf, (NAV_GLOVE_DIM,), np.float32),
            "previous_action": gym.spaces.Box(0.0, 1.0, (NAV_NUM_ACTIONS + 1,), np.float32),
        }
    )
    return obs, gym.spaces.Discrete(NAV_NUM_ACTIONS)


def _build_navigation_module(setting: dict[str, Any], inference_only: bool = False):
    from dve_rllib.navigation.module import NavigationRLModule

    obs_space, action_space = _navigation_spaces(setting["visual"])
    return NavigationRLModule(
        observation_space=obs_space,
        action_space=action_space,
        model_config=dict(setting["model_config"]),
        inference_only=inference_only,
    )


def _navigation_obs(visual: dict[str, Any], lead: tuple[int, ...]):
    import torch

    shape = (*lead, *visual["shape"])
    if visual["dtype"] == "uint8":
        frames = torch.randint(0, 256, shape, dtype=torch.uint8)
    else:
        frames = torch.randn(shape).clamp(min=0)  # ResNet features are post-ReLU
    previous = torch.zeros((*lead, NAV_NUM_ACTIONS + 1))
    previous[..., 0] = 1.0
    return {
        "visual": frames,
        "target": torch.randn((*lead, NAV_GLOVE_DIM)),
        "previous_action": previous,
    }


# --- the bound ----------------------------------------------------------------------


def measure_navigation_bound(
    path: str = "savn_offline",
    *,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Times DVEIMPALA's navigation work in plain torch; returns the report dict.

    ``path`` is a key of :data:`NAVIGATION_PATHS`; ``overrides`` (envs, steps,
    train_batch, threads, repeats, model_config: merged into the path's) change
    its setting. ``rollout_s``: ``steps`` steps of the env runners' module
    (inference_only) on ``envs`` observations; ``learner_s``: one update of the
    whole train batch. ``bound_env_steps_per_s`` = 1 / (rollout per env step +
    learner per env step), no env stepping.
    """
    import torch

    log = log or (lambda message: None)
    setting = navigation_setting(path, **overrides)
    previous_threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        torch.set_num_threads(setting["threads"])
        try:
            return _measure_navigation(setting, log)
        finally:
            torch.set_num_threads(previous_threads)


class NavigationIteration:
    """DVEIMPALA's work on one path: the env runner's rollout and the learner's update."""

    def __init__(self, setting: dict[str, Any]):
        import torch
        from ray.rllib.core.columns import Columns

        self.envs, self.steps = setting["envs"], setting["steps"]
        self.seq_len = int(setting["model_config"]["max_seq_len"])
        self.rows = setting["train_batch"] // self.seq_len
        self.runner_module = _build_navigation_module(setting, inference_only=True)
        self.learner_module = _build_navigation_module(setting)
        # A fresh [E, 1, ...] observation per step, as the env runner's connectors build them.
        self.step_obs = [
            _navigation_obs(setting["visual"], (self.envs, 1)) for _ in range(self.steps)
        ]
        rows, seq_len = self.rows, self.seq_len
        self.batch = {
            Columns.OBS: _navigation_obs(setting["visual"], (rows, seq_len)),
            Columns.STATE_IN: self.initial_state(rows),
            Columns.SEQ_LENS: torch.full((rows,), seq_len, dtype=torch.int32),
            Columns.ACTIONS: torch.randint(0, NAV_NUM_ACTIONS, (rows, seq_len)),
            Columns.ADVANTAGES: torch.randn(rows, seq_len),
            Columns.VALUE_TARGETS: torch.randn(rows, seq_len),
        }
        self.optimizer = torch.optim.Adam(self.learner_module.parameters(), lr=NAV_LR)

    def initial_state(self, n: int) -> dict[str, Any]:
        import torch

        return {
            k: torch.as_tensor(v).expand(n, *v.shape).contiguous()
            for k, v in self.learner_module.get_initial_state().items()
        }

    def rollout(self, num_steps: int | None = None) -> None:
        """``forward_exploration`` per step, the recurrent state carried, an action sample."""
        import torch
        from ray.rllib.core.columns import Columns

        self.runner_module.eval()
        state = self.initial_state(self.envs)
        with torch.no_grad():
            for obs in self.step_obs[: num_steps or self.steps]:
                out = self.runner_module.forward_exploration(
                    {Columns.OBS: obs, Columns.STATE_IN: state}
                )
                logits = out[Columns.ACTION_DIST_INPUTS].reshape(self.envs, -1)
                torch.multinomial(torch.softmax(logits, dim=-1), 1)
                state = out[Columns.STATE_OUT]

    def update(self) -> None:
        """An actor-critic loss (no V-trace, no L_CC), backward, clipping at 40, Adam."""
        import torch
        from ray.rllib.core.columns import Columns

        module, batch = self.learner_module, self.batch
        module.train()
        fwd = module._forward_train(batch)
        logp_all = torch.log_softmax(fwd[Columns.ACTION_DIST_INPUTS], dim=-1)
        logp = logp_all.gather(-1, batch[Columns.ACTIONS].unsqueeze(-1)).squeeze(-1)
        values = module.compute_values(batch, embeddings=fwd[Columns.EMBEDDINGS])
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        loss = (
            -(logp * batch[Columns.ADVANTAGES]).mean()
            + 0.5 * (values - batch[Columns.VALUE_TARGETS]).square().mean()
            - 0.01 * entropy.mean()
        )
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), NAV_GRAD_CLIP)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)


def _measure_navigation(setting: dict[str, Any], log) -> dict[str, Any]:
    work = NavigationIteration(setting)
    log("warm-up ...")
    work.rollout(num_steps=2)
    work.update()
    watch = Stopwatch()
    samples: dict[str, list[float]] = {"rollout_s": [], "learner_s": []}
    for r in range(setting["repeats"]):
        log(f"repeat {r + 1}/{setting['repeats']} ...")
        samples["rollout_s"].append(watch.timed(work.rollout))
        samples["learner_s"].append(watch.timed(work.update))
    phases = {k: statistics.median(v) for k, v in samples.items()}
    rollout_per_step = phases["rollout_s"] / (work.envs * work.steps)
    learner_per_step = phases["learner_s"] / setting["train_batch"]
    public = {k: v for k, v in setting.items() if k != "model_config_resolved"}
    return {
        "navigation": setting["path"],
        "setting": {
            **public,
            "visual": {**setting["visual"], "shape": list(setting["visual"]["shape"])},
            "seq_len": work.seq_len,
            "rows": work.rows,
            "model_config_resolved": setting["model_config_resolved"],
            "data": "random observations, actions, advantages and targets (no env stepped)",
        },
        "phases_median_s": phases,
        "phase_samples_s": samples,
        "rollout_per_env_step_s": rollout_per_step,
        "learner_per_env_step_s": learner_per_step,
        "bound_env_steps_per_s": 1.0 / (rollout_per_step + learner_per_step),
        "contention": watch.contention(),
    }


# --- the env alone and the training -------------------------------------------------


def navigation_env_config(path: str, data_dir: str | None = None) -> dict[str, Any]:
    """NavigationEnv's config of a path (``data_dir``: the savn_offline export)."""
    task = {"room_types": ["kitchen"], "targets": ["Fridge"]}
    if path == "miniworld":
        return {"backend": "miniworld", **NAV_FRAME, "scenes": list(NAV_MINIWORLD_SCENES), **task}
    return {
        "backend": "savn_offline",
        "data_dir": data_dir,
        "scenes": list(NAV_SAVN_SCENES),
        **task,
    }


def measure_navigation_env(env_config: dict[str, Any], steps: int, repeats: int, seed: int = 0):
    """The env alone: median s per step of random actions (resets included) after a warm-up."""
    from dve_rllib.navigation.env import NavigationEnv, clear_backend_cache

    clear_backend_cache()
    env = NavigationEnv(env_config)
    env.reset(seed=seed)
    env.action_space.seed(seed)

    def run(n: int) -> None:
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()

    watch = Stopwatch()
    try:
        run(min(steps, 50))  # builds the scenes, fills the caches
        samples = [watch.timed(run, steps) / steps for _ in range(repeats)]
    finally:
        env.close()
    return statistics.median(samples), samples


def navigation_training_config(
    setting: dict[str, Any], env_config: dict[str, Any], min_time_s: float
):
    """DVEIMPALA as the navigation examples train it, on the bound's module and batch shapes."""
    from dve_rllib import DVEIMPALAConfig

    mc = {k: v for k, v in setting["model_config"].items() if not k.startswith("dve_")}
    dve = {k: v for k, v in setting["model_config"].items() if k.startswith("dve_")}
    return (
        DVEIMPALAConfig()
        .environment("navigation", env_config=env_config)
        .env_runners(
            num_env_runners=1,
            num_envs_per_env_runner=setting["envs"],
            rollout_fragment_length=setting["steps"],
        )
        .learners(num_learners=0)
        .training(
            train_batch_size_per_learner=setting["train_batch"],
            lr=NAV_LR,
            grad_clip=NAV_GRAD_CLIP,
            entropy_coeff=0.01,
            vf_loss_coeff=0.5,
        )
        .rl_module(model_config=mc)
        .dve(**dve, dve_cc_schedule="always")
        .reporting(min_time_s_per_iteration=min_time_s)
        .debugging(seed=0)
    )


def run_navigation(
    paths: Sequence[str],
    *,
    train: bool = True,
    rounds: int = 3,
    iterations: int = 3,
    warmup: int = 2,
    env_steps: int = 500,
    min_time_s: float = 4.0,
    learner_threads: Sequence[int | None] = (None,),
    env_runner_nice: Sequence[int | None] = (None,),
    log: Callable[[str], None] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """The navigation bound of each path, next to DVEIMPALA's training on it, interleaved.

    Per path, in one process: the env alone, then ``rounds`` rounds of [one
    bound measurement (``repeats`` 1) and ``iterations`` training iterations]
    for each path in turn, after ``warmup`` training iterations each; every
    round's first iteration is dropped. Each of ``learner_threads`` (torch
    threads of the local learner; None = as found) and ``env_runner_nice``
    trains in every round, the first pair as ``training``, the others as
    ``training_<label>``. Figures: medians over rounds.
    """
    log = log or (lambda message: None)
    settings = {path: navigation_setting(path, **dict(overrides, repeats=1)) for path in paths}
    report: dict[str, Any] = {"paths": {}}
    with tempfile.TemporaryDirectory(prefix="dve_nav_roofline_") as data_dir:
        if "savn_offline" in paths:
            from dve_rllib.navigation.backends.miniworld.export import export_savn_offline

            log("exporting the MiniWorld scenes in SAVN's offline format ...")
            export_savn_offline(
                {"backend": "miniworld", **NAV_FRAME}, NAV_MINIWORLD_SCENES, data_dir
            )
        env_configs = {path: navigation_env_config(path, data_dir) for path in paths}
        for path in paths:
            log(f"[{path}] env alone ...")
            env_s, env_samples = measure_navigation_env(env_configs[path], env_steps, 3)
            report["paths"][path] = {
                "env_s_per_step": env_s,
                "env_samples_s": env_samples,
                "bounds": [],
                "training": [],
            }
        if train:
            trainer = _NavigationTrainer(settings, env_configs, min_time_s, log)
            trainer.run(report, rounds, iterations, warmup, learner_threads, env_runner_nice)
        else:
            for r in range(rounds):
                for path in paths:
                    log(f"[{path}] round {r + 1}/{rounds}: bound ...")
                    report["paths"][path]["bounds"].append(
                        measure_navigation_bound(path, **dict(overrides, repeats=1))
                    )
    for entry in report["paths"].values():
        _summarise_navigation(entry)
    return report


class _NavigationTrainer:
    """One DVEIMPALA per path on a local Ray head, trained in rounds next to the bound."""

    def __init__(self, settings, env_configs, min_time_s: float, log):
        self.settings, self.env_configs = settings, env_configs
        self.min_time_s, self.log = min_time_s, log
        self.algos: dict[str, Any] = {}
        self.lifetime = dict.fromkeys(settings, 0)

    def run(self, report, rounds, iterations, warmup, learner_threads, env_runner_nice) -> None:
        import torch

        import dve_rllib

        default_threads = torch.get_num_threads()
        learner_threads = list(learner_threads) or [None]
        env_runner_nice = list(env_runner_nice) or [None]
        trials = [(t, n) for t in learner_threads for n in env_runner_nice]
        with local_ray(num_cpus=2 * len(self.settings)):
            try:
                dve_rllib.register()
                for path in self.settings:
                    self._build(path, warmup)
                for r in range(rounds):
                    for path in self.settings:
                        entry = report["paths"][path]
                        self.log(f"[{path}] round {r + 1}/{rounds}: bound ...")
                        entry["bounds"].append(
                            measure_navigation_bound(path, **_overrides_of(self.settings[path]))
                        )
                        for threads, nice in trials:
                            run = self._train(path, iterations, threads, nice, default_threads)
                            self.log(
                                f"[{path}] round {r + 1}/{rounds}: training "
                                f"{run['env_steps_per_s']:.1f} env steps/s ({run['label']})"
                            )
                            first = (threads, nice) == trials[0]
                            name = "training" if first else f"training_{run['label']}"
                            entry.setdefault(name, []).append(run)
            finally:
                for algo in self.algos.values():
                    algo.stop()

    def _build(self, path: str, warmup: int) -> None:
        self.log(f"[{path}] building DVEIMPALA ...")
        self.algos[path] = navigation_training_config(
            self.settings[path], self.env_configs[path], self.min_time_s
        ).build_algo()
        for i in range(warmup):
            rate, _ = self._train_once(path)
            self.log(f"[{path}] warm-up iteration {i + 1}/{warmup}: {rate:.1f} env steps/s")

    def _train_once(self, path: str) -> tuple[float, dict]:
        start = time.perf_counter()
        result = self.algos[path].train()
        elapsed = time.perf_counter() - start
        lifetime = self.lifetime[path]
        now = result["env_runners"].get("num_env_steps_sampled_lifetime") or lifetime
        self.lifetime[path] = now
        return (now - lifetime) / elapsed, result

    def _train(self, path, iterations, threads, nice, default_threads) -> dict[str, Any]:
        """``iterations`` iterations with the learner's ``threads`` and the runner's ``nice``."""
        import torch

        # The local learner runs in this process: its torch threads are ours.
        torch.set_num_threads(threads or default_threads)
        if nice is not None:
            _renice_env_runners(self.algos[path], nice)
        rates, phases = [], []
        for i in range(iterations):
            rate, result = self._train_once(path)
            if i > 0 or iterations == 1:
                rates.append(rate)
                phases.append(
                    {
                        **inner_phases(result, self.settings[path]["steps"]),
                        # The env runner's health: a stall shows here.
                        **{
                            f"env_runner_group_{k}": v
                            for k, v in (result.get("env_runner_group") or {}).items()
                            if isinstance(v, (int, float))
                        },
                    }
                )
        torch.set_num_threads(default_threads)
        label = f"threads_{threads or default_threads}" + ("" if nice is None else f"_nice_{nice}")
        return {
            "env_steps_per_s": statistics.median(rates),
            "label": label,
            "iterations": rates,
            "phases": phases,
        }


def _renice_env_runners(algo, nice: int) -> None:
    """Every thread of the algorithm's remote env runners to ``nice`` (Ray starts them at 15)."""

    def pid(_runner) -> int:
        return os.getpid()

    for runner_pid in algo.env_runner_group.foreach_env_runner(pid, local_env_runner=False):
        for task in Path(f"/proc/{runner_pid}/task").iterdir():
            try:
                os.setpriority(os.PRIO_PROCESS, int(task.name), nice)
            except ProcessLookupError:  # a thread that ended meanwhile
                pass


def _overrides_of(setting: dict[str, Any]) -> dict[str, Any]:
    keys = ("envs", "steps", "train_batch", "threads")
    return {**{k: setting[k] for k in keys}, "repeats": 1, "model_config": setting["model_config"]}


def _summarise_navigation(entry: dict[str, Any]) -> None:
    """Medians over the rounds: the bounds, and the training's fractions of them."""
    bounds = entry["bounds"]
    rollout = statistics.median(b["rollout_per_env_step_s"] for b in bounds)
    learner = statistics.median(b["learner_per_env_step_s"] for b in bounds)
    model = 1.0 / (rollout + learner)
    env = 1.0 / entry["env_s_per_step"]
    entry.update(
        setting={k: v for k, v in bounds[0]["setting"].items()},
        rollout_ms_per_step=1e3 * rollout,
        learner_ms_per_step=1e3 * learner,
        env_ms_per_step=1e3 * entry["env_s_per_step"],
        model_bound=model,
        model_bound_per_round=[b["bound_env_steps_per_s"] for b in bounds],
        env_alone=env,
        bound=1.0 / (rollout + learner + entry["env_s_per_step"]),
        min_env_model=min(env, model),
    )
    if entry["training"]:
        _summarise_training(entry)


def _summarise_training(entry: dict[str, Any]) -> None:
    runs, bounds, env_s = entry["training"], entry["bounds"], entry["env_s_per_step"]
    training = statistics.median(t["env_steps_per_s"] for t in runs)
    entry["training_env_steps_per_s"] = training
    entry["fraction_of_bound"] = training / entry["bound"]
    entry["fraction_of_min_env_model"] = training / entry["min_env_model"]
    # Same-round fraction: each round's training over that round's bound.
    entry["fraction_per_round"] = [
        t["env_steps_per_s"] * (b["rollout_per_env_step_s"] + b["learner_per_env_step_s"] + env_s)
        for t, b in zip(runs, bounds, strict=True)
    ]
    for key in [k for k in entry if k.startswith("training_") and isinstance(entry[k], list)]:
        alt = entry[key]
        entry[f"{key}_env_steps_per_s"] = statistics.median(t["env_steps_per_s"] for t in alt)
        ratios = [
            a["env_steps_per_s"] / t["env_steps_per_s"]
            for a, t in zip(alt, runs, strict=True)
            if t["env_steps_per_s"] > 0
        ]
        entry[f"{key}_ratio_same_round"] = statistics.median(ratios) if ratios else math.nan
    entry["training_phases_median_s"] = median_per_key([p for t in runs for p in t["phases"]])


# --- CLI ----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--paths",
        nargs="+",
        choices=list(NAVIGATION_PATHS),
        default=list(NAVIGATION_PATHS),
        metavar="PATH",
        help=f"the paths to measure ({', '.join(NAVIGATION_PATHS)}; default both)",
    )
    parser.add_argument(
        "--model-config",
        type=json_object,
        default={},
        metavar="JSON",
        help="merged into the path's model_config",
    )
    parser.add_argument("--threads", type=positive_int, default=2, help="torch.set_num_threads")
    parser.add_argument("--envs", type=positive_int, default=None, help="default: the path's (4)")
    parser.add_argument("--steps", type=positive_int, default=None, help="default: the path's")
    parser.add_argument(
        "--train-batch", type=positive_int, default=None, help="default: the path's"
    )
    parser.add_argument("--no-training", action="store_true", help="the bounds and the env only")
    parser.add_argument("--rounds", type=positive_int, default=3)
    parser.add_argument("--iterations", type=positive_int, default=3, help="training per round")
    parser.add_argument("--warmup", type=positive_int, default=2, help="training iterations")
    parser.add_argument("--env-steps", type=positive_int, default=500, help="per env-alone repeat")
    parser.add_argument(
        "--min-time-s", type=float, default=4.0, help="DVEIMPALA's min_time_s_per_iteration"
    )
    parser.add_argument(
        "--learner-threads",
        type=positive_int,
        nargs="+",
        metavar="N",
        help="torch threads of the local learner (this process), each trained in every round; "
        "the first gives the table's training column",
    )
    parser.add_argument(
        "--env-runner-nice",
        type=int,
        nargs="+",
        metavar="N",
        help="niceness of the env runner's threads (Ray starts workers at 15), each trained in "
        "every round (after --learner-threads' values); lowering it needs root",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = dict(
        envs=args.envs,
        steps=args.steps,
        train_batch=args.train_batch,
        threads=args.threads,
        model_config=args.model_config,
    )
    try:
        for path in args.paths:
            navigation_setting(path, **dict(overrides, model_config=dict(args.model_config)))
    except SettingError as exc:
        parser.error(f"argument {exc.flag}: {exc.message}")
    report = run_navigation(
        args.paths,
        train=not args.no_training,
        rounds=args.rounds,
        iterations=args.iterations,
        warmup=args.warmup,
        env_steps=args.env_steps,
        min_time_s=args.min_time_s,
        learner_threads=args.learner_threads or [None],
        env_runner_nice=args.env_runner_nice or [None],
        log=lambda message: print(message, flush=True),
        **overrides,
    )
    write_report(args.out, report, format_navigation_summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The plain-torch upper bound on PPO's training throughput for the ProcGen module.

One PPO iteration of E envs x T steps is timed phase by phase on
``ProcGenRLModule`` with ProcGen's spaces, without Ray or RLlib's training
stack; benchmarks/README.md ("Throughput against its bound") says what each
phase and each trial times.

    python benchmarks/roofline.py                              # scalar critic, float32
    python benchmarks/roofline.py --dtype bfloat16 --out benchmarks/out/roofline_bf16.json
    python benchmarks/roofline.py --model-config '{"dve_value_head": "dve", "dve_num_heads": 3}'

In-process: ``from benchmarks.roofline import measure_bound`` (repository root on sys.path).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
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
    error_text,
    json_object,
    jsonable,
    positive_int,
)
from benchmarks.reporting import (  # noqa: E402
    format_roofline_table,
    write_report,
)

OBS_SHAPE = (64, 64, 3)
NUM_ACTIONS = 15
DEFAULT_VALUE_CHUNK_FRAMES = (64, 128, 256, 512, 1024)
DEFAULT_OUT = REPO / "benchmarks" / "out" / "roofline.json"

# PPO loss constants (RLlib's PPO defaults; lr and eps as the project's PPO2 setting).
CLIP_PARAM = 0.2
VF_CLIP_PARAM = 10.0
VF_LOSS_COEFF = 0.5
ENTROPY_COEFF = 0.01
LR = 5e-4
ADAM_EPS = 1e-5

PHASES = ("rollout_inference_s", "rollout_inference_with_values_s", "learner_s")


def check_setting(
    model_config: dict[str, Any] | None,
    *,
    dtype: str,
    threads: int,
    envs: int,
    steps: int,
    epochs: int,
    minibatches: int,
    seq_len: int,
    repeats: int,
    value_chunk_frames: Sequence[int],
) -> dict[str, Any]:
    """Raises SettingError on a bad setting; returns the resolved model_config."""
    from dve_rllib.models.encoders import COMPUTE_DTYPES

    check_positive_ints(
        {
            "--threads": threads,
            "--envs": envs,
            "--steps": steps,
            "--epochs": epochs,
            "--minibatches": minibatches,
            "--seq-len": seq_len,
            "--repeats": repeats,
        }
    )
    for value in value_chunk_frames:
        check_positive_ints({"--value-chunks": value})
    if dtype not in tuple(COMPUTE_DTYPES):
        raise SettingError("--dtype", f"{dtype!r}; allowed: {list(COMPUTE_DTYPES)}")
    frames = envs * steps
    if frames % (minibatches * seq_len):
        raise SettingError(
            "--minibatches",
            f"F = envs x steps = {envs} x {steps} = {frames} frames is not divisible by "
            f"minibatches x seq_len = {minibatches} x {seq_len} = {minibatches * seq_len}",
        )
    if model_config is not None and not isinstance(model_config, dict):
        raise SettingError("--model-config", f"{model_config!r} is not a JSON object")
    try:
        module = _build_module(model_config, dtype, seq_len)
    except (ValueError, TypeError, KeyError) as exc:
        raise SettingError("--model-config", f"{json.dumps(model_config)}: {exc}") from exc
    return dict(module.model_config)


def _build_module(model_config: dict[str, Any] | None, dtype: str, seq_len: int):
    import gymnasium as gym
    import numpy as np

    from dve_rllib.procgen.module import ProcGenRLModule

    cfg = {**(model_config or {}), "cnn_compute_dtype": dtype, "max_seq_len": seq_len}
    return ProcGenRLModule(
        observation_space=gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8),
        action_space=gym.spaces.Discrete(NUM_ACTIONS),
        model_config=cfg,
        inference_only=False,
    )


def measure_bound(
    model_config: dict[str, Any] | None = None,
    *,
    dtype: str = "float32",
    threads: int = 2,
    envs: int = 32,
    steps: int = 64,
    epochs: int = 1,
    minibatches: int = 4,
    seq_len: int = 32,
    repeats: int = 3,
    value_chunk_frames: Sequence[int] = DEFAULT_VALUE_CHUNK_FRAMES,
    channels_last: bool = False,
    compile_learner: bool = False,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Times one PPO iteration's phases in plain torch; returns the report dict.

    ``model_config`` is merged into the module's defaults; ``dtype`` sets its
    ``cnn_compute_dtype`` (overriding any in ``model_config``) and ``seq_len``
    its ``max_seq_len``. The whole batch F = ``envs * steps`` is always among
    the value-pass chunk sizes; sizes below ``seq_len`` or above F are skipped.
    Raises :class:`SettingError` (a ValueError) on a bad setting. Torch's
    thread count and global RNG state are restored on return.
    """
    import torch

    value_chunk_frames = tuple(value_chunk_frames)
    log = log or (lambda message: None)
    previous_threads = torch.get_num_threads()
    # fork_rng: module initialisation and the random data leave the caller's RNG alone.
    with torch.random.fork_rng(devices=[]):
        setting = {
            "dtype": dtype,
            "threads": threads,
            "envs": envs,
            "steps": steps,
            "epochs": epochs,
            "minibatches": minibatches,
            "seq_len": seq_len,
            "repeats": repeats,
            "value_chunk_frames": value_chunk_frames,
        }
        resolved = check_setting(model_config, **setting)
        torch.manual_seed(seed)
        torch.set_num_threads(threads)
        try:
            return _measure(
                model_config,
                resolved,
                setting,
                channels_last=channels_last,
                compile_learner=compile_learner,
                log=log,
            )
        finally:
            torch.set_num_threads(previous_threads)


# --- the phases ---------------------------------------------------------------------


class PPOIteration:
    """One PPO iteration on a module: its random data, and its rollout, value pass and learner.

    Rollout frames come as env runners produce them (a fresh contiguous [E, 1, ...]
    per step); the learner's batch is [F / seq_len, seq_len] sequences.
    """

    def __init__(self, module, *, envs, steps, epochs, minibatches, seq_len, value_chunk_frames):
        import torch
        from ray.rllib.core.columns import Columns

        self.module = module
        self.envs, self.steps, self.epochs = envs, steps, epochs
        self.minibatches, self.seq_len = minibatches, seq_len
        self.frames = envs * steps
        self.rows = self.frames // seq_len
        self.mb_rows = self.rows // minibatches
        self.initial = {k: torch.as_tensor(v) for k, v in module.get_initial_state().items()}
        self.step_obs = [
            torch.randint(0, 256, (envs, 1, *OBS_SHAPE), dtype=torch.uint8) for _ in range(steps)
        ]
        rows = self.rows
        self.train_obs = torch.randint(0, 256, (rows, seq_len, *OBS_SHAPE), dtype=torch.uint8)
        self.train_data = {
            Columns.ACTIONS: torch.randint(0, NUM_ACTIONS, (rows, seq_len)),
            Columns.ACTION_LOGP: math.log(1 / NUM_ACTIONS) + 0.1 * torch.randn(rows, seq_len),
            Columns.ADVANTAGES: torch.randn(rows, seq_len),
            Columns.VALUE_TARGETS: torch.randn(rows, seq_len),
        }
        self.train_state = self.state_for(rows)
        self.chunk_sizes, self.skipped_chunks = [], []
        for c in (*value_chunk_frames, self.frames):
            effective = (c // seq_len) * seq_len
            if c < seq_len or c > self.frames:
                self.skipped_chunks.append(c)
            elif effective not in self.chunk_sizes:
                self.chunk_sizes.append(effective)
        self.chunk_sizes.sort()
        self.optimizer = torch.optim.Adam(module.parameters(), lr=LR, eps=ADAM_EPS)

    def state_for(self, batch_rows: int) -> dict[str, Any]:
        return {k: v.expand(batch_rows, *v.shape).contiguous() for k, v in self.initial.items()}

    def batch(self, obs, state, time_steps) -> dict[str, Any]:
        """Obs [B, T, ...]: the module's layout (no time axis without an LSTM)."""
        import torch
        from ray.rllib.core.columns import Columns

        if not state:
            return {Columns.OBS: obs.reshape(-1, *obs.shape[2:])}
        return {
            Columns.OBS: obs,
            Columns.STATE_IN: state,
            Columns.SEQ_LENS: torch.full((obs.shape[0],), time_steps, dtype=torch.int32),
        }

    def rollout(self, with_values: bool, num_steps: int | None = None) -> None:
        """T steps of the env runners' inference (eval, no_grad) and an action sample each."""
        import torch
        from ray.rllib.core.columns import Columns

        module = self.module
        module.eval()
        state = self.state_for(self.envs)
        with torch.no_grad():
            for obs in self.step_obs[: num_steps or self.steps]:
                batch = self.batch(obs, state, 1)
                if with_values:
                    out = module._forward_train(batch)
                    module.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])
                else:
                    out = module.forward_exploration(batch)
                logits = out[Columns.ACTION_DIST_INPUTS].reshape(self.envs, -1)
                torch.multinomial(torch.softmax(logits, dim=-1), 1)
                state = out.get(Columns.STATE_OUT, state)

    def value_pass(self, chunk_frames: int, max_chunks: int | None = None) -> None:
        """``compute_values`` over the train batch in row chunks of ``chunk_frames``."""
        self.module.train()  # compute_values switches to eval itself, as under RLlib's learner
        chunk_rows = chunk_frames // self.seq_len
        starts = list(range(0, self.rows, chunk_rows))[:max_chunks]
        for start in starts:
            stop = start + chunk_rows
            state = {k: v[start:stop] for k, v in self.train_state.items()}
            self.module.compute_values(self.batch(self.train_obs[start:stop], state, self.seq_len))

    def loss(self, batch: dict[str, Any]):
        """PPO's loss: clipped surrogate, clipped value MSE, entropy (no L_CC)."""
        import torch
        from ray.rllib.core.columns import Columns

        fwd = self.module._forward_train(batch)
        logits = fwd[Columns.ACTION_DIST_INPUTS]
        logp_all = torch.log_softmax(logits, dim=-1)
        actions = batch[Columns.ACTIONS].reshape(logits.shape[:-1])
        logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        ratio = torch.exp(logp - batch[Columns.ACTION_LOGP].reshape(logp.shape))
        adv = batch[Columns.ADVANTAGES].reshape(logp.shape)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - CLIP_PARAM, 1 + CLIP_PARAM) * adv)
        values = self.module.compute_values(batch, embeddings=fwd[Columns.EMBEDDINGS])
        targets = batch[Columns.VALUE_TARGETS].reshape(values.shape)
        vf_loss = (values - targets).square().clamp(max=VF_CLIP_PARAM)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return (-surrogate + VF_LOSS_COEFF * vf_loss - ENTROPY_COEFF * entropy).mean()

    def _minibatch(self, idx) -> dict[str, Any]:
        state = {k: v[idx] for k, v in self.train_state.items()}
        batch = self.batch(self.train_obs[idx], state, self.seq_len)
        batch.update({k: v[idx] for k, v in self.train_data.items()})
        return batch

    def learn(self, loss_fn, max_steps: int | None = None) -> None:
        """``epochs`` x ``minibatches`` steps of ``loss_fn``, backward and Adam."""
        import torch

        self.module.train()
        done = 0
        for _ in range(self.epochs):
            perm = torch.randperm(self.rows)
            for k in range(self.minibatches):
                if max_steps is not None and done >= max_steps:
                    return
                loss = loss_fn(self._minibatch(perm[k * self.mb_rows : (k + 1) * self.mb_rows]))
                loss.backward()
                self.optimizer.step()
                self.optimizer.zero_grad(set_to_none=True)
                done += 1

    def warm_up(self) -> None:
        """One call per distinct tensor shape."""
        self.rollout(False, num_steps=2)
        self.rollout(True, num_steps=2)
        for c in self.chunk_sizes:
            self.value_pass(c, max_chunks=1)
        self.learn(self.loss, max_steps=1)


def _measure(model_config, resolved, setting, *, channels_last, compile_learner, log):
    module = _build_module(model_config, setting["dtype"], setting["seq_len"])
    memory_format = {"default": _probe_memory_format(module)}
    if channels_last:
        _make_channels_last(module)
        memory_format["channels_last_trial"] = _probe_memory_format(module)
    shape_keys = ("envs", "steps", "epochs", "minibatches", "seq_len", "value_chunk_frames")
    work = PPOIteration(module, **{k: setting[k] for k in shape_keys})
    log("warm-up ...")
    work.warm_up()
    compiled_fn, compile_info = _compile_trial(work, log) if compile_learner else (None, None)
    samples, chunk_samples, compiled_samples, contention = _time_phases(
        work, setting["repeats"], compiled_fn, compile_info, log
    )
    phases = {k: statistics.median(v) for k, v in samples.items()}
    chunked = {str(c): statistics.median(v) for c, v in chunk_samples.items()}
    phases["value_pass_s"] = chunked[str(work.frames)]
    best_chunk = min(work.chunk_sizes, key=lambda c: chunked[str(c)])
    bounds = _bounds(work.frames, phases, chunked[str(best_chunk)])
    if compile_info is not None and compiled_samples and compile_info["error"] is None:
        _summarise_compile(compile_info, compiled_samples, phases, work.frames)
    return {
        "setting": {
            **_setting_report(setting, module, model_config, resolved),
            "channels_last": bool(channels_last),
            "compile_learner": bool(compile_learner),
            "num_parameters": sum(p.numel() for p in module.parameters()),
        },
        "phases_median_s": phases,
        "phase_samples_s": {
            **samples,
            "value_pass_chunked_s": {str(c): v for c, v in chunk_samples.items()},
        },
        "value_pass_chunked_s": chunked,
        "value_pass_best_chunk_frames": best_chunk,
        "value_chunks_skipped": work.skipped_chunks,
        **bounds,
        "compile": compile_info,
        "cnn_memory_format": memory_format,
        "contention": contention,
    }


def _compile_trial(work: PPOIteration, log) -> tuple[Callable | None, dict[str, Any]]:
    """torch.compile of the learner's forward + loss; its first step is the compilation."""
    import torch

    info = {"ok": False, "error": None, "compile_s": None, "learner_s": None}
    try:
        compiled_fn = torch.compile(work.loss)
        start = time.perf_counter()
        work.learn(compiled_fn, max_steps=1)
        info["compile_s"] = time.perf_counter() - start
    except Exception as exc:  # noqa: BLE001 - recorded, the eager numbers stand
        info["error"] = error_text(exc)
        log(f"torch.compile failed: {info['error'][:200]}")
        return None, info
    log(f"compiled the learner step in {info['compile_s']:.1f} s")
    return compiled_fn, info


def _time_phases(work: PPOIteration, repeats: int, compiled_fn, compile_info, log):
    """``repeats`` timed rounds of every phase; returns the samples and the contention."""
    samples: dict[str, list[float]] = {k: [] for k in PHASES}
    chunk_samples: dict[int, list[float]] = {c: [] for c in work.chunk_sizes}
    compiled_samples: list[float] = []
    watch = Stopwatch()
    for r in range(repeats):
        samples["rollout_inference_s"].append(watch.timed(work.rollout, False))
        samples["rollout_inference_with_values_s"].append(watch.timed(work.rollout, True))
        for c in work.chunk_sizes:
            chunk_samples[c].append(watch.timed(work.value_pass, c))
        samples["learner_s"].append(watch.timed(work.learn, work.loss))
        if compiled_fn is not None:
            try:
                compiled_samples.append(watch.timed(work.learn, compiled_fn))
            except Exception as exc:  # noqa: BLE001
                compile_info["error"] = error_text(exc)
                compiled_fn = None
        log(
            f"repeat {r + 1}/{repeats}: "
            + ", ".join(f"{k} {v[-1]:.3f}" for k, v in samples.items())
            + f", value_pass_s {chunk_samples[work.frames][-1]:.3f}"
        )
    return samples, chunk_samples, compiled_samples, watch.contention()


def _bounds(frames: int, phases: dict[str, float], best_chunk_s: float) -> dict[str, float]:
    rollout, learner = phases["rollout_inference_s"], phases["learner_s"]
    return {
        "bound_with_rollout_values": frames / (phases["rollout_inference_with_values_s"] + learner),
        "bound_with_value_pass": frames / (rollout + phases["value_pass_s"] + learner),
        "bound_with_best_chunked_value_pass": frames / (rollout + best_chunk_s + learner),
    }


def _summarise_compile(info, compiled_samples, phases, frames) -> None:
    info["ok"] = True
    info["learner_s"] = statistics.median(compiled_samples)
    info["learner_samples_s"] = compiled_samples
    info["speedup_vs_eager"] = phases["learner_s"] / info["learner_s"]
    info["bound_with_rollout_values"] = frames / (
        phases["rollout_inference_with_values_s"] + info["learner_s"]
    )
    info["bound_with_value_pass"] = frames / (
        phases["rollout_inference_s"] + phases["value_pass_s"] + info["learner_s"]
    )


def _setting_report(setting, module, model_config, resolved) -> dict[str, Any]:
    encoder = getattr(module, "_encoder", None)
    frames = setting["envs"] * setting["steps"]
    return {
        "envs": setting["envs"],
        "steps": setting["steps"],
        "frames": frames,
        "epochs": setting["epochs"],
        "minibatches": setting["minibatches"],
        "minibatch_frames": frames // setting["minibatches"],
        "seq_len": setting["seq_len"],
        "repeats": setting["repeats"],
        "warmup": "one call per distinct shape",
        "threads": setting["threads"],
        "dtype": setting["dtype"],
        "cnn_compute_dtype_resolved": _resolved_dtype(getattr(encoder, "compute_dtype", None)),
        "model_config_arg": model_config or {},
        "model_config": jsonable(resolved),
        "observation": {"shape": list(OBS_SHAPE), "dtype": "uint8"},
        "num_actions": NUM_ACTIONS,
        "data": "random uint8 frames, random actions/advantages/targets (no env stepped)",
    }


def _resolved_dtype(requested: str | None) -> str | None:
    """The CNN's effective compute dtype on CPU ("auto" resolved where the module knows how)."""
    if requested is None:
        return None
    try:
        from dve_rllib.models.precision import resolve_compute_dtype
    except ImportError:
        return requested
    return resolve_compute_dtype(requested, "cpu")


def _make_channels_last(module) -> None:
    """The trial: channels_last conv weights and input (a forward pre-hook, this process only)."""
    import torch

    stacks = getattr(getattr(module, "_encoder", None), "stacks", None)
    if stacks is None:
        raise SettingError("--channels-last", "needs the IMPALA CNN encoder (frames)")
    stacks.to(memory_format=torch.channels_last)
    stacks.register_forward_pre_hook(
        lambda _, args: (args[0].contiguous(memory_format=torch.channels_last), *args[1:])
    )


def _probe_memory_format(module) -> dict[str, Any] | None:
    """Memory formats at the CNN's conv stacks (input, output, first weight), one tiny forward."""
    import torch
    from ray.rllib.core.columns import Columns

    stacks = getattr(getattr(module, "_encoder", None), "stacks", None)
    if stacks is None:
        return None
    seen: dict[str, Any] = {}

    def fmt(t: torch.Tensor) -> str:
        if t.is_contiguous():
            return "contiguous (NCHW)"
        if t.is_contiguous(memory_format=torch.channels_last):
            return "channels_last"
        return "strided"

    def hook(mod, args, output):
        # args as forward saw them, i.e. after any forward pre-hook (the trial's).
        seen["conv_input"] = fmt(args[0])
        seen["conv_output"] = fmt(output)

    handle = stacks.register_forward_hook(hook)
    try:
        obs = torch.zeros((2, 1, *OBS_SHAPE), dtype=torch.uint8)
        state = {
            k: torch.as_tensor(v).expand(2, *v.shape).contiguous()
            for k, v in module.get_initial_state().items()
        }
        batch = (
            {Columns.OBS: obs, Columns.STATE_IN: state}
            if state
            else {Columns.OBS: obs.reshape(2, *OBS_SHAPE)}
        )
        with torch.no_grad():
            module.forward_exploration(batch)
    finally:
        handle.remove()
    first_conv = next(m for m in stacks.modules() if isinstance(m, torch.nn.Conv2d))
    seen["conv_weight"] = fmt(first_conv.weight)
    return seen


# --- CLI ----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--model-config",
        type=json_object,
        default={},
        metavar="JSON",
        help="merged into the module's model_config defaults",
    )
    parser.add_argument(
        "--dtype",
        default="float32",
        help="the CNN's compute dtype (model_config['cnn_compute_dtype']): float32, bfloat16 "
        "(or any other value the module's COMPUTE_DTYPES allows, e.g. auto)",
    )
    parser.add_argument("--threads", type=positive_int, default=2, help="torch.set_num_threads")
    parser.add_argument("--envs", type=positive_int, default=32)
    parser.add_argument("--steps", type=positive_int, default=64)
    parser.add_argument("--epochs", type=positive_int, default=1)
    parser.add_argument("--minibatches", type=positive_int, default=4)
    parser.add_argument("--seq-len", type=positive_int, default=32)
    parser.add_argument("--repeats", type=positive_int, default=3)
    parser.add_argument(
        "--value-chunks",
        type=positive_int,
        nargs="+",
        default=list(DEFAULT_VALUE_CHUNK_FRAMES),
        metavar="FRAMES",
        help="value-pass chunk sizes in frames (the whole batch F is added)",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--channels-last", action="store_true", help="trial: channels_last CNN")
    parser.add_argument("--compile", action="store_true", help="trial: torch.compile the learner")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setting = dict(
        dtype=args.dtype,
        threads=args.threads,
        envs=args.envs,
        steps=args.steps,
        epochs=args.epochs,
        minibatches=args.minibatches,
        seq_len=args.seq_len,
        repeats=args.repeats,
        value_chunk_frames=tuple(args.value_chunks),
    )
    try:
        check_setting(args.model_config, **setting)
    except SettingError as exc:
        parser.error(f"argument {exc.flag}: {exc.message}")

    result = measure_bound(
        args.model_config,
        **setting,
        channels_last=args.channels_last,
        compile_learner=args.compile,
        log=lambda message: print(message, flush=True),
    )
    write_report(args.out, result, format_roofline_table)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Plain-torch upper bound on PPO training throughput for this project's RLModule.

No Ray, no RLlib training stack: :class:`dve_rllib.models.actor_critic.ActorCriticRLModule`
is built directly on ProcGen's spaces (64x64x3 uint8 frames, 15 actions) and
one PPO iteration of E envs x T steps (F = E * T frames) is timed phase by
phase, in one process and one thread pool:

1. rollout inference: T sequential steps of ``module.forward_exploration`` (the
   env runners' call: eval mode, no_grad) on E single frames, [E, 1, 64, 64, 3],
   the LSTM state carried, plus a categorical action sample per step
   (``rollout_inference_s``); and the same with V(s_t) computed at every step
   (``_forward_train`` under no_grad + ``compute_values(batch, embeddings=...)``,
   ``rollout_inference_with_values_s``);
2. one value pass: ``compute_values(batch)`` (no embeddings: the whole network,
   no_grad inside) over [F / seq_len, seq_len] sequences (``value_pass_s``), and
   the same frames in row chunks of c frames (c // seq_len sequences each) for
   each chunk size (``value_pass_chunked_s``);
3. learner: ``epochs`` x ``minibatches`` steps on [F / minibatches / seq_len, seq_len]
   sequences (a random permutation of the rows each epoch): ``_forward_train``,
   a PPO loss (clipped surrogate with minibatch-normalised advantages, value
   MSE clipped at 10 from ``compute_values(batch, embeddings=...)``, entropy;
   coefficients 0.5 and 0.01), backward, Adam (lr 5e-4, eps 1e-5), zero_grad
   (``learner_s``). No L_CC term, no gradient clipping.

Bounds, env steps/s: ``bound_with_rollout_values`` = F / (rollout_inference_with_values_s
+ learner_s) and ``bound_with_value_pass`` = F / (rollout_inference_s + value_pass_s
+ learner_s). Env stepping, connectors, GAE arithmetic and inter-process
transfer are not counted: these are upper bounds for the model's compute.

Data: random uint8 frames, random actions, advantages and targets (the cost
is data-independent); no ProcGen env is stepped. Each phase's time is the
median over ``--repeats`` after one warm-up call per distinct tensor shape.

Trials (each a separate variant, flag on = that run measures it):

- ``--channels-last``: the CNN's conv weights converted to torch.channels_last
  and its conv input made channels_last-contiguous (a forward pre-hook on the
  encoder's conv stacks, this process only; encoders.py is untouched). The JSON
  records the memory formats seen at the conv stacks' input and output, with
  and without the flag (``cnn_memory_format``).
- ``--compile``: torch.compile of the learner's forward + loss function; the
  first compiled minibatch step (compilation included) is ``compile.compile_s``,
  the steady state ``compile.learner_s``, next to the eager ``learner_s`` of the
  same run; a failure is recorded as ``compile.error``, not raised.

    python benchmarks/roofline.py                              # scalar critic, float32
    python benchmarks/roofline.py --dtype bfloat16 --out benchmarks/out/roofline_bf16.json
    python benchmarks/roofline.py --model-config '{"dve_value_head": "dve", "dve_num_heads": 3}'

From another script in the same process (``benchmarks/`` is not a package:
with the repository root on ``sys.path`` it imports as a namespace package,
``from benchmarks.roofline import measure_bound``; or load this file by path
with importlib)::

    report = measure_bound({"dve_value_head": "dve"}, dtype="float32", threads=2)

``measure_bound`` restores torch's intra-op thread count and the global RNG
state when it returns.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

OBS_SHAPE = (64, 64, 3)
NUM_ACTIONS = 15
DEFAULT_VALUE_CHUNK_FRAMES = (64, 128, 256, 512, 1024)
DEFAULT_OUT = REPO / "benchmarks" / "out" / "roofline.json"
CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")

# PPO loss constants (RLlib's PPO defaults; lr and eps as the project's PPO2 setting).
CLIP_PARAM = 0.2
VF_CLIP_PARAM = 10.0
VF_LOSS_COEFF = 0.5
ENTROPY_COEFF = 0.01
LR = 5e-4
ADAM_EPS = 1e-5


class SettingError(ValueError):
    """A bad setting; ``flag`` names the command-line flag it comes from."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")
        self.flag = flag
        self.message = message


def _compute_dtypes() -> tuple[str, ...]:
    from dve_rllib.models.encoders import COMPUTE_DTYPES

    return tuple(COMPUTE_DTYPES)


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
    for flag, value in (
        ("--threads", threads),
        ("--envs", envs),
        ("--steps", steps),
        ("--epochs", epochs),
        ("--minibatches", minibatches),
        ("--seq-len", seq_len),
        ("--repeats", repeats),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise SettingError(flag, f"{value!r} is not a positive integer")
    for value in value_chunk_frames:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise SettingError("--value-chunks", f"{value!r} is not a positive integer")
    allowed = _compute_dtypes()
    if dtype not in allowed:
        raise SettingError("--dtype", f"{dtype!r}; allowed: {list(allowed)}")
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

    from dve_rllib.models.actor_critic import ActorCriticRLModule

    cfg = {**(model_config or {}), "cnn_compute_dtype": dtype, "max_seq_len": seq_len}
    return ActorCriticRLModule(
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
                **setting,
                channels_last=channels_last,
                compile_learner=compile_learner,
                log=log,
            )
        finally:
            torch.set_num_threads(previous_threads)


# --- the phases ---------------------------------------------------------------------


def _measure(
    model_config,
    resolved,
    *,
    dtype,
    threads,
    envs,
    steps,
    epochs,
    minibatches,
    seq_len,
    repeats,
    value_chunk_frames,
    channels_last,
    compile_learner,
    log,
) -> dict[str, Any]:
    import torch
    from ray.rllib.core.columns import Columns

    module = _build_module(model_config, dtype, seq_len)
    memory_format = {"default": _probe_memory_format(module)}
    if channels_last:
        _make_channels_last(module)
        memory_format["channels_last_trial"] = _probe_memory_format(module)

    frames = envs * steps
    rows = frames // seq_len
    mb_rows = rows // minibatches
    initial = {k: torch.as_tensor(v) for k, v in module.get_initial_state().items()}

    def state_for(batch_rows: int) -> dict[str, torch.Tensor]:
        return {k: v.expand(batch_rows, *v.shape).contiguous() for k, v in initial.items()}

    def make_batch(obs, state, time_steps) -> dict[str, Any]:
        """Obs [B, T, ...]: the module's layout (no time axis without an LSTM)."""
        if not state:
            return {Columns.OBS: obs.reshape(-1, *obs.shape[2:])}
        return {
            Columns.OBS: obs,
            Columns.STATE_IN: state,
            Columns.SEQ_LENS: torch.full((obs.shape[0],), time_steps, dtype=torch.int32),
        }

    # Rollout frames as env runners produce them: a fresh contiguous [E, 1, ...] per step.
    step_obs = [
        torch.randint(0, 256, (envs, 1, *OBS_SHAPE), dtype=torch.uint8) for _ in range(steps)
    ]
    train_obs = torch.randint(0, 256, (rows, seq_len, *OBS_SHAPE), dtype=torch.uint8)
    train_data = {
        Columns.ACTIONS: torch.randint(0, NUM_ACTIONS, (rows, seq_len)),
        Columns.ACTION_LOGP: math.log(1 / NUM_ACTIONS) + 0.1 * torch.randn(rows, seq_len),
        Columns.ADVANTAGES: torch.randn(rows, seq_len),
        Columns.VALUE_TARGETS: torch.randn(rows, seq_len),
    }
    train_state = state_for(rows)

    # --- 1. rollout inference
    def rollout(with_values: bool, num_steps: int = steps) -> None:
        module.eval()
        state = state_for(envs)
        with torch.no_grad():
            for obs in step_obs[:num_steps]:
                batch = make_batch(obs, state, 1)
                if with_values:
                    out = module._forward_train(batch)
                    module.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])
                else:
                    out = module.forward_exploration(batch)
                logits = out[Columns.ACTION_DIST_INPUTS].reshape(envs, -1)
                torch.multinomial(torch.softmax(logits, dim=-1), 1)
                state = out.get(Columns.STATE_OUT, state)

    # --- 2. value pass
    chunk_sizes, skipped_chunks = [], []
    for c in (*value_chunk_frames, frames):
        effective = (c // seq_len) * seq_len
        if c < seq_len or c > frames:
            skipped_chunks.append(c)
        elif effective not in chunk_sizes:
            chunk_sizes.append(effective)
    chunk_sizes.sort()

    def value_pass(chunk_frames: int, max_chunks: int | None = None) -> None:
        module.train()  # compute_values switches to eval itself, as under RLlib's learner
        chunk_rows = chunk_frames // seq_len
        starts = list(range(0, rows, chunk_rows))[:max_chunks]
        for start in starts:
            stop = start + chunk_rows
            state = {k: v[start:stop] for k, v in train_state.items()}
            module.compute_values(make_batch(train_obs[start:stop], state, seq_len))

    # --- 3. learner
    optimizer = torch.optim.Adam(module.parameters(), lr=LR, eps=ADAM_EPS)

    def loss_fn(batch: dict[str, Any]) -> torch.Tensor:
        fwd = module._forward_train(batch)
        logits = fwd[Columns.ACTION_DIST_INPUTS]
        logp_all = torch.log_softmax(logits, dim=-1)
        actions = batch[Columns.ACTIONS].reshape(logits.shape[:-1])
        logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        ratio = torch.exp(logp - batch[Columns.ACTION_LOGP].reshape(logp.shape))
        adv = batch[Columns.ADVANTAGES].reshape(logp.shape)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - CLIP_PARAM, 1 + CLIP_PARAM) * adv)
        values = module.compute_values(batch, embeddings=fwd[Columns.EMBEDDINGS])
        targets = batch[Columns.VALUE_TARGETS].reshape(values.shape)
        vf_loss = (values - targets).square().clamp(max=VF_CLIP_PARAM)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return (-surrogate + VF_LOSS_COEFF * vf_loss - ENTROPY_COEFF * entropy).mean()

    def minibatch(idx: torch.Tensor) -> dict[str, Any]:
        batch = make_batch(train_obs[idx], {k: v[idx] for k, v in train_state.items()}, seq_len)
        batch.update({k: v[idx] for k, v in train_data.items()})
        return batch

    def learner(fn, max_steps: int | None = None) -> None:
        module.train()
        done = 0
        for _ in range(epochs):
            perm = torch.randperm(rows)
            for k in range(minibatches):
                if max_steps is not None and done >= max_steps:
                    return
                loss = fn(minibatch(perm[k * mb_rows : (k + 1) * mb_rows]))
                loss.backward()
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
                done += 1

    # --- warm-up: one call per distinct shape
    log("warm-up ...")
    rollout(False, num_steps=2)
    rollout(True, num_steps=2)
    for c in chunk_sizes:
        value_pass(c, max_chunks=1)
    learner(loss_fn, max_steps=1)

    compiled_fn, compile_info = None, None
    if compile_learner:
        compile_info = {"ok": False, "error": None, "compile_s": None, "learner_s": None}
        try:
            compiled_fn = torch.compile(loss_fn)
            start = time.perf_counter()
            learner(compiled_fn, max_steps=1)
            compile_info["compile_s"] = time.perf_counter() - start
        except Exception as exc:  # noqa: BLE001 - recorded, the eager numbers stand
            compiled_fn = None
            compile_info["error"] = _error_text(exc)
            log(f"torch.compile failed: {compile_info['error'][:200]}")
        else:
            log(f"compiled the learner step in {compile_info['compile_s']:.1f} s")

    samples: dict[str, list[float]] = {
        "rollout_inference_s": [],
        "rollout_inference_with_values_s": [],
        "learner_s": [],
    }
    chunk_samples: dict[int, list[float]] = {c: [] for c in chunk_sizes}
    compiled_samples: list[float] = []
    load_before = _loadavg()
    _CPU_SAMPLES.clear()
    for r in range(repeats):
        samples["rollout_inference_s"].append(_timed(rollout, False))
        samples["rollout_inference_with_values_s"].append(_timed(rollout, True))
        for c in chunk_sizes:
            chunk_samples[c].append(_timed(value_pass, c))
        samples["learner_s"].append(_timed(learner, loss_fn))
        if compiled_fn is not None:
            try:
                compiled_samples.append(_timed(learner, compiled_fn))
            except Exception as exc:  # noqa: BLE001
                compile_info["error"] = _error_text(exc)
                compiled_fn = None
        log(
            f"repeat {r + 1}/{repeats}: "
            + ", ".join(f"{k} {v[-1]:.3f}" for k, v in samples.items())
            + f", value_pass_s {chunk_samples[frames][-1]:.3f}"
        )

    wall_total = sum(w for w, _ in _CPU_SAMPLES)
    cpu_total = sum(c for _, c in _CPU_SAMPLES)
    contention = {
        # Process CPU time / wall time over the timed phases: near `threads` on an
        # idle machine, lower when other processes took the cores.
        "cpu_per_wall": cpu_total / wall_total if wall_total > 0 else None,
        "loadavg_1min_before": load_before,
        "loadavg_1min_after": _loadavg(),
    }
    phases = {k: statistics.median(v) for k, v in samples.items()}
    chunked = {str(c): statistics.median(v) for c, v in chunk_samples.items()}
    phases["value_pass_s"] = chunked[str(frames)]
    best_chunk = min(chunk_sizes, key=lambda c: chunked[str(c)])

    def bound(*parts: float) -> float:
        return frames / sum(parts)

    bounds = {
        "bound_with_rollout_values": bound(
            phases["rollout_inference_with_values_s"], phases["learner_s"]
        ),
        "bound_with_value_pass": bound(
            phases["rollout_inference_s"], phases["value_pass_s"], phases["learner_s"]
        ),
        "bound_with_best_chunked_value_pass": bound(
            phases["rollout_inference_s"], chunked[str(best_chunk)], phases["learner_s"]
        ),
    }
    if compile_info is not None and compiled_samples and compile_info["error"] is None:
        compile_info["ok"] = True
        compile_info["learner_s"] = statistics.median(compiled_samples)
        compile_info["learner_samples_s"] = compiled_samples
        compile_info["speedup_vs_eager"] = phases["learner_s"] / compile_info["learner_s"]
        compile_info["bound_with_rollout_values"] = bound(
            phases["rollout_inference_with_values_s"], compile_info["learner_s"]
        )
        compile_info["bound_with_value_pass"] = bound(
            phases["rollout_inference_s"], phases["value_pass_s"], compile_info["learner_s"]
        )

    encoder = getattr(module, "_encoder", None)
    return {
        "setting": {
            "envs": envs,
            "steps": steps,
            "frames": frames,
            "epochs": epochs,
            "minibatches": minibatches,
            "minibatch_frames": frames // minibatches,
            "seq_len": seq_len,
            "repeats": repeats,
            "warmup": "one call per distinct shape",
            "threads": threads,
            "dtype": dtype,
            "cnn_compute_dtype_resolved": _resolved_dtype(getattr(encoder, "compute_dtype", None)),
            "model_config_arg": model_config or {},
            "model_config": _jsonable(resolved),
            "observation": {"shape": list(OBS_SHAPE), "dtype": "uint8"},
            "num_actions": NUM_ACTIONS,
            "data": "random uint8 frames, random actions/advantages/targets (no env stepped)",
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
        "value_chunks_skipped": skipped_chunks,
        **bounds,
        "compile": compile_info,
        "cnn_memory_format": memory_format,
        "contention": contention,
    }


_CPU_SAMPLES: list[tuple[float, float]] = []  # (wall, process cpu) of the last _timed calls


def _timed(fn, *args) -> float:
    cpu, start = time.process_time(), time.perf_counter()
    fn(*args)
    wall = time.perf_counter() - start
    _CPU_SAMPLES.append((wall, time.process_time() - cpu))
    return wall


def _resolved_dtype(requested: str | None) -> str | None:
    """The CNN's effective compute dtype on CPU ("auto" resolved where the module knows how)."""
    if requested is None:
        return None
    try:
        from dve_rllib.models.precision import resolve_compute_dtype
    except ImportError:
        return requested
    return resolve_compute_dtype(requested, "cpu")


def _loadavg() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:4000]


def _make_channels_last(module) -> None:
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


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


# --- navigation (DVEIMPALA on NavigationEnv) ------------------------------------------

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


def navigation_setting(path: str, **overrides: Any) -> dict[str, Any]:
    """The path's setting with overrides (None = keep); raises SettingError on a bad one."""
    if path not in NAVIGATION_PATHS:
        raise SettingError("--navigation", f"{path!r}; allowed: {list(NAVIGATION_PATHS)}")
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
    for key, flag in flags.items():
        value = setting[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise SettingError(flag, f"{value!r} is not a positive integer")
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
    setting["model_config_resolved"] = _jsonable(dict(module.model_config))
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
    from dve_rllib.models.actor_critic import ActorCriticRLModule

    obs_space, action_space = _navigation_spaces(setting["visual"])
    return ActorCriticRLModule(
        observation_space=obs_space,
        action_space=action_space,
        model_config=dict(setting["model_config"]),
        inference_only=inference_only,
    )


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
    its setting. Phases, each the median over ``repeats`` after a warm-up call:

    - ``rollout_s``: ``steps`` sequential steps of ``forward_exploration`` of
      the env runners' module (inference_only) on ``envs`` observations
      [E, 1, ...], the recurrent state (h, c, prev_probs) carried, plus an action
      sample per step; per env step = rollout_s / (envs x steps);
    - ``learner_s``: one update of the whole train batch as [train_batch /
      max_seq_len, max_seq_len] sequences: ``_forward_train``, an actor-critic
      loss (policy gradient with given advantages, value MSE from
      ``compute_values(embeddings=...)``, entropy 0.01; no V-trace arithmetic,
      no L_CC), backward, gradient clipping at 40, Adam; per env step =
      learner_s / train_batch.

    ``bound_env_steps_per_s`` = 1 / (rollout per step + learner per step): the
    model's compute only, on one thread pool, with no env stepping (see
    ``benchmarks/navigation.py`` for the env-alone rates and the training).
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


def _measure_navigation(setting: dict[str, Any], log) -> dict[str, Any]:
    import torch
    from ray.rllib.core.columns import Columns

    envs, steps = setting["envs"], setting["steps"]
    seq_len = int(setting["model_config"]["max_seq_len"])
    rows = setting["train_batch"] // seq_len
    runner_module = _build_navigation_module(setting, inference_only=True)
    learner_module = _build_navigation_module(setting)

    def initial_state(n: int) -> dict[str, torch.Tensor]:
        return {
            k: torch.as_tensor(v).expand(n, *v.shape).contiguous()
            for k, v in learner_module.get_initial_state().items()
        }

    # A fresh [E, 1, ...] observation per step, as the env runner's connectors build them.
    step_obs = [_navigation_obs(setting["visual"], (envs, 1)) for _ in range(steps)]

    def rollout(num_steps: int = steps) -> None:
        runner_module.eval()
        state = initial_state(envs)
        with torch.no_grad():
            for obs in step_obs[:num_steps]:
                out = runner_module.forward_exploration({Columns.OBS: obs, Columns.STATE_IN: state})
                logits = out[Columns.ACTION_DIST_INPUTS].reshape(envs, -1)
                torch.multinomial(torch.softmax(logits, dim=-1), 1)
                state = out[Columns.STATE_OUT]

    batch = {
        Columns.OBS: _navigation_obs(setting["visual"], (rows, seq_len)),
        Columns.STATE_IN: initial_state(rows),
        Columns.SEQ_LENS: torch.full((rows,), seq_len, dtype=torch.int32),
        Columns.ACTIONS: torch.randint(0, NAV_NUM_ACTIONS, (rows, seq_len)),
        Columns.ADVANTAGES: torch.randn(rows, seq_len),
        Columns.VALUE_TARGETS: torch.randn(rows, seq_len),
    }
    optimizer = torch.optim.Adam(learner_module.parameters(), lr=NAV_LR)

    def update() -> None:
        learner_module.train()
        fwd = learner_module._forward_train(batch)
        logp_all = torch.log_softmax(fwd[Columns.ACTION_DIST_INPUTS], dim=-1)
        logp = logp_all.gather(-1, batch[Columns.ACTIONS].unsqueeze(-1)).squeeze(-1)
        values = learner_module.compute_values(batch, embeddings=fwd[Columns.EMBEDDINGS])
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        loss = (
            -(logp * batch[Columns.ADVANTAGES]).mean()
            + 0.5 * (values - batch[Columns.VALUE_TARGETS]).square().mean()
            - 0.01 * entropy.mean()
        )
        loss.backward()
        torch.nn.utils.clip_grad_norm_(learner_module.parameters(), NAV_GRAD_CLIP)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    log("warm-up ...")
    rollout(num_steps=2)
    update()
    _CPU_SAMPLES.clear()
    load_before = _loadavg()
    samples: dict[str, list[float]] = {"rollout_s": [], "learner_s": []}
    for r in range(setting["repeats"]):
        log(f"repeat {r + 1}/{setting['repeats']} ...")
        samples["rollout_s"].append(_timed(rollout))
        samples["learner_s"].append(_timed(update))
    wall_total = sum(w for w, _ in _CPU_SAMPLES)
    cpu_total = sum(c for _, c in _CPU_SAMPLES)
    phases = {k: statistics.median(v) for k, v in samples.items()}
    rollout_per_step = phases["rollout_s"] / (envs * steps)
    learner_per_step = phases["learner_s"] / setting["train_batch"]
    public = {k: v for k, v in setting.items() if k != "model_config_resolved"}
    return {
        "navigation": setting["path"],
        "setting": {
            **public,
            "visual": {**setting["visual"], "shape": list(setting["visual"]["shape"])},
            "seq_len": seq_len,
            "rows": rows,
            "model_config_resolved": setting["model_config_resolved"],
            "data": "random observations, actions, advantages and targets (no env stepped)",
        },
        "phases_median_s": phases,
        "phase_samples_s": samples,
        "rollout_per_env_step_s": rollout_per_step,
        "learner_per_env_step_s": learner_per_step,
        "bound_env_steps_per_s": 1.0 / (rollout_per_step + learner_per_step),
        "contention": {
            "cpu_per_wall": cpu_total / wall_total if wall_total > 0 else None,
            "loadavg_1min_before": load_before,
            "loadavg_1min_after": _loadavg(),
        },
    }


def format_navigation_table(report: dict[str, Any]) -> str:
    s = report["setting"]
    lines = [
        f"navigation roofline ({report['navigation']}): visual {tuple(s['visual']['shape'])} "
        f"{s['visual']['dtype']}, LSTM {s['model_config_resolved']['lstm_cell_size']}, "
        f"{s['num_parameters']:,} parameters; rollout {s['envs']} envs x {s['steps']} steps, "
        f"learner {s['rows']} sequences x {s['seq_len']} steps, {s['threads']} threads",
        "",
        f"{'phase':<28}{'median s':>10}{'ms / env step':>16}",
        f"{'rollout':<28}{report['phases_median_s']['rollout_s']:>10.3f}"
        f"{1e3 * report['rollout_per_env_step_s']:>16.2f}",
        f"{'learner update':<28}{report['phases_median_s']['learner_s']:>10.3f}"
        f"{1e3 * report['learner_per_env_step_s']:>16.2f}",
        "",
        f"{'bound (env steps/s)':<28}{report['bound_env_steps_per_s']:>10.1f}",
    ]
    return "\n".join(lines)


# The scenes both paths run on: MiniWorld's kitchens 1 and 2 at 32x32 (the short
# example's), rendered per step, or exported once in SAVN's offline format.
NAV_MINIWORLD_SCENES = ["miniworld_kitchen_1", "miniworld_kitchen_2"]
NAV_SAVN_SCENES = ["FloorPlan1_physics", "FloorPlan2_physics"]  # SAVN's names of the same
NAV_FRAME = {"frame_width": 32, "frame_height": 32}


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

    try:
        run(min(steps, 50))  # builds the scenes, fills the caches
        samples = [_timed(run, steps) / steps for _ in range(repeats)]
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

    Per path, in one process: the env alone (``measure_navigation_env``), then
    ``rounds`` rounds of [one plain-torch bound measurement
    (``measure_navigation_bound``, ``repeats`` 1) and ``iterations`` training
    iterations of that path's algorithm] for each path in turn, after
    ``warmup`` training iterations each. Every round's first iteration is
    dropped (it still holds the other algorithm's last in-flight sample).
    With several ``learner_threads`` (torch threads of the local learner, this
    process; None = as found) each round trains each in turn, the first as
    ``training``, the others as ``training_threads_<n>``. Figures: medians
    over rounds. ``bound`` = 1 / (model s + env s per env
    step): one machine does the env, the rollout and the learner; with two
    cores they overlap at best, so ``min(env, model)`` is reported too.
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
            _train_navigation_rounds(
                paths,
                settings,
                env_configs,
                report,
                rounds,
                iterations,
                warmup,
                min_time_s,
                log,
                learner_threads,
                env_runner_nice,
            )
        else:
            for r in range(rounds):
                for path in paths:
                    log(f"[{path}] round {r + 1}/{rounds}: bound ...")
                    report["paths"][path]["bounds"].append(
                        measure_navigation_bound(path, **dict(overrides, repeats=1))
                    )
    for path, entry in report["paths"].items():
        _summarise_navigation(entry, settings[path])
    return report


def _train_navigation_rounds(
    paths,
    settings,
    env_configs,
    report,
    rounds,
    iterations,
    warmup,
    min_time_s,
    log,
    learner_threads,
    env_runner_nice,
) -> None:
    import ray
    import torch

    import dve_rllib
    from dve_rllib.local_ray.head import start_local_head

    head = start_local_head(num_cpus=2 * len(paths))
    algos: dict[str, Any] = {}
    default_threads = torch.get_num_threads()
    learner_threads = list(learner_threads) or [None]
    env_runner_nice = list(env_runner_nice) or [None]
    try:
        ray.init(address=head.address, log_to_driver=False)
        dve_rllib.register()
        lifetime = dict.fromkeys(paths, 0)

        def train_once(path: str) -> tuple[float, dict]:
            start = time.perf_counter()
            result = algos[path].train()
            elapsed = time.perf_counter() - start
            now = result["env_runners"].get("num_env_steps_sampled_lifetime") or lifetime[path]
            rate, lifetime[path] = (now - lifetime[path]) / elapsed, now
            return rate, result

        for path in paths:
            log(f"[{path}] building DVEIMPALA ...")
            algos[path] = navigation_training_config(
                settings[path], env_configs[path], min_time_s
            ).build_algo()
            for i in range(warmup):
                rate, _ = train_once(path)
                log(f"[{path}] warm-up iteration {i + 1}/{warmup}: {rate:.1f} env steps/s")
        from benchmarks.throughput import inner_phases

        for r in range(rounds):
            for path in paths:
                entry = report["paths"][path]
                log(f"[{path}] round {r + 1}/{rounds}: bound ...")
                entry["bounds"].append(
                    measure_navigation_bound(path, **_overrides_of(settings[path]))
                )
                for threads, nice in [(t, n) for t in learner_threads for n in env_runner_nice]:
                    # The local learner runs in this process: its torch threads are ours.
                    torch.set_num_threads(threads or default_threads)
                    if nice is not None:
                        _renice_env_runners(algos[path], nice)
                    rates, phases = [], []
                    for i in range(iterations):
                        rate, result = train_once(path)
                        if i > 0 or iterations == 1:
                            rates.append(rate)
                            phases.append(
                                {
                                    **inner_phases(result, settings[path]["steps"]),
                                    # The env runner's health: a stall shows here.
                                    **{
                                        f"env_runner_group_{k}": v
                                        for k, v in (result.get("env_runner_group") or {}).items()
                                        if isinstance(v, (int, float))
                                    },
                                }
                            )
                    torch.set_num_threads(default_threads)
                    label = f"threads_{threads or default_threads}" + (
                        "" if nice is None else f"_nice_{nice}"
                    )
                    log(
                        f"[{path}] round {r + 1}/{rounds}: training {statistics.median(rates):.1f} "
                        f"env steps/s ({label})"
                    )
                    first = (threads, nice) == (learner_threads[0], env_runner_nice[0])
                    entry.setdefault("training" if first else f"training_{label}", []).append(
                        {
                            "env_steps_per_s": statistics.median(rates),
                            "label": label,
                            "iterations": rates,
                            "phases": phases,
                        }
                    )
    finally:
        for algo in algos.values():
            algo.stop()
        ray.shutdown()
        head.stop()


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


def _summarise_navigation(entry: dict[str, Any], setting: dict[str, Any]) -> None:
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
    runs = entry["training"]
    env_s = entry["env_s_per_step"]
    if runs:
        training = statistics.median(t["env_steps_per_s"] for t in runs)
        entry["training_env_steps_per_s"] = training
        entry["fraction_of_bound"] = training / entry["bound"]
        entry["fraction_of_min_env_model"] = training / entry["min_env_model"]
        # Same-round fraction: each round's training over that round's bound.
        per_round = [
            t["env_steps_per_s"]
            * (b["rollout_per_env_step_s"] + b["learner_per_env_step_s"] + env_s)
            for t, b in zip(runs, bounds, strict=True)
        ]
        entry["fraction_per_round"] = per_round
        for key in [k for k in entry if k.startswith("training_") and isinstance(entry[k], list)]:
            alt = entry[key]
            entry[f"{key}_env_steps_per_s"] = statistics.median(t["env_steps_per_s"] for t in alt)
            ratios = [
                a["env_steps_per_s"] / t["env_steps_per_s"]
                for a, t in zip(alt, runs, strict=True)
                if t["env_steps_per_s"] > 0
            ]
            entry[f"{key}_ratio_same_round"] = statistics.median(ratios) if ratios else math.nan
        phases = [p for t in runs for p in t["phases"]]
        entry["training_phases_median_s"] = {
            key: statistics.median(values)
            for key in (phases[0] if phases else {})
            if (values := [p[key] for p in phases if p.get(key) is not None])
        }


#: Columns of the navigation summary table (tests/benchmarks check them).
NAVIGATION_COLUMNS = (
    "path",
    "rollout ms",
    "learner ms",
    "env ms",
    "model bound",
    "env alone",
    "bound",
    "training",
    "of bound",
    "of min(env, model)",
)


def format_navigation_summary(report: dict[str, Any]) -> str:
    widths = (14, 11, 11, 8, 13, 11, 8, 10, 10, 20)
    header = "".join(
        f"{c:>{w}}" if i else f"{c:<{w}}"
        for i, (c, w) in enumerate(zip(NAVIGATION_COLUMNS, widths, strict=True))
    )
    lines = [
        "navigation roofline: ms per env step (medians), env steps/s; bound = 1 / (rollout + "
        "learner + env), training = DVEIMPALA on the same path and shapes",
        header,
    ]
    for path, e in report["paths"].items():
        training = e.get("training_env_steps_per_s")
        cells = [
            path,
            f"{e['rollout_ms_per_step']:.2f}",
            f"{e['learner_ms_per_step']:.2f}",
            f"{e['env_ms_per_step']:.2f}",
            f"{e['model_bound']:.1f}",
            f"{e['env_alone']:.1f}",
            f"{e['bound']:.1f}",
            "-" if training is None else f"{training:.1f}",
            "-" if training is None else f"{100 * e['fraction_of_bound']:.0f}%",
            "-" if training is None else f"{100 * e['fraction_of_min_env_model']:.0f}%",
        ]
        lines.append(
            "".join(
                f"{c:>{w}}" if i else f"{c:<{w}}"
                for i, (c, w) in enumerate(zip(cells, widths, strict=True))
            )
        )
    for path, e in report["paths"].items():
        runs = e.get("training") or []
        for key in sorted(k for k in e if k.startswith("training_") and k.endswith("_per_s")):
            name = key[: -len("_env_steps_per_s")]
            if name == "training":
                continue
            lines.append(
                f"{path}: {name[len('training_') :]} (against {runs[0]['label']}): "
                f"{e[key]:.1f} env steps/s, x{e[name + '_ratio_same_round']:.2f} same round"
            )
    return "\n".join(lines)


# --- report -------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
    import torch

    from dve_rllib.models.precision import cpu_bfloat16_flags

    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        cpuinfo = ""
    flags: set[str] = set()
    model = None
    for line in cpuinfo.splitlines():
        if line.startswith("flags") and not flags:
            flags = set(line.split(":", 1)[1].split())
        elif line.startswith("model name") and model is None:
            model = line.split(":", 1)[1].strip()
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except AttributeError:
        capability = None
    return {
        "cpus": os.cpu_count(),
        "cpu_model": model,
        "cpu_flags": {flag: flag in flags for flag in CPU_FLAGS},
        "native_bfloat16": bool(cpu_bfloat16_flags(cpuinfo)),
        "torch_cpu_capability": capability,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mkldnn": torch.backends.mkldnn.is_available(),
    }


def git_info() -> dict[str, Any]:
    def git(*args: str) -> str | None:
        try:
            return subprocess.run(
                ["git", *args], cwd=REPO, capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
    }


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def format_table(report: dict[str, Any]) -> str:
    s, p = report["setting"], report["phases_median_s"]
    lines = [
        f"roofline: F = {s['envs']} envs x {s['steps']} steps = {s['frames']} frames, "
        f"{s['epochs']} epoch(s) x {s['minibatches']} minibatches of {s['minibatch_frames']}, "
        f"seq_len {s['seq_len']}, dtype {s['dtype']}, {s['threads']} threads, "
        f"value_head {s['model_config'].get('dve_value_head')}"
        + (
            f" (N_b {s['model_config'].get('dve_num_heads')})"
            if s["model_config"].get("dve_value_head") == "dve"
            else ""
        )
        + (", channels_last" if s["channels_last"] else ""),
        "",
        f"{'phase':<34}{'median s':>10}",
    ]
    for key in (
        "rollout_inference_s",
        "rollout_inference_with_values_s",
        "value_pass_s",
        "learner_s",
    ):
        lines.append(f"{key:<34}{p[key]:>10.3f}")
    lines += ["", f"{'value pass chunk (frames)':<34}{'s':>10}"]
    for c, t in report["value_pass_chunked_s"].items():
        mark = "  <- best" if int(c) == report["value_pass_best_chunk_frames"] else ""
        lines.append(f"{c:<34}{t:>10.3f}{mark}")
    lines += [
        "",
        f"{'bound (env steps/s)':<34}{'':>10}",
        f"{'with values from the rollout':<34}{report['bound_with_rollout_values']:>10.1f}",
        f"{'with a separate value pass':<34}{report['bound_with_value_pass']:>10.1f}",
        f"{'with the best chunked value pass':<34}{report['bound_with_best_chunked_value_pass']:>10.1f}",
    ]
    cont = report.get("contention") or {}
    if cont.get("cpu_per_wall") is not None:
        lines.append(
            f"cpu/wall {cont['cpu_per_wall']:.2f} (threads {s['threads']}), load average "
            f"{cont['loadavg_1min_before']:.2f} -> {cont['loadavg_1min_after']:.2f}"
        )
    comp = report.get("compile")
    if comp is not None:
        lines.append("")
        if comp["ok"]:
            lines += [
                f"torch.compile learner: compile {comp['compile_s']:.1f} s, steady "
                f"{comp['learner_s']:.3f} s vs eager {p['learner_s']:.3f} s "
                f"(x{comp['speedup_vs_eager']:.2f}); bounds {comp['bound_with_rollout_values']:.1f} "
                f"/ {comp['bound_with_value_pass']:.1f} env steps/s",
            ]
        else:
            lines.append(f"torch.compile learner failed: {comp['error'][:300]}")
    return "\n".join(lines)


# --- CLI ----------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--model-config",
        type=_json_object,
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
    parser.add_argument("--threads", type=_positive_int, default=2, help="torch.set_num_threads")
    parser.add_argument(
        "--envs", type=_positive_int, default=None, help="default 32 (navigation: 4)"
    )
    parser.add_argument(
        "--steps", type=_positive_int, default=None, help="default 64 (navigation: the path's)"
    )
    parser.add_argument("--epochs", type=_positive_int, default=1)
    parser.add_argument("--minibatches", type=_positive_int, default=4)
    parser.add_argument("--seq-len", type=_positive_int, default=32)
    parser.add_argument("--repeats", type=_positive_int, default=3)
    parser.add_argument(
        "--value-chunks",
        type=_positive_int,
        nargs="+",
        default=list(DEFAULT_VALUE_CHUNK_FRAMES),
        metavar="FRAMES",
        help="value-pass chunk sizes in frames (the whole batch F is added)",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--channels-last", action="store_true", help="trial: channels_last CNN")
    parser.add_argument("--compile", action="store_true", help="trial: torch.compile the learner")
    nav = parser.add_argument_group("navigation (DVEIMPALA on NavigationEnv)")
    nav.add_argument(
        "--navigation",
        nargs="+",
        choices=list(NAVIGATION_PATHS),
        metavar="PATH",
        help=f"measure the navigation bound of these paths ({', '.join(NAVIGATION_PATHS)}) "
        "next to DVEIMPALA's training on them, instead of ProcGen's",
    )
    nav.add_argument("--train-batch", type=_positive_int, default=None, help="default: the path's")
    nav.add_argument("--no-training", action="store_true", help="the bounds and the env only")
    nav.add_argument("--rounds", type=_positive_int, default=3)
    nav.add_argument("--iterations", type=_positive_int, default=3, help="training per round")
    nav.add_argument("--warmup", type=_positive_int, default=2, help="training iterations")
    nav.add_argument("--env-steps", type=_positive_int, default=500, help="per env-alone repeat")
    nav.add_argument(
        "--min-time-s", type=float, default=4.0, help="DVEIMPALA's min_time_s_per_iteration"
    )
    nav.add_argument(
        "--learner-threads",
        type=_positive_int,
        nargs="+",
        metavar="N",
        help="torch threads of the local learner (this process), each trained in every round; "
        "the first gives the table's training column",
    )
    nav.add_argument(
        "--env-runner-nice",
        type=int,
        nargs="+",
        metavar="N",
        help="niceness of the env runner's threads (Ray starts workers at 15), each trained in "
        "every round (after --learner-threads' values); lowering it needs root",
    )
    return parser


DEFAULT_NAV_OUT = REPO / "benchmarks" / "out" / "roofline_navigation.json"


def _main_navigation(parser, args) -> int:
    overrides = dict(
        envs=args.envs,
        steps=args.steps,
        train_batch=args.train_batch,
        threads=args.threads,
        model_config=args.model_config,
    )
    try:
        for path in args.navigation:
            navigation_setting(path, **dict(overrides, model_config=dict(args.model_config)))
    except SettingError as exc:
        parser.error(f"argument {exc.flag}: {exc.message}")
    report = run_navigation(
        args.navigation,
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
    report = {**report, "machine": machine_info(), **git_info()}
    out = DEFAULT_NAV_OUT if args.out == DEFAULT_OUT else args.out
    write_json_atomic(out, report)
    print()
    print(format_navigation_summary(report))
    print(f"written: {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.navigation:
        return _main_navigation(parser, args)
    setting = dict(
        dtype=args.dtype,
        threads=args.threads,
        envs=args.envs or 32,
        steps=args.steps or 64,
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
    report = {**result, "machine": machine_info(), **git_info()}
    write_json_atomic(args.out, report)
    print()
    print(format_table(report))
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

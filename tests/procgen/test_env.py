"""Tests of the exact ProcGen wrappers against raw gym3 ProcGen.

The reference is always a raw ``ProcgenGym3Env(num=1)`` with the same
rand_seed and levels, driven with the same actions, so a wrapper that loses,
shifts or mislabels one step fails here.
"""

from __future__ import annotations

import inspect
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from dve_rllib import register_envs
from dve_rllib.procgen import env as procgen_module
from dve_rllib.procgen.env import (
    PROCGEN_GAMES,
    PROCGEN_TIME_LIMITS,
    ProcgenEnv,
    ProcgenVectorEnv,
    evaluation_env_config,
    make_procgen,
    procgen_time_limit,
)

# (game, actions to sample from (None: all 15)). Picked so that episodes end
# within ~100 steps; coinrun biased to the right solves levels.
EXACT_CASES = [
    ("coinrun", [7, 8]),
    ("starpilot", None),
    ("fruitbot", None),
    ("bigfish", None),
    ("chaser", None),
]
NOOP = 4


def _raw(env_name: str, rand_seed: int, **kwargs: Any) -> Any:
    """A raw ProcgenGym3Env(num=1) (made GC-safe, see _new_gym3_env)."""
    return procgen_module._new_gym3_env(
        env_name=env_name, rand_seed=rand_seed, num_threads=0, **kwargs
    )


def _actions(choices: list[int] | None, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.choice(choices if choices is not None else 15, size=n)


def _raw_stream(raw: Any, actions: np.ndarray) -> tuple[np.ndarray, int, list[tuple]]:
    """The initial frame and level, then per action (reward, frame, first, info)."""
    _, obs, _ = raw.observe()
    first_obs, first_level = obs["rgb"][0], int(raw.get_info()[0]["level_seed"])
    steps = []
    for a in actions:
        raw.act(np.array([a], dtype=np.int32))
        rew, obs, first = raw.observe()
        steps.append((float(rew[0]), obs["rgb"][0], bool(first[0]), raw.get_info()[0]))
    return first_obs, first_level, steps


def _assert_matches_raw(env: ProcgenEnv, raw: Any, actions: np.ndarray) -> list[dict]:
    """Drive env (resetting after each done) and raw with the same actions; compare."""
    raw_obs, raw_level, raw_steps = _raw_stream(raw, actions)
    obs, info = env.reset()
    np.testing.assert_array_equal(obs, raw_obs)
    assert info == {"level_seed": raw_level}
    shown, done_infos, episode_levels = raw_obs, [], {raw_level}
    for a, (rew, frame, first, raw_info) in zip(actions, raw_steps, strict=True):
        obs, reward, terminated, truncated, info = env.step(a)
        assert reward == rew
        assert (terminated or truncated) == first
        assert info["level_seed"] == raw_info["prev_level_seed"]
        episode_levels.add(info["level_seed"])
        if not first:
            np.testing.assert_array_equal(obs, frame)
            assert "prev_level_complete" not in info
            shown = frame
            continue
        # the terminal observation is the last frame of the finished episode
        np.testing.assert_array_equal(obs, shown)
        assert info["prev_level_complete"] == bool(raw_info["prev_level_complete"])
        assert len(episode_levels) == 1, "level_seed changed inside an episode"
        done_infos.append(info)
        obs, info = env.reset()
        np.testing.assert_array_equal(obs, frame)  # raw's frame of the done step
        assert info == {"level_seed": raw_info["level_seed"]}
        shown, episode_levels = frame, {raw_info["level_seed"]}
    return done_infos


@pytest.mark.parametrize(("env_name", "choices"), EXACT_CASES)
def test_single_env_matches_raw_gym3_across_episodes(env_name, choices):
    config = {"env_name": env_name, "distribution_mode": "easy", "rand_seed": 11}
    actions = _actions(choices, 1500)
    done_infos = _assert_matches_raw(
        ProcgenEnv(config), _raw(env_name, 11, distribution_mode="easy"), actions
    )
    assert len(done_infos) >= 4, "too few episode boundaries to test exactness"


def test_single_env_matches_raw_with_finite_levels_and_hard_mode():
    config = {"env_name": "starpilot", "num_levels": 3, "start_level": 50, "rand_seed": 2}
    raw = _raw("starpilot", 2, num_levels=3, start_level=50)
    done_infos = _assert_matches_raw(ProcgenEnv(config), raw, _actions(None, 1000))
    assert len(done_infos) >= 4
    assert {i["level_seed"] for i in done_infos} <= {50, 51, 52}


def test_prev_level_complete_reports_solved_and_failed_levels():
    env = ProcgenEnv({"env_name": "coinrun", "distribution_mode": "easy", "rand_seed": 11})
    done_infos = _assert_matches_raw(
        env, _raw("coinrun", 11, distribution_mode="easy"), _actions([7, 8], 1500)
    )
    solved = [i["prev_level_complete"] for i in done_infos]
    assert any(solved) and not all(solved)


def test_episode_at_time_limit_is_truncated_not_terminated():
    # In maze nothing can kill the agent: standing still always times out.
    env = ProcgenEnv({"env_name": "maze", "distribution_mode": "easy", "rand_seed": 4})
    assert env.time_limit == 500
    for _ in range(2):
        _, info = env.reset()
        level = info["level_seed"]
        for t in range(1, env.time_limit + 1):
            _, reward, terminated, truncated, info = env.step(NOOP)
            assert info["level_seed"] == level
            if t < env.time_limit:
                assert not (terminated or truncated)
        assert truncated and not terminated
        assert reward == 0.0 and info["prev_level_complete"] is False


def test_lost_and_solved_episodes_are_terminated():
    env = ProcgenEnv({"env_name": "coinrun", "distribution_mode": "easy", "rand_seed": 11})
    env.reset()
    outcomes = set()
    for a in _actions([7, 8], 1500):
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            assert terminated and not truncated
            outcomes.add(info["prev_level_complete"])
            env.reset()
    assert outcomes == {True, False}


def _read_timeout(state: bytes) -> int:
    """procgen's Game::serialize layout up to `timeout` (src/game.cpp)."""
    offset = 0

    def read_int() -> int:
        nonlocal offset
        offset += 4
        return struct.unpack_from("<i", state, offset - 4)[0]

    def skip_string() -> None:
        nonlocal offset
        length = read_int()
        offset += length

    read_int()  # SERIALIZE_VERSION
    skip_string()  # game_name
    for _ in range(17):  # options, grid_step, level seed range, game_type, game_n
        read_int()
    for _ in range(2):  # level_seed_rand_gen, rand_gen
        read_int()
        skip_string()
    for _ in range(4):  # reward, done, level_complete, action
        read_int()
    return read_int()


@pytest.mark.parametrize(
    ("env_name", "mode"),
    [(g, "easy") for g in PROCGEN_GAMES] + [("jumper", "memory"), ("caveflyer", "memory")],
)
def test_time_limits_match_the_installed_binary(env_name, mode):
    raw = _raw(env_name, 0, distribution_mode=mode)
    assert _read_timeout(raw.get_state()[0]) == procgen_time_limit(env_name, mode)
    assert ProcgenEnv({"env_name": env_name, "distribution_mode": mode}).time_limit == (
        procgen_time_limit(env_name, mode)
    )


def test_game_table_and_defaults_match_installed_procgen():
    from procgen import env as procgen_env

    assert list(PROCGEN_GAMES) == procgen_env.ENV_NAMES
    assert set(PROCGEN_TIME_LIMITS) == set(PROCGEN_GAMES)
    assert set(procgen_module._DISTRIBUTION_MODES) == set(procgen_env.DISTRIBUTION_MODE_DICT)
    assert procgen_module._DISTRIBUTION_MODES["exploration"] == set(
        procgen_env.EXPLORATION_LEVEL_SEEDS
    )
    params = {
        **inspect.signature(procgen_env.BaseProcgenEnv.__init__).parameters,
        **inspect.signature(procgen_env.ProcgenGym3Env.__init__).parameters,
    }
    defaults = {**procgen_module._PROCGEN_BOOL_OPTIONS, **procgen_module._PROCGEN_INT_OPTIONS}
    for name, default in defaults.items():
        expected = 4 if name == "num_threads" else default  # ours: 0 on purpose
        assert params[name].default == expected, name
    assert params["distribution_mode"].default == procgen_module._DEFAULT_DISTRIBUTION_MODE


def test_reset_consumes_no_action_and_mid_episode_reset_starts_next_level():
    config = {"env_name": "coinrun", "distribution_mode": "easy", "rand_seed": 3}
    env, raw = ProcgenEnv(config), _raw("coinrun", 3, distribution_mode="easy")
    obs_1, info_1 = env.reset()
    obs_2, info_2 = env.reset()
    np.testing.assert_array_equal(obs_1, obs_2)
    assert info_1 == info_2
    for a in (7, 7, 8):
        env.step(a)
        raw.act(np.array([a], dtype=np.int32))
    obs, info = env.reset()  # abandons the episode: procgen's forced reset
    raw.act(np.array([-1], dtype=np.int32))
    _, raw_obs, first = raw.observe()
    assert first[0]
    np.testing.assert_array_equal(obs, raw_obs["rgb"][0])
    assert info["level_seed"] == raw.get_info()[0]["level_seed"] != info_1["level_seed"]


def test_reset_with_seed_equals_a_fresh_env_with_that_rand_seed():
    actions = _actions(None, 300)
    env = ProcgenEnv({"env_name": "starpilot", "distribution_mode": "easy", "rand_seed": 1})
    env.reset()
    env.step(0)
    env.reset(seed=77)
    raw = _raw("starpilot", 77, distribution_mode="easy")
    _assert_matches_raw(env, raw, actions)  # its reset() is a no-op right after reset(seed)


def test_step_guards():
    env = ProcgenEnv({"env_name": "maze", "distribution_mode": "easy", "rand_seed": 0})
    with pytest.raises(RuntimeError, match="reset"):
        env.step(NOOP)
    env.reset()
    with pytest.raises(ValueError, match="Discrete"):
        env.step(-1)
    with pytest.raises(ValueError, match="Discrete"):
        env.step(15)


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_passes_gymnasium_env_checker(render_mode):
    env = ProcgenEnv({"env_name": "bigfish", "rand_seed": 5, "render_mode": render_mode})
    assert env.observation_space == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert env.action_space == gym.spaces.Discrete(15)
    check_env(env, skip_render_check=render_mode is None)
    if render_mode == "rgb_array":
        obs, _ = env.reset()
        np.testing.assert_array_equal(env.render(), obs)


@pytest.mark.parametrize(
    ("config", "named"),
    [
        ({"env_name": "pong"}, "pong"),
        ({}, "env_name"),
        ({"env_name": "coinrun", "frame_skip": 4}, "frame_skip"),
        ({"env_name": "coinrun", "distribution_mode": "extreme"}, "extreme"),
        ({"env_name": "coinrun", "distribution_mode": "memory"}, "memory"),
        ({"env_name": "plunder", "distribution_mode": "exploration"}, "exploration"),
        ({"env_name": "coinrun", "distribution_mode": "nightmare"}, "nightmare"),
        ({"env_name": "coinrun", "num_levels": -1}, "num_levels"),
        ({"env_name": "coinrun", "start_level": -5}, "start_level"),
        ({"env_name": "coinrun", "num_levels": 2.5}, "num_levels"),
        ({"env_name": "coinrun", "start_level": 2**31 - 10, "num_levels": 20}, "start_level"),
        ({"env_name": "coinrun", "rand_seed": 2**31}, "rand_seed"),
        ({"env_name": "coinrun", "center_agent": 1}, "center_agent"),
        ({"env_name": "coinrun", "render_mode": "human"}, "render_mode"),
        ({"env_name": "coinrun", "level_split": "val", "num_levels": 5}, "level_split"),
        ({"env_name": "coinrun", "level_split": "test"}, "level_split"),
        ({"env_name": "coinrun", "num_levels": 5, "test_num_levels": 5}, "test_num_levels"),
        ({"env_name": "maze", "distribution_mode": "exploration", "num_levels": 5}, "num_levels"),
        ({"env_name": "coinrun", "num_envs": 0}, "num_envs"),
    ],
)
def test_bad_configs_raise_value_error_naming_the_problem(config, named):
    with pytest.raises(ValueError, match=named):
        ProcgenEnv(config)


def test_unknown_key_error_lists_allowed_keys():
    with pytest.raises(ValueError, match="allowed keys.*use_backgrounds"):
        ProcgenEnv({"env_name": "coinrun", "frame_skip": 4})
    with pytest.raises(ValueError, match=r"allowed: \['easy', 'hard', 'exploration'\]"):
        ProcgenEnv({"env_name": "coinrun", "distribution_mode": "extreme"})


def test_options_are_passed_to_procgen():
    config = {"env_name": "coinrun", "rand_seed": 9, "use_backgrounds": False, "start_level": 3}
    config |= {"num_levels": 2, "use_monochrome_assets": True, "distribution_mode": "easy"}
    env = ProcgenEnv(config)
    raw = _raw(
        "coinrun", 9, **{k: v for k, v in config.items() if k not in ("env_name", "rand_seed")}
    )
    _assert_matches_raw(env, raw, _actions([7, 8], 300))
    default_look, _ = ProcgenEnv({**config, "use_monochrome_assets": False}).reset()
    assert not np.array_equal(env.reset()[0], default_look)


def _next_step_reference(envs: list[ProcgenEnv], actions: np.ndarray) -> list[tuple]:
    """NEXT_STEP autoreset written out by hand over independent single envs."""
    records, done = [], [False] * len(envs)
    for row in actions:
        step = []
        for i, (env, a) in enumerate(zip(envs, row, strict=True)):
            if done[i]:
                obs, info = env.reset()
                step.append((obs, 0.0, False, False, info))
                done[i] = False
            else:
                step.append(env.step(a))
                done[i] = step[-1][2] or step[-1][3]
        records.append(step)
    return records


def test_vector_env_matches_independent_single_envs_and_sync_vector_env():
    config = {"env_name": "starpilot", "distribution_mode": "easy", "rand_seed": 21}
    venv = ProcgenVectorEnv({**config, "num_envs": 3})
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    seeds = venv.rand_seeds
    assert len(set(seeds)) == 3
    singles = [ProcgenEnv({**config, "rand_seed": s}) for s in seeds]
    sync = SyncVectorEnv(
        [lambda s=s: ProcgenEnv({**config, "rand_seed": s}) for s in seeds],
        autoreset_mode=AutoresetMode.NEXT_STEP,
    )
    actions = np.random.default_rng(1).integers(0, 15, size=(600, 3))

    obs, infos = venv.reset()
    sync_obs, sync_infos = sync.reset()
    first = [env.reset() for env in singles]
    np.testing.assert_array_equal(obs, sync_obs)
    np.testing.assert_array_equal(obs, np.stack([o for o, _ in first]))
    np.testing.assert_array_equal(infos["level_seed"], [i["level_seed"] for _, i in first])
    assert infos.keys() == sync_infos.keys()

    reference = _next_step_reference(singles, actions)
    dones = 0
    for row, ref in zip(actions, reference, strict=True):
        obs, rew, term, trunc, infos = venv.step(row)
        s_obs, s_rew, s_term, s_trunc, s_infos = sync.step(row)
        for got, want in ((obs, s_obs), (rew, s_rew), (term, s_term), (trunc, s_trunc)):
            np.testing.assert_array_equal(got, want)
        assert infos.keys() == s_infos.keys()
        for key in infos:
            np.testing.assert_array_equal(infos[key], s_infos[key])
        np.testing.assert_array_equal(obs, np.stack([r[0] for r in ref]))
        np.testing.assert_array_equal(rew, [r[1] for r in ref])
        np.testing.assert_array_equal(term, [r[2] for r in ref])
        np.testing.assert_array_equal(trunc, [r[3] for r in ref])
        np.testing.assert_array_equal(infos["level_seed"], [r[4]["level_seed"] for r in ref])
        assert infos["_level_seed"].all()
        ended = [i for i, r in enumerate(ref) if r[2] or r[3]]
        if ended:
            mask = np.zeros(3, dtype=bool)
            mask[ended] = True
            np.testing.assert_array_equal(infos["_prev_level_complete"], mask)
        else:
            assert "prev_level_complete" not in infos
        dones += len(ended)
    assert dones >= 10


def test_vector_env_sub_envs_match_raw_gym3():
    config = {"env_name": "fruitbot", "distribution_mode": "easy", "rand_seed": 8, "num_envs": 2}
    venv = ProcgenVectorEnv(config)
    raws = [_raw("fruitbot", s, distribution_mode="easy") for s in venv.rand_seeds]
    obs, _ = venv.reset()
    for i, raw in enumerate(raws):
        np.testing.assert_array_equal(obs[i], raw.observe()[1]["rgb"][0])
    pending = [False, False]  # sub-env i returns its reset frame on this step
    boundaries = 0
    for row in np.random.default_rng(2).integers(0, 15, size=(500, 2)):
        obs, rew, term, trunc, infos = venv.step(row)
        for i, raw in enumerate(raws):
            if pending[i]:  # action ignored; raw already shows the new episode
                assert rew[i] == 0.0 and not (term[i] or trunc[i])
                np.testing.assert_array_equal(obs[i], raw.observe()[1]["rgb"][0])
                assert infos["level_seed"][i] == raw.get_info()[0]["level_seed"]
                pending[i] = False
                continue
            shown = raw.observe()[1]["rgb"][0]
            raw.act(np.array([row[i]], dtype=np.int32))
            raw_rew, raw_obs, first = raw.observe()
            assert rew[i] == raw_rew[0] and bool(term[i] or trunc[i]) == first[0]
            assert infos["level_seed"][i] == raw.get_info()[0]["prev_level_seed"]
            np.testing.assert_array_equal(obs[i], shown if first[0] else raw_obs["rgb"][0])
            pending[i] = bool(first[0])
            boundaries += int(first[0])
    assert boundaries >= 6


def test_vector_env_seeding_is_deterministic_and_distinct():
    config = {"env_name": "starpilot", "distribution_mode": "easy", "num_envs": 4}
    a, b = ProcgenVectorEnv({**config, "rand_seed": 5}), ProcgenVectorEnv(config)
    assert a.rand_seeds == ProcgenVectorEnv({**config, "rand_seed": 5}).rand_seeds
    obs_a, _ = a.reset(seed=123)
    obs_b, _ = b.reset(seed=123)
    assert a.rand_seeds == b.rand_seeds and len(set(a.rand_seeds)) == 4
    np.testing.assert_array_equal(obs_a, obs_b)
    for row in np.random.default_rng(0).integers(0, 15, size=(200, 4)):
        for got, want in zip(a.step(row)[:4], b.step(row)[:4], strict=True):
            np.testing.assert_array_equal(got, want)
    b.reset(seed=124)  # what RLlib gives the next env runner (seed + worker_index)
    assert not set(a.rand_seeds) & set(b.rand_seeds)
    b.reset(seed=[1, 2, 3, 4])
    assert b.rand_seeds == (1, 2, 3, 4)


def test_rllib_env_context_mixes_worker_and_vector_index_into_seeds():
    from ray.rllib.env.env_context import EnvContext

    config = {"env_name": "starpilot", "distribution_mode": "easy", "rand_seed": 5}

    def vector_seeds(worker_index: int, vector_index: int = 0) -> tuple:
        ctx = EnvContext({**config, "num_envs": 2}, worker_index, vector_index)
        return ProcgenVectorEnv(ctx).rand_seeds

    assert vector_seeds(1) == vector_seeds(1)
    assert len({*vector_seeds(1), *vector_seeds(2), *vector_seeds(1, 1)}) == 6
    single = [ProcgenEnv(EnvContext(config, w)).rand_seed for w in (1, 2)]
    assert single[0] != single[1]
    assert ProcgenEnv(config).rand_seed == 5  # a plain dict keeps the seed verbatim


def test_registered_creator_returns_single_or_vector_env_as_rllib_calls_it():
    from gymnasium.wrappers.vector import DictInfoToList
    from ray.rllib.env.env_context import EnvContext
    from ray.tune.registry import ENV_CREATOR, _global_registry

    register_envs()
    creator = _global_registry.get(ENV_CREATOR, "procgen")
    assert creator is make_procgen
    ctx = EnvContext({"env_name": "starpilot", "distribution_mode": "easy"}, worker_index=1)
    # RLlib's SingleAgentEnvRunner.make_env registers exactly these two lambdas
    # and wraps the vector env in DictInfoToList.
    gym.register(
        "dve-test-procgen-v0",
        entry_point=lambda: creator(ctx),
        vector_entry_point=lambda num_envs: creator(ctx | {"num_envs": num_envs}),
    )
    try:
        single = gym.make("dve-test-procgen-v0")
        assert isinstance(single.unwrapped, ProcgenEnv)
        vector = gym.make_vec(
            "dve-test-procgen-v0", num_envs=3, vectorization_mode="vector_entry_point"
        )
    finally:
        gym.registry.pop("dve-test-procgen-v0")
    assert isinstance(vector, ProcgenVectorEnv) and vector.num_envs == 3
    env = DictInfoToList(vector)
    obs, infos = env.reset()
    assert obs.shape == (3, 64, 64, 3) and all("level_seed" in i for i in infos)
    dones = 0
    for row in np.random.default_rng(0).integers(0, 15, size=(300, 3)):
        _, _, term, trunc, infos = env.step(row)
        for done, info in zip(term | trunc, infos, strict=True):
            assert "level_seed" in info and ("prev_level_complete" in info) == done
            dones += int(done)
    assert dones >= 5


def _level_seeds(config: dict, n: int) -> set[int]:
    """Level seeds of n episodes, abandoning each after one step (forced reset)."""
    env = ProcgenEnv(config)
    seeds = set()
    for _ in range(n):
        _, info = env.reset()
        seeds.add(info["level_seed"])
        assert env.step(NOOP)[4]["level_seed"] == info["level_seed"]
    return seeds


def test_level_split_train_and_test_levels_are_disjoint():
    train = {"env_name": "starpilot", "num_levels": 20, "start_level": 100, "rand_seed": 1}
    train_seeds = _level_seeds({**train, "level_split": "train"}, 150)
    assert train_seeds == set(range(100, 120))  # all of them, nothing else
    test_config = evaluation_env_config(train)
    assert test_config == {**train, "level_split": "test"}
    test_seeds = _level_seeds(test_config, 150)
    assert min(test_seeds) >= 120 and len(test_seeds) == 150
    block = _level_seeds({**test_config, "test_num_levels": 5}, 60)
    assert block == set(range(120, 125))


def test_procgen_ignores_start_level_when_num_levels_is_zero():
    # Why level_split="test" uses a finite block instead of num_levels=0.
    at_zero = _raw("coinrun", 3, num_levels=0, start_level=0).get_info()[0]["level_seed"]
    shifted = _raw("coinrun", 3, num_levels=0, start_level=10**6).get_info()[0]["level_seed"]
    assert at_zero == shifted


def test_unclosed_env_can_be_finalized_while_cffi_holds_its_lock():
    # cffi holds this lock while it builds another env's accessors; a GC
    # finalising an unclosed env inside that window must not wait for it.
    env = ProcgenEnv({"env_name": "coinrun", "rand_seed": 0})
    game = env._game
    with game._ffi._lock:
        closer = threading.Thread(target=game.close, daemon=True)
        closer.start()
        closer.join(timeout=5)
        assert not closer.is_alive(), "close() waits for cffi's lock: GC deadlock"


def test_importing_envs_does_not_import_ray():
    # Stub the parent package, whose __init__ (not ours) imports the algorithms.
    root = Path(__file__).resolve().parents[2] / "dve_rllib"
    code = (
        "import sys, types; pkg = types.ModuleType('dve_rllib'); "
        f"pkg.__path__ = [{str(root)!r}]; sys.modules['dve_rllib'] = pkg; "
        "import dve_rllib.procgen.env; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('ray', 'procgen', 'gym')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)

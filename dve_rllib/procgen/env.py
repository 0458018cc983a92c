"""Exact gymnasium wrappers for the 16 ProcGen games (single env and vector env).

Why a wrapper of our own: ProcGen resets *inside* the step that ends an episode
(the frame returned with ``done`` is already the next episode's first frame) and
never shows the terminal frame. RLlib's env runners expect gymnasium's
NEXT_STEP autoreset, and a ``ProcgenGym3Env(num=N)`` cannot pause one sub-env
for the reset step, so wrapping it shifts every episode by one step. Here each
env owns one ``ProcgenGym3Env(num=1)`` and maps procgen's stream onto
gymnasium's semantics without losing or shifting a step:

* ``reset()`` consumes no action: it returns the frame procgen currently shows
  (the initial frame of a fresh game, or the first frame of the next episode
  that procgen produced at the done step).
* the done step returns, as its terminal observation, the last frame of the
  finished episode (the observation the final action was taken on), because
  procgen never renders the true terminal state; the next episode's first
  frame is kept for the following ``reset()``.
* ``info["level_seed"]`` names the level (the MDP) the step was played in,
  also on the done step, where gym3's own ``level_seed`` already names the new
  level; the done step also carries ``prev_level_complete``.
* an episode that ends at the game's time limit without the level being solved
  is ``truncated`` (so value targets bootstrap), every other end is
  ``terminated``; see ``PROCGEN_TIME_LIMITS``.
"""

from __future__ import annotations

import contextlib
import functools
import io
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from dve_rllib.options import is_int, suggestion

PROCGEN_GAMES: tuple[str, ...] = (
    "bigfish",
    "bossfight",
    "caveflyer",
    "chaser",
    "climber",
    "coinrun",
    "dodgeball",
    "fruitbot",
    "heist",
    "jumper",
    "leaper",
    "maze",
    "miner",
    "ninja",
    "plunder",
    "starpilot",
)

# Steps after which procgen's Game::step forces done (`cur_time >= timeout`).
# From each game's constructor in procgen's C++ source (default 1000 in
# Game::Game) and read back from the serialized state of the installed binary
# for every game and distribution mode (tests/procgen/test_env.py re-checks
# it); docs/procgen_env.md gives the evidence per game.
PROCGEN_TIME_LIMITS: Mapping[str, int] = MappingProxyType(
    {
        "bigfish": 6000,
        "bossfight": 4000,
        "caveflyer": 1000,
        "chaser": 1000,
        "climber": 1000,
        "coinrun": 1000,
        "dodgeball": 1000,
        "fruitbot": 1000,
        "heist": 1000,
        "jumper": 1000,
        "leaper": 500,
        "maze": 500,
        "miner": 1000,
        "ninja": 1000,
        "plunder": 4000,
        "starpilot": 1000,
    }
)
# jumper.cpp raises its timeout in memory mode only.
_MEMORY_MODE_TIME_LIMITS: Mapping[str, int] = MappingProxyType({"jumper": 2000})

# Which games accept which distribution_mode. procgen's C++ aborts the whole
# process (fassert) on a mode a game does not support, so check it here.
_ALL_GAMES = frozenset(PROCGEN_GAMES)
_DISTRIBUTION_MODES: Mapping[str, frozenset[str]] = MappingProxyType(
    {
        "easy": _ALL_GAMES,
        "hard": _ALL_GAMES,
        "extreme": frozenset({"chaser", "dodgeball", "leaper", "starpilot"}),
        "memory": frozenset({"caveflyer", "dodgeball", "heist", "jumper", "maze", "miner"}),
        # procgen.env.EXPLORATION_LEVEL_SEEDS: one fixed hard level per game.
        "exploration": frozenset(
            {"coinrun", "caveflyer", "leaper", "jumper", "maze", "heist", "climber", "ninja"}
        ),
    }
)

# The keyword options of procgen.ProcgenGym3Env / BaseProcgenEnv that are
# passed through, with procgen's own defaults. Left out: `num` (always 1 here),
# `debug` (the prebuilt library asserts it is False) and `render_mode` (handled
# by this wrapper). One default differs on purpose: procgen starts 4 stepping
# threads per env; with num=1 they only add hand-off latency (3x slower
# measured), so the default here is 0 (step in the calling thread).
_PROCGEN_BOOL_OPTIONS: Mapping[str, bool] = MappingProxyType(
    {
        "center_agent": True,
        "use_backgrounds": True,
        "use_monochrome_assets": False,
        "restrict_themes": False,
        "use_generated_assets": False,
        "paint_vel_info": False,
        "use_sequential_levels": False,
    }
)
_PROCGEN_INT_OPTIONS: Mapping[str, int] = MappingProxyType(
    {"num_levels": 0, "start_level": 0, "debug_mode": 0, "num_threads": 0}
)
_DEFAULT_DISTRIBUTION_MODE = "hard"

_INT32_MAX = 2**31 - 1
_RENDER_MODES = ("rgb_array",)
_LEVEL_SPLITS = ("train", "test")
_OTHER_KEYS = (
    "env_name",
    "distribution_mode",
    "rand_seed",
    "resource_root",
    "render_mode",
    "level_split",
    "test_num_levels",
    "num_envs",
)
_ALLOWED_KEYS: tuple[str, ...] = tuple(
    sorted((*_PROCGEN_BOOL_OPTIONS, *_PROCGEN_INT_OPTIONS, *_OTHER_KEYS))
)

# procgen's action -1 ends the episode (running one step with the game's
# default action) and starts the next level of its sequence: the only way to
# abandon an episode, since gym3 has no reset call.
_FORCE_RESET_ACTION = np.array([-1], dtype=np.int32)


def procgen_time_limit(env_name: str, distribution_mode: str = _DEFAULT_DISTRIBUTION_MODE) -> int:
    """Return the episode step limit of a game in a distribution mode."""
    if distribution_mode == "memory" and env_name in _MEMORY_MODE_TIME_LIMITS:
        return _MEMORY_MODE_TIME_LIMITS[env_name]
    return PROCGEN_TIME_LIMITS[env_name]


@dataclass(frozen=True)
class _Settings:
    """A validated env config: what to pass to procgen, and what the wrapper needs."""

    env_name: str
    procgen_kwargs: Mapping[str, Any]  # everything for ProcgenGym3Env except num, rand_seed
    rand_seed: int | None
    render_mode: str | None
    time_limit: int
    num_envs: int | None


def _check_int(config: Mapping[str, Any], key: str, default: int, low: int) -> int:
    value = config.get(key, default)
    if not is_int(value) or not low <= value <= _INT32_MAX:
        raise ValueError(
            f"ProcGen env_config[{key!r}] must be an integer in [{low}, {_INT32_MAX}], got {value!r}"
        )
    return int(value)


def _choice(config: Mapping[str, Any], key: str, allowed: Sequence[Any], default: Any) -> Any:
    value = config.get(key, default)
    if value not in allowed:
        raise ValueError(
            f"ProcGen env_config[{key!r}]={value!r} is not allowed; allowed: {list(allowed)}"
        )
    return value


def _rllib_salt(config: Mapping[str, Any]) -> tuple[int, ...]:
    """Worker/vector index of an RLlib EnvContext (a dict with attributes), else ()."""
    if hasattr(config, "worker_index"):
        return (int(config.worker_index or 0), int(getattr(config, "vector_index", 0) or 0))
    return ()


def _derive_seeds(entropy: Sequence[int], n: int) -> list[int]:
    """Return n distinct procgen rand_seeds, a deterministic function of entropy.

    Distinct seeds give distinct level sequences; drawing them without
    replacement from a SeedSequence keeps them uncorrelated across nearby
    entropies (seed s and s+1 of two env runners share no sub-env seed).
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(e) for e in entropy]))
    return [int(s) for s in rng.choice(_INT32_MAX + 1, size=n, replace=False)]


def _level_range(config: Mapping[str, Any], exploration: bool) -> dict[str, int]:
    """Return procgen's num_levels/start_level after applying `level_split`."""
    if exploration:
        # procgen fixes the level of exploration mode itself and asserts that
        # num_levels/start_level are not given.
        given = [
            k
            for k in ("num_levels", "start_level", "level_split", "test_num_levels")
            if k in config
        ]
        if given:
            raise ValueError(
                f"ProcGen distribution_mode='exploration' plays one fixed level; "
                f"remove env_config keys {given}"
            )
        return {}
    num_levels = _check_int(config, "num_levels", _PROCGEN_INT_OPTIONS["num_levels"], 0)
    start_level = _check_int(config, "start_level", _PROCGEN_INT_OPTIONS["start_level"], 0)
    if start_level + num_levels > _INT32_MAX:
        raise ValueError(
            f"ProcGen env_config start_level + num_levels must be <= {_INT32_MAX}, "
            f"got start_level={start_level}, num_levels={num_levels}"
        )
    split = _choice(config, "level_split", (None, *_LEVEL_SPLITS), None)
    if split != "test" and "test_num_levels" in config:
        raise ValueError(
            "ProcGen env_config['test_num_levels'] is only used with level_split='test', "
            f"got level_split={split!r}"
        )
    if split is None or split == "train":
        if split == "train" and num_levels == 0:
            raise ValueError(
                "ProcGen env_config['level_split']='train' needs num_levels > 0 "
                "(num_levels=0 means all levels, leaving none unseen)"
            )
        return {"num_levels": num_levels, "start_level": start_level}
    if num_levels == 0:
        raise ValueError(
            "ProcGen env_config['level_split']='test' needs the training num_levels > 0 "
            "(num_levels=0 means all levels, leaving none unseen)"
        )
    # procgen ignores start_level when num_levels == 0 (seeds in [0, 2**31-1)),
    # which would overlap the training block, so "all levels above the training
    # block" is the finite block that ends at INT32_MAX.
    test_start = start_level + num_levels
    test_num_levels = _check_int(config, "test_num_levels", 0, 0) or _INT32_MAX - test_start
    if test_start + test_num_levels > _INT32_MAX or test_num_levels == 0:
        raise ValueError(
            f"ProcGen test levels [{test_start}, {test_start + test_num_levels}) must be a "
            f"non-empty block ending at most at {_INT32_MAX}; lower test_num_levels"
        )
    return {"num_levels": test_num_levels, "start_level": test_start}


def _parse_config(config: Mapping[str, Any] | None) -> _Settings:
    """Validate an env config; raise ValueError naming the bad key and what is allowed."""
    config = {} if config is None else config
    name = config.get("env_name")
    if isinstance(name, str) and name not in _ALL_GAMES:
        raise ValueError(
            f"env_name {name!r} is not allowed (not a ProcGen game)"
            f"{suggestion(name, PROCGEN_GAMES)} Allowed: {', '.join(PROCGEN_GAMES)}"
        )
    unknown = sorted(str(k) for k in config if k not in _ALLOWED_KEYS)
    if unknown:
        raise ValueError(
            f"Unknown ProcGen env_config key(s) {unknown}; allowed keys: {list(_ALLOWED_KEYS)}"
        )
    if "env_name" not in config:
        raise ValueError(f"ProcGen env_config needs 'env_name', one of {list(PROCGEN_GAMES)}")
    env_name = _choice(config, "env_name", PROCGEN_GAMES, None)
    mode = config.get("distribution_mode", _DEFAULT_DISTRIBUTION_MODE)
    if not isinstance(mode, str) or env_name not in _DISTRIBUTION_MODES.get(mode, ()):
        allowed_modes = [m for m, games in _DISTRIBUTION_MODES.items() if env_name in games]
        raise ValueError(
            f"ProcGen env_config['distribution_mode']={mode!r} is not allowed for "
            f"env_name={env_name!r}; allowed: {allowed_modes}"
        )
    kwargs: dict[str, Any] = {"env_name": env_name, "distribution_mode": mode}
    for key, default in _PROCGEN_BOOL_OPTIONS.items():
        value = config.get(key, default)
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"ProcGen env_config[{key!r}] must be a bool, got {value!r}")
        kwargs[key] = bool(value)
    kwargs["debug_mode"] = _check_int(config, "debug_mode", _PROCGEN_INT_OPTIONS["debug_mode"], 0)
    kwargs["num_threads"] = _check_int(
        config, "num_threads", _PROCGEN_INT_OPTIONS["num_threads"], 0
    )
    if "resource_root" in config:
        if not isinstance(config["resource_root"], str):
            raise ValueError(
                f"ProcGen env_config['resource_root'] must be a path string, "
                f"got {config['resource_root']!r}"
            )
        kwargs["resource_root"] = config["resource_root"]
    kwargs.update(_level_range(config, exploration=mode == "exploration"))

    rand_seed = config.get("rand_seed")
    if rand_seed is not None:
        rand_seed = _check_int(config, "rand_seed", 0, 0)
    num_envs = config.get("num_envs")
    if num_envs is not None:
        num_envs = _check_int(config, "num_envs", 1, 1)
    return _Settings(
        env_name=env_name,
        procgen_kwargs=MappingProxyType(kwargs),
        rand_seed=rand_seed,
        render_mode=_choice(config, "render_mode", (None, *_RENDER_MODES), None),
        # exploration mode runs procgen's hard mode on a fixed level.
        time_limit=procgen_time_limit(env_name, "hard" if mode == "exploration" else mode),
        num_envs=num_envs,
    )


@functools.cache
def _procgen_gym3_env_class() -> Callable[..., Any]:
    """Import procgen on first use, keeping `import dve_rllib.procgen.env` light.

    procgen's package __init__ registers ids with the legacy `gym`, which
    prints an "unmaintained" notice on stderr at import in every process (every
    Ray worker). Nothing here uses `gym`, so that one import is silenced;
    import errors still raise.
    """
    with contextlib.redirect_stderr(io.StringIO()):
        from procgen import ProcgenGym3Env
    return ProcgenGym3Env


def _new_gym3_env(**kwargs: Any) -> Any:
    """Create a ``ProcgenGym3Env(num=1, **kwargs)`` that is safe to garbage-collect.

    gym3's ``CEnv.__del__`` calls ``close()``, whose first use of
    ``libenv_close`` makes cffi build that accessor under the FFI lock that all
    procgen envs share (a non-reentrant lock). If the cyclic GC finalises an
    unclosed env while cffi holds that lock building another env's accessors,
    the thread deadlocks (seen when a failed test's traceback kept envs
    alive). Resolving the accessor now makes every later ``close()`` lock-free.
    """
    game = _procgen_gym3_env_class()(num=1, **kwargs)
    game._c_lib.libenv_close  # noqa: B018 (resolve the cffi accessor now)
    return game


class ProcgenEnv(gym.Env[np.ndarray, np.int64]):
    """One ProcGen game as an exact gymnasium env (see the module docstring).

    Config keys (a dict or an RLlib EnvContext): ``env_name`` (required, one of
    ``PROCGEN_GAMES``), ``num_levels`` (0 = unlimited), ``start_level``,
    ``distribution_mode`` (procgen's default "hard"), the procgen options
    ``center_agent``, ``use_backgrounds``, ``use_monochrome_assets``,
    ``restrict_themes``, ``use_generated_assets``, ``paint_vel_info``,
    ``use_sequential_levels``, ``debug_mode``, ``num_threads`` (default 0 here),
    ``resource_root``, ``rand_seed``; ``render_mode`` (None or "rgb_array");
    ``level_split`` ("train"/"test") with ``test_num_levels`` (see
    ``evaluation_env_config``); ``num_envs`` is accepted and ignored (RLlib
    adds it for vector entry points). Any other key raises ValueError.

    Seeding: a plain-dict ``rand_seed`` is procgen's ``rand_seed`` verbatim (the
    level sequence equals a raw ``ProcgenGym3Env`` with that seed). With an
    RLlib EnvContext it is mixed with ``worker_index``/``vector_index`` so env
    runners do not replay identical level sequences. Without it procgen draws
    a random one. ``reset(seed=s)`` recreates the game with ``rand_seed =
    s % 2**31``, so ``reset(seed=s)`` equals a fresh env with ``rand_seed=s``.
    The attribute ``rand_seed`` holds the seed in use (None: procgen's own).

    With ``use_sequential_levels`` an episode spans levels: ``level_seed``
    changes inside the episode when a level is solved, and the time limit
    counts per level, as in procgen.
    """

    metadata: dict[str, Any] = {"render_modes": list(_RENDER_MODES), "render_fps": 15}

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        self._settings = _parse_config(config)
        # gymnasium's SyncVectorEnv writes into its sub-env's metadata; keep that
        # off the class attribute shared by every ProcgenEnv.
        self.metadata = dict(type(self).metadata)
        self.render_mode = self._settings.render_mode
        self.observation_space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(15)
        self.env_name = self._settings.env_name
        self.time_limit = self._settings.time_limit
        rand_seed = self._settings.rand_seed
        salt = _rllib_salt(config) if config is not None else ()
        if rand_seed is not None and salt:
            rand_seed = _derive_seeds((rand_seed, *salt), 1)[0]
        self._game = self._make_game(rand_seed)
        self._obs = self._current_frame()
        self._episode_steps = 0  # steps since procgen last (re)started a level
        self._in_episode = False  # steps were taken since the last reset()/done
        self._needs_reset = True

    def _make_game(self, rand_seed: int | None) -> Any:
        """Create the single gym3 env; rand_seed fixes its level sequence."""
        self.rand_seed = rand_seed
        return _new_gym3_env(rand_seed=rand_seed, **self._settings.procgen_kwargs)

    def _current_frame(self) -> np.ndarray:
        _, obs, _ = self._game.observe()
        return obs["rgb"][0]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode without consuming an action; ``options`` are unused.

        After a done step (or on a fresh env) this is the frame procgen already
        shows. Mid-episode, the running episode is abandoned with procgen's
        forced reset and the next level of the sequence starts.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._game.close()
            self._game = self._make_game(seed % (_INT32_MAX + 1))
        elif self._in_episode:
            self._game.act(_FORCE_RESET_ACTION)
        self._obs = self._current_frame()
        self._episode_steps = 0
        self._in_episode = False
        self._needs_reset = False
        return self._obs, {"level_seed": int(self._game.get_info()[0]["level_seed"])}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Play one step; on the done step return the finished episode's last frame."""
        if self._needs_reset:
            raise RuntimeError("ProcgenEnv.step() called before reset() (or after a done step)")
        if not self.action_space.contains(action):
            # procgen reads -1 as "force a reset" and other values as odd moves.
            raise ValueError(f"ProcgenEnv action must be in Discrete(15), got {action!r}")
        self._game.act(np.array([action], dtype=np.int32))
        reward, obs, first = self._game.observe()
        raw_info = self._game.get_info()[0]
        self._episode_steps += 1
        # gym3 reports the level this step was played in as prev_level_seed;
        # its level_seed is the level procgen continues with.
        info: dict[str, Any] = {"level_seed": int(raw_info["prev_level_seed"])}
        level_complete = bool(raw_info["prev_level_complete"])
        if not first[0]:
            if level_complete:  # use_sequential_levels: next level, same episode
                self._episode_steps = 0
            self._obs = obs["rgb"][0]
            self._in_episode = True
            return self._obs, float(reward[0]), False, False, info
        # Game::step forces done once cur_time reaches the timeout; a game that
        # itself ends (loses) on exactly that step is indistinguishable and is
        # reported as truncated too.
        truncated = not level_complete and self._episode_steps >= self.time_limit
        info["prev_level_complete"] = level_complete
        self._in_episode = False
        self._needs_reset = True
        return self._obs, float(reward[0]), not truncated, truncated, info

    def render(self) -> np.ndarray | None:
        """Return the frame currently shown (64x64 RGB) when render_mode is "rgb_array"."""
        return self._obs.copy() if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        """Free the C game."""
        self._game.close()
        super().close()


class ProcgenVectorEnv(SyncVectorEnv):
    """``num_envs`` exact ProcGen envs with gymnasium's NEXT_STEP autoreset.

    N separate ``ProcgenGym3Env(num=1)`` (one per ``ProcgenEnv``) because one
    gym3 env with num=N cannot pause a sub-env for the reset step. After a
    sub-env is done, the next ``step()`` ignores its action and returns its
    reset observation with reward 0 and terminated = truncated = False;
    infos are dicts of arrays with ``_key`` masks (``level_seed`` every step,
    ``prev_level_complete`` on done steps), exactly as ``SyncVectorEnv``.

    Seeding: sub-env ``i`` gets the distinct rand_seed ``self.rand_seeds[i]``,
    drawn deterministically from the config's ``rand_seed`` (a random one when
    absent) and, for an RLlib EnvContext, its ``worker_index``/``vector_index``.
    ``reset(seed=s)`` recreates every sub-env from seeds derived from ``s``
    alone (a list of seeds is used as given, one per sub-env).
    """

    def __init__(self, config: Mapping[str, Any]) -> None:
        settings = _parse_config(config)
        if settings.num_envs is None:
            raise ValueError("ProcgenVectorEnv needs env_config['num_envs'] (an integer >= 1)")
        base = settings.rand_seed
        if base is None:
            base = random.SystemRandom().randint(0, _INT32_MAX)
        self._num_sub_envs = settings.num_envs
        seeds = _derive_seeds((base, *_rllib_salt(config)), settings.num_envs)
        env_config = {k: v for k, v in config.items() if k != "num_envs"}
        super().__init__(
            [functools.partial(ProcgenEnv, {**env_config, "rand_seed": s}) for s in seeds],
            autoreset_mode=AutoresetMode.NEXT_STEP,  # also sets metadata["autoreset_mode"]
        )

    @property
    def rand_seeds(self) -> tuple[int | None, ...]:
        """The procgen rand_seed of each sub-env (what fixes its level sequence)."""
        return tuple(env.unwrapped.rand_seed for env in self.envs)

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all sub-envs; an int seed becomes num_envs distinct derived seeds.

        gymnasium's convention (seed + i per sub-env) would make env runner w's
        sub-env i+1 replay runner w+1's sub-env i, since RLlib seeds runners
        with seed + worker_index.
        """
        if isinstance(seed, int | np.integer):
            if seed < 0:
                raise ValueError(f"ProcgenVectorEnv.reset seed must be >= 0, got {seed}")
            seed = _derive_seeds((int(seed),), self._num_sub_envs)
        return super().reset(seed=seed, options=options)


def make_procgen(config: Mapping[str, Any]) -> ProcgenEnv | ProcgenVectorEnv:
    """RLlib env creator: the vector env when ``num_envs`` is in config, else one env.

    RLlib calls it with ``env_ctx | {"num_envs": N}`` for
    ``gym_env_vectorize_mode="vector_entry_point"``.
    """
    return ProcgenVectorEnv(config) if "num_envs" in config else ProcgenEnv(config)


def check_procgen_config(config: Mapping[str, Any] | None) -> str:
    """Validates an env config as the env will (ValueError naming key and allowed); its game."""
    return _parse_config(config).env_name


def evaluation_env_config(train_env_config: Mapping[str, Any]) -> dict[str, Any]:
    """Return the env config of the unseen test levels for a training env config.

    The test levels are the block right above the training levels,
    ``[start_level + num_levels, start_level + num_levels + test_num_levels)``
    (``test_num_levels`` 0 or absent: every seed from there up to 2**31-1, excluded), so they never
    overlap ``[start_level, start_level + num_levels)``. Use the whole dict as
    ``config.evaluation(evaluation_config={"env_config": ...})`` (RLlib merges
    it over the training env_config key by key, so the whole dict leaves no
    training key behind).
    """
    config = {k: v for k, v in train_env_config.items() if k != "level_split"}
    config["level_split"] = "test"
    _parse_config(config)
    return config

"""The tuned examples are current, valid, and carry the paper's settings."""

from pathlib import Path

import pytest

from dve_rllib import experiments, options, variants
from dve_rllib.navigation import task
from dve_rllib.tuned_examples import EXAMPLES_DIR, example_names, example_path, generate

TUNED = Path(__file__).resolve().parents[1] / "tuned_examples"

YAMLS = sorted(TUNED.glob("*.yaml"))


def test_generated_files_are_current():
    assert generate.stale_files() == [], "stale: run rllib example generate"


def test_rllib_example_generate_writes_and_checks(tmp_path):
    from dve_rllib.cli.main import main

    assert main(["example", "generate", "--check"]) == 0
    # Into another folder: everything is written there, then current.
    assert generate.stale_files(tmp_path) == list(generate.all_files())
    assert generate.write_files(tmp_path) and generate.stale_files(tmp_path) == []
    (tmp_path / "coinrun_short.yaml").write_text("# edited\n")
    assert generate.stale_files(tmp_path) == ["coinrun_short.yaml"]


def test_every_game_has_its_three_variants():
    names = {p.name for p in YAMLS}
    for game in variants.PAPER_GAMES:
        for kind in variants.VARIANT_SLUGS:
            assert f"{game}_{kind}.yaml" in names


@pytest.mark.parametrize("path", YAMLS, ids=[p.name for p in YAMLS])
def test_each_file_passes_the_cli_validation(path, tmp_path, monkeypatch):
    # The same checks `rllib train file` runs before starting Ray (keys,
    # types, the algorithm's own validate(), the env_config), run where the
    # SAVN examples' relative data_dir exists, as in a checkout with the data.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "thor_offline_data").mkdir(parents=True)
    for spec in experiments.load(path):
        prepared = experiments.prepare(spec)
        data_dir = prepared.algo_config.env_config.get("data_dir")
        assert data_dir is None or data_dir == str(tmp_path / "data" / "thor_offline_data")


def test_a_savn_example_without_its_data_is_refused_naming_the_users_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    [spec] = experiments.load(TUNED / "ai2thor_a3c.yaml")
    with pytest.raises(experiments.ExperimentError) as raised:
        experiments.prepare(spec)
    assert f"'{tmp_path}/data/thor_offline_data' does not exist" in str(raised.value)


def _config(name):
    [spec] = experiments.load(TUNED / name)
    return spec.config


@pytest.mark.parametrize("game", variants.PAPER_GAMES)
def test_paper_settings_and_class_schedules(game):
    ppo, dve, sparse = (_config(f"{game}_{kind}.yaml") for kind in ("ppo", "dve", "sparse_dve"))
    for config in (ppo, dve, sparse):
        assert config["env_config"]["distribution_mode"] == "hard"
        assert config["env_config"]["num_levels"] == 500
        assert config["evaluation_config"]["env_config"]["level_split"] == "test"
        assert config["gamma"] == 0.999 and config["lambda"] == 0.95 and config["lr"] == 5e-4
        # ppo2's details, not RLlib's PPO defaults.
        assert config["value_clipping"] == "ppo2" and config["reward_normalization"] is True
        assert config["use_kl_loss"] is False and config["adam_epsilon"] == 1e-5
        assert config["advantage_normalization"] == "minibatch"
        assert "vf_clip_param" not in config  # RLlib's clamp, unused with ppo2 clipping
    assert ppo["dve_value_head"] == "scalar" and ppo["dve_cc_schedule"] == "off"
    assert dve["dve_value_head"] == "dve" and dve["dve_cc_schedule"] == "off"
    assert (sparse["dve_k1"], sparse["dve_k2"]) == (0.1, 1.0)
    if game in variants.CLASS_1_GAMES:
        # Measured: "always" collapsed the attention and the policy; class 1 waits
        # for the plateau of the episode length (not before 10M env steps).
        assert sparse["dve_cc_schedule"] == "plateau"
        assert sparse["dve_plateau_min_env_steps"] == 10_000_000
        assert sparse["dve_plateau_window_env_steps"] == 5_000_000
    else:
        assert sparse["dve_cc_schedule"] == "after"
        assert sparse["dve_cc_after_env_steps"] == 50_000_000


def test_the_top_level_folder_is_the_shipped_package_data():
    # `rllib train file tuned_examples/X.yaml` in a checkout and
    # `rllib example get X` after a wheel install read the same files.
    assert TUNED.resolve() == EXAMPLES_DIR
    assert set(example_names()) == {p.stem for p in YAMLS}
    assert (
        example_path("plunder_dve")
        == example_path("plunder_dve.yaml")
        == TUNED.resolve() / "plunder_dve.yaml"
    )


def test_an_unknown_example_name_suggests_the_close_ones():
    with pytest.raises(KeyError, match="plunder_dve"):
        example_path("plunder_dev")


def test_the_k1_k2_search_switches_cc_on_before_ashas_first_cut():
    [spec] = experiments.load(TUNED / "coinrun_k1_k2_search.yaml")
    config = spec.config
    assert config["dve_cc_schedule"] == "after"
    assert set(config["dve_k1"]) == {"loguniform"} and set(config["dve_k2"]) == {"choice"}
    scheduler_name, scheduler_args = spec.scheduler
    assert scheduler_args["grace_period"] > config["dve_cc_after_env_steps"]
    assert not any(key.startswith("dve_plateau_") for key in config)


@pytest.mark.parametrize("prefix", ["ai2thor", "miniworld_nav"])
def test_navigation_examples_carry_savns_a3c_setting(prefix):
    a3c, dynamic = (_config(f"{prefix}_{kind}.yaml") for kind in ("a3c", "dve_a3c"))
    for config in (a3c, dynamic):
        for key, value in variants.SAVN_A3C.items():
            assert config[key] == value, key
        assert config["num_env_runners"] == variants.SAVN_WORKERS == 12
        assert config["model_config"]["lstm_cell_size"] == 512
        assert config["env_config"]["split"] == "train"
        assert config["evaluation_config"]["env_config"]["split"] == "val"
        assert config["callbacks"].endswith("NavigationMetrics")
    assert a3c["dve_value_head"] == "scalar" and a3c["dve_cc_schedule"] == "off"
    assert dynamic["dve_value_head"] == "dve" and dynamic["dve_cc_schedule"] == "always"
    differing = {k for k in a3c.keys() | dynamic.keys() if a3c.get(k) != dynamic.get(k)}
    assert differing <= {"dve_value_head", "dve_cc_schedule", "dve_num_heads", "dve_k1", "dve_k2"}
    if prefix == "ai2thor":
        assert a3c["env_config"]["backend"] == "savn_offline" and "data_dir" in a3c["env_config"]
    else:
        assert a3c["env_config"]["backend"] == "miniworld"


@pytest.mark.parametrize("prefix", ["ai2thor", "miniworld_nav"])
def test_savn_examples_are_the_a3c_ones_with_savns_adaptation(prefix):
    # The paper: "non-adaptive and self-adapting (SAVN) A3C models ... we then modify
    # the critic network ... for both baselines": each SAVN row is its A3C row's
    # setting on the SAVN algorithm with SAVN's inner steps, one update per episode.
    for a3c_kind, savn_kind in (("a3c", "savn"), ("dve_a3c", "dynamic_savn")):
        [a3c] = experiments.load(TUNED / f"{prefix}_{a3c_kind}.yaml")
        [savn] = experiments.load(TUNED / f"{prefix}_{savn_kind}.yaml")
        assert (a3c.run, savn.run) == ("DVEIMPALA", "SAVN")
        assert savn.stop == a3c.stop
        config = savn.config
        for key, value in options.SAVN_DEFAULTS.items():
            assert config[key] == value, key
        assert (config["savn_inner_lr"], config["savn_window_steps"]) == (1e-4, 6)
        assert config["savn_max_inner_steps"] == 4  # SAVN's gradient_limit
        # Whole training episodes of at most 30 steps, and IMPALA's bootstrap step.
        assert config["rollout_fragment_length"] == task.TRAIN_MAX_EPISODE_STEPS == 30
        assert config["model_config"]["max_seq_len"] == 31
        assert config["train_batch_size_per_learner"] == 12 * 30
        sampling = {"rollout_fragment_length", "train_batch_size_per_learner", "model_config"}
        differing = {
            k for k in a3c.config.keys() | config.keys() if a3c.config.get(k) != config.get(k)
        }
        assert differing == sampling | set(options.SAVN_DEFAULTS)
        assert (
            config["model_config"]["lstm_cell_size"] == a3c.config["model_config"]["lstm_cell_size"]
        )


def _grid_points(config):
    """Every concrete config of a config whose grid_search values sit at top level or one below."""
    points = [{}]
    for key, value in config.items():
        if isinstance(value, dict) and "grid_search" in value:
            points = [{**p, key: v} for p in points for v in value["grid_search"]]
        elif isinstance(value, dict) and any(
            isinstance(v, dict) and "grid_search" in v for v in value.values()
        ):
            inner = _grid_points(value)
            points = [{**p, key: v} for p in points for v in inner]
        else:
            points = [{**p, key: value} for p in points]
    return points


def test_table1_yaml_is_every_game_variant_and_seed_at_the_per_game_files_settings():
    cells = []
    for spec in experiments.load(TUNED / "table1.yaml"):
        for config in _grid_points(spec.config):
            game = config["env_config"]["env_name"]
            kind = variants.variant_of(config)
            cells.append((game, kind, config["seed"]))
            # The same run as the per-game file, but for the seed and the evaluation
            # env_config (the split only; RLlib merges it over the training one).
            single = _config(f"{game}_{kind}.yaml")
            assert {k: v for k, v in config.items() if k not in ("seed", "evaluation_config")} == {
                k: v for k, v in single.items() if k != "evaluation_config"
            }, (game, kind)
            assert config["evaluation_config"]["env_config"] == {"level_split": "test"}
            assert spec.stop == {"num_env_steps_sampled_lifetime": variants.PAPER_TOTAL_ENV_STEPS}
    expected = [
        (g, k, s)
        for g in variants.PAPER_GAMES
        for k in variants.VARIANT_SLUGS
        for s in generate.TABLE1_SEEDS
    ]
    assert sorted(cells) == sorted(expected) and len(cells) == len(set(cells)) == 96


def test_navigation_table_yaml_is_every_method_and_seed_at_the_ai2thor_files_settings():
    specs = experiments.load(TUNED / "navigation_table.yaml")
    assert [s.name for s in specs] == [
        "navtable-a3c",
        "navtable-dve-a3c",
        "navtable-savn",
        "navtable-dynamic-savn",
    ]
    for spec, method in zip(specs, ("a3c", "dve_a3c", "savn", "dynamic_savn"), strict=True):
        assert spec.config["seed"] == {"grid_search": list(generate.NAVIGATION_TABLE_SEEDS)}
        single = _config(f"ai2thor_{method}.yaml")
        assert {k: v for k, v in spec.config.items() if k != "seed"} == single

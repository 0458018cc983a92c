"""The table of variants: .dve() options (= YAML keys), class schedules and the inverse mapping."""

import pytest

from dve_rllib import variants
from dve_rllib.options import SCHEDULES


def test_games_split_into_the_papers_two_classes():
    assert len(variants.PAPER_GAMES) == 8
    assert set(variants.CLASS_1_GAMES).isdisjoint(variants.CLASS_2_GAMES)
    assert [variants.game_class(g) for g in ("coinrun", "plunder", "bigfish")] == [1, 2, None]


def test_options_of_each_variant():
    assert variants.dve_options("ppo") == {"dve_value_head": "scalar", "dve_cc_schedule": "off"}
    assert variants.dve_options("dve", dve_num_heads=4) == {
        "dve_value_head": "dve",
        "dve_num_heads": 4,
        "dve_cc_schedule": "off",
    }
    class_1 = variants.dve_options("sparse_dve", game="coinrun")
    class_2 = variants.dve_options("sparse_dve", game="plunder")
    assert class_1 == {
        "dve_value_head": "dve",
        "dve_num_heads": 3,
        "dve_k1": 0.1,
        "dve_k2": 1.0,
        **variants.CLASS_1_PLATEAU,
    }
    assert class_1["dve_cc_schedule"] == "plateau"
    assert class_1["dve_plateau_min_env_steps"] == 10_000_000
    assert class_2["dve_cc_schedule"] == "after"
    assert class_2["dve_cc_after_env_steps"] == 50_000_000
    custom = variants.dve_options("sparse_dve", schedule={"dve_cc_schedule": "always"})
    assert custom["dve_cc_schedule"] == "always" and "dve_plateau_min_env_steps" not in custom
    with pytest.raises(ValueError, match="unknown variant 'sparse'"):
        variants.dve_options("sparse")


@pytest.mark.parametrize("game", ["coinrun", "plunder", None])
@pytest.mark.parametrize("slug", variants.VARIANT_SLUGS)
def test_variant_of_inverts_the_options(slug, game):
    flat = variants.dve_options(slug, game=game)  # the options are the flat config keys
    assert variants.variant_of(flat) == slug


def test_variant_of_knows_every_schedule_that_switches_cc_on():
    on = [s for s in SCHEDULES if s != "off"]
    for schedule in on:
        assert (
            variants.variant_of({"dve_value_head": "dve", "dve_cc_schedule": schedule})
            == "sparse_dve"
        )
    assert variants.variant_of({"dve_value_head": "dve", "dve_cc_schedule": "sometimes"}) is None
    assert variants.variant_of({"lr": 1e-3}) is None


def test_options_are_accepted_by_the_config_builder():
    from dve_rllib import DVEPPOConfig

    for slug in variants.VARIANT_SLUGS:
        for game in (None, "plunder"):
            config = DVEPPOConfig().dve(**variants.dve_options(slug, game=game))
            assert variants.variant_of({k: v for k, v in config.to_dict().items()}) == slug


def test_the_paper_constants_are_the_options_defaults():
    from dve_rllib.options import DVE_DEFAULTS

    assert variants.PAPER_NUM_HEADS == DVE_DEFAULTS["dve_num_heads"]
    assert (variants.PAPER_K1, variants.PAPER_K2) == (
        DVE_DEFAULTS["dve_k1"],
        DVE_DEFAULTS["dve_k2"],
    )

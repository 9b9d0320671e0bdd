"""Config validation, presets and --set parsing: each error names the field and the fix."""

import pytest

from td3.agent.config import PRESETS, TD3Config, parse_overrides, preset
from td3.errors import ConfigError


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"tau": 1.5}, r"tau must be in \(0, 1\], got 1.5"),
        ({"tau": 0.0}, r"tau must be in \(0, 1\]"),
        ({"gamma": -0.1}, r"gamma must be in \[0, 1\]"),
        ({"gamma": 1.01}, r"gamma must be in \[0, 1\]"),
        ({"batch_size": 512, "buffer_size": 100}, r"batch_size \(512\) must be <= buffer_size \(100\)"),
        ({"policy_delay": 0}, r"policy_delay must be >= 1"),
        ({"expl_noise": -0.1}, r"expl_noise must be >= 0"),
        ({"policy_noise": -0.2}, r"policy_noise must be >= 0"),
        ({"noise_clip": -1.0}, r"noise_clip must be >= 0"),
        ({"num_critics": 3}, r"num_critics must be 1 or 2"),
        ({"start_steps": 25e3}, r"start_steps must be an integer, got 25000.0"),
        ({"hidden_sizes": (0, 4)}, r"hidden_sizes must be positive"),
        ({"actor_lr": float("nan")}, r"actor_lr must be a finite number"),
        ({"matmul_dtype": "float16"}, r"matmul_dtype must be one of float32, bfloat16, auto, got 'float16'"),
        ({"matmul_dtype": 16}, r"matmul_dtype must be a string"),
        ({"update_every": 0}, r"update_every must be >= 1, got 0"),
        ({"overlap_updates": True}, r"overlap_updates needs rounds .*: set update_every > 1 too"),
        ({"update_every": 10, "overlap_updates": 1}, r"overlap_updates must be true or false, got 1"),
    ],
)
def test_invalid_settings_raise_with_the_fix(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        TD3Config(**changes)


def test_presets_match_the_spec() -> None:
    paper = preset("paper", "Ant-v5")
    assert (paper.hidden_sizes, paper.actor_lr, paper.critic_lr, paper.batch_size, paper.start_steps) == (
        (400, 300),
        1e-3,
        1e-3,
        100,
        10_000,
    )
    assert preset("paper", "InvertedPendulum-v5").start_steps == 1_000
    ddpg = preset("ddpg")
    assert (ddpg.num_critics, ddpg.policy_noise, ddpg.policy_delay) == (1, 0.0, 1)
    fuj = preset("fujimoto")
    assert fuj == TD3Config()
    assert (fuj.hidden_sizes, fuj.batch_size, fuj.start_steps, fuj.tau, fuj.gamma) == (
        (256, 256),
        256,
        25_000,
        0.005,
        0.99,
    )
    assert preset("no-cdq").num_critics == 1 and preset("no-tps").policy_noise == 0.0
    assert preset("no-dp").policy_delay == 1
    assert set(PRESETS) == {
        "fujimoto",
        "paper",
        "ddpg",
        "no-cdq",
        "no-tps",
        "no-dp",
        "td7",
        "her",
        "her-ddpg",
        "fast",
        "fast-cpu",
    }
    with pytest.raises(ConfigError, match="unknown preset 'td4'; choose one of fujimoto"):
        preset("td4")


def test_overrides_parse_to_the_field_types() -> None:
    values = parse_overrides(["tau=0.01", "batch_size=128", "hidden_sizes=64,64", "start_steps=1_000"])
    assert values == {"tau": 0.01, "batch_size": 128, "hidden_sizes": (64, 64), "start_steps": 1000}
    assert preset("paper", None, **values).hidden_sizes == (64, 64)
    values = parse_overrides(["update_every=10", "overlap_updates=true"])
    assert values == {"update_every": 10, "overlap_updates": True}
    assert parse_overrides(["overlap_updates=No"]) == {"overlap_updates": False}


@pytest.mark.parametrize(
    ("pair", "message"),
    [
        ("tua=0.1", r"unknown config field 'tua'; did you mean 'tau'\?"),
        ("batch_size=big", r"batch_size must be an integer, got 'big'"),
        ("tau=fast", r"tau must be a number, got 'fast'"),
        ("hidden_sizes=a,b", r"hidden_sizes must be a comma-separated list of integers"),
        ("overlap_updates=maybe", r"overlap_updates must be true or false, got 'maybe'"),
        ("tau", r"--set expects field=value"),
    ],
)
def test_bad_overrides(pair: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_overrides([pair])


def test_config_round_trips_through_a_dict() -> None:
    config = preset("paper", "Ant-v5")
    assert TD3Config.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="unknown config field"):
        TD3Config.from_dict({**config.to_dict(), "bogus": 1})

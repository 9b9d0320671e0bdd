"""Env making: action rescaling to asymmetric bounds, unsupported spaces, unknown ids."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import RescaleAction
from toy_envs import RecordingEnv, SpaceEnv

from td3.envs.make import make_env
from td3.errors import EnvError

BOX = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def test_actions_map_affinely_to_asymmetric_bounds() -> None:
    base = RecordingEnv(low=(-1.0, 0.0), high=(3.0, 0.5))
    env = make_env(base)
    env.reset(seed=0)
    for a in ([-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [0.5, -0.5]):
        env.step(np.asarray(a, np.float32))
    # low + (a + 1) / 2 * (high - low), by hand:
    expected = [[-1.0, 0.0], [3.0, 0.5], [1.0, 0.25], [2.0, 0.125]]
    np.testing.assert_allclose(np.asarray(base.received), expected, rtol=1e-6)


def test_actions_in_unit_bounds_reach_the_env_unchanged() -> None:
    base = RecordingEnv(low=(-1.0, -1.0), high=(1.0, 1.0))
    env = make_env(base)
    env.reset(seed=0)
    sent = [np.asarray(a, np.float32) for a in ([-1.0, 1.0], [1e-30, -3e-8], [0.1, -0.7])]
    for a in sent:
        env.step(a)
    assert env.action_space == base.action_space
    np.testing.assert_array_equal(np.asarray(base.received), np.asarray(sent, np.float64))  # same bits
    assert not isinstance(env, RescaleAction)  # the identity map is skipped: ~60 us a step on MuJoCo


@pytest.mark.parametrize(
    ("obs_space", "act_space", "message"),
    [
        (BOX, gym.spaces.Discrete(3), r"action space is Discrete; td3 needs a continuous Box"),
        (BOX, gym.spaces.MultiDiscrete([2, 3]), r"action space is MultiDiscrete"),
        (BOX, gym.spaces.Dict({"a": BOX}), r"action space is Dict"),
        (BOX, gym.spaces.Tuple((BOX, BOX)), r"action space is Tuple"),
        (gym.spaces.Discrete(4), BOX, r"observation space is Discrete; td3 needs a Box"),
        (gym.spaces.Dict({"o": gym.spaces.Dict({"p": BOX})}), BOX, r"observation key 'o' is a nested Dict"),
        (gym.spaces.Dict({}), BOX, r"the observation space is an empty Dict"),
        (gym.spaces.Tuple((BOX,)), BOX, r"observation space is Tuple"),
        (gym.spaces.MultiDiscrete([3]), BOX, r"observation space is MultiDiscrete"),
        (BOX, gym.spaces.Box(-np.inf, np.inf, (2,), np.float32), r"action bounds must be finite"),
        (BOX, "nan-low", r"action bounds must be finite"),
    ],
)
def test_unsupported_spaces_raise(obs_space, act_space, message: str) -> None:
    if act_space == "nan-low":  # gymnasium refuses NaN in the constructor; a user can still set one later
        act_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        act_space.low[1] = np.nan
    with pytest.raises(EnvError, match=message):
        make_env(SpaceEnv(obs_space, act_space))


def test_unknown_env_id_suggests_close_names() -> None:
    with pytest.raises(EnvError, match=r"unknown env id 'Pendulm-v1'; did you mean Pendulum-v1"):
        make_env("Pendulm-v1")
    with pytest.raises(EnvError, match=r"cannot make 'no_such_module:Thing-v0'"):
        make_env("no_such_module:Thing-v0")


def test_discrete_gymnasium_env_is_refused_by_id() -> None:
    with pytest.raises(EnvError, match="action space is Discrete"):
        make_env("CartPole-v1")


def test_factory_and_multi_dim_observations_are_accepted() -> None:
    env = make_env(lambda: SpaceEnv(gym.spaces.Box(-1, 1, (2, 3), np.float32), BOX))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6,)
    with pytest.raises(EnvError, match="factory returned int"):
        make_env(lambda: 3)

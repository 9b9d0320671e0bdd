"""The vectorized loop: auto-reset transitions by hand, the device ring, the bootstrap answer on a toy
env, recompiles, same seed same bits, and exact resume."""

from __future__ import annotations

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_toy_envs import ConstantEnv, CounterEnv, NanEnv

from td3 import checkpoint, vector
from td3.config import TD3Config
from td3.device_replay import DeviceReplay
from td3.errors import ConfigError, EnvError, NonFiniteError
from td3.jax_envs import AutoReset, strong
from td3.update import TD3, Batch


def toy_config(**changes) -> TD3Config:
    base = dict(
        hidden_sizes=(32, 32),
        actor_lr=1e-3,
        critic_lr=1e-3,
        batch_size=64,
        buffer_size=2000,
        start_steps=40,
        gamma=0.9,
        tau=0.1,
        num_envs=4,
        updates_per_step=2,
        log_every=400,
        eval_every=800,
        eval_episodes=2,
        checkpoint_every=0,
    )
    return TD3Config(**{**base, **changes})


# -- auto-reset ----------------------------------------------------------------------------------


def test_truncation_stores_the_true_final_observation_and_bootstraps() -> None:
    envs = AutoReset(CounterEnv(), num_envs=2, episode_length=3)
    state = envs.reset(jax.random.PRNGKey(0))
    starts = np.asarray(state.obs[:, 1])
    action = jnp.full((2, 1), 0.5)
    for t in range(1, 4):
        before = np.asarray(state.obs)
        state, tr, done = envs.step(state, action, jax.random.PRNGKey(t))
        np.testing.assert_array_equal(tr.obs, before)
        np.testing.assert_array_equal(tr.next_obs[:, 0], [t, t])  # the true s', also at the limit (t = 3)
        np.testing.assert_array_equal(tr.next_obs[:, 1], starts)
        np.testing.assert_array_equal(tr.reward, [0.5, 0.5])
        np.testing.assert_array_equal(tr.terminated, [0.0, 0.0])  # a time limit never cuts the target
        np.testing.assert_array_equal(done, [t == 3, t == 3])
    # After the limit: reset (counter 0, a new random start) and the step counter restarts.
    np.testing.assert_array_equal(state.obs[:, 0], [0.0, 0.0])
    np.testing.assert_array_equal(state.steps, [0, 0])
    assert not np.any(np.asarray(state.obs[:, 1]) == starts)


def test_termination_cuts_the_target_and_resets_only_that_env() -> None:
    envs = AutoReset(CounterEnv(terminate_at=2), num_envs=2, episode_length=5)
    state = envs.reset(jax.random.PRNGKey(0))
    # Desynchronise: env 1 is one step ahead.
    state = state.replace(
        inner=state.inner.replace(t=jnp.asarray([0, 1], jnp.int32)), steps=jnp.asarray([0, 1], jnp.int32)
    )
    state, tr, done = envs.step(state, jnp.zeros((2, 1)), jax.random.PRNGKey(1))
    np.testing.assert_array_equal(tr.terminated, [0.0, 1.0])
    np.testing.assert_array_equal(tr.next_obs[:, 0], [1.0, 2.0])
    np.testing.assert_array_equal(done, [False, True])
    np.testing.assert_array_equal(state.obs[:, 0], [1.0, 0.0])  # env 0 goes on, env 1 was reset
    np.testing.assert_array_equal(state.steps, [1, 0])


def test_time_limit_and_termination_on_the_same_step_is_a_termination() -> None:
    envs = AutoReset(CounterEnv(terminate_at=2), num_envs=1, episode_length=2)
    state = envs.reset(jax.random.PRNGKey(0))
    state, tr, _ = envs.step(state, jnp.zeros((1, 1)), jax.random.PRNGKey(1))
    state, tr, done = envs.step(state, jnp.zeros((1, 1)), jax.random.PRNGKey(2))
    assert tr.terminated.tolist() == [1.0] and done.tolist() == [True]


def test_weak_types_are_made_strong() -> None:
    assert jnp.asarray(1.0).weak_type
    assert not strong({"time": jnp.asarray(1.0)})["time"].weak_type


def test_non_jax_env_is_refused() -> None:
    with pytest.raises(EnvError, match="not a JAX env"):
        AutoReset(object(), num_envs=2, episode_length=3)


# -- the device ring -------------------------------------------------------------------------------


def _rows(values: list[float]) -> Batch:
    v = jnp.asarray(values, jnp.float32)
    return Batch(v[:, None], v[:, None], v, v[:, None] + 0.5, jnp.zeros_like(v))


def test_device_replay_wraps_and_samples_only_filled_rows() -> None:
    buf = DeviceReplay.create(5, 1, 1)
    buf = buf.add(_rows([1, 2, 3]))
    assert (int(buf.ptr), int(buf.size)) == (3, 3)
    sample = buf.sample(jax.random.PRNGKey(0), 200)
    assert set(np.asarray(sample.reward).tolist()) == {1.0, 2.0, 3.0}  # never an empty row
    np.testing.assert_array_equal(sample.next_obs[:, 0], sample.reward + 0.5)  # rows stay whole
    buf = buf.add(_rows([4, 5, 6]))  # 6 overwrites the oldest row (1)
    assert (int(buf.ptr), int(buf.size)) == (1, 5)
    np.testing.assert_array_equal(buf.reward, [6, 2, 3, 4, 5])
    with pytest.raises(ConfigError, match="num_envs"):
        buf.add(_rows([0.0] * 6))


# -- the loop ---------------------------------------------------------------------------------------


def _q(agent: TD3, critic, key: jax.Array) -> float:
    actions = jax.random.uniform(key, (16, agent.act_dim), minval=-1.0, maxval=1.0)
    return float(jnp.mean(agent.q1(critic, jnp.ones((16, agent.obs_dim)), actions)))


def _learn(env: ConstantEnv, episode_length: int, iterations: int) -> tuple[float, vector.Carry]:
    config = toy_config()
    agent = TD3(config, 3, 2)
    vec = vector.Vector(agent, AutoReset(env, config.num_envs, episode_length), config.eval_episodes)
    carry, _ = vector._chunk(vec, vec.init(0), iterations)
    return _q(agent, carry.train.critic, jax.random.PRNGKey(1)), carry


def test_truncation_bootstraps_to_the_infinite_horizon_value() -> None:
    """Reward 1, gamma 0.9, a time limit of 10 that the observation cannot see.

    Right (truncation bootstraps): Q = 1 / (1 - 0.9) = 10. Wrong (the limit cuts the target, as Playground's
    training wrapper does): Q = 1 / (1 - 0.9 * 0.9) = 5.26. The same env whose own ``done`` ends it after 10
    steps (a termination) is the wrong case made right, and must land there.
    """
    right, carry = _learn(ConstantEnv(), episode_length=10, iterations=800)
    # Updates once t > start_steps (40) and the buffer holds a batch (64 rows): iterations 16 to 800, 2 each.
    assert int(carry.t) == 3200 and int(carry.train.step) == 2 * (800 - 15)
    assert abs(right - 10.0) < 0.4, right
    cut, _ = _learn(ConstantEnv(terminate_at=10), episode_length=1000, iterations=800)
    assert abs(cut - 1 / (1 - 0.9 * 0.9)) < 0.4, cut


def test_chunks_compile_once_and_same_seed_gives_same_bits() -> None:
    config = toy_config()
    agent = TD3(config, 3, 2)
    env = ConstantEnv()
    vec = vector.Vector(agent, AutoReset(env, config.num_envs, 10), config.eval_episodes)
    traces = ConstantEnv.step_traces
    a = vec.init(0)
    for _ in range(3):
        a, log = vector._chunk(vec, a, 25)
    assert ConstantEnv.step_traces - traces == 1  # three chunks, one trace of the env's step
    b, _ = vector._chunk(vec, vec.init(0), 75)  # one longer chunk: the same iterations
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    # Each env's episode ends every 10 steps: at iterations 60 and 70 of the last chunk (51-75).
    assert log.done.shape == (25, 4) and int(log.done.sum()) == 4 * (75 // 10 - 50 // 10)
    np.testing.assert_array_equal(log.ep_return[log.done], 10.0)


def _eval_rows(run: Path) -> list[list[str]]:
    with open(run / "eval.csv") as f:
        return [row[:-1] for row in csv.reader(f)]  # all but wall_s


def test_resume_is_exact(tmp_path: Path) -> None:
    config = toy_config(checkpoint_every=800)
    env = ConstantEnv()
    whole = vector.train(env, config, steps=1600, out=tmp_path / "whole", episode_length=10, progress=False)
    half = vector.train(env, config, steps=800, out=tmp_path / "half", episode_length=10, progress=False)
    assert half.steps == 800
    resumed = vector.resume(tmp_path / "half", steps=1600, env=env, progress=False)
    assert resumed.steps == whole.steps == 1600
    a, _ = checkpoint.load(tmp_path / "whole" / "checkpoints")
    b, _ = checkpoint.load(tmp_path / "half" / "checkpoints")
    assert a.keys() == b.keys() == {"state", "vector"}
    for group in a:
        assert a[group].keys() == b[group].keys()
        for name in a[group]:
            np.testing.assert_array_equal(a[group][name], b[group][name], err_msg=f"{group}{name}")
    assert _eval_rows(tmp_path / "whole") == _eval_rows(tmp_path / "half")
    assert [r[0] for r in _eval_rows(tmp_path / "whole")] == ["step", "0", "800", "1600"]
    # An evaluation episode runs to the time limit of 10 steps, reward 1 each.
    assert float(_eval_rows(tmp_path / "whole")[-1][1]) == 10.0


def test_non_finite_observation_stops_the_run(tmp_path: Path) -> None:
    with pytest.raises(NonFiniteError, match="NaN or inf"):
        vector.train(NanEnv(nan_at=5), toy_config(), steps=800, out=tmp_path / "r", episode_length=10)


def test_vector_loop_refuses_classic_schedule_settings(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="update_every"):
        vector.train(ConstantEnv(), toy_config(update_every=4), steps=8, out=tmp_path, episode_length=10)
    with pytest.raises(EnvError, match="episode_length"):
        vector.train(ConstantEnv(), toy_config(), steps=8, out=tmp_path / "r")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(num_envs=0), "num_envs must be >= 1"),
        (dict(num_envs=300, buffer_size=256), "num_envs .* must be <= buffer_size"),
        (dict(updates_per_step=0), "updates_per_step must be >= 1"),
    ],
)
def test_config_validation(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        TD3Config(**changes)

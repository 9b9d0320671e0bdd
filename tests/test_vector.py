"""The vectorized loop: auto-reset transitions by hand, the device ring, the bootstrap answer on a toy
env, recompiles, same seed same bits, and exact resume."""

from __future__ import annotations

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_toy_envs import ConstantEnv, CounterEnv, NanEnv, ToyState, toy_config

from td3.agent.config import TD3Config
from td3.agent.device_replay import DeviceReplay
from td3.agent.update import TD3, Batch
from td3.envs.native import AutoReset, strong
from td3.errors import ConfigError, EnvError, NonFiniteError
from td3.store import checkpoint
from td3.training import vector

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
    buf = buf.add(_rows([1, 2, 3]), jnp.zeros(3))
    assert (int(buf.ptr), int(buf.size)) == (3, 3)
    sample = buf.sample(jax.random.PRNGKey(0), 200)
    assert set(np.asarray(sample.reward).tolist()) == {1.0, 2.0, 3.0}  # never an empty row
    np.testing.assert_array_equal(sample.next_obs[:, 0], sample.reward + 0.5)  # rows stay whole
    buf = buf.add(_rows([4, 5, 6]), jnp.zeros(3))  # 6 overwrites the oldest row (1)
    assert (int(buf.ptr), int(buf.size)) == (1, 5)
    np.testing.assert_array_equal(buf.reward, [6, 2, 3, 4, 5])
    with pytest.raises(ConfigError, match="num_envs"):
        buf.add(_rows([0.0] * 6), jnp.zeros(6))


# -- the loop ---------------------------------------------------------------------------------------


def _q(agent: TD3, critic, key: jax.Array) -> float:
    actions = jax.random.uniform(key, (16, agent.act_dim), minval=-1.0, maxval=1.0)
    return float(jnp.mean(agent.q1(critic, jnp.ones((16, agent.obs_dim)), actions)))


def _learn(env: ConstantEnv, episode_length: int, iterations: int, **changes) -> tuple[float, vector.Carry]:
    config = toy_config(**changes)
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


def test_n_step_returns_bootstrap_truncation_to_the_same_value() -> None:
    """With 3-step returns each target is (1 - 0.9^k) / (1 - 0.9) + 0.9^k Q for its own k (3, or fewer
    before the time limit): the fixed point is 10 again, and only if gamma^k uses the true k."""
    q, _ = _learn(ConstantEnv(), episode_length=10, iterations=400, n_step=3)
    assert abs(q - 10.0) < 0.4, q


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


def test_bad_steps_or_seed_are_refused_before_an_env_is_made() -> None:
    with pytest.raises(ConfigError, match="steps must be a positive integer, got 0"):
        vector.train(None, steps=0)
    with pytest.raises(ConfigError, match="seed must be a non-negative integer, got -1"):
        vector.train(None, steps=10, seed=-1)


class ModelEnv(ConstantEnv):
    """Resets as Playground's do when run op by op: an array the env holds on a device (its model) goes
    into the state, and one array fills two fields (PendulumSwingup's qacc and qacc_smooth)."""

    def __init__(self) -> None:
        super().__init__()
        self.model = jax.device_put(jnp.ones(self.obs_dim), jax.devices()[0])  # committed

    def reset(self, key: jax.Array) -> ToyState:
        start = jax.random.uniform(key, ())
        return ToyState(self.model * start, start, start, jnp.zeros((), jnp.int32))


def test_first_state_is_donated_to_one_compiled_chunk() -> None:
    """The first state comes from a compiled reset: op by op, the chunk refused it (one buffer donated
    twice) and, given committed and uncommitted arrays, compiled again for the committed state it returns."""
    envs = AutoReset(ModelEnv(), num_envs=2, episode_length=3)
    vec = vector.Vector(TD3(toy_config(num_envs=2), envs.obs_dim, envs.act_dim), envs, 1)
    carry = vec.init(0)
    before = vector._chunk._cache_size()
    for _ in range(3):
        carry, _ = vector._chunk(vec, carry, 2)
    assert vector._chunk._cache_size() == before + 1
    assert int(carry.t) == 12


# -- MuJoCo Playground ------------------------------------------------------------------------------

PLAYGROUND = pytest.mark.needs_module("mujoco_playground", 'the extra: pip install -e ".[playground]"')


@PLAYGROUND
def test_playground_time_limit_stores_the_true_final_observation() -> None:
    """On a Playground task (impl=jax): at the time limit the stored s' is the env's own next observation,
    not the reset one Playground's training wrapper puts there (its issue #305), and the target bootstraps.
    PendulumSwingup: the DM Control task that compiles fastest here (CheetahRun's MJX step takes ~6x as
    long to compile, for the same check)."""
    from td3.envs.native import make_jax_env

    env, length = make_jax_env("playground:PendulumSwingup")
    assert length == 1000 and env.action_size == 1
    envs = AutoReset(env, num_envs=2, episode_length=2)

    @jax.jit  # one compile for everything the test looks at
    def step(state, action, key):
        nxt, tr, done = envs.step(state, action, key)
        true_next = jax.vmap(env.step)(state.inner, action).obs  # the env's own next observation
        reset_obs = jax.vmap(env.reset)(jax.random.split(key, 2)).obs  # what auto-reset starts from
        return nxt, tr, done, true_next, reset_obs

    state = envs.reset(jax.random.PRNGKey(0))
    action = jnp.full((2, 1), 0.5)
    state, tr, done, _, _ = step(state, action, jax.random.PRNGKey(1))
    assert not np.any(done)
    state, tr, done, true_next, reset_obs = step(state, action, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(done, [True, True])
    np.testing.assert_array_equal(tr.terminated, [0.0, 0.0])
    np.testing.assert_array_equal(tr.next_obs, true_next)
    # The next action starts from the reset (two compiled copies of reset: equal to float32 rounding).
    np.testing.assert_allclose(state.obs, reset_obs, rtol=0, atol=1e-4)
    assert float(jnp.max(jnp.abs(tr.next_obs - reset_obs))) > 0.01  # the two differ


@PLAYGROUND
def test_playground_unknown_task_names_the_close_ones() -> None:
    from td3.envs.native import make_jax_env

    with pytest.raises(EnvError, match="did you mean CheetahRun"):
        make_jax_env("playground:CheetaRun")


def test_cli_refuses_num_envs_on_a_gymnasium_env() -> None:
    from typer.testing import CliRunner

    from td3.cli import app

    result = CliRunner().invoke(app, ["train", "Pendulum-v1", "--set", "num_envs=4"])
    assert result.exit_code == 2
    assert "num_envs > 1 needs a JAX-native env, e.g. playground:CheetahRun" in result.output


# -- n-step returns ---------------------------------------------------------------------------------


def _step_rows(rewards: list[float], next_tags: list[float], terminated: list[float]) -> Batch:
    r = jnp.asarray(rewards, jnp.float32)
    tag = jnp.asarray(next_tags, jnp.float32)[:, None]
    return Batch(tag - 1000, jnp.zeros((2, 1)), r, tag, jnp.asarray(terminated, jnp.float32))


def test_n_step_returns_stop_at_episode_ends_and_use_the_true_k() -> None:
    """Two envs, rows written side by side (env 0 at even rows), gamma 0.5, n = 3. Hand-computed:

    step 0: env 0 r=1, env 1 r=10 | step 1: env 0 r=2, env 1 r=20 terminates | step 2: env 0 r=3 reaches
    its time limit, env 1 (a new episode) r=30.
    """
    buf = DeviceReplay.create(8, 1, 1)
    buf = buf.add(_step_rows([1, 10], [100, 101], [0, 0]), jnp.asarray([0, 0]))
    buf = buf.add(_step_rows([2, 20], [102, 103], [0, 1]), jnp.asarray([0, 1]))
    buf = buf.add(_step_rows([3, 30], [104, 105], [0, 0]), jnp.asarray([1, 0]))
    got = buf.n_step(jnp.asarray([0, 1, 2, 3, 5]), 3, 0.5, num_envs=2)
    # row 0: all three steps, truncated at the third: bootstraps from its true s' with 0.5^3.
    # row 1: stops at the termination (k = 2), cut.  row 2: k = 2, the time limit.  row 3: k = 1, cut.
    # row 5: the newest; nothing after it is written yet, so k = 1.
    np.testing.assert_allclose(got.reward, [1 + 0.5 * 2 + 0.25 * 3, 10 + 0.5 * 20, 2 + 0.5 * 3, 20, 30])
    np.testing.assert_array_equal(got.discount, [0.125, 0.25, 0.25, 0.5, 0.5])
    np.testing.assert_array_equal(got.next_obs[:, 0], [104, 103, 104, 103, 105])
    np.testing.assert_array_equal(got.terminated, [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(got.obs[:, 0], [100 - 1000, 101 - 1000, 102 - 1000, 103 - 1000, 105 - 1000])
    # Two more steps fill the ring (8 rows) and overwrite the oldest: step 4 lands on rows 0 and 1.
    buf = buf.add(_step_rows([4, 40], [106, 107], [0, 0]), jnp.asarray([0, 0]))
    buf = buf.add(_step_rows([5, 50], [200, 201], [0, 0]), jnp.asarray([0, 0]))
    got = buf.n_step(jnp.asarray([6, 0]), 3, 0.5, num_envs=2)
    # row 6 (step 3) goes on to row 0 (step 4) and stops there: row 2 beyond is the oldest, not the future.
    np.testing.assert_allclose(got.reward, [4 + 0.5 * 5, 5])
    np.testing.assert_array_equal(got.discount, [0.25, 0.5])
    np.testing.assert_array_equal(got.next_obs[:, 0], [200, 200])
    with pytest.raises(ConfigError, match="multiple of num_envs"):
        buf.n_step(jnp.asarray([0]), 3, 0.5, num_envs=3)


def test_one_step_batches_leave_the_target_as_the_paper_writes_it() -> None:
    """discount=None is gamma; a discount of gamma^1 per row gives the same targets to the bit."""
    agent = TD3(toy_config(), 3, 2)
    state = agent.init(jax.random.PRNGKey(0))
    rows = Batch(jnp.ones((4, 3)), jnp.zeros((4, 2)), jnp.arange(4.0), jnp.ones((4, 3)), jnp.zeros(4))
    key = jax.random.PRNGKey(1)
    plain = agent.target(state, rows, key)
    explicit = agent.target(state, rows._replace(discount=jnp.full(4, 0.9, jnp.float32)), key)
    np.testing.assert_array_equal(plain, explicit)
    halved = agent.target(state, rows._replace(discount=jnp.full(4, 0.45, jnp.float32)), key)
    np.testing.assert_allclose(halved - rows.reward, 0.5 * (plain - rows.reward), rtol=1e-5, atol=1e-6)

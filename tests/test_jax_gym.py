"""The Gymnasium bridge (td3.envs.bridge): a JAX env stepped one at a time by the classic loop.

The logic is tested on the toy JAX envs (compiled in seconds); one test loads a Playground task.
"""

from __future__ import annotations

import json
import sys

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_toy_envs import ConstantEnv, CounterEnv, ToyState
from tiny_pendulum import InterruptAt

import td3
from td3.envs import bridge as jax_gym
from td3.envs.make import make_env, space_info
from td3.errors import EnvError


def test_spaces_are_float32_boxes_with_actions_in_minus_one_one() -> None:
    env = jax_gym.wrap(ConstantEnv(obs_dim=4), episode_length=7, env_id="Toy")
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (4,) and info == {}
    obs, reward, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
    assert obs.dtype == np.float32 and isinstance(reward, float) and reward == 1.0
    info = space_info(make_env(env))
    assert info["max_episode_steps"] == 7 and info["action_low"] == [-1.0, -1.0]
    assert env.spec is not None and env.spec.id == "Toy"


def test_time_limit_truncates_with_the_true_final_observation() -> None:
    """CounterEnv's observation is (steps since reset, a random start): at the limit the step returns
    the env's own s' (counter 3), truncated and not terminated; the next reset starts from 0."""
    env = jax_gym.wrap(CounterEnv(), episode_length=3)
    obs, _ = env.reset(seed=1)
    start = obs[1]
    for t in (1, 2, 3):
        obs, reward, terminated, truncated, _ = env.step(np.array([0.25], np.float32))
        np.testing.assert_array_equal(obs, np.array([t, start], np.float32))
        assert reward == 0.25 and not terminated and truncated == (t == 3)
    obs, _ = env.reset(seed=2)
    assert obs[0] == 0.0


def test_termination_is_the_env_own_done_and_never_truncation() -> None:
    env = jax_gym.wrap(CounterEnv(terminate_at=2), episode_length=5)
    env.reset(seed=0)
    _, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
    assert (terminated, truncated) == (False, False)
    obs, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
    assert (terminated, truncated) == (True, False) and obs[0] == 2.0


def test_same_seed_same_bits_other_seed_differs() -> None:
    """Two envs: reset(seed=s) draws the same JAX key, so the same random start; unseeded resets
    continue the seeded generator (gymnasium's np_random), so they too repeat."""
    a, b = jax_gym.wrap(CounterEnv(), 10), jax_gym.wrap(CounterEnv(), 10)
    first = [a.reset(seed=7)[0], a.reset()[0], a.reset()[0]]
    second = [b.reset(seed=7)[0], b.reset()[0], b.reset()[0]]
    for x, y in zip(first, second, strict=True):
        np.testing.assert_array_equal(x, y)
    assert len({float(o[1]) for o in first}) == 3  # each reset a new start
    assert a.reset(seed=8)[0][1] != first[0][1]
    big = [a.reset(seed=2**40 + 7)[0][1], a.reset(seed=7)[0][1]]  # large seeds are not cut to 32 bits
    assert big[0] != big[1]


class WeakTimeEnv(ConstantEnv):
    """Reset returns a weak-typed leaf and step a strong one, as Playground's ``data.time`` does."""

    step_traces = 0

    def reset(self, key: jax.Array) -> ToyState:
        return super().reset(key).replace(reward=jnp.asarray(0.0))  # a Python float: weak-typed


def test_one_compile_for_every_step_and_every_wrapper_of_one_env() -> None:
    """The classic loop makes a training env and up to 10 evaluation envs of one task: one trace."""
    inner = WeakTimeEnv()
    assert jax.eval_shape(inner.reset, jax.random.PRNGKey(0)).reward.weak_type
    envs = [jax_gym.wrap(inner, 4) for _ in range(3)]
    for env in envs:
        env.reset(seed=0)
        for _ in range(6):
            *_, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
            if terminated or truncated:
                env.reset()
    assert WeakTimeEnv.step_traces == 1


def test_bad_input_raises_one_line() -> None:
    env = jax_gym.wrap(CounterEnv(), 3)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(1, np.float32))
    env.reset(seed=0)
    with pytest.raises(EnvError, match=r"action has shape \(2,\); the env takes \(1,\)"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(EnvError, match="episode_length must be a positive integer"):
        jax_gym.wrap(CounterEnv(), 0)
    with pytest.raises(EnvError, match="is not a JAX env"):
        jax_gym.wrap(object(), 3)
    with pytest.raises(EnvError, match="playground-gym:CheetahRun does not render"):
        make_env("playground-gym:CheetahRun", render_mode="rgb_array")
    with pytest.raises(EnvError, match="for the vectorized loop .* use playground-gym:CheetahRun"):
        make_env("playground:CheetahRun")


def test_missing_extra_names_the_install(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "mujoco_playground", None)  # import mujoco_playground raises
    with pytest.raises(EnvError, match=r"playground-gym:CheetahRun needs the optional extra: pip install"):
        make_env("playground-gym:CheetahRun")


def test_classic_loop_trains_and_resumes_exactly_through_the_bridge(tmp_path) -> None:
    """td3.train on the bridged toy env, stopped mid-episode (Ctrl-C) and resumed, equals one straight
    run: the resume replays the episode in progress on the JAX env and finds the same observation."""
    config = td3.TD3Config(
        hidden_sizes=(16, 16), start_steps=100, batch_size=32, eval_every=200, eval_episodes=2
    )
    inner = CounterEnv()  # one object: its compiled step is shared by every env made of it
    straight = td3.train(
        lambda: jax_gym.wrap(inner, 30), config, steps=400, seed=3, out=tmp_path / "a", progress=False
    )
    made = []

    def interrupting() -> gym.Env:
        made.append(1)
        env = jax_gym.wrap(inner, 30)
        return InterruptAt(env, 245) if len(made) == 1 else env

    cut = td3.train(interrupting, config, steps=400, seed=3, out=tmp_path / "b", progress=False)
    assert cut.interrupted and cut.steps == 245  # mid-episode: 245 = 8 * 30 + 5
    resumed = td3.resume(tmp_path / "b", env=lambda: jax_gym.wrap(inner, 30), progress=False)
    assert resumed.steps == 400
    for x, y in zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(x, y)
    episodes = (tmp_path / "a" / "episodes.csv").read_text()
    assert episodes == (tmp_path / "b" / "episodes.csv").read_text()
    assert {line.split(",")[2] for line in episodes.splitlines()[1:]} == {"30"}


@pytest.mark.needs_module("mujoco_playground", 'the extra: pip install -e ".[playground]"')
def test_playground_task_through_the_cli(tmp_path) -> None:
    """playground-gym:PendulumSwingup (the quickest DM Control task to compile here) through td3 train,
    --resume and td3 eval, also of a vectorized run's id; an unknown task names the close ones. One
    compile of the env for all of it: every env of the task in this process shares one env object."""
    from typer.testing import CliRunner

    from td3.cli import app

    with pytest.raises(EnvError, match="task 'PendulumSwingUp'; did you mean PendulumSwingup"):
        make_env("playground-gym:PendulumSwingUp")
    env = make_env("playground-gym:PendulumSwingup")
    assert env.spec.max_episode_steps == 1000 and env.action_space.shape == (1,)
    first = env.reset(seed=5)[0]
    np.testing.assert_array_equal(first, env.reset(seed=5)[0])
    assert first.dtype == np.float32 and first.shape == (3,)

    out = tmp_path / "run"
    sets = ["start_steps=50", "batch_size=16", "hidden_sizes=8,8", "eval_episodes=1", "eval_every=10000"]
    args = ["train", "playground-gym:PendulumSwingup", "--steps", "100", "--out", str(out), "--quiet"]
    result = CliRunner().invoke(app, args + [x for s in sets for x in ("--set", s)])
    assert result.exit_code == 0, result.output
    record = json.loads((out / "config.json").read_text())
    assert record["env_id"] == "playground-gym:PendulumSwingup"
    assert record["spaces"]["max_episode_steps"] == 1000
    assert not (out / "video.mp4").exists()  # no renderer: no video, and no complaint
    result = CliRunner().invoke(app, ["train", "--resume", str(out), "--steps", "150", "--quiet"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "status.json").read_text())["step"] == 150
    result = CliRunner().invoke(app, ["eval", str(out), "--episodes", "1"])
    assert result.exit_code == 0, result.output
    assert "checkpoint step 150" in result.output
    # td3 eval of a vectorized run (playground:TASK) steps the same task through the bridge.
    record.update(env_id="playground:PendulumSwingup", loop="vector")
    (out / "config.json").write_text(json.dumps(record))
    again = CliRunner().invoke(app, ["eval", str(out), "--episodes", "1"])
    assert again.exit_code == 0, again.output
    assert again.output == result.output


@pytest.mark.needs_module("mujoco_playground", 'the extra: pip install -e ".[playground]"')
def test_a_playground_gym_env_is_a_good_gymnasium_citizen() -> None:
    """Its spec rebuilds it (gymnasium.make by spec and by id, spec.make()), and Gymnasium's own
    check_env passes; the only warnings are those a MuJoCo task gets too (unbounded observations) and
    that check_env was handed a wrapped env. Same task as the test above: no second compile."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = make_env("playground-gym:PendulumSwingup")
    spec = env.spec
    assert (spec.id, spec.kwargs, spec.max_episode_steps) == (
        "playground/PendulumSwingup-v0",
        {"task": "PendulumSwingup"},
        1000,
    )
    by_spec, by_id, remade = gym.make(spec), gym.make(spec.id), spec.make()
    for other in (by_spec, by_id, remade):
        assert other.unwrapped.env is env.unwrapped.env  # one env object per task: one compile
        np.testing.assert_array_equal(other.reset(seed=3)[0], env.reset(seed=3)[0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        check_env(by_spec)
    allowed = ("minimum value is -infinity", "maximum value is infinity", "is different from the unwrapped")
    assert [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)] == []

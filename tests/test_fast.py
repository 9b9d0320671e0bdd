"""FastTD3's recipe as switches of the shared update and the vectorized loop: each one's math by hand
(C51 projection and the clipped double-Q choice, AdamW, running normalization, per-env noise scales),
the toy-env answer with C51 critics, exact resume with all of it on, and the presets."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax_toy_envs import ConstantEnv, CounterEnv, toy_config

from td3.agent.config import TD3Config, parse_overrides, preset
from td3.agent.normalize import STD_EPS, ObsNorm
from td3.agent.update import TD3, Batch
from td3.envs.native import AutoReset
from td3.errors import ConfigError
from td3.store import checkpoint
from td3.training import vector
from td3.use.policy import load


def c51(**changes) -> TD3Config:
    base = dict(hidden_sizes=(16, 16), critic_atoms=3, v_min=-1.0, v_max=1.0, batch_size=4)
    return TD3Config(**{**base, **changes})


# -- C51 --------------------------------------------------------------------------------------------


def test_c51_projection_by_hand() -> None:
    """Atoms -1, 0, 1 with probabilities 0.2, 0.5, 0.3.

    r = 0, discount 0.5: the atoms move to -0.5, 0, 0.5, i.e. positions 0.5, 1, 1.5 in atom units, so
    atom 0 gets 0.2/2 = 0.1, atom 1 gets 0.2/2 + 0.5 + 0.3/2 = 0.75, atom 2 gets 0.3/2 = 0.15.
    r = 5: every atom lands beyond v_max and is clipped onto the last. A terminated row (discount 0) with
    r = 0.25 puts all its mass at 0.25: 3/4 on atom 1, 1/4 on atom 2.
    """
    agent = TD3(c51(), 2, 1)
    probs = jnp.asarray([[0.2, 0.5, 0.3]] * 3)
    out = agent.project(jnp.asarray([0.0, 5.0, 0.25]), jnp.asarray([0.5, 0.99, 0.0]), probs)
    np.testing.assert_allclose(out[0], [0.1, 0.75, 0.15], atol=1e-6)
    np.testing.assert_allclose(out[1], [0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(out[2], [0.0, 0.75, 0.25], atol=1e-6)
    np.testing.assert_allclose(jnp.sum(out, axis=1), 1.0, atol=1e-6)  # mass is kept


def _last_layer(critic, biases: np.ndarray):
    """The critics' parameters with a zero last kernel and the given last bias per critic: each critic
    then outputs the same logits for every (s, a)."""
    params = jax.tree.map(jnp.asarray, critic)
    mlp = params["params"][next(iter(params["params"]))]
    last = f"Linear_{len(mlp) - 1}"
    mlp[last]["kernel"] = jnp.zeros_like(mlp[last]["kernel"])
    mlp[last]["bias"] = jnp.asarray(biases, jnp.float32)
    return params


def test_c51_target_takes_the_distribution_of_the_critic_with_the_lower_mean() -> None:
    agent = TD3(c51(), 2, 1)
    state = agent.init(jax.random.PRNGKey(0))
    target = jax.jit(TD3.target, static_argnums=0)
    high = np.log([0.1, 0.2, 0.7])  # mean 0.6
    low = np.log([0.5, 0.3, 0.2])  # mean -0.3
    for order in ([high, low], [low, high]):  # whichever member it is
        state = state.replace(critic_target=_last_layer(state.critic_target, np.stack(order)))
        batch = Batch(
            jnp.zeros((2, 2)),
            jnp.zeros((2, 1)),
            jnp.asarray([0.5, 0.25]),
            jnp.zeros((2, 2)),
            jnp.asarray([0.0, 1.0]),
        )
        y = target(agent, state, batch, jax.random.PRNGKey(1))
        # Row 0 bootstraps with gamma 0.99; row 1 terminated: all mass at r = 0.25.
        expected = agent.project(batch.reward, jnp.asarray([0.99, 0.0]), jnp.asarray([[0.5, 0.3, 0.2]] * 2))
        np.testing.assert_allclose(y, expected, atol=1e-6)
    q = agent.values(jnp.asarray(np.stack([high, low])))
    np.testing.assert_allclose(q, [0.6, -0.3], atol=1e-6)


def test_c51_critics_learn_the_truncation_bootstrap_value() -> None:
    """The toy answer of test_vector with distributional critics: reward 1, gamma 0.9, a time limit of 10
    that truncates, so Q = 1 / (1 - 0.9) = 10 (the mean of the learned distribution, support [-5, 20])."""
    config = toy_config(critic_atoms=51, v_min=-5.0, v_max=20.0)
    agent = TD3(config, 3, 2)
    vec = vector.Vector(agent, AutoReset(ConstantEnv(), config.num_envs, 10), config.eval_episodes)
    carry, _ = vector._chunk(vec, vec.init(0), 800)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (16, 2), minval=-1.0, maxval=1.0)
    q = float(jnp.mean(agent.q1(carry.train.critic, jnp.ones((16, 3)), actions)))
    assert abs(q - 10.0) < 0.5, q


# -- AdamW, network sizes ---------------------------------------------------------------------------


def test_weight_decay_is_decoupled_adamw() -> None:
    """With a zero gradient Adam's step is 0, so AdamW moves p by -lr * wd * p: 2 - 0.1 * 0.5 * 2 = 1.9."""
    agent = TD3(TD3Config(actor_lr=0.1, weight_decay=0.5), 2, 1)
    params = {"w": jnp.asarray([2.0])}
    updates, _ = agent.actor_tx.update({"w": jnp.zeros(1)}, agent.actor_tx.init(params), params)
    np.testing.assert_allclose(optax.apply_updates(params, updates)["w"], [1.9], rtol=1e-6)
    plain = TD3(TD3Config(actor_lr=0.1), 2, 1)  # weight_decay 0: Adam, no decay
    updates, _ = plain.actor_tx.update({"w": jnp.zeros(1)}, plain.actor_tx.init(params), params)
    np.testing.assert_array_equal(optax.apply_updates(params, updates)["w"], [2.0])


def test_actor_and_critic_sizes_are_separate() -> None:
    config = TD3Config(actor_hidden_sizes=(8, 4), critic_hidden_sizes=(16, 8, 4), critic_atoms=5)
    state = jax.eval_shape(TD3(config, 3, 2).init, jax.random.PRNGKey(0))  # shapes only
    actor = [p["kernel"].shape for p in state.actor["params"]["MLP_0"].values()]
    assert actor == [(3, 8), (8, 4), (4, 2)]
    mlp = state.critic["params"][next(iter(state.critic["params"]))]
    assert [p["kernel"].shape for p in mlp.values()] == [(2, 5, 16), (2, 16, 8), (2, 8, 4), (2, 4, 5)]
    assert TD3Config(hidden_sizes=(7,)).actor_sizes == (7,) == TD3Config(hidden_sizes=(7,)).critic_sizes


# -- running observation statistics -----------------------------------------------------------------


def test_running_statistics_equal_those_of_all_rows_seen() -> None:
    rows = np.random.default_rng(0).normal(3.0, 2.0, size=(37, 4)).astype(np.float32)
    norm = ObsNorm.create(4)
    np.testing.assert_allclose(norm(jnp.ones(4)), 1 / (1 + STD_EPS), rtol=1e-6)  # ~identity before data
    for chunk in (rows[:1], rows[1:17], rows[17:]):  # batches of 1, 16 and 20 rows
        norm = norm.update(jnp.asarray(chunk))
    assert float(norm.count) == 37
    np.testing.assert_allclose(norm.mean, rows.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.var, rows.var(0), rtol=1e-4)
    np.testing.assert_allclose(norm(rows[0]), (rows[0] - rows.mean(0)) / (rows.std(0) + STD_EPS), rtol=1e-4)


def test_the_loop_normalizes_with_every_observation_acted_on() -> None:
    """CounterEnv's observation is (steps since reset, a start drawn at reset): after 25 iterations of 4
    envs with a time limit of 10 the statistics hold exactly those 100 observations."""
    config = toy_config(normalize_obs=True, hidden_sizes=(8,))
    agent = TD3(config, 2, 1)
    vec = vector.Vector(agent, AutoReset(CounterEnv(), config.num_envs, 10), config.eval_episodes)
    carry, _ = vector._chunk(vec, vec.init(0), 25)
    norm = carry.train.obs_norm
    assert float(norm.count) == 100
    steps = np.tile(np.arange(10), 3)[:25]  # each env's step counter over 25 iterations
    assert float(norm.mean[0]) == pytest.approx(steps.mean(), rel=1e-6)
    assert float(norm.var[0]) == pytest.approx(steps.var(), rel=1e-5)


# -- per-env exploration noise ------------------------------------------------------------------------


def test_noise_scales_are_per_env_and_redrawn_only_at_episode_ends() -> None:
    config = toy_config(expl_noise=0.1, expl_noise_max=0.4, num_envs=64)
    agent = TD3(config, 2, 1)
    vec = vector.Vector(agent, AutoReset(CounterEnv(), 64, 3), config.eval_episodes)
    carry = vec.init(0)
    first = np.asarray(carry.noise_std)
    assert first.min() >= 0.1 and first.max() <= 0.4 and len(set(first.tolist())) == 64
    iteration = jax.jit(vector.Vector.iteration, static_argnums=0)
    carry, _ = iteration(vec, carry)
    carry, _ = iteration(vec, carry)
    np.testing.assert_array_equal(carry.noise_std, first)  # mid-episode: kept
    carry, log = iteration(vec, carry)  # step 3 ends every env's episode
    assert bool(np.all(log.done))
    assert not np.any(np.asarray(carry.noise_std) == first)  # all redrawn
    plain = vector.Vector(TD3(toy_config(num_envs=64), 2, 1), AutoReset(CounterEnv(), 64, 3), 2)
    np.testing.assert_array_equal(
        plain.init(0).noise_std, np.float32(0.1)
    )  # expl_noise_max 0: expl_noise for all


# -- the whole recipe: resume, load, export ------------------------------------------------------------


def _recipe(**changes) -> TD3Config:
    return toy_config(
        critic_atoms=21,
        v_min=-2.0,
        v_max=12.0,
        n_step=3,
        weight_decay=0.1,
        expl_noise_max=0.4,
        normalize_obs=True,
        actor_hidden_sizes=(16, 8),
        critic_hidden_sizes=(32, 16),
        buffer_size=2000,
        **changes,
    )


def test_resume_is_exact_with_the_whole_recipe(tmp_path: Path) -> None:
    config = _recipe(checkpoint_every=800)
    env = CounterEnv()
    whole = vector.train(env, config, steps=1600, out=tmp_path / "whole", episode_length=10, progress=False)
    vector.train(env, config, steps=800, out=tmp_path / "half", episode_length=10, progress=False)
    vector.resume(tmp_path / "half", steps=1600, env=env, progress=False)
    a, _ = checkpoint.load(tmp_path / "whole" / "checkpoints")
    b, _ = checkpoint.load(tmp_path / "half" / "checkpoints")
    assert any("obs_norm" in name for name in a["state"])  # the statistics are saved with the actor
    for group in a:
        assert a[group].keys() == b[group].keys()
        for name in a[group]:
            np.testing.assert_array_equal(a[group][name], b[group][name], err_msg=f"{group}{name}")
    # td3.load's policy standardizes raw observations exactly as the loop's did.
    policy = load(tmp_path / "whole").policy
    obs = np.asarray([[3.0, 0.5], [7.0, 0.1]], np.float32)
    state = whole.state
    expected = np.asarray(whole.agent.act(state.actor, state.obs_norm(jnp.asarray(obs))))
    np.testing.assert_array_equal(policy(obs), expected)
    assert not np.allclose(policy(obs), np.asarray(whole.agent.act(state.actor, jnp.asarray(obs))))


def test_export_carries_the_observation_statistics(tmp_path: Path) -> None:
    from td3.use.export import export, numpy_policy

    result = vector.train(
        CounterEnv(), _recipe(), steps=400, out=tmp_path / "r", episode_length=10, progress=False
    )
    policy = result.policy()
    obs = np.asarray([[3.0, 0.5], [7.0, 0.1]], np.float32)
    exported = export(tmp_path / "r", tmp_path / "p.npz")
    assert len(exported.metadata["obs_mean"]) == 2
    np.testing.assert_allclose(numpy_policy(tmp_path / "p.npz")(obs), policy(obs), atol=1e-5)


@pytest.mark.needs_module("onnxruntime", 'the extra: pip install -e ".[export]"')
def test_onnx_export_standardizes_inside_the_graph(tmp_path: Path) -> None:
    import onnxruntime

    from td3.use.export import export

    result = vector.train(
        CounterEnv(), _recipe(), steps=400, out=tmp_path / "r", episode_length=10, progress=False
    )
    export(tmp_path / "r", tmp_path / "p.onnx")
    obs = np.asarray([[3.0, 0.5], [7.0, 0.1]], np.float32)
    session = onnxruntime.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, {"obs": obs})[0], result.policy()(obs), atol=1e-5)


# -- settings -------------------------------------------------------------------------------------------


def test_classic_loop_refuses_vector_only_settings(tmp_path: Path) -> None:
    from td3.training.run import train

    for field, value in (("expl_noise_max", 0.3), ("n_step", 3)):  # normalize_obs: both loops have it
        with pytest.raises(ConfigError, match=f"{field}=.* needs the vectorized loop"):
            train("Pendulum-v1", TD3Config(**{field: value}), steps=10, out=tmp_path / field)
        assert not (tmp_path / field).exists()  # refused before anything is written


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(critic_atoms=1), "critic_atoms must be 0 .* or >= 2"),
        (dict(v_min=1.0, v_max=1.0), "v_min .* must be below v_max"),
        (dict(expl_noise=0.2, expl_noise_max=0.1), "expl_noise_max .* must be 0 or >= expl_noise"),
        (dict(weight_decay=-0.1), "weight_decay must be >= 0"),
        (dict(actor_hidden_sizes=(0,)), "actor_hidden_sizes must be positive"),
        (dict(hidden_sizes=()), "hidden_sizes must be a comma-separated list"),
    ],
)
def test_config_validation(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        TD3Config(**changes)


def test_presets_carry_fasttd3s_published_settings() -> None:
    fast = preset("fast")
    assert (fast.num_envs, fast.batch_size, fast.updates_per_step, fast.critic_atoms) == (1024, 32768, 2, 101)
    assert (fast.critic_sizes, fast.actor_sizes) == ((1024, 512, 256), (512, 256, 128))
    assert (fast.gamma, fast.tau, fast.n_step, fast.weight_decay) == (0.97, 0.1, 3, 0.1)
    assert fast.buffer_size % fast.num_envs == 0 and fast.normalize_obs
    # Playground's PendulumSwingup is DM Control's task: classic Pendulum's 1000 random steps do not apply.
    assert preset("fast", "playground:PendulumSwingup").start_steps == 0
    assert preset("fujimoto", "playground-gym:PendulumSwingup").start_steps == 25_000
    cpu = preset("fast-cpu")
    assert cpu.buffer_size % cpu.num_envs == 0 and cpu.critic_atoms == 101
    assert TD3Config.from_dict(fast.to_dict()) == fast  # config.json round trip, tuples included
    assert parse_overrides(["actor_hidden_sizes=512x256", "critic_hidden_sizes="]) == {
        "actor_hidden_sizes": (512, 256),
        "critic_hidden_sizes": (),
    }

"""The pure update against hand-computed numbers: targets, delay schedule, Polyak averaging, jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from td3.agent.config import TD3Config
from td3.agent.update import TD3, Batch, TrainState


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _set(tree, path: tuple[str, ...], value) -> None:
    node = tree["params"]
    for name in path[:-1]:
        node = node[name]
    node[path[-1]] = jnp.asarray(value, jnp.float32).reshape(node[path[-1]].shape)


def _constant_actor(params, value: float):
    """Zero every kernel; the output layer's bias is atanh(value), so pi(s) = value for all s."""
    params = jax.tree.map(jnp.zeros_like, params)
    _set(params, ("MLP_0", "Linear_1", "bias"), np.arctanh(value))
    return params


def _batch(n: int, obs_dim: int, act_dim: int, reward, terminated) -> Batch:
    return Batch(
        obs=jnp.ones((n, obs_dim)),
        action=jnp.zeros((n, act_dim)),
        reward=jnp.asarray(reward, jnp.float32),
        next_obs=jnp.ones((n, obs_dim)),
        terminated=jnp.asarray(terminated, jnp.float32),
    )


def _agent(**kw) -> tuple[TD3, TrainState]:
    agent = TD3(TD3Config(hidden_sizes=(1,), **kw), obs_dim=2, act_dim=1)
    return agent, agent.init(jax.random.PRNGKey(0))


def _linear_critics(params, slopes, offsets):
    """Critic i = slopes[i] * (10 + a) + offsets[i]: one ReLU unit fed by the action, always active."""
    params = jax.tree.map(jnp.zeros_like, params)
    n = len(slopes)
    _set(params, ("VmapMLP_0", "Linear_0", "kernel"), np.tile([0.0, 0.0, 1.0], (n, 1)))  # rows: s1, s2, a
    _set(params, ("VmapMLP_0", "Linear_0", "bias"), np.full(n, 10.0))
    _set(params, ("VmapMLP_0", "Linear_1", "kernel"), slopes)
    _set(params, ("VmapMLP_0", "Linear_1", "bias"), offsets)
    return params


def test_target_is_clipped_double_q_and_terminal_rows_do_not_bootstrap() -> None:
    agent, state = _agent(policy_noise=0.0, gamma=0.99)
    # Q1' = 0 * h + 3 and Q2' = 0 * h + 2: constants, so the target min must pick 2.
    state = state.replace(
        actor_target=_constant_actor(state.actor_target, 0.5),
        critic_target=_linear_critics(state.critic_target, [0.0, 0.0], [3.0, 2.0]),
    )
    batch = _batch(3, 2, 1, reward=[1.0, 1.0, -0.5], terminated=[0.0, 1.0, 0.0])
    y = agent.target(state, batch, jax.random.PRNGKey(1))
    # r + gamma * (1 - terminated) * min(3, 2), by hand:
    np.testing.assert_allclose(y, [1.0 + 0.99 * 2.0, 1.0, -0.5 + 0.99 * 2.0], rtol=1e-6)


def test_single_critic_target_uses_that_critic() -> None:
    agent, state = _agent(policy_noise=0.0, gamma=0.5, num_critics=1)
    state = state.replace(
        actor_target=_constant_actor(state.actor_target, 0.5),
        critic_target=_linear_critics(state.critic_target, [0.0], [3.0]),
    )
    y = agent.target(state, _batch(2, 2, 1, reward=[1.0, 0.0], terminated=[0.0, 0.0]), jax.random.PRNGKey(1))
    np.testing.assert_allclose(y, [1.0 + 0.5 * 3.0, 0.5 * 3.0], rtol=1e-6)


def test_smoothing_noise_is_clipped_per_row_and_dimension() -> None:
    sigma, clip, a0, n = 0.4, 0.5, 0.7, 256
    agent, state = _agent(policy_noise=sigma, noise_clip=clip, gamma=1.0)
    # Q1' = 10 + a', Q2' = -(10 + a') + 21 = 11 - a': the min switches critic at a' = 0.5.
    state = state.replace(
        actor_target=_constant_actor(state.actor_target, a0),
        critic_target=_linear_critics(state.critic_target, [1.0, -1.0], [0.0, 21.0]),
    )
    key = jax.random.PRNGKey(7)
    y = np.asarray(agent.target(state, _batch(n, 2, 1, reward=np.zeros(n), terminated=np.zeros(n)), key))
    eps = np.asarray(jax.random.normal(key, (n, 1)))[:, 0]  # the draws the update makes with this key
    noise = np.clip(sigma * eps, -clip, clip)
    a = np.clip(np.tanh(np.float32(np.arctanh(a0))) + noise, -1.0, 1.0)
    np.testing.assert_allclose(y, np.minimum(10.0 + a, 11.0 - a), rtol=1e-5)
    assert np.sum(np.abs(sigma * eps) > clip) > 10  # the noise clip was exercised ...
    assert np.sum(a0 + noise > 1.0) > 10  # ... and so was the action clip
    assert len(np.unique(y)) > n // 2  # identical rows got different noise: drawn per row


def _random_batch(n: int, obs_dim: int, act_dim: int, seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(
        obs=jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=n), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        terminated=jnp.asarray(rng.uniform(size=n) < 0.1, jnp.float32),
    )


@pytest.mark.parametrize("delay", [2, 3])
def test_delay_schedule(delay: int) -> None:
    agent = TD3(TD3Config(hidden_sizes=(16, 16), policy_delay=delay), obs_dim=3, act_dim=2)
    state = agent.init(jax.random.PRNGKey(0))
    update = jax.jit(agent.update)
    for i in range(1, 3 * delay + 1):
        new, metrics = update(state, _random_batch(32, 3, 2, seed=i))
        delayed = i % delay == 0  # the authors' schedule: actor moves on updates delay, 2*delay, ...
        assert not _leaves_equal(new.critic, state.critic), f"critics must change on update {i}"
        for name in ("actor", "actor_opt", "actor_target", "critic_target"):
            changed = not _leaves_equal(getattr(new, name), getattr(state, name))
            assert changed == delayed, f"{name} changed={changed} on update {i} with delay {delay}"
        assert np.isnan(metrics["actor_loss"]) != delayed
        assert int(new.step) == i
        state = new


def test_polyak_averaging_numbers() -> None:
    tau = 0.25
    agent = TD3(TD3Config(hidden_sizes=(8,), policy_delay=1, tau=tau), obs_dim=3, act_dim=2)
    state = agent.init(jax.random.PRNGKey(0))
    # Move the online nets away from the targets first so the average is not trivial.
    state = state.replace(
        actor=jax.tree.map(lambda p: p + 1.0, state.actor),
        critic=jax.tree.map(lambda p: p - 2.0, state.critic),
    )
    new, _ = jax.jit(agent.update)(state, _random_batch(16, 3, 2))
    for online, old_t, new_t in (
        (new.actor, state.actor_target, new.actor_target),
        (new.critic, state.critic_target, new.critic_target),
    ):
        for o, ot, nt in zip(
            jax.tree.leaves(online), jax.tree.leaves(old_t), jax.tree.leaves(new_t), strict=True
        ):
            np.testing.assert_allclose(nt, tau * o + (1 - tau) * ot, rtol=1e-6, atol=1e-7)


def test_actor_step_uses_only_the_first_critic_and_moves_only_the_actor() -> None:
    agent = TD3(TD3Config(hidden_sizes=(16,), policy_delay=1), obs_dim=3, act_dim=2)
    state = agent.init(jax.random.PRNGKey(0))
    batch = _random_batch(32, 3, 2)
    update = jax.jit(agent.update)
    base, _ = update(state, batch)
    # Changing the online critic 2 changes critic 2's own update but not the actor's step (Q1 only).
    critic2_moved = jax.tree.map(lambda p: p.at[1].add(0.5), state.critic)
    other, _ = update(state.replace(critic=critic2_moved), batch)
    assert _leaves_equal(base.actor, other.actor)
    assert not _leaves_equal(base.critic, other.critic)
    # With no actor step at all (delay never reached), the critics end up exactly the same.
    no_actor = TD3(TD3Config(hidden_sizes=(16,), policy_delay=1000), obs_dim=3, act_dim=2)
    critic_only, _ = jax.jit(no_actor.update)(state, batch)
    assert _leaves_equal(base.critic, critic_only.critic)


def test_jit_and_eager_give_the_same_numbers() -> None:
    agent = TD3(TD3Config(hidden_sizes=(8, 8), policy_delay=1), obs_dim=4, act_dim=2)
    state = agent.init(jax.random.PRNGKey(3))
    batch = _random_batch(16, 4, 2)
    with jax.disable_jit():
        eager, m_eager = agent.update(state, batch)
    jitted, m_jit = jax.jit(agent.update)(state, batch)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(m_eager["critic_loss"], m_jit["critic_loss"], rtol=1e-5)


@pytest.mark.parametrize("preset_name", ["ddpg", "no-cdq", "no-tps", "no-dp", "paper"])
def test_every_preset_runs_an_update(preset_name: str) -> None:
    from td3.agent.config import preset

    config = preset(preset_name).replace(hidden_sizes=(8,))
    agent = TD3(config, obs_dim=3, act_dim=2)
    state = agent.init(jax.random.PRNGKey(0))
    new, metrics = jax.jit(agent.update)(state, _random_batch(16, 3, 2))
    assert np.isfinite(metrics["critic_loss"])
    assert not _leaves_equal(new.critic, state.critic)
    assert jax.tree.leaves(new.critic)[0].shape[0] == config.num_critics


def test_a_fujimoto_update_is_pinned_to_its_values_before_td7() -> None:
    """Two fujimoto updates (hidden 32x32) from PRNGKey(3) on a fixed batch: the losses and the parameters'
    sum of magnitudes printed by the code before TD7 was added (commit 69369f6, and 75aedbe), so adding
    the td7 learner left TD3's arithmetic as it was."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pytest

    from td3.agent.config import preset
    from td3.agent.update import TD3, Batch

    rng = np.random.default_rng(7)
    shapes = ((16, 5), (16, 2), 16, (16, 5), 16)
    obs, act, rew, nxt, term = (
        rng.normal(size=shapes[0]),
        rng.uniform(-1, 1, shapes[1]),
        rng.normal(size=16),
        rng.normal(size=shapes[3]),
        rng.random(16) < 0.2,
    )
    batch = Batch(*(jnp.asarray(x, jnp.float32) for x in (obs, act, rew, nxt, term)))
    agent = TD3(preset("fujimoto", hidden_sizes=(32, 32)), 5, 2)
    state = agent.init(jax.random.PRNGKey(3))
    state, first = agent.update(state, batch)
    state, second = agent.update(state, batch)
    assert float(first["critic_loss"]) == pytest.approx(1.9318115711212158, rel=1e-6)
    assert float(second["critic_loss"]) == pytest.approx(1.9240281581878662, rel=1e-6)
    assert float(second["actor_loss"]) == pytest.approx(0.07596088945865631, rel=1e-5)
    nets = (state.actor, state.critic, state.actor_target, state.critic_target)
    assert float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(nets))) == pytest.approx(
        881.41357421875, rel=1e-6
    )

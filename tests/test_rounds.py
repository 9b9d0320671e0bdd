"""update_every and overlap_updates (off by default): rounds of updates, the exploring actor, resume."""

import gymnasium as gym
import jax
import numpy as np
import pytest
from toy_envs import RecordingEnv

import td3
from td3.agent.networks import act_on_host
from td3.agent.update import TD3, Batch
from td3.training.classic import _update_round


def tiny(**changes) -> td3.TD3Config:
    base = dict(hidden_sizes=(32, 32), start_steps=100, batch_size=32, eval_every=10_000, eval_episodes=1)
    return td3.TD3Config(**{**base, **changes})


def test_a_round_is_update_every_single_updates_in_order() -> None:
    agent = TD3(tiny(), 3, 2)
    rng = np.random.default_rng(0)
    k, b = 5, 32
    batches = Batch(
        rng.normal(size=(k, b, 3)).astype(np.float32),
        rng.uniform(-1, 1, (k, b, 2)).astype(np.float32),
        rng.normal(size=(k, b)).astype(np.float32),
        rng.normal(size=(k, b, 3)).astype(np.float32),
        (rng.uniform(size=(k, b)) < 0.1).astype(np.float32),
    )
    one_by_one = agent.init(jax.random.PRNGKey(1))
    update = jax.jit(agent.update)
    for i in range(k):
        one_by_one, _ = update(one_by_one, jax.tree.map(lambda x, i=i: x[i], batches))
    state, metrics, actor = _update_round(agent, agent.init(jax.random.PRNGKey(1)), batches)
    # Same updates in the same order, policy delay included. XLA may order a reduction differently
    # inside the scan (one critic Adam second moment differed by 6e-11 here): float32 rounding, not bits.
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(one_by_one), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-9)
    assert int(state.step) == k and metrics["critic_loss"].shape == (k,)
    copies = zip(jax.tree.leaves(actor), jax.tree.leaves(state.actor), strict=True)
    assert all(np.array_equal(x, y) for x, y in copies)


def test_the_host_actor_matches_the_device_actor() -> None:
    agent = TD3(tiny(hidden_sizes=(64, 48)), 7, 3)
    params = agent.init(jax.random.PRNGKey(2)).actor
    obs = np.random.default_rng(3).normal(size=(16, 7)).astype(np.float32)
    host = np.stack([act_on_host(jax.device_get(params), o) for o in obs])
    assert host.dtype == np.float32 and host.shape == (16, 3)
    np.testing.assert_allclose(host, np.asarray(agent.act(params, obs)), atol=2e-6)


@pytest.mark.parametrize("overlap", [False, True])
def test_which_actor_explores_in_each_round(tmp_path, overlap: bool) -> None:
    """update_every=10 after 100 random steps: rounds after steps 110, 120, 130.

    Without overlap, steps 111-120 explore with the actor after the first round; with overlap they
    still use the initial actor (one round older), and the first round's actor takes over at 121.
    """
    envs: list[RecordingEnv] = []

    def factory() -> gym.Env:
        envs.append(RecordingEnv(low=(-1.0, 0.0), high=(3.0, 0.5), horizon=1000))
        return envs[-1]

    config = tiny(expl_noise=0.0, update_every=10, overlap_updates=overlap)
    result = td3.train(factory, config, steps=135, seed=4, out=tmp_path / "run", progress=False)
    assert int(result.state.step) == 30  # three rounds of 10; steps 131-135 wait for the next round
    env = envs[0]
    initial = jax.device_get(result.agent.init(jax.random.PRNGKey(4)).actor)  # the run's steps 2-3
    low, high = np.array([-1.0, 0.0]), np.array([3.0, 0.5])
    unit = (np.asarray(env.received) - low) / (high - low) * 2 - 1
    by_initial = np.asarray([act_on_host(initial, s) for s in env.seen])
    same = np.all(np.abs(unit - by_initial) < 1e-5, axis=1)  # expl_noise 0: the action is pi(s)
    last_initial = 120 if overlap else 110
    assert same[100:last_initial].all() and not same[last_initial:].any()


def test_resumed_rounds_equal_a_straight_run(tmp_path) -> None:
    """Ctrl-C between round boundaries, resume: same bits as one run (the exploring actor is saved)."""
    from test_resume import _eval_rows, _interrupting_factory, _same_bits

    config = tiny(start_steps=300, batch_size=64, eval_every=400, checkpoint_every=500)
    config = config.replace(update_every=8, overlap_updates=True)
    straight = td3.train(
        lambda: gym.make("Pendulum-v1"), config, steps=1300, seed=5, out=tmp_path / "a", progress=False
    )
    cutting = _interrupting_factory("Pendulum-v1", 707)
    cut = td3.train(cutting, config, steps=1300, seed=5, out=tmp_path / "b", progress=False)
    assert cut.interrupted and cut.steps == 707  # 707 is mid-round: 704 and 712 are boundaries
    resumed = td3.resume(tmp_path / "b", env=lambda: gym.make("Pendulum-v1"), progress=False)
    assert resumed.steps == 1300 and int(resumed.state.step) == int(straight.state.step) == 1000
    assert _same_bits(straight.state, resumed.state)
    assert _eval_rows(tmp_path / "a") == _eval_rows(tmp_path / "b")


def test_a_checkpoint_without_the_exploring_actor_is_refused(tmp_path) -> None:
    import json

    from test_resume import _ckpt, _snapshot

    from td3.errors import CheckpointError

    run = tmp_path / "run"
    config = tiny(update_every=5, overlap_updates=True, checkpoint_every=100)
    td3.train("Pendulum-v1", config, steps=150, seed=0, out=run, progress=False)
    meta_path = _ckpt(run) / "meta.json"
    meta = json.loads(meta_path.read_text())
    assert "acting" in meta["groups"]
    meta["groups"].remove("acting")
    meta_path.write_text(json.dumps(meta))
    before = _snapshot(run)
    with pytest.raises(CheckpointError, match=r"is inconsistent \('acting'\)"):
        td3.resume(run, steps=300, progress=False)
    assert _snapshot(run) == before

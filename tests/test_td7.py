"""TD7's pieces against hand-computed numbers: AvgL1Norm, SALE's loss and its stop-gradient, LAP's
priorities and Huber loss, the sum tree, the hard copy at update 250, the value clip, and the checkpoint
rule on a scripted sequence of episode returns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from td3.agent import lap
from td3.agent.config import preset
from td3.agent.lap import PrioritizedReplay, SumTree
from td3.agent.sale import Encoder, avg_l1_norm, encoder_loss
from td3.agent.td7 import TD7
from td3.agent.update import Batch
from td3.errors import ConfigError
from td3.training.td7 import CheckpointSchedule


def _tiny(**changes):
    return preset("td7", hidden_sizes=(16, 16), zs_dim=8, encoder_hidden=16, batch_size=4, **changes)


def _batch(rng: np.random.Generator, n: int = 4, obs_dim: int = 3, act_dim: int = 2) -> Batch:
    return Batch(
        jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32),
        jnp.asarray(rng.normal(size=n), jnp.float32),
        jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        jnp.asarray([0.0, 1.0, 0.0, 0.0][:n], jnp.float32),
    )


def test_avg_l1_norm_divides_each_row_by_its_mean_absolute_value() -> None:
    x = jnp.asarray([[1.0, -2.0, 3.0, -6.0], [0.0, 0.0, 0.0, 0.0]])
    out = np.asarray(avg_l1_norm(x))
    np.testing.assert_allclose(out[0], [1 / 3, -2 / 3, 1.0, -2.0], rtol=1e-6)  # mean |x| = 3
    np.testing.assert_array_equal(out[1], 0.0)  # the 1e-8 floor: zeros stay zeros, no NaN


def test_the_encoders_loss_regresses_g_on_a_fixed_f_of_the_next_state() -> None:
    encoder = Encoder(zs_dim=4, hidden=8)
    rng = np.random.default_rng(0)
    obs, act, nxt = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((5, 3), (5, 2), (5, 3)))
    params = encoder.init(jax.random.PRNGKey(1), obs, act)
    zs = encoder.apply(params, obs, method=Encoder.zs)
    pred = encoder.apply(params, zs, act, method=Encoder.zsa)
    target = encoder.apply(params, nxt, method=Encoder.zs)
    by_hand = float(np.mean((np.asarray(pred) - np.asarray(target)) ** 2))
    assert float(encoder_loss(encoder, params, obs, act, nxt)) == pytest.approx(by_hand, rel=1e-6)

    # The gradient is that of the loss with f(s') a constant: none flows into the target.
    grads = jax.grad(lambda p: encoder_loss(encoder, p, obs, act, nxt))(params)

    def with_constant_target(p):
        z = encoder.apply(p, obs, method=Encoder.zs)
        return jnp.mean((encoder.apply(p, z, act, method=Encoder.zsa) - target) ** 2)

    def without_stop_gradient(p):
        z = encoder.apply(p, obs, method=Encoder.zs)
        t = encoder.apply(p, nxt, method=Encoder.zs)
        return jnp.mean((encoder.apply(p, z, act, method=Encoder.zsa) - t) ** 2)

    same = jax.grad(with_constant_target)(params)
    other = jax.grad(without_stop_gradient)(params)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(same), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    zs3 = grads["params"]["zs3"]["kernel"]
    assert not np.allclose(zs3, other["params"]["zs3"]["kernel"])  # f's last layer: only through z_s


def test_lap_priority_and_huber_loss_by_hand() -> None:
    td = jnp.asarray([[0.5, 2.0, 0.1], [0.2, 0.5, 3.0]])  # (critics, batch)
    # max over critics 0.5, 2.0, 3.0; floored at 1; to the power 0.4
    np.testing.assert_allclose(lap.priority(td, 0.4, 1.0), [1.0, 2.0**0.4, 3.0**0.4], rtol=1e-6)
    # 0.5 x^2 below 1, x above: rows 0.125 + 0.02, 2.0 + 0.125, 0.005 + 3.0; mean over the 3 rows
    assert float(lap.huber(td, 1.0)) == pytest.approx((0.145 + 2.125 + 3.005) / 3, rel=1e-6)


def test_the_sum_tree_finds_what_a_cumulative_sum_finds_and_keeps_exact_totals() -> None:
    rng = np.random.default_rng(3)
    tree = SumTree(1000)
    values = rng.uniform(0.5, 2.0, 1000)
    tree.set(np.arange(1000), values)
    idx = rng.integers(0, 1000, 300)
    values[idx] = rng.uniform(0.5, 3.0, 300)
    tree.set(idx, values[idx])
    assert tree.total == pytest.approx(values.sum(), rel=1e-12)
    targets = rng.random(5000) * values.sum()
    np.testing.assert_array_equal(tree.find(targets), np.searchsorted(np.cumsum(values), targets))


def _set_deduplicated(nodes: np.ndarray, leaves: int, idx: np.ndarray, values: np.ndarray) -> None:
    """The sum tree's write as first written: parents deduplicated level by level (np.unique)."""
    i = np.asarray(idx, np.int64) + leaves
    nodes[i] = values
    while i.size and i[0] > 1:
        i = np.unique(i // 2)
        nodes[i] = nodes[2 * i] + nodes[2 * i + 1]


def _find_where(nodes: np.ndarray, leaves: int, targets: np.ndarray) -> np.ndarray:
    i = np.ones(len(targets), np.int64)
    rest = np.asarray(targets, np.float64).copy()
    while i[0] < leaves:
        left = nodes[2 * i]
        right = rest > left
        rest = np.where(right, rest - left, rest)
        i = 2 * i + right
    return i - leaves


def test_the_sum_tree_keeps_the_bits_of_its_first_version() -> None:
    """The faster write (no deduplication) and descent (no np.where) give every node and every found
    index bit for bit as the first version did, over many writes with repeated indices, so td7 runs and
    their checkpoints are unchanged by them."""
    rng = np.random.default_rng(11)
    tree = SumTree(5000)
    nodes = np.zeros_like(tree.nodes)
    for _ in range(200):
        idx = rng.integers(0, 5000, 256)
        idx[:8] = idx[8]  # repeated indices: the last value wins in both
        values = rng.uniform(1.0, 3.0, 256) ** rng.uniform(0.2, 2.0)
        tree.set(idx, values)
        _set_deduplicated(nodes, tree.leaves, idx, values)
        np.testing.assert_array_equal(tree.nodes, nodes)
        targets = rng.random(256) * tree.total
        np.testing.assert_array_equal(tree.find(targets), _find_where(nodes, tree.leaves, targets))


def test_prioritized_replay_gives_new_rows_the_max_priority_and_resets_it() -> None:
    buf = PrioritizedReplay(8, 1, 1)
    for i in range(3):
        buf.add(np.array([i], np.float32), np.zeros(1, np.float32), 0.0, np.array([i + 1.0]), False)
    np.testing.assert_array_equal(buf.tree.values(3), [1.0, 1.0, 1.0])  # max priority starts at 1
    buf.update_priority(np.array([0, 2]), np.array([4.0, 2.5]))
    assert buf.max_priority == 4.0
    buf.add(np.array([3.0], np.float32), np.zeros(1, np.float32), 0.0, np.array([4.0]), False)
    assert buf.tree.values(4)[3] == 4.0  # a new transition gets the highest priority seen
    buf.update_priority(np.array([0, 3]), np.array([1.5, 1.5]))
    assert buf.max_priority == 4.0  # the highest seen, not stored
    buf.reset_max_priority()
    assert buf.max_priority == 2.5  # now the highest stored
    again = PrioritizedReplay.from_arrays(buf.arrays())
    np.testing.assert_array_equal(again.tree.values(4), buf.tree.values(4))
    assert again.max_priority == 2.5 and again.tree.total == buf.tree.total


def test_targets_are_copied_hard_at_update_250_and_not_before() -> None:
    agent = TD7(_tiny(), 3, 2)
    update = jax.jit(agent.update)
    state = agent.init(jax.random.PRNGKey(0))
    start = state
    rng = np.random.default_rng(1)
    for _ in range(249):
        state, _, _ = update(state, _batch(rng))
    leaves = jax.tree.leaves
    for name in ("actor_target", "critic_target", "fixed_encoder", "fixed_encoder_target"):
        src = getattr(start, {"actor_target": "actor", "critic_target": "critic"}.get(name, "encoder"))
        for a, b in zip(leaves(getattr(state, name)), leaves(src), strict=True):
            np.testing.assert_array_equal(a, b)  # untouched for 249 updates
    assert float(state.target_max) == 0.0 and float(state.target_min) == 0.0
    before = state
    state, _, _ = update(state, _batch(rng))
    assert int(state.step) == 250
    for target, online in (
        ("actor_target", "actor"),
        ("critic_target", "critic"),
        ("fixed_encoder", "encoder"),
    ):
        for a, b in zip(leaves(getattr(state, target)), leaves(getattr(state, online)), strict=True):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(leaves(state.fixed_encoder_target), leaves(before.fixed_encoder), strict=True):
        np.testing.assert_array_equal(a, b)  # the fixed target takes the fixed encoder before its copy
    assert float(state.target_max) == float(state.value_max) and float(state.target_min) == float(
        state.value_min
    )
    assert float(state.value_max) > float(state.value_min)


def test_the_target_clips_the_bootstrap_value_to_the_range_of_the_last_copy() -> None:
    agent = TD7(_tiny(policy_noise=0.0), 3, 2)
    state = agent.init(jax.random.PRNGKey(2)).replace(
        target_min=jnp.float32(-0.01), target_max=jnp.float32(0.01)
    )
    batch = _batch(np.random.default_rng(4))
    y = np.asarray(agent.target(state, batch, jax.random.PRNGKey(0)))
    zs = agent.zs(state.fixed_encoder_target, batch.next_obs)
    a2 = agent.actor_net.apply(state.actor_target, batch.next_obs, zs)
    q = agent.critic_net.apply(
        state.critic_target, batch.next_obs, a2, agent.zsa(state.fixed_encoder_target, zs, a2), zs
    )
    bootstrap = np.clip(np.min(np.asarray(q), 0), -0.01, 0.01)
    assert np.any(np.abs(np.min(np.asarray(q), 0)) > 0.01)  # the clip matters for this batch
    by_hand = np.asarray(batch.reward) + 0.99 * (1 - np.asarray(batch.terminated)) * bootstrap
    np.testing.assert_allclose(y, by_hand, rtol=1e-6, atol=1e-7)
    unclipped = TD7(_tiny(policy_noise=0.0, value_clip=False), 3, 2)
    y2 = np.asarray(unclipped.target(state, batch, jax.random.PRNGKey(0)))
    raw = np.asarray(batch.reward) + 0.99 * (1 - np.asarray(batch.terminated)) * np.min(np.asarray(q), 0)
    np.testing.assert_allclose(y2, raw, rtol=1e-6, atol=1e-7)
    # The update tracks the range of every target seen: max and min of y over the batch.
    new, _, _ = agent.update(state, batch)
    assert float(new.value_max) == pytest.approx(y.max()) and float(new.value_min) == pytest.approx(y.min())


def test_the_checkpoint_rule_on_a_scripted_sequence_of_episodes() -> None:
    rule = CheckpointSchedule(episodes=3, after=6, reset_weight=0.5)
    # One-episode assessments: each passes while its return is not below the best minimum so far.
    assert rule.episode_end(2, 10.0) == (True, 2)  # first: -1e8 < 10 passes; best 10; train 2
    assert rule.episode_end(3, 5.0) == (False, 3)  # 5 < 10: fails at once, train 3, no checkpoint
    assert rule.episode_end(1, 12.0) == (True, 1)  # passes, best 12
    for done in range(7):  # before each update of the bursts: the 7th starts with 6 done, the switch
        rule.before_update(done)
    assert rule.best_min_return == 6.0 and rule.max_eps_before_update == 3  # 12 * 0.5, 3 episodes
    assert rule.episode_end(2, 7.0) == (False, 0)  # assessment 1 of 3: min 7 >= 6, go on
    assert rule.episode_end(2, 9.0) == (False, 0)  # 2 of 3
    assert rule.episode_end(2, 6.5) == (True, 6)  # 3 of 3 pass with min 6.5: checkpoint, train 6
    assert rule.best_min_return == 6.5
    assert rule.episode_end(4, 8.0) == (False, 0)
    assert rule.episode_end(3, 6.0) == (False, 7)  # 6 < 6.5: the assessment ends early, 4 + 3 updates
    assert (rule.eps_since_update, rule.timesteps_since_update, rule.min_return) == (0, 0, 1e8)


def test_td7_settings_need_the_td7_algorithm_and_td7_refuses_what_it_lacks() -> None:
    with pytest.raises(ConfigError, match="lap is a td7 setting: add --set algorithm=td7"):
        preset("fujimoto", lap=False)
    with pytest.raises(ConfigError, match="num_critics=1 is not part of td7"):
        preset("td7", num_critics=1)
    assert preset("td7").algorithm == "td7" and preset("td7").start_steps == 25_000


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"hidden_sizes": (400, 300)}, r"one width .*hidden_sizes=W,W such as 256,256, got 400,300"),
        ({"hidden_sizes": (256, 256, 256)}, r"one width .*hidden_sizes=W,W .*got 256,256,256"),
        ({"actor_hidden_sizes": (512, 256)}, r"one width .*actor_hidden_sizes=W,W .*got 512,256"),
        ({"critic_hidden_sizes": (256,)}, r"one width .*critic_hidden_sizes=W,W .*got 256"),
    ],
)
def test_td7_refuses_widths_its_networks_cannot_build(changes, message) -> None:
    """TD7's networks read one width each; 400,300 or uneven widths would be built as 400-400, so they are
    refused in one line; one width per network, the actor's apart from the critics', is honoured."""
    with pytest.raises(ConfigError, match=message):
        preset("td7", **changes)
    config = preset("td7", actor_hidden_sizes=(128, 128), critic_hidden_sizes=(512, 512))
    from td3.agent.td7 import TD7

    agent = TD7(config, 5, 2)
    assert (agent.actor_net.hidden, agent.critic_net.hidden) == (128, 512)

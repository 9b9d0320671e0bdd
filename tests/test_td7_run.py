"""TD7 runs end to end on the classic loop: an interrupted and resumed td7 run equals an uninterrupted one
bit for bit (encoders and their copies, priorities, the checkpoint policy and its counters), the checkpoint
policy is what evaluation and td3.load use, and td7 learns Pendulum."""

import json

import gymnasium as gym
import jax
import numpy as np
import pytest
import tiny_pendulum
from test_resume import _eval_rows, _interrupting_factory, _same_bits

import td3
from td3.agent.config import preset
from td3.agent.lap import PrioritizedReplay
from td3.store import checkpoint


def _tiny(**changes) -> td3.TD3Config:
    # Pendulum's episodes are 200 steps: updates start at the episode ending after step 300 (at 400),
    # bursts of 200 follow at 600, 800, ...; the assessments lengthen to 2 episodes after 300 updates.
    fields = {k: v for k, v in tiny_pendulum.FIELDS.items() if k != "hidden_sizes"}
    return preset(
        "td7",
        **{
            **fields,
            "hidden_sizes": (16, 16),
            "zs_dim": 8,
            "encoder_hidden": 16,
            "target_update_rate": 50,
            "checkpoint_after": 300,
            "checkpoint_episodes": 2,
            "eval_every": 400,
            "checkpoint_every": 500,
            "log_every": 1000,
            **changes,
        },
    )


@pytest.mark.parametrize("changes", [{}, {"policy_checkpoints": False, "lap": False}], ids=["td7", "ablated"])
def test_an_interrupted_td7_run_resumes_to_the_same_bits(tmp_path, changes) -> None:
    config = _tiny(**changes)
    straight = td3.train(
        lambda: gym.make("Pendulum-v1"), config, steps=1300, seed=2, out=tmp_path / "a", progress=False
    )
    first = td3.train(
        _interrupting_factory("Pendulum-v1", 700),
        config,
        steps=1300,
        seed=2,
        out=tmp_path / "b",
        progress=False,
    )
    assert first.interrupted and first.steps == 700
    resumed = td3.resume(tmp_path / "b", env=lambda: gym.make("Pendulum-v1"), progress=False)
    assert resumed.steps == 1300
    assert _same_bits(straight.state, resumed.state)
    assert int(straight.state.step) == (800 if config.policy_checkpoints else 1300 - 400)
    assert _eval_rows(tmp_path / "a") == _eval_rows(tmp_path / "b")
    assert (tmp_path / "a" / "episodes.csv").read_text() == (tmp_path / "b" / "episodes.csv").read_text()
    groups, meta = checkpoint.load(tmp_path / "b" / "checkpoints")
    if config.lap:
        replay = PrioritizedReplay.from_arrays(groups["replay"])
        assert replay.tree.values(replay.size).max() > 1.0  # the priorities were saved, not reset to 1
        assert meta["td7"]["schedule"]["max_eps_before_update"] == 2  # past checkpoint_after
    assert meta["td7"]["allow_train"] is True


def test_evaluation_and_load_use_the_checkpoint_policy(tmp_path) -> None:
    result = td3.train("Pendulum-v1", _tiny(), steps=1000, seed=1, out=tmp_path / "r", progress=False)
    state = result.state
    loaded = td3.load(tmp_path / "r")
    leaves = jax.tree.leaves
    deployed = {"actor": state.checkpoint_actor, "encoder": state.checkpoint_encoder}
    assert all(
        np.array_equal(a, b) for a, b in zip(leaves(loaded.policy.actor), leaves(deployed), strict=True)
    )
    assert not all(
        np.array_equal(a, b) for a, b in zip(leaves(state.actor), leaves(state.checkpoint_actor), strict=True)
    )
    obs = np.zeros(3, np.float32)
    np.testing.assert_allclose(loaded.policy(obs), result.policy()(obs), rtol=0, atol=0)
    record = json.loads((tmp_path / "r" / "config.json").read_text())
    assert record["config"]["algorithm"] == "td7"
    # td3 eval runs the checkpoint policy: its returns equal those of the deployed parameters' policy.
    from td3.use.evaluate import evaluate_run

    (returns, lengths, _), step = evaluate_run(tmp_path / "r", episodes=2, seed=1000)
    assert step == 1000 and list(lengths) == [200, 200]
    env = gym.make("Pendulum-v1")
    by_hand = []
    for i in range(2):
        o, _ = env.reset(seed=1000 + i)
        total, done = 0.0, False
        while not done:
            o, r, term, trunc, _ = env.step(loaded.policy(np.asarray(o, np.float32)))
            total, done = total + r, term or trunc
        by_hand.append(total)
    np.testing.assert_allclose(returns, by_hand, rtol=1e-3)  # a batch of 10 rows rounds a little otherwise


def test_the_vectorized_loop_refuses_td7_in_one_line() -> None:
    from td3.training import vector

    with pytest.raises(td3.ConfigError, match="td7 runs on the classic loop"):
        vector.train("playground:CartpoleBalance", preset("td7"), steps=10)


def test_td7_learns_pendulum(tmp_path) -> None:
    """Pendulum-v1 with td7's learner at small widths: from about -1400 (random) to above -400 within 6000
    steps (measured: -142 at 6000, seed 0). Policy checkpoints are off here: on Pendulum one lucky start
    (an episode begun upright scores about 0 with any policy) sets a bar that one-episode assessments of
    later policies cannot pass, so the checkpoint policy stays an early one; see docs/td7.md."""
    config = preset(
        "td7",
        "Pendulum-v1",
        hidden_sizes=(64, 64),
        zs_dim=32,
        encoder_hidden=64,
        eval_every=6000,
        eval_episodes=5,
        policy_checkpoints=False,
    )
    result = td3.train("Pendulum-v1", config, steps=6000, seed=0, out=tmp_path / "p", progress=False)
    assert result.eval_returns.mean() > -400, result.eval_returns

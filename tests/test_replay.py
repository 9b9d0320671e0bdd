"""The ring buffer: wrap-around, uniform sampling, one copy of each observation, lossless round trip."""

import numpy as np
import pytest

from td3.agent.replay import ReplayBuffer


class PlainBuffer:
    """The textbook buffer, (s, a, r, s', d) rows, as the reference for what sampling must return."""

    def __init__(self, capacity: int) -> None:
        self.rows: list[tuple] = []
        self.capacity, self.pos = capacity, 0

    def add(self, *row) -> None:
        if len(self.rows) < self.capacity:
            self.rows.append(row)
        else:
            self.rows[self.pos] = row
        self.pos = (self.pos + 1) % self.capacity


def _episodes(n: int, seed: int):
    """Transitions of random-length episodes, some terminated, some truncated, in episode order."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=3).astype(np.float32)
    for _ in range(n):
        nxt = rng.normal(size=3).astype(np.float32)
        end = rng.uniform()
        terminated, truncated = end < 0.1, 0.1 <= end < 0.2
        yield obs, rng.normal(size=2).astype(np.float32), float(rng.normal()), nxt, terminated, truncated
        obs = rng.normal(size=3).astype(np.float32) if terminated or truncated else nxt


@pytest.mark.parametrize(("capacity", "n"), [(7, 5), (7, 7), (7, 40), (50, 333)])
def test_sampling_matches_the_plain_buffer(capacity: int, n: int) -> None:
    buf, plain = ReplayBuffer(capacity, 3, 2), PlainBuffer(capacity)
    for obs, act, rew, nxt, term, trunc in _episodes(n, seed=n):
        buf.add(obs, act, rew, nxt, term, trunc)
        plain.add(obs, act, rew, nxt, float(term))
    assert len(buf) == min(n, capacity)
    batch = buf.sample(np.random.default_rng(1), 500)
    idx = np.random.default_rng(1).integers(0, len(buf), size=500)  # the same draws
    for k, field in enumerate(("obs", "action", "reward", "next_obs", "terminated")):
        expected = np.asarray([plain.rows[i][k] for i in idx], np.float32)
        np.testing.assert_array_equal(getattr(batch, field), expected, err_msg=field)


def test_rounds_of_batches_match_the_plain_buffer() -> None:
    # update_every > 1 draws a round's mini-batches at once: (rounds, batch) indices, same rows.
    buf, plain = ReplayBuffer(50, 3, 2), PlainBuffer(50)
    for obs, act, rew, nxt, term, trunc in _episodes(333, seed=3):
        buf.add(obs, act, rew, nxt, term, trunc)
        plain.add(obs, act, rew, nxt, float(term))
    batch = buf.sample(np.random.default_rng(2), 40, rounds=6)
    idx = np.random.default_rng(2).integers(0, len(buf), size=(6, 40))
    assert batch.obs.shape == (6, 40, 3) and batch.reward.shape == (6, 40)
    for k, field in enumerate(("obs", "action", "reward", "next_obs", "terminated")):
        expected = np.asarray([[plain.rows[i][k] for i in row] for row in idx], np.float32)
        np.testing.assert_array_equal(getattr(batch, field), expected, err_msg=field)


def test_each_observation_is_stored_once() -> None:
    buf = ReplayBuffer(1000, 3, 2)
    for row in _episodes(1000, seed=0):
        buf.add(*row)
    # obs ring: one row per transition plus the pending next; finals only at episode ends.
    assert buf.obs.shape[0] == 1001 and buf.finals < 300


def test_out_of_order_add_is_refused() -> None:
    buf = ReplayBuffer(4, 1, 1)
    buf.add(np.zeros(1), np.zeros(1), 0.0, np.ones(1), False)
    with pytest.raises(ValueError, match="out of episode order"):
        buf.add(np.full(1, 5.0), np.zeros(1), 0.0, np.ones(1), False)


def test_sampling_is_uniform_and_seeded() -> None:
    buf = ReplayBuffer(10, 1, 1)
    for i in range(4):
        buf.add(np.full(1, i), np.zeros(1), float(i), np.full(1, i + 1), False)
    batch = buf.sample(np.random.default_rng(0), 4000)
    counts = np.bincount(batch.reward.astype(int), minlength=4)
    assert counts.sum() == 4000 and np.all(np.abs(counts - 1000) < 120)  # ~4 sigma for binomial(4000, 1/4)
    np.testing.assert_array_equal(batch.next_obs - batch.obs, np.ones((4000, 1)))


def test_arrays_round_trip() -> None:
    buf = ReplayBuffer(8, 3, 2)
    for row in _episodes(21, seed=3):
        buf.add(*row)
    back = ReplayBuffer.from_arrays(buf.arrays())
    a, b = buf.sample(np.random.default_rng(5), 64), back.sample(np.random.default_rng(5), 64)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert (back.pos, back.size, back.added, back.finals) == (buf.pos, buf.size, buf.added, buf.finals)
    bad = buf.arrays()
    bad["reward"] = bad["reward"][:3]
    with pytest.raises(ValueError, match="counters do not match"):
        ReplayBuffer.from_arrays(bad)
    del bad["obs"]
    with pytest.raises(ValueError, match="lack"):
        ReplayBuffer.from_arrays(bad)

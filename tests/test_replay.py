"""The ring buffer: wrap-around, uniform sampling, and a lossless round trip through arrays."""

import numpy as np
import pytest

from td3.replay import ReplayBuffer


def _fill(buf: ReplayBuffer, n: int) -> None:
    for i in range(n):
        buf.add(np.full(2, i), np.full(1, -i), float(i), np.full(2, i + 1), i % 2 == 0)


def test_ring_buffer_overwrites_the_oldest() -> None:
    buf = ReplayBuffer(5, 2, 1)
    _fill(buf, 7)
    assert len(buf) == 5 and buf.pos == 2
    assert sorted(buf.reward.tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    np.testing.assert_array_equal(buf.next_obs[:, 0] - buf.obs[:, 0], np.ones(5))


def test_sampling_is_uniform_and_seeded() -> None:
    buf = ReplayBuffer(10, 2, 1)
    _fill(buf, 4)
    batch = buf.sample(np.random.default_rng(0), 4000)
    counts = np.bincount(batch.reward.astype(int), minlength=4)
    assert counts.sum() == 4000 and np.all(np.abs(counts - 1000) < 120)  # ~4 sigma for binomial(4000, 1/4)
    again = buf.sample(np.random.default_rng(0), 4000)
    np.testing.assert_array_equal(batch.obs, again.obs)
    np.testing.assert_array_equal(batch.terminated, (batch.reward % 2 == 0).astype(np.float32))


def test_arrays_round_trip() -> None:
    buf = ReplayBuffer(8, 2, 1)
    _fill(buf, 11)
    back = ReplayBuffer.from_arrays(buf.arrays())
    for name in ("obs", "action", "reward", "next_obs", "terminated"):
        np.testing.assert_array_equal(getattr(back, name), getattr(buf, name))
    assert (back.pos, back.size, back.capacity) == (buf.pos, buf.size, buf.capacity)
    bad = buf.arrays()
    bad["reward"] = bad["reward"][:3]
    with pytest.raises(ValueError, match="holds 3 rows"):
        ReplayBuffer.from_arrays(bad)

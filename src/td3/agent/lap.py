"""LAP (Fujimoto, Meger and Precup 2020): prioritized replay with the loss that makes it unbiased, as TD7
uses it (min_priority 1, alpha 0.4).

- priority of a sampled transition: ``max(|TD error| over the critics, min_priority) ** alpha``; a new
  transition gets the highest priority seen so far, which is reset to the highest stored one at every hard
  target copy (td3.agent.td7);
- the critic's loss: the Huber loss at threshold min_priority, ``0.5 x^2`` below it and
  ``min_priority * x`` above, summed over the critics and averaged over the batch; no importance weights.

Sampling is proportional to priority from a sum tree (``SumTree``): a complete binary tree of partial sums
held in one numpy array, written and descended for a whole batch at a time, one level per numpy call. With
a 1M buffer a batch of 256 is drawn and its priorities written back in about 0.1-0.2 ms each, where a
cumulative sum over the whole buffer (the authors' torch.cumsum, then searchsorted) reads every priority
for every batch. ``benchmarks/bench.py --td7`` reports what a burst spends outside the update
(``burst_outside_update_ms``): this sampling and write-back, the batch's transfer and the sync.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from td3.agent.replay import ReplayBuffer
from td3.agent.update import Batch


def priority(td_abs: jax.Array, alpha: float, min_priority: float) -> jax.Array:
    """LAP's priority of each row: max over the critics (axis 0) of |TD error|, floored, to the alpha."""
    return jnp.maximum(jnp.max(td_abs, axis=0), min_priority) ** alpha


def huber(td_abs: jax.Array, min_priority: float) -> jax.Array:
    """LAP's loss: 0.5 x^2 where x < min_priority, else min_priority * x; summed over the critics (axis 0),
    averaged over the batch."""
    per = jnp.where(td_abs < min_priority, 0.5 * td_abs**2, min_priority * td_abs)
    return jnp.mean(jnp.sum(per, axis=0))


class SumTree:
    """Partial sums of ``capacity`` non-negative values: set many, find many, total, all vectorized."""

    def __init__(self, capacity: int) -> None:
        self.leaves = 1 << max(0, (capacity - 1).bit_length())  # a power of two >= capacity
        self.nodes = np.zeros(2 * self.leaves, np.float64)  # heap order: root 1, leaves at [leaves, 2 leaves)

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    def values(self, n: int) -> np.ndarray:
        """The first ``n`` values."""
        return self.nodes[self.leaves : self.leaves + n]

    @property
    def depth(self) -> int:
        """Levels below the root: log2 of the leaves."""
        return self.leaves.bit_length() - 1

    def set(self, idx: np.ndarray, values: np.ndarray) -> None:
        """values[k] at index idx[k] (a repeated index takes its last value), partial sums recomputed.

        Each level's parents are recomputed from their two children; a parent shared by several indices
        is recomputed as often, to the same sum (cheaper than deduplicating the indices at every level).
        """
        nodes = self.nodes
        i = np.asarray(idx, np.int64) + self.leaves
        nodes[i] = values
        for _ in range(self.depth):
            i = i >> 1
            left = i << 1
            nodes[i] = nodes.take(left) + nodes.take(left + 1)

    def find(self, targets: np.ndarray) -> np.ndarray:
        """For each target in [0, total): the first index whose running sum reaches it (as
        ``searchsorted(cumsum(values), target)`` would give)."""
        nodes = self.nodes
        i = np.ones(len(targets), np.int64)
        rest = np.array(targets, np.float64)
        for _ in range(self.depth):
            i <<= 1
            left = nodes.take(i)
            right = rest > left
            rest -= left * right  # left where the target lies right of it, exactly 0.0 elsewhere
            i += right
        return i - self.leaves


class PrioritizedReplay(ReplayBuffer):
    """The host ring buffer of td3.agent.replay with LAP's priorities beside it."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        super().__init__(capacity, obs_dim, act_dim)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0

    @staticmethod
    def row_bytes(obs_dim: int, act_dim: int) -> int:
        """ReplayBuffer's bytes a transition, plus the sum tree's: up to four float64 nodes a row (its
        leaves are the capacity rounded up to a power of two, and as many inner nodes)."""
        return ReplayBuffer.row_bytes(obs_dim, act_dim) + 32

    def add(self, *transition: Any, **flags: Any) -> None:
        """ReplayBuffer.add (same arguments); the new row's priority is the highest seen so far."""
        i = self.pos
        super().add(*transition, **flags)
        self.tree.set(np.array([i]), np.array([self.max_priority]))

    def sample_prioritized(self, rng: np.random.Generator, batch_size: int) -> tuple[Batch, np.ndarray]:
        """A mini-batch drawn in proportion to priority (with replacement), and its indices."""
        targets = rng.random(batch_size) * self.tree.total
        idx = np.minimum(self.tree.find(targets), self.size - 1)
        return self.gather(idx), idx

    def update_priority(self, idx: np.ndarray, values: np.ndarray) -> None:
        """The sampled rows' new priorities; the highest seen so far rises with them."""
        values = np.asarray(values, np.float64)
        self.tree.set(idx, values)
        self.max_priority = max(float(values.max()), self.max_priority)

    def reset_max_priority(self) -> None:
        """The highest priority seen becomes the highest one stored (at every hard target copy)."""
        self.max_priority = float(self.tree.values(self.size).max()) if self.size else 1.0

    @staticmethod
    def layout(
        capacity: int, obs_dim: int, act_dim: int
    ) -> dict[str, tuple[np.dtype, tuple[int | None, ...], int]]:
        out = ReplayBuffer.layout(capacity, obs_dim, act_dim)
        out["priority"] = (np.dtype(np.float64), (None,), capacity)
        out["max_priority"] = (np.dtype(np.float64), (), 1)
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        out = super().arrays()
        out["priority"] = self.tree.values(self.size).copy()
        out["max_priority"] = np.asarray(self.max_priority, np.float64)
        return out

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> PrioritizedReplay:
        base = ReplayBuffer.from_arrays(data)
        buf = cls.__new__(cls)  # the arrays already loaded, not a second set
        buf.__dict__.update(base.__dict__)
        buf.tree = SumTree(base.capacity)
        try:
            prio = np.asarray(data["priority"], np.float64)
            buf.max_priority = float(data["max_priority"])
        except KeyError as err:
            raise ValueError(f"replay arrays lack {err}") from None
        if prio.shape != (base.size,) or not np.all(np.isfinite(prio)) or np.any(prio < 0):
            raise ValueError(f"replay priorities have shape {prio.shape} or values outside [0, inf)")
        buf.tree.set(np.arange(base.size), prio)
        return buf

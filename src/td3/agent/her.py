"""Hindsight Experience Replay (Andrychowicz et al. 2017, arXiv 1707.01495): the replay memory of
td3.agent.replay, with every transition's episode boundaries, relabeling goals as it samples.

A goal env's flat observation holds its achieved goal and its desired goal in known columns
(``Relabel.achieved`` and ``Relabel.desired``, from config.json's ``goal``). A mini-batch is drawn
uniformly from the transitions of finished episodes (step 4); then the first ``k / (k + 1)`` of its rows
(204 of 256 for k = 4) get a new desired goal, in s and in s' alike, taken from the same episode:

- ``future``: the goal achieved after a transition t' drawn uniformly from this one to the episode's
  last (Andrychowicz et al.'s `future`; t' = t gives the goal this very step reached);
- ``final``: the goal achieved at the end of the episode;
- ``episode``: the goal achieved after any transition of the episode still stored;

and their reward recomputed as ``reward(achieved goal of s', new goal)`` by the env's vectorized
compute_reward (td3.envs.goals). The other rows keep the env's own goal and reward. Episodes never mix:
t' lies between the episode's first and last transition. The stored ``terminated`` flag is kept (the Fetch
tasks end by their time limit only, so every transition bootstraps). The buffer knows nothing of the env
that fills it: which family it trains (Fetch, Panda, a test's point) is only ``Relabel``'s columns and
function.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from td3.agent.replay import ReplayBuffer
from td3.agent.update import Batch

STRATEGIES = ("future", "final", "episode")


@dataclass(frozen=True)
class Relabel:
    """How to relabel: the goal columns of the flat observation ([start, stop) each), the reward of a
    batch of (achieved, desired) goals, the strategy and k."""

    achieved: tuple[int, int]
    desired: tuple[int, int]
    reward: Callable[[np.ndarray, np.ndarray], np.ndarray]
    strategy: str = "future"
    k: int = 4

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"HER strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        a, d = self.achieved, self.desired
        if a[1] - a[0] != d[1] - d[0] or a[1] <= a[0]:
            raise ValueError(f"achieved goal columns {a} and desired goal columns {d} differ in size")

    def relabeled(self, batch_size: int) -> int:
        """Rows of a mini-batch that get a new goal: floor(batch_size * k / (k + 1))."""
        return batch_size * self.k // (self.k + 1)


class HerReplay(ReplayBuffer):
    """ReplayBuffer plus each transition's episode (absolute indices of its first and last transition)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, relabel: Relabel) -> None:
        super().__init__(capacity, obs_dim, act_dim)
        self.relabel = relabel
        self.ep_start = np.zeros((capacity,), np.int64)  # absolute index of the episode's first transition
        self.ep_end = np.zeros((capacity,), np.int64)  # ... and of its last, once the episode ended
        self.closed = 0  # absolute index one past the last transition of a finished episode

    @staticmethod
    def row_bytes(obs_dim: int, act_dim: int) -> int:
        """ReplayBuffer's bytes a transition, plus its episode's first and last index."""
        return ReplayBuffer.row_bytes(obs_dim, act_dim) + 16

    @property
    def sampleable(self) -> int:
        """Transitions of finished episodes still stored: only they are sampled."""
        return max(0, self.closed - (self.added - self.size))

    def add(self, *transition: Any, **flags: Any) -> None:
        """ReplayBuffer.add (same arguments); at an episode's end, every transition of it learns where the
        episode ends."""
        a, i = self.added, self.pos
        super().add(*transition, **flags)
        self.ep_start[i] = self.closed  # episodes are contiguous: this one began after the last to end
        if not self._episode_open:  # this transition ended its episode (terminated or truncated)
            self.ep_end[np.arange(self.closed, a + 1) % self.capacity] = a
            self.closed = a + 1

    def sample(self, rng: np.random.Generator, batch_size: int, rounds: int | None = None) -> Batch:
        """Step 4 with HER: a mini-batch from finished episodes, its first k/(k+1) rows relabeled.

        With ``rounds``, that many mini-batches in one draw, stacked on a leading axis.
        """
        oldest = self.added - self.size
        if self.closed <= oldest:
            raise ValueError("HER samples finished episodes, and none is stored yet")
        shape = (batch_size,) if rounds is None else (rounds, batch_size)
        absolute = rng.integers(oldest, self.closed, size=shape)
        batch = self.gather(absolute % self.capacity)
        her = np.zeros(shape, bool)
        her[..., : self.relabel.relabeled(batch_size)] = True
        rows = np.flatnonzero(her)
        source = absolute.reshape(-1)[rows]
        goal = self.goals_for(rng, source)
        (a0, a1), (d0, d1) = self.relabel.achieved, self.relabel.desired
        # Views of gather's arrays (numpy, its own copies), so the batch itself is relabeled.
        obs = np.asarray(batch.obs).reshape(-1, batch.obs.shape[-1])
        next_obs = np.asarray(batch.next_obs).reshape(-1, batch.next_obs.shape[-1])
        reward = np.asarray(batch.reward).reshape(-1)
        obs[rows, d0:d1] = goal
        next_obs[rows, d0:d1] = goal
        reward[rows] = self.relabel.reward(next_obs[rows, a0:a1], goal)
        return batch

    def future_range(self, source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For transitions at absolute indices ``source``: the first and last absolute index of the
        transitions whose achieved goal the strategy may take (inclusive)."""
        ring = source % self.capacity
        end = self.ep_end[ring]
        if self.relabel.strategy == "future":
            return source, end
        if self.relabel.strategy == "final":
            return end, end
        return np.maximum(self.ep_start[ring], self.added - self.size), end  # episode: what is still stored

    def goals_for(self, rng: np.random.Generator, source: np.ndarray) -> np.ndarray:
        """New desired goals for transitions at absolute indices ``source``: achieved goals of s' of
        transitions of the same episode, drawn as the strategy says."""
        first, last = self.future_range(source)
        chosen = last if self.relabel.strategy == "final" else rng.integers(first, last + 1)
        a0, a1 = self.relabel.achieved
        return self.next_obs_at(chosen % self.capacity)[:, a0:a1]

    @staticmethod
    def layout(
        capacity: int, obs_dim: int, act_dim: int
    ) -> dict[str, tuple[np.dtype, tuple[int | None, ...], int]]:
        out = ReplayBuffer.layout(capacity, obs_dim, act_dim)
        out["ep_start"] = out["ep_end"] = (np.dtype(np.int64), (None,), capacity)
        out["closed"] = (np.dtype(np.int64), (), 1)
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        out = super().arrays()
        out["ep_start"], out["ep_end"] = self.ep_start[: self.size], self.ep_end[: self.size]
        out["closed"] = np.asarray(self.closed, np.int64)
        return out

    @classmethod
    def from_arrays(cls, data: dict[str, Any], relabel: Relabel | None = None) -> HerReplay:  # type: ignore[override]
        """Rebuild from ``arrays()``'s output with ``relabel``; ValueError on anything inconsistent,
        including an episode index that would make a relabeled goal cross an episode's boundary."""
        if relabel is None:
            raise ValueError("a HER buffer needs its Relabel")
        base = ReplayBuffer.from_arrays(data)
        buf = cls.__new__(cls)  # the arrays already loaded, not a second set
        buf.__dict__.update(base.__dict__)
        buf.relabel = relabel
        try:
            start, end, closed = data["ep_start"], data["ep_end"], int(data["closed"])
        except KeyError as err:
            raise ValueError(f"replay arrays lack {err}") from None
        n, oldest = base.size, base.added - base.size
        if start.shape != (n,) or end.shape != (n,) or not 0 <= closed <= base.added:
            raise ValueError("replay episode indices do not match its arrays")
        buf.ep_start, buf.ep_end = np.zeros((base.capacity,), np.int64), np.zeros((base.capacity,), np.int64)
        buf.ep_start[:n], buf.ep_end[:n] = start, end
        buf.closed = closed
        if closed > oldest:  # every finished transition's episode must hold it and end before `closed`
            absolute = np.arange(oldest, closed)
            ring = absolute % base.capacity
            if np.any(buf.ep_start[ring] > absolute) or np.any(buf.ep_end[ring] < absolute):
                raise ValueError("replay episode indices do not hold their transitions")
            if np.any(buf.ep_end[ring] >= closed):
                raise ValueError("replay episode indices run past the last finished episode")
        return buf

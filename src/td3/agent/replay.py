"""The replay memory (step 1): a fixed-capacity ring buffer of transitions, on the host.

Each observation is stored once. Within an episode the next observation of transition i is the
observation of transition i + 1, so ``obs`` is a ring of ``capacity + 1`` rows, one row per transition
plus the pending next observation; only an episode's last transition (terminated or truncated) keeps
its next observation apart, in a second ring ``final_obs``. A 1M-transition Ant-v5 buffer is
therefore ~0.47 GB instead of ~0.87 GB. Sampling is uniform over stored transitions (step 4) with the
caller's seeded numpy Generator; the sampled batch is exactly what a plain (s, a, r, s', d) buffer
would return. ``arrays()`` / ``from_arrays`` give and take plain numpy arrays (no pickle).
"""

from __future__ import annotations

from typing import cast

import jax
import numpy as np

from td3.agent.update import Batch

_ARRAYS = ("obs", "final_obs", "action", "reward", "terminated", "obs_row", "next_row")
_COUNTERS = ("capacity", "pos", "size", "added", "finals")


class ReplayBuffer:
    """Ring buffer of (s, a, r, s', terminated); the oldest transition is overwritten when full.

    ``add`` must be called in episode order: unless the previous transition ended its episode, the
    next ``obs`` is the previous ``next_obs`` (checked).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        # np.zeros maps pages lazily: memory is touched only as rows are written.
        self.obs = np.zeros((capacity + 1, obs_dim), np.float32)
        self.final_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros((capacity,), np.float32)
        self.terminated = np.zeros((capacity,), np.float32)
        self.obs_row = np.zeros((capacity,), np.int64)  # row of obs holding s
        self.next_row = np.zeros((capacity,), np.int64)  # row of obs holding s', or -1 - row of final_obs
        self.pos = 0  # ring index of the next transition
        self.size = 0  # transitions stored
        self.added = 0  # transitions ever added (sets the obs ring's row)
        self.finals = 0  # episode ends ever added (sets the final_obs ring's row)
        self._episode_open = False

    @staticmethod
    def row_bytes(obs_dim: int, act_dim: int) -> int:
        """Memory one stored transition takes: its observation, action, reward, flag and two row indices.

        An episode's last transition also keeps its next observation (obs_dim * 4 more bytes, once per
        episode), not counted here.
        """
        return 4 * (obs_dim + act_dim + 2) + 2 * 8

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool = False,
    ) -> None:
        """Store one transition; ``terminated or truncated`` says it ends its episode."""
        i, row = self.pos, self.added % (self.capacity + 1)
        if self._episode_open:
            if not np.array_equal(self.obs[row], obs):
                raise ValueError("add() out of episode order: obs is not the previous transition's next_obs")
        else:
            self.obs[row] = obs
        self.obs_row[i] = row
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = float(terminated)
        if terminated or truncated:
            final = self.finals % self.capacity
            self.final_obs[final] = next_obs
            self.next_row[i] = -1 - final
            self.finals += 1
            self._episode_open = False
        else:
            nxt = (self.added + 1) % (self.capacity + 1)  # the row of the oldest obs, evicted with it
            self.obs[nxt] = next_obs
            self.next_row[i] = nxt
            self._episode_open = True
        self.added += 1
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    # --8<-- [start:sample]
    def sample(self, rng: np.random.Generator, batch_size: int, rounds: int | None = None) -> Batch:
        """Step 4: a mini-batch drawn uniformly, with replacement, from what is stored.

        With ``rounds``, that many mini-batches in one draw, stacked on a leading axis.
        """
        idx = rng.integers(0, self.size, size=batch_size if rounds is None else (rounds, batch_size))
        return self.gather(idx)
        # --8<-- [end:sample]

    @property
    def sampleable(self) -> int:
        """Transitions a mini-batch may be drawn from (HER's buffer: those of finished episodes only)."""
        return self.size

    def next_obs_at(self, idx: np.ndarray) -> np.ndarray:
        """s' of the transitions at ring indices ``idx`` (any shape), a new array."""
        nxt = self.next_row[idx]
        next_obs = self.obs[np.maximum(nxt, 0)]
        ends = nxt < 0  # episode ends: s' is in final_obs (a few rows per batch)
        if ends.any():
            next_obs[ends] = self.final_obs[-1 - nxt[ends]]
        return next_obs

    def gather(self, idx: np.ndarray) -> Batch:
        """The transitions at ring indices ``idx`` (any shape), as a Batch of that leading shape."""
        rows = (
            self.obs[self.obs_row[idx]],
            self.action[idx],
            self.reward[idx],
            self.next_obs_at(idx),
            self.terminated[idx],
        )
        # numpy arrays: every consumer of a host batch is a jitted function, which takes them as jax.Array
        return Batch(*cast("tuple[jax.Array, ...]", rows))

    @staticmethod
    def layout(
        capacity: int, obs_dim: int, act_dim: int
    ) -> dict[str, tuple[np.dtype, tuple[int | None, ...], int]]:
        """What ``arrays()`` writes, for checking a file before reading it: {name: (dtype, shape, longest)}.

        ``None`` marks the axis that grows with the rows written, at most ``longest`` long; scalars are
        the counters and the open-episode flag.
        """
        rows = {"obs": capacity + 1, "final_obs": capacity}
        out: dict[str, tuple[np.dtype, tuple[int | None, ...], int]] = {
            name: (np.dtype(np.float32), (None, obs_dim), rows[name]) for name in _ARRAYS[:2]
        }
        out["action"] = (np.dtype(np.float32), (None, act_dim), capacity)
        for name in ("reward", "terminated"):
            out[name] = (np.dtype(np.float32), (None,), capacity)
        for name in ("obs_row", "next_row"):
            out[name] = (np.dtype(np.int64), (None,), capacity)
        out.update({name: (np.dtype(np.int64), (), 1) for name in _COUNTERS})
        out["episode_open"] = (np.dtype(np.bool_), (), 1)
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The written part of every array, and the counters, for saving (``layout`` says what they are)."""
        obs_rows = min(self.added + 1, self.capacity + 1)
        out = {
            "obs": self.obs[:obs_rows],
            "final_obs": self.final_obs[: min(self.finals, self.capacity)],
            **{name: getattr(self, name)[: self.size] for name in _ARRAYS[2:]},
        }
        out.update({name: np.asarray(getattr(self, name), np.int64) for name in _COUNTERS})
        out["episode_open"] = np.asarray(self._episode_open)
        return out

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> ReplayBuffer:
        """Rebuild a buffer from ``arrays()``'s output; raises ValueError on anything inconsistent."""
        try:
            counters = {name: int(data[name]) for name in _COUNTERS}
            obs, action = data["obs"], data["action"]
            buf = cls(counters["capacity"], obs.shape[1], action.shape[1])
            for name in _ARRAYS:
                value = data[name]
                if value.shape[1:] != getattr(buf, name).shape[1:] or len(value) > len(getattr(buf, name)):
                    raise ValueError(f"replay array {name!r} has shape {value.shape}")
                getattr(buf, name)[: len(value)] = value
            episode_open = bool(data["episode_open"])
        except KeyError as err:
            raise ValueError(f"replay arrays lack {err}") from None
        buf.pos, buf.size, buf.added, buf.finals = (counters[k] for k in ("pos", "size", "added", "finals"))
        buf._episode_open = episode_open
        n = buf.size
        rows_ok = all(len(data[k]) == n for k in _ARRAYS[2:])
        if not (rows_ok and 0 <= buf.pos < buf.capacity and n == min(buf.added, buf.capacity)):
            raise ValueError("replay counters do not match its arrays")
        if n and (buf.obs_row[:n].max() > buf.capacity or buf.next_row[:n].max() > buf.capacity):
            raise ValueError("replay row indices out of range")
        if n and -1 - buf.next_row[:n].min() >= buf.capacity:
            raise ValueError("replay row indices out of range")
        return buf

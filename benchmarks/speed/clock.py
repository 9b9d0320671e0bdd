"""Timing the learning phase from the env's side: a wrapper that notes when the window opens and closes."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym


class StepClock(gym.Wrapper):
    """Records ``(perf_counter, time)`` when ``step()`` returns for the ``first``-th and ``last``-th time.

    ``barrier``, if given, is called at the ``first``-th return before the time is taken, so that
    parallel processes start their windows together.

    It also notes, from step ``first`` on, when each episode's first ``step()`` is called
    (``episode_starts``: steps made so far and ``perf_counter``). A learner that trains in bursts at
    episode ends (td7, the authors' TD7) has run the previous episode's burst by then, so between two such
    marks every env step was followed by its updates (``episode_window``).
    """

    def __init__(
        self, env: gym.Env, first: int, last: int, barrier: Callable[[], None] | None = None
    ) -> None:
        super().__init__(env)
        self.first, self.last, self.barrier = first, last, barrier
        self.calls = 0
        self.times: dict[int, tuple[float, float]] = {}
        self.episode_starts: list[tuple[int, float]] = []
        self._ended = False

    def step(self, action: Any) -> Any:
        if self._ended and self.calls >= self.first:
            self.episode_starts.append((self.calls, time.perf_counter()))
        out = self.env.step(action)
        self._ended = bool(out[2] or out[3])
        self.calls += 1
        if self.calls == self.first and self.barrier is not None:
            self.barrier()
        if self.calls in (self.first, self.last):
            self.times[self.calls] = (time.perf_counter(), time.time())
        return out


def file_barrier(folder: str, parties: int, name: str, timeout_s: float = 1800.0) -> Callable[[], None]:
    """A barrier between processes: each drops a file in ``folder`` and waits for ``parties`` files."""

    def wait() -> None:
        Path(folder, name).touch()
        deadline = time.monotonic() + timeout_s
        while len(os.listdir(folder)) < parties:
            if time.monotonic() > deadline:
                raise RuntimeError(f"barrier: only {len(os.listdir(folder))} of {parties} processes arrived")
            time.sleep(0.002)

    return wait


def window(clock: StepClock, first: int, last: int) -> dict[str, float]:
    """The learning-phase window between step-call ``first`` and ``last`` as a rate and wall times."""
    if first not in clock.times or last not in clock.times:
        raise RuntimeError(f"the run ended before env step {last} (made {clock.calls} steps)")
    (p1, w1), (p2, w2) = clock.times[first], clock.times[last]
    return {
        "env_steps_per_s": (last - first) / (p2 - p1),
        "seconds": p2 - p1,
        "wall_start": w1,
        "wall_end": w2,
    }


# episodes a burst learner runs past S+W+N: the skipped one, the window's last, one to close it
BURST_EPISODES = 3


def episode_window(clock: StepClock, first: int, last: int, skip: int = 1) -> dict[str, float]:
    """The rate over whole episodes, each with its burst of updates, for ``last - first`` env steps.

    The window opens at the episode start that comes ``skip`` episodes after the first one at or after
    step ``first``, and closes at the first episode start at least ``last - first`` steps later. With
    ``skip=1`` a learner that starts its bursts at the end of the first learning episode has run (and
    compiled) its first burst before the window opens, as it has in a long run. The run must go on for
    ``skip + 1`` more episodes past ``last``.
    """
    marks = clock.episode_starts
    after = [m for m in marks if m[0] >= first]
    begin = after[skip] if len(after) > skip else None
    end = next((m for m in after if begin is not None and m[0] >= begin[0] + last - first), None)
    if begin is None or end is None:
        raise RuntimeError(
            f"no {last - first} env steps of whole episodes after env step {first} and {skip} more "
            f"episodes (made {clock.calls} steps)"
        )
    return {
        "env_steps_per_s": (end[0] - begin[0]) / (end[1] - begin[1]),
        "steps": end[0] - begin[0],
        "seconds": end[1] - begin[1],
        "episodes": sum(1 for m in marks if begin[0] <= m[0] < end[0]),
        "first_step": begin[0],
    }


@dataclass(frozen=True)
class Phases:
    """S random steps, W warm-up learning steps, N measured learning steps."""

    start: int
    warmup: int
    measured: int

    @property
    def first(self) -> int:
        return self.start + self.warmup

    @property
    def total(self) -> int:
        return self.start + self.warmup + self.measured

"""The tiny Pendulum-v1 run that resume, fault and sweep-trial tests compare against a straight run of it,
and the Ctrl-C they interrupt it with."""

from __future__ import annotations

import csv
import os
import signal
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

import td3

STEPS = 1200
FIELDS = dict(
    hidden_sizes=(32, 32),
    start_steps=300,
    batch_size=64,
    eval_every=300,
    eval_episodes=2,
    checkpoint_every=600,
    log_every=300,
)  # evaluations at 0, 300, 600, 900, 1200; checkpoints at 600 and 1200


def tiny(**changes) -> td3.TD3Config:
    return td3.TD3Config(**{**FIELDS, **changes})


def eval_rows(run: Path) -> list[list[str]]:
    with open(run / "eval.csv", newline="") as f:
        return [row[:-1] for row in csv.reader(f)]  # wall_s aside


def actor(run: Path) -> np.ndarray:
    return np.concatenate([np.ravel(x) for x in jax.tree.leaves(td3.load(run).policy.actor)])


class InterruptAt(gym.Wrapper):
    """Sends this process SIGINT during its ``at``-th step: a Ctrl-C at a known moment."""

    def __init__(self, env: gym.Env, at: int) -> None:
        super().__init__(env)
        self.at, self.count = at, 0

    def step(self, action):
        self.count += 1
        if self.count == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return self.env.step(action)

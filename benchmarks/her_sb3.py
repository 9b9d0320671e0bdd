"""Stable-Baselines3's TD3 + HER on a Fetch task, set as close to td3's ``her`` preset as SB3 allows.

Run from the repository root::

    python benchmarks/her_sb3.py --env FetchPush-v4 --steps 500000 --seed 0 \\
        --out results/sb3-her/FetchPush-v4/s0

It writes ``OUT/eval.csv`` in td3's format (``step,return_mean,return_std,return_min,return_max,
episodes,wall_s,success_rate``) and an ``OUT/config.json`` naming the env, the setting (``sb3-td3-her``)
and the seed, so ``td3 plot`` draws its curve next to ``td3 train FetchPush-v4 --preset her``'s; and
``OUT/summary.json`` (library versions, settings, wall time, env steps per second with and without
the evaluations).

Matched to the preset: TD3 with ``HerReplayBuffer`` (``future``, k = 4) and ``MultiInputPolicy`` (the
Dict observation's three keys concatenated, as td3 flattens them); 3 x 256 ReLU actor and critics; Adam
lr 1e-3 for both; batch 256; buffer 1e6; gamma 0.98; tau 0.00256 (applied on the delayed updates, as td3
does: Plappert et al.'s 0.95 per cycle of 40 updates); target smoothing 0.2 clipped at 0.5; policy delay
2; Gaussian exploration N(0, 0.2) on the [-1, 1] action; rounds of 40 updates every 100 env steps (2
episodes of 50); observation normalization by ``VecNormalize`` (running mean and std of each Dict key,
clipped at 5, rewards left alone; the buffer keeps raw observations, so HER relabels and
``compute_reward`` sees raw goals, and batches are normalized with the current statistics when sampled);
evaluation of 10 deterministic episodes every 5000 env steps, episode i reset with seed + 100 + i,
observations normalized with the training statistics frozen (what a ``VecNormalize`` with
``training=False, norm_reward=False`` does), success = ``info["is_success"]`` at the last step, run after
that step's round of updates, as td3 runs it.

Departures (so the comparison is each library's TD3 + HER with the closest settings, not one algorithm):

- no action L2 penalty on the actor's tanh output (td3: 1.0);
- no clipping of the Bellman target to [-1/(1-gamma), 0];
- no uniform random action with probability 0.3 during exploration: Gaussian noise only;
- a uniform random warm-up: ``learning_starts=200``. SB3 ties the two together (actions are uniform
  while ``num_timesteps < learning_starts``, updates start once it is exceeded) and HER needs a finished
  episode before it samples. 200 puts the first round of updates at step 300, where td3's first round
  is (its buffer of finished episodes first holds a batch of 256 there), at the price of 4 uniform
  episodes where td3 explores with its (untrained) actor from the first step;
- normalization statistics are updated at every env step (td3: with each finished episode), with
  VecNormalize's epsilon 1e-8, and relabelled goals are normalized with the desired goals' statistics;
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import TD3, HerReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from td3.envs.robotics import load_robotics

ROUND = 100  # env steps between rounds of updates (train_freq)
LEARNING_STARTS = 200  # first round at step 300 (see the docstring)
COLUMNS = ("step", "return_mean", "return_std", "return_min", "return_max", "episodes", "wall_s")
COLUMNS += ("success_rate",)  # td3's eval.csv for a goal env (td3.store.logs)
PACKAGES = ("stable-baselines3", "torch", "gymnasium", "gymnasium-robotics", "mujoco")


class EvalCallback(BaseCallback):
    """Evaluates at step 0 and every ``every`` env steps, after that step's round of updates."""

    def __init__(self, env: gym.Env, norm: VecNormalize, every: int, episodes: int, seed: int, out: Path):
        super().__init__()
        self.env, self.norm, self.every, self.episodes, self.seed = env, norm, every, episodes, seed
        self.file = (out / "eval.csv").open("w", newline="")
        self.writer = csv.writer(self.file)
        self.writer.writerow(COLUMNS)
        self.file.flush()
        self.start = self.eval_s = 0.0
        self.due = False

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()
        self.evaluate()

    def _on_step(self) -> bool:
        # Called after each env step, before SB3 stores the transition and runs the round ending at this
        # step: mark the evaluation, run it when the next rollout starts (or training ends).
        if self.num_timesteps % self.every == 0:
            self.due = True
        return True

    def _on_rollout_start(self) -> None:
        if self.due:
            self.evaluate()

    def _on_training_end(self) -> None:
        if self.due:
            self.evaluate()
        self.file.close()

    def evaluate(self) -> None:
        began = time.perf_counter()
        returns, successes = np.zeros(self.episodes), np.zeros(self.episodes)
        for i in range(self.episodes):
            obs, _ = self.env.reset(seed=self.seed + 100 + i)
            done = False
            while not done:
                action, _ = self.model.predict(self.norm.normalize_obs(obs), deterministic=True)
                obs, reward, terminated, truncated, info = self.env.step(action)
                returns[i] += float(reward)
                done = terminated or truncated
            successes[i] = float(info["is_success"])
        wall = time.perf_counter() - self.start
        row = [self.num_timesteps, *(f"{f(returns):.6g}" for f in (np.mean, np.std, np.min, np.max))]
        self.writer.writerow([*row, self.episodes, f"{wall:.2f}", f"{successes.mean():.6g}"])
        self.file.flush()
        self.eval_s += time.perf_counter() - began
        self.due = False
        print(
            f"step {self.num_timesteps:>8}  return {returns.mean():8.2f} +/- {returns.std():6.2f}  "
            f"success {successes.mean():4.0%}  wall {wall:8.1f}s",
            flush=True,
        )


def write_record(args: argparse.Namespace) -> None:
    """OUT/config.json with what ``td3 plot`` and ``td3 compare`` read of a run (td3's run format: env,
    a setting's name, seed), so SB3's curve is drawn beside td3's. It is not a td3 run: nothing resumes it.
    """
    from td3.store.rundir import RUN_FORMAT

    record = dict(
        format=RUN_FORMAT,
        env_name=args.env,
        env_id=args.env,
        preset="sb3-td3-her",
        seed=args.seed,
        library=dict(name="stable-baselines3", version=version("stable-baselines3")),
        written_by="benchmarks/her_sb3.py",
    )
    (args.out / "config.json").write_text(json.dumps(record, indent=2) + "\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.partition("\n")[0])
    p.add_argument("--env", default="FetchPush-v4", help="a Gymnasium-Robotics goal env id")
    p.add_argument("--steps", type=int, default=500_000, help="env steps of training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="directory for eval.csv and summary.json")
    p.add_argument("--eval-every", type=int, default=5_000, help=f"env steps, a multiple of {ROUND}")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--device", default="cpu", help="torch device for SB3 (cpu, cuda, auto)")
    args = p.parse_args(argv)
    if args.eval_every <= 0 or args.eval_every % ROUND:
        p.error(f"--eval-every must be a positive multiple of {ROUND} (the rounds of updates)")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    load_robotics()  # registers the Fetch ids and fixes the joint-type check for current MuJoCo
    args.out.mkdir(parents=True, exist_ok=True)

    env = VecNormalize(
        DummyVecEnv([lambda: Monitor(gym.make(args.env))]), norm_obs=True, norm_reward=False, clip_obs=5.0
    )
    n_actions = env.action_space.shape[0]
    settings: dict[str, Any] = dict(
        learning_rate=1e-3,
        buffer_size=1_000_000,
        learning_starts=LEARNING_STARTS,
        batch_size=256,
        tau=0.00256,  # td3's her preset: (1 - tau) ** 20 delayed updates = 0.95 a cycle
        gamma=0.98,
        train_freq=(ROUND, "step"),
        gradient_steps=40,
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        policy_kwargs=dict(net_arch=[256, 256, 256]),
    )
    noise = NormalActionNoise(mean=np.zeros(n_actions), sigma=0.2 * np.ones(n_actions))
    model = TD3(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        action_noise=noise,
        seed=args.seed,
        device=args.device,
        **settings,
    )
    write_record(args)
    callback = EvalCallback(gym.make(args.env), env, args.eval_every, args.eval_episodes, args.seed, args.out)
    model.learn(total_timesteps=args.steps, callback=callback)
    wall = time.perf_counter() - callback.start

    summary = dict(
        env=args.env,
        steps=model.num_timesteps,
        seed=args.seed,
        threads=args.threads,
        device=str(model.device),
        versions={name: version(name) for name in PACKAGES},
        settings=dict(
            policy="MultiInputPolicy",
            replay_buffer_class="HerReplayBuffer",
            action_noise="NormalActionNoise(0, 0.2)",
            vec_normalize=dict(norm_obs=True, norm_reward=False, clip_obs=5.0),
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            **settings,
        ),
        gradient_steps_done=model._n_updates,
        wall_s=round(wall, 2),
        eval_s=round(callback.eval_s, 2),
        steps_per_s=round(model.num_timesteps / wall, 2),
        steps_per_s_excluding_eval=round(model.num_timesteps / (wall - callback.eval_s), 2),
    )
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: summary[k] for k in ("wall_s", "steps_per_s", "steps_per_s_excluding_eval")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

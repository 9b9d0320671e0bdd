"""Save and load time, and disk size, of a checkpoint holding a full 1M-transition Ant-v5 replay buffer.

    python benchmarks/checkpoint_io.py [--transitions 1000000] [--dir DIR]

Fills ``td3.agent.replay.ReplayBuffer`` with Ant-v5-sized random transitions (obs 105, action 8, episodes of
1,000 steps), builds the fujimoto preset's TrainState, and times ``td3.store.checkpoint.save`` (write, fsync,
rename, pointer update) and ``td3.store.checkpoint.load`` (npz with allow_pickle=False) plus the rebuild of
the buffer. Prints one markdown table.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from td3.agent.config import TD3Config
from td3.agent.replay import ReplayBuffer
from td3.agent.update import TD3
from td3.store import checkpoint


def fill(n: int, obs_dim: int = 105, act_dim: int = 8, episode: int = 1000) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(n, obs_dim, act_dim)
    obs = rng.normal(size=obs_dim).astype(np.float32)
    for i in range(n):
        nxt = rng.normal(size=obs_dim).astype(np.float32)
        end = (i + 1) % episode == 0
        buf.add(obs, rng.uniform(-1, 1, act_dim), float(i), nxt, False, end)
        obs = rng.normal(size=obs_dim).astype(np.float32) if end else nxt
    return buf


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temp folder)")
    args = parser.parse_args()
    buf = fill(args.transitions)
    state = TD3(TD3Config(), 105, 8).init(jax.random.PRNGKey(0))
    root = Path(tempfile.mkdtemp(dir=args.dir)) / "checkpoints"
    groups = {"state": checkpoint.tree_to_arrays(state), "replay": buf.arrays()}
    t0 = time.perf_counter()
    folder = checkpoint.save(root, args.transitions, groups, {"note": "benchmark"})
    t_save = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in folder.iterdir())
    t0 = time.perf_counter()
    loaded, _ = checkpoint.load(root)
    ReplayBuffer.from_arrays(loaded["replay"])
    t_load = time.perf_counter() - t0
    shutil.rmtree(root.parent)
    print("| checkpoint with a full replay buffer | value |")
    print("|---|---|")
    print(f"| transitions (Ant-v5: obs 105, action 8) | {args.transitions:,} |")
    print(f"| size on disk | {size / 1e9:.2f} GB |")
    print(f"| save (write, fsync, rename) | {t_save:.1f} s |")
    print(f"| load (npz, allow_pickle=False) and rebuild | {t_load:.1f} s |")


if __name__ == "__main__":
    main()

"""Save and load time, peak memory and disk size of a checkpoint holding a full 1M-transition Ant-v5 buffer.

    python benchmarks/checkpoint_io.py [--transitions 1000000] [--dir DIR] [--rounds 3]

Fills ``td3.agent.replay.ReplayBuffer`` with Ant-v5-sized random transitions (obs 105, action 8, episodes of
1,000 steps; the arrays are filled whole, as ``add`` would leave them), writes a run directory around it
(config.json of the fujimoto preset, so loading checks every array against what that run needs), times
``td3.store.checkpoint.save`` (write, fsync, rename, pointer update), and then, each in a fresh process so
that its peak RSS (VmHWM) is its own: ``checkpoint.load`` of every group, the rebuild of the buffer
(``ReplayBuffer.from_arrays``, what a resume does next), and ``td3.load`` (the policy only). Prints one
markdown table (the median over ``--rounds``) and deletes the checkpoint (~0.5 GB).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from td3.agent.config import TD3Config
from td3.agent.replay import ReplayBuffer
from td3.agent.update import TD3
from td3.store import checkpoint, rundir

OBS, ACT, EPISODE = 105, 8, 1000

_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import td3
from td3.agent.replay import ReplayBuffer
from td3.store import checkpoint
run = Path(sys.argv[1])
def rss():  # peak RSS of this process: VmHWM (ru_maxrss keeps the parent's peak across fork and exec)
    try:
        line = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:"))
        return int(line.split()[1]) * 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
out = {"rss_before": rss()}
t0 = time.perf_counter()
if sys.argv[2] == "checkpoint":
    groups, _ = checkpoint.load(run / "checkpoints")
    out["load_s"] = time.perf_counter() - t0
    out["rss_load"] = rss()
    ReplayBuffer.from_arrays(groups["replay"])
    out["rebuild_s"] = time.perf_counter() - t0
    out["rss_rebuild"] = rss()
else:
    td3.load(run)
    out["td3_load_s"] = time.perf_counter() - t0
    out["rss_td3_load"] = rss()
print(json.dumps(out))
"""


def fill(n: int) -> ReplayBuffer:
    """A full buffer of ``n`` random transitions in episodes of EPISODE steps (all truncated)."""
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(n, OBS, ACT)
    buf.obs[:] = rng.standard_normal(buf.obs.shape, np.float32)
    buf.final_obs[: n // EPISODE] = rng.standard_normal((n // EPISODE, OBS), np.float32)
    buf.action[:] = rng.uniform(-1, 1, buf.action.shape).astype(np.float32)
    buf.reward[:] = rng.standard_normal(n, np.float32)
    rows = np.arange(n)
    buf.obs_row[:] = rows
    buf.next_row[:] = rows + 1
    ends = (rows + 1) % EPISODE == 0
    buf.next_row[ends] = -1 - np.arange(ends.sum())
    buf.pos, buf.size, buf.added, buf.finals = 0, n, n, int(ends.sum())
    return buf


def build(run: Path, n: int) -> tuple[float, int]:
    """A run directory holding one checkpoint of a full buffer; (save seconds, bytes on disk)."""
    config = TD3Config(buffer_size=n)
    spaces = {"obs_dim": OBS, "act_dim": ACT, "action_low": [-1.0] * ACT, "action_high": [1.0] * ACT}
    record = {"env_id": "Ant-v5", "env_name": "Ant-v5", "preset": "fujimoto", "seed": 0, "steps": n}
    rundir.create(run, {**record, "config": config.to_dict(), "spaces": spaces})
    buf = fill(n)
    state = TD3(config, OBS, ACT).init(jax.random.PRNGKey(0))
    groups = {
        "state": checkpoint.tree_to_arrays(state),
        "replay": buf.arrays(),
        "episode": {"actions": np.zeros((0, ACT), np.float32), "obs": buf.obs[0].copy()},
    }
    meta = {
        "rng": np.random.default_rng(1).bit_generator.state,
        "episode": {"reset_seed": 1, "return": 0.0},
        "elapsed_s": 0.0,
        "episodes_done": n // EPISODE,
    }
    t0 = time.perf_counter()
    folder = checkpoint.save(run / "checkpoints", n, groups, meta)
    return time.perf_counter() - t0, sum(p.stat().st_size for p in folder.iterdir())


def measure(run: Path, what: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", _CHILD, str(run), what], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temp folder)")
    parser.add_argument("--rounds", type=int, default=3, help="fresh processes per measurement")
    args = parser.parse_args()
    top = Path(tempfile.mkdtemp(dir=args.dir))
    try:
        t_save, size = build(top / "run", args.transitions)
        runs = [
            {**measure(top / "run", "checkpoint"), **measure(top / "run", "td3.load")}
            for _ in range(args.rounds)
        ]
    finally:
        shutil.rmtree(top)

    def med(key: str) -> float:
        return statistics.median(r[key] for r in runs)

    mb = 1 / 2**20
    print("| checkpoint with a full replay buffer | value |")
    print("|---|---|")
    print(f"| transitions (Ant-v5: obs {OBS}, action {ACT}) | {args.transitions:,} |")
    print(f"| size on disk | {size / 1e9:.2f} GB |")
    print(f"| save (write, fsync, rename) | {t_save:.1f} s |")
    print(f"| checkpoint.load, every group, every check | {med('load_s'):.2f} s |")
    print(f"| ... and ReplayBuffer.from_arrays (a resume's rebuild) | {med('rebuild_s'):.2f} s |")
    print(f"| td3.load (the policy only) | {med('td3_load_s'):.2f} s |")
    print(
        f"| peak RSS: after imports / after load / after rebuild | {med('rss_before') * mb:.0f} / "
        f"{med('rss_load') * mb:.0f} / {med('rss_rebuild') * mb:.0f} MiB |"
    )
    print(f"| peak RSS of td3.load | {med('rss_td3_load') * mb:.0f} MiB |")


if __name__ == "__main__":
    main()

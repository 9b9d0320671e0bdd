"""The benchmark's own arithmetic: td7's matmul count, the whole-episode window, the per-minute table."""

import csv
import json
import math
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "scripts"))

import heldout_success  # noqa: E402
import per_minute  # noqa: E402
from speed import clock  # noqa: E402
from speed.td7 import td7_matmuls  # noqa: E402


def test_td7_matmul_count_by_hand() -> None:
    # Multiply-adds a row at Ant-v5's sizes (obs 105, act 8; widths 256; the critics' second layer reads
    # 256 + 256 + 256 inputs), forward F of each network: f 105*256 + 2*256^2 = 157952, g 264*256 +
    # 2*256^2 = 198656, actor 105*256 + 512*256 + 256^2 + 256*8 = 225536, a critic 113*256 + 768*256 +
    # 256^2 + 256 = 291328. A trained layer adds its weight gradient (F) and, unless it reads the input,
    # its input gradient (F); a fixed one a gradient passes through adds the input gradient only.
    encoder = 157952 + (3 * 157952 - 105 * 256) + 3 * 198656  # f(s'); f trained; g trained into z_s
    target = 157952 + 225536 + 198656 + 2 * 291328  # f, actor, g, both critics: forward
    fixed = 157952 + 198656  # z_s, z_sa of the batch
    critics = 2 * (3 * 291328 - 113 * 256)  # both trained
    actor = (3 * 225536 - 105 * 256) + 2 * 198656 + 2 * 2 * 291328  # every second update
    per_row = encoder + target + fixed + critics + actor / 2
    assert per_row == 5_518_592
    assert sum(m.flops for m in td7_matmuls(105, 8)) == 2 * 256 * per_row


class _Episodes(gym.Env):
    """Episodes of exactly ``length`` steps; one step advances the fake clock by one second."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, length: int, now: list[float]) -> None:
        self.length, self.now, self.t = length, now, 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        self.now[0] += 1.0
        return np.zeros(1, np.float32), 0.0, False, self.t == self.length, {}


def test_episode_window_counts_whole_episodes_and_their_bursts(monkeypatch) -> None:
    now = [0.0]
    monkeypatch.setattr(clock.time, "perf_counter", lambda: now[0])
    env = clock.StepClock(_Episodes(3, now), first=4, last=10)
    env.reset()
    bursts = 0
    for _ in range(20):
        _, _, _, truncated, _ = env.step(np.zeros(1))
        if truncated:
            bursts += 1
            now[0] += 100.0 if bursts == 1 else 30.0  # the first burst also compiles
            env.reset()
    # Episodes start at steps 0, 3, 6, 9, 12, 15, 18; the first at or after 4 is 6. skip=0: from 6 to
    # 12 (the first at or after 6 + 6), two episodes, 6 steps and two 30 s bursts, 6 + 60 seconds.
    w = clock.episode_window(env, 4, 10, skip=0)
    assert (w["first_step"], w["steps"], w["episodes"], w["seconds"]) == (6, 6, 2, 66.0)
    # The default skips one episode: from 9 to 15, the same count of steps and bursts.
    w = clock.episode_window(env, 4, 10)
    assert (w["first_step"], w["steps"], w["episodes"], w["seconds"]) == (9, 6, 2, 66.0)
    assert w["env_steps_per_s"] == 6 / 66.0
    with pytest.raises(RuntimeError, match="no 6 env steps"):
        clock.episode_window(env, 4, 10, skip=3)  # would open at 15 and close at 21: not made


def test_per_minute_counts_a_seed_that_never_got_there(tmp_path, monkeypatch, capsys) -> None:
    for seed, rows in {"s0": [(0, 100), (5000, 3100)], "s1": [(0, 100), (10000, 2900)]}.items():
        run = tmp_path / "results" / "runs" / seed
        run.mkdir(parents=True)
        lines = ["step,return_mean"] + [f"{s},{r}" for s, r in rows]
        (run / "eval.csv").write_text("\n".join(lines) + "\n")
        config = {"start_steps": 1000, "eval_every": 2500, "eval_episodes": 2}
        (run / "config.json").write_text(json.dumps({"config": config}))
    monkeypatch.setattr(per_minute, "ROOT", tmp_path)
    monkeypatch.setattr(per_minute, "RUNS", {("Ant-v5", "td3"): ["runs/s0", "runs/s1"]})
    bench = tmp_path / "bench.json"
    train = {"td3": {"env_steps_per_s": 50.0}}
    record = {"settings": {"env": "Ant-v5"}, "machine": {}, "env_alone": {"env_steps_per_s": 1000.0}}
    bench.write_text(json.dumps({**record, "train": train}))
    out = tmp_path / "table.json"
    assert per_minute.main([str(bench), "--json", str(out)]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert [s["steps"] for s in row["seeds"]] == [5000, None]
    # s0, 5000 steps: the random 1000 at the env's 1000/s (1 s), 4000 learning steps at 50/s (80 s), and
    # evaluations at 0, 2500 and 5000 of 2 episodes of Ant-v5's 1000 steps at 1000/s (6 s): 87 s
    assert row["seeds"][0]["minutes"] == pytest.approx(
        {"random_start": 1 / 60, "learning": 80 / 60, "evaluations": 6 / 60, "total": 87 / 60}
    )
    assert row["minutes"] == [pytest.approx(87 / 60), None]
    # the median of (1.45 minutes, never) is never: half the seeds did not get there
    assert per_minute.summary([87 / 60, math.inf]) == "not reached [1, not reached]"
    assert "5k, not by 10k" in capsys.readouterr().out


def test_heldout_success_writes_a_row_a_run_with_its_wilson_interval(tmp_path, monkeypatch) -> None:
    from td3.use.evaluate import Scores

    # 8 of 10: Wilson's centre (0.8 + 1.96^2/20) / (1 + 1.96^2/10) = 0.7167, half-width
    # 1.96 sqrt(0.016 + 1.96^2/400) / 1.3841 = 0.2266, so [0.4902, 0.9433].
    low, high = heldout_success.wilson(8, 10)
    assert (low, high) == (pytest.approx(0.4902, abs=1e-4), pytest.approx(0.9433, abs=1e-4))
    outcomes = {"s0": [1.0] * 8 + [0.0] * 2, "s1": [0.0] * 10}

    def fake(run, episodes, seed):
        assert (episodes, seed) == (10, 500)
        success = np.array(outcomes[Path(run).name])
        return Scores(np.where(success > 0, -5.0, -50.0), np.full(10, 50), success), 1500000

    monkeypatch.setattr(heldout_success, "evaluate_run", fake)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "heldout.csv"
    runs = [str(Path("sweep", "FetchPush-v4", "her", s)) for s in ("s0", "s1")]
    assert heldout_success.main([*runs, "--episodes", "10", "--seed", "500", "--out", str(out)]) == 0
    outcomes["s1"] = [1.0] * 10  # evaluated again: its row is replaced, s0's kept
    assert heldout_success.main([runs[1], "--episodes", "10", "--seed", "500", "--out", str(out)]) == 0
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["env"], r["setting"], r["seed"], r["success_rate"]) for r in rows] == [
        ("FetchPush-v4", "her", "0", "0.8"),
        ("FetchPush-v4", "her", "1", "1.0"),
    ]
    assert rows[0]["ci95_low"] == "0.4902" and rows[0]["return_mean"] == "-14.0"  # (8 x -5 + 2 x -50) / 10
    assert float(rows[1]["ci95_low"]) == pytest.approx(0.7225, abs=1e-4)  # 10 of 10: 1 / (1 + 1.96^2/10)

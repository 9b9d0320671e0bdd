"""scripts/seed_table.py, which computes the README's results tables, on run directories written by hand:
every number below is worked out from the returns given (Student-t intervals with t(0.975; 1) = 12.706
and t(0.975; 2) = 4.303)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from run_files import write_run

from td3.agent.config import preset
from td3.use.compare import TABLE1
from td3.use.published import TD3_TABLE1, task_name

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "seed_table.py"
STEPS = [0, 300_000, 500_000, 1_000_000]


def _table(root: Path) -> dict[tuple[str, str], dict[str, str]]:
    """The script's markdown tables as {(env, first column after env): {column: cell}}."""
    out = subprocess.run(
        [sys.executable, str(SCRIPT), str(root)], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    rows, head = {}, None
    for line in out.splitlines():
        if line.startswith("|-"):
            continue
        if not line.startswith("| "):
            head = None
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if head is None:
            head = cells
        else:
            rows[(cells[0], head[1])] = {**dict(zip(head, cells, strict=True)), "_setting": cells[1]}
    return rows


def test_the_seed_table_and_the_td7_table_by_hand(tmp_path: Path) -> None:
    for seed, returns in enumerate([[0, 1000, 3000, 4000], [0, 2000, 3200, 5000], [0, 1500, 2800, 4500]]):
        write_run(tmp_path / "td3", f"s{seed}", seed, STEPS, returns)
    for seed, returns in enumerate([[900, 3100, 5000], [900, 2000, 4000]]):
        walls = [0, 900, 1800]
        write_run(
            tmp_path / "td7", f"s{seed}", seed, [0, 150_000, 300_000], returns, preset="td7", wall_s=walls
        )
    bf16 = {**preset("td7", "Ant-v5").to_dict(), "matmul_dtype": "bfloat16", "checkpoint_every": 25_000}
    write_run(
        tmp_path / "td7-bf16", "s0", 0, [0, 150_000, 300_000], [900, 2900, 4800], preset="td7", config=bf16
    )
    for seed, final in enumerate([-3.88, -4.12]):
        write_run(tmp_path / "reacher", f"s{seed}", seed, [0, 1_000_000], [-40.0, final], env="Reacher-v5")
    rows = _table(tmp_path)

    ant = rows[("Ant-v5", "setting")]
    assert ant["_setting"] == "fujimoto"
    assert ant["500k per seed"] == "s0 3000, s1 3200, s2 2800"
    # 3000 +- 4.303 * 200 / sqrt(3) = 3000 +- 497
    assert ant["500k mean [95% CI]"] == "3000 [2503, 3497] (n=3)"
    # 4500 +- 4.303 * 500 / sqrt(3) = 4500 +- 1242
    assert ant["1M mean [95% CI]"] == "4500 [3258, 5742] (n=3)"
    assert ant["max over evals of the mean (paper's statistic)"] == "4500 at 1000k (n=3)"
    assert ant["paper Table 1 (10 seeds)"] == "4372 +- 1000"

    reacher = rows[("Reacher-v5", "setting")]
    assert reacher["1M per seed"] == "s0 -3.88, s1 -4.12"
    # -4 +- 12.706 * 0.16971 / sqrt(2) = -4 +- 1.52
    assert reacher["1M mean [95% CI]"] == "-4.00 [-5.52, -2.48] (n=2)"
    assert reacher["paper Table 1 (10 seeds)"] == "-3.60 +- 0.56"
    assert ("Ant-v5", "setting") in rows and all(r["_setting"] != "td7" for r in rows.values())

    td7 = rows[("Ant-v5", "td7 300k per seed")]
    assert td7["td7 300k per seed"] == "s0 5000, s1 4000"
    # 4500 +- 12.706 * 707.1 / sqrt(2) = 4500 +- 6353
    assert td7["td7 300k mean [95% CI]"] == "4500 [-1853, 10853] (n=2)"
    # TD3 at 300k: 1500 +- 4.303 * 500 / sqrt(3) = 1500 +- 1242
    assert td7["TD3 (fujimoto) 300k mean [95% CI]"] == "1500 [258, 2742] (n=3)"
    assert td7["TD7 paper 300k (v4)"] == "~6171"
    # Ant's goal is 3000: td7 s0 at 150k after 900 s, s1 at 300k after 1800 s; TD3's wall_s is step / 10
    assert td7["first eval >= goal, td7: step / wall"] == "3000: s0 150k / 15 min, s1 300k / 30 min"
    assert td7["TD3: step / wall"] == "s0 500k / 833 min, s1 500k / 833 min, s2 1000k / 1667 min"
    # the bfloat16 seed is a setting of its own (checkpoint_every is bookkeeping, not in its name),
    # beside the same TD3 and paper numbers; it reaches 3000 first at 300k, whose wall_s is 30000 s
    bf16_row = rows[("Ant-v5 (td7, matmul_dtype=bfloat16)", "td7 300k per seed")]
    assert bf16_row["td7 300k per seed"] == "s0 4800"
    assert bf16_row["td7 300k mean [95% CI]"] == "4800 (1 seed)"
    assert bf16_row["TD3 (fujimoto) 300k mean [95% CI]"] == "1500 [258, 2742] (n=3)"
    assert bf16_row["first eval >= goal, td7: step / wall"] == "3000: s0 300k / 500 min"


def test_one_copy_of_table_1() -> None:
    assert len(TD3_TABLE1) == 7 and TD3_TABLE1["InvertedDoublePendulum"] == (9337.47, 14.96)
    assert set(TABLE1) == set(TD3_TABLE1) - {"Reacher"}  # td3 compare normalizes by positive scores only
    assert [task_name(t) for t in ("Ant-v5", "InvertedDoublePendulum-v5", "Custom")] == [
        "Ant",
        "InvertedDoublePendulum",
        "Custom",
    ]


def test_the_td7_bfloat16_rule_by_hand(tmp_path: Path) -> None:
    """Issue 55's rule: td7's return at 300k over seeds 0-2, bfloat16 against float32, on Ant-v5 and
    HalfCheetah-v5; a task passes at a ratio of at least 0.90 with overlapping 95% intervals."""
    at300 = {
        ("Ant-v5", "float32"): [5000, 4000, 6000],  # 5000 +- 4.303 * 1000 / sqrt(3) = [2516, 7484]
        ("Ant-v5", "bfloat16"): [4600, 4400, 4500],  # 4500 +- 248 = [4252, 4748]; ratio 0.90 exactly
        ("HalfCheetah-v5", "float32"): [15000, 16000, 17000],  # [13516, 18484]
        ("HalfCheetah-v5", "bfloat16"): [10000, 11000, 12000],  # [8516, 13484]: below 13516
    }
    for (env, dtype), finals in at300.items():
        config = {**preset("td7", env).to_dict(), "matmul_dtype": dtype}
        for seed, final in enumerate(finals):
            write_run(
                tmp_path / env / dtype,
                f"s{seed}",
                seed,
                [0, 300_000],
                [0.0, final],
                env,
                "td7",
                config=config,
            )
    out = subprocess.run(
        [sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    rule = out[out.index("bfloat16 rule, issue 55") :].splitlines()[:4]
    assert rule[1] == (
        "  Ant-v5: float32 5000 [2516, 7484], bfloat16 4500 [4252, 4748]: ratio 0.90, "
        "intervals overlap -> pass"
    )
    assert rule[2] == (
        "  HalfCheetah-v5: float32 16000 [13516, 18484], bfloat16 11000 [8516, 13484]: ratio 0.69, "
        "intervals do not overlap -> fail"
    )
    assert rule[3] == "  decision: keep float32 (fails on HalfCheetah-v5)"
    # issue 15's TD3 rule sees no fujimoto runs here
    assert "  decision: pending" in out[: out.index("bfloat16 rule, issue 55")]

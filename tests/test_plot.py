"""plot_runs on fake run directories: grouping by (env, preset), bands, the PNG, and bad input."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from run_files import write_run

from td3.errors import ConfigError, RunDirError
from td3.use.plot import curve, format_steps, plot_runs, read_run, t975

STEPS = [5000 * i for i in range(1, 41)]  # 5k .. 200k


def fake_run(
    root: Path,
    name: str,
    seed: int,
    env: str = "HalfCheetah-v5",
    preset: str = "fujimoto",
    steps: list[int] = STEPS,
    scale: float = 1.0,
    episodes: int = 10,
) -> Path:
    """A run directory with config.json and eval.csv; returns rise like a learning curve."""
    rng = np.random.default_rng(seed)
    returns = [float(f"{scale * 9000 * (1 - math.exp(-s / 60000)) + rng.normal(0, 300):.6g}") for s in steps]
    walls = [s / 100 for s in steps]
    return write_run(root, name, seed, steps, returns, env, preset, wall_s=walls, std=50, episodes=episodes)


def png_shape(path: Path) -> tuple[int, ...]:
    return mpimg.imread(path).shape


def test_one_seed_and_three_seeds(tmp_path: Path) -> None:
    one = [fake_run(tmp_path, "paper_s0", 0, preset="paper", scale=0.8)]
    three = [fake_run(tmp_path, f"fuji_s{s}", s) for s in (0, 1, 2)]
    out = plot_runs(one + three, tmp_path / "plots" / "curves.png", ref=9636.95, title="HalfCheetah-v5")
    assert out == tmp_path / "plots" / "curves.png" and out.is_file()
    assert png_shape(out)[:2] == (750, 1200)  # 8x5 in at 150 dpi
    assert not list(out.parent.glob(".*tmp*")), "the temp file must be renamed away"

    # one line alone, no title, no reference
    out1 = plot_runs(one, tmp_path / "one.png")
    assert png_shape(out1)[:2] == (750, 1200)


def test_curve_statistics(tmp_path: Path) -> None:
    runs = [read_run(fake_run(tmp_path, f"s{s}", s)) for s in (0, 1, 2)]
    c = curve(runs)
    table = np.stack([r.returns for r in runs])
    np.testing.assert_allclose(c.mean, table.mean(axis=0))
    half = 4.302652729911275 * table.std(axis=0, ddof=1) / math.sqrt(3)  # scipy.stats.t.ppf(0.975, 2)
    np.testing.assert_allclose(c.high - c.mean, half, rtol=1e-9)
    assert "95%" in c.band and c.seeds == [0, 1, 2]

    two = curve(runs[:2])
    np.testing.assert_allclose(two.low, table[:2].min(axis=0))
    np.testing.assert_allclose(two.high, table[:2].max(axis=0))
    assert "min-max" in two.band

    single = curve(runs[:1])
    assert single.band == "" and np.array_equal(single.low, single.mean)


def test_common_steps_only(tmp_path: Path) -> None:
    short = read_run(fake_run(tmp_path, "short", 0, steps=STEPS[:10]))
    full = read_run(fake_run(tmp_path, "full", 1))
    c = curve([short, full])
    assert c.steps.tolist() == STEPS[:10]


def test_t975_matches_scipy() -> None:
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 5, 29, 30, 31, 50, 200):
        assert t975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=2e-3)


def test_format_steps() -> None:
    assert [format_steps(x) for x in (0, 500, 20_000, 100_000, 1_000_000, 1_500_000)] == [
        "0",
        "500",
        "20k",
        "100k",
        "1M",
        "1.5M",
    ]


def raises_one_line(match: str, dirs: list[Path], out: Path) -> None:
    with pytest.raises(RunDirError, match=match) as info:
        plot_runs(dirs, out)
    assert "\n" not in str(info.value)


def test_bad_input(tmp_path: Path) -> None:
    out = tmp_path / "x.png"
    raises_one_line("does not exist", [tmp_path / "nope"], out)
    raises_one_line("no run directories", [], out)

    no_config = tmp_path / "no_config"
    no_config.mkdir()
    raises_one_line("no config.json", [no_config], out)

    no_csv = fake_run(tmp_path, "no_csv", 0)
    (no_csv / "eval.csv").unlink()
    raises_one_line("has no eval.csv", [no_csv], out)

    header_only = fake_run(tmp_path, "header_only", 0, steps=[])
    raises_one_line("holds no evaluations yet", [header_only], out)

    zero_bytes = fake_run(tmp_path, "zero_bytes", 0)
    (zero_bytes / "eval.csv").write_text("")
    raises_one_line("is empty", [zero_bytes], out)

    garbage = fake_run(tmp_path, "garbage", 0)
    with open(garbage / "eval.csv", "a") as f:
        f.write("oops,notanumber,1,1,1,10,1\n")
    raises_one_line("line 42 is not a valid", [garbage], out)

    disjoint_a = fake_run(tmp_path, "disjoint_a", 0, steps=[1000, 2000])
    disjoint_b = fake_run(tmp_path, "disjoint_b", 1, steps=[1500, 2500])
    raises_one_line("share no evaluation step", [disjoint_a, disjoint_b], out)

    assert not out.exists()


def test_setting_label_names_the_fields_changed_from_the_preset() -> None:
    from td3.agent.config import preset
    from td3.use.plot import setting_label

    def record(env: str, name: str, **changes) -> dict:
        config = preset(name, env).to_dict() | changes
        return {"env_id": env, "env_name": env, "preset": name, "config": config}

    assert setting_label(record("Ant-v5", "fujimoto")) == "fujimoto"
    # Pendulum's 1k random steps come from the preset itself: no change to name.
    assert setting_label(record("Pendulum-v1", "paper")) == "paper"
    # Logging and checkpoint intervals do not change what is learned; the matmul dtype and sizes do.
    changed = record("Ant-v5", "fujimoto", matmul_dtype="bfloat16", checkpoint_every=9, hidden_sizes=[64, 64])
    assert setting_label(changed) == "fujimoto, hidden_sizes=64,64, matmul_dtype=bfloat16"
    assert setting_label({"preset": "mine", "config": {"tau": 0.1}}) == "mine"  # not a built-in preset
    rounds = record("Ant-v5", "fujimoto", update_every=10, overlap_updates=True)
    assert setting_label(rounds) == "fujimoto, overlap_updates=true, update_every=10"  # as --set takes it


def _with_config(run: Path, **changes) -> Path:
    from td3.agent.config import preset

    record = json.loads((run / "config.json").read_text())
    record["config"] = preset("fujimoto", record["env_id"]).to_dict() | changes
    (run / "config.json").write_text(json.dumps(record))
    return run


def _saved_figures(monkeypatch: pytest.MonkeyPatch) -> list:
    """The matplotlib Figures that plot_runs saves from now on, in order (savefig still writes them)."""
    from matplotlib.figure import Figure

    figures: list[Figure] = []
    real_savefig = Figure.savefig

    def savefig(fig: Figure, *args, **kwargs) -> None:
        figures.append(fig)
        real_savefig(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return figures


def test_long_labels_go_below_the_axes_inside_the_figure(tmp_path: Path, monkeypatch) -> None:
    figures = _saved_figures(monkeypatch)
    short = [fake_run(tmp_path, "a", 0), fake_run(tmp_path, "b", 0, preset="paper")]
    plot_runs(short, tmp_path / "short.png")
    assert figures[-1].axes[0].get_legend() is not None and not figures[-1].legends
    changes = dict(matmul_dtype="bfloat16", update_every=10, overlap_updates=True)
    long = _with_config(fake_run(tmp_path, "c", 0), **changes)
    plot_runs([*short, long], tmp_path / "long.png")
    fig = figures[-1]
    assert fig.axes[0].get_legend() is None and len(fig.legends) == 1
    box, frame = fig.legends[0].get_window_extent(), fig.bbox  # drawn: savefig ran
    assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0  # nothing cut off
    assert box.y1 <= fig.axes[0].get_window_extent().y0  # below the axes, not over the curves


def test_max_step_cuts_every_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import td3.use.plot as plot

    seen: list[np.ndarray] = []
    real_curve = plot.curve
    monkeypatch.setattr(plot, "curve", lambda runs: seen.append(runs[0].steps) or real_curve(runs))
    long = fake_run(tmp_path, "long", 0)  # 5k .. 200k
    short = fake_run(tmp_path, "short", 0, preset="paper", steps=STEPS[:10])  # 5k .. 50k
    plot_runs([long, short], tmp_path / "cut.png", max_step=50_000)
    assert [s.max() for s in seen] == [50_000, 50_000]
    with pytest.raises(RunDirError, match="no evaluation at or before step 1000$"):
        plot_runs([long], tmp_path / "none.png", max_step=1000)


def _timed_run(root: Path, name: str, seed: int, rows: list[tuple[int, float, float]]) -> Path:
    """A run directory whose eval.csv has the given (step, return, wall_s) rows."""
    d = fake_run(root, name, seed, steps=[])
    with open(d / "eval.csv", "a", newline="") as f:
        for step, ret, wall in rows:
            csv.writer(f).writerow([step, ret, 0, ret, ret, 10, wall])
    return d


def test_wall_clock_axis_holds_each_run_latest_evaluation(tmp_path: Path) -> None:
    """Against wall-clock time, each run counts with its latest evaluation by then: a fast and a slow
    seed of one setting, by hand; from when both had a first evaluation to when the first one ended."""
    from td3.use.plot import wall_curve

    fast = _timed_run(tmp_path, "fast", 0, [(0, 0.0, 1.0), (1000, 10.0, 2.0), (2000, 20.0, 3.0)])
    slow = _timed_run(tmp_path, "slow", 1, [(0, 2.0, 1.5), (1000, 4.0, 5.0)])
    c = wall_curve([read_run(fast), read_run(slow)])
    np.testing.assert_array_equal(c.steps, [1.5, 2.0, 3.0])
    np.testing.assert_array_equal(c.mean, [1.0, 6.0, 11.0])  # (0+2)/2, (10+2)/2, (20+2)/2
    np.testing.assert_array_equal(c.high, [2.0, 10.0, 20.0])
    out = plot_runs([fast, slow], tmp_path / "wall.png", x="wall")
    assert png_shape(out)[:2] == (750, 1200)
    with pytest.raises(ConfigError, match="x must be one of steps, wall, got 'time'"):
        plot_runs([fast], tmp_path / "bad.png", x="time")
    apart = _timed_run(tmp_path, "apart", 2, [(0, 1.0, 9.0)])
    with pytest.raises(RunDirError, match="share no span of wall-clock time"):
        wall_curve([read_run(fast), read_run(apart)])


def test_wall_axis_unit_and_reference_legend() -> None:
    from td3.use.plot import ref_legend, wall_unit

    assert wall_unit(600.0) == (1.0, "seconds") and wall_unit(601.0) == (60.0, "minutes")
    assert ref_legend("reference", 4372.44) == "reference: 4372.44"
    assert ref_legend("goal: 3000", 3000.0) == "goal: 3000"  # the value is not said twice


def test_per_seed_draws_each_run_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--per-seed: a line per run in seed order within its setting, labelled with the seed, each run's
    own wall-clock span (a slow seed's line goes on past where the fast one ended)."""
    from td3.use.plot import group_runs

    fast = _timed_run(tmp_path, "fast", 1, [(0, 0.0, 1.0), (1000, 10.0, 2.0), (2000, 20.0, 3.0)])
    slow = _timed_run(tmp_path, "slow", 0, [(0, 2.0, 1.5), (1000, 4.0, 5.0), (2000, 6.0, 9.0)])
    other = fake_run(tmp_path, "other", 0, preset="paper")
    runs = [read_run(d) for d in (fast, slow, other)]
    assert [[r.seed for r in g] for g in group_runs(runs)] == [[1, 0], [0]]
    assert [[(r.setting, r.seed) for r in g] for g in group_runs(runs, per_seed=True)] == [
        [("fujimoto", 0)],
        [("fujimoto", 1)],
        [("paper", 0)],
    ]

    figures = _saved_figures(monkeypatch)
    plot_runs([fast, slow], tmp_path / "seeds.png", x="wall", per_seed=True)
    lines = figures[-1].axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["fujimoto: s0", "fujimoto: s1"]
    np.testing.assert_array_equal(lines[0].get_xdata(), [1.5, 5.0, 9.0])  # slow's own span, to 9 s
    np.testing.assert_array_equal(lines[0].get_ydata(), [2.0, 4.0, 6.0])
    np.testing.assert_array_equal(lines[1].get_xdata(), [1.0, 2.0, 3.0])
    plot_runs([fast, slow], tmp_path / "mean.png", x="wall")
    (mean,) = figures[-1].axes[0].get_lines()
    assert mean.get_label().startswith("fujimoto: mean of 2 seeds") and mean.get_xdata()[-1] == 3.0

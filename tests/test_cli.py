"""The td3 command end to end on tiny runs: files and columns, help, one-line errors."""

import csv
import json

import pytest
from typer.testing import CliRunner

from td3.cli import app

runner = CliRunner()
TINY = ["hidden_sizes=16,16", "start_steps=200", "batch_size=32", "eval_every=250", "eval_episodes=2"]


def _sets(*pairs: str) -> list[str]:
    return [x for p in pairs for x in ("--set", p)]


def test_train_writes_the_run_directory(tmp_path) -> None:
    out = tmp_path / "run"
    args = ["train", "Pendulum-v1", "--steps", "600", "--seed", "3", "--out", str(out), "--no-video"]
    result = runner.invoke(app, args + _sets(*TINY))
    assert result.exit_code == 0, result.output
    assert "final eval return" in result.output and "step 600/600" in result.output
    with open(out / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["0", "250", "500", "600"]
    assert {"step", "return_mean", "return_std", "episodes", "wall_s"} <= set(rows[0])
    assert all(r["episodes"] == "2" for r in rows)
    with open(out / "episodes.csv", newline="") as f:
        assert next(csv.reader(f)) == ["step", "return", "length"]
    record = json.loads((out / "config.json").read_text())
    assert record["preset"] == "fujimoto" and record["config"]["hidden_sizes"] == [16, 16]
    assert record["config"]["tau"] == 0.005  # untouched fields keep the preset's value
    assert list((out / "tb").glob("events.out.tfevents.*"))
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    evaluated = runner.invoke(app, ["eval", str(out), "--episodes", "3"])
    assert evaluated.exit_code == 0, evaluated.output
    assert evaluated.output.count("episode ") == 3 and "checkpoint step 600" in evaluated.output

    plotted = runner.invoke(app, ["plot", str(out), "--out", str(tmp_path / "c.png"), "--ref", "-200"])
    assert plotted.exit_code == 0 and (tmp_path / "c.png").stat().st_size > 10_000, plotted.output
    per_seed = runner.invoke(
        app, ["plot", str(out), "--x", "wall", "--per-seed", "--out", str(tmp_path / "w.png")]
    )
    assert per_seed.exit_code == 0 and (tmp_path / "w.png").stat().st_size > 10_000, per_seed.output

    extended = runner.invoke(app, ["train", "--resume", str(out), "--steps", "800", "--quiet", "--no-video"])
    assert extended.exit_code == 0, extended.output
    with open(out / "eval.csv", newline="") as f:
        assert [r["step"] for r in csv.DictReader(f)] == ["0", "250", "500", "600", "750", "800"]


def test_help_documents_every_field_with_its_default() -> None:
    from td3.agent.config import field_help

    result = runner.invoke(app, ["train", "--help"], terminal_width=140)
    assert result.exit_code == 0
    for name, default, _ in field_help():
        assert f"{name} " in result.output and default in result.output
    assert "--preset" in result.output and "no-cdq" in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "Pendulm-v1", "--steps", "10"], "unknown env id 'Pendulm-v1'; did you mean Pendulum-v1"),
        (["train", "CartPole-v1"], "action space is Discrete"),
        (["train", "Pendulum-v1", "--set", "tau=2"], r"tau must be in (0, 1], got 2.0"),
        (["train", "Pendulum-v1", "--set", "taux=0.1"], "unknown config field 'taux'; did you mean 'tau'?"),
        (["train", "Pendulum-v1", "--set", "batch_size=1.5"], "batch_size must be an integer, got '1.5'"),
        (["train", "Pendulum-v1", "--steps", "0"], "steps must be a positive integer"),
        (["train", "Pendulum-v1", "--preset", "td4"], "unknown preset 'td4'"),
        (
            ["train", "Pendulum-v1", "--set", "batch_size=512", "--set", "buffer_size=100"],
            "must be <= buffer_size",
        ),
        (["train", "--resume", "no/such/dir"], "run directory no/such/dir does not exist"),
        (["train", "--resume", "some/run", "--seeds", "0-1"], "drop ENV_ID, --set, --out and --seeds"),
        (["eval", "no/such/dir"], "run directory no/such/dir does not exist"),
        (["video", "no/such/dir"], "does not exist"),
        (["plot", "no/such/dir"], "no/such/dir"),
        (["train"], "give an ENV_ID"),
    ],
)
def test_bad_input_is_one_line_without_traceback(args: list[str], message: str) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("td3: error: "), result.output
    assert message in lines[0]
    assert "Traceback" not in result.output


class _FakeMirror:
    """Stands in for W&B: records how the command closed it."""

    def __init__(self) -> None:
        self.closed: list[int] = []

    def start(self, run_dir, record, resume_step) -> None:
        pass

    def log(self, step, values) -> None:
        pass

    def finish(self, exit_code: int = 0) -> None:
        self.closed.append(exit_code)


@pytest.mark.parametrize(
    ("args", "exit_code"),
    [
        ([], 0),  # trained, curve drawn: closed once, as done
        (["--resume", "no/such/dir"], 2),  # td3's one-line error: closed once, as failed with its code
        (["--set", "batch_size=0"], 2),  # a bad setting: the same
    ],
)
def test_the_wandb_run_is_closed_once_with_the_commands_exit_code(
    tmp_path, monkeypatch: pytest.MonkeyPatch, args: list[str], exit_code: int
) -> None:
    import td3.cli

    mirror = _FakeMirror()
    monkeypatch.setattr(td3.cli, "_mirror", lambda logger, project: mirror)
    env = [] if "--resume" in args else ["Pendulum-v1", "--out", str(tmp_path / "run")]
    tiny = [] if "--resume" in args else _sets(*TINY)
    result = runner.invoke(app, ["train", *env, "--steps", "300", "--no-video", "-q", *tiny, *args])
    assert result.exit_code == exit_code, result.output
    assert mirror.closed == [exit_code]

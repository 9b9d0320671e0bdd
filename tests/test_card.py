"""The Hugging Face model card td3 export writes beside the policy, read back with huggingface_hub's own
parser: the numbers of eval.csv's last row, the settings, a command that trains them, code that runs,
and the rule that an existing README.md is kept unless --force."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import td3
from td3.agent.config import parse_overrides, preset
from td3.cli import app
from td3.use.card import to_yaml, train_command
from td3.use.export import config_digest, numpy_policy

pytestmark = pytest.mark.needs_module("huggingface_hub", 'pip install -e ".[dev]"')


@pytest.fixture
def run(tiny_run: Path, tmp_path: Path) -> Path:
    """A copy of the tiny Pendulum-v1 run (400 steps, evaluations at 0 and 400), free to change."""
    return Path(shutil.copytree(tiny_run, tmp_path / "run"))


def last_row(run_dir: Path) -> dict[str, str]:
    with open(run_dir / "eval.csv", newline="") as f:
        return list(csv.DictReader(f))[-1]


def test_the_metadata_reads_back_with_the_right_numbers(run: Path, tmp_path: Path) -> None:
    from huggingface_hub import ModelCard, metadata_load

    exported = td3.export(run, tmp_path / "hub" / "policy.npz", card=True)
    assert exported.card == tmp_path / "hub" / "README.md"
    card = ModelCard.load(exported.card)
    row = last_row(run)
    assert row["step"] == "400" and row["episodes"] == "2"
    assert card.data.library_name == "td3"
    assert card.data.tags == ["reinforcement-learning", "deep-reinforcement-learning", "td3", "Pendulum-v1"]
    (result,) = card.data.eval_results
    assert (result.task_type, result.dataset_name, result.dataset_type) == (
        "reinforcement-learning",
        "Pendulum-v1",
        "Pendulum-v1",
    )
    assert result.metric_type == "mean_reward" and result.verified is False
    mean, std = float(row["return_mean"]), float(row["return_std"])
    assert result.metric_value == f"{mean:.2f} +/- {std:.2f}"
    value, spread = (float(x) for x in result.metric_value.split(" +/- "))
    assert value == pytest.approx(mean, abs=0.005) and spread == pytest.approx(std, abs=0.005)
    assert result.metric_args == {"step": 400, "episodes": 2}

    settings = metadata_load(exported.card)["td3"]
    record = json.loads((run / "config.json").read_text())
    assert settings["config"] == record["config"]  # every setting, as config.json holds it
    assert settings["config_sha256"] == config_digest(record["config"]) == exported.metadata["config_sha256"]
    assert (settings["env_id"], settings["preset"], settings["seed"], settings["steps"]) == (
        "Pendulum-v1",
        "fujimoto",
        0,
        400,
    )
    assert (settings["checkpoint_step"], settings["file"], settings["format"]) == (400, "policy.npz", "npz")
    assert "at step 400 over 2 episodes" in card.text and f"**{mean:.2f} +/- {std:.2f}**" in card.text


def test_the_command_in_the_card_trains_the_same_settings(run: Path, tmp_path: Path) -> None:
    record = json.loads((run / "config.json").read_text())
    command = train_command(record)
    assert command is not None
    assert command.startswith("td3 train Pendulum-v1 --preset fujimoto --seed 0 --steps 400 --set ")
    sets = re.findall(r"--set (\S+)", command)
    assert "hidden_sizes=32,32" in sets and "start_steps=300" in sets  # tests/tiny_pendulum.py's fields
    # td3's own --set parser turns the command back into exactly the recorded config
    assert preset("fujimoto", "Pendulum-v1", **parse_overrides(sets)).to_dict() == record["config"]
    card = td3.export(run, tmp_path / "p.npz", card=True).card
    assert card is not None and f"```bash\n{command}\n```" in card.read_text()
    assert train_command({**record, "env_id": None}) is None  # an env factory has no id


def test_the_usage_code_in_the_card_runs(run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    card = td3.export(run, tmp_path / "hub" / "policy.npz", card=True).card
    assert card is not None
    blocks = re.findall(r"```python\n(.*?)```", card.read_text(), flags=re.S)
    assert len(blocks) == 2  # load the policy; run an episode with it
    monkeypatch.chdir(card.parent)  # the card names the file as it lies beside it
    scope: dict = {}
    exec(blocks[0], scope)
    assert scope["action"].shape == (1,) and scope["action"].dtype == np.float32
    exec(blocks[1], scope)  # a whole Pendulum-v1 episode (200 steps) with the exported policy
    assert -16.3 * 200 < scope["total"] <= 0  # Pendulum's reward per step lies in [-16.3, 0]


@pytest.mark.needs_module("onnxruntime", 'pip install -e ".[export]"')
@pytest.mark.needs_module("onnx", 'pip install -e ".[export]"')
def test_an_onnx_card_runs_with_onnxruntime(
    run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    card = td3.export(run, tmp_path / "hub" / "actor.onnx", card=True).card
    assert card is not None
    text = card.read_text()
    assert 'ort.InferenceSession("actor.onnx"' in text
    load, episode = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    monkeypatch.chdir(card.parent)
    scope: dict = {}
    exec(load, scope)
    want = numpy_policy(td3.export(run, tmp_path / "p.npz").path)(np.zeros(3, np.float32))
    np.testing.assert_allclose(scope["action"], want, atol=1e-5)
    assert scope["meta"]["env_id"] == "Pendulum-v1"


def test_an_existing_readme_is_kept_unless_force(run: Path, tmp_path: Path) -> None:
    """The policy is what was asked for: a README.md already beside it (a project's own) is kept, the
    card is not written, and a note says so; --force replaces it."""
    hub = tmp_path / "hub"
    hub.mkdir()
    (hub / "README.md").write_text("mine\n")
    kept = td3.export(run, hub / "policy.npz", card=True)
    assert kept.card is None and (hub / "policy.npz").is_file()
    assert any("README.md already exists, so no model card was written" in n for n in kept.notes)
    assert (hub / "README.md").read_text() == "mine\n"
    td3.export(run, hub / "policy.npz", force=True)  # no card asked for: the README stays as it is
    assert (hub / "README.md").read_text() == "mine\n"
    td3.export(run, hub / "policy.npz", card=True, force=True)
    assert (hub / "README.md").read_text().startswith('---\nlibrary_name: "td3"\n')

    # from the command line: the export is written, one note line, the README untouched
    (hub / "README.md").write_text("mine\n")
    result = CliRunner().invoke(app, ["export", str(run), "--out", str(hub / "other.npz")])
    assert result.exit_code == 0, result.output
    assert f"td3: note: {hub / 'README.md'} already exists, so no model card was written" in result.output
    assert (hub / "other.npz").is_file() and (hub / "README.md").read_text() == "mine\n"
    result = CliRunner().invoke(app, ["export", str(run), "--out", str(hub / "third.npz"), "--no-card"])
    assert result.exit_code == 0 and "model card" not in result.output, result.output


def test_the_curve_and_video_come_along(run: Path, tmp_path: Path) -> None:
    bare = td3.export(run, tmp_path / "bare" / "policy.npz", card=True).card
    assert bare is not None and "curve.png" not in bare.read_text() and "video.mp4" not in bare.read_text()
    (run / "curve.png").write_bytes(b"\x89PNG curve")
    (run / "video.mp4").write_bytes(b"mp4 video")
    card = td3.export(run, tmp_path / "hub" / "policy.npz", card=True).card
    assert card is not None
    text = card.read_text()
    assert "![learning curve: evaluation return against env steps](curve.png)" in text
    assert '<video controls src="video.mp4"' in text
    assert (card.parent / "curve.png").read_bytes() == b"\x89PNG curve"  # copied: the folder uploads whole
    assert (card.parent / "video.mp4").read_bytes() == b"mp4 video"

    # beside the run itself (td3 export's default --out): the run's own files, nothing to copy or refuse
    card = td3.export(run, run / "policy.npz", card=True).card
    assert card == run / "README.md" and "(curve.png)" in card.read_text()

    # someone else's curve.png where the card goes is not overwritten without force: no card then
    other = tmp_path / "other"
    other.mkdir()
    (other / "curve.png").write_bytes(b"theirs")
    kept = td3.export(run, other / "policy.npz", card=True)
    assert kept.card is None and any("curve.png already exists" in n for n in kept.notes)
    assert (other / "curve.png").read_bytes() == b"theirs" and not (other / "README.md").exists()


def test_a_run_without_evaluations_gets_a_card_without_results(run: Path, tmp_path: Path) -> None:
    from huggingface_hub import ModelCard, metadata_load

    header = (run / "eval.csv").read_text().splitlines()[0]
    (run / "eval.csv").write_text(header + "\n")
    card = td3.export(run, tmp_path / "p.npz", card=True).card
    assert card is not None
    assert "model-index" not in metadata_load(card)
    assert ModelCard.load(card).data.eval_results is None
    assert "holds no evaluation" in card.read_text()


def test_the_yaml_reads_back_as_written() -> None:
    import yaml  # huggingface_hub's own YAML reader

    data = {
        "plain": "td3",
        "quoted": 'a: "b" # c\n- d',
        "colon id": "my_pkg.envs:MyEnv-v0",
        "numbers": [0, -3, 2.5, 1e-05, 3e20, -1.5e-07, 4372.44, float("inf")],
        "others": [None, True, False, "ü", [], {}],
        "nested": [{"name": "x", "results": [{"v": 1, "w": [1, 2]}]}, [1, [2]]],
        "empty": {},
    }
    assert yaml.safe_load(to_yaml(data)) == data

"""The Hugging Face model card of an exported policy: ``README.md`` beside the file ``td3 export`` wrote.

A model card is Markdown opening with YAML metadata between ``---`` lines, the form the Hugging Face Hub
reads, so the folder can be uploaded to the Hub as it is. The metadata: ``library_name: td3``; the tags
reinforcement-learning, deep-reinforcement-learning, the algorithm (td3 or td7) and the env; a
``model-index`` entry whose metric is the evaluation return as the Hub's reinforcement-learning models
give it (``type: mean_reward``, ``value: "MEAN +/- STD"``), from the last row of the run's eval.csv,
with that row's step and episode count in the metric's ``args``; and a ``td3`` section with the run's
settings (env id, preset, seed, steps, the exported checkpoint's step, the fields changed from the
preset, the whole resolved config and its digest). The text: what the policy is, its evaluation, the
command that trains the same settings (config.json records the settings, not the command line, so the
command is rebuilt from them), how to run it with onnxruntime or td3, and the learning curve and the
video where the run directory has them (copied beside the card when the export is written elsewhere).

The YAML is written by this module (every string JSON-quoted, which YAML reads as it is), so writing a
card needs no package beyond td3's own; the tests read it back with huggingface_hub's own parser.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from td3.errors import ExportError, RunDirError
from td3.store.rundir import read_config, write_atomic
from td3.use.plot import changed_fields, read_csv_rows

CARD_NAME = "README.md"
MEDIA = ("curve.png", "video.mp4")  # shown in the card where the run directory has them
PAPERS = {
    "td3": "TD3 (Fujimoto, van Hoof and Meger, ICML 2018, arXiv 1802.09477)",
    "td7": "TD7 (Fujimoto et al., NeurIPS 2023, arXiv 2306.02451)",
}


def card_path(export_path: str | Path) -> Path:
    """Where the card of an export goes: README.md in the exported file's folder."""
    return Path(export_path).parent / CARD_NAME


def _media(run_dir: Path, export_path: Path) -> list[tuple[Path, Path]]:
    """(source in the run directory, destination beside the card) of each media file the run has."""
    folder = export_path.parent
    return [(run_dir / name, folder / name) for name in MEDIA if (run_dir / name).is_file()]


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and a.samefile(b)
    except OSError:
        return False


def card_blocker(run_dir: str | Path, export_path: str | Path, force: bool = False) -> Path | None:
    """The first file that writing the card would overwrite while ``force`` is off: the README.md beside
    ``export_path``, or a curve.png or video.mp4 there that is not the run's own; None where nothing is."""
    run_dir, export_path = Path(run_dir), Path(export_path)
    if force:
        return None
    if card_path(export_path).exists():
        return card_path(export_path)
    for src, dst in _media(run_dir, export_path):
        if dst.exists() and not _same_file(src, dst):
            return dst
    return None


def check_card(run_dir: str | Path, export_path: str | Path, force: bool = False) -> None:
    """ExportError (one line) where writing the card would overwrite a file (``card_blocker``)."""
    blocker = card_blocker(run_dir, export_path, force)
    if blocker is not None:
        raise ExportError(
            f"{blocker} already exists; pass --force (td3.export: force=True) to overwrite it, "
            "or --no-card (card=False) to write no model card"
        )


def last_evaluation(run_dir: str | Path) -> dict[str, float] | None:
    """The last row of the run's eval.csv as numbers (step, return_mean, return_std, ...); None if none."""
    try:
        rows = read_csv_rows(Path(run_dir) / "eval.csv") if (Path(run_dir) / "eval.csv").is_file() else None
    except RunDirError:
        return None
    if not rows:
        return None
    row, out = rows[-1], {}
    for key in ("step", "return_mean", "return_std", "return_min", "return_max", "episodes", "success_rate"):
        try:
            out[key] = float(row[key])
        except (KeyError, TypeError, ValueError):
            continue
    if out.get("success_rate") is not None and not math.isfinite(out["success_rate"]):
        del out["success_rate"]  # a goal env that reported no success: the returns still stand
    if not {"step", "return_mean", "return_std"} <= out.keys() or not all(map(math.isfinite, out.values())):
        return None
    return out


def train_command(record: dict[str, Any]) -> str | None:
    """The ``td3 train`` command that trains the settings of config.json's ``record``; None where the env
    has no id (a run trained from Python on an env factory)."""
    env_id = record.get("env_id")
    if not isinstance(env_id, str) or not env_id:
        return None
    parts = ["td3", "train", env_id, "--preset", str(record.get("preset", "fujimoto"))]
    parts += ["--seed", str(record.get("seed", 0))]
    if record.get("steps") is not None:
        parts += ["--steps", str(record["steps"])]
    for field in changed_fields(record, bookkeeping=True):
        parts += ["--set", field]
    return " ".join(_shell_word(p) for p in parts)


def _shell_word(word: str) -> str:
    return word if re.fullmatch(r"[A-Za-z0-9_.,:=/+-]+", word) else "'" + word.replace("'", "'\\''") + "'"


def metadata(
    record: dict[str, Any], meta: dict[str, Any], evaluation: dict[str, float] | None, file: str, fmt: str
) -> dict[str, Any]:
    """The card's YAML metadata (module docstring) as a dict."""
    algorithm = str(meta.get("algorithm") or "td3")
    env = str(record.get("env_name") or meta.get("env_name") or record.get("env_id"))
    data: dict[str, Any] = {
        "library_name": "td3",
        "tags": ["reinforcement-learning", "deep-reinforcement-learning", algorithm, env],
    }
    if evaluation is not None:
        value = f"{evaluation['return_mean']:.2f} +/- {evaluation['return_std']:.2f}"
        args = {"step": int(evaluation["step"])}
        if "episodes" in evaluation:
            args["episodes"] = int(evaluation["episodes"])
        data["model-index"] = [
            {
                "name": f"{algorithm}-{env}",
                "results": [
                    {
                        "task": {"type": "reinforcement-learning", "name": "reinforcement-learning"},
                        "dataset": {"name": env, "type": env},
                        "metrics": [
                            {
                                "type": "mean_reward",
                                "value": value,
                                "name": "mean_reward",
                                "verified": False,
                                "args": args,
                            },
                            *(
                                [
                                    {
                                        "type": "success_rate",
                                        "value": f"{evaluation['success_rate']:.2f}",
                                        "name": "success_rate",
                                        "verified": False,
                                        "args": args,
                                    }
                                ]
                                if "success_rate" in evaluation
                                else []
                            ),
                        ],
                    }
                ],
            }
        ]
    data["td3"] = {
        "algorithm": algorithm,
        "env_id": record.get("env_id"),
        "preset": record.get("preset"),
        "seed": record.get("seed"),
        "steps": record.get("steps"),
        "checkpoint_step": meta.get("step"),
        "file": file,
        "format": fmt,
        "changed": changed_fields(record, bookkeeping=True),
        "config_sha256": meta.get("config_sha256"),
        "config": record.get("config") or {},
        "versions": record.get("versions") or {},
    }
    return data


def to_yaml(data: dict[str, Any]) -> str:
    """``data`` (dicts, lists, strings, numbers, booleans, None) as block YAML, every string JSON-quoted."""
    return "\n".join(_yaml(data, 0)) + "\n"


def _scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return ".nan"
        if not math.isfinite(value):
            return ".inf" if value > 0 else "-.inf"
        text = repr(value)  # YAML 1.1 (PyYAML) reads 1e-05 as a string: its floats need a point
        return text.replace("e", ".0e", 1) if "e" in text and "." not in text else text
    if isinstance(value, (list, tuple)) and not value:
        return "[]"
    if isinstance(value, dict) and not value:
        return "{}"
    return json.dumps(str(value))


def _is_scalar(value: Any) -> bool:
    return not isinstance(value, (dict, list, tuple)) or not value


def _yaml(value: Any, indent: int) -> list[str]:
    pad = " " * indent
    lines: list[str] = []
    if isinstance(value, dict):
        for key, item in value.items():
            name = key if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", str(key)) else json.dumps(str(key))
            if _is_scalar(item):
                lines.append(f"{pad}{name}: {_scalar(item)}")
            else:
                lines += [f"{pad}{name}:", *_yaml(item, indent + 2)]
        return lines
    for item in value:
        if _is_scalar(item):
            lines.append(f"{pad}- {_scalar(item)}")
        else:
            first, *rest = _yaml(item, indent + 2)
            lines += [f"{pad}- {first.lstrip()}", *rest]
    return lines


def card_text(
    run_dir: str | Path,
    export_path: str | Path,
    fmt: str,
    meta: dict[str, Any],
    notes: Sequence[str] = (),
) -> str:
    """The model card of the policy that ``td3 export`` wrote from ``run_dir`` to ``export_path``."""
    run_dir, export_path = Path(run_dir), Path(export_path)
    record = read_config(run_dir)
    evaluation = last_evaluation(run_dir)
    file = export_path.name
    algorithm = str(meta.get("algorithm") or "td3")
    env = str(record.get("env_name") or meta.get("env_name"))
    obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
    what = "checkpoint policy (the best assessed one)" if meta.get("policy") == "checkpoint" else "policy"
    text = [
        "---",
        to_yaml(metadata(record, meta, evaluation, file, fmt)).rstrip("\n"),
        "---",
        "",
        f"# {algorithm.upper()} policy for {env}",
        "",
        f"The deterministic {what} of a {PAPERS.get(algorithm, algorithm)} agent trained on `{env}` with "
        f"td3 (preset `{record.get('preset')}`, seed {record.get('seed')}, {_steps(record.get('steps'))} "
        f"env steps), exported by `td3 export` as {fmt.upper()} (`{file}`, the checkpoint at step "
        f"{meta.get('step')}): observation in, float32 `[batch, {obs_dim}]`; action out in the env's own "
        f"units, float32 `[batch, {act_dim}]`.",
        "",
        "## Evaluation",
        "",
    ]
    if evaluation is None:
        text.append("The run's eval.csv holds no evaluation, so this card reports none.")
    else:
        episodes = f" over {int(evaluation['episodes'])} episodes" if "episodes" in evaluation else ""
        spread = (
            f"; min {evaluation['return_min']:.2f}, max {evaluation['return_max']:.2f}"
            if {"return_min", "return_max"} <= evaluation.keys()
            else ""
        )
        text.append(
            f"Deterministic evaluation return at step {int(evaluation['step'])}{episodes}: "
            f"**{evaluation['return_mean']:.2f} +/- {evaluation['return_std']:.2f}** (mean +/- std{spread}), "
            "the last row of the run's eval.csv."
        )
        if "success_rate" in evaluation:
            text.append(
                f'Success rate (`info["is_success"]` at each episode\'s last step): '
                f"**{evaluation['success_rate']:.2f}**{episodes}."
            )
        if meta.get("step") is not None and int(evaluation["step"]) != int(meta["step"]):
            text.append(
                f"The exported checkpoint is at step {meta['step']}, which that evaluation does not describe."
            )
    command = train_command(record)
    text += ["", "## Training", ""]
    if command is None:
        text.append("Trained from Python on an env factory, so no `td3 train` command can repeat it.")
    else:
        text += [
            "The command that trains these settings (rebuilt from the run's config.json, which records the "
            "settings, not the command line):",
            "",
            "```bash",
            command,
            "```",
        ]
    versions = record.get("versions") or {}
    if versions:
        text += ["", "Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + "."]
    text += ["", *[f"Note: {n}." for n in notes]] if notes else []
    text += ["", "## Usage", "", *_usage(file, fmt, record, obs_dim)]
    shown = [name for name in MEDIA if (run_dir / name).is_file()]
    if "curve.png" in shown:
        text += [
            "",
            "## Learning curve",
            "",
            "![learning curve: evaluation return against env steps](curve.png)",
        ]
    if "video.mp4" in shown:
        text += ["", "## Video", "", '<video controls src="video.mp4" width="480"></video>', ""]
        text += ["One deterministic episode of the policy: [video.mp4](video.mp4)."]
    changed = changed_fields(record, bookkeeping=True)
    text += [
        "",
        "## Settings",
        "",
        f"Preset `{record.get('preset')}`"
        + (", changed: " + ", ".join(f"`{c}`" for c in changed) if changed else ", unchanged")
        + ". Every resolved setting is in this card's metadata (`td3.config`), as the run's config.json "
        "holds it.",
    ]
    return "\n".join(text).rstrip("\n") + "\n"


def _steps(steps: Any) -> str:
    return f"{steps:,}" if isinstance(steps, int) else str(steps)


def _usage(file: str, fmt: str, record: dict[str, Any], obs_dim: int) -> list[str]:
    env_id = record.get("env_id") or record.get("env_name")
    episode = [
        "",
        "An episode (the env's own observation and action units):",
        "",
        "```python",
        "import gymnasium as gym",
        "",
        f"env = gym.make({json.dumps(env_id)})",
        "obs, _ = env.reset(seed=0)",
        "done, total = False, 0.0",
        "while not done:",
        "    obs, reward, terminated, truncated, _ = env.step(act(obs))",
        "    total, done = total + float(reward), terminated or truncated",
        "```",
    ]
    if fmt == "onnx":
        return [
            "With onnxruntime (`pip install onnxruntime`; no JAX, no td3):",
            "",
            "```python",
            "import numpy as np",
            "import onnxruntime as ort",
            "",
            f'session = ort.InferenceSession("{file}", providers=["CPUExecutionProvider"])',
            "meta = session.get_modelmeta().custom_metadata_map  # env_id, obs_dim, act_dim, step, ...",
            "",
            "def act(obs):",
            '    return session.run(None, {"obs": np.asarray(obs, np.float32).reshape(1, -1)})[0][0]',
            "",
            f"action = act(np.zeros({obs_dim}))",
            "```",
            *episode,
            "",
            f'With td3, `td3.use.export.read_metadata("{file}")` reads the same metadata as a dict; '
            "`td3 export RUN_DIR --format npz` writes the policy for numpy alone.",
        ]
    return [
        "With td3 installed, in numpy alone (no JAX):",
        "",
        "```python",
        "import numpy as np",
        "from td3.use.export import numpy_policy",
        "",
        f'act = numpy_policy("{file}")  # one observation or a batch; act.metadata: env_id, step, ...',
        f"action = act(np.zeros({obs_dim}, np.float32))",
        "```",
        *episode,
        "",
        "Or with numpy itself: `np.load(path, allow_pickle=False)` holds `kernel_<i>`, `bias_<i>`, `scale`, "
        "`offset` and the `metadata` JSON (docs/deploy.md of td3 says how they compose).",
    ]


def write_card(
    run_dir: str | Path,
    export_path: str | Path,
    fmt: str,
    meta: dict[str, Any],
    notes: Sequence[str] = (),
    force: bool = False,
) -> Path:
    """Write README.md beside ``export_path`` (and copy the run's curve.png and video.mp4 beside it when
    it is elsewhere); ExportError where that would overwrite a file and ``force`` is off."""
    run_dir, export_path = Path(run_dir), Path(export_path)
    check_card(run_dir, export_path, force)
    text = card_text(run_dir, export_path, fmt, meta, notes)
    for src, dst in _media(run_dir, export_path):
        if not _same_file(src, dst):
            write_atomic(dst, src.read_bytes())
    path = card_path(export_path)
    write_atomic(path, text)
    return path

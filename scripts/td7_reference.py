"""Reference numbers for TD7's update, made with the authors' own PyTorch code (sfujim/TD7).

    python scripts/td7_reference.py --td7 /path/to/TD7/checkout [--td7-commit HASH]
                                    [--out tests/fixtures/td7_reference]

``--td7`` is a folder that holds the authors' ``TD7.py`` and ``buffer.py`` (a checkout or an extracted
archive of https://github.com/sfujim/TD7). This script does not contain that code: it imports it from
there. It needs PyTorch (CPU is enough) and numpy, neither of which the project itself depends on; run
it from a separate environment. ``--td7-commit`` names the commit the folder was taken from (read with
``git -C DIR rev-parse HEAD`` when not given); the git blob hashes of the two files are recorded either
way, so the fixture can be checked against a commit's tree (``git ls-tree HEAD``).

Two scenarios are written into ``--out`` (see the README written there, which documents every key):

- ``inputs.npz`` / ``outputs.npz`` ("main"): the reference Agent with target_policy_noise 0 and batch size
  8, its target / fixed copies re-initialised so that all seven networks differ, non-trivial value
  trackers and buffer priorities, and five consecutive train() calls at training steps 248..252, so
  that the actor updates (steps 248, 250, 252), the value clip is active, and the every-250-steps
  target copy, max-priority reset and tracker refresh happen inside the recorded window (step 250).
- ``fresh_inputs.npz`` / ``fresh_outputs.npz`` ("fresh"): the Agent exactly as its constructor leaves it
  (targets equal to the online networks, the code's own tracker values), smaller widths, three calls at
  training steps 1..3.

The reference's train() returns nothing. Its intermediate tensors and losses are read, not recomputed:
a ``sys.settrace`` tracer attached only to ``Agent.train``'s frames copies the frame's locals on every
line (so that a name that is rebound, ``Q``, ``fixed_zsa`` and ``Q_target``, is seen in each of its
values). The buffer's ``sample`` is replaced on the instance by one that returns fixed rows of the
buffer in a fixed order, and its ``update_priority`` / ``reset_max_priority`` are wrapped on the
instance (calling the originals) to record what they receive and leave. Nothing else is changed.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import platform
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

STATE_DIM = 5
ACTION_DIM = 2
MAX_ACTION = 1.0
BATCH = 8
MODULES = (
    "encoder",
    "fixed_encoder",
    "fixed_encoder_target",
    "actor",
    "actor_target",
    "critic",
    "critic_target",
)
# Locals of Agent.train recorded per step: (local name, which of its values, key).
TRACED = (
    ("next_zs", 0, "enc_next_zs"),
    ("zs", 0, "enc_zs"),
    ("pred_zs", 0, "enc_pred_zs"),
    ("encoder_loss", 0, "encoder_loss"),
    ("fixed_target_zs", 0, "fixed_target_zs"),
    ("next_action", 0, "next_action"),
    ("fixed_target_zsa", 0, "fixed_target_zsa"),
    ("Q_target", 0, "q_target_raw"),
    ("Q_target", 1, "q_target"),
    ("fixed_zs", 0, "fixed_zs"),
    ("fixed_zsa", 0, "fixed_zsa"),
    ("Q", 0, "critic_q"),
    ("td_loss", 0, "td_loss"),
    ("critic_loss", 0, "critic_loss"),
    ("priority", 0, "priority"),
    ("actor", 0, "actor_action"),
    ("fixed_zsa", 1, "actor_fixed_zsa"),
    ("Q", 1, "actor_q"),
    ("actor_loss", 0, "actor_loss"),
)
SCENARIOS = {
    # name: widths, number of train() calls, training_steps before the first call, file prefix
    "main": dict(
        widths=dict(zs_dim=64, enc_hdim=96, critic_hdim=128, actor_hdim=80), calls=5, start=247, prefix=""
    ),
    "fresh": dict(
        widths=dict(zs_dim=16, enc_hdim=24, critic_hdim=32, actor_hdim=20), calls=3, start=0, prefix="fresh_"
    ),
}


def git_blob_hash(path: Path) -> str:
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def make_rows(rng: np.random.Generator, n_rows: int, index: np.ndarray) -> dict[str, np.ndarray]:
    """Transitions for the buffer; every batch (a row of ``index``) gets at least one terminal and one not."""
    state = rng.standard_normal((n_rows, STATE_DIM)).astype(np.float32)
    action = rng.uniform(-1.0, 1.0, (n_rows, ACTION_DIM)).astype(np.float32)
    next_state = (state + 0.1 * rng.standard_normal((n_rows, STATE_DIM))).astype(np.float32)
    reward = rng.standard_normal((n_rows, 1)).astype(np.float32)
    done = rng.uniform(size=(n_rows, 1)) < 0.25
    done[index[:, 0]] = True
    done[index[:, 1]] = False
    not_done = (1.0 - done).astype(np.float32)
    return dict(state=state, action=action, next_state=next_state, reward=reward, not_done=not_done)


class TrainTracer:
    """Reads the locals of Agent.train at every line; keeps each distinct value a name is bound to."""

    def __init__(self, code):
        self.code = code
        self.seen: dict[str, list] = {}

    def _record(self, frame):
        for name, value in frame.f_locals.items():
            values = self.seen.setdefault(name, [])
            if not any(value is v for v in values):
                values.append(value)

    def _local(self, frame, event, arg):
        if event in ("line", "return"):
            self._record(frame)
        return self._local

    def _global(self, frame, event, arg):
        if event == "call" and frame.f_code is self.code:
            return self._local
        return None

    def __enter__(self):
        self.seen = {}
        sys.settrace(self._global)
        return self

    def __exit__(self, *exc):
        sys.settrace(None)


def state_dicts(agent, prefix: str) -> dict[str, np.ndarray]:
    out = {}
    for module in MODULES:
        for name, tensor in getattr(agent, module).state_dict().items():
            out[f"{prefix}/{module}.{name}"] = tensor.detach().cpu().numpy().copy()
    return out


def lap_huber_np(x: np.ndarray, min_priority: float = 1.0) -> float:
    x = x.astype(np.float64)
    return float(np.where(x < min_priority, 0.5 * x**2, min_priority * x).sum(1).mean())


def run_scenario(TD7, torch, name: str, cfg: dict, seed: int, like: dict | None = None):
    """One scenario in torch's current default dtype. ``like``: inputs of an earlier run whose initial
    parameters, priorities and trackers are loaded instead (the float64 audit of the float32 numbers)."""
    hp = TD7.Hyperparameters(batch_size=BATCH, target_policy_noise=0.0, **cfg["widths"])
    calls, start = cfg["calls"], cfg["start"]
    torch.manual_seed(seed)
    agent = TD7.Agent(STATE_DIM, ACTION_DIM, MAX_ACTION, offline=False, hp=hp)
    code_defaults = dict(
        max=agent.max,
        min=agent.min,
        max_target=agent.max_target,
        min_target=agent.min_target,
        training_steps=agent.training_steps,
        max_priority=agent.replay_buffer.max_priority,
    )
    buf = agent.replay_buffer
    rng = np.random.default_rng(seed)
    n_rows = calls * BATCH + 8  # 8 rows are never sampled
    index = rng.permutation(n_rows)[: calls * BATCH].reshape(calls, BATCH)
    rows = make_rows(rng, n_rows, index)
    for i in range(n_rows):
        buf.add(
            rows["state"][i],
            rows["action"][i] * MAX_ACTION,
            rows["next_state"][i],
            float(rows["reward"][i, 0]),
            float(1.0 - rows["not_done"][i, 0]),
        )

    if name == "main":
        # All seven networks distinct: the four target / fixed copies get fresh initialisations.
        torch.manual_seed(seed + 1)
        for target, cls, width in (
            ("actor_target", TD7.Actor, hp.actor_hdim),
            ("critic_target", TD7.Critic, hp.critic_hdim),
            ("fixed_encoder", TD7.Encoder, hp.enc_hdim),
            ("fixed_encoder_target", TD7.Encoder, hp.enc_hdim),
        ):
            fresh = cls(STATE_DIM, ACTION_DIM, hp.zs_dim, width)
            getattr(agent, target).load_state_dict(fresh.state_dict())
        # Stored priorities as after some training (>= 1, as the code's clamp makes them) and a
        # max_priority above all of them (as after a large priority since overwritten).
        buf.priority[:n_rows] = torch.tensor(rng.uniform(1.0, 1.2, n_rows), dtype=torch.float32)
        buf.max_priority = 2.5
        # Value trackers: the clip bounds at the 30% and 70% quantiles of the first batch's raw target
        # (min over the target critic's two heads), so that the clip acts on both sides.
        with torch.no_grad():
            ns = torch.tensor(rows["next_state"][index[0]], dtype=torch.get_default_dtype())
            tzs = agent.fixed_encoder_target.zs(ns)
            na = agent.actor_target(ns, tzs).clamp(-1, 1)
            raw = agent.critic_target(ns, na, agent.fixed_encoder_target.zsa(tzs, na), tzs).min(1)[0]
        raw = raw.numpy().astype(np.float64)
        agent.max_target = round(float(np.quantile(raw, 0.7)), 4)
        agent.min_target = round(float(np.quantile(raw, 0.3)), 4)
        agent.max = round(agent.max_target + 0.5, 4)
        agent.min = round(agent.min_target - 0.5, 4)
    agent.training_steps = start
    if like is not None:
        for module in MODULES:
            getattr(agent, module).load_state_dict(
                {
                    key.split(".", 1)[1]: torch.tensor(value, dtype=torch.get_default_dtype())
                    for key, value in like.items()
                    if key.startswith(f"init/{module}.")
                }
            )
        buf.priority[:n_rows] = torch.tensor(like["buffer/priority"], dtype=torch.get_default_dtype())
        buf.max_priority = float(like["buffer/max_priority"])
        for key in ("max", "min", "max_target", "min_target"):
            setattr(agent, key, float(like[key]))

    inputs = {
        "state_dim": np.int64(STATE_DIM),
        "action_dim": np.int64(ACTION_DIM),
        "max_action": np.float64(MAX_ACTION),
        "seed": np.int64(seed),
        "calls": np.int64(calls),
        "training_steps": np.int64(agent.training_steps),
        "max": np.float64(agent.max),
        "min": np.float64(agent.min),
        "max_target": np.float64(agent.max_target),
        "min_target": np.float64(agent.min_target),
        "buffer/size": np.int64(buf.size),
        "buffer/priority": buf.priority[: buf.size].numpy().copy(),
        "buffer/max_priority": np.float64(buf.max_priority),
        "batch_index": index.astype(np.int64),
    }
    for key, value in dataclasses.asdict(hp).items():
        if callable(value):
            inputs[f"hp/{key}"] = np.str_(value.__name__)
        else:
            inputs[f"hp/{key}"] = np.int64(value) if isinstance(value, int) else np.float64(value)
    for key, value in rows.items():
        inputs[f"buffer/{key}"] = value
        inputs[f"batch/{key}"] = value[index]
    inputs.update(state_dicts(agent, "init"))

    # --- instrumentation (instance attributes only; the originals are called) ---
    sample_count = [0]

    def sample():
        k = sample_count[0]
        sample_count[0] += 1
        buf.ind = index[k]
        return tuple(
            torch.tensor(arr[buf.ind], dtype=torch.get_default_dtype(), device=buf.device)
            for arr in (buf.state, buf.action, buf.next_state, buf.reward, buf.not_done)
        )

    log: dict = {}
    original_update, original_reset = buf.update_priority, buf.reset_max_priority

    def update_priority(priority):
        log["priority_arg"] = priority.detach().cpu().numpy().copy()
        original_update(priority)
        log["max_priority_after_update"] = float(buf.max_priority)

    def reset_max_priority():
        log["max_priority_before_reset"] = float(buf.max_priority)
        original_reset()
        log["reset_called"] = True

    buf.sample, buf.update_priority, buf.reset_max_priority = sample, update_priority, reset_max_priority
    tracer = TrainTracer(type(agent).train.__code__)

    outputs: dict[str, np.ndarray] = {}
    summary = []
    for k in range(1, calls + 1):
        log.clear()
        with tracer:
            agent.train()
        seen = tracer.seen
        p = f"step{k}"
        actor_updated = "actor_loss" in seen
        outputs[f"{p}/training_steps"] = np.int64(agent.training_steps)
        outputs[f"{p}/actor_updated"] = np.bool_(actor_updated)
        outputs[f"{p}/target_updated"] = np.bool_(log.get("reset_called", False))
        for local, which, key in TRACED:
            values = seen.get(local, [])
            if which < len(values):
                outputs[f"{p}/{key}"] = values[which].detach().cpu().numpy().copy()
        # the first value of each rebound name must be the critic step's, the second the actor step's
        assert len(seen["Q"]) == (2 if actor_updated else 1), (k, len(seen["Q"]))
        assert len(seen["Q_target"]) == 2
        for key in ("encoder_loss", "critic_loss", "actor_loss"):
            if f"{p}/{key}" in outputs:
                outputs[f"{p}/{key}"] = outputs[f"{p}/{key}"].reshape(())
        outputs[f"{p}/priority"] = outputs[f"{p}/priority"].reshape(-1)
        assert np.array_equal(outputs[f"{p}/priority"], log["priority_arg"].reshape(-1))
        outputs[f"{p}/max_priority_after_update"] = np.float64(log["max_priority_after_update"])
        if log.get("reset_called"):
            outputs[f"{p}/max_priority_before_reset"] = np.float64(log["max_priority_before_reset"])
        outputs[f"{p}/buffer_max_priority"] = np.float64(buf.max_priority)
        outputs[f"{p}/buffer_priority"] = buf.priority[: buf.size].numpy().copy()
        for key in ("max", "min", "max_target", "min_target"):
            outputs[f"{p}/{key}"] = np.float64(getattr(agent, key))
        check_step(outputs, inputs, p, k, hp)
        raw = outputs[f"{p}/q_target_raw"]
        lo, hi = (
            float(inputs["min_target"]) if k == 1 else float(outputs[f"step{k - 1}/min_target"]),
            (float(inputs["max_target"]) if k == 1 else float(outputs[f"step{k - 1}/max_target"])),
        )
        summary.append(
            dict(
                step=int(agent.training_steps),
                actor=actor_updated,
                target=bool(log.get("reset_called", False)),
                below=int((raw < lo).sum()),
                above=int((raw > hi).sum()),
                lo=lo,
                hi=hi,
            )
        )
    assert sample_count[0] == calls
    outputs.update(state_dicts(agent, "final"))
    outputs["final/training_steps"] = np.int64(agent.training_steps)
    meta = dict(hp=hp, code_defaults=code_defaults, summary=summary, n_rows=n_rows)
    return inputs, outputs, meta


def audit(out32: dict, out64: dict) -> list[dict]:
    """Largest |float32 - float64| per group of keys (all steps together)."""
    groups: dict[str, list[str]] = {}
    for key, value in out32.items():
        if np.issubdtype(value.dtype, np.floating):
            head, tail = key.split("/", 1)
            if head == "final":
                group = "final parameters"
            elif tail in ("encoder_loss", "critic_loss", "actor_loss"):
                group = "losses"
            elif "priority" in tail:
                group = "priorities, max_priority"
            elif tail in ("max", "min", "max_target", "min_target"):
                group = "value trackers"
            else:
                group = "intermediate tensors"
            groups.setdefault(group, []).append(key)
    rows = []
    for group, keys in groups.items():
        diff = max(float(np.max(np.abs(out32[k].astype(np.float64) - out64[k]))) for k in keys)
        scale = max(float(np.max(np.abs(out64[k]))) for k in keys)
        big = sum(int(np.sum(np.abs(out32[k].astype(np.float64) - out64[k]) > 1e-5)) for k in keys)
        rows.append(dict(group=group, diff=diff, scale=scale, big=big))
    return rows


def check_step(outputs: dict, inputs: dict, p: str, k: int, hp) -> None:
    """The recorded losses and priorities agree with their formulas applied to the recorded tensors."""
    o = outputs
    batch = {key: inputs[f"batch/{key}"][k - 1] for key in ("reward", "not_done")}
    lo = float(inputs["min_target"]) if k == 1 else float(o[f"step{k - 1}/min_target"])
    hi = float(inputs["max_target"]) if k == 1 else float(o[f"step{k - 1}/max_target"])
    enc = np.mean((o[f"{p}/enc_pred_zs"].astype(np.float64) - o[f"{p}/enc_next_zs"]) ** 2)
    assert np.isclose(enc, o[f"{p}/encoder_loss"], rtol=1e-5), (enc, o[f"{p}/encoder_loss"])
    raw = o[f"{p}/q_target_raw"].astype(np.float64)
    q_target = batch["reward"] + batch["not_done"] * hp.discount * np.clip(raw, lo, hi)
    assert np.allclose(q_target, o[f"{p}/q_target"], rtol=1e-5, atol=1e-6)
    td = np.abs(o[f"{p}/critic_q"].astype(np.float64) - o[f"{p}/q_target"])
    assert np.allclose(td, o[f"{p}/td_loss"], rtol=1e-5, atol=1e-6)
    assert np.isclose(lap_huber_np(o[f"{p}/td_loss"]), o[f"{p}/critic_loss"], rtol=1e-5)
    prio = np.maximum(o[f"{p}/td_loss"].astype(np.float64).max(1), hp.min_priority) ** hp.alpha
    assert np.allclose(prio, o[f"{p}/priority"], rtol=1e-5)
    if f"{p}/actor_loss" in o:
        assert np.isclose(-o[f"{p}/actor_q"].astype(np.float64).mean(), o[f"{p}/actor_loss"], rtol=1e-5)


KEY_INTRO = (
    "All arrays computed by torch are float32; the values the reference keeps as Python floats (the "
    "value trackers, max_priority, max_action, float hyperparameters) are float64 scalars, integers "
    "int64, activations strings. `B` = batch size 8, `N` = buffer rows, `K` = number of train() calls, "
    "`z` = zs_dim, `A` = action_dim; `stepk` stands for `step1` .. `stepK`. Parameters keep torch's "
    "`state_dict` names and layout: a `Linear` weight is `[out, in]` (y = x @ W.T + b), a bias `[out]`."
)
KEY_TABLES = (
    (
        "inputs.npz (state before the first train() call)",
        (
            (
                "`state_dim`, `action_dim`, `max_action`, `seed`",
                "()",
                "problem sizes; seed of torch (init) and of the numpy Generator (data)",
            ),
            ("`calls`", "()", "K, the number of train() calls recorded"),
            (
                "`training_steps`",
                "()",
                "`agent.training_steps` before the first call (train() increments it first)",
            ),
            ("`max`, `min`", "()", "running value trackers `agent.max` / `agent.min`"),
            (
                "`max_target`, `min_target`",
                "()",
                "clip bounds `agent.max_target` / `agent.min_target` used by the next target",
            ),
            (
                "`hp/<field>`",
                "()",
                "every field of the reference `Hyperparameters` as used (activations as their names)",
            ),
            ("`buffer/size`", "()", "N, rows in the LAP buffer"),
            (
                "`buffer/state`, `buffer/action`, `buffer/next_state`, `buffer/reward`, `buffer/not_done`",
                "[N, .]",
                "the buffer's rows (action already divided by max_action = 1)",
            ),
            ("`buffer/priority`", "[N]", "stored priorities of those rows"),
            ("`buffer/max_priority`", "()", "the buffer's `max_priority`"),
            ("`batch_index`", "[K, B] int64", "buffer rows returned by the k-th `sample()` (no repeats)"),
            ("`batch/state` ... `batch/not_done`", "[K, B, .]", "the same rows, `buffer/<x>[batch_index]`"),
            (
                "`init/<module>.<param>`",
                "",
                "every parameter of encoder, fixed_encoder, fixed_encoder_target, actor, actor_target, "
                "critic, critic_target",
            ),
        ),
    ),
    (
        "outputs.npz (k = 1..K)",
        (
            ("`stepk/training_steps`", "()", "counter after the call"),
            ("`stepk/actor_updated`", "() bool", "training_steps % policy_freq == 0"),
            (
                "`stepk/target_updated`",
                "() bool",
                "training_steps % target_update_rate == 0 (copies, max-priority reset, tracker refresh)",
            ),
            (
                "`stepk/enc_next_zs`",
                "[B, z]",
                "`encoder.zs(next_state)`, no grad (encoder target), before the encoder step",
            ),
            ("`stepk/enc_zs`", "[B, z]", "`encoder.zs(state)` before the encoder step"),
            ("`stepk/enc_pred_zs`", "[B, z]", "`encoder.zsa(enc_zs, action)`"),
            ("`stepk/encoder_loss`", "()", "`mse(enc_pred_zs, enc_next_zs)`, mean over B*z elements"),
            ("`stepk/fixed_target_zs`", "[B, z]", "`fixed_encoder_target.zs(next_state)`"),
            (
                "`stepk/next_action`",
                "[B, A]",
                "`clamp(actor_target(next_state, fixed_target_zs) + 0, -1, 1)`",
            ),
            (
                "`stepk/fixed_target_zsa`",
                "[B, z]",
                "`fixed_encoder_target.zsa(fixed_target_zs, next_action)`",
            ),
            (
                "`stepk/q_target_raw`",
                "[B, 1]",
                "min over the two heads of "
                "`critic_target(next_state, next_action, fixed_target_zsa, fixed_target_zs)`",
            ),
            (
                "`stepk/q_target`",
                "[B, 1]",
                "`reward + not_done * discount * clamp(q_target_raw, min_target, max_target)` "
                "(bounds as before the call)",
            ),
            (
                "`stepk/fixed_zs`, `stepk/fixed_zsa`",
                "[B, z]",
                "`fixed_encoder.zs(state)`, `fixed_encoder.zsa(fixed_zs, action)`",
            ),
            (
                "`stepk/critic_q`",
                "[B, 2]",
                "`critic(state, action, fixed_zsa, fixed_zs)` before the critic step",
            ),
            ("`stepk/td_loss`", "[B, 2]", "`abs(critic_q - q_target)`"),
            ("`stepk/critic_loss`", "()", "`LAP_huber(td_loss)`"),
            (
                "`stepk/priority`",
                "[B]",
                "`clamp(max over heads of td_loss, min=min_priority) ** alpha`, passed to `update_priority`",
            ),
            ("`stepk/max_priority_after_update`", "()", "buffer max_priority right after `update_priority`"),
            (
                "`stepk/max_priority_before_reset`",
                "()",
                "(target steps only) max_priority before `reset_max_priority`",
            ),
            ("`stepk/buffer_max_priority`", "()", "buffer max_priority at the end of the call"),
            ("`stepk/buffer_priority`", "[N]", "all stored priorities at the end of the call"),
            (
                "`stepk/actor_action`",
                "[B, A]",
                "(actor steps) `actor(state, fixed_zs)` with the actor before its step",
            ),
            (
                "`stepk/actor_fixed_zsa`",
                "[B, z]",
                "(actor steps) `fixed_encoder.zsa(fixed_zs, actor_action)`",
            ),
            (
                "`stepk/actor_q`",
                "[B, 2]",
                "(actor steps) `critic(state, actor_action, actor_fixed_zsa, fixed_zs)`, "
                "critic after this call's step",
            ),
            ("`stepk/actor_loss`", "()", "(actor steps) `-mean(actor_q)` over both heads"),
            (
                "`stepk/max`, `stepk/min`, `stepk/max_target`, `stepk/min_target`",
                "()",
                "the agent's trackers at the end of the call",
            ),
            ("`final/training_steps`", "()", "counter after the last call"),
            ("`final/<module>.<param>`", "", "every parameter of the seven modules after the last call"),
        ),
    ),
)


def key_doc() -> str:
    lines = [KEY_INTRO, ""]
    for title, rows in KEY_TABLES:
        lines += [f"### {title}", "", "| key | shape | meaning |", "| --- | --- | --- |"]
        lines += [f"| {key} | {shape} | {meaning} |" for key, shape, meaning in rows]
        lines.append("")
    return "\n".join(lines)


def write_readme(out: Path, metas: dict, info: dict) -> None:
    hp_main = metas["main"]["hp"]
    lines = [
        "# TD7 reference fixture",
        "",
        "Numbers from the authors' own PyTorch implementation of TD7 (Fujimoto et al., NeurIPS 2023, "
        '"For SALE: State-Action Representation Learning for Deep Reinforcement Learning", '
        "arXiv 2306.02451), to test that the project's TD7 update is faithful. Made by "
        "`scripts/td7_reference.py`, which imports the reference from a checkout; it does not contain it.",
        "",
        "    python scripts/td7_reference.py --td7 /path/to/TD7 --td7-commit HASH "
        "--out tests/fixtures/td7_reference",
        "",
        "## Provenance",
        "",
        f"- reference: github.com/sfujim/TD7 at commit `{info['commit']}`",
        f"- git blob hashes: TD7.py `{info['blob_TD7']}`, buffer.py `{info['blob_buffer']}`",
        f"- torch {info['torch']} (CPU, {info['threads']} thread, float32), numpy {info['numpy']}, "
        f"Python {info['python']}",
        f"- torch.optim.Adam defaults as used: {info['adam']}",
        "",
        "## Files",
        "",
        "| files | scenario |",
        "| --- | --- |",
        "| `inputs.npz`, `outputs.npz` | main: all seven networks distinct, non-trivial trackers and "
        "priorities, 5 calls at training steps 248..252 (actor at 248/250/252; target copy at 250) |",
        "| `fresh_inputs.npz`, `fresh_outputs.npz` | fresh: the Agent as its constructor leaves it, "
        "3 calls at training steps 1..3 (actor at 2) |",
        "",
        "All load with `np.load(path, allow_pickle=False)`; keys are listed below.",
        "",
        "## Hyperparameters",
        "",
        "The reference `Hyperparameters` dataclass with its defaults except `batch_size = 8`, "
        "`target_policy_noise = 0.0` (so no random noise enters the target action: the code still calls "
        "`torch.randn_like` but multiplies it by 0, and the clip to +-noise_clip leaves 0), and the network "
        "widths, reduced from 256 so that each file stays under 2 MB (all distinct, so that a mixed-up "
        "width fails loudly). `offline = False`. state_dim 5, action_dim 2, max_action 1.0.",
        "",
        "| field | main | fresh | reference default |",
        "| --- | --- | --- | --- |",
    ]
    defaults = info["defaults"]
    for field in dataclasses.fields(hp_main):
        vals = [getattr(metas[s]["hp"], field.name) for s in ("main", "fresh")] + [defaults[field.name]]
        vals = [v.__name__ if callable(v) else v for v in vals]
        lines.append(f"| {field.name} | {vals[0]} | {vals[1]} | {vals[2]} |")
    cd = metas["fresh"]["code_defaults"]
    lines += [
        "",
        "## Networks (as TD7.py builds them; `z` = zs_dim, `A` = action_dim, `S` = state_dim)",
        "",
        "`AvgL1Norm(x) = x / max(mean(|x|, last axis), 1e-8)`.",
        "",
        "- Encoder, activation elu: `zs(s) = AvgL1Norm(zs3(elu(zs2(elu(zs1(s))))))` with zs1 S->enc_hdim, "
        "zs2 enc_hdim->enc_hdim, zs3 enc_hdim->z; `zsa(zs, a) = zsa3(elu(zsa2(elu(zsa1(cat[zs, a])))))` "
        "with zsa1 (z+A)->enc_hdim, zsa2 enc_hdim->enc_hdim, zsa3 enc_hdim->z (no norm, no activation "
        "on the output).",
        "- Actor, activation relu: `h = cat[AvgL1Norm(l0(s)), zs]`; `tanh(l3(relu(l2(relu(l1(h))))))` with "
        "l0 S->actor_hdim, l1 (actor_hdim+z)->actor_hdim, l2 actor_hdim->actor_hdim, l3 actor_hdim->A.",
        "- Critic, activation elu, two heads: `sa = cat[s, a]`, `emb = cat[zsa, zs]`; head 1: "
        "`q3(elu(q2(elu(q1(cat[AvgL1Norm(q01(sa)), emb])))))`, head 2 the same with q02, q4, q5, q6; "
        "q01/q02 (S+A)->critic_hdim, q1/q4 (critic_hdim+2z)->critic_hdim, q2/q5 critic_hdim->critic_hdim, "
        "q3/q6 critic_hdim->1; output `cat[q1, q2]` [B, 2].",
        "",
        "## Initial state",
        "",
        "`torch.manual_seed(0)` then `TD7.Agent(5, 2, 1.0, offline=False, hp=hp)` (it builds actor, critic, "
        "encoder in that order, each with torch's default `nn.Linear` init, and deep-copies the targets, the "
        "fixed encoders and the checkpoint copies). The code's own initial values: "
        f"`training_steps = {cd['training_steps']}`, `max = {cd['max']:g}`, `min = {cd['min']:g}`, "
        f"`max_target = {cd['max_target']}`, `min_target = {cd['min_target']}`, buffer "
        f"`max_priority = {cd['max_priority']}`; every added transition gets priority max_priority. Until "
        "the first target update (step 250) the target is therefore clipped to [0, 0], i.e. "
        "`Q_target = reward`.",
        "",
        "- fresh: exactly that state, all priorities 1.",
        "- main: then `torch.manual_seed(1)` and fresh `Actor`, `Critic`, `Encoder`, `Encoder` modules "
        "loaded into actor_target, critic_target, fixed_encoder, fixed_encoder_target (so all seven "
        "networks differ; `init/` records them all). Stored priorities are set to U[1, 1.2) from the data "
        "Generator and `max_priority = 2.5`. `max_target` / `min_target` are set to the 70% / 30% "
        "quantiles (rounded to 4 decimals) of the first batch's raw target (min over heads of "
        "`critic_target` at `(next_state, clamp(actor_target(next_state, zs'), -1, 1))` with the fixed "
        "target encoder), `max = max_target + 0.5`, `min = min_target - 0.5` (the code keeps "
        "max >= max_target, min <= min_target); `training_steps = 247`. The Adam states are fresh "
        "(their own step count starts at 0, independent of training_steps).",
        "",
        "Values used (also in the npz):",
        "",
    ]
    for s in ("main", "fresh"):
        i = metas[s]["inputs"]
        lines.append(
            f"- {s}: training_steps {int(i['training_steps'])}, max {float(i['max']):.6g}, "
            f"min {float(i['min']):.6g}, max_target {float(i['max_target']):.6g}, "
            f"min_target {float(i['min_target']):.6g}, buffer max_priority "
            f"{float(i['buffer/max_priority']):.6g}, N = {metas[s]['n_rows']} rows"
        )
    lines += [
        "",
        "## Data",
        "",
        "`rng = np.random.default_rng(0)`; N = 8 K + 8 rows; `batch_index = rng.permutation(N)[:8 K]"
        ".reshape(K, 8)` (8 rows are never sampled); then, in this order: state = standard normal [N, 5]; "
        "action = uniform(-1, 1) [N, 2]; next_state = state + 0.1 standard normal [N, 5]; reward = "
        "standard normal [N, 1]; done = uniform [N, 1] < 0.25, then forced True at each batch's first row "
        "and False at its second; not_done = 1 - done (all cast to float32). The rows are added with "
        "`replay_buffer.add` (action times max_action, which add divides back). Main only: then the "
        "priorities U[1, 1.2) from the same Generator.",
        "",
        "## Instrumentation",
        "",
        "- `replay_buffer.sample` replaced on the instance: the k-th call sets `replay_buffer.ind = "
        "batch_index[k]` and returns those rows as float32 tensors (state, action, next_state, reward, "
        "not_done), as the original does after its prioritised draw.",
        "- `replay_buffer.update_priority` and `replay_buffer.reset_max_priority` wrapped on the instance "
        "(the originals are called) to record the priorities passed and max_priority around them.",
        "- Losses and intermediates: a `sys.settrace` tracer attached only to frames of `Agent.train` "
        "copies the frame's locals at every line, keeping each distinct value of a name, so the rebound "
        "locals `Q`, `fixed_zsa` (critic step, then actor step) and `Q_target` (raw min, then the full "
        "target) are all read. The loss tensors are those the code backpropagates (before the optimiser "
        "steps). No computation of the reference is replaced.",
        "- The script checks each step's losses, target and priorities against their formulas applied to "
        "the recorded tensors (rtol 1e-5).",
        "",
        "## Order of operations in one `train()` call (reference code)",
        "",
        "1. `training_steps += 1`; sample a batch.",
        "2. Encoder: `next_zs = encoder.zs(next_state)` (no grad); `zs = encoder.zs(state)`; "
        "`pred_zs = encoder.zsa(zs, action)`; `encoder_loss = mse(pred_zs, next_zs)`; Adam step on the "
        "encoder.",
        "3. Critic target (no grad): `zs' = fixed_encoder_target.zs(next_state)`; `a' = clamp(actor_target("
        "next_state, zs') + noise, -1, 1)`; `zsa' = fixed_encoder_target.zsa(zs', a')`; `Q_target = "
        "reward + not_done * discount * clamp(min(critic_target(next_state, a', zsa', zs')), min_target, "
        "max_target)`; `max = max(max, Q_target.max())`, `min = min(min, Q_target.min())`; `fixed_zs = "
        "fixed_encoder.zs(state)`, `fixed_zsa = fixed_encoder.zsa(fixed_zs, action)`.",
        "4. Critic: `Q = critic(state, action, fixed_zsa, fixed_zs)`; `td = |Q - Q_target|` [B, 2]; "
        "`critic_loss = LAP_huber(td)`; Adam step on the critic.",
        "5. LAP: `priority = clamp(max(td, dim 1), min=min_priority) ** alpha` (td from before the critic "
        "step); `update_priority`: stored priorities of the batch rows replaced, `max_priority = "
        "max(max_priority, priority.max())`.",
        "6. Actor, if `training_steps % policy_freq == 0`: `a = actor(state, fixed_zs)`; `Q = critic("
        "state, a, fixed_encoder.zsa(fixed_zs, a), fixed_zs)` with the just-updated critic; `actor_loss = "
        "-Q.mean()` (both heads); Adam step on the actor only.",
        "7. If `training_steps % target_update_rate == 0`: actor_target <- actor, critic_target <- critic, "
        "fixed_encoder_target <- fixed_encoder, then fixed_encoder <- encoder (in that order); "
        "`max_priority = max(stored priorities)`; `max_target = max`, `min_target = min`.",
        "",
        "## Clip activity (raw targets outside [min_target, max_target] as used at each step)",
        "",
        "| scenario | step | actor | target copy | bounds | below | above |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in ("main", "fresh"):
        for row in metas[s]["summary"]:
            lines.append(
                f"| {s} | {row['step']} | {row['actor']} | {row['target']} | "
                f"[{row['lo']:.6g}, {row['hi']:.6g}] | {row['below']} | {row['above']} |"
            )
    lines += [
        "",
        "## Rounding sensitivity (float32 numbers against the same reference run in float64)",
        "",
        "Each scenario was run a second time with `torch.set_default_dtype(torch.float64)` from the same "
        "initial parameters, rows, priorities and trackers (cast to float64). The table gives, per group "
        "of output keys, the largest |float32 - float64| over all their elements, the largest |value| "
        "and the number of elements differing by more than 1e-5: a guide to the tolerances a float32 "
        "reimplementation can be held to (with float32 matmuls at full precision: on a GPU JAX's default "
        "float32 matmul precision may use TF32, whose errors are about 1e-3).",
        "",
        "| scenario | keys | max abs diff | max abs value | elements > 1e-5 |",
        "| --- | --- | --- | --- | --- |",
    ]
    for s in ("main", "fresh"):
        for row in metas[s]["audit"]:
            lines.append(f"| {s} | {row['group']} | {row['diff']:.2e} | {row['scale']:.3g} | {row['big']} |")
    lines += [
        "",
        key_doc(),
        "",
        "In the fresh files the same keys appear (3 steps; no target copy, so no "
        "`max_priority_before_reset`).",
        "",
    ]
    (out / "README.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--td7", required=True, type=Path, help="folder holding the reference TD7.py, buffer.py"
    )
    parser.add_argument("--td7-commit", default=None, help="commit the folder was taken from")
    parser.add_argument("--out", default=Path("tests/fixtures/td7_reference"), type=Path)
    parser.add_argument("--seed", default=0, type=int)
    args = parser.parse_args(argv)

    td7_dir = args.td7.resolve()
    commit = args.td7_commit
    if commit is None:
        try:
            commit = subprocess.run(
                ["git", "-C", str(td7_dir), "rev-parse", "HEAD"], check=True, capture_output=True, text=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown"
    sys.path.insert(0, str(td7_dir))
    import torch

    # the reference's update_priority calls float() on a tensor that requires grad; harmless here
    warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad=True to a scalar")

    TD7 = importlib.import_module("TD7")
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)

    args.out.mkdir(parents=True, exist_ok=True)
    metas = {}
    for name, cfg in SCENARIOS.items():
        inputs, outputs, meta = run_scenario(TD7, torch, name, cfg, args.seed)
        meta["inputs"] = inputs
        metas[name] = meta
        torch.set_default_dtype(torch.float64)
        _, outputs64, _ = run_scenario(TD7, torch, name, cfg, args.seed, like=inputs)
        torch.set_default_dtype(torch.float32)
        meta["audit"] = audit(outputs, outputs64)
        for kind, arrays in (("inputs", inputs), ("outputs", outputs)):
            path = args.out / f"{cfg['prefix']}{kind}.npz"
            np.savez_compressed(path, **arrays)
            with np.load(path, allow_pickle=False) as check:
                assert set(check.files) == set(arrays)
            print(f"{path}: {len(arrays)} arrays, {path.stat().st_size / 1e6:.2f} MB")

    adam = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=3e-4).defaults
    info = dict(
        commit=commit,
        blob_TD7=git_blob_hash(td7_dir / "TD7.py"),
        blob_buffer=git_blob_hash(td7_dir / "buffer.py"),
        torch=torch.__version__,
        numpy=np.__version__,
        python=platform.python_version(),
        threads=torch.get_num_threads(),
        adam=", ".join(f"{k}={v}" for k, v in adam.items() if k != "lr") + " (lr from hp)",
        defaults={f.name: f.default for f in dataclasses.fields(TD7.Hyperparameters)},
    )
    write_readme(args.out, metas, info)
    print(f"{args.out / 'README.md'} written; reference commit {commit}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""One whole td7 update matched against the authors' code (sfujim/TD7): the same weights and batches,
the numbers in tests/fixtures/td7_reference (made by scripts/td7_reference.py; its README says how).

Two scenarios: "main" runs five updates from training step 247 (the actor steps at 248, 250, 252 and the
hard copies at 250, with every network, the value clip and LAP's priorities all different from their
initial values), "fresh" runs three updates from the agent as its constructor leaves it. Checked after each
update: the encoder, critic and actor losses, the target's range trackers, the batch's new priorities
and the buffer's priorities and max priority (through td3's own PrioritizedReplay); after the last, every
parameter of the seven networks. Tolerance: float32 (the reference rerun in float64 moves by < 2e-6).
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from td3.agent.config import preset
from td3.agent.lap import PrioritizedReplay
from td3.agent.td7 import TD7
from td3.agent.update import Batch

FIXTURE = Path(__file__).parent / "fixtures" / "td7_reference"
ATOL = 1e-5


def _encoder(arrays, prefix: str) -> dict:
    names = ("zs1", "zs2", "zs3", "zsa1", "zsa2", "zsa3")
    return {"params": {n: _linear(arrays, f"{prefix}.{n}") for n in names}}


def _linear(arrays, name: str) -> dict:
    # torch.nn.Linear keeps weight [out, in] (y = x W^T + b); td3's Linear keeps kernel [in, out].
    return {"kernel": jnp.asarray(arrays[f"{name}.weight"].T), "bias": jnp.asarray(arrays[f"{name}.bias"])}


def _actor(arrays, prefix: str) -> dict:
    return {"params": {f"Linear_{i}": _linear(arrays, f"{prefix}.l{i}") for i in range(4)}}


def _critic(arrays, prefix: str) -> dict:
    heads = (("q01", "q1", "q2", "q3"), ("q02", "q4", "q5", "q6"))
    layers = {}
    for i in range(4):
        both = [_linear(arrays, f"{prefix}.{heads[h][i]}") for h in range(2)]
        layers[f"Linear_{i}"] = jax.tree.map(lambda a, b: jnp.stack([a, b]), both[0], both[1])
    return {"params": {"VmapTD7Critic_0": layers}}


def _net(kind: str, arrays, prefix: str) -> dict:
    return {"encoder": _encoder, "actor": _actor, "critic": _critic}[kind](arrays, prefix)


def _setup(name: str):
    inputs = np.load(FIXTURE / f"{name}inputs.npz", allow_pickle=False)
    outputs = np.load(FIXTURE / f"{name}outputs.npz", allow_pickle=False)
    hp = {k[3:]: inputs[k] for k in inputs.files if k.startswith("hp/")}
    actor_w, critic_w = int(hp["actor_hdim"]), int(hp["critic_hdim"])
    config = preset(
        "td7",
        batch_size=int(hp["batch_size"]),
        policy_noise=float(hp["target_policy_noise"]),
        zs_dim=int(hp["zs_dim"]),
        encoder_hidden=int(hp["enc_hdim"]),
        actor_hidden_sizes=(actor_w, actor_w),
        critic_hidden_sizes=(critic_w, critic_w),
    )
    agent = TD7(config, int(inputs["state_dim"]), int(inputs["action_dim"]))
    init = {k[5:]: inputs[k] for k in inputs.files if k.startswith("init/")}
    p = {
        "actor": _net("actor", init, "actor"),
        "actor_target": _net("actor", init, "actor_target"),
        "critic": _net("critic", init, "critic"),
        "critic_target": _net("critic", init, "critic_target"),
        "encoder": _net("encoder", init, "encoder"),
        "fixed_encoder": _net("encoder", init, "fixed_encoder"),
        "fixed_encoder_target": _net("encoder", init, "fixed_encoder_target"),
    }
    template = agent.init(jax.random.PRNGKey(0))
    for key, value in p.items():  # the shapes td3 builds are the reference's
        assert jax.tree.map(jnp.shape, value) == jax.tree.map(jnp.shape, getattr(template, key)), key
    state = template.replace(
        **p,
        actor_opt=optax.adam(config.actor_lr).init(p["actor"]),  # fresh Adam states, as in the fixture
        critic_opt=optax.adam(config.critic_lr).init(p["critic"]),
        encoder_opt=optax.adam(config.encoder_lr).init(p["encoder"]),
        step=jnp.asarray(int(inputs["training_steps"]), jnp.int32),
        value_max=jnp.float32(inputs["max"]),
        value_min=jnp.float32(inputs["min"]),
        target_max=jnp.float32(inputs["max_target"]),
        target_min=jnp.float32(inputs["min_target"]),
    )
    n = int(inputs["buffer/size"])
    buffer = PrioritizedReplay(n, 1, 1)
    buffer.size = n
    buffer.tree.set(np.arange(n), inputs["buffer/priority"])
    buffer.max_priority = float(inputs["buffer/max_priority"])
    return agent, state, buffer, inputs, outputs


@pytest.mark.parametrize("name", ["", "fresh_"], ids=["main", "fresh"])
def test_td7_updates_match_the_authors_code(name: str) -> None:
    agent, state, buffer, inputs, outputs = _setup(name)
    update = jax.jit(agent.update)
    for k in range(int(inputs["calls"])):
        out = {key.split("/", 1)[1]: outputs[key] for key in outputs.files if key.startswith(f"step{k + 1}/")}
        b = {f: inputs[f"batch/{f}"][k] for f in ("state", "action", "next_state", "reward", "not_done")}
        batch = Batch(
            jnp.asarray(b["state"]),
            jnp.asarray(b["action"]),
            jnp.asarray(b["reward"][:, 0]),
            jnp.asarray(b["next_state"]),
            jnp.asarray(1.0 - b["not_done"][:, 0]),
        )
        state, metrics, prio = update(state, batch)
        assert int(state.step) == int(out["training_steps"])
        np.testing.assert_allclose(metrics["encoder_loss"], out["encoder_loss"], atol=ATOL, rtol=1e-5)
        np.testing.assert_allclose(metrics["critic_loss"], out["critic_loss"], atol=ATOL, rtol=1e-5)
        np.testing.assert_allclose(metrics["q_mean"], out["critic_q"].mean(), atol=ATOL, rtol=1e-5)
        if bool(out["actor_updated"]):
            np.testing.assert_allclose(metrics["actor_loss"], out["actor_loss"], atol=ATOL, rtol=1e-5)
        else:
            assert np.isnan(metrics["actor_loss"])
        np.testing.assert_allclose(prio, out["priority"], atol=ATOL, rtol=1e-5)
        for mine, theirs in (("value_max", "max"), ("value_min", "min"), ("target_max", "max_target")):
            np.testing.assert_allclose(getattr(state, mine), out[theirs], atol=ATOL, rtol=1e-5)
        np.testing.assert_allclose(state.target_min, out["min_target"], atol=ATOL, rtol=1e-5)
        # The host side of LAP: stored priorities, and the max priority kept and reset as the code does.
        buffer.update_priority(inputs["batch_index"][k], np.asarray(prio))
        if int(state.step) % agent.config.target_update_rate == 0:
            buffer.reset_max_priority()
        np.testing.assert_allclose(buffer.tree.values(buffer.size), out["buffer_priority"], atol=ATOL)
        np.testing.assert_allclose(buffer.max_priority, out["buffer_max_priority"], atol=ATOL)
    final = {key[6:]: outputs[key] for key in outputs.files if key.startswith("final/") and "." in key}
    for attr, kind in (
        ("actor", "actor"),
        ("actor_target", "actor"),
        ("critic", "critic"),
        ("critic_target", "critic"),
        ("encoder", "encoder"),
        ("fixed_encoder", "encoder"),
        ("fixed_encoder_target", "encoder"),
    ):
        theirs = _net(kind, final, attr)
        for a, b in zip(jax.tree.leaves(getattr(state, attr)), jax.tree.leaves(theirs), strict=True):
            np.testing.assert_allclose(a, b, atol=ATOL, rtol=1e-4, err_msg=attr)

"""The bfloat16 matmul switch: inputs rounded to 8 mantissa bits, sums in float32, both directions."""

import json
import platform
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from td3.agent.config import TD3Config
from td3.agent.networks import auto_matmul_dtype, cpu_has_bf16_matmul, matmul
from td3.agent.update import TD3, Batch

EPS = 2.0**-10  # below bfloat16's spacing at 1 (2^-7): 1 + EPS rounds to 1, exact in float32


def test_forward_rounds_inputs_and_sums_in_float32() -> None:
    x = jnp.array([[256.0, 1.0], [1.0 + EPS, 0.0]])
    kernel = jnp.ones((2, 2))
    np.testing.assert_array_equal(matmul(x, kernel, "float32"), [[257, 257], [1 + EPS, 1 + EPS]])
    # 256 + 1 = 257 is not a bfloat16 (spacing 2 there): the sum was kept in float32.
    np.testing.assert_array_equal(matmul(x, kernel, "bfloat16"), [[257, 257], [1, 1]])


def test_backward_rounds_the_cotangent_too() -> None:
    x, kernel = jnp.array([[1.0, 0.0]]), jnp.eye(2)
    g = jnp.array([[1.0 + EPS, 0.0]])
    for dtype, want in (("float32", 1 + EPS), ("bfloat16", 1.0)):
        _, vjp = jax.vjp(lambda a, b, d=dtype: matmul(a, b, d), x, kernel)
        dx, dkernel = vjp(g)
        np.testing.assert_array_equal(dx, [[want, 0]])  # g @ kernel.T
        np.testing.assert_array_equal(dkernel, [[want, 0], [0, 0]])  # x.T @ g
        assert dx.dtype == dkernel.dtype == jnp.float32


def test_scalar_output_layer_stays_float32() -> None:
    x, kernel = jnp.array([[1.0 + EPS]]), jnp.ones((1, 1))
    np.testing.assert_array_equal(matmul(x, kernel, "bfloat16"), [[1 + EPS]])


def _batch(seed: int) -> Batch:
    rng = np.random.default_rng(seed)
    f = np.float32
    return Batch(
        obs=rng.standard_normal((64, 5)).astype(f),
        action=rng.uniform(-1, 1, (64, 2)).astype(f),
        reward=rng.standard_normal(64).astype(f),
        next_obs=rng.standard_normal((64, 5)).astype(f),
        terminated=(rng.random(64) < 0.1).astype(f),
    )


def _run(dtype: str, n: int = 10):
    agent = TD3(TD3Config(hidden_sizes=(64, 64), matmul_dtype=dtype, policy_delay=2), obs_dim=5, act_dim=2)
    state = agent.init(jax.random.PRNGKey(0))
    update = jax.jit(agent.update)
    losses = []
    for i in range(n):
        state, metrics = update(state, _batch(i))
        losses.append(float(metrics["critic_loss"]))
    return state, np.array(losses)


def test_bfloat16_update_tracks_float32_and_repeats_bit_for_bit() -> None:
    full, full_losses = _run("float32")
    low, low_losses = _run("bfloat16")
    again, _ = _run("bfloat16")
    for a, b in zip(jax.tree.leaves(low), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    # bfloat16 keeps ~3 significant digits: after 10 updates the losses agree to ~1 %, the weights differ.
    np.testing.assert_allclose(low_losses, full_losses, rtol=2e-2)
    kernel = ("params", "MLP_0", "Linear_0", "kernel")
    a, b = full.actor, low.actor
    for name in kernel:
        a, b = a[name], b[name]
    assert not np.array_equal(a, b)
    np.testing.assert_allclose(b, a, atol=2e-3)


@pytest.mark.skipif(
    jax.default_backend() != "cpu" or platform.machine().lower() not in ("x86_64", "amd64"),
    reason="reads the HLO that XLA compiles for an x86-64 CPU",
)
def test_every_bfloat16_matmul_of_the_update_multiplies_bfloat16() -> None:
    # XLA silently multiplies a bfloat16 dot in float32 when its operands are not laid out as its
    # fast kernels want (e.g. a transposed view): the rounding still happens, only the speed is lost.
    # The compiled dots take bfloat16 operands on x86-64 CPUs with bfloat16 matmul instructions
    # (AVX-512 BF16, AMX) and without them (AVX2), so the check runs on both.
    agent = TD3(TD3Config(hidden_sizes=(256, 256), matmul_dtype="bfloat16"), obs_dim=17, act_dim=6)
    state = agent.init(jax.random.PRNGKey(0))
    zeros = np.zeros((256, 17), np.float32)
    batch = Batch(zeros, np.zeros((256, 6), np.float32), zeros[:, 0], zeros, zeros[:, 0])
    hlo = jax.jit(agent.update).lower(state, batch).compile().as_text()
    types = dict(re.findall(r"%([\w.-]+) = (\w+\[[\d,]*\])", hlo))
    dots = re.findall(r"= (\w+\[[\d,]*\])\S* dot\(%([\w.-]+), %([\w.-]+)\)", hlo)
    wide = []
    for out, lhs, rhs in dots:
        shapes = [out, types[lhs], types[rhs]]
        dims = [s[s.index("[") + 1 : -1].split(",") for s in shapes]
        if not any("1" in d or len(d) < 2 for d in dims):  # scalar output layers stay float32 by design
            wide.append(shapes)
    assert len(wide) >= 10  # forward, dx and dkernel of the hidden layers of all four networks
    assert [s for s in wide if not (s[1].startswith("bf16") and s[2].startswith("bf16"))] == []


CPUINFO = "processor\t: 0\nmodel name\t: X\nflags\t\t: fpu sse2 avx2 {}\n\nprocessor\t: 1\n"


@pytest.mark.parametrize(
    ("extra", "want"),
    [("avx512f avx512_bf16", True), ("amx_tile amx_bf16", True), ("avx512f amx_tile", False)],
)
def test_bf16_matrix_instructions_are_read_from_the_cpu_flags(extra: str, want: bool) -> None:
    assert cpu_has_bf16_matmul(CPUINFO.format(extra)) is want
    assert cpu_has_bf16_matmul("no flags line here") is False  # an unknown CPU gets float32


def test_auto_is_resolved_before_the_run_and_recorded(tmp_path: Path) -> None:
    from tiny_pendulum import tiny

    import td3

    here = "bfloat16" if cpu_has_bf16_matmul() else "float32"  # a CPU backend: the flags decide
    assert auto_matmul_dtype() == here and TD3Config(matmul_dtype="auto").resolved().matmul_dtype == here
    td3.train("Pendulum-v1", tiny(matmul_dtype="auto"), steps=300, out=tmp_path / "run", progress=False)
    config = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert config["matmul_dtype"] == here  # what was used, so a resume elsewhere keeps the arithmetic
    x, kernel = jnp.array([[256.0, 1.0]]), jnp.ones((2, 2))
    np.testing.assert_array_equal(matmul(x, kernel, "auto"), matmul(x, kernel, here))

"""td3 export: ONNX and npz policies equal td3.load's to float32 rounding, carry the run's metadata, play
the same episode as td3 eval, and refuse bad input with one line, writing nothing."""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from toy_envs import RecordingEnv
from typer.testing import CliRunner

import td3
from td3.cli import app
from td3.use.evaluate import EVAL_BATCH, evaluate_run
from td3.use.export import NumpyPolicy, actor_layers, numpy_policy, read_metadata

needs_ort = pytest.mark.needs_module("onnxruntime", 'the extra: pip install -e ".[export]"')
needs_onnx = pytest.mark.needs_module("onnx", 'the extra: pip install -e ".[export]"')

U = 2.0**-24  # float32 unit roundoff
# Largest error of one float32 tanh, in units of 2^-24, measured on 2M points in [-12, 12] against
# float64: JAX (XLA CPU) 4.4, onnxruntime 5.5, numpy 1.0. Both libraries approximate tanh.
TANH_ERR = 8 * U

ASYM_ID = "td3export/Asym-v0"  # RecordingEnv: asymmetric bounds [-1, 3] x [0, 0.5], linear dynamics
gym.register(ASYM_ID, entry_point=RecordingEnv, max_episode_steps=20)

FAST = dict(start_steps=100, batch_size=32, eval_every=10_000, eval_episodes=1)


@pytest.fixture(scope="module")
def ant_run(tmp_path_factory) -> Path:
    """A real Ant-v5 run with the committed network size (105 -> 256 -> 256 -> 8), 300 steps (~10 s)."""
    out = tmp_path_factory.mktemp("export") / "ant"
    td3.train("Ant-v5", td3.TD3Config(hidden_sizes=(256, 256), **FAST), steps=300, out=out, progress=False)
    return out


@pytest.fixture(scope="module")
def asym_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "asym"
    td3.train(ASYM_ID, td3.TD3Config(hidden_sizes=(32, 32), **FAST), steps=300, out=out, progress=False)
    return out


@pytest.fixture(scope="module")
def bf16_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "bf16"
    config = td3.TD3Config(hidden_sizes=(64, 64), matmul_dtype="bfloat16", **FAST)
    td3.train(ASYM_ID, config, steps=300, out=out, progress=False)
    return out


def observations(obs_dim: int, n: int = 1000, seed: int = 0) -> np.ndarray:
    """Random observations at three scales (N(0, 1), N(0, 10), and a few at N(0, 100)): saturated and not."""
    rng = np.random.default_rng(seed)
    scales = np.where(np.arange(n) % 10 == 0, 100.0, np.where(np.arange(n) % 2 == 0, 10.0, 1.0))
    return (rng.standard_normal((n, obs_dim)) * scales[:, None]).astype(np.float32)


def rounding_bound(run_dir: Path, obs: np.ndarray, input_rounding: float = 0.0) -> np.ndarray:
    """Per element, the largest |difference| between two correct float32 evaluations of the policy.

    A layer's x @ W + b sums n + 1 float32 terms; in any order, |fl(sum) - sum| <= gamma_{n+1} * sum |terms|
    with gamma_k = k u / (1 - k u) (Higham, Accuracy and Stability of Numerical Algorithms, 2002, eq. 3.5),
    so two summation orders (XLA's and MLAS's kernels) differ by at most twice that; an error in the layer's
    input passes on at most |W| times, and ReLU and tanh are 1-Lipschitz. tanh itself: TANH_ERR for each
    side. The map to the bounds: a few roundings of numbers no larger than |low| + |high| on each side.
    This is a worst case, so it holds on any CPU and summation order; the measured error is far below it,
    while a real difference (a bfloat16 matmul, a wrong layer) is far above it. ``input_rounding``: the
    relative rounding of every matmul input on one side (bfloat16: 2^-9), adding (2 r + r^2) sum |terms|.
    """
    layers, meta = actor_layers(run_dir)
    low, high = np.asarray(meta["action_low"]), np.asarray(meta["action_high"])
    x, err = obs.astype(np.float64), np.zeros_like(obs, np.float64)
    for i, (kernel, bias) in enumerate(layers):
        k = kernel.shape[0] + 1
        gamma = k * U / (1 - k * U)
        w = np.abs(kernel.astype(np.float64))
        r = input_rounding
        err = (2 * gamma + 2 * r + r * r) * ((np.abs(x) + err) @ w + np.abs(bias)) + err @ w
        z = x @ kernel.astype(np.float64) + bias
        x = np.maximum(z, 0.0) if i < len(layers) - 1 else np.tanh(z)
    err = np.minimum(err + 2 * TANH_ERR, 2.0)  # both outputs lie in [-1, 1]
    return err * (high - low) / 2 + 8 * U * (np.abs(low) + np.abs(high))


def ort_session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def assert_close(got: np.ndarray, want: np.ndarray, bound: np.ndarray) -> None:
    diff = np.abs(got.astype(np.float64) - want)
    worst = np.unravel_index(np.argmax(diff / bound), diff.shape)
    assert np.all(diff <= bound), (
        f"max |diff| {diff.max():.2e}; at {worst}: {diff[worst]:.2e} > {bound[worst]:.2e}"
    )


@needs_ort
@pytest.mark.parametrize("run", ["ant_run", "asym_run"])
def test_onnx_and_npz_equal_the_jax_policy(run: str, request, tmp_path) -> None:
    run_dir = request.getfixturevalue(run)
    policy = td3.load(run_dir).policy
    obs = observations(policy.agent.obs_dim)
    want = policy(obs)
    bound = rounding_bound(run_dir, obs)

    onnx_path = td3.export(run_dir, tmp_path / "policy.onnx").path
    got = ort_session(onnx_path).run(None, {"obs": obs})[0]
    assert got.dtype == np.float32 and got.shape == want.shape
    assert_close(got, want, bound)
    assert np.all(got >= policy.low) and np.all(got <= policy.high)

    npz_path = td3.export(run_dir, tmp_path / "policy.npz").path
    host = numpy_policy(npz_path)
    assert_close(host(obs), want, bound)
    assert host(obs[0]).shape == (policy.agent.act_dim,)  # one observation in, one action out
    assert_close(host.normalized(obs), policy.normalized(obs), bound / ((policy.high - policy.low) / 2))


@needs_ort
def test_the_onnx_batch_dimension_is_dynamic(asym_run, tmp_path) -> None:
    import onnx

    path = td3.export(asym_run, tmp_path / "p.onnx").path
    model = onnx.load(str(path))
    assert model.opset_import[0].version == 17
    (inp,), (out,) = model.graph.input, model.graph.output
    assert inp.type.tensor_type.shape.dim[0].dim_param == "batch"
    assert out.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    session, obs = ort_session(path), observations(2, 7)
    batch = session.run(None, {"obs": obs})[0]
    single = np.concatenate([session.run(None, {"obs": o[None]})[0] for o in obs])
    np.testing.assert_allclose(single, batch, rtol=0, atol=1e-6)


@needs_onnx
@pytest.mark.parametrize("fmt", ["onnx", "npz"])
def test_the_metadata_describes_the_run(ant_run, tmp_path, fmt: str) -> None:
    exported = td3.export(ant_run, tmp_path / f"p.{fmt}")
    meta = read_metadata(exported.path)
    assert meta == exported.metadata
    record = json.loads((ant_run / "config.json").read_text())
    digest = hashlib.sha256(json.dumps(record["config"], sort_keys=True, separators=(",", ":")).encode())
    env = gym.make("Ant-v5")
    assert meta["env_id"] == "Ant-v5" and meta["obs_dim"] == 105 and meta["act_dim"] == 8
    assert meta["action_low"] == env.action_space.low.tolist()
    assert meta["action_high"] == env.action_space.high.tolist()
    assert meta["hidden_sizes"] == [256, 256] and meta["step"] == 300 == td3.load(ant_run).step
    assert meta["td3_version"] == td3.__version__ and meta["config_sha256"] == digest.hexdigest()
    assert meta["trained_matmul_dtype"] == meta["compute_dtype"] == "float32" and exported.notes == []
    if fmt == "onnx":
        import onnx

        props = {p.key: p.value for p in onnx.load(str(exported.path)).metadata_props}
        assert props["env_id"] == "Ant-v5" and props["obs_dim"] == "105"  # plain strings for C++ readers
        assert json.loads(props["action_low"]) == meta["action_low"]


def episode(env_id: str, act, seed: int) -> tuple[float, np.ndarray, np.ndarray]:
    """One episode with plain Gymnasium (no td3 wrappers): return, actions, observations."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    total, actions, seen, done = 0.0, [], [], False
    while not done:
        seen.append(np.asarray(obs, np.float32))
        actions.append(act(seen[-1][None])[0])
        obs, reward, terminated, truncated, _ = env.step(actions[-1])
        total, done = total + float(reward), terminated or truncated
    return total, np.asarray(actions), np.asarray(seen)


@needs_ort
def test_an_onnx_episode_matches_td3_eval(asym_run, tmp_path) -> None:
    """Asymmetric bounds (the map to the bounds is in the graph; td3 eval applies RescaleAction instead) and
    linear dynamics: a 1e-7 action difference changes the return by about that much, so the returns must
    agree to 1e-5 relative, on 5 seeds."""
    session = ort_session(td3.export(asym_run, tmp_path / "p.onnx").path)
    (returns, _, _), _ = evaluate_run(asym_run, episodes=5, seed=1000)
    for i, want in enumerate(returns):
        got, _, _ = episode(ASYM_ID, lambda o: session.run(None, {"obs": o})[0], 1000 + i)
        assert got == pytest.approx(want, rel=1e-5, abs=1e-6)


@needs_ort
def test_ant_export_matches_td3_eval(ant_run, tmp_path) -> None:
    """The issue's "done when" on the committed network size. MuJoCo's ant is chaotic: actions that differ
    by 1e-7 (a different summation order) make two 1000-step trajectories drift apart (measured: rewards
    differ by > 1e-6 after 7-33 steps; returns by 1e-14 to 6e-4 relative over ten seeds). So this asserts
    (1) at every state of td3 eval's own episode, the ONNX action equals the JAX action to float32
    rounding, and (2) a free-running ONNX episode's return is td3 eval's to 1e-2 relative."""
    session = ort_session(td3.export(ant_run, tmp_path / "p.onnx").path)
    policy = td3.load(ant_run).policy
    ((want,), (length,), _), _ = evaluate_run(ant_run, episodes=1, seed=1003)

    # td3 eval's episode, replayed: Ant's bounds are [-1, 1], so td3 eval steps the env with the tanh output,
    # computed in a batch of EVAL_BATCH rows (the rest padding).
    def as_td3_eval(obs: np.ndarray) -> np.ndarray:
        return policy.normalized(np.concatenate([obs, np.zeros((EVAL_BATCH - 1, obs.shape[1]), np.float32)]))[
            :1
        ]

    replay, actions, seen = episode("Ant-v5", as_td3_eval, 1003)
    assert replay == want and len(seen) == length
    onnx_actions = session.run(None, {"obs": seen})[0]
    assert_close(onnx_actions, actions, rounding_bound(ant_run, seen))
    got, _, _ = episode("Ant-v5", lambda o: session.run(None, {"obs": o})[0], 1003)
    assert got == pytest.approx(want, rel=1e-2)


@needs_ort
def test_a_bfloat16_run_exports_its_float32_weights(bf16_run, tmp_path) -> None:
    exported = td3.export(bf16_run, tmp_path / "p.onnx")
    assert exported.metadata["trained_matmul_dtype"] == "bfloat16"
    assert exported.metadata["compute_dtype"] == "float32"
    assert any("bfloat16" in note and "float32" in note for note in exported.notes)
    policy = td3.load(bf16_run).policy
    obs = observations(2)
    got = ort_session(exported.path).run(None, {"obs": obs})[0]
    # the float32 forward pass of the same weights...
    import jax

    from td3.agent.networks import act_on_host

    f32 = act_on_host(jax.device_get(policy.actor), obs) * (policy.high - policy.low) / 2
    f32 += (policy.high + policy.low) / 2
    bound = rounding_bound(bf16_run, obs)
    assert_close(got, f32, bound)
    # ...which is not the bfloat16 policy: that one rounds every matmul input to 8 mantissa bits, so the
    # two differ by up to bfloat16 rounding, far more than float32 rounding.
    bf16 = policy(obs)
    assert_close(got, bf16, rounding_bound(bf16_run, obs, input_rounding=2.0**-9))
    ratio = np.abs(got - bf16) / bound
    print(
        f"bf16 vs float32 export: max {np.abs(got - bf16).max():.1e}, median/max over float32 bound "
        f"{np.median(ratio):.1f}/{ratio.max():.0f}"
    )
    assert ratio.max() > 10


@needs_ort
def test_cli_export_writes_and_reports(bf16_run, tmp_path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["export", str(bf16_run), "--out", str(tmp_path / "a.onnx")])
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "step 300" in result.output and "float32 weights" in result.output
    assert (tmp_path / "a.onnx").stat().st_size > 1000
    assert f"wrote {tmp_path / 'README.md'} (a Hugging Face model card)" in result.output
    # a second export into the same folder keeps the first one's model card (tests/test_card.py)
    args = ["export", str(bf16_run), "--format", "npz", "--out", str(tmp_path / "b"), "--no-card"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert isinstance(numpy_policy(tmp_path / "b"), NumpyPolicy)


def invoke_export(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["export", *args])
    return result.exit_code, result.output


def assert_refused(args: list[str], message: str, folder: Path, before: set[str]) -> None:
    code, output = invoke_export(*args)
    assert code == 2, output
    assert output.startswith("td3: error: ") and output.count("\n") == 1 and message in output, output
    assert {p.name for p in folder.iterdir()} == before  # nothing written, no temp file left


def test_bad_input_is_refused_in_one_line(asym_run, tmp_path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    # a run directory without a checkpoint
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(asym_run / "config.json", empty / "config.json")
    assert_refused([str(empty), "--out", str(out / "p.npz")], "no checkpoint in", out, set())
    # not a run directory at all
    assert_refused([str(tmp_path / "nowhere"), "--out", str(out / "p.npz")], "does not exist", out, set())
    # a corrupt (truncated) checkpoint
    broken = tmp_path / "broken"
    shutil.copytree(asym_run, broken)
    (state,) = (broken / "checkpoints").glob("step_*/state.npz")
    state.write_bytes(state.read_bytes()[:500])
    assert_refused([str(broken), "--out", str(out / "p.npz")], "is corrupt or truncated", out, set())
    # a checkpoint whose actor holds a NaN (a diverged run)
    nan = tmp_path / "nan"
    shutil.copytree(asym_run, nan)
    (state,) = (nan / "checkpoints").glob("step_*/state.npz")
    with np.load(state, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays[".actor['params']['MLP_0']['Linear_1']['kernel']"][0, 0] = np.nan
    np.savez(state, **arrays)
    assert_refused([str(nan), "--out", str(out / "p.npz")], "holds NaN or inf weights", out, set())
    # an unknown format
    assert_refused(
        [str(asym_run), "--format", "tflite", "--out", str(out / "p")], "unknown export format", out, set()
    )
    # an existing output: refused without --force, left as it was; replaced with --force
    (out / "p.npz").write_bytes(b"mine")
    assert_refused(
        [str(asym_run), "--out", str(out / "p.npz")], "already exists; pass --force", out, {"p.npz"}
    )
    assert (out / "p.npz").read_bytes() == b"mine"
    code, output = invoke_export(str(asym_run), "--out", str(out / "p.npz"), "--force")
    assert code == 0, output
    assert numpy_policy(out / "p.npz").metadata["env_id"] == ASYM_ID


def test_a_missing_extra_names_it(asym_run, tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    assert_refused(
        [str(asym_run), "--out", str(tmp_path / "p.onnx")], 'pip install -e ".[export]"', tmp_path, set()
    )
    code, output = invoke_export(str(asym_run), "--out", str(tmp_path / "p.npz"))  # npz needs no extra
    assert code == 0, output


def test_numpy_policy_refuses_other_files(tmp_path) -> None:
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(td3.ExportError, match="is not a td3 npz policy"):
        numpy_policy(tmp_path / "other.npz")
    with pytest.raises(td3.ExportError, match="does not exist"):
        numpy_policy(tmp_path / "missing.npz")


def td7_float64(arrays: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """The td7 policy's tanh output in float64 from the exported weights, written out from the paper's
    definitions (z_s = AvgL1Norm(f(s)), f with ELU; the actor's AvgL1Norm-ed first layer joined with z_s)."""

    def dense(prefix: str, i: int, x: np.ndarray) -> np.ndarray:
        return x @ arrays[f"{prefix}kernel_{i}"].astype(np.float64) + arrays[f"{prefix}bias_{i}"]

    def norm(x: np.ndarray) -> np.ndarray:
        return x / np.maximum(np.mean(np.abs(x), -1, keepdims=True), 1e-8)

    elu = lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0)))  # noqa: E731
    x = obs.astype(np.float64)
    zs = norm(dense("encoder_", 2, elu(dense("encoder_", 1, elu(dense("encoder_", 0, x))))))
    h = np.concatenate([norm(dense("", 0, x)), zs], -1)
    return np.tanh(dense("", 3, np.maximum(dense("", 2, np.maximum(dense("", 1, h), 0)), 0)))


@pytest.fixture(scope="module")
def td7_run(tmp_path_factory) -> Path:
    """A td7 run on the asymmetric-bounds env whose checkpoint policy is no longer the current actor."""
    from td3.agent.config import preset

    out = tmp_path_factory.mktemp("export") / "td7"
    config = preset(
        "td7",
        hidden_sizes=(32, 32),
        zs_dim=16,
        encoder_hidden=32,
        start_steps=100,
        batch_size=32,
        eval_every=10_000,
        eval_episodes=1,
        checkpoint_after=200,
        checkpoint_episodes=1,
        target_update_rate=20,
    )
    td3.train(ASYM_ID, config, steps=400, out=out, progress=False)
    return out


@needs_ort
def test_a_td7_export_carries_the_encoder_and_equals_the_checkpoint_policy(td7_run, tmp_path) -> None:
    """ONNX, npz and td3.load's policy against a float64 evaluation of the same weights. Every one of the
    seven float32 layers adds a relative error of at most about (n + 1) u (n <= 48 inputs here), AvgL1Norm
    keeps relative errors relative, and tanh is 1-Lipschitz: 2^-14 of the tanh output's range is a hundred
    times the worst case, while a wrong layer, a missing encoder or the wrong actor is off by far more
    (measured: float32 against float64 within 5e-7)."""
    import jax

    loaded = td3.load(td7_run)
    policy = loaded.policy
    exported = td3.export(td7_run, tmp_path / "p.onnx")
    meta = exported.metadata
    assert meta["architecture"] == "td7" and meta["algorithm"] == "td7" and meta["policy"] == "checkpoint"
    assert meta["encoder_sizes"] == [32, 32, 16] and meta["hidden_sizes"] == [32, 32, 32]  # l0, l1, l2
    assert read_metadata(exported.path) == meta
    from td3.use.export import policy_arrays

    arrays, _ = policy_arrays(td7_run)
    deployed = jax.device_get(policy.actor)
    np.testing.assert_array_equal(arrays["encoder_kernel_0"], deployed["encoder"]["params"]["zs1"]["kernel"])
    np.testing.assert_array_equal(arrays["kernel_1"], deployed["actor"]["params"]["Linear_1"]["kernel"])

    obs = observations(loaded.record["spaces"]["obs_dim"])
    scale, offset = (policy.high - policy.low) / 2, (policy.high + policy.low) / 2
    want = td7_float64(arrays, obs) * scale + offset
    bound = np.broadcast_to(2.0**-14 * scale, want.shape)
    onnx_out = ort_session(exported.path).run(None, {"obs": obs})[0]
    npz_out = numpy_policy(td3.export(td7_run, tmp_path / "p.npz").path)(obs)
    for got in (onnx_out, npz_out, policy(obs)):
        assert got.dtype == np.float32 and got.shape == want.shape
        assert_close(got, want, bound)
    assert np.all(onnx_out >= policy.low) and np.all(onnx_out <= policy.high)
    # the checkpoint policy, not the current actor: the run's last actor acts differently
    from td3.agent.td7 import act_on_host
    from td3.store import checkpoint
    from td3.use.policy import train_state_from

    groups, _ = checkpoint.load(td7_run / "checkpoints", only=("state",))
    state = jax.device_get(train_state_from(policy.agent, groups, td7_run))
    current = act_on_host({"actor": state.actor, "encoder": state.fixed_encoder}, obs) * scale + offset
    assert np.abs(current - want).max() > 1e-2
    (returns, _, _), _ = evaluate_run(td7_run, episodes=3, seed=1000)
    session = ort_session(exported.path)
    for i, ret in enumerate(returns):
        got, _, _ = episode(ASYM_ID, lambda o: session.run(None, {"obs": o})[0], 1000 + i)
        assert got == pytest.approx(ret, rel=1e-5, abs=1e-6)


def test_an_npz_export_from_before_td7_still_loads(asym_run, tmp_path) -> None:
    """Exports written before the architecture key existed are TD3 actors."""
    path = td3.export(asym_run, tmp_path / "p.npz").path
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["metadata"]))
    want = numpy_policy(path)(observations(2, 5))
    del meta["architecture"], meta["algorithm"]
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **arrays)
    np.testing.assert_array_equal(numpy_policy(tmp_path / "old.npz")(observations(2, 5)), want)


def test_import_td3_does_not_import_onnx() -> None:
    import subprocess

    code = "import sys, td3; assert callable(td3.export); assert 'onnx' not in sys.modules, 'onnx'"
    subprocess.run([sys.executable, "-c", code], check=True)

"""A trained policy for places without JAX: ``td3.export(DIR, path)`` writes ONNX or a pickle-free npz.

Both hold the deterministic actor pi_phi(s) of the run's latest checkpoint, observation in, action out
in the env's own units: the hidden layers (x @ W + b, ReLU), the tanh output layer, then the affine map
from [-1, 1] to the action bounds as ``a * scale + offset`` with scale = (high - low) / 2 and
offset = (high + low) / 2 (for the MuJoCo tasks' [-1, 1] bounds: scale 1, offset 0, an exact identity).
Everything is float32 with a dynamic batch dimension.

- ONNX (``format="onnx"``): a graph of Gemm, Relu, Tanh, Clip, Mul and Add at opset 17, built with the
  ``onnx`` package's own helpers (no exporter: the actor is four ops a layer, and jax2onnx would add
  28 packages and downgrade orbax-checkpoint). Run it with onnxruntime, in C++, C#, Java or a browser.
- npz (``format="npz"``): ``kernel_<i>``, ``bias_<i>``, ``scale``, ``offset`` and ``metadata`` (JSON),
  loadable with ``allow_pickle=False``; ``numpy_policy(path)`` runs it with numpy alone.

Both carry the same metadata: env id, obs/act sizes and bounds, td3 version, the run's config digest
(sha256 of config.json's ``config``), the checkpoint step, and the run's matmul dtype. A run trained
with ``matmul_dtype=bfloat16`` holds float32 parameters; they are exported as they are and the export
computes in float32, so its actions differ from ``td3.load``'s bfloat16 policy by bfloat16 rounding.

onnx is imported only inside the functions that need it (the ``export`` extra), so ``import td3`` stays
light. The module is callable: ``td3.export(DIR, path)`` is ``td3.use.export.export(DIR, path)``.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from td3.errors import CheckpointError, ExportError, write_error

FORMATS = ("onnx", "npz")
POLICY_FORMAT = "td3-policy/1"
OPSET = 17
IR_VERSION = 8  # the IR version of opset 17, so onnxruntime releases from 1.11 on can read the file
INSTALL = 'pip install -e ".[export]"'


@dataclass
class Exported:
    """What ``export`` wrote: the file, its format, its metadata, and notes worth telling the user."""

    path: Path
    format: str
    metadata: dict[str, Any]
    notes: list[str] = field(default_factory=list)


def config_digest(config: dict[str, Any]) -> str:
    """sha256 of a run's resolved config (config.json's ``config``), keys sorted, compact JSON."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _td3_version() -> str:
    try:
        return importlib_metadata.version("td3")
    except importlib_metadata.PackageNotFoundError:
        from td3.version import __version__

        return __version__


def _require_onnx() -> Any:
    try:
        import onnx
    except ImportError:
        raise ExportError(
            f"exporting to ONNX needs the onnx package: {INSTALL} (or --format npz, which needs nothing more)"
        ) from None
    return onnx


def infer_format(path: str | Path, format: str | None) -> str:
    """``format`` if given, else "npz" for a path ending in .npz and "onnx" otherwise."""
    if format is None:
        return "npz" if str(path).lower().endswith(".npz") else "onnx"
    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}; choose one of {', '.join(FORMATS)}")
    return format


def actor_layers(run_dir: str | Path) -> tuple[list[tuple[np.ndarray, np.ndarray]], dict[str, Any]]:
    """The actor's (kernel, bias) per layer, float32 on the host, and the metadata of an export."""
    import jax

    from td3.use.policy import load

    loaded = load(run_dir)  # checks config.json and the checkpoint; raises RunDirError/CheckpointError
    if loaded.config.algorithm != "td3":
        raise ExportError(
            f"{run_dir} is a {loaded.config.algorithm} run; td3 export writes TD3's actor only so far "
            "(use td3.load(DIR).policy from Python, or td3 eval and td3 video)"
        )
    params = jax.device_get(loaded.policy.actor)["params"]["MLP_0"]
    layers = []
    for i in range(len(params)):
        kernel = np.asarray(params[f"Linear_{i}"]["kernel"], np.float32)
        bias = np.asarray(params[f"Linear_{i}"]["bias"], np.float32)
        if not (np.all(np.isfinite(kernel)) and np.all(np.isfinite(bias))):
            raise CheckpointError(
                f"the actor in {Path(run_dir) / 'checkpoints'} holds NaN or inf weights; "
                "export an earlier run or retrain"
            )
        layers.append((kernel, bias))
    record, spaces = loaded.record, loaded.record["spaces"]
    low = np.asarray(spaces["action_low"], np.float64)
    high = np.asarray(spaces["action_high"], np.float64)
    meta = {
        "format": POLICY_FORMAT,
        "env_id": record.get("env_id"),
        "env_name": record.get("env_name"),
        "obs_dim": int(spaces["obs_dim"]),
        "act_dim": int(spaces["act_dim"]),
        "observation_space": spaces.get("observation_space"),
        "action_low": low.tolist(),
        "action_high": high.tolist(),
        "hidden_sizes": [int(k.shape[1]) for k, _ in layers[:-1]],
        "step": loaded.step,
        "seed": record.get("seed"),
        "td3_version": _td3_version(),
        "config_sha256": config_digest(record["config"]),
        "trained_matmul_dtype": loaded.config.matmul_dtype,
        "compute_dtype": "float32",
        "input": "obs: float32 [batch, obs_dim]",
        "output": "action: float32 [batch, act_dim], in the env's action bounds",
    }
    norm = loaded.policy.obs_norm
    if norm is not None:  # normalize_obs: the policy standardizes raw observations first
        from td3.agent.normalize import STD_EPS

        mean = np.asarray(norm.mean, np.float32)
        std = (np.sqrt(np.asarray(norm.var, np.float32)) + np.float32(STD_EPS)).astype(np.float32)
        meta["obs_mean"], meta["obs_std"] = mean.tolist(), std.tolist()
        meta["input"] = "obs: float32 [batch, obs_dim], raw: standardized inside, (obs - obs_mean) / obs_std"
    return layers, meta


def obs_standardizer(meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """float32 (mean, std) where the policy standardizes observations (normalize_obs), else None."""
    if "obs_mean" not in meta:
        return None
    return np.asarray(meta["obs_mean"], np.float32), np.asarray(meta["obs_std"], np.float32)


def affine(meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """float32 (scale, offset) with ``action = tanh_output * scale + offset``."""
    low, high = np.asarray(meta["action_low"], np.float64), np.asarray(meta["action_high"], np.float64)
    return ((high - low) / 2).astype(np.float32), ((high + low) / 2).astype(np.float32)


def onnx_model(layers: list[tuple[np.ndarray, np.ndarray]], meta: dict[str, Any]) -> Any:
    """The actor as an ``onnx.ModelProto``: Gemm+Relu per hidden layer, Gemm, Tanh, Clip, Mul, Add."""
    onnx = _require_onnx()
    from onnx import TensorProto, helper, numpy_helper

    scale, offset = affine(meta)
    inits = [numpy_helper.from_array(scale, "scale"), numpy_helper.from_array(offset, "offset")]
    nodes, x = [], "obs"
    standardizer = obs_standardizer(meta)
    if standardizer is not None:
        inits += [numpy_helper.from_array(standardizer[0], "obs_mean")]
        inits += [numpy_helper.from_array(standardizer[1], "obs_std")]
        nodes.append(helper.make_node("Sub", ["obs", "obs_mean"], ["centred"], name="centre"))
        nodes.append(helper.make_node("Div", ["centred", "obs_std"], ["standardized"], name="standardize"))
        x = "standardized"
    for i, (kernel, bias) in enumerate(layers):
        inits += [numpy_helper.from_array(kernel, f"kernel_{i}"), numpy_helper.from_array(bias, f"bias_{i}")]
        nodes.append(helper.make_node("Gemm", [x, f"kernel_{i}", f"bias_{i}"], [f"z_{i}"], name=f"dense_{i}"))
        x = f"z_{i}"
        if i < len(layers) - 1:
            nodes.append(helper.make_node("Relu", [x], [f"h_{i}"], name=f"relu_{i}"))
            x = f"h_{i}"
    inits += [numpy_helper.from_array(np.float32(v), k) for k, v in (("minus_one", -1.0), ("one", 1.0))]
    nodes += [
        helper.make_node("Tanh", [x], ["tanh"], name="tanh"),  # pi_phi(s)
        # onnxruntime's tanh approximation can return 1.0000002 (JAX's never exceeds 1): clip to [-1, 1].
        helper.make_node("Clip", ["tanh", "minus_one", "one"], ["normalized"], name="clip"),
        helper.make_node("Mul", ["normalized", "scale"], ["scaled"], name="scale"),
        helper.make_node("Add", ["scaled", "offset"], ["action"], name="offset"),
    ]
    graph = helper.make_graph(
        nodes,
        "td3_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", meta["obs_dim"]])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", meta["act_dim"]])],
        initializer=inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="td3",
        producer_version=meta["td3_version"],
        doc_string=f"TD3 deterministic actor for {meta['env_name']} (step {meta['step']}); {meta['output']}",
    )
    model.ir_version = IR_VERSION
    helper.set_model_props(model, _flat_metadata(meta))
    onnx.checker.check_model(model)
    return model


def _flat_metadata(meta: dict[str, Any]) -> dict[str, str]:
    """ONNX metadata_props are strings: one per field (strings as they are, the rest as JSON), for
    readers in other languages, and ``td3_metadata`` holding all of them as one JSON document."""
    flat = {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}
    return {**flat, "td3_metadata": json.dumps(meta)}


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of an exported policy (ONNX or npz), with numbers and lists decoded."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path} does not exist")
    if _is_zip(path):
        return NumpyPolicy(path).metadata
    onnx = _require_onnx()
    props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    if "td3_metadata" not in props:
        raise ExportError(f"{path} is not a td3 policy (no td3_metadata in the model)")
    return json.loads(props["td3_metadata"])


def _is_zip(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def _write_atomic(path: Path, data: bytes | None = None, arrays: dict[str, np.ndarray] | None = None) -> None:
    """The model bytes or the npz of ``arrays``, written atomically: a kill never leaves a partial export."""
    from td3.store.rundir import write_atomic

    if arrays is not None:
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        data = buffer.getvalue()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise write_error(err, path.parent) from None
    write_atomic(path, data or b"")


def export(
    run_dir: str | Path, path: str | Path, format: str | None = None, *, force: bool = False
) -> Exported:
    """Write the deterministic policy of ``run_dir``'s latest checkpoint to ``path``.

    ``format``: "onnx" or "npz" (default: from the suffix, .npz -> npz, else onnx). An existing
    ``path`` is refused unless ``force``. Raises a TD3Error (one line) on bad input, writing nothing.
    """
    path = Path(path)
    fmt = infer_format(path, format)
    if path.is_dir():
        raise ExportError(f"{path} is a directory; give the file to write, e.g. {path / ('policy.' + fmt)}")
    if path.exists() and not force:
        raise ExportError(f"{path} already exists; pass --force (td3.export: force=True) to overwrite it")
    if fmt == "onnx":
        _require_onnx()  # before the checkpoint is read, so a missing extra fails at once
    layers, meta = actor_layers(run_dir)
    notes = []
    if meta["trained_matmul_dtype"] != "float32":
        dtype = meta["trained_matmul_dtype"]
        notes.append(
            f"this run multiplied in {dtype}; the export holds its float32 weights and computes in "
            f"float32, so its actions differ from td3.load's {dtype} policy by {dtype} rounding"
        )
    if fmt == "onnx":
        _write_atomic(path, data=onnx_model(layers, meta).SerializeToString())
    else:
        scale, offset = affine(meta)
        arrays = {"scale": scale, "offset": offset, "metadata": np.array(json.dumps(meta))}
        standardizer = obs_standardizer(meta)
        if standardizer is not None:
            arrays["obs_mean"], arrays["obs_std"] = standardizer
        for i, (kernel, bias) in enumerate(layers):
            arrays[f"kernel_{i}"], arrays[f"bias_{i}"] = kernel, bias
        _write_atomic(path, arrays=arrays)
    return Exported(path, fmt, meta, notes)


class NumpyPolicy:
    """``policy(obs) -> action`` from an exported npz, in numpy float32; one observation or a batch."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            self.metadata: dict[str, Any] = json.loads(str(arrays.pop("metadata")))
            self.scale, self.offset = arrays.pop("scale"), arrays.pop("offset")
            self._mean, self._std = arrays.pop("obs_mean", None), arrays.pop("obs_std", None)
            n = len(arrays) // 2
            layers = {
                f"Linear_{i}": {"kernel": arrays[f"kernel_{i}"], "bias": arrays[f"bias_{i}"]}
                for i in range(n)
            }
        except FileNotFoundError:
            raise ExportError(f"{path} does not exist") from None
        except (OSError, ValueError, KeyError, EOFError) as err:
            raise ExportError(f"{path} is not a td3 npz policy ({type(err).__name__})") from None
        if self.metadata.get("format") != POLICY_FORMAT or n == 0 or len(arrays) != 2 * n:
            raise ExportError(f"{path} is not a td3 npz policy (format {POLICY_FORMAT} expected)")
        self._actor = {"params": {"MLP_0": layers}}

    def normalized(self, obs: np.ndarray) -> np.ndarray:
        """The action in [-1, 1] (the tanh output)."""
        from td3.agent.networks import act_on_host

        obs = np.asarray(obs, np.float32)
        if self._mean is not None:
            obs = (obs - self._mean) / self._std
        return act_on_host(self._actor, obs)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.normalized(obs) * self.scale + self.offset


def numpy_policy(path: str | Path) -> NumpyPolicy:
    """The policy of an npz written by ``export(..., format="npz")``, run with numpy alone."""
    return NumpyPolicy(path)

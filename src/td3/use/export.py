"""A trained policy for places without JAX: ``td3.export(DIR, path)`` writes ONNX or a pickle-free npz.

Both hold the deterministic policy of the run's latest checkpoint, observation in, action out in the
env's own units. For TD3, the actor pi_phi(s): the hidden layers (x @ W + b, ReLU), the tanh output
layer. For TD7, the checkpoint policy (the current one where policy_checkpoints is off) with the state
encoder f(s) it reads: z_s = AvgL1Norm(f(s)) (ELU layers), the actor's AvgL1Norm-ed first layer joined
with z_s, ReLU layers, tanh. Then, for both, the affine map from [-1, 1] to the action bounds as
``a * scale + offset`` with scale = (high - low) / 2 and offset = (high + low) / 2 (for the MuJoCo
tasks' [-1, 1] bounds: scale 1, offset 0, an exact identity). Everything is float32 with a dynamic batch
dimension.

- ONNX (``format="onnx"``): a graph of Gemm, Relu, Tanh, Clip, Mul and Add at opset 17 (TD7 adds Elu,
  Abs, ReduceMean, Max, Div and Concat), built with the ``onnx`` package's own helpers (no exporter: the
  policy is a few ops a layer, and jax2onnx would add 28 packages and downgrade orbax-checkpoint). Run
  it with onnxruntime, in C++, C#, Java or a browser.
- npz (``format="npz"``): ``kernel_<i>``, ``bias_<i>`` (TD7 also ``encoder_kernel_<i>``,
  ``encoder_bias_<i>``), ``scale``, ``offset`` and ``metadata`` (JSON, whose ``architecture`` is "mlp"
  or "td7"), loadable with ``allow_pickle=False``; ``numpy_policy(path)`` runs it with numpy alone.

Both carry the same metadata: env id, obs/act sizes and bounds, td3 version, the run's config digest
(sha256 of config.json's ``config``), the checkpoint step, and the run's matmul dtype. A run trained
with ``matmul_dtype=bfloat16`` holds float32 parameters; they are exported as they are and the export
computes in float32, so its actions differ from ``td3.load``'s bfloat16 policy by bfloat16 rounding.

With ``card=True`` (``td3 export``'s default) a Hugging Face model card, README.md, is written beside the
file (``td3.use.card``), so the folder can be uploaded to the Hub as it is.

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
    card: Path | None = None  # the model card (README.md) written beside it, where asked for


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


def _finite(name: str, array: np.ndarray, run_dir: str | Path) -> np.ndarray:
    if not np.all(np.isfinite(array)):
        raise CheckpointError(
            f"the policy in {Path(run_dir) / 'checkpoints'} holds NaN or inf weights ({name}); "
            "export an earlier run or retrain"
        )
    return array


def policy_arrays(run_dir: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The deployed policy's weights as float32 host arrays, and the metadata of an export.

    The actor's layers are ``kernel_<i>`` and ``bias_<i>``; a td7 run's policy (its checkpoint policy, or
    the current one where policy_checkpoints is off) adds the state encoder f(s) it reads as
    ``encoder_kernel_<i>`` and ``encoder_bias_<i>`` (three layers; none where sale is off). The metadata's
    ``architecture`` says how they compose: "mlp" (TD3) or "td7".
    """
    import jax

    from td3.use.policy import load

    loaded = load(run_dir)  # checks config.json and the checkpoint; raises RunDirError/CheckpointError
    config = loaded.config
    params = jax.device_get(loaded.policy.actor)
    arrays: dict[str, np.ndarray] = {}
    if config.algorithm == "td7":
        actor = params["actor"]["params"]
        encoder = [params["encoder"]["params"][f"zs{i + 1}"] for i in range(3)] if config.sale else []
        for i, layer in enumerate(encoder):
            for part in ("kernel", "bias"):
                name = f"encoder_{part}_{i}"
                arrays[name] = _finite(name, np.asarray(layer[part], np.float32), run_dir)
    else:
        actor = params["params"]["MLP_0"]
    for i in range(len(actor)):
        for part in ("kernel", "bias"):
            name = f"{part}_{i}"
            arrays[name] = _finite(name, np.asarray(actor[f"Linear_{i}"][part], np.float32), run_dir)
    n_layers = len(actor)
    record, spaces = loaded.record, loaded.record["spaces"]
    low = np.asarray(spaces["action_low"], np.float64)
    high = np.asarray(spaces["action_high"], np.float64)
    meta = {
        "format": POLICY_FORMAT,
        "architecture": "td7" if config.algorithm == "td7" else "mlp",
        "algorithm": config.algorithm,
        "env_id": record.get("env_id"),
        "env_name": record.get("env_name"),
        "obs_dim": int(spaces["obs_dim"]),
        "act_dim": int(spaces["act_dim"]),
        "observation_space": spaces.get("observation_space"),
        "action_low": low.tolist(),
        "action_high": high.tolist(),
        "hidden_sizes": [int(arrays[f"kernel_{i}"].shape[1]) for i in range(n_layers - 1)],
        "step": loaded.step,
        "seed": record.get("seed"),
        "td3_version": _td3_version(),
        "config_sha256": config_digest(record["config"]),
        "trained_matmul_dtype": config.matmul_dtype,
        "compute_dtype": "float32",
        "input": "obs: float32 [batch, obs_dim]",
        "output": "action: float32 [batch, act_dim], in the env's action bounds",
    }
    if config.algorithm == "td7":
        meta["policy"] = "checkpoint" if config.policy_checkpoints else "current"
        meta["encoder_sizes"] = [int(arrays[f"encoder_kernel_{i}"].shape[1]) for i in range(len(encoder))]
    norm = loaded.policy.obs_norm
    if norm is not None:  # normalize_obs: the policy standardizes raw observations first
        from td3.agent.normalize import STD_EPS

        mean = np.asarray(norm.mean, np.float32)
        std = (np.sqrt(np.asarray(norm.var, np.float32)) + np.float32(STD_EPS)).astype(np.float32)
        meta["obs_mean"], meta["obs_std"] = mean.tolist(), std.tolist()
        meta["input"] = "obs: float32 [batch, obs_dim], raw: standardized inside, (obs - obs_mean) / obs_std"
        if norm.clip > 0:  # obs_clip: the standardized values clipped, as in training
            meta["obs_clip"] = float(norm.clip)
            meta["input"] += f", clipped to +-{norm.clip:g}"
    keys = record["spaces"].get("obs_keys")
    if keys is not None:  # a Dict observation: the flat vector is its values in this key order
        meta["obs_keys"] = keys
        order = ", ".join(f"{key} ({size})" for key, size in keys)
        meta["input"] += f"; obs is the concatenation of the Dict observation's {order}"
    return arrays, meta


def actor_layers(run_dir: str | Path) -> tuple[list[tuple[np.ndarray, np.ndarray]], dict[str, Any]]:
    """The actor's own (kernel, bias) per layer, float32 on the host, and the metadata of an export."""
    arrays, meta = policy_arrays(run_dir)
    return _layers(arrays, ""), meta


def _layers(arrays: dict[str, np.ndarray], prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    n = sum(1 for k in arrays if k.startswith(f"{prefix}kernel_"))
    return [(arrays[f"{prefix}kernel_{i}"], arrays[f"{prefix}bias_{i}"]) for i in range(n)]


def obs_standardizer(meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """float32 (mean, std) where the policy standardizes observations (normalize_obs), else None."""
    if "obs_mean" not in meta:
        return None
    return np.asarray(meta["obs_mean"], np.float32), np.asarray(meta["obs_std"], np.float32)


def affine(meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """float32 (scale, offset) with ``action = tanh_output * scale + offset``."""
    low, high = np.asarray(meta["action_low"], np.float64), np.asarray(meta["action_high"], np.float64)
    return ((high - low) / 2).astype(np.float32), ((high + low) / 2).astype(np.float32)


AVG_L1_EPS = 1e-8  # td3.agent.sale.avg_l1_norm's floor of the mean |x|


def onnx_model(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Any:
    """The policy as an ``onnx.ModelProto``.

    TD3 ("mlp"): Gemm+Relu per hidden layer, Gemm, Tanh. TD7 ("td7"): the encoder's f(s) (Gemm+Elu twice,
    Gemm, AvgL1Norm), the actor's first Gemm and AvgL1Norm, Concat with z_s, Gemm+Relu twice, Gemm, Tanh;
    AvgL1Norm(x) is Div(x, Max(ReduceMean(Abs(x)), 1e-8)). Both end in Clip, Mul and Add to the bounds.
    """
    onnx = _require_onnx()
    from onnx import TensorProto, helper, numpy_helper

    scale, offset = affine(meta)
    inits = [numpy_helper.from_array(scale, "scale"), numpy_helper.from_array(offset, "offset")]
    nodes: list[Any] = []
    x = "obs"
    standardizer = obs_standardizer(meta)
    if standardizer is not None:
        inits += [numpy_helper.from_array(standardizer[0], "obs_mean")]
        inits += [numpy_helper.from_array(standardizer[1], "obs_std")]
        nodes.append(helper.make_node("Sub", ["obs", "obs_mean"], ["centred"], name="centre"))
        nodes.append(helper.make_node("Div", ["centred", "obs_std"], ["standardized"], name="standardize"))
        x = "standardized"
        if "obs_clip" in meta:
            clip = float(meta["obs_clip"])
            inits += [numpy_helper.from_array(np.array(-clip, np.float32), "obs_clip_low")]
            inits += [numpy_helper.from_array(np.array(clip, np.float32), "obs_clip_high")]
            nodes.append(
                helper.make_node("Clip", [x, "obs_clip_low", "obs_clip_high"], ["clipped"], name="obs_clip")
            )
            x = "clipped"

    def dense(prefix: str, i: int, source: str) -> str:
        kernel, bias = arrays[f"{prefix}kernel_{i}"], arrays[f"{prefix}bias_{i}"]
        inits.extend([numpy_helper.from_array(kernel, f"{prefix}kernel_{i}")])
        inits.extend([numpy_helper.from_array(bias, f"{prefix}bias_{i}")])
        out = f"{prefix}z_{i}"
        nodes.append(
            helper.make_node("Gemm", [source, f"{prefix}kernel_{i}", f"{prefix}bias_{i}"], [out], name=out)
        )
        return out

    def act(op: str, source: str, out: str) -> str:
        nodes.append(helper.make_node(op, [source], [out], name=out))
        return out

    def avg_l1_norm(source: str) -> str:
        nodes.extend(
            [
                helper.make_node("Abs", [source], [f"{source}_abs"], name=f"{source}_abs"),
                helper.make_node(
                    "ReduceMean",
                    [f"{source}_abs"],
                    [f"{source}_mean"],
                    axes=[-1],
                    keepdims=1,
                    name=f"{source}_mean",
                ),
                helper.make_node(
                    "Max", [f"{source}_mean", "avg_l1_eps"], [f"{source}_floor"], name=f"{source}_floor"
                ),
                helper.make_node(
                    "Div", [source, f"{source}_floor"], [f"{source}_norm"], name=f"{source}_norm"
                ),
            ]
        )
        return f"{source}_norm"

    n_actor = len(_layers(arrays, ""))
    if meta.get("architecture", "mlp") == "td7":
        inits.append(numpy_helper.from_array(np.asarray(AVG_L1_EPS, np.float32), "avg_l1_eps"))
        h = avg_l1_norm(dense("", 0, x))
        n_encoder = len(_layers(arrays, "encoder_"))
        if n_encoder:
            z = x
            for i in range(n_encoder):
                z = dense("encoder_", i, z)
                if i < n_encoder - 1:
                    z = act("Elu", z, f"encoder_h_{i}")
            zs = avg_l1_norm(z)
            nodes.append(helper.make_node("Concat", [h, zs], ["joined"], axis=-1, name="joined"))
            h = "joined"
        for i in range(1, n_actor):
            h = dense("", i, h)
            if i < n_actor - 1:
                h = act("Relu", h, f"h_{i}")
    else:
        h = x
        for i in range(n_actor):
            h = dense("", i, h)
            if i < n_actor - 1:
                h = act("Relu", h, f"h_{i}")
    inits += [
        numpy_helper.from_array(np.asarray(v, np.float32), k) for k, v in (("minus_one", -1.0), ("one", 1.0))
    ]
    nodes += [
        helper.make_node("Tanh", [h], ["tanh"], name="tanh"),  # pi(s)
        # onnxruntime's tanh approximation can return 1.0000002 (JAX's never exceeds 1): clip to [-1, 1].
        helper.make_node("Clip", ["tanh", "minus_one", "one"], ["normalized"], name="clip"),
        helper.make_node("Mul", ["normalized", "scale"], ["scaled"], name="scale"),
        helper.make_node("Add", ["scaled", "offset"], ["action"], name="offset"),
    ]
    what = (
        "TD7 checkpoint policy (actor and state encoder)"
        if meta.get("algorithm") == "td7"
        else ("TD3 deterministic actor")
    )
    if meta.get("policy") == "current":
        what = "TD7 policy (actor and state encoder)"
    graph = helper.make_graph(
        nodes,
        f"{meta.get('algorithm', 'td3')}_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", meta["obs_dim"]])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", meta["act_dim"]])],
        initializer=inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="td3",
        producer_version=meta["td3_version"],
        doc_string=f"{what} for {meta['env_name']} (step {meta['step']}); {meta['output']}",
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
        # numpy's stub types savez's **kwds beside a bool allow_pickle, which a dict of arrays could bind;
        # no array is named allow_pickle
        np.savez(buffer, **arrays)  # pyright: ignore[reportArgumentType]
        data = buffer.getvalue()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise write_error(err, path.parent) from None
    write_atomic(path, data or b"")


def export(
    run_dir: str | Path,
    path: str | Path,
    format: str | None = None,
    *,
    force: bool = False,
    card: bool = False,
) -> Exported:
    """Write the deterministic policy of ``run_dir``'s latest checkpoint to ``path``.

    ``format``: "onnx" or "npz" (default: from the suffix, .npz -> npz, else onnx). An existing
    ``path`` is refused unless ``force``. ``card``: also write a Hugging Face model card, README.md,
    beside ``path`` (``td3.use.card``; ``td3 export`` does by default); where a README.md (or a curve.png
    or video.mp4 not the run's own) is there already and ``force`` is off, the card is not written and
    ``notes`` says so. Raises a TD3Error (one line) on bad input, writing nothing.
    """
    from td3.use.card import card_blocker, write_card

    path = Path(path)
    fmt = infer_format(path, format)
    if path.is_dir():
        raise ExportError(f"{path} is a directory; give the file to write, e.g. {path / ('policy.' + fmt)}")
    if path.exists() and not force:
        raise ExportError(f"{path} already exists; pass --force (td3.export: force=True) to overwrite it")
    skipped = None
    blocker = card_blocker(run_dir, path, force) if card else None
    if blocker is not None:  # the policy is what was asked for; the card never overwrites someone's file
        card, skipped = (
            False,
            (
                f"{blocker} already exists, so no model card was written beside {path.name} "
                "(--force replaces it; --no-card asks for none)"
            ),
        )
    if fmt == "onnx":
        _require_onnx()  # before the checkpoint is read, so a missing extra fails at once
    weights, meta = policy_arrays(run_dir)
    notes = []
    if meta["trained_matmul_dtype"] != "float32":
        dtype = meta["trained_matmul_dtype"]
        notes.append(
            f"this run multiplied in {dtype}; the export holds its float32 weights and computes in "
            f"float32, so its actions differ from td3.load's {dtype} policy by {dtype} rounding"
        )
    if fmt == "onnx":
        _write_atomic(path, data=onnx_model(weights, meta).SerializeToString())
    else:
        scale, offset = affine(meta)
        arrays = {"scale": scale, "offset": offset, "metadata": np.array(json.dumps(meta))}
        standardizer = obs_standardizer(meta)
        if standardizer is not None:
            arrays["obs_mean"], arrays["obs_std"] = standardizer
        _write_atomic(path, arrays={**arrays, **weights})
    written = write_card(run_dir, path, fmt, meta, notes, force=force) if card else None
    if skipped is not None:
        notes.append(skipped)
    return Exported(path, fmt, meta, notes, written)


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
            self._clip = float(self.metadata.get("obs_clip", 0.0))
            actor, encoder = _layers(arrays, ""), _layers(arrays, "encoder_")
        except FileNotFoundError:
            raise ExportError(f"{path} does not exist") from None
        except (OSError, ValueError, KeyError, EOFError, TypeError, AttributeError) as err:
            raise ExportError(f"{path} is not a td3 npz policy ({type(err).__name__})") from None
        self.architecture = self.metadata.get("architecture", "mlp")  # files before TD7 have no such key
        shapes = {"mlp": (0, 2), "td7": (3, 4)}.get(self.architecture)
        well_formed = (
            self.metadata.get("format") == POLICY_FORMAT
            and shapes is not None
            and len(encoder) in (0, shapes[0])
            and (len(actor) >= shapes[1] if self.architecture == "mlp" else len(actor) == shapes[1])
            and len(arrays) == 2 * (len(actor) + len(encoder))
        )
        if not well_formed:
            raise ExportError(f"{path} is not a td3 npz policy (format {POLICY_FORMAT} expected)")
        linear = {f"Linear_{i}": {"kernel": k, "bias": b} for i, (k, b) in enumerate(actor)}
        if self.architecture == "td7":
            zs = {f"zs{i + 1}": {"kernel": k, "bias": b} for i, (k, b) in enumerate(encoder)}
            self._params: dict[str, Any] = {
                "actor": {"params": linear},
                "encoder": {"params": zs} if zs else None,
            }
        else:
            self._params = {"params": {"MLP_0": linear}}

    def normalized(self, obs: np.ndarray) -> np.ndarray:
        """The action in [-1, 1] (the tanh output)."""
        obs = np.asarray(obs, np.float32)
        if self._mean is not None:
            obs = (obs - self._mean) / self._std
            if self._clip > 0:
                obs = np.clip(obs, -self._clip, self._clip)
        if self.architecture == "td7":
            from td3.agent.td7 import act_on_host as td7_act_on_host

            return td7_act_on_host(self._params, obs)
        from td3.agent.networks import act_on_host

        return act_on_host(self._params, obs)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.normalized(obs) * self.scale + self.offset


def numpy_policy(path: str | Path) -> NumpyPolicy:
    """The policy of an npz written by ``export(..., format="npz")``, run with numpy alone."""
    return NumpyPolicy(path)

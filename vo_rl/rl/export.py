"""The deployable policy: encoder + deterministic actor + action -> parameter mapping, one graph.

``vo-rl export runs/NAME --format onnx|torchscript`` writes ``policy.onnx`` or ``policy.pt`` and
``policy_spec.json`` next to it. The graph takes

* ``image``: (1, 1, H, W) uint8 grey frame (or float32 in [0, 1] with ``--image-dtype float32``),
  not histogram-equalised (the encoder's input, :mod:`vo_rl.encoder.model`);
* ``state``: (1, D_state) float32, the non-image part of the actor's observation, in the env's
  order (:func:`ObsLayout.state_names`),

and returns

* ``action``: (1, 3) float32 in [-1, 1], the actor's mean (the deterministic policy);
* ``fast_threshold`` (1,) int64, ``patch_size`` (1,) int64 px, ``ransac_px`` (1,) float64 px:
  the frontend values, through the same mapping as :func:`vo_rl.scoring.params.params_from_action`
  (uniform bins over [-1, 1], grid tables from :mod:`vo_rl.scoring.params`), computed in float64 so the
  bin edges agree bit for bit with the numpy mapping.

The observation the actor was trained on is ``obs = [state[:, :e], embedding, state[:, e:]]``
with ``e = layout.embed_offset`` (the embedding's position in the env's observation vector), so
the graph does exactly what the env does, with the embedding computed live.

ONNX export uses torch's TorchScript-based exporter (``dynamo=False``): the dynamo exporter needs
onnxscript, which is not a dependency; the graph has no control flow, so both give the same ops.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from vo_data import atomic, lock
from vo_data.errors import UserError
from vo_rl.encoder.model import load_encoder
from vo_rl.rl.policy import DeterministicActor
from vo_rl.rl.train import load_run
from vo_rl.scoring import params as P

FORMATS = ("onnx", "torchscript")
IMAGE_DTYPES = ("uint8", "float32")
OUTPUT_NAMES = ("action", "fast_threshold", "patch_size", "ransac_px")
SPEC_FILE = "policy_spec.json"
SPEC_VERSION = 1


@dataclass(frozen=True)
class ObsLayout:
    """Where the image embedding sits in the actor's observation vector.

    Attributes:
        obs_dim: D, length of the actor's observation.
        embed_offset: index of the embedding's first entry in it.
        embed_dim: embedding length (128).
        names: optional name of each of the D entries (for the spec).
    """

    obs_dim: int
    embed_offset: int
    embed_dim: int = 128
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (0 <= self.embed_offset <= self.obs_dim - self.embed_dim):
            raise ValueError(f"embedding [{self.embed_offset}, {self.embed_offset + self.embed_dim}) "
                             f"does not fit an observation of {self.obs_dim}")
        if self.names and len(self.names) != self.obs_dim:
            raise ValueError(f"{len(self.names)} names for an observation of {self.obs_dim}")

    @property
    def state_dim(self) -> int:
        return self.obs_dim - self.embed_dim

    def state_names(self) -> list[str]:
        """Names of the ``state`` input's entries (the observation without the embedding)."""
        names = list(self.names) or [f"obs[{i}]" for i in range(self.obs_dim)]
        return names[: self.embed_offset] + names[self.embed_offset + self.embed_dim:]

    def split(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(embedding (B, E), state (B, D_state)) of observations (B, D)."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        e0, e1 = self.embed_offset, self.embed_offset + self.embed_dim
        return obs[:, e0:e1], np.concatenate([obs[:, :e0], obs[:, e1:]], axis=1)


class ActionToParams(nn.Module):
    """(B, 3) actions -> (fast (B,) int64, patch (B,) int64, ransac_px (B,) float64).

    The same mapping as :func:`vo_rl.scoring.params.params_from_action`.
    """

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("n", torch.tensor(P.GRID_SIZES, dtype=torch.float64))
        self.register_buffer("fast", torch.from_numpy(P.FAST_THRESHOLDS.astype(np.int64)))
        self.register_buffer("patch", torch.from_numpy(P.PATCH_SIZES_PX.astype(np.int64)))
        self.register_buffer("ransac", torch.from_numpy(P.RANSAC_PX.astype(np.float64)))

    def forward(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a = torch.clamp(action.to(torch.float64), -1.0, 1.0)
        idx = torch.floor((a + 1.0) * 0.5 * self.n)
        idx = torch.minimum(idx, self.n - 1.0).to(torch.int64)
        return self.fast[idx[:, 0]], self.patch[idx[:, 1]], self.ransac[idx[:, 2]]


class DeployablePolicy(nn.Module):
    """image (B, 1, H, W) uint8|float + state (B, D_state) -> action and the frontend values."""

    def __init__(self, encoder: nn.Module, actor: nn.Module, layout: ObsLayout,
                 image_dtype: str = "uint8") -> None:
        super().__init__()
        if image_dtype not in IMAGE_DTYPES:
            raise UserError(f"image dtype = {image_dtype!r} is not allowed; expected one of {list(IMAGE_DTYPES)}")
        self.encoder = encoder.eval()
        self.actor = actor.eval()
        self.to_params = ActionToParams()
        self.embed_offset = layout.embed_offset
        self.image_is_uint8 = image_dtype == "uint8"

    def forward(self, image: torch.Tensor, state: torch.Tensor):
        x = image.to(torch.float32)
        if self.image_is_uint8:
            x = x / 255.0
        emb = self.encoder(x)
        e = self.embed_offset
        obs = torch.cat([state[:, :e], emb, state[:, e:]], dim=1)
        action = self.actor(obs)
        fast, patch, ransac = self.to_params(action)
        return action, fast, patch, ransac


def example_inputs(layout: ObsLayout, height: int, width: int, image_dtype: str = "uint8",
                   seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (image, state) inputs of the right shapes and dtypes (for tracing and benchmarks)."""
    g = torch.Generator().manual_seed(seed)
    if image_dtype == "uint8":
        image = torch.randint(0, 256, (1, 1, height, width), generator=g, dtype=torch.uint8)
    else:
        image = torch.rand((1, 1, height, width), generator=g)
    return image, torch.rand((1, layout.state_dim), generator=g)


def export_onnx(model: DeployablePolicy, example: tuple[torch.Tensor, torch.Tensor],
                path: str | Path, dynamic_hw: bool = True) -> Path:
    """Write the policy as ONNX (opset 17); H and W dynamic unless ``dynamic_hw`` is False."""
    axes = {"image": {2: "height", 3: "width"}} if dynamic_hw else None
    with atomic.atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation notice
        torch.onnx.export(model, example, str(tmp), input_names=["image", "state"],
                          output_names=list(OUTPUT_NAMES), opset_version=17, dynamo=False,
                          dynamic_axes=axes)
    return Path(path)


def export_torchscript(model: DeployablePolicy, example: tuple[torch.Tensor, torch.Tensor],
                       path: str | Path) -> Path:
    """Write the policy as a traced TorchScript module (``torch.jit.load`` to run it)."""
    with atomic.atomic_path(path) as tmp, torch.no_grad(), warnings.catch_warnings():
        # torch 2.13 marks jit deprecated in favour of torch.export, whose .pt2 files need a
        # Python runtime; TorchScript still loads from C++ (libtorch) on a robot, hence kept.
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(model, example, check_trace=True)
        traced.save(str(tmp))
    return Path(path)


def spec(layout: ObsLayout, height: int, width: int, image_dtype: str,
         extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON spec of the exported graph's inputs and outputs."""
    img = {"name": "image", "shape": [1, 1, height, width], "dtype": image_dtype,
           "dynamic_axes": {"2": "height", "3": "width"},
           "normalisation": ("grey uint8, divided by 255 inside the graph; no histogram equalisation"
                             if image_dtype == "uint8" else
                             "grey float32 in [0, 1] (uint8 / 255); no histogram equalisation")}
    state = {"name": "state", "shape": [1, layout.state_dim], "dtype": "float32",
             "entries": layout.state_names(),
             "normalisation": "as the env builds its observation (vo_rl.rl.env), embedding removed"}
    outputs = [
        {"name": "action", "shape": [1, 3], "dtype": "float32", "range": [-1.0, 1.0],
         "meaning": "deterministic actor mean (fast threshold, patch size, RANSAC threshold)"},
        {"name": "fast_threshold", "shape": [1], "dtype": "int64",
         "values": "{0, 1, ..., 209}"},
        {"name": "patch_size", "shape": [1], "dtype": "int64", "unit": "px",
         "values": "{3, 5, ..., 41}"},
        {"name": "ransac_px", "shape": [1], "dtype": "float64", "unit": "px",
         "values": "{3 (i / 99)^2, i = 0..99}; apply as ransac_px / max(fx, fy)"},
    ]
    mapping = ("index_k = min(floor((clip(action_k, -1, 1) + 1) / 2 * n_k), n_k - 1) with "
               f"n = {list(P.GRID_SIZES)}; value = grid_k[index_k] (vo_rl.scoring.params)")
    out = {"spec_version": SPEC_VERSION, "inputs": [img, state], "outputs": outputs,
           "action_to_params": mapping, "layout": asdict(layout)}
    out.update(extra or {})
    return out


def write_spec(path: str | Path, data: dict[str, Any]) -> Path:
    return atomic.write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def run_onnx(path: str | Path, image: np.ndarray, state: np.ndarray) -> list[np.ndarray]:
    """Run an exported ONNX policy with onnxruntime (CPU); outputs in :data:`OUTPUT_NAMES` order."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(list(OUTPUT_NAMES), {"image": image, "state": state})


def load_torchscript(path: str | Path) -> torch.jit.ScriptModule:
    """Load an exported TorchScript policy (CPU)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(str(path), map_location="cpu")


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise UserError(f"--format = {fmt!r} is not allowed; expected one of {list(FORMATS)}")
    return fmt


def export_policy(model: DeployablePolicy, layout: ObsLayout, fmt: str, out_dir: str | Path,
                  height: int, width: int, image_dtype: str = "uint8",
                  extra_spec: dict[str, Any] | None = None) -> dict[str, Path]:
    """Export ``model`` in ``fmt`` into ``out_dir`` with its spec; returns the written paths."""
    check_format(fmt)
    out = Path(out_dir)
    example = example_inputs(layout, height, width, image_dtype)
    model = model.eval()
    if fmt == "onnx":
        graph = export_onnx(model, example, out / "policy.onnx")
    else:
        graph = export_torchscript(model, example, out / "policy.pt")
    data = spec(layout, height, width, image_dtype, dict(extra_spec or {}, format=fmt,
                                                         file=graph.name))
    return {"model": graph, "spec": write_spec(out / SPEC_FILE, data)}


def params_batch(actions: Sequence[Sequence[float]]) -> np.ndarray:
    """(B, 3) float64 [fast, patch, ransac] of actions through :func:`vo_rl.scoring.params.params_from_action`."""
    out = []
    for a in actions:
        p = P.params_from_action(np.asarray(a, dtype=np.float64))
        out.append([p.fast_threshold, p.patch_size, p.ransac_px])
    return np.asarray(out, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# From a run directory of `vo-rl train`
# --------------------------------------------------------------------------------------------

def layout_from_env_json(env_json: dict[str, Any]) -> ObsLayout:
    """The observation layout recorded in a run's ``env.json``, with entry names."""
    lay = env_json["obs_layout"]
    e0, e1 = lay["embedding"]
    names = [""] * int(env_json["obs_dim"])
    for i in range(e0, e1):
        names[i] = f"embedding[{i - e0}]"
    c0, c1 = lay["counts"]
    for j, i in enumerate(range(c0, c1)):
        names[i] = ("tracked_prev_step / num_pts" if j == 0 else f"tracked_prev_step_minus_{j} / num_pts")
    p0, _ = lay["last_action"]
    for j, what in enumerate(("fast_threshold", "patch_size", "ransac_px")):
        names[p0 + j] = f"last_action_{what} (bin centre in (-1, 1); 0 after a reset)"
    names[lay["new_sequence"]] = "new_sequence (1 on a trajectory's first frame)"
    names[lay["first_step"]] = "first_step (1 on the first step after a frontend reset)"
    if "frontend_state" in lay:
        f0, _ = lay["frontend_state"]
        for j, what in enumerate(("budget_load (s beta0 tau_hat K / B, clipped to [0, 4])",
                                  "detected / num_pts", "klt_lost / points handed to KLT",
                                  "ransac_rejected / points handed to KLT")):
            names[f0 + j] = f"prev_step_{what}"
    names = [n or f"obs[{i}]" for i, n in enumerate(names)]
    return ObsLayout(obs_dim=int(env_json["obs_dim"]), embed_offset=int(e0), embed_dim=int(e1 - e0),
                     names=tuple(names))


def load_deployable(run_dir: str | Path, image_dtype: str = "uint8"):
    """(DeployablePolicy, ObsLayout, env.json) of a run directory, on the CPU in eval mode."""
    run = Path(run_dir)
    model, env_json = load_run(run, device="cpu")
    encoder, enc_id = load_encoder(run / env_json.get("encoder_dir", "encoder"))
    layout = layout_from_env_json(env_json)
    deploy = DeployablePolicy(encoder, DeterministicActor(model.policy), layout, image_dtype).eval()
    for p in deploy.parameters():
        p.requires_grad_(False)  # inference only: traced outputs carry no autograd graph
    return deploy, layout, env_json


def _image_size(run: Path, height: int | None, width: int | None) -> tuple[int, int]:
    if height and width:
        return int(height), int(width)
    split = run / "split.json"
    if split.is_file():
        refs = json.loads(split.read_text())
        if refs:
            return int(height or refs[0]["height"]), int(width or refs[0]["width"])
    return int(height or 640), int(width or 640)


def export_run(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None, *,
               image_dtype: str = "uint8", height: int | None = None,
               width: int | None = None) -> dict[str, Any]:
    """``vo-rl export``: write a run's deployable policy and its spec, then check parity.

    Args:
        run_dir: a directory written by ``vo-rl train``.
        fmt: "onnx" or "torchscript".
        out_dir: output directory (default ``RUN_DIR/export``).
        image_dtype: "uint8" (divided by 255 in the graph) or "float32" (already in [0, 1]).
        height, width: example image size (default: the run's training frames); the ONNX graph
            accepts any size.

    Returns:
        ``{"model", "spec"}`` paths and ``max_abs_diff``: the largest action difference between
        the exported model and torch on fixed random inputs (also recorded in the spec).
    """
    check_format(fmt)
    if image_dtype not in IMAGE_DTYPES:
        raise UserError(f"--image-dtype {image_dtype!r} is not allowed; expected one of {list(IMAGE_DTYPES)}")
    run = Path(run_dir)
    if not run.is_dir():
        raise UserError(f"{run}: no such run directory; expected one written by `vo-rl train`")
    out = lock.check_output_dir(Path(out_dir) if out_dir else run / "export", "export directory (--out)",
                                create=False)
    with lock.writer_lock(out, "export directory"):
        return _export(run, fmt, out, image_dtype, height, width)


def _export(run: Path, fmt: str, out: Path, image_dtype: str, height: int | None,
            width: int | None) -> dict[str, Any]:
    deploy, layout, env_json = load_deployable(run, image_dtype)
    h, w = _image_size(run, height, width)
    env_cfg = env_json.get("env", {})
    extra = {"run": str(run.resolve()), "encoder_id": env_json.get("encoder_id"),
             "trained_s": (env_cfg.get("reward") or {}).get("s"),
             "updates_per_step": env_cfg.get("updates_per_step"),
             "count_scale": env_json.get("count_scale")}
    paths = export_policy(deploy, layout, fmt, out, h, w, image_dtype, extra)
    image, state = example_inputs(layout, h, w, image_dtype, seed=1)
    with torch.no_grad():
        ref = deploy(image, state)
    if fmt == "onnx":
        got = run_onnx(paths["model"], image.numpy(), state.numpy())
    else:
        with torch.no_grad():
            got = [t.numpy() for t in load_torchscript(paths["model"])(image, state)]
    diff = float(np.abs(got[0] - ref[0].numpy()).max())
    same_params = all(np.array_equal(g, r.numpy()) for g, r in zip(got[1:], ref[1:]))
    data = json.loads(paths["spec"].read_text())
    data["parity"] = {"max_abs_action_diff": diff, "same_params": bool(same_params)}
    write_spec(paths["spec"], data)
    return {"model": paths["model"], "spec": paths["spec"], "max_abs_diff": diff,
            "same_params": same_params}

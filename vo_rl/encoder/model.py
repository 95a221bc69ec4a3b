"""The frozen image encoder: a small CNN from a grey frame to a 128-d embedding, and its files.

Architecture (paper, "CNN Encoder Training"): three conv -> batch-norm -> ReLU blocks with
[16, 32, 64] output channels, kernels [7, 5, 3], stride 4 each (padding k // 2, so a 640x640 frame
gives 160 -> 40 -> 10 px maps). The input is the grey frame as float /255 in [0, 1], without
histogram equalisation.

The paper states the output is 128-d but not how 64 channels become 128 numbers. We concatenate
global average pooling and global max pooling of the last 64-channel map (64 + 64 = 128):
  * it is independent of the input size, so one encoder serves 640x640 TartanAirV2 frames and the
    64-128 px fixture frames of the tests, and any camera at deployment;
  * the average summarises how much texture/contrast the whole frame has (what the FAST threshold
    should follow), the maximum keeps the strongest local responses (a few sharp corners survive
    blur), so the two carry different information;
  * it adds no parameters, and both reductions export cleanly to ONNX/TorchScript.
A flattened fixed-size map would tie the encoder to one resolution; a learned 64 -> 128 linear
layer would add parameters the paper does not mention.

Inference is deterministic: :func:`embed_gray` runs the encoder in eval mode (batch-norm uses its
running statistics) under ``torch.no_grad`` in float32, one code path for the env and the cache.

Files of a saved encoder directory (``save_encoder``/``load_encoder``):
  * ``encoder.pt``   the ``state_dict`` (torch.save),
  * ``encoder.json`` ``{"encoder_id", "architecture", "input", "producer", "training"}``; the
    encoder id is the first 16 hex digits of the SHA-256 of the weights (see :func:`encoder_id`),
    so the same weights always get the same id and the cache key ``embed/<encoder id>/<regime>``
    can never pair embeddings with other weights.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from vo_data import atomic
from vo_data.errors import UserError
from vo_rl import __version__

EMBED_DIM = 128
CHANNELS = (16, 32, 64)
KERNELS = (7, 5, 3)
STRIDE = 4
ARCHITECTURE = {
    "channels": list(CHANNELS),
    "kernels": list(KERNELS),
    "stride": STRIDE,
    "padding": "kernel // 2",
    "block": "conv-batchnorm-relu",
    "pooling": "concat(global average, global max)",
    "embed_dim": EMBED_DIM,
}
INPUT_SPEC = "grey uint8 (H, W) -> float32 / 255 in [0, 1], no histogram equalisation"
WEIGHTS_FILE = "encoder.pt"
META_FILE = "encoder.json"


class ImageEncoder(nn.Module):
    """CNN: grey image batch (B, 1, H, W) float32 in [0, 1] -> embedding (B, 128) float32."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 1
        for c_out, k in zip(CHANNELS, KERNELS):
            layers += [nn.Conv2d(c_in, c_out, k, stride=STRIDE, padding=k // 2, bias=False),
                       nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
            c_in = c_out
        self.features = nn.Sequential(*layers)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Args: image (B, 1, H, W) float in [0, 1]. Returns (B, 128): [mean over HW, max over HW]."""
        fmap = self.features(image)
        return torch.cat([fmap.mean(dim=(2, 3)), fmap.amax(dim=(2, 3))], dim=1)


def gray_to_tensor(gray_u8: np.ndarray) -> torch.Tensor:
    """Grey frames (H, W) or (B, H, W) uint8 -> (B, 1, H, W) float32 in [0, 1] (x / 255)."""
    gray_u8 = np.asarray(gray_u8)
    if gray_u8.dtype != np.uint8 or gray_u8.ndim not in (2, 3):
        raise ValueError(f"expected grey uint8 (H, W) or (B, H, W), got {gray_u8.dtype} {gray_u8.shape}")
    if gray_u8.ndim == 2:
        gray_u8 = gray_u8[None]
    return torch.from_numpy(np.ascontiguousarray(gray_u8)).unsqueeze(1).float() / 255.0


def embed_gray(encoder: ImageEncoder, gray_u8: np.ndarray) -> np.ndarray:
    """Embed grey frames deterministically (eval mode, no grad, float32, one frame at a time).

    Frames go through the network one by one even when several are given: CPU convolutions may
    round differently for different batch sizes (we measured 1e-8 differences), and the env embeds
    single frames live, so the cache (``vo-rl embed``) must take the same path to hold identical
    numbers.

    Args:
        encoder: the (frozen) encoder; it is switched to eval mode.
        gray_u8: (H, W) or (B, H, W) uint8 frames.

    Returns:
        (B, 128) float32 embeddings (B = 1 for a single frame).
    """
    encoder.eval()
    x = gray_to_tensor(gray_u8)
    with torch.no_grad():
        out = [encoder(x[i:i + 1]) for i in range(x.shape[0])]
    return torch.cat(out, 0).numpy().astype(np.float32, copy=False)


def encoder_id(encoder: nn.Module) -> str:
    """First 16 hex digits of SHA-256 over the state_dict (sorted names, dtype, shape, raw bytes)."""
    h = hashlib.sha256()
    for name, tensor in sorted(encoder.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()[:16]


def freeze(encoder: ImageEncoder) -> ImageEncoder:
    """Eval mode and ``requires_grad = False`` on every parameter; returns the same module."""
    encoder.eval()
    for p in encoder.parameters():
        p.requires_grad_(False)
    return encoder


def save_encoder(encoder: ImageEncoder, out_dir: str | Path, training: dict[str, Any] | None = None) -> str:
    """Write ``encoder.pt`` + ``encoder.json`` into out_dir (created); returns the encoder id.

    The JSON is written last, through a temporary name, so a directory with ``encoder.json`` always
    holds complete weights.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    enc_id = encoder_id(encoder)
    state = {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()}
    with atomic.atomic_path(out / WEIGHTS_FILE) as tmp:
        torch.save(state, tmp)
    meta = {"encoder_id": enc_id, "architecture": ARCHITECTURE, "input": INPUT_SPEC,
            "producer": f"vo-adapt {__version__}", "training": training or {}}
    atomic.write_json(out / META_FILE, meta, indent=2, sort_keys=True)
    return enc_id


def read_encoder_meta(enc_dir: str | Path) -> dict[str, Any]:
    """The ``encoder.json`` of a saved encoder directory (UserError if missing or unreadable)."""
    path = Path(enc_dir) / META_FILE
    if not path.is_file():
        raise UserError(f"{enc_dir}: no {META_FILE}; expected a directory written by `vo-rl pretrain-encoder`")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None


def load_encoder(enc_dir: str | Path) -> tuple[ImageEncoder, str]:
    """Load a saved encoder, frozen (eval, no grad); returns (encoder, encoder id).

    Raises:
        UserError: files missing, or the weights do not hash to the id recorded in encoder.json.
    """
    meta = read_encoder_meta(enc_dir)
    weights = Path(enc_dir) / WEIGHTS_FILE
    if not weights.is_file():
        raise UserError(f"{enc_dir}: no {WEIGHTS_FILE}; expected a directory written by `vo-rl pretrain-encoder`")
    encoder = ImageEncoder()
    try:
        encoder.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    except (RuntimeError, KeyError) as e:
        raise UserError(f"{weights}: weights do not fit this encoder ({str(e).splitlines()[0]})") from None
    enc_id = encoder_id(encoder)
    if enc_id != meta.get("encoder_id"):
        raise UserError(f"{weights}: weights hash to {enc_id} but {META_FILE} says "
                        f"{meta.get('encoder_id')!r}; expected matching files")
    return freeze(encoder), enc_id

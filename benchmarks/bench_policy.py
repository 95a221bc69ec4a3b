"""Benchmark: batch-1 latency of the deployable policy (encoder + actor + action->parameters).

The paper reports about 100 us per inference on an embedded NVIDIA device. This script times the
exported graph (:class:`vo_rl.rl.export.DeployablePolicy`) at batch 1 on

* CPU, torch (eager, ``no_grad``) with 1 thread and with torch's default threads;
* CPU, onnxruntime (the ONNX export, 1 intra-op thread and the default);
* CUDA, torch (eager launches, synchronised after every call), when
  ``torch.cuda.is_available()``;

against floors measured in the same run with the same backend: a single conv layer (the
encoder's first: 1 -> 16 channels, 7x7, stride 4) and the encoder alone. It prints median and
p90 latency in us, the ratios to the floors, and peak memory (process max RSS; CUDA max
allocated). Weights are the paper's architecture, freshly initialised (latency does not depend
on their values) unless ``--run runs/NAME`` loads a trained one.

    .venv/bin/python benchmarks/bench_policy.py [--size 640] [--iters 100] [--run runs/NAME]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn


def _policy(run: str | None):
    """(DeployablePolicy, ObsLayout) from a run, or the paper's sizes with fresh weights."""
    from vo_rl.rl.export import DeployablePolicy, ObsLayout, load_deployable

    if run:
        deploy, layout, _ = load_deployable(run)
        return deploy, layout
    from gymnasium import spaces

    from vo_rl.rl import env as venv
    from vo_rl.encoder.model import ImageEncoder
    from vo_rl.rl.policy import DeterministicActor, PrivilegedCriticPolicy

    torch.manual_seed(0)
    policy = PrivilegedCriticPolicy(venv.observation_space(venv.EnvConfig()),
                                    spaces.Box(-1.0, 1.0, (3,), np.float32), lambda _: 1e-4)
    layout = ObsLayout(obs_dim=venv.OBS_DIM, embed_offset=venv.SLICE_EMBED.start)
    deploy = DeployablePolicy(ImageEncoder(), DeterministicActor(policy), layout, "uint8").eval()
    for p in deploy.parameters():
        p.requires_grad_(False)
    return deploy, layout


def _time(fns, iters: int, warmup: int, sync=None) -> list[tuple[float, float]]:
    """(median, p90) wall time in us of each fn(), timed in alternation so drift and the load of
    other processes hit floor and policy alike."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    if sync:
        sync()
    t: list[list[float]] = [[] for _ in fns]
    for _ in range(iters):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            if sync:
                sync()
            t[k].append(time.perf_counter() - t0)
    out = []
    for tk in t:
        t_us = np.asarray(tk) * 1e6
        out.append((float(np.median(t_us)), float(np.percentile(t_us, 90))))
    return out


class _ScaledEncoder(nn.Module):
    """The floor 'encoder alone': uint8 -> /255 -> encoder (what the policy does before the MLP)."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encoder(image.to(torch.float32) / 255.0)


def _row(name: str, med: float, p90: float, floors: dict[str, float]) -> str:
    ratios = "  ".join(f"{med / v:5.2f}x {k}" for k, v in floors.items())
    return f"  {name:<38s} {med:9.1f} us (p90 {p90:9.1f})   {ratios}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=640, help="Square image side in px (paper: 640).")
    ap.add_argument("--iters", type=int, default=100, help="Timed calls per measurement.")
    ap.add_argument("--warmup", type=int, default=10, help="Untimed calls first.")
    ap.add_argument("--run", default=None, help="A run directory of `vo-rl train` (default: fresh weights).")
    args = ap.parse_args()

    from vo_rl.rl.export import example_inputs, export_onnx

    deploy, layout = _policy(args.run)
    image, state = example_inputs(layout, args.size, args.size, "uint8")
    conv = nn.Conv2d(1, 16, 7, stride=4, padding=3, bias=False).eval()
    enc = _ScaledEncoder(deploy.encoder).eval()
    x_float = image.to(torch.float32) / 255.0
    default_threads = torch.get_num_threads()
    print(f"policy latency, batch 1, {args.size}x{args.size} uint8 image + {layout.state_dim}-d state; "
          f"torch {torch.__version__}, {args.iters} calls (median, p90)")
    results = {}

    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        with torch.no_grad():
            f_conv, f_enc, full = _time([lambda: conv(x_float), lambda: enc(image),
                                         lambda: deploy(image, state)], args.iters, args.warmup)
        floors = {"conv": f_conv[0], "encoder": f_enc[0]}
        print(f"CPU torch, {threads} thread(s):")
        print(_row("floor: one conv 1->16 7x7/4", *f_conv, {}))
        print(_row("floor: encoder alone", *f_enc, {"conv": f_conv[0]}))
        print(_row("encoder + actor + mapping", *full, floors))
        results[f"torch_cpu_{threads}t"] = full[0]
    torch.set_num_threads(default_threads)

    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(deploy, (image, state), Path(tmp) / "policy.onnx")
        conv_path = Path(tmp) / "conv.onnx"
        enc_path = Path(tmp) / "enc.onnx"
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(conv, (x_float,), str(conv_path), input_names=["x"], dynamo=False,
                              opset_version=17)
            torch.onnx.export(enc, (image,), str(enc_path), input_names=["image"], dynamo=False,
                              opset_version=17)
        img_np, state_np, x_np = image.numpy(), state.numpy(), x_float.numpy()
        for threads in sorted({1, 0}):
            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            mk = lambda p: ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])  # noqa: E731
            s_full, s_conv, s_enc = mk(path), mk(conv_path), mk(enc_path)
            f_conv, f_enc, full = _time([lambda: s_conv.run(None, {"x": x_np}),
                                         lambda: s_enc.run(None, {"image": img_np}),
                                         lambda: s_full.run(None, {"image": img_np, "state": state_np})],
                                        args.iters, args.warmup)
            label = "1 thread" if threads == 1 else "default threads"
            print(f"CPU onnxruntime {ort.__version__}, {label}:")
            print(_row("floor: one conv 1->16 7x7/4", *f_conv, {}))
            print(_row("floor: encoder alone", *f_enc, {"conv": f_conv[0]}))
            print(_row("encoder + actor + mapping", *full, {"conv": f_conv[0], "encoder": f_enc[0]}))
            results[f"ort_cpu_{threads}t"] = full[0]

    if torch.cuda.is_available():
        dev = torch.device("cuda")
        d_deploy, d_conv, d_enc = deploy.to(dev), conv.to(dev), enc.to(dev)
        d_image, d_state, d_x = image.to(dev), state.to(dev), x_float.to(dev)
        torch.backends.cudnn.benchmark = True
        torch.cuda.reset_peak_memory_stats()
        sync = torch.cuda.synchronize
        with torch.no_grad():
            f_conv, f_enc, full = _time([lambda: d_conv(d_x), lambda: d_enc(d_image),
                                         lambda: d_deploy(d_image, d_state)], args.iters, args.warmup, sync)
        print(f"CUDA torch ({torch.cuda.get_device_name(0)}), eager, synchronised per call:")
        print(_row("floor: one conv 1->16 7x7/4", *f_conv, {}))
        print(_row("floor: encoder alone", *f_enc, {"conv": f_conv[0]}))
        print(_row("encoder + actor + mapping", *full, {"conv": f_conv[0], "encoder": f_enc[0]}))
        print(f"  CUDA max allocated: {torch.cuda.max_memory_allocated() / 2**20:.1f} MiB")
        results["torch_cuda"] = full[0]
    else:
        print("CUDA: not available (torch.cuda.is_available() is False); skipped")

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    n_params = sum(p.numel() for p in deploy.parameters())
    print(f"parameters: {n_params} ({n_params * 4 / 2**20:.2f} MiB float32); peak RSS {rss:.0f} MiB")
    best = min(results, key=results.get)
    print(f"fastest: {best} {results[best]:.1f} us per call (paper: ~100 us on an embedded NVIDIA device)")


if __name__ == "__main__":
    main()

"""The peer of the GPU check: LeRobot's `pi05` (random weights) chunk latency and train step, as JSON.

    python benchmarks/pi05_speed.py --device cuda --output pi05_cuda.json          # the real shape
    python benchmarks/pi05_speed.py --device cpu --size tiny --output pi05_tiny.json

LeRobot's pi05 needs `transformers` (LeRobot's `pi` extra), which acot's locked venv does not hold: run it in an
environment that has it (benchmarks/gpu_check.sh installs it into a side directory). The setting is ACoT's:
2 cameras at 224, chunk 10, 10 denoising steps, 32 action dims, prompt tokens 200, bf16 on CUDA.
`--size tiny` shrinks the Gemma stacks to one layer and the images to 28 px, so the same code path runs on a CPU
(the check's dry run); its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def build(size: str, device: torch.device):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05 import modeling_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    resolution = (224, 224)
    if size == "tiny":  # one layer per stack; widths stay (the projector's 2048 is fixed in LeRobot)
        full = modeling_pi05.get_gemma_config

        def small(variant):
            c = full(variant)
            return modeling_pi05.GemmaConfig(width=c.width, depth=1, mlp_dim=256, num_heads=c.num_heads,
                                             num_kv_heads=c.num_kv_heads, head_dim=c.head_dim)  # fmt: skip

        modeling_pi05.get_gemma_config = small
        resolution = (28, 28)
    cameras = ("observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb")
    config = PI05Config(
        input_features={
            **{k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *resolution)) for k in cameras},
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(32,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))},
        chunk_size=10,
        n_action_steps=10,
        num_inference_steps=10,
        image_resolution=resolution,
        # tiny: the fixed 257k-token embeddings and SigLIP would hold ~10 GB of gradients and AdamW state
        train_expert_only=size == "tiny",
        freeze_vision_encoder=size == "tiny",
        dtype="bfloat16" if device.type == "cuda" else "float32",
        device=str(device),
    )
    policy = modeling_pi05.PI05Policy(config).to(device)
    return policy, config, cameras


def batch_of(config, cameras, n: int, device: torch.device) -> dict:
    h, w = config.image_resolution
    batch = {k: torch.rand(n, 3, h, w, device=device) for k in cameras}
    batch["observation.state"] = torch.rand(n, 32, device=device) * 2 - 1
    tokens = config.tokenizer_max_length
    batch["observation.language.tokens"] = torch.randint(3, 1000, (n, tokens), device=device)
    batch["observation.language.attention_mask"] = torch.arange(tokens, device=device)[None].expand(n, -1) < 48
    batch["action"] = torch.randn(n, config.chunk_size, 32, device=device)
    return batch


def timed(fn, device: torch.device, rounds: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(rounds):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        out.append((time.perf_counter() - start) * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--size", choices=("full", "tiny"), default="full")
    p.add_argument("--train-batch", type=int, default=8)
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--output", type=Path, required=True)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    start = time.perf_counter()
    policy, config, cameras = build(args.size, device)
    build_s = time.perf_counter() - start
    one = batch_of(config, cameras, 1, device)
    train = batch_of(config, cameras, args.train_batch, device)
    optimizer = torch.optim.AdamW([q for q in policy.parameters() if q.requires_grad], lr=1e-5)

    def chunk() -> None:
        with torch.no_grad():
            policy.predict_action_chunk(one)

    def step() -> None:
        policy.train()
        loss, _ = policy.forward(train)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    chunks = timed(chunk, device, args.rounds, args.warmup)
    steps = timed(step, device, max(3, args.rounds // 4), 1)
    result = {
        "model": "lerobot pi05 (random weights)",
        "size": args.size,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "dtype": config.dtype,
        "params": sum(q.numel() for q in policy.parameters()),
        "build_s": build_s,
        "chunk_ms": dict(zip(("p50", "p95"), map(float, np.percentile(chunks, [50, 95])))),
        "train_step_ms": {"batch": args.train_batch, "p50": float(np.percentile(steps, 50))},
        "peak_memory_gib": torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

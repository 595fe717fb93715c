"""Numerical parity of acot's ACoT-VLA with the official JAX code, at a small shape.

    .venv/bin/python benchmarks/parity_official.py --variant ear_iar --extractor downsample --seed 0 \
        --action-horizon 10 --ref-horizon 15 --action-dim 8 --output parity.json

1. The official side (benchmarks/parity_official_jax.py, in the JAX venv that scripts/jax_venv.sh creates and
   caches) builds the official model from ../shared/reference/acot-official/src, saves its parameters as an
   openpi orbax checkpoint and records its outputs on one batch.
2. Here, `acot.model.official.import_acot` converts that checkpoint (the same converter as
   `acot import-checkpoint`), with the switches that restore the official behaviour where acot deviates.
3. Both get the same images, masks, prompt tokens, state, targets, noise and flow time; every compared output
   is reported with its max absolute difference and its max difference relative to the official output's
   scale (max |acot - official| / max |official|). Pass: every relative difference <= --tolerance.

The default tolerance, 1e-4, is fp32 agreement: two fp32 implementations that order their sums differently
(XLA's fused einsums vs PyTorch's matmuls and SDPA) differ by ~1e-7 per operation, which a 6-layer, 2-flow,
10-step computation grows to ~1e-6 - 1e-5; a real mismatch (a transposed head, a missing mask, a wrong
constant) moves an output by 1e-2 or more. Exit 0 on pass, 1 on a mismatch, 2 when the harness cannot run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

DEFAULT_SRC = ROOT.parent / "shared" / "reference" / "acot-official" / "src"
EXTRACTORS = {"queries": "learnable_queries", "pooling": "attention_pooling", "downsample": "downsample"}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--model", choices=("acot", "pi05"), default="acot",
        help="acot: an ACoT-VLA checkpoint through `acot import-checkpoint`'s converter; pi05: openpi's pi0.5 "
        "through model.init into acot's baseline (which then is pi0.5)",
    )  # fmt: skip
    p.add_argument("--variant", choices=("baseline", "ear", "iar", "ear_iar"), default="ear_iar")
    p.add_argument("--extractor", choices=tuple(EXTRACTORS), default="downsample", help="with the IAR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-horizon", type=int, default=10)
    p.add_argument("--ref-horizon", type=int, default=15)
    p.add_argument("--action-dim", type=int, default=8)
    p.add_argument("--siglip", default="S/16", help="SigLIP variant of the official side (So400m/14 is full size)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--src", type=Path, default=DEFAULT_SRC, help="the official repository's src/ directory")
    p.add_argument("--jax-python", type=Path, help="the JAX venv's python (default: scripts/jax_venv.sh)")
    p.add_argument("--workdir", type=Path, help="keep the official side's files here (default: a temp dir)")
    p.add_argument("--tolerance", type=float, default=1e-4, help="max relative difference of every output")
    p.add_argument("--timeout", type=float, default=600, help="seconds for the official side")
    p.add_argument("--output", type=Path, help="write the result as JSON here too")
    p.add_argument(
        "--acot-defaults", action="store_true",
        help="compare acot's own defaults instead of the official-behaviour switches (a negative control: "
        "with the IAR, the padded prefix tokens it then leaves out must make the IAR features differ)",
    )  # fmt: skip
    return p.parse_args(argv)


def jax_python(explicit: Path | None) -> Path:
    """The JAX venv's interpreter, created (once, then cached) by scripts/jax_venv.sh."""
    if explicit is not None:
        return explicit
    result = subprocess.run(
        ["bash", str(ROOT / "scripts" / "jax_venv.sh")], capture_output=True, text=True, timeout=900
    )
    if result.returncode != 0:
        raise RuntimeError(f"scripts/jax_venv.sh failed:\n{result.stderr[-4000:]}")
    return Path(result.stdout.strip().splitlines()[-1])


def run_official(args: argparse.Namespace, workdir: Path) -> dict:
    if not (args.src / "openpi" / "models" / "acot_vla.py").is_file():
        raise FileNotFoundError(f"no official ACoT-VLA source at {args.src} (give --src <repo>/src)")
    command = [
        str(jax_python(args.jax_python)), str(ROOT / "benchmarks" / "parity_official_jax.py"),
        "--src", str(args.src), "--model", args.model, "--variant", args.variant, "--extractor", args.extractor,
        "--seed", str(args.seed), "--action-horizon", str(args.action_horizon),
        "--ref-horizon", str(args.ref_horizon), "--action-dim", str(args.action_dim),
        "--siglip", args.siglip, "--image-size", str(args.image_size), "--out", str(workdir),
    ]  # fmt: skip
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=true"}
    env.pop("PYTHONPATH", None)  # the project's packages must not leak into the JAX venv
    result = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout, env=env)
    if result.returncode != 0:
        raise RuntimeError(f"the official side failed:\n{result.stderr[-6000:]}")
    return json.loads((workdir / "meta.json").read_text())


def compare(ours: torch.Tensor, official: np.ndarray) -> dict[str, float]:
    a, b = ours.detach().double().numpy(), np.asarray(official, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shape {a.shape} vs official {b.shape}")
    diff = float(np.abs(a - b).max())
    scale = float(np.abs(b).max())
    return {"max_abs": diff, "max_rel": diff / scale if scale > 0 else diff, "scale": scale}


def acot_outputs(policy, cfg, io: dict[str, np.ndarray], meta: dict) -> dict[str, torch.Tensor]:
    """acot's side of every compared output, from the official side's recorded inputs and draws."""
    from acot.model.observation import Observation

    keys = meta["shapes"]["image_keys"]
    obs = Observation(
        images={k: torch.from_numpy(io[f"image.{k}"]).permute(0, 3, 1, 2).contiguous() for k in keys},
        image_masks={k: torch.from_numpy(io[f"image_mask.{k}"]) for k in keys},
        tokenized_prompt=torch.from_numpy(io["tokenized_prompt"]).long(),
        tokenized_prompt_mask=torch.from_numpy(io["tokenized_prompt_mask"]),
    )
    t = lambda name: torch.from_numpy(io[name])  # noqa: E731
    out: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        prefix, cache = policy.encode_prefix(obs)
        out["prefix_tokens"] = prefix.tokens
        # [L, b, g, T, d] -> official [L, b, T, g, d]; valid tokens, and padded ones where they are read
        keys, values = cache.keys.permute(0, 1, 3, 2, 4), cache.values.permute(0, 1, 3, 2, 4)
        official_keys, official_values = io.pop("prefix_keys"), io.pop("prefix_values")
        for part, where in (("", prefix.mask), ("_padded", ~prefix.mask)):
            if part and not cfg.reads_prefix_padding:
                continue
            out[f"prefix_keys{part}"], out[f"prefix_values{part}"] = keys[:, where], values[:, where]
            io[f"prefix_keys{part}"] = official_keys[:, where.numpy()]
            io[f"prefix_values{part}"] = official_values[:, where.numpy()]
        guides, _ = policy.read_prefix(prefix, cache, None)
        if policy.iar is not None:
            out["iar_features"] = guides["implicit"]
        time_, noise, actions = t("loss_time"), t("loss_noise"), t("actions")
        if policy.ear is not None:
            guides["explicit"] = policy.ear.guide(t("coarse_actions"))
        x_t = time_[:, None, None] * noise + (1 - time_[:, None, None]) * actions
        out["agp_tokens"], out["agp_cond"] = policy.action_stream(x_t, time_, guides)
        ear = policy.ear is not None
        losses = policy.compute_loss(
            obs, actions, t("coarse_actions") if ear else None,
            noise=noise, coarse_noise=t("loss_coarse_noise") if ear else None, time=time_,
        )  # fmt: skip
        out["loss_action_per_sample"] = losses["action_flow_per_sample"]
        if policy.ear is not None:
            out["loss_ear_per_sample"] = losses["ear_flow_per_sample"]
        out["loss_total"] = losses["loss"]
        sampled = policy.sample_actions(
            obs, action_steps=meta["shapes"]["steps"], ear_steps=meta["shapes"]["steps"],
            noise=t("sample_noise"), coarse_noise=t("sample_coarse_noise") if ear else None,
        )  # fmt: skip
        out["sample_actions"] = sampled["actions"]
        if policy.ear is not None:
            out["sample_coarse_actions"] = sampled["coarse_actions"]
    return out


def pi05_baseline(params_dir: Path, args: argparse.Namespace, meta: dict):
    """acot's baseline at the checkpoint's shape, initialised from openpi's pi0.5 the way `model.init` does."""
    from dataclasses import replace

    from acot.model.official import vision_config, with_official_behaviour
    from acot.model.orbax import OrbaxParams
    from acot.model.policy import ACoTPolicy
    from acot.model.presets import parity
    from acot.model.weights import init_from_pi05

    vision, image_size = vision_config(OrbaxParams(params_dir))
    cfg = replace(
        parity(), variant="baseline", action_dim=args.action_dim, state_dim=args.action_dim,
        action_horizon=args.action_horizon, vision=vision, image_size=image_size,
        max_token_len=meta["shapes"]["prompt_len"], image_keys=tuple(meta["shapes"]["image_keys"]),
    )  # fmt: skip
    if not args.acot_defaults:
        cfg = with_official_behaviour(cfg)
    policy = ACoTPolicy(cfg)
    return policy, cfg, init_from_pi05(policy, params_dir)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from acot.model.official import import_acot

    torch.manual_seed(args.seed)
    with tempfile.TemporaryDirectory(prefix="acot-parity-") as tmp:
        workdir = args.workdir or Path(tmp)
        start = time.perf_counter()
        try:
            meta = run_official(args, workdir)
        except (RuntimeError, FileNotFoundError, subprocess.TimeoutExpired) as e:
            print(f"parity: cannot run the official side: {e}", file=sys.stderr)
            return 2
        official_s = time.perf_counter() - start
        start = time.perf_counter()
        if args.model == "pi05":
            policy, cfg, report = pi05_baseline(workdir / "params", args, meta)
        else:
            policy, cfg, report = import_acot(
                str(workdir / "params"), action_horizon=args.action_horizon, ref_horizon=args.ref_horizon,
                max_token_len=meta["shapes"]["prompt_len"], image_keys=tuple(meta["shapes"]["image_keys"]),
                official_behaviour=not args.acot_defaults,
            )  # fmt: skip
        policy.eval()
        io = dict(np.load(workdir / "io.npz"))  # acot_outputs adds the official side's masked K/V
        ours = acot_outputs(policy, cfg, io, meta)
        acot_s = time.perf_counter() - start
    rows = {name: compare(value, io[name]) for name, value in ours.items()}
    passed = all(r["max_rel"] <= args.tolerance for r in rows.values())
    result = {
        "model": args.model,
        "variant": cfg.variant,
        "extractor": args.extractor if cfg.uses_iar else None,
        "seed": args.seed,
        "tolerance": args.tolerance,
        "passed": passed,
        "outputs": rows,
        "parameters": {"official": report.counts["official"], "acot": report.counts["acot"],
                       "official_unused": report.counts["unused_official"],
                       "official_unused_leaves": report.unused, "acot_only": report.missing + report.new},  # fmt: skip
        "official": {**meta, "randomised_zero_leaves": len(meta["randomised_zero_leaves"])},
        "switches": {"iar.mask_padding": cfg.iar.mask_padding, "flow.mask_padded_steps": cfg.flow.mask_padded_steps,
                     "flow.time_precision": cfg.flow.time_precision},
        "timings_s": {"official_side": round(official_s, 1), "acot_side": round(acot_s, 1)},
    }
    width = max(map(len, rows))
    name = "pi0.5 -> baseline" if args.model == "pi05" else cfg.variant
    print(f"parity {name}" + (f" ({args.extractor})" if cfg.uses_iar else "") + f", seed {args.seed}:")
    for name, r in rows.items():
        flag = "ok " if r["max_rel"] <= args.tolerance else "BAD"
        print(f"  {flag} {name:<{width}}  max_abs {r['max_abs']:.2e}  max_rel {r['max_rel']:.2e}")
    print(f"{'PASS' if passed else 'FAIL'} at relative tolerance {args.tolerance:g}")
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(result, indent=2))
    return 0 if passed else 1


if __name__ == "__main__":
    raise SystemExit(main())

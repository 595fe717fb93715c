"""The official side of the parity harness: runs in the JAX venv (scripts/jax_venv.sh), never in acot's.

    <jax venv>/bin/python benchmarks/parity_official_jax.py --src ../shared/reference/acot-official/src \
        --variant ear_iar --extractor downsample --out <dir>

Builds the official ACoT-VLA (AgibotTech/ACoT-VLA, imported unmodified from --src) at a small shape, gives the
parameters that start at zero random values (SigLIP's zero-initialised head, the RMSNorm scales, the adaRMS
modulation and the biases would otherwise hide whole paths from the comparison), and writes to --out:

- params/    the parameters as an orbax checkpoint in openpi's layout ({"params": <pure dict>}), which
             `acot import-checkpoint` reads, as it reads released openpi / ACoT-VLA checkpoints;
- io.npz     the inputs (images, masks, prompt tokens, state, targets, every noise and flow time the official
             functions draw from their keys) and the official outputs: prefix K/V per layer, IAR features, AGP
             guidance tokens, per-sample flow losses and the total, the sampled coarse trajectory and chunk;
- meta.json  shapes, versions and timings.

Small shapes are swaps made here, never edits of the official files: `gemma.get_config` returns the `dummy`
variant at depth 6 (the IAR groups layers by 3), SigLIP's hard-coded So400m/14 becomes --siglip, the image
resolution and the vocabulary shrink (both are module constants the official code reads at call time).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np

EXTRACTOR_FLAGS = {
    "queries": "query_based_implicit_extractor",
    "pooling": "attention_pooling_implicit_extractor",
    "downsample": "downsample_based_implicit_extractor",
}
VARIANT_FLAGS = {"baseline": (False, False), "ear": (True, False), "iar": (False, True), "ear_iar": (True, True)}
IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, required=True, help="the official repository's src/ directory")
    p.add_argument("--model", choices=("acot", "pi05"), default="acot",
                   help="ACoT-VLA, or openpi's pi0.5 (the checkpoint model.init reads; --variant is ignored)")
    p.add_argument("--variant", choices=tuple(VARIANT_FLAGS), default="ear_iar")
    p.add_argument("--extractor", choices=tuple(EXTRACTOR_FLAGS), default="downsample")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-horizon", type=int, default=10)
    p.add_argument("--ref-horizon", type=int, default=15)
    p.add_argument("--action-dim", type=int, default=8)
    p.add_argument("--depth", type=int, default=6, help="LLM / expert depth (a multiple of 3 with the IAR)")
    p.add_argument("--siglip", default="S/16", help="SigLIP variant in place of the hard-coded So400m/14")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--vocab", type=int, default=1024, help="token embedding rows in place of 257152")
    p.add_argument("--prompt-len", type=int, default=12)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=10, help="Euler steps of sample_actions")
    p.add_argument("--out", type=Path, required=True)
    return p.parse_args(argv)


def install_small_shapes(args: argparse.Namespace):
    """Swap the module-level choices the official code reads at call time; returns its modules."""
    sys.path.insert(0, str(args.src.resolve()))
    import openpi.models.gemma as gemma
    import openpi.models.model as model
    import openpi.models.siglip as siglip
    from openpi.models import acot_vla

    dummy = gemma.get_config("dummy")
    gemma.get_config = lambda variant: dataclasses.replace(dummy, depth=args.depth)
    gemma.PALIGEMMA_VOCAB_SIZE = args.vocab
    official_siglip = siglip.Module

    def small_siglip(num_classes=None, *, variant=None, **kw):
        return official_siglip(num_classes, variant=args.siglip, **kw)

    siglip.Module = small_siglip
    size = (args.image_size, args.image_size)
    model.IMAGE_RESOLUTION = size  # read by inputs_spec (the shapes the parameters are built for)
    model.preprocess_observation = functools.partial(model.preprocess_observation, image_resolution=size)
    return acot_vla, model


def randomise_zeros(state_dict: dict, rng: np.random.Generator, scale: float = 0.1) -> tuple[dict, list[str]]:
    """Leaves that are all zero after init get N(0, scale); the rest keep the official init."""
    from flax import traverse_util

    flat = traverse_util.flatten_dict(state_dict)
    changed = []
    for key, value in flat.items():
        array = np.asarray(value)
        if not array.any():
            flat[key] = (rng.standard_normal(array.shape) * scale).astype(array.dtype)
            changed.append("/".join(map(str, key)))
    return traverse_util.unflatten_dict(flat), changed


def inputs(args: argparse.Namespace, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A batch that exercises padding: sample 0 lacks its first camera (so its leading prefix positions are
    -1 officially), every prompt is padded at the end by a different amount."""
    b, s, t = args.batch, args.image_size, args.prompt_len
    data: dict[str, np.ndarray] = {}
    for i, key in enumerate(IMAGE_KEYS):
        data[f"image.{key}"] = rng.uniform(-1, 1, (b, s, s, 3)).astype(np.float32)
        mask = np.ones(b, bool)
        if i == 0:
            mask[0] = False
        data[f"image_mask.{key}"] = mask
    lengths = np.maximum(1, t - 1 - 3 * np.arange(b))
    data["tokenized_prompt"] = rng.integers(0, args.vocab, (b, t)).astype(np.int32)
    data["tokenized_prompt_mask"] = np.arange(t)[None, :] < lengths[:, None]
    data["state"] = rng.standard_normal((b, args.action_dim)).astype(np.float32)
    data["actions"] = rng.standard_normal((b, args.action_horizon, args.action_dim)).astype(np.float32)
    data["coarse_actions"] = rng.standard_normal((b, args.ref_horizon, args.action_dim)).astype(np.float32)
    return data


class _Recorder:
    """Wraps a module's __call__ to keep its outputs (the official velocities inside compute_loss)."""

    def __init__(self, module):
        self.outputs = []
        self.module, self.cls = module, type(module)
        recorder = self

        class Recording(type(module)):
            def __call__(self, *a, **kw):
                out = super().__call__(*a, **kw)
                recorder.outputs.append(np.asarray(out))
                return out

        module.__class__ = Recording

    def close(self) -> None:
        self.module.__class__ = self.cls  # sample_actions traces its loop: no recording there


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    acot_vla, model_lib = install_small_shapes(args)
    import einops
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp
    from flax import nnx
    from openpi.models.pi0 import make_attn_mask

    timings: dict[str, float] = {}
    ear, iar = VARIANT_FLAGS["baseline" if args.model == "pi05" else args.variant]
    shapes = {"dtype": "float32", "paligemma_variant": "dummy", "action_expert_variant": "dummy",
              "action_dim": args.action_dim, "action_horizon": args.action_horizon,
              "max_token_len": args.prompt_len, "pi05": True}  # fmt: skip
    if args.model == "pi05":
        from openpi.models.pi0 import Pi0Config

        config = Pi0Config(**shapes)
    else:
        flags = {flag: (iar and name == args.extractor) for name, flag in EXTRACTOR_FLAGS.items()}
        config = acot_vla.ACOTConfig(
            **shapes,
            coarse_action_expert_variant="dummy",
            coarse_action_horizon=args.ref_horizon,
            adopt_explicit_action_reasoner=ear,
            adopt_implicit_action_reasoner=iar,
            **flags,
        )
    pi05 = args.model == "pi05"
    start = time.perf_counter()
    model = config.create(jax.random.key(args.seed))
    graphdef, state = nnx.split(model)
    pure, randomised = randomise_zeros(state.to_pure_dict(), np.random.default_rng(args.seed))
    state.replace_by_pure_dict(jax.tree.map(jnp.asarray, pure))
    model = nnx.merge(graphdef, state)
    timings["create_s"] = time.perf_counter() - start

    args.out.mkdir(parents=True, exist_ok=True)
    params_dir = (args.out / "params").resolve()
    with ocp.PyTreeCheckpointer() as checkpointer:
        checkpointer.save(params_dir, {"params": jax.tree.map(np.asarray, pure)}, force=True)
    restored = model_lib.restore_params(params_dir, restore_type=np.ndarray)  # the official reader round-trips
    restored = model_lib.convert_str_keys_to_int(restored)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(a, b), restored, pure))

    data = inputs(args, np.random.default_rng(args.seed + 1))
    obs = model_lib.Observation.from_dict(
        {
            "image": {k: jnp.asarray(data[f"image.{k}"]) for k in IMAGE_KEYS},
            "image_mask": {k: jnp.asarray(data[f"image_mask.{k}"]) for k in IMAGE_KEYS},
            "state": jnp.asarray(data["state"]),
            "tokenized_prompt": jnp.asarray(data["tokenized_prompt"]),
            "tokenized_prompt_mask": jnp.asarray(data["tokenized_prompt_mask"]),
        }
    )
    actions, coarse = jnp.asarray(data["actions"]), jnp.asarray(data["coarse_actions"])
    out: dict[str, np.ndarray] = {}

    # The prefix pass, the IAR and AGP through the model's own methods, as compute_loss calls them.
    start = time.perf_counter()
    pre = model_lib.preprocess_observation(None, obs, train=False)
    prefix_tokens, prefix_mask, prefix_ar = model.embed_prefix(pre)
    positions = jnp.cumsum(prefix_mask, axis=1) - 1
    streams = [prefix_tokens, None] if pi05 else [prefix_tokens, None, None]  # pi0.5 has no coarse expert
    _, (keys, values) = model.PaliGemma.llm(streams, mask=make_attn_mask(prefix_mask, prefix_ar), positions=positions)
    out["prefix_tokens"], out["prefix_mask"] = np.asarray(prefix_tokens), np.asarray(prefix_mask)
    out["prefix_keys"], out["prefix_values"] = np.asarray(keys), np.asarray(values)  # [L, b, T, 1, d]
    implicit = None
    if iar:
        implicit = model.implicit_action_reasoner(
            einops.rearrange(keys, "L B T 1 D -> B L T D"), einops.rearrange(values, "L B T 1 D -> B L T D")
        )
        out["iar_features"] = np.asarray(implicit)  # [b, L, w]

    # compute_loss draws its noise and time from its key; the same draws, replayed here, go to acot.
    loss_key = jax.random.key(args.seed + 2)
    if pi05:
        _, action_key, time_key = jax.random.split(loss_key, 3)
    else:
        _, time_key, coarse_key, action_key = jax.random.split(loss_key, 4)
        out["loss_coarse_noise"] = np.asarray(jax.random.normal(coarse_key, coarse.shape))
    flow_time = jax.random.beta(time_key, 1.5, 1, actions.shape[:-2]) * 0.999 + 0.001
    noise = jax.random.normal(action_key, actions.shape)
    out["loss_time"], out["loss_noise"] = np.asarray(flow_time), np.asarray(noise)
    t = flow_time[:, None, None]
    x_t = t * noise + (1 - t) * actions
    if pi05:
        guidance, _, _, cond = model.embed_suffix(pre, x_t, flow_time)
    else:
        guidance, _, _, cond = model.embed_suffix(
            pre, x_t, flow_time, explicit_action_reason=coarse if ear else None,
            implicit_action_reason=implicit, suf_type="expert",
        )  # fmt: skip
    out["agp_tokens"], out["agp_cond"] = np.asarray(guidance), np.asarray(cond)  # [b, H, w], [b, w]
    timings["pieces_s"] = time.perf_counter() - start

    start = time.perf_counter()
    if pi05:  # its loss is per step: [b, H]
        per_step = np.asarray(model.compute_loss(loss_key, obs, actions))
        out["loss_action_per_sample"], out["loss_total"] = per_step.mean(axis=1), per_step.mean()
    else:
        action_velocity = _Recorder(model.action_out_proj)
        coarse_velocity = _Recorder(model.coarse_action_out_proj) if ear else None
        out["loss_total"] = np.asarray(model.compute_loss(loss_key, obs, actions, coarse))
        for recorder in (action_velocity, coarse_velocity):
            if recorder is not None:
                recorder.close()
        (v_action,) = action_velocity.outputs
        out["loss_action_per_sample"] = np.square(np.asarray(noise - actions) - v_action).mean(axis=(1, 2))
        if ear:
            (v_coarse,) = coarse_velocity.outputs
            u_coarse = out["loss_coarse_noise"] - np.asarray(coarse)
            out["loss_ear_per_sample"] = np.square(u_coarse - v_coarse).mean(axis=(1, 2))
        recomputed = out["loss_action_per_sample"].mean() + (out["loss_ear_per_sample"].mean() if ear else 0.0)
        assert np.isclose(recomputed, out["loss_total"], rtol=1e-5), "replayed draws differ from compute_loss's"
    timings["compute_loss_s"] = time.perf_counter() - start

    start = time.perf_counter()
    sample_key = jax.random.key(args.seed + 3)
    if pi05:
        out["sample_noise"] = np.asarray(jax.random.normal(sample_key, actions.shape))
    else:
        ref_key, expert_key = jax.random.split(sample_key, 2)
        coarse_shape = (args.batch, args.ref_horizon, args.action_dim)
        out["sample_coarse_noise"] = np.asarray(jax.random.normal(ref_key, coarse_shape))
        out["sample_noise"] = np.asarray(jax.random.normal(expert_key, actions.shape))
    sampled = model.sample_actions(sample_key, obs, num_steps=args.steps)
    timings["sample_actions_s"] = time.perf_counter() - start
    out["sample_actions"] = np.asarray(sampled if pi05 else sampled["actions"])
    if ear:
        out["sample_coarse_actions"] = np.asarray(sampled["coarse_actions"])

    np.savez(args.out / "io.npz", **data, **out)
    meta = {
        "model": args.model,
        "variant": "baseline" if pi05 else args.variant,
        "extractor": args.extractor if iar else None,
        "seed": args.seed,
        "shapes": {
            "action_horizon": args.action_horizon, "ref_horizon": args.ref_horizon,
            "action_dim": args.action_dim, "depth": args.depth, "siglip": args.siglip,
            "image_size": args.image_size, "vocab": args.vocab, "prompt_len": args.prompt_len,
            "batch": args.batch, "steps": args.steps, "image_keys": list(IMAGE_KEYS),
        },
        "parameters": int(sum(np.asarray(v).size for v in jax.tree.leaves(pure))),
        "randomised_zero_leaves": randomised,
        "versions": {"jax": jax.__version__, "flax": __import__("flax").__version__, "numpy": np.__version__},
        "timings": timings,
    }
    (args.out / "meta.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps({"out": str(args.out), "timings": timings, "parameters": meta["parameters"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

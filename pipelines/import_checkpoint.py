"""Import an openpi-layout JAX checkpoint (orbax `params/`): `acot import-checkpoint <params dir> --output <dir>`.

    acot import-checkpoint ckpts/acot_libero/30000/params --output runs/libero/policy --ref-horizon 15
    acot import-checkpoint ckpts/pi05_base/params --output runs/pi05-check --kind pi05 --preset full

- An ACoT-VLA checkpoint (three experts) becomes an acot policy directory with every tensor mapped (the
  converter of acot/model/official.py, which the parity harness checks against the official model), its
  ModelConfig read from the parameter shapes and from the options below (horizons, prompt length, cameras are
  not in the parameters), and the official-behaviour switches on unless --acot-behaviour. Normalisation
  statistics come from openpi's norm_stats.json (--norm-stats, or the one under <step>/assets/).
- A pi0 / pi0.5 checkpoint is what `model.init` reads as it is: this checks the mapping onto the model of
  --preset / --variant and writes the report `model.init` would write (init_report.json) to --output.

Unknown, missing and mis-shaped tensors are errors naming them; --allow missing,unexpected,shape_mismatch
accepts a deliberate gap. Tensors are read one at a time (a scanned stack one layer at a time); bfloat16
checkpoints load into a float32 (default) or bfloat16 (--dtype) model.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

RAW_ARGS = True  # argparse options, not Hydra overrides
log = logging.getLogger(__name__)


def parser() -> argparse.ArgumentParser:
    from acot.model.config import ModelConfig
    from acot.model.official import ALLOWANCES, OFFICIAL_IMAGE_KEYS

    p = argparse.ArgumentParser(prog="acot import-checkpoint", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path, help="an orbax params/ directory (or the step directory holding it)")
    p.add_argument("--output", type=Path, required=True, help="the policy directory (or, pi05: report) to write")
    p.add_argument("--kind", choices=("auto", "acot", "pi05"), default="auto",
                   help="auto: ACoT-VLA if the checkpoint has three experts, else pi0 / pi0.5")  # fmt: skip
    p.add_argument("--action-horizon", type=int, default=ModelConfig.action_horizon, help="H of its training config")
    p.add_argument("--ref-horizon", type=int, default=ModelConfig.ref_horizon, help="H_ref (coarse_action_horizon)")
    p.add_argument("--max-token-len", type=int, default=200, help="the prompt length it was trained with")
    p.add_argument("--image-keys", default=",".join(OFFICIAL_IMAGE_KEYS),
                   help="camera names in the official model's order, comma-separated")  # fmt: skip
    p.add_argument("--tokenizer", help="PaliGemma's sentencepiece tokenizer.model (local path)")
    p.add_argument("--norm-stats", type=Path, help="openpi's norm_stats.json (default: <step>/assets/*/)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    p.add_argument("--allow", default="", help=f"comma-separated gaps to accept: {', '.join(ALLOWANCES)}")
    p.add_argument("--acot-behaviour", action="store_true",
                   help="acot's defaults instead of the official computation (iar.mask_padding, "
                   "flow.mask_padded_steps, flow.time_precision; docs/model.md)")  # fmt: skip
    p.add_argument("--preset", default="full", help="pi05: the model preset model.init would fill")
    p.add_argument("--variant", default="ear_iar", help="pi05: the variant model.init would fill")
    p.add_argument("--action-dim", type=int, help="pi05: the model's action_dim (default: the preset's)")
    return p


def run_overrides(args: list[str]) -> int:
    opts = parser().parse_args(args)
    from acot.model.orbax import OrbaxParams, is_orbax_checkpoint

    if not is_orbax_checkpoint(opts.checkpoint):
        raise ValueError(f"{opts.checkpoint} is not an orbax params checkpoint (no _METADATA there or in params/)")
    allow = tuple(a for a in opts.allow.split(",") if a)
    params = OrbaxParams(opts.checkpoint)
    kind = opts.kind
    if kind == "auto":
        kind = "acot" if ("PaliGemma", "llm", "layers", "attn", "q_einsum_2", "w") in params else "pi05"
    if kind == "pi05":
        return _check_pi05(opts, allow)
    return _import_acot(opts, params, allow)


def _import_acot(opts: argparse.Namespace, params, allow: tuple[str, ...]) -> int:
    import torch

    from acot.model.official import import_acot
    from acot.model.weights import save_policy

    model, cfg, report = import_acot(
        str(params.path), allow=allow, dtype=getattr(torch, opts.dtype),
        action_horizon=opts.action_horizon, ref_horizon=opts.ref_horizon, max_token_len=opts.max_token_len,
        image_keys=tuple(k for k in opts.image_keys.split(",") if k), tokenizer_path=opts.tokenizer,
        official_behaviour=not opts.acot_behaviour,
    )  # fmt: skip
    stats_path = opts.norm_stats or _find_norm_stats(params.path)
    stats = openpi_norm_stats(stats_path) if stats_path else {}
    if not stats:
        log.warning("no norm_stats.json given or found: the policy carries no normalisation statistics; "
                    "give --norm-stats (openpi's assets/<id>/norm_stats.json) before serving it")  # fmt: skip
    save_policy(opts.output, model, cfg, stats)
    (opts.output / "import_report.json").write_text(
        json.dumps({"checkpoint": str(params.path), "norm_stats": str(stats_path) if stats_path else None,
                    **report.as_dict()}, indent=2)  # fmt: skip
    )
    print(f"{report.summary()}\nwrote the {cfg.variant} policy to {opts.output}")
    return 0


def _check_pi05(opts: argparse.Namespace, allow: tuple[str, ...]) -> int:
    import dataclasses

    import torch

    from acot.model.policy import ACoTPolicy
    from acot.model.presets import get_preset
    from acot.model.weights import init_from_pi05

    cfg = dataclasses.replace(get_preset(opts.preset), variant=opts.variant)
    if opts.action_dim is not None:
        cfg = dataclasses.replace(cfg, action_dim=opts.action_dim)
    with torch.device("meta"):
        report = init_from_pi05(ACoTPolicy(cfg), opts.checkpoint, allow, check_only=True)
    opts.output.mkdir(parents=True, exist_ok=True)
    path = opts.output / "init_report.json"
    path.write_text(json.dumps({"checkpoint": str(opts.checkpoint), **report.as_dict()}, indent=2))
    print(f"{report.summary()}\nwrote {path}; train from it with model.init={opts.checkpoint}")
    return 0


def _find_norm_stats(params_dir: Path) -> Path | None:
    found = sorted(params_dir.parent.glob("assets/*/norm_stats.json"))
    if len(found) > 1:
        raise ValueError(f"several norm_stats.json under {params_dir.parent}/assets: choose one with --norm-stats")
    return found[0] if found else None


def openpi_norm_stats(path: Path) -> dict:
    """openpi's {"norm_stats": {"state": {...}, "actions": {...}}} -> acot's statistics. The coarse trajectory
    is a subsample of the same actions: it takes the action statistics unless the file has its own."""
    data = json.loads(Path(path).read_text())
    stats = data.get("norm_stats", data)
    missing = [k for k in ("state", "actions") if k not in stats]
    if missing:
        raise ValueError(f"{path}: no {missing} statistics (openpi's norm_stats.json has state and actions)")
    out = {k: {n: v for n, v in stats[k].items() if n in ("mean", "std", "q01", "q99")} for k in ("state", "actions")}
    out["coarse_actions"] = dict(stats.get("coarse_actions", out["actions"]))
    return out

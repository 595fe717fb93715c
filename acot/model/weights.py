"""Checkpoints: our policy directories, and initialisation from a LeRobot PyTorch pi0.5 checkpoint.

A policy directory holds `model.safetensors` (weights), `config.json` (the full ModelConfig) and
`norm_stats.json`; it is written to a temporary sibling and renamed into place, and loading never unpickles.

pi0.5 mapping (LeRobot `PI05Policy` safetensors layout, an optional leading `model.` is accepted):
    paligemma_with_expert.paligemma.model.vision_tower.vision_model.*  -> vlm.vision.*
    paligemma_with_expert.paligemma.model.multi_modal_projector.linear -> vlm.projector
    paligemma_with_expert.paligemma.model.language_model.embed_tokens  -> vlm.embedder
    paligemma_with_expert.paligemma.model.language_model.{layers,norm} -> decoder.experts.llm.*
    paligemma_with_expert.gemma_expert.model.{layers,norm}             -> decoder.experts.{action,ear}.*
    action_{in,out}_proj, time_mlp_{in,out}                            -> action_head.* and ear.head.*
The pi0.5 action expert thus initialises both our experts, and its projections / time MLP also the EAR's
coarse counterparts. New glue (IAR, AGP, the conditioning extension and its keypoint net, the continuous-state
projection) keeps its N(0, 0.02) init. `acot train` calls `init_from_pi05` when the model config names a
checkpoint (`model.init`, acot/train/loop.py) and records the mapping report with the run.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Collection
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from acot.model.config import ModelConfig, model_config_from_dict, model_config_to_dict

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORM_STATS_FILE = "norm_stats.json"
# 2: the conditioning extension (model.conditioning) replaced model.aux and the vision keypoint options
FORMAT_VERSION = 2

# ---------------------------------------------------------------------------------------------------------
# Our policy directories
# ---------------------------------------------------------------------------------------------------------


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_policy(
    directory: str | Path, model: nn.Module, cfg: ModelConfig, norm_stats: dict | None = None
) -> Path:
    """Write the policy directory atomically (replacing an existing one) and return its path."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format": "pt"})
        (tmp / CONFIG_FILE).write_text(
            json.dumps({"format_version": FORMAT_VERSION, "model": model_config_to_dict(cfg)}, indent=2)
        )
        (tmp / NORM_STATS_FILE).write_text(json.dumps(_jsonable(norm_stats or {}), indent=2))
        if directory.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old-", dir=directory.parent))
            os.replace(directory, old / directory.name)
            os.replace(tmp, directory)
            shutil.rmtree(old)
        else:
            os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def load_policy_config(directory: str | Path) -> ModelConfig:
    """The ModelConfig of a policy directory, without its weights."""
    directory = Path(directory)
    for name in (WEIGHTS_FILE, CONFIG_FILE, NORM_STATS_FILE):
        if not (directory / name).is_file():
            raise FileNotFoundError(
                f"{directory} is not a policy directory: {name} is missing (see save_policy)."
            )
    meta = json.loads((directory / CONFIG_FILE).read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{directory / CONFIG_FILE}: unsupported format_version {meta.get('format_version')!r} (this acot "
            f"writes {FORMAT_VERSION}); load it with the acot version that trained it, or retrain."
        )
    return model_config_from_dict(meta["model"])


def load_policy(
    directory: str | Path, device: str | torch.device = "cpu"
) -> tuple[nn.Module, ModelConfig, dict]:
    """-> (ACoTPolicy with the saved weights, its ModelConfig, norm stats as plain JSON data)."""
    from acot.model.policy import ACoTPolicy

    directory = Path(directory)
    cfg = load_policy_config(directory)
    with torch.device("meta"):  # no random init of weights about to be overwritten
        model = ACoTPolicy(cfg)
    state = load_file(str(directory / WEIGHTS_FILE), device=str(device))
    model.load_state_dict(state, strict=True, assign=True)
    norm_stats = json.loads((directory / NORM_STATS_FILE).read_text())
    return model, cfg, norm_stats


# ---------------------------------------------------------------------------------------------------------
# pi0.5 initialisation
# ---------------------------------------------------------------------------------------------------------

_PALIGEMMA = "paligemma_with_expert.paligemma.model."
_EXPERT = "paligemma_with_expert.gemma_expert.model."
_VISION = _PALIGEMMA + "vision_tower.vision_model."

# checkpoint key prefix -> our key prefixes (every one present in the model receives the tensor)
PI05_RULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    (_VISION + "embeddings.patch_embedding.", ("vlm.vision.patch_embedding.",)),
    (_VISION + "embeddings.position_embedding.", ("vlm.vision.position_embedding.",)),
    (_VISION + "encoder.layers.", ("vlm.vision.layers.",)),
    (_VISION + "post_layernorm.", ("vlm.vision.post_layernorm.",)),
    (_PALIGEMMA + "multi_modal_projector.linear.", ("vlm.projector.",)),
    (_PALIGEMMA + "language_model.embed_tokens.", ("vlm.embedder.",)),
    (_PALIGEMMA + "language_model.layers.", ("decoder.experts.llm.layers.",)),
    (_PALIGEMMA + "language_model.norm.", ("decoder.experts.llm.norm.",)),
    (_EXPERT + "layers.", ("decoder.experts.action.layers.", "decoder.experts.ear.layers.")),
    (_EXPERT + "norm.", ("decoder.experts.action.norm.", "decoder.experts.ear.norm.")),
    ("action_in_proj.", ("action_head.in_proj.", "ear.head.in_proj.")),
    ("action_out_proj.", ("action_head.out_proj.", "ear.head.out_proj.")),
    ("time_mlp_in.", ("action_head.time_mlp_in.", "ear.head.time_mlp_in.")),
    ("time_mlp_out.", ("action_head.time_mlp_out.", "ear.head.time_mlp_out.")),
)
# older openpi exports name the pi0.5 time MLP action_time_mlp_*
PI05_ALIASES = {"action_time_mlp_in.": "time_mlp_in.", "action_time_mlp_out.": "time_mlp_out."}
# the LM heads are unused by a policy (PaliGemma's is tied to embed_tokens, used if embed_tokens is absent)
_PALIGEMMA_LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"
PI05_IGNORED = (_PALIGEMMA_LM_HEAD, "paligemma_with_expert.gemma_expert.lm_head.weight")
# our modules that pi0.5 does not have
NEW_PREFIXES = ("iar.", "guidance.", "conditioning.", "vlm.state_proj.", "vlm.vision.keypoints.")


@dataclass
class Pi05LoadReport:
    loaded: list[str] = field(default_factory=list)  # our parameters filled from the checkpoint
    missing: list[str] = field(default_factory=list)  # ours, expected from pi0.5, absent there
    unexpected: list[str] = field(default_factory=list)  # checkpoint keys with no destination
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(
        default_factory=list
    )  # ours, ckpt, our
    new: list[str] = field(default_factory=list)  # glue kept at N(0, 0.02)
    ignored: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Counts and names, JSON-ready (what `acot train` records in metrics.json and MLflow)."""
        lists = asdict(self)
        return {"counts": {k: len(v) for k, v in lists.items()}, **lists}

    def summary(self, limit: int = 8) -> str:
        def head(items: list) -> str:
            more = f" ... (+{len(items) - limit})" if len(items) > limit else ""
            return ", ".join(str(i) for i in items[:limit]) + more

        lines = [f"mapped {len(self.loaded)} parameters, new {len(self.new)}, ignored {len(self.ignored)}"]
        for name in ("missing", "unexpected", "mismatched"):
            items = getattr(self, name)
            if items:
                lines.append(f"{name} ({len(items)}): {head(items)}")
        return "\n".join(lines)


def _canonical(key: str) -> str:
    key = key.removeprefix("model.")
    for old, new in PI05_ALIASES.items():
        if key.startswith(old):
            return new + key[len(old) :]
    return key


def _destinations(key: str, ours: dict[str, torch.Tensor]) -> list[str] | None:
    """Our parameter names for a canonical checkpoint key; None if no rule covers it."""
    for src, dsts in PI05_RULES:
        if key.startswith(src):
            return [d + key[len(src) :] for d in dsts if d + key[len(src) :] in ours]
    return None


@torch.no_grad()
def init_from_pi05(
    model: nn.Module, path: str | Path, allow: Collection[str] = (), check_only: bool = False
) -> Pi05LoadReport:
    """Copy a pi0.5 checkpoint (`model.safetensors` file or a directory holding one; or openpi's JAX pi0 /
    pi0.5 orbax `params/` directory, acot/model/official.py) into `model`.

    Strict by default: our parameters the checkpoint lacks raise unless `allow` has "missing", checkpoint keys
    with no destination unless "unexpected", shape mismatches (e.g. a different action_dim or image size)
    unless "shape_mismatch" (ModelConfig.init_allow); nothing is written when it raises, nor with
    ``check_only`` (the mapping from the file's header alone; the model may be on the meta device). The file is
    memory-mapped and read tensor by tensor. Skipped parameters keep their current initialisation.
    """
    from acot.model.orbax import is_orbax_checkpoint

    path = Path(path).expanduser()
    if is_orbax_checkpoint(path):  # openpi's own JAX pi0 / pi0.5 (acot/model/official.py)
        from acot.model.official import init_from_openpi

        report = init_from_openpi(model, str(path), allow, check_only)
    else:
        report = _init_from_lerobot_pi05(model, path, allow, check_only)
    if not check_only and getattr(model, "cfg", None) is not None and model.cfg.init_glue == "official":
        from acot.model.official import official_glue_init

        official_glue_init(model)
    return report


def _init_from_lerobot_pi05(
    model: nn.Module, path: Path, allow: Collection[str], check_only: bool
) -> Pi05LoadReport:
    """LeRobot's PyTorch pi05 (model.safetensors), by the PI05_RULES prefixes."""
    if path.is_dir():
        path = path / WEIGHTS_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"no pi0.5 checkpoint at {str(path)!r}: give LeRobot's pi05 model.safetensors or openpi's orbax "
            "params/ directory."
        )
    ours = dict(model.named_parameters())
    report = Pi05LoadReport(new=[n for n in ours if n.startswith(NEW_PREFIXES)])
    plan: list[tuple[str, list[str]]] = []  # checkpoint key -> destinations
    with safe_open(str(path), framework="pt") as f:
        keys = {_canonical(k): k for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
        embed = _PALIGEMMA + "language_model.embed_tokens.weight"
        if embed not in keys and _PALIGEMMA_LM_HEAD in keys:
            keys[embed] = keys.pop(_PALIGEMMA_LM_HEAD)
        for key, raw in sorted(keys.items()):
            if key in PI05_IGNORED:
                report.ignored.append(raw)
                continue
            dsts = _destinations(key, ours)
            if not dsts:
                report.unexpected.append(raw)
                continue
            shape = tuple(f.get_slice(raw).get_shape())
            good = []
            for dst in dsts:
                if tuple(ours[dst].shape) == shape:
                    good.append(dst)
                else:
                    report.mismatched.append((dst, shape, tuple(ours[dst].shape)))
            if good:
                plan.append((raw, good))
                report.loaded.extend(good)
        covered = set(report.loaded) | {m[0] for m in report.mismatched}
        report.missing = [n for n in ours if n not in covered and not n.startswith(NEW_PREFIXES)]
        faults = {
            "missing": report.missing,
            "unexpected": report.unexpected,
            "shape_mismatch": report.mismatched,
        }
        refused = [name for name, items in faults.items() if items and name not in allow]
        if refused:
            raise ValueError(
                f"pi0.5 checkpoint {path} does not match the model ({', '.join(refused)}):\n{report.summary()}\n"
                "Match the preset to pi0.5 (widths, depth, image_size, action_dim), or allow it explicitly: "
                f"model.init_allow=[{','.join(refused)}] loads what matches."
            )
        for raw, dsts in [] if check_only else plan:
            tensor = f.get_tensor(raw)
            for dst in dsts:
                ours[dst].copy_(tensor.to(ours[dst].dtype))
    return report

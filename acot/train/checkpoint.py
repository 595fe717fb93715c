"""Training checkpoints: pickle-free, atomic, keep-last-k, resumable with any number of workers.

One directory per checkpoint, ``<run>/checkpoints/step_000500/``:

    model.safetensors       full (unsharded) policy weights
    ema.safetensors         EMA of the trainable weights
    optimizer.safetensors   AdamW moments by parameter name, + optimizer.json (param groups, scalar steps)
    rng_rank<r>.safetensors torch/numpy/python RNG state of every rank
    state.json              step, scheduler state, counters (resumes, samples), resolved config
    norm_stats.json         the normalisation statistics the run trained with

It is written under ``step_000500.tmp`` and renamed when complete, so ``latest_checkpoint`` never returns a
partial one (a crash mid-write leaves only a ``.tmp`` directory, removed by the next save). State dicts go
through ``torch.distributed.checkpoint.state_dict`` with full state dicts, so the same files load into a plain
module, DDP or FSDP2 and into a different world size.
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import nn
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from acot.train.ema import EMA

PREFIX = "step_"
_FULL = StateDictOptions(full_state_dict=True, cpu_offload=True)


def checkpoint_dirs(directory: Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    if not Path(directory).is_dir():
        return []
    done = [
        p for p in Path(directory).iterdir() if p.name.startswith(PREFIX) and p.name[len(PREFIX) :].isdigit()
    ]
    return sorted(done, key=lambda p: int(p.name[len(PREFIX) :]))


def latest_checkpoint(directory: Path) -> Path | None:
    dirs = [p for p in checkpoint_dirs(directory) if (p / "state.json").is_file()]
    return dirs[-1] if dirs else None


def _rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def _barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


def _flatten_optimizer(osd: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {}
    for name, entry in osd["state"].items():
        for field, value in entry.items():
            tensors[f"{name}::{field}"] = torch.as_tensor(value).contiguous()
    return tensors, {"param_groups": osd["param_groups"]}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        name, field = key.rsplit("::", 1)
        state.setdefault(name, {})[field] = value
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def _rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        tensors["cuda"] = torch.cuda.get_rng_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    meta = {
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    return tensors, meta


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["torch"])
    if "cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["cuda"])
    kind, keys, *rest = meta["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(
    directory: Path,
    step: int,
    *,
    policy: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ema: EMA | None,
    norm_stats: dict,
    config: dict[str, Any],
    counters: dict[str, Any],
    keep_last: int,
) -> Path:
    """Collective: every rank calls it (state dicts are gathered); rank 0 writes all but its own RNG file."""
    directory = Path(directory)
    final = directory / f"{PREFIX}{step:06d}"
    tmp = final.with_name(final.name + ".tmp")
    model_sd = get_model_state_dict(policy, options=_FULL)
    optim_sd = get_optimizer_state_dict(policy, optimizer, options=_FULL)
    ema_sd = ema.state_dict() if ema is not None else None
    rank = _rank()
    if rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    _barrier()
    rng_tensors, rng_meta = _rng_state()
    save_file(rng_tensors, tmp / f"rng_rank{rank}.safetensors", metadata={"state": json.dumps(rng_meta)})
    if rank == 0:
        save_file({k: v.contiguous() for k, v in model_sd.items()}, tmp / "model.safetensors")
        if ema_sd is not None:
            save_file(ema_sd, tmp / "ema.safetensors")
        tensors, meta = _flatten_optimizer(optim_sd)
        save_file(tensors, tmp / "optimizer.safetensors")
        (tmp / "optimizer.json").write_text(json.dumps(meta))
        (tmp / "norm_stats.json").write_text(json.dumps(_plain(norm_stats)))
        state = {"step": step, "scheduler": scheduler.state_dict(), "counters": counters, "config": config}
        (tmp / "state.json").write_text(json.dumps(state, indent=2))
    _barrier()
    if rank == 0:
        if final.exists():  # a re-save of the same step (e.g. the end of an already finished run)
            shutil.rmtree(final)
        tmp.rename(final)
        for old in checkpoint_dirs(directory)[:-keep_last]:
            shutil.rmtree(old)
    _barrier()
    return final


def read_checkpoint_config(path: Path) -> dict[str, Any]:
    """The resolved config a checkpoint was written with (without loading its tensors)."""
    return json.loads((Path(path) / "state.json").read_text())["config"]


def load_checkpoint(
    path: Path,
    *,
    policy: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ema: EMA | None,
) -> dict[str, Any]:
    """Restore everything in place (every rank reads the files); returns state.json."""
    path = Path(path)
    state = json.loads((path / "state.json").read_text())
    set_model_state_dict(
        policy, load_file(path / "model.safetensors"), options=StateDictOptions(full_state_dict=True)
    )
    osd = _unflatten_optimizer(
        load_file(path / "optimizer.safetensors"), json.loads((path / "optimizer.json").read_text())
    )
    set_optimizer_state_dict(policy, optimizer, osd, options=StateDictOptions(full_state_dict=True))
    scheduler.load_state_dict(state["scheduler"])
    if ema is not None:
        ema.load_state_dict(load_file(path / "ema.safetensors"))
    rng_file = path / f"rng_rank{_rank()}.safetensors"
    if rng_file.is_file():  # absent when resuming with more workers than the run had
        from safetensors import safe_open

        with safe_open(rng_file, "pt") as f:
            meta = json.loads(f.metadata()["state"])
        _set_rng_state(load_file(rng_file), meta)
    return state


def export_weights(path: Path) -> dict[str, torch.Tensor]:
    """The weights to deploy from a checkpoint: the model's, with every EMA-tracked weight replaced by its EMA."""
    weights = load_file(Path(path) / "model.safetensors")
    ema_file = Path(path) / "ema.safetensors"
    if ema_file.is_file():
        for name, value in load_file(ema_file).items():
            weights[name] = value.to(weights[name].dtype)
    return weights


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj

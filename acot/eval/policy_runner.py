"""The inference wrapper: raw observations in the dataset's vocabulary -> executable action chunks.

    runner = PolicyRunner.from_dir("runs/x/policy", spec)
    out = runner.infer({"observation.images.front": uint8 [H, W, 3], "observation.images.wrist": ...,
                        "observation.state": [s], "prompt": "lift the red cube"})
    out["actions"]          # [H, a]     unnormalised, safety-clamped, a = the dataset's action dim
    out["coarse_actions"]   # [H_ref, a] the EAR's coarse trajectory (EAR variants only)
    out["safety"]           # SafetyReport.to_dict(): which clamp fired how often

One call per action chunk. The steps are those of training, in the same order: state normalised with the
policy's own statistics, images resized with padding to the model's size and mapped to [-1, 1], prompt
tokenised (`Observation.from_batch`), `sample_actions`, then the model's padded action dims dropped and the
chunk unnormalised. The server, the Ray policy actor and open-loop evaluation all call this class, so the
three can never disagree about preprocessing.

Determinism: each observation may carry a seed; its flow noise (EAR, then action) is drawn from a generator
seeded with it, per sample, so a sample's chunk does not depend on which other requests share its batch.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acot.data.normalize import Normalizer
from acot.data.spec import STATE, DatasetSpec
from acot.model.config import ModelConfig, model_config_to_dict
from acot.model.observation import Observation
from acot.model.tokenizer import PromptTokenizer, build_tokenizer
from acot.serve.safety import SafetyConfig, SafetyLayer

logger = logging.getLogger(__name__)

PROMPT = "prompt"
MAX_IMAGE_SIDE = 4096


@dataclass(frozen=True)
class InferenceConfig:
    """How the policy samples: Euler steps of both flows (official: 10 each), device, noise seed."""

    action_steps: int = 10
    ear_steps: int = 10
    device: str = "auto"  # auto: cuda when available, else cpu
    seed: int = 0  # seeds the noise of requests that bring no seed of their own (the server path)
    # the denoising step: none (eager) | default (torch.compile) | graphs (CUDA graphs); acot/model/sampler.py
    compile: str = "none"
    # batch sizes compiled at load (the server's 1; a batched rollout adds its worker count), so that no
    # request pays for a compilation
    warmup_batches: tuple[int, ...] = (1,)

    def __post_init__(self):
        from acot.model.sampler import COMPILE_MODES

        if self.action_steps < 1 or self.ear_steps < 1:
            raise ValueError(
                f"inference.action_steps and ear_steps must be >= 1, got {self.action_steps}, {self.ear_steps}"
            )
        if self.compile not in COMPILE_MODES:
            raise ValueError(f"inference.compile={self.compile!r}; use one of {COMPILE_MODES}")
        if any(not isinstance(n, int) or n < 1 for n in self.warmup_batches):
            raise ValueError(f"inference.warmup_batches={list(self.warmup_batches)}: batch sizes >= 1")
        if self.device != "auto" and not self.device.startswith(("cpu", "cuda", "mps")):
            raise ValueError(f"inference.device={self.device!r}; use auto, cpu, cuda or cuda:<n>")

    def resolved_device(self) -> str:
        if self.device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        return self.device


class PolicyRunner:
    def __init__(
        self,
        model: torch.nn.Module,
        model_cfg: ModelConfig,
        normalizer: Normalizer,
        spec: DatasetSpec,
        *,
        tokenizer: PromptTokenizer | None = None,
        safety: SafetyConfig | None = None,
        action_steps: int = 10,
        ear_steps: int = 10,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        if model_cfg.action_dim < spec.action_space.dim:
            raise ValueError(
                f"the policy predicts {model_cfg.action_dim} action dims but benchmark {spec.name!r} has "
                f"{spec.action_space.dim}; serve it with the benchmark it was trained on"
            )
        if action_steps < 1 or ear_steps < 1:
            raise ValueError(f"action_steps and ear_steps must be >= 1, got {action_steps}, {ear_steps}")
        self.uses_state = model_cfg.state_mode != "none"
        if self.uses_state and "state" not in normalizer.offset:
            raise ValueError("the policy conditions on state but its statistics have no 'state' entry")
        self.model = model.to(device).eval()
        self.cfg = model_cfg
        self.normalizer = normalizer
        self.spec = spec
        self.tokenizer = tokenizer if tokenizer is not None else build_tokenizer(model_cfg.tokenizer)
        self.safety = SafetyLayer(safety or SafetyConfig(), spec.action_space.dim)
        self.action_steps, self.ear_steps = action_steps, ear_steps
        self.device = torch.device(device)
        self._rng = np.random.default_rng(seed)  # seeds of requests that bring none (the server path)

    @classmethod
    def from_dir(
        cls,
        policy_dir: str | Path,
        spec: DatasetSpec,
        inference: InferenceConfig | None = None,
        safety: SafetyConfig | None = None,
    ) -> PolicyRunner:
        """A policy directory written by `acot train` (EMA weights + model config + normalisation stats)."""
        from acot.model.weights import load_policy

        inference = inference or InferenceConfig()
        device = inference.resolved_device()
        model, model_cfg, norm_stats = load_policy(policy_dir, device=device)
        runner = cls(
            model,
            model_cfg,
            Normalizer.from_stats(norm_stats),
            spec,
            safety=safety,
            action_steps=inference.action_steps,
            ear_steps=inference.ear_steps,
            device=device,
            seed=inference.seed,
        )
        if inference.compile != "none":
            runner.compile(inference.compile, inference.warmup_batches)
        return runner

    def compile(self, mode: str, warmup_batches: Sequence[int] = (1,)) -> dict[int, float]:
        """Compile the denoising step (acot/model/sampler.py) and run one chunk per batch size, so requests
        of those sizes find it compiled. -> seconds of each warm-up."""
        import time

        self.model.compile_sampler(mode)
        seconds = {}
        for batch in warmup_batches:
            start = time.perf_counter()
            self.infer_batch([self.dummy_observation()] * batch, seeds=list(range(batch)))
            seconds[batch] = time.perf_counter() - start
            logger.info("compile=%s: batch %d compiled in %.1f s", mode, batch, seconds[batch])
        return seconds

    def dummy_observation(self) -> dict[str, Any]:
        """A valid request of the model's shapes (black images, zero state)."""
        side = self.cfg.image_size
        obs: dict[str, Any] = {k: np.zeros((side, side, 3), np.uint8) for k in self.cfg.image_keys}
        if self.uses_state:
            obs[STATE] = np.asarray(self.normalizer.offset["state"], np.float32).copy()
        obs[PROMPT] = "warm up"
        return obs

    # -- the interface ------------------------------------------------------------------------------

    @property
    def state_dim(self) -> int | None:
        return int(self.normalizer.offset["state"].shape[-1]) if self.uses_state else None

    @property
    def metadata(self) -> dict[str, Any]:
        """What a client needs to know before its first request (the server's first frame)."""
        return {
            "benchmark": self.spec.name,
            "action_space": self.spec.action_space.kind,
            "action_dim": self.spec.action_space.dim,
            "action_horizon": self.cfg.action_horizon,
            "ref_horizon": self.cfg.ref_horizon if self.cfg.uses_ear else 0,
            "image_keys": list(self.cfg.image_keys),
            "state_key": STATE if self.uses_state else None,
            "state_dim": self.state_dim,
            "prompt_key": PROMPT,
            "model": {
                k: v for k, v in model_config_to_dict(self.cfg).items() if k in ("variant", "image_size")
            },
        }

    def infer(self, obs: Mapping[str, Any], seed: int | None = None) -> dict[str, Any]:
        return self.infer_batch([obs], None if seed is None else [seed])[0]

    def infer_batch(
        self,
        observations: Sequence[Mapping[str, Any]],
        seeds: Sequence[int] | None = None,
        pad_to: int | None = None,
    ) -> list[dict[str, Any]]:
        """One forward pass for a batch of observations; each may be a different size and prompt.

        `pad_to` runs the model on a fixed batch shape (extra rows repeat the first): CPU/GPU kernels are
        chosen by shape, so a row's result is bit-identical whatever else shares the batch only when the
        shape is fixed. Batched Ray rollouts and their sequential reference both pad to the worker count.
        """
        if not observations:
            return []
        if seeds is None:
            seeds = self._rng.integers(0, 2**62, size=len(observations)).tolist()
        assert len(seeds) == len(observations)
        threads = torch.get_num_threads()  # the caller's setting (per thread under OpenMP) holds there too
        return _policy_thread().submit(self._infer_batch, observations, seeds, pad_to, threads).result()

    @torch.no_grad()
    def _infer_batch(
        self, observations: Sequence[Mapping[str, Any]], seeds: Sequence[int], pad_to: int | None, threads: int
    ) -> list[dict[str, Any]]:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        checked = [self._check(obs, i) for i, obs in enumerate(observations)]
        n = len(checked)
        if pad_to is not None and pad_to > n:
            checked = checked + [checked[0]] * (pad_to - n)
            seeds = list(seeds) + [seeds[0]] * (pad_to - n)
        observation = _concat([self._observation(obs) for obs in checked]).to(self.device)
        noise, coarse_noise = self._noise(seeds)
        out = self.model.sample_actions(
            observation,
            action_steps=self.action_steps,
            ear_steps=self.ear_steps,
            noise=noise,
            coarse_noise=coarse_noise,
        )
        a = self.spec.action_space.dim
        actions = self.normalizer.unnormalize("actions", out["actions"][..., :a].float().cpu().numpy())
        coarse = None
        if "coarse_actions" in out:
            coarse = self.normalizer.unnormalize(
                "coarse_actions", out["coarse_actions"][..., :a].float().cpu().numpy()
            )
        estimate = None
        if "env_state" in out and "env_state" in self.normalizer.offset:
            estimate = self.normalizer.unnormalize("env_state", out["env_state"].float().cpu().numpy())
        results = []
        for i, obs in enumerate(checked[:n]):
            clamped, report = self.safety.apply(actions[i], obs.get(STATE))
            result: dict[str, Any] = {"actions": clamped, "safety": report.to_dict()}
            if coarse is not None:
                result["coarse_actions"] = coarse[i].astype(np.float32)
            if (
                estimate is not None
            ):  # the policy's reading of observation.environment_state (model.conditioning)
                result["env_state"] = estimate[i].astype(np.float32)
            results.append(result)
        return results

    # -- internals ----------------------------------------------------------------------------------

    def _check(self, obs: Mapping[str, Any], index: int) -> dict[str, Any]:
        """Validates one observation; every error names the key and says what was expected."""
        where = f"observation {index}: " if index else ""
        if not isinstance(obs, Mapping):
            raise ValueError(f"{where}expected a map of observation keys, got {type(obs).__name__}")
        prompt = obs.get(PROMPT)
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError(f"{where}{PROMPT!r} must be a non-empty string (the language instruction)")
        missing = [k for k in self.cfg.image_keys if k not in obs]
        if missing:
            raise ValueError(
                f"{where}image {missing[0]!r} is missing; the policy needs {list(self.cfg.image_keys)}, "
                f"the request has {sorted(obs)}"
            )
        checked: dict[str, Any] = {PROMPT: prompt}
        for key in self.cfg.image_keys:
            image = obs[key]
            if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
                kind = image.dtype if isinstance(image, np.ndarray) else type(image).__name__
                raise ValueError(f"{where}{key!r} must be a uint8 array [H, W, 3], got {kind}")
            if image.ndim != 3 or image.shape[-1] != 3:
                raise ValueError(
                    f"{where}{key!r} must have shape [H, W, 3] (RGB, channels last), got {image.shape}"
                )
            if not (1 <= image.shape[0] <= MAX_IMAGE_SIDE and 1 <= image.shape[1] <= MAX_IMAGE_SIDE):
                raise ValueError(
                    f"{where}{key!r} has size {image.shape[:2]}; sides must be in [1, {MAX_IMAGE_SIDE}]"
                )
            checked[key] = image
        if self.uses_state:
            state = obs.get(STATE)
            if state is None:
                raise ValueError(
                    f"{where}{STATE!r} is missing; this policy conditions on [{self.state_dim}] state"
                )
            state = np.asarray(state)
            if state.dtype.kind not in "iuf" or state.shape != (self.state_dim,):
                raise ValueError(
                    f"{where}{STATE!r} must be {self.state_dim} numbers, got {state.dtype} of shape {state.shape}"
                )
            if not np.all(np.isfinite(state)):
                raise ValueError(f"{where}{STATE!r} holds NaN or inf: {state.tolist()}")
            checked[STATE] = state.astype(np.float32)
        return checked

    def _observation(self, obs: dict[str, Any]) -> Observation:
        batch: dict[str, Any] = {"task": [obs[PROMPT]]}
        for key in self.cfg.image_keys:
            batch[key] = torch.from_numpy(np.ascontiguousarray(obs[key])).permute(2, 0, 1)[
                None
            ]  # [1, 3, H, W]
        if self.uses_state:
            batch[STATE] = torch.from_numpy(self.normalizer.normalize("state", obs[STATE]))[None]  # [1, s]
        return Observation.from_batch(batch, self.cfg, self.tokenizer)

    def _noise(self, seeds: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per-sample flow noise from per-sample generators: [b, H, A] and [b, H_ref, A] (None without EAR)."""
        cfg = self.cfg
        noise, coarse = [], []
        for seed in seeds:
            g = torch.Generator().manual_seed(int(seed) % 2**63)
            if cfg.uses_ear:
                coarse.append(torch.randn(cfg.ref_horizon, cfg.action_dim, generator=g))
            noise.append(torch.randn(cfg.action_horizon, cfg.action_dim, generator=g))
        to = {"device": self.device}
        return torch.stack(noise).to(**to), torch.stack(coarse).to(**to) if coarse else None


_POLICY_THREAD: tuple[int, ThreadPoolExecutor] | None = None


def _policy_thread() -> ThreadPoolExecutor:
    """The one thread of this process that runs every policy's model calls.

    CPU kernels (ATen's OpenMP regions, inductor's compiled ones) ran 2-5x slower when called from a thread
    other than the one that ran them first, as the server's connection threads did (docs/performance.md). It
    lives as long as the process: a thread that had run compiled kernels and then exited made a later backward
    pass in the main thread crash (a segmentation fault, seen in the test suite). A forked child makes its own.
    """
    global _POLICY_THREAD
    if _POLICY_THREAD is None or _POLICY_THREAD[0] != os.getpid():
        _POLICY_THREAD = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="acot-policy"))
    return _POLICY_THREAD[1]


def _concat(observations: list[Observation]) -> Observation:
    """Stacks single-sample Observations (each preprocessed on its own: sizes may differ) into one batch."""
    first = observations[0]
    return Observation(
        images={k: torch.cat([o.images[k] for o in observations]) for k in first.images},
        image_masks={k: torch.cat([o.image_masks[k] for o in observations]) for k in first.image_masks},
        tokenized_prompt=torch.cat([o.tokenized_prompt for o in observations]),
        tokenized_prompt_mask=torch.cat([o.tokenized_prompt_mask for o in observations]),
        state=None if first.state is None else torch.cat([o.state for o in observations]),
    )


@dataclass(frozen=True)
class PolicySource:
    """A picklable recipe for a PolicyRunner: Ray ships it to the policy actor, which loads the weights there."""

    policy_dir: str
    spec: DatasetSpec
    inference: InferenceConfig = InferenceConfig()
    safety: SafetyConfig = SafetyConfig()

    def __call__(self) -> PolicyRunner:
        return PolicyRunner.from_dir(self.policy_dir, self.spec, self.inference, self.safety)

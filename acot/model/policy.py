"""ACoT-VLA policy: `compute_loss` and `sample_actions` over a typed `Observation`.

Legend (paper -> code):
    VLM prefix (images + prompt)      Prefix (vlm.py); its per-layer K/V: KVCache [L, b, g, T, d]
    EAR, explicit action reasoner     self.ear (decoder stream "ear" + FlowHead `ear.head`)
    a_ref, coarse trajectory, H_ref   coarse_actions [b, H_ref, a], cfg.ref_horizon
    Z_ex, explicit guidance           guides["explicit"] = ear.guide(a_ref)   [b, H_ref, w_ear]
    IAR, implicit action reasoner     self.iar
    Z_im, implicit guidance           guides["implicit"] = iar(cache)          [b, L, w_act]
    AGP, action-guided prediction     self.guidance (NoGuidance / SingleGuidance / DualGuidance)
    (ours) conditioning extension     self.conditioning (conditioning.py): its suffix inputs join the guides,
                                      its loss over the batch extras the flow losses (`aux`)
    action chunk a, horizon H         actions [b, H, a], cfg.action_horizon
    flow time t (t=1 noise)           t [b]; x_t = t * noise + (1 - t) * x, u = noise - x

The variant only decides which components exist (`self.ear`, `self.iar`, `self.guidance`), the recipe's
conditioning kind which `self.conditioning` is. Efficiency:
the prefix runs through the LLM once per step (`decoder.prefill`); its cache feeds the IAR and ONE suffix
pass in which the EAR and action streams attend to the cache and to themselves (never to each other).
This equals the official three LLM passes (EAR pass, prefix pass, action pass) at a third of the LLM cost,
and `noise_draws` flow samples per observation reuse the same prefix pass.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from acot.model.agp import build_guidance
from acot.model.conditioning import Reading, build_conditioning
from acot.model.config import ModelConfig
from acot.model.ear import ExplicitActionReasoner
from acot.model.flow import FlowHead, euler_sample, interpolate, sample_time
from acot.model.freeze import apply_freeze
from acot.model.gemma import KVCache, MultiExpertGemma
from acot.model.iar import ImplicitActionReasoner
from acot.model.masks import (
    padded_prefix_attention_mask,
    prefix_attention_mask,
    prefix_positions,
    suffix_attention_mask,
    suffix_positions,
)
from acot.model.observation import Observation
from acot.model.vlm import VLM, Prefix

Stream = tuple[Tensor, Tensor]  # (tokens [b, n, w], adaRMS condition [b, w])


class ACoTPolicy(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.vlm = VLM(cfg)
        experts = {"llm": (cfg.llm, None)}
        if cfg.uses_ear:
            experts["ear"] = (cfg.ear_expert, cfg.ear_expert.width)
        experts["action"] = (cfg.action_expert, cfg.action_expert.width)
        self.decoder = MultiExpertGemma(experts)
        self.action_head = FlowHead(cfg.action_dim, cfg.action_expert.width, cfg.flow)
        self.ear = ExplicitActionReasoner(cfg) if cfg.uses_ear else None
        self.iar = ImplicitActionReasoner(cfg) if cfg.uses_iar else None
        self.guidance = build_guidance(cfg)
        self.conditioning = build_conditioning(cfg)
        # the step sample_actions calls: None is the eager stream_velocity; compile_sampler sets a compiled one
        self.velocity_step: Callable[..., Tensor] | None = None
        late = self.conditioning.late_init()
        _init_weights(self, skip=late)
        for module in late:  # as if built after the rest: the construction draws, then the init
            for m in module.modules():
                if isinstance(m, nn.Linear):
                    m.reset_parameters()
            _init_weights(module)
        apply_freeze(self, cfg.freeze)

    def components(self) -> dict[str, list[nn.Module]]:
        """Named parts for freezing and parameter reports (their parameters are disjoint and complete)."""
        experts = self.decoder.experts
        parts: dict[str, list[nn.Module]] = {
            "vision": [self.vlm.vision, self.vlm.projector],
            "embedder": [self.vlm.embedder],
            "llm": [experts["llm"]],
            "action_expert": [experts["action"]],
            "projections": [self.action_head],
            "glue": [self.guidance],
        }
        if self.vlm.state_proj is not None:
            parts["projections"].append(self.vlm.state_proj)
        if list(self.conditioning.parameters()):
            parts["conditioning"] = [self.conditioning]  # (its keypoint net counts with the vision tower)
        if self.ear is not None:
            parts["ear_expert"] = [experts["ear"]]
            parts["projections"].append(self.ear)
        if self.iar is not None:
            parts["glue"].append(self.iar)
        return parts

    # -----------------------------------------------------------------------------------------------------
    # Shared pieces
    # -----------------------------------------------------------------------------------------------------

    def encode_prefix(self, obs: Observation) -> tuple[Prefix, KVCache]:
        prefix = self.vlm(obs)
        mask = prefix.mask
        if self.cfg.reads_prefix_padding:  # the padded tokens' K/V matter: compute them as officially
            attn, positions = padded_prefix_attention_mask(mask), prefix_positions(mask, clamp=False)
        else:
            attn, positions = prefix_attention_mask(mask), prefix_positions(mask)
        return prefix, self.decoder.prefill("llm", prefix.tokens, attn, positions)

    def run_suffix(
        self, streams: dict[str, Stream], cache: KVCache, prefix_mask: Tensor
    ) -> dict[str, Tensor]:
        """Streams (in order) attend to the prefix cache and to themselves -> final hidden per stream."""
        lengths = [tokens.shape[1] for tokens, _ in streams.values()]
        return self.decoder(
            {name: tokens for name, (tokens, _) in streams.items()},
            {name: cond for name, (_, cond) in streams.items()},
            suffix_attention_mask(prefix_mask, lengths),
            suffix_positions(prefix_mask, lengths),
            cache,
        )

    def action_stream(self, x_t: Tensor, t: Tensor, guides: dict[str, Tensor]) -> Stream:
        tokens, cond = self.fed("action", self.action_head.embed(x_t, t), guides)  # [b, H, w], [b, w]
        return self.guidance(tokens, guides), cond

    def fed(self, name: str, stream: Stream, guides: dict[str, Tensor]) -> Stream:
        """A suffix stream plus what the conditioning extension feeds it (nothing for `none`)."""
        return self.conditioning.feed(name, stream, guides)

    def read_prefix(
        self, prefix: Prefix, cache: KVCache, extras: dict[str, Tensor] | None
    ) -> tuple[dict[str, Tensor], Reading]:
        """The per-observation guides read from the prefix before any suffix pass (once per observation,
        before repeating per noise draw): Z_im (IAR) and the conditioning's suffix inputs."""
        guides: dict[str, Tensor] = {}
        if self.iar is not None:
            guides["implicit"] = self.iar(cache, prefix.mask)
        reading = self.conditioning.read(prefix.keypoints, cache, prefix.mask, extras)
        guides.update(reading.inputs)
        return guides, reading

    # -----------------------------------------------------------------------------------------------------
    # Training
    # -----------------------------------------------------------------------------------------------------

    def compute_loss(
        self,
        obs: Observation,
        actions: Tensor,  # [b, H, a] normalised
        coarse_actions: Tensor | None = None,  # [b, H_ref, a] normalised; required with the EAR
        noise_draws: int = 1,
        action_is_pad: Tensor | None = None,  # [b, H] bool, excluded from the loss
        coarse_is_pad: Tensor | None = None,  # [b, H_ref] bool
        *,
        noise: Tensor | None = None,  # [b * noise_draws, H, a]; drawn when None
        coarse_noise: Tensor | None = None,  # [b * noise_draws, H_ref, a]
        time: Tensor | None = None,  # [b * noise_draws]; Beta(1.5, 1) when None, shared by both flows
        extras: dict[str, Tensor] | None = None,  # batch extras of the conditioning ([b, f] each)
    ) -> dict[str, Tensor | None]:
        """Flow-matching loss. Keys: `loss` (scalar), `action_flow`, `ear_flow` (None without EAR), `aux`
        (the conditioning's own loss, None without) and `*_per_sample` [b] (averaged over noise draws and
        valid steps)."""
        cfg = self.cfg
        self._check_targets(obs, actions, coarse_actions, noise_draws, extras)
        if not cfg.flow.mask_padded_steps:  # official: the repeated last frame is a target like any other
            action_is_pad = coarse_is_pad = None
        prefix, cache = self.encode_prefix(obs)
        guides, reading = self.read_prefix(prefix, cache, extras)

        prefix_mask = prefix.mask
        if noise_draws > 1:  # k flow samples per observation share its prefix pass (rows observation-major)

            def rep(x: Tensor | None) -> Tensor | None:
                return None if x is None else x.repeat_interleave(noise_draws, dim=0)

            cache = cache.repeat_interleave(noise_draws)
            prefix_mask, actions, coarse_actions, action_is_pad, coarse_is_pad = (
                rep(x) for x in (prefix_mask, actions, coarse_actions, action_is_pad, coarse_is_pad)
            )
            guides = {name: rep(g) for name, g in guides.items()}
        n = actions.shape[0]
        t = sample_time(n, cfg.flow, actions.device) if time is None else time
        noise = torch.randn_like(actions) if noise is None else noise
        x_t, u = interpolate(actions, noise, t)

        streams: dict[str, Stream] = {}
        if self.ear is not None:
            coarse_noise = torch.randn_like(coarse_actions) if coarse_noise is None else coarse_noise
            coarse_t, coarse_u = interpolate(coarse_actions, coarse_noise, t)
            streams[self.ear.stream] = self.fed(self.ear.stream, self.ear.head.embed(coarse_t, t), guides)
            guides["explicit"] = self.ear.guide(coarse_actions)  # teacher forcing with the ground truth
        streams["action"] = self.action_stream(x_t, t, guides)
        hidden = self.run_suffix(streams, cache, prefix_mask)

        action_sum, action_count = _squared_error(
            self.action_head.velocity(hidden["action"]), u, action_is_pad
        )
        out: dict[str, Tensor | None] = {
            "action_flow": action_sum.sum() / action_count.sum().clamp(min=1),
            "action_flow_per_sample": _per_observation(action_sum, action_count, noise_draws),
            "ear_flow": None,
            "ear_flow_per_sample": None,
            "aux": reading.loss,
            "aux_per_sample": reading.loss_per_sample,
        }
        loss = out["action_flow"]
        if self.ear is not None:
            ear_sum, ear_count = _squared_error(
                self.ear.head.velocity(hidden["ear"]), coarse_u, coarse_is_pad
            )
            out["ear_flow"] = ear_sum.sum() / ear_count.sum().clamp(min=1)
            out["ear_flow_per_sample"] = _per_observation(ear_sum, ear_count, noise_draws)
            loss = loss + out["ear_flow"]
        if reading.loss is not None:
            loss = loss + self.conditioning.weight * reading.loss
        out["loss"] = loss
        return out

    def _check_targets(
        self,
        obs: Observation,
        actions: Tensor,
        coarse_actions: Tensor | None,
        noise_draws: int,
        extras: dict[str, Tensor] | None,
    ) -> None:
        cfg, b = self.cfg, obs.batch_size
        if actions.shape != (b, cfg.action_horizon, cfg.action_dim):
            raise ValueError(
                f"actions must be [b, H, a] = {[b, cfg.action_horizon, cfg.action_dim]}, got {list(actions.shape)}."
            )
        if self.ear is not None:
            want = (b, cfg.ref_horizon, cfg.action_dim)
            if coarse_actions is None or coarse_actions.shape != want:
                got = None if coarse_actions is None else list(coarse_actions.shape)
                raise ValueError(f"variant {cfg.variant!r} needs coarse_actions {list(want)}, got {got}.")
        if noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {noise_draws}.")
        c, extras = cfg.conditioning, extras or {}
        unused = sorted(set(extras) - set(c.extras) - set(c.draws))
        if unused:
            raise ValueError(
                f"batch extras {unused} are not read by model.conditioning.kind={c.kind!r} "
                f"(it takes {sorted({**c.extras, **c.draws})})."
            )
        optional = {name: width for name, width in c.draws.items() if name in extras}  # drawn when absent
        for name, width in {**c.extras, **optional}.items():
            if name not in extras or extras[name].shape != (b, width):
                got = list(extras[name].shape) if name in extras else None
                raise ValueError(
                    f"model.conditioning.kind={c.kind!r} needs the batch extra {name!r} [b, {width}] = "
                    f"{[b, width]}, got {got}; train on a dataset with observation.environment_state, or set "
                    "model.conditioning.kind=none."
                )

    # -----------------------------------------------------------------------------------------------------
    # Inference
    # -----------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def sample_actions(
        self,
        obs: Observation,
        action_steps: int = 10,
        ear_steps: int = 10,
        noise: Tensor | None = None,  # [b, H, a]
        coarse_noise: Tensor | None = None,  # [b, H_ref, a]
    ) -> dict[str, Tensor]:
        """One prefix pass; the IAR once; EAR Euler steps, then action Euler steps, all on the same cache.
        -> `actions` [b, H, a], with the EAR `coarse_actions` [b, H_ref, a], and the conditioning's outputs
        (object_state: its estimate of the environment state `env_state` [b, e]), all in normalised space.

        Each Euler step is one call of `self.stream_velocity` (compiled by `compile_sampler`), whose inputs
        keep their shapes from step to step: the masks and positions are built once per chunk here."""
        cfg, b = self.cfg, obs.batch_size
        device = obs.tokenized_prompt.device
        prefix, cache = self.encode_prefix(obs)
        guides, reading = self.read_prefix(prefix, cache, None)
        out: dict[str, Tensor] = dict(reading.outputs)
        velocity = self.velocity_step or self.stream_velocity
        if self.ear is not None:
            if coarse_noise is None:
                coarse_noise = torch.randn(b, cfg.ref_horizon, cfg.action_dim, device=device)
            mask, positions = self._suffix_layout(prefix.mask, cfg.ref_horizon)

            def coarse_velocity(x: Tensor, t: Tensor) -> Tensor:
                return velocity("ear", x, t, cache.keys, cache.values, mask, positions, guides)

            out["coarse_actions"] = euler_sample(coarse_velocity, coarse_noise, ear_steps, cfg.flow.time_precision)
            guides["explicit"] = self.ear.guide(out["coarse_actions"])
        if noise is None:
            noise = torch.randn(b, cfg.action_horizon, cfg.action_dim, device=device)
        mask, positions = self._suffix_layout(prefix.mask, cfg.action_horizon)

        def action_velocity(x: Tensor, t: Tensor) -> Tensor:
            return velocity("action", x, t, cache.keys, cache.values, mask, positions, guides)

        out["actions"] = euler_sample(action_velocity, noise, action_steps, cfg.flow.time_precision)
        return out

    def stream_velocity(
        self,
        stream: str,  # "ear" or "action"
        x: Tensor,  # [b, n, a] the noisy chunk at time t
        t: Tensor,  # [b]
        keys: Tensor,  # [L, b, g, T, d] the prefix cache
        values: Tensor,
        mask: Tensor,  # [b, n, T + n] (suffix_attention_mask)
        positions: Tensor,  # [b, n]
        guides: dict[str, Tensor],
    ) -> Tensor:
        """One suffix pass of one stream over the cached prefix -> its velocity [b, n, a] (float32)."""
        if stream == "action":
            tokens, cond = self.action_stream(x, t, guides)
            head = self.action_head
        else:
            tokens, cond = self.fed(stream, self.ear.head.embed(x, t), guides)
            head = self.ear.head
        hidden = self.decoder({stream: tokens}, {stream: cond}, mask, positions, KVCache(keys, values))
        return head.velocity(hidden[stream])

    @staticmethod
    def _suffix_layout(prefix_mask: Tensor, length: int) -> tuple[Tensor, Tensor]:
        return suffix_attention_mask(prefix_mask, [length]), suffix_positions(prefix_mask, [length])

    def compile_sampler(self, mode: str = "default") -> None:
        """Compile the per-step suffix pass of `sample_actions` (acot/model/sampler.py: modes, warm-up)."""
        from acot.model.sampler import compiled_velocity

        self.velocity_step = compiled_velocity(self.stream_velocity, mode)


def _squared_error(pred: Tensor, target: Tensor, is_pad: Tensor | None) -> tuple[Tensor, Tensor]:
    """pred, target [n, h, a], is_pad [n, h] -> per-row (sum of valid squared errors, valid count), [n]."""
    err = (pred - target.float()).square()
    if is_pad is None:
        return err.sum(dim=(1, 2)), torch.full((err.shape[0],), err[0].numel(), device=err.device).float()
    valid = (~is_pad.bool()).float()[..., None]  # [n, h, 1]
    return (err * valid).sum(dim=(1, 2)), valid.sum(dim=(1, 2)) * err.shape[-1]


def _per_observation(err_sum: Tensor, count: Tensor, draws: int) -> Tensor:
    """Rows are observation-major ([obs0 draw0, obs0 draw1, ...]) -> mean per observation [b]."""
    return err_sum.view(-1, draws).sum(dim=1) / count.view(-1, draws).sum(dim=1).clamp(min=1)


def _init_weights(root: nn.Module, skip: list[nn.Module] = ()) -> None:
    # N(0, 0.02) weights and zero biases everywhere: the official init of new glue modules (IAR, AGP); with
    # model.init, pi0.5's weights overwrite the rest (weights.init_from_pi05). Trained from scratch, the rest
    # is drawn the same way, adaRMS modulation included (so its blocks do not start as the identity, unlike
    # adaLN-Zero): the embedded recipe's runs were trained so (docs/model.md).
    skipped = {id(m) for s in skip for m in s.modules()}
    for module in root.modules():
        if id(module) in skipped:
            continue
        if isinstance(module, (nn.Linear, nn.Conv2d, nn.Embedding)):
            nn.init.normal_(module.weight, std=0.02)
            if getattr(module, "bias", None) is not None:
                nn.init.zeros_(module.bias)

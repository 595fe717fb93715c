"""Validation on held-out episodes: flow loss and open-loop action quality of the (EMA) policy.

Open loop means: sample a chunk from the policy for a recorded observation and compare it with the recorded
future actions (no simulator). Reported over the valid (unpadded) steps and the dataset's own action dims:

    val/loss, val/action_flow, val/ear_flow   compute_loss with fixed per-sample noise and time
    val/aux                                   the conditioning's own loss (model.conditioning), where it has one
    val/action_mse                            MSE of sampled vs recorded actions, normalised space
    val/gripper_accuracy                      open/closed agreement of the gripper dim (discrete encodings)
    val/action_magnitude, val/target_magnitude mean |a| of sampled / recorded actions, raw units
    val/camera_reliance                       action flow loss with every sample's images swapped for those of a
                                              held-out frame of the same task from another episode, at the
                                              nearest progress (data.camera_partners), minus the real one: ~0
                                              means the policy ignores where the objects are (what a policy that
                                              can copy the robot's own state learns: see train.data.state_dropout).
                                              The action expert is handed the true coarse trajectory here (Z_ex,
                                              teacher forcing), so with the EAR this can be ~0 while the actions
                                              still follow the cameras through the EAR's sample at inference:
    val/ear_camera_reliance                   the same for the EAR's flow loss (with an EAR), which nothing
                                              hands the answer
    val/keypoint_flatness                     with keypoints (conditioning object_state): the mean entropy of
                                              the keypoints' softmax over their heatmaps on the held-out images,
                                              relative to a flat one; ~1 means they do not follow anything

Every rank evaluates its share of the fixed validation frames; sums are all-reduced, so the numbers do not
depend on the number of workers. Batches without ``partner_obs`` lend images within the batch (rolled by one).
"""

from __future__ import annotations

import dataclasses

import torch
import torch.distributed as dist

from acot.data.normalize import Normalizer
from acot.data.spec import DatasetSpec
from acot.model.observation import Observation
from acot.model.policy import ACoTPolicy
from acot.train.config import TrainConfig
from acot.train.step import LOSS_KEYS, batch_loss

_KEYS = (
    *(
        "loss",
        "action_flow",
        "ear_flow",
        "aux",
        "samples",
        "se",
        "steps",
        "grip_ok",
        "grip_n",
        "mag",
        "tgt_mag",
    ),
    *("swap_flow", "swap_ref_flow", "swap_n", "swap_ear", "swap_ref_ear"),
    *("kp_flat", "kp_n"),
)


@torch.no_grad()
def validation_metrics(
    policy: ACoTPolicy,
    batches: list[dict],
    spec: DatasetSpec,
    normalizer: Normalizer,
    cfg: TrainConfig,
    autocast_dtype: torch.dtype | None,
) -> dict[str, float]:
    sums = dict.fromkeys(_KEYS, 0.0)
    a = spec.action_space.dim
    device = next(policy.parameters()).device
    for batch in batches:
        b = batch["actions"].shape[0]
        with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            out = fixed_draw_loss(policy, batch)
            partner = batch.get("partner_obs")
            if partner is not None or b > 1:
                swapped = fixed_draw_loss(policy, batch, _swap_cameras(batch["obs"], partner))
                sums["swap_flow"] += swapped["action_flow"].item() * b
                sums["swap_ref_flow"] += out["action_flow"].item() * b
                if out["ear_flow"] is not None:
                    sums["swap_ear"] += swapped["ear_flow"].item() * b
                    sums["swap_ref_ear"] += out["ear_flow"].item() * b
                sums["swap_n"] += b
            pred = policy.sample_actions(
                batch["obs"],
                cfg.sample_steps,
                cfg.sample_steps,
                noise=batch["noise"],
                coarse_noise=batch["coarse_noise"],
            )["actions"].float()
            keypoints = policy.vlm.vision.keypoints
            if keypoints is not None:
                obs = batch["obs"]
                for camera, images in obs.images.items():
                    present = obs.image_masks[camera]  # absent (masked) cameras have no keypoints to judge
                    if present.any():
                        sums["kp_flat"] += keypoints.flatness(images[present]).mean(-1).sum().item()
                        sums["kp_n"] += present.sum().item()
        for key in LOSS_KEYS:
            sums[key] += 0.0 if out[key] is None else out[key].item() * b
        sums["samples"] += b
        valid = ~batch["action_is_pad"]  # [b, H]
        target = batch["actions"][..., :a]
        sums["se"] += ((pred[..., :a] - target) ** 2).mean(-1)[valid].sum().item()
        sums["steps"] += valid.sum().item()
        raw_pred = normalizer.unnormalize("actions", pred[..., :a])[valid]  # [n, a]
        raw_target = normalizer.unnormalize("actions", target)[valid]
        sums["mag"] += raw_pred.abs().mean(-1).sum().item()
        sums["tgt_mag"] += raw_target.abs().mean(-1).sum().item()
        g, values = spec.action_space.gripper_index, spec.action_space.gripper_values
        if g is not None and values is not None:
            threshold = sum(values) / 2
            sums["grip_ok"] += ((raw_pred[:, g] > threshold) == (raw_target[:, g] > threshold)).sum().item()
            sums["grip_n"] += len(raw_target)
    totals = torch.tensor([sums[k] for k in _KEYS], dtype=torch.float64)
    if dist.is_initialized():
        dist.all_reduce(totals)
    s = dict(zip(_KEYS, totals.tolist()))
    if s["samples"] == 0:
        return {}
    metrics = {f"val/{k}": s[k] / s["samples"] for k in ("loss", "action_flow", "ear_flow")}
    if policy.cfg.conditioning.extras:  # its loss is over the extras
        metrics["val/aux"] = s["aux"] / s["samples"]
    metrics["val/action_mse"] = s["se"] / max(s["steps"], 1)
    metrics["val/action_magnitude"] = s["mag"] / max(s["steps"], 1)
    metrics["val/target_magnitude"] = s["tgt_mag"] / max(s["steps"], 1)
    if s["grip_n"]:
        metrics["val/gripper_accuracy"] = s["grip_ok"] / s["grip_n"]
    if s["swap_n"]:
        metrics["val/camera_reliance"] = (s["swap_flow"] - s["swap_ref_flow"]) / s["swap_n"]
        if policy.ear is not None:
            metrics["val/ear_camera_reliance"] = (s["swap_ear"] - s["swap_ref_ear"]) / s["swap_n"]
    if s["kp_n"]:
        metrics["val/keypoint_flatness"] = s["kp_flat"] / s["kp_n"]
    return metrics


def fixed_draw_loss(policy: ACoTPolicy, batch: dict, obs: Observation | None = None) -> dict:
    """compute_loss on a collated batch with its own noise and flow time (deterministic), optionally with
    another observation, so two calls differ only by `obs`."""
    return batch_loss(policy, batch if obs is None else {**batch, "obs": obs}, 1)


def _swap_cameras(obs: Observation, partner: Observation | None) -> Observation:
    """Every sample gets its partner's images (or, without partners, the next sample's in the batch)."""
    if partner is None:
        return dataclasses.replace(
            obs,
            images={k: v.roll(1, 0) for k, v in obs.images.items()},
            image_masks={k: m.roll(1, 0) for k, m in obs.image_masks.items()},
        )
    return dataclasses.replace(obs, images=dict(partner.images), image_masks=dict(partner.image_masks))

# @package _global_
# The embedded default: `sim_plain` plus the object-state conditioning extension (acot/model/conditioning.py),
# spatial-softmax keypoints and an estimate of each object's offset from the gripper, both fed to the EAR and
# action streams; it trains on observation.environment_state, which the `sim` data records. Its measured
# suite success and the history behind each setting: docs/experiments/sim-log.md.
defaults:
  - sim_plain
  - _self_
model:
  conditioning:
    kind: object_state
    feed_noise: 0.4        # training feeds the true state plus this noise (z-score units), inference the estimate

# The embedded benchmark: multi-task robosuite Panda suite (Lift, Stack, PickPlaceCan), one instruction per task.
# Overrides of acot.data.spec.DatasetSpec defaults (LIBERO conventions) plus the simulator section.
name: sim
spec:
  fps: 20
  image_size: [64, 64]
  use_state: true
  features:
    cameras: {agentview_image: front, robot0_eye_in_hand_image: wrist}
    state_keys: [robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos]
    # each moved object's position minus the gripper's (acot.sim.env) as observation.environment_state,
    # a training target of model.aux, never a policy input (2 object slots x 3; Lift and PickPlaceCan use one)
    env_state_keys: [object_offsets]
    env_state_dim: 6
    image_fix: none     # acot.sim renders upright already
    # cameras whose episode-start image is one more input (observation.images.<cam>_first; FeatureMap);
    # [front] scored worse on sim (README, "Training seeds, and the green cube behind the arm")
    first_frame_cameras: []
sim:
  tasks: [lift, stack, pick_place_can]
# The embedded recipe's model settings for this data, under the preset's and the command line's model.*
# (pipelines/common.model_config): regress the object offsets from the prefix and feed them to the EAR and
# action streams, trained on the true offsets + noise, run on the estimate (acot/model/aux.py), read by
# spatial-softmax keypoints with standardized heatmaps from a 16-channel conv net (acot/model/siglip.py), whose
# coordinates are fed to the same streams as well (acot/model/feed.py) and reach the prefix as one summary
# token per camera (the feed carries each keypoint to the suffix; K tokens per camera cost ~15% of a step).
# README: "One token per camera"; `+model.aux.kind=none +model.vision.keypoints=0` is the plain ACoT model
# (without keypoints there is no keypoint feed either; `+model.vision.keypoint_feed=false` drops the feed alone).
model:
  aux: {kind: env_state_guide, feed_source: truth, feed_noise: 0.4}
  vision:
    keypoints: 16
    keypoint_channels: 16
    keypoint_heat: standardized
    keypoint_temperature: 2.0
    keypoint_feed: true
    keypoint_readout: summary   # `+model.vision.keypoint_readout=tokens`: the 2026-12-18 morning default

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
    # each moved object's position minus the gripper's (acot.sim.env) as observation.environment_state:
    # what the `sim` recipe's conditioning trains on, never a policy input (2 object slots x 3; Lift and
    # PickPlaceCan use one)
    env_state_keys: [object_offsets]
    env_state_dim: 6
    image_fix: none     # acot.sim renders upright already
sim:
  tasks: [lift, stack, pick_place_can]

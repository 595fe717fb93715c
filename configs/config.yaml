# Root of the Hydra tree. Every `acot <command>` composes this file with its key=value overrides.
# Groups: benchmark/ (dataset conventions + environment), model/ (presets). Paths are relative to the cwd.
defaults:
  - benchmark: sim
  - model: small
  - train: default
  - rollout: ${benchmark}   # how the benchmark is evaluated (override: rollout=libero_plus, ...)
  - serve: ${benchmark}     # the deployed policy: server, inference steps, safety clamps, client key aliases
  - _self_

# Inputs and outputs of the command being run (each command documents which it needs).
input: null     # convert: directory of raw .hdf5 demos
output: null    # collect: raw demo dir; convert: LeRobot root; stats: JSON path
dataset: null   # validate / stats / openloop: LeRobot dataset root
report: null    # validate: JSON report path (a PNG report is written next to it)
policy: null    # rollout / serve / openloop: a policy directory written by `acot train` (<run>/policy)
repo_id: local/${benchmark.name}

collect:
  episodes_per_task: 50
  seed: 0
  workers: 2
  noise_scale: 0.1      # DART: std of the noise added to the executed (not the recorded) action
  grasp_yaw: keep       # keep the gripper's yaw for a grasp, or align it with the cube (acot/sim/experts.py)
  miss_fraction: 0.3    # episodes whose first grasp misses on purpose, so the demo shows the recovery (README)
  miss_distance: [0.025, 0.045]   # metres beside the object those grasps close (acot/sim/experts.py MissedGrasp)
  misplace_fraction: 0.0   # of the other Stack episodes: set down beside the target first, then corrected (README)
  misplace_distance: [0.025, 0.045]   # metres off the target those placements are (MissedPlace)

convert:
  workers: 2
  # 64 px cameras need near-lossless video: LeRobot's default (libsvtav1, yuv420p, crf 30) moves the Lift
  # cube's centroid by ~0.8 px (its placement range is 6 px). H.264 4:4:4 at crf 0 keeps it to ~0.01 px for
  # 4.4x the bytes (1.7 KB per 64 px frame). For large real-robot videos: libsvtav1 / yuv420p / 30.
  video_codec: h264
  pix_fmt: yuv444p
  crf: 0

validate:
  visual_episodes: 3    # episodes drawn in the PNG report

stats:
  bins: 4096
  max_exact: 65536

# Open-loop evaluation on held-out episodes (`acot openloop`). Schema: acot.eval.openloop.OpenLoopConfig.
# val_fraction / split_seed must equal the training run's train.data.val_fraction / train.seed, so only the
# episodes it held out are scored (they follow the train config by default: pass the run's overrides too).
openloop:
  episodes: null        # explicit held-out episode indices; null: the training run's validation split
  val_fraction: ${train.data.val_fraction}   # 0.1
  split_seed: ${train.seed}                  # 0
  stride: 5             # score every 5th frame
  batch_size: 8         # observations per policy call
  seed: 0               # flow noise of frame i is seeded with seed + i

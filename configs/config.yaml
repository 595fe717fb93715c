# Root of the Hydra tree: every `acot <command>` composes this file with its key=value overrides.
#   benchmark/  what the data and the environment are (DatasetSpec overrides, simulator section)
#   recipe/     how to train on it: model preset + method options, optimiser, schedule, steps, batch, data
#               sampling, init (default: the benchmark's own recipe; `recipe=sim_plain` picks another)
#   model/      model presets (acot/model/presets.py): `model=full` swaps the recipe's preset
#   rollout/, serve/   how the benchmark is evaluated and served (default: the benchmark's own file)
#   sweep/      search spaces of `acot sweep` (none unless `sweep=<space>`; schema: acot/sweep/config.py)
# Every field of the typed configs (pipelines/schema.py) takes its plain path on the command line, e.g.
# `model.variant=iar model.iar.kv_downsample_ratio=4 train.optim.lr=3e-4`; unset leaves (`???`) take the
# dataclass default (acot/.../config.py) or the model preset's value. Paths are relative to the cwd.
defaults:
  - schema
  - benchmark: sim
  - recipe: ${benchmark}
  - model: null
  - rollout: ${benchmark}
  - serve: ${benchmark}
  - sweep: null
  - _self_

# Inputs and outputs of the command being run (each command documents which it needs).
input: null     # convert: directory of raw .hdf5 demos
output: null    # collect: raw demo dir; convert: LeRobot root; stats: JSON path
dataset: null   # validate / stats / openloop: LeRobot dataset root
report: null    # validate: JSON report path (a PNG report is written next to it)
policy: null    # rollout / serve / openloop: a policy directory written by `acot train` (<run>/policy)
repo_id: local/${benchmark.name}
filter: null    # runs: an MLflow search filter, e.g. "params.model.variant = 'iar'"
sort: null      # runs: an MLflow order_by clause, e.g. "metrics.loss ASC"

collect:
  episodes_per_task: 50
  seed: 0
  workers: 2
  noise_scale: 0.1      # DART: std of the noise added to the executed (not the recorded) action
  grasp_yaw: keep       # keep the gripper's yaw for a grasp, or align it with the cube (acot/sim/experts.py)
  miss_fraction: 0.3    # episodes whose first grasp misses on purpose, so the demo shows the recovery
  miss_distance: [0.025, 0.045]   # metres beside the object those grasps close (acot/sim/experts.py MissedGrasp)

convert:
  workers: 2
  # 64 px cameras need near-lossless video: LeRobot's default (libsvtav1, yuv420p, crf 30) moves a small
  # object's centroid by most of a pixel; H.264 4:4:4 at crf 0 keeps it to a hundredth of one, for ~4x the
  # bytes (docs/data.md). For large real-robot videos: libsvtav1 / yuv420p / 30.
  video_codec: h264
  pix_fmt: yuv444p
  crf: 0

validate:
  visual_episodes: 3    # episodes drawn in the PNG report

stats:
  bins: 4096
  max_exact: 65536

# `acot report`: where the stages of a benchmark wrote (the DVC pipeline's layout, dvc.yaml)
reporting:
  metrics_dir: metrics/${benchmark.name}
  collect: metrics/${benchmark.name}/collect.json
  convert: metrics/${benchmark.name}/convert.json
  qa: reports/qa/${benchmark.name}/qa.json
  train_metrics: metrics/${benchmark.name}/train.json
  run: runs/${benchmark.name}     # history.jsonl and loss_curves.png of the training run
  rollout: metrics/${benchmark.name}/rollout.json
  openloop: metrics/${benchmark.name}/openloop.json   # real-robot benchmarks: scored open loop
  references:
    expert: metrics/${benchmark.name}/rollout_expert.json
    random: metrics/${benchmark.name}/rollout_random.json
  videos: reports/rollout/${benchmark.name}/policy/videos
  check: null             # external benchmarks: `acot check`'s verdict; a skipped benchmark's report says why
  # what `dvc plots show` draws (top-level plots of dvc.yaml: one chart per benchmark file in each directory)
  train_curve: metrics/plots/train_curve/${benchmark.name}.csv
  success: metrics/plots/success/${benchmark.name}.csv

# `acot check`: can this machine run an external benchmark's stages (dvc.yaml `external`): its dataset is a
# LeRobot dataset at `dataset=`, and a closed-loop evaluation needs its simulator (rollout.env.python)
check:
  eval: rollout           # rollout (needs the simulator) | openloop (real-robot data, held-out episodes)
  import_timeout_s: 120   # for importing the simulator in its venv

runs:                   # `acot runs`: which runs of the benchmark's experiment are compared
  stage: train          # train | rollout | openloop | pipeline | sweep | trial (a sweep's trials)
  max_results: 100

# Open-loop evaluation on held-out episodes (`acot openloop`). Schema: acot.eval.openloop.OpenLoopConfig.
# val_fraction / split_seed must equal the training run's train.data.val_fraction / train.seed, so only the
# episodes it held out are scored; null takes them from the train config composed with the same overrides.
openloop:
  episodes: null        # explicit held-out episode indices; null: the training run's validation split
  val_fraction: null    # null: train.data.val_fraction
  split_seed: null      # null: train.seed
  stride: 5             # score every 5th frame
  batch_size: 8         # observations per policy call
  seed: 0               # flow noise of frame i is seeded with seed + i

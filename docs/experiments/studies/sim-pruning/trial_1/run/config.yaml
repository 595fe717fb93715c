benchmark:
  name: sim
  spec:
    fps: 20
    action_space:
      kind: delta_eef
      dim: 7
      low:
      - -1.0
      - -1.0
      - -1.0
      - -1.0
      - -1.0
      - -1.0
      - -1.0
      high:
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      gripper_index: 6
      gripper_encoding: pm1
      gripper_width_max: null
    chunk:
      action_horizon: 10
      ref_horizon: 15
      ref_stride: 2
    features:
      cameras:
        agentview_image: front
        robot0_eye_in_hand_image: wrist
      state_keys:
      - robot0_eef_pos
      - robot0_eef_quat
      - robot0_gripper_qpos
      image_fix: none
      task_attr: null
      env_state_keys:
      - object_offsets
      env_state_dim: 6
    image_size:
    - 64
    - 64
    use_state: true
    trim_idle_tail: false
    qa:
      fps_tolerance: 0.001
      outlier_z: 8.0
      outlier_fraction_error: 0.01
      idle_motion_eps: 0.001
      idle_tail_frames: 20
      paraphrase_similarity: 0.85
  sim:
    tasks:
    - lift
    - stack
    - pick_place_can
model:
  preset: small
  variant: ear_iar
  action_dim: 7
  action_horizon: 10
  ref_horizon: 15
  state_dim: 9
  state_mode: continuous
  image_keys:
  - observation.images.front
  - observation.images.wrist
  image_size: 64
  max_token_len: 16
  tokenizer:
    kind: words
    path: null
    vocab_size: 4099
  vision:
    patch_size: 16
    width: 128
    depth: 2
    mlp_dim: 384
    num_heads: 2
  llm:
    width: 128
    depth: 3
    mlp_dim: 384
    num_heads: 4
    num_kv_heads: 1
    head_dim: 32
  ear_expert:
    width: 128
    depth: 3
    mlp_dim: 384
    num_heads: 4
    num_kv_heads: 1
    head_dim: 32
  action_expert:
    width: 128
    depth: 3
    mlp_dim: 384
    num_heads: 4
    num_kv_heads: 1
    head_dim: 32
  iar:
    extractor: downsample
    kv_downsample_ratio: 2
    projector_group_size: 3
    num_queries: null
    num_heads: 4
  agp:
    num_heads: 4
  flow:
    time_beta_alpha: 1.5
    time_beta_beta: 1.0
    time_scale: 0.999
    time_offset: 0.001
    min_period: 0.004
    max_period: 4.0
  conditioning:
    kind: object_state
    env_state_dim: 6
    weight: 1.0
    num_queries: 4
    hidden: 256
    feed_noise: 0.4
    keypoints: 16
    keypoint_channels: 16
    keypoint_temperature: 2.0
  freeze:
    llm: false
    embedder: false
    vision: false
    ear_expert: false
    action_expert: false
    frozen_dtype: bfloat16
  init: null
  init_allow: []
train:
  steps: 800
  global_batch_size: 32
  micro_batch_size: null
  seed: 0
  noise_draws: 2
  ema_decay: 0.999
  precision: auto
  log_every: 10
  eval_every: 100
  sample_steps: 10
  fail_at_step: null
  optim:
    lr: 0.0003
    betas:
    - 0.9
    - 0.95
    eps: 1.0e-08
    weight_decay: 1.0e-10
    clip_grad_norm: 1.0
    schedule: cosine
    warmup_steps: 100
    min_lr_ratio: 0.1
  data:
    val_fraction: 0.1
    val_samples: 64
    loader_workers: 1
    frame_cache: null
    cache_max_gib: 4.0
    augment:
      enabled: true
      crop_scale: 0.95
      max_rotation_deg: 5.0
      brightness: 0.3
      contrast: 0.4
      saturation: 0.5
      no_geometric:
      - wrist
    state_dropout: 0.2
    task_sampling: tasks
  checkpoint:
    every: 400
    keep_last: 2
    on_mismatch: refuse
ray:
  address: null
  num_workers: 2
  use_gpu: false
  cpus_per_worker: 1.0
  resources_per_worker: null
  max_failures: 1
  parallel: ddp
  placement: pack
  run_name: null
mlflow:
  tracking_uri: sqlite:////work/measure/mlflow.db
  experiment: acot/sim
  parent: 7c3de6baeb6f431aa04e9e5d1bb97215
  registry: false
  system_metrics: 10.0
recipe: sim
collect:
  episodes_per_task: 50
  seed: 0
  workers: 2
  noise_scale: 0.1
  grasp_yaw: keep
  miss_fraction: 0.3
  miss_distance:
  - 0.025
  - 0.045
convert:
  workers: 2
  video_codec: h264
  pix_fmt: yuv444p
  crf: 0
validate:
  visual_episodes: 3
check:
  eval: rollout
  import_timeout_s: 120
stats: data/stats/sim.json
openloop:
  episodes: null
  val_fraction: null
  split_seed: null
  stride: 5
  batch_size: 8
  seed: 0
rollout:
  episodes: 10
  workers: 2
  replan_steps: 5
  seed: 1000000
  method: policy
  server: null
  policy_batch: null
  batch_wait_ms: 5.0
  videos_per_task: 2
  video_fps: 20
  max_episode_retries: 2
  env_cache: 2
  policy_threads: 1
  policy_gpus: null
  progress: true
  dir: reports/rollout/sim/policy
  env:
    kind: sim
    tasks:
    - lift
    - stack
    - pick_place_can
    render: {}
    max_steps: {}
serve:
  host: 127.0.0.1
  port: 8000
  max_message_bytes: 16777216
  log_every: 100
  aliases: {}
  inference:
    action_steps: 10
    ear_steps: 10
    device: auto
    seed: 0
  safety:
    low:
    - -1
    - -1
    - -1
    - -1
    - -1
    - -1
    - -1
    high:
    - 1
    - 1
    - 1
    - 1
    - 1
    - 1
    - 1
    gripper_index: 6
    gripper_range:
    - -1
    - 1
input: null
output: /work/measure/sweeps/sim-pruning/trial_1/run
dataset: data/lerobot/sim
report: null
policy: null
repo_id: local/sim
runs:
  stage: train
  max_results: 100
sweep: null
reporting:
  metrics_dir: metrics/sim
  collect: metrics/sim/collect.json
  convert: metrics/sim/convert.json
  qa: reports/qa/sim/qa.json
  train_metrics: metrics/sim/train.json
  run: runs/sim
  rollout: metrics/sim/rollout.json
  openloop: metrics/sim/openloop.json
  references:
    expert: metrics/sim/rollout_expert.json
    random: metrics/sim/rollout_random.json
  videos: reports/rollout/sim/policy/videos
  check: null
  train_curve: metrics/plots/train_curve/sim.csv
  success: metrics/plots/success/sim.csv
filter: null
sort: null

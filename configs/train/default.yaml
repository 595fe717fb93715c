# @package _global_
# Training (`acot train`), its Ray worker group and MLflow tracking. Schemas and the official defaults:
# acot/train/config.py (TrainConfig, RayConfig, TrackingConfig); this file overrides what the embedded CPU
# default (`sim` benchmark, `small` preset, 2 CPU workers, <= 15 min on a 2-core machine) needs.
train:
  steps: 2300                # 2300 x 32 = 74k samples: sim's recipe in 13 min 57 s on 2 CPU workers (93 samples/s, a fresh-clone scripts/repro, 2026-12-18; README)
  global_batch_size: 32
  micro_batch_size: null     # most samples per forward pass; gradient accumulation makes up the rest
  seed: 0
  noise_draws: 2             # flow draws per observation sharing one prefix pass (each costs ~1/4 of a prefix)
  ema_decay: 0.999
  precision: auto            # bf16 autocast on GPU
  log_every: 10
  eval_every: 400
  fail_at_step: null         # fault injection: rank 0 raises once at this step (restart + resume drill)
  optim:
    lr: 1.0e-3               # from scratch on CPU (small); the official fine-tuning recipe is 5e-5
    schedule: cosine
    warmup_steps: 100
    min_lr_ratio: 0.1
  data:
    val_fraction: 0.1
    val_samples: 64
    loader_workers: 1
    frame_cache: null        # null: decode once into <output>/frame_cache when <= cache_max_gib
    cache_max_gib: 4.0
    state_dropout: 0.2       # state token masked on 20% of samples: else the policy copies the state, ignores the cameras
    task_sampling: tasks     # an equal share per task (frames: uniform over frames, PickPlaceCan's 53% of `sim`)
  checkpoint:
    every: 400
    keep_last: 2

ray:
  address: null              # null: private local Ray; auto: the running cluster
  num_workers: 2
  use_gpu: false
  cpus_per_worker: 1
  max_failures: 1
  parallel: ddp              # fsdp2 for the full preset on GPUs
  run_name: null             # null: the output directory's name

mlflow:
  tracking_uri: null         # null: $MLFLOW_TRACKING_URI, else sqlite:////<project root>/mlflow.db
  experiment: acot

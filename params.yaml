# Knobs of the DVC pipeline (`dvc repro` reads this file as it is; each stage passes these to `acot` as Hydra
# overrides, so `dvc exp run -S collect.episodes_per_task=100` works). Defaults of everything else: configs/.
benchmark: sim
collect:
  episodes_per_task: 50
  seed: 0
  grasp_yaw: keep
  miss_fraction: 0.3
  misplace_fraction: 0.0
  workers: 2
convert:
  workers: 2
model:
  preset: small
train:
  steps: 2300
  global_batch_size: 32
  seed: 0
  optim:
    lr: 1.0e-3
ray:
  num_workers: 2
rollout:
  episodes: 30
  workers: 2

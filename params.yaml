# Knobs of the DVC pipeline (`dvc repro` reads this file as it is; each stage passes these to `acot` as Hydra
# overrides, so `dvc exp run -S train.seed=1` works). What the training does is the recipe's
# (configs/recipe/<recipe>.yaml); defaults of everything else: configs/.
benchmark: sim
recipe: sim
collect:
  episodes_per_task: 50
  seed: 0
  grasp_yaw: keep
  miss_fraction: 0.3
  workers: 2
convert:
  workers: 2
train:
  seed: 0
ray:
  num_workers: 2
rollout:
  episodes: 30
  workers: 2

# The CI smoke study: tiny model, a few steps, scored on the held-out flow loss without a rollout, pruned by
# the median rule; group size 2 does not divide the tiny depth (recorded invalid).
#   acot sweep sweep=smoke model=tiny train.optim.warmup_steps=0 dataset=... stats=...
defaults:
  - schema
  - _self_
sampler: grid
params:
  train.optim.lr: {choices: [3.0e-3, 0.3]}     # with train.optim.warmup_steps=0, 0.3 diverges: pruned
  model.iar.projector_group_size: {choices: [1, 2]}
objectives:
  - {metric: val/loss, direction: minimize}
evaluate: none
pruner:
  kind: median
  metric: val/loss
  direction: minimize
  n_startup_trials: 1

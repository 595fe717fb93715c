# The CI smoke study: tiny model, a few steps, scored on the held-out flow loss without a rollout, pruned by
# the median rule. `acot sweep sweep=smoke recipe=smoke model=tiny dataset=... stats=...`
defaults:
  - schema
  - _self_
sampler: grid
params:
  train.optim.lr: {choices: [3.0e-3, 1.0e-8]}
  model.iar.projector_group_size: {choices: [1, 2]}
objectives:
  - {metric: val/loss, direction: minimize}
evaluate: none
pruner:
  kind: median
  metric: val/loss
  direction: minimize
  n_startup_trials: 1

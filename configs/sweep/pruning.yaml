# What the pruner saves: a learning-rate grid under the median pruner on the held-out action error, run once as
# it is and once more with sweep.pruner.kind=none under another study name. The grid's trials are the same
# trainings in both (same seed, same points), so the second study's minutes for the trials the first one pruned
# are the time pruning saved, and its objectives say whether a pruned trial would have won.
#   acot sweep sweep=pruning train.steps=800 train.eval_every=100 rollout.episodes=10 dataset=... stats=...
#   acot sweep sweep=pruning sweep.pruner.kind=none sweep.study=sim-pruning-unpruned <the same overrides>
# Good rates first: the median rule needs finished trials to compare against (n_startup_trials).
defaults:
  - schema
  - _self_
sampler: grid
params:
  train.optim.lr: {choices: [1.0e-3, 3.0e-4, 1.0e-4, 3.0e-5, 1.0e-5, 3.0e-6]}
objectives:
  - {metric: eval/success_rate, direction: maximize}
pruner:
  kind: median
  metric: val/action_mse
  direction: minimize
  n_startup_trials: 2
  n_warmup_steps: 200

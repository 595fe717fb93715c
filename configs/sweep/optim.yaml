# Learning rate, warmup and EMA of a recipe, searched by TPE with the median pruner on the held-out flow
# matching error (reported every train.eval_every steps): a diverging or slow trial stops early.
defaults:
  - schema
  - _self_
sampler: tpe
n_trials: 20
params:
  train.optim.lr: {low: 1.0e-5, high: 3.0e-3, log: true}
  train.optim.warmup_steps: {choices: [0, 100, 500, 1000]}
  train.ema_decay: {choices: [0.99, 0.999]}
objectives:
  - {metric: eval/success_rate, direction: maximize}
pruner:
  kind: median
  metric: val/action_mse
  direction: minimize
  n_startup_trials: 3

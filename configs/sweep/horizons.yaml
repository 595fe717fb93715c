# Action horizon H, coarse horizon H_ref and its stride s (benchmark.spec.chunk: the data and the model follow
# it). Combinations the chunking cannot hold are recorded invalid and never started.
defaults:
  - schema
  - _self_
sampler: tpe
n_trials: 16
params:
  benchmark.spec.chunk.action_horizon: {low: 4, high: 16, step: 2}
  benchmark.spec.chunk.ref_horizon: {low: 5, high: 20}
  benchmark.spec.chunk.ref_stride: {choices: [1, 2, 3]}
objectives:
  - {metric: eval/success_rate, direction: maximize}
pruner:
  kind: median
  metric: val/action_mse
  direction: minimize

# The IAR's KV-downsampling ratio r (attention width head_dim / r): success against the policy's chunk latency,
# the trade-off the design rests on. Two objectives: the report draws their Pareto front.
defaults:
  - schema
  - _self_
sampler: grid
params:
  model.iar.kv_downsample_ratio: {choices: [1, 2, 4, 8]}
objectives:
  - {metric: eval/success_rate, direction: maximize}
  - {metric: eval/policy_latency_ms/p50, direction: minimize}

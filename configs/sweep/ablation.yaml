# The paper's ablation at equal budget: the four variants with the benchmark's recipe, several training seeds
# each (more for the two ends of the table), scored by closed-loop success. A grid: every point runs once, in
# this order, so a study stopped halfway resumes where it was.
#   acot sweep sweep=ablation dataset=data/lerobot/sim stats=data/stats/sim.json rollout.episodes=30
#   acot sweep sweep=ablation recipe=sim_plain ...         (the plain ACoT model; a study of its own name:
#                                                            add sweep.study=sim-ablation-plain)
defaults:
  - schema
  - _self_
sampler: grid
params:
  model.variant: {choices: [baseline, ear, iar, ear_iar]}
  train.seed: {choices: [0, 1, 2, 3]}
points:
  - {model.variant: baseline, train.seed: 0}
  - {model.variant: ear_iar, train.seed: 0}
  - {model.variant: ear, train.seed: 0}
  - {model.variant: iar, train.seed: 0}
  - {model.variant: baseline, train.seed: 1}
  - {model.variant: ear_iar, train.seed: 1}
  - {model.variant: ear, train.seed: 1}
  - {model.variant: iar, train.seed: 1}
  - {model.variant: baseline, train.seed: 2}
  - {model.variant: ear_iar, train.seed: 2}
  - {model.variant: baseline, train.seed: 3}
  - {model.variant: ear_iar, train.seed: 3}
objectives:
  - {metric: eval/success_rate, direction: maximize}
pool_over: train.seed    # the report's per-variant table: every seed's rollouts added up, Wilson intervals

# What to freeze when starting from pi0.5 (model.init=<checkpoint>, required: a frozen random LLM is refused,
# so without it every frozen-LLM point is recorded invalid). For the official recipes and real-robot data.
#   acot sweep benchmark=libero sweep=freezing model.init=/ckpt/pi05 dataset=... stats=...
defaults:
  - schema
  - _self_
sampler: grid
params:
  model.freeze.llm: {choices: [true, false]}
  model.freeze.vision: {choices: [false, true]}
  model.freeze.ear_expert: {choices: [false, true]}
objectives:
  - {metric: eval/success_rate, direction: maximize}

# @package _global_
# VLABench: the official recipe, 61k steps.
defaults:
  - official
  - _self_
model:
  action_dim: 7            # VLABench is trained unpadded (the paper's recipe)
train:
  steps: 61000

# @package _global_
# VLABench: the official recipe, 61k steps.
defaults:
  - official
  - _self_
train:
  steps: 61000

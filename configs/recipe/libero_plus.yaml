# @package _global_
# LIBERO-Plus: the official recipe, 101k steps.
defaults:
  - official
  - _self_
train:
  steps: 101000

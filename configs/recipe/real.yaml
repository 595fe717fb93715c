# @package _global_
# Real robots (AgiBot G1 and datasets like it): the official recipe, 51k steps (the paper's pour-water task:
# 240k, `train.steps=240000`).
defaults:
  - official
  - _self_
train:
  steps: 51000

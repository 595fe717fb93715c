# @package _global_
# LIBERO (spatial / object / goal / 10): the official recipe, 51k steps (the paper serves the 40k checkpoint).
defaults:
  - official
  - _self_
train:
  steps: 51000

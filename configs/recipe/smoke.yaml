# @package _global_
# A few optimiser steps of the `tiny` preset with the embedded recipe's settings: the end-to-end smoke run of
# the pipeline in the test suite (`recipe=smoke` in params.yaml), not a policy that solves anything.
defaults:
  - sim
  - _self_
model:
  preset: tiny
train:
  steps: 4
  global_batch_size: 4

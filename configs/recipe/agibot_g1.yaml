# @package _global_
# AgiBot G1 trains with the real-robot recipe.
defaults:
  - real
  - _self_

# @package _global_
# The `sim_lift` benchmark (Lift only, for smoke runs) trains with the embedded default recipe.
defaults:
  - sim
  - _self_

# LIBERO-Plus: LIBERO's tasks and data conventions, evaluated under 7 perturbation dimensions
# (configs/rollout/libero_plus.yaml); its own recipe (recipe/libero_plus.yaml) trains longer.
defaults:
  - libero
  - _self_
name: libero_plus

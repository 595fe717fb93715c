# LIBERO-Plus: the LIBERO tasks under 7 perturbation dimensions, one severity; per-dimension success.
# The default of benchmark=libero_plus; `acot rollout benchmark=libero rollout=libero_plus` also works.
defaults:
  - common
  - _self_
episodes: 1                # trials per (dimension, task); each trial draws its own perturbation
seed: 7
env:
  kind: libero_plus
  suite: libero_spatial
  task_ids: null
  dimensions: [camera, robot_init, language, light, background, noise, layout]
  severity: 0.5
  budget: openpi
  camera_size: 256
  render: {}             # RenderProfile overrides of stock robosuite rendering (LIBERO's demos were
                         # rendered stock); {reflections: false, multisamples: 0} is much faster
                         # (docs/performance.md)
  settle_steps: 10
  python: ${oc.env:ACOT_LIBERO_PYTHON,null}   # the LIBERO venv's interpreter (LIBERO-Plus runs in it)
  config_path: null

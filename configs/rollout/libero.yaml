# LIBERO (openpi / official ACoT protocol): 50 trials per task from the fixed initial states, seed 7,
# replan every 5 steps. The env workers need LIBERO: in this environment, or (recommended, it pins
# robosuite 1.4) in its own venv named by env.python (see acot/eval/envs/libero.py for the install line).
defaults:
  - common
  - _self_
episodes: 50
seed: 7
replan_steps: 5
env:
  kind: libero
  suite: libero_spatial    # libero_spatial | libero_object | libero_goal | libero_10 | libero_90
  task_ids: null           # null: all tasks of the suite
  budget: openpi           # openpi (220/280/300/520) | official (3x, the ACoT paper's) | a step count
  camera_size: 256
  render: {}             # RenderProfile overrides of stock robosuite rendering (LIBERO's demos were
                         # rendered stock); {reflections: false, multisamples: 0} is much faster
                         # (docs/performance.md)
  settle_steps: 10
  python: ${oc.env:ACOT_LIBERO_PYTHON,null}   # the venv's interpreter, e.g. ~/.cache/acot/libero-venv/bin/python
  config_path: null        # LIBERO_CONFIG_PATH for the env process

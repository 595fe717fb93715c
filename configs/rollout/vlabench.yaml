# VLABench: success, Intention Score (gripper within 0.1 m of the target at any step) and Progress Score
# ((conditions met + targets grasped) / total), per task. VLABench is not on the registry: install it in its
# own venv and name it in env.python (acot/eval/envs/vlabench.py says how).
defaults:
  - common
  - _self_
episodes: 50
seed: 42                   # VLABench's evaluator seeds trial i with 42 + i
env:
  kind: vlabench
  tasks: [select_fruit, select_toy, select_book, add_condiment]
  robot: franka
  cameras: {front_rgb: 2, wrist_rgb: -1}   # raw key -> VLABench camera index (-1: the last, the wrist)
  episode_configs: null    # JSON {task: [episode config, ...]} for VLABench's fixed evaluation scenes
  max_steps: 200           # policy steps (VLABench's max_episode_length)
  max_substeps: 1          # env steps per action while the arm converges to the IK target
  tolerance: 0.01
  intention_threshold: 0.1
  python: ${oc.env:ACOT_VLABENCH_PYTHON,null}   # the venv's interpreter, e.g. ~/.cache/acot/vlabench-venv/bin/python

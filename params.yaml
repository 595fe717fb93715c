# Knobs of the DVC pipeline (`dvc repro` reads this file as it is; each stage passes these to `acot` as Hydra
# overrides, so `dvc exp run -S train.seed=1` works). What the training does is the recipe's
# (configs/recipe/<recipe>.yaml); defaults of everything else: configs/.
# benchmarks: every entry is a chain of stages of the one DAG (collect@<b>, ..., report@<b>), its outputs
# under data/*/<b>, runs/<b>, metrics/<b>, reports/<b>: add a simulated benchmark with one entry here.
benchmarks:
  sim:
    recipe: sim
# external: benchmarks whose data (a LeRobot dataset at `dataset`) and, for closed loop, simulator venv come
# from outside (ext_check@<b> ... ext_report@<b>). Stages of an entry this machine cannot run are skipped
# with what is missing (metrics/<b>/check.json, reports/<b>/report.md). Every entry names all four keys;
# `overrides` (Hydra overrides, "" for none) go to every stage of it. A machine without an entry's data
# replaces its results in the workspace with placeholders: commit dvc.lock from the machine that ran it.
# LIBERO needs its venv: ACOT_LIBERO_PYTHON=<venv>/bin/python (acot/eval/envs/libero.py says how).
external:
  libero:
    recipe: libero
    dataset: data/lerobot/libero       # e.g. the LeRobot-format LIBERO demos (docs/data.md)
    eval: rollout
    overrides: model.init=checkpoints/pi05_base   # the official recipe fine-tunes pi0.5 (docs/configuration.md)
  agibot_g1:
    recipe: agibot_g1
    dataset: data/lerobot/agibot_g1    # your robot's demonstrations, LeRobot format
    eval: openloop
    overrides: model.init=checkpoints/pi05_base
collect:
  episodes_per_task: 50
  seed: 0
  grasp_yaw: keep
  miss_fraction: 0.3
  workers: 2
convert:
  workers: 2
# train / model / ray: passed to `acot train` as overrides (@params.yaml:train,ray,model); null leaves keep the
# recipe's value, so `dvc exp run -S train.steps=600 -S model.variant=iar` changes just those
train:
  seed: 0
  steps: null
  global_batch_size: null
  optim:
    lr: null
model:
  variant: null
ray:
  num_workers: 2
rollout:
  episodes: 30
  reference_episodes: 10   # trials per task of the expert and random reference rows
  workers: 2

# The pipeline: collect -> convert -> validate (QA gate) -> stats. `scripts/repro` runs it (dvc repro).
# Each stage is a thin `acot <command>`; outputs are written atomically, so an interrupted stage leaves nothing
# that DVC could mistake for a result. Paths are per benchmark, so benchmarks do not overwrite each other.
stages:
  collect:
    cmd: >-
      acot collect benchmark=${benchmark} collect.episodes_per_task=${collect.episodes_per_task}
      collect.seed=${collect.seed} collect.grasp_yaw=${collect.grasp_yaw} collect.miss_fraction=${collect.miss_fraction}
      collect.workers=${collect.workers}
      output=data/raw/${benchmark} report=metrics/collect.json
    deps:
      - acot/sim
      - acot/data/raw_hdf5.py
      - pipelines/collect.py
      - configs/benchmark
    params:
      - benchmark
      - collect
    outs:
      - data/raw/${benchmark}
    metrics:
      - metrics/collect.json:
          cache: false

  convert:
    cmd: >-
      acot convert benchmark=${benchmark} convert.workers=${convert.workers}
      input=data/raw/${benchmark} output=data/lerobot/${benchmark} report=metrics/convert.json
    deps:
      - data/raw/${benchmark}
      - acot/data/convert.py
      - acot/data/raw_hdf5.py
      - acot/data/spec.py
      - pipelines/convert.py
      - configs/benchmark
    params:
      - benchmark
      - convert
    outs:
      - data/lerobot/${benchmark}
    metrics:
      - metrics/convert.json:
          cache: false

  validate:
    cmd: >-
      acot validate benchmark=${benchmark} dataset=data/lerobot/${benchmark}
      report=reports/qa/${benchmark}/qa.json
    deps:
      - data/lerobot/${benchmark}
      - acot/data/qa.py
      - acot/data/qa_visual.py
      - acot/data/spec.py
      - pipelines/validate.py
      - configs/benchmark
    params:
      - benchmark
    outs:
      - reports/qa/${benchmark}

  stats:
    cmd: >-
      acot stats benchmark=${benchmark} dataset=data/lerobot/${benchmark}
      output=data/stats/${benchmark}.json
    deps:
      - data/lerobot/${benchmark}
      - reports/qa/${benchmark}  # the QA gate: stats only run on a dataset that passed validate
      - acot/data/stats.py
      - acot/data/chunks.py
      - pipelines/stats.py
      - configs/benchmark
    params:
      - benchmark
    outs:
      - data/stats/${benchmark}.json

  train:
    # Resumes from runs/<benchmark>/checkpoints when they exist (same config); refuses a changed config there.
    cmd: >-
      acot train benchmark=${benchmark} recipe=${recipe} dataset=data/lerobot/${benchmark}
      stats=data/stats/${benchmark}.json output=runs/${benchmark} report=metrics/train.json
      train.seed=${train.seed} ray.num_workers=${ray.num_workers}
    deps:
      - data/lerobot/${benchmark}
      - data/stats/${benchmark}.json
      - acot/model
      - acot/train
      - acot/data/chunks.py
      - acot/data/normalize.py
      - acot/data/lerobot_files.py
      - pipelines/train.py
      - pipelines/common.py  # model_config: the benchmark's data-facing fields under the recipe's model
      - pipelines/schema.py
      - configs/recipe
      - configs/model
      - configs/benchmark
    params:
      - recipe
      - train
      - ray
    outs:
      - runs/${benchmark}/policy
    metrics:
      - metrics/train.json:
          cache: false

  rollout:
    # Closed-loop evaluation of the trained policy on the benchmark's suite (Ray env workers). The rollout
    # directory persists: an interrupted run resumes from its episode log (one log per distinct evaluation).
    cmd: >-
      acot rollout benchmark=${benchmark} policy=runs/${benchmark}/policy output=metrics/rollout.json
      rollout.episodes=${rollout.episodes} rollout.workers=${rollout.workers}
      rollout.dir=reports/rollout/${benchmark}
    deps:
      - runs/${benchmark}/policy
      - acot/eval
      - acot/serve/safety.py
      - acot/sim
      - pipelines/rollout.py
      - configs/rollout
      - configs/serve
      - configs/benchmark
    params:
      - rollout
    outs:
      - reports/rollout/${benchmark}:
          persist: true
    metrics:
      - metrics/rollout.json:
          cache: false

# The experiment as one DAG, per benchmark of params.yaml's `benchmarks` (stages collect@<b>, ...):
# collect -> convert -> validate (QA gate) -> stats -> train -> rollout (+ the expert / random reference rows)
# -> report; and per entry of its `external` (data you bring: LIBERO, a real robot) ext_check -> ext_validate
# -> ext_stats -> ext_train -> ext_eval -> ext_report, skipped with placeholders where the data are absent.
# `scripts/repro` runs it (dvc repro). Each stage is a thin `acot <command>`; outputs (placeholders too) are
# written atomically, so an interrupted stage leaves nothing that DVC could mistake for a result, and paths are
# per benchmark, so benchmarks never overwrite each other. MLflow: one experiment per benchmark, the stages as
# child runs of the pipeline's run (mlflow.parent=dvc).
stages:
  collect:
    foreach: ${benchmarks}
    do:
      cmd: >-
        acot collect benchmark=${key} collect.episodes_per_task=${collect.episodes_per_task}
        collect.seed=${collect.seed} collect.grasp_yaw=${collect.grasp_yaw}
        collect.miss_fraction=${collect.miss_fraction} collect.workers=${collect.workers}
        output=data/raw/${key} report=metrics/${key}/collect.json
      deps:
        - acot/sim
        - acot/data/raw_hdf5.py
        - pipelines/collect.py
        - configs/benchmark
        - configs/config.yaml  # the collect section's defaults
      params:
        - collect
      outs:
        - data/raw/${key}
      metrics:
        - metrics/${key}/collect.json:
            cache: false

  convert:
    foreach: ${benchmarks}
    do:
      cmd: >-
        acot convert benchmark=${key} convert.workers=${convert.workers}
        input=data/raw/${key} output=data/lerobot/${key} report=metrics/${key}/convert.json
      deps:
        - data/raw/${key}
        - acot/data/convert.py
        - acot/data/raw_hdf5.py
        - acot/data/spec.py
        - pipelines/convert.py
        - configs/benchmark
        - configs/config.yaml  # the convert section (codec)
      params:
        - convert
      outs:
        - data/lerobot/${key}
      metrics:
        - metrics/${key}/convert.json:
            cache: false

  validate:
    foreach: ${benchmarks}
    do:
      cmd: >-
        acot validate benchmark=${key} dataset=data/lerobot/${key} report=reports/qa/${key}/qa.json
      deps:
        - data/lerobot/${key}
        - acot/data/qa.py
        - acot/data/qa_checks.py
        - acot/data/qa_visual.py
        - acot/data/spec.py
        - pipelines/validate.py
        - configs/benchmark
      outs:
        - reports/qa/${key}

  stats:
    foreach: ${benchmarks}
    do:
      cmd: >-
        acot stats benchmark=${key} dataset=data/lerobot/${key} output=data/stats/${key}.json
      deps:
        - data/lerobot/${key}
        - reports/qa/${key}  # the QA gate: stats only run on a dataset that passed validate
        - acot/data/stats.py
        - acot/data/chunks.py
        - pipelines/stats.py
        - configs/benchmark
      outs:
        - data/stats/${key}.json

  train:
    # Resumes from runs/<benchmark>/checkpoints when they exist (same config); a changed config (an edited
    # param, a DVC experiment) trains afresh in that directory (train.checkpoint.on_mismatch=restart).
    foreach: ${benchmarks}
    do:
      cmd: >-
        acot train benchmark=${key} recipe=${item.recipe} @params.yaml:train,model,ray
        dataset=data/lerobot/${key} stats=data/stats/${key}.json output=runs/${key}
        report=metrics/${key}/train.json train.checkpoint.on_mismatch=restart mlflow.parent=dvc
      deps:
        - data/lerobot/${key}
        - data/stats/${key}.json
        - acot/model
        - acot/train
        - acot/data/chunks.py
        - acot/data/normalize.py
        - acot/data/lerobot_files.py
        - pipelines/train.py
        - pipelines/common.py
        - pipelines/schema.py
        - pipelines/tracking.py
        - configs/recipe
        - configs/model
        - configs/benchmark
      params:
        - benchmarks.${key}
        - train
        - model
        - ray
      outs:
        - runs/${key}/policy
        # what the report and the evaluations read of the run (persist: a resumed run appends to them)
        - runs/${key}/history.jsonl:
            persist: true
        - runs/${key}/mlflow_run.json:
            persist: true
            cache: false
        - runs/${key}/loss_curves.png
      metrics:
        - metrics/${key}/train.json:
            cache: false

  rollout:
    # Closed-loop evaluation of the trained policy on the benchmark's suite (Ray env workers). The rollout
    # directory persists: an interrupted run resumes from its episode log (one log per distinct evaluation).
    foreach: ${benchmarks}
    do:
      cmd: >-
        acot rollout benchmark=${key} recipe=${item.recipe} policy=runs/${key}/policy output=metrics/${key}/rollout.json
        rollout.episodes=${rollout.episodes} rollout.workers=${rollout.workers}
        rollout.dir=reports/rollout/${key}/policy mlflow.parent=dvc
      deps:
        - runs/${key}/policy
        - acot/eval
        - acot/serve/safety.py
        - acot/sim
        - pipelines/rollout.py
        - configs/rollout
        - configs/serve
        - configs/benchmark
      params:
        - rollout.episodes
        - rollout.workers
      outs:
        - reports/rollout/${key}/policy:
            persist: true
      metrics:
        - metrics/${key}/rollout.json:
            cache: false

  reference:
    # The reference rows of the report: the scripted expert and random actions, on the same suite and seeds.
    foreach: ${benchmarks}
    do:
      cmd:
        - >-
          acot rollout benchmark=${key} rollout.method=expert output=metrics/${key}/rollout_expert.json
          rollout.episodes=${rollout.reference_episodes} rollout.workers=${rollout.workers}
          rollout.dir=reports/rollout/${key}/expert rollout.videos_per_task=0 mlflow.parent=dvc
        - >-
          acot rollout benchmark=${key} rollout.method=random output=metrics/${key}/rollout_random.json
          rollout.episodes=${rollout.reference_episodes} rollout.workers=${rollout.workers}
          rollout.dir=reports/rollout/${key}/random rollout.videos_per_task=0 mlflow.parent=dvc
      deps:
        - acot/eval
        - acot/sim
        - pipelines/rollout.py
        - configs/rollout
        - configs/benchmark
      params:
        - rollout.reference_episodes
        - rollout.workers
      outs:
        - reports/rollout/${key}/expert:
            persist: true
        - reports/rollout/${key}/random:
            persist: true
      metrics:
        - metrics/${key}/rollout_expert.json:
            cache: false
        - metrics/${key}/rollout_random.json:
            cache: false

  report:
    foreach: ${benchmarks}
    do:
      cmd: acot report benchmark=${key} recipe=${item.recipe} output=reports/${key}
      deps:
        - metrics/${key}/collect.json
        - metrics/${key}/convert.json
        - reports/qa/${key}
        - runs/${key}/policy
        - metrics/${key}/train.json
        - metrics/${key}/rollout.json
        - metrics/${key}/rollout_expert.json
        - metrics/${key}/rollout_random.json
        - runs/${key}/history.jsonl
        - runs/${key}/loss_curves.png
        - pipelines/report.py
        - configs/config.yaml  # the reporting section
      outs:
        - reports/${key}:
            cache: false
        - metrics/plots/train_curve/${key}.csv:  # drawn by the top-level plots below
            cache: false
        - metrics/plots/success/${key}.csv:
            cache: false
      metrics:
        - metrics/${key}/summary.json:
            cache: false

  # ---- external benchmarks (params.yaml `external`): their data, and LIBERO's simulator venv, come from
  # outside, so ext_check@<b> looks for them first (metrics/<b>/check.json; rerun every time, since they may
  # have appeared). Every later stage runs through `acot gate`: the stage when what it needs is there (`--needs
  # train`: data and init weights; the evaluation also needs the simulator), else placeholders at its outputs
  # saying what is missing (never read as results; the report says it was skipped), so the benchmarks this
  # machine can run go on. The verdict carries the dataset's fingerprint: the dataset itself cannot be a DVC
  # dependency while it may be absent.
  ext_check:
    foreach: ${external}
    do:
      cmd: >-
        acot check benchmark=${key} recipe=${item.recipe} dataset=${item.dataset} check.eval=${item.eval}
        output=metrics/${key}/check.json ${item.overrides}
      always_changed: true
      metrics:
        - metrics/${key}/check.json:
            cache: false

  ext_validate:
    foreach: ${external}
    do:
      cmd: >-
        acot gate --needs train metrics/${key}/check.json reports/qa/${key}/ --
        validate benchmark=${key} dataset=${item.dataset} report=reports/qa/${key}/qa.json ${item.overrides}
      deps:
        - metrics/${key}/check.json
        - acot/data/qa.py
        - acot/data/qa_checks.py
        - acot/data/qa_visual.py
        - acot/data/spec.py
        - pipelines/validate.py
        - pipelines/gate.py
        - configs/benchmark
      outs:
        - reports/qa/${key}

  ext_stats:
    foreach: ${external}
    do:
      cmd: >-
        acot gate --needs train metrics/${key}/check.json data/stats/${key}.json --
        stats benchmark=${key} dataset=${item.dataset} output=data/stats/${key}.json ${item.overrides}
      deps:
        - metrics/${key}/check.json
        - reports/qa/${key}
        - acot/data/stats.py
        - acot/data/chunks.py
        - pipelines/stats.py
        - configs/benchmark
      outs:
        - data/stats/${key}.json

  ext_train:
    foreach: ${external}
    do:
      cmd: >-
        acot gate --needs train metrics/${key}/check.json runs/${key}/policy/ runs/${key}/history.jsonl
        runs/${key}/mlflow_run.json runs/${key}/loss_curves.png metrics/${key}/train.json --
        train benchmark=${key} recipe=${item.recipe} @params.yaml:train,model,ray
        dataset=${item.dataset} stats=data/stats/${key}.json output=runs/${key}
        report=metrics/${key}/train.json train.checkpoint.on_mismatch=restart mlflow.parent=dvc ${item.overrides}
      deps:
        - metrics/${key}/check.json
        - data/stats/${key}.json
        - acot/model
        - acot/train
        - acot/data/chunks.py
        - acot/data/normalize.py
        - acot/data/lerobot_files.py
        - pipelines/train.py
        - pipelines/common.py
        - pipelines/schema.py
        - pipelines/tracking.py
        - configs/recipe
        - configs/model
        - configs/benchmark
      params:
        - external.${key}
        - train
        - model
        - ray
      outs:
        - runs/${key}/policy
        - runs/${key}/history.jsonl:
            persist: true
        - runs/${key}/mlflow_run.json:
            persist: true
            cache: false
        - runs/${key}/loss_curves.png
      metrics:
        - metrics/${key}/train.json:
            cache: false

  ext_eval:
    # closed loop in the simulator's venv (eval: rollout, e.g. LIBERO) or open loop on the held-out
    # episodes (eval: openloop, a real robot)
    foreach: ${external}
    do:
      cmd: >-
        acot gate --needs eval metrics/${key}/check.json metrics/${key}/${item.eval}.json --
        ${item.eval} benchmark=${key} recipe=${item.recipe} policy=runs/${key}/policy dataset=${item.dataset}
        output=metrics/${key}/${item.eval}.json rollout.episodes=${rollout.episodes}
        rollout.workers=${rollout.workers} mlflow.parent=dvc ${item.overrides}
      deps:
        - metrics/${key}/check.json
        - runs/${key}/policy
        - acot/eval
        - acot/serve/safety.py
        - pipelines/rollout.py
        - pipelines/openloop.py
        - configs/rollout
        - configs/serve
      params:
        - rollout.episodes
        - rollout.workers
      metrics:
        - metrics/${key}/${item.eval}.json:
            cache: false

  ext_report:
    foreach: ${external}
    do:
      cmd: >-
        acot report benchmark=${key} recipe=${item.recipe} output=reports/${key}
        reporting.check=metrics/${key}/check.json ${item.overrides}
      deps:
        - metrics/${key}/check.json
        - reports/qa/${key}
        - runs/${key}/policy
        - runs/${key}/history.jsonl
        - runs/${key}/loss_curves.png
        - metrics/${key}/train.json
        - metrics/${key}/${item.eval}.json
        - pipelines/report.py
        - configs/config.yaml  # the reporting section
      outs:
        - reports/${key}:
            cache: false
        - metrics/plots/train_curve/${key}.csv:
            cache: false
        - metrics/plots/success/${key}.csv:
            cache: false
      metrics:
        - metrics/${key}/summary.json:
            cache: false

# `dvc plots show`: one chart per benchmark (a file each in these directories, written by report@<b>)
plots:
  - metrics/plots/train_curve/:
      x: step
      y: loss
      title: training loss
  - metrics/plots/success/:
      x: success_rate
      y: task
      template: bar_horizontal
      title: success per task

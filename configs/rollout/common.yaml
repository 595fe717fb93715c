# Closed-loop evaluation (`acot rollout`). Schema: acot.eval.rollout.RolloutConfig (+ `dir`, `env`).
episodes: 30             # trials per task
workers: 2               # Ray env actors, 1 CPU each (0: sequential, in this process)
replan_steps: 5          # actions executed from each chunk before the policy is asked again (LIBERO: 5)
seed: 1000000            # seed of trial 0; trial i uses seed + i (collection uses collect.seed + i)
method: policy           # policy | server | expert | random (expert and random are the reference rows)
server: null             # method=server: ws://<host>:<port> of a running `acot serve` (env workers query it)
policy_batch: null       # the policy actor's fixed batch shape (null: one row per worker); part of the results
batch_wait_ms: 5.0
videos_per_task: 2       # MP4s of the first trials of each task, logged to MLflow
video_fps: 20
max_episode_retries: 2   # re-runs of an episode whose env worker died
env_cache: 2
policy_threads: 1
policy_gpus: null        # null: one GPU when Ray sees one
progress: true
dir: reports/rollout/${benchmark.name}/${rollout.method}   # episodes.jsonl (resume log), videos/, success.png
